"""The reference backend of `envs.hanabi.HanabiVecEnv` (``env.backend: python``).

Each game is driven through pyhanabi's cffi ``lib`` directly (the ``rl_env`` wrapper builds
Python dicts per move and is ~10x slower); the canonical observation of both seats is parsed
from HLE's bit string with one ``memmove`` per seat, and everything else (legal moves, aux
labels, Other-Play renaming, hiding the last action) is computed from those bits with numpy
over all games at once. Its outputs are those of the C backend, bit for bit
(tests/test_hanabi_env.py runs them side by side).

The env holds what both backends share (the encoding layout, the move tables, the Other-Play
permutations, the acting seats, the last legal mask); a `PythonBackend` holds the N HLE states
and the byte scratch their encodings land in. This module imports neither torch nor ray.
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np
from hanabi_learning_environment import pyhanabi

from envs.hanabi_layout import EncodingLayout
from envs.vec_env import IllegalActionError, StepOutput

ffi = pyhanabi.ffi
lib = pyhanabi.lib

_CHANCE = pyhanabi.CHANCE_PLAYER_ID
_OUT_OF_LIFE_TOKENS = int(pyhanabi.HanabiEndOfGameType.OUT_OF_LIFE_TOKENS)
_ASCII_ZERO, _ASCII_ONE = 48, 49


class _Variant(Protocol):
    other_play: bool
    hide_last_action: bool


class HanabiTables(Protocol):
    """What the backend reads and writes of its `envs.hanabi.HanabiVecEnv` (named here, not
    imported: the env imports this module)."""

    @property
    def cfg(self) -> _Variant: ...     # read only: any config with these two flags

    num_games: int
    obs_dim: int
    num_actions: int
    num_moves: int
    noop: int
    hand_size: int
    num_colors: int
    num_ranks: int
    layout: EncodingLayout
    _cgames: list[Any]          # HLE game objects, one per slot
    _encoder: Any               # HLE's observation encoder
    _moves: list[Any]           # HLE move of each true-frame uid
    _is_play: list[bool]        # [M] uid is a play
    _play_uids: np.ndarray      # [H]
    _discard_uids: np.ndarray   # [H]
    _colour_uids: np.ndarray    # [C]
    _rank_uids: np.ndarray      # [R]
    _perms: np.ndarray          # [P!, C] Other-Play permutations
    _perm_id: np.ndarray        # [N, 2] each seat's permutation row
    _obs_src: np.ndarray        # [P!, D] source bit of each seat-frame bit
    _act_to_true: np.ndarray    # [P!, A] true-frame action of each seat-frame action
    _acting: np.ndarray         # [N] acting seat
    _arange: np.ndarray         # [N]
    _legal: np.ndarray | None   # [N, 2, A] of the last output

    def _draw_perms(self, games: np.ndarray) -> None: ...

    def _illegal(self, act: np.ndarray, g: int) -> IllegalActionError: ...


class PythonBackend:
    """The N games of `env` stepped in Python (see the module docstring)."""

    def __init__(self, env: HanabiTables):
        self.env = env
        N, D, A = env.num_games, env.obs_dim, env.num_actions
        # Flat gather indices of each (game, seat): into the [N, 2, 2D] byte scratch (bit j
        # of the encoding is byte 2j) and into the [N, 2, A] true-frame legal mask.
        row = np.arange(2 * N, dtype=np.intp).reshape(N, 2, 1)
        self._obs_base, self._act_base = row * (2 * D), row * A
        self._obs_index = self._obs_base + 2 * env._obs_src[0]                 # [N, 2, D]
        self._act_index = self._act_base + env._act_to_true[0]                 # [N, 2, A]

        # Per game: HLE state, and where its two encodings land in the byte scratch.
        self._states = [ffi.new("pyhanabi_state_t*") for _ in range(N)]
        self._live = [False] * N
        self._obs_handle = ffi.new("pyhanabi_observation_t*")
        self._enc_len = 2 * D - 1                        # "b,b,...,b"
        self._scratch = np.zeros((N, 2, 2 * D), dtype=np.uint8)   # [N, 2, 2D] ASCII bytes
        base = ffi.cast("char *", self._scratch.ctypes.data)
        self._dst = [(base + (2 * g) * 2 * D, base + (2 * g + 1) * 2 * D) for g in range(N)]
        self._score = [0] * N                            # running HLE score per game

    def hle_state(self, game: int) -> pyhanabi.HanabiState:
        """Game ``game``'s HLE state (`HanabiVecEnv.hle_state`)."""
        if not self._live[game]:
            raise RuntimeError("hle_state: call reset() first")
        return pyhanabi.HanabiState(None, self._states[game])

    def set_perms(self, games: np.ndarray, ids: np.ndarray) -> None:
        """Point the gathers of ``games`` at their new Other-Play permutations ``ids`` [k, 2]."""
        env = self.env
        self._obs_index[games] = self._obs_base[games] + 2 * env._obs_src[ids]
        self._act_index[games] = self._act_base[games] + env._act_to_true[ids]

    def _new_game(self, g: int) -> None:
        st = self._states[g]
        if self._live[g]:
            lib.DeleteState(st)
        lib.NewState(self.env._cgames[g], st)
        self._live[g] = True
        while lib.StateCurPlayer(st) == _CHANCE:
            lib.StateDealRandomCard(st)
        self._score[g] = 0

    def _encode(self, g: int) -> None:
        """Both seats' encodings of game g into the scratch, checking the text's length
        (the hot loop in `step` copies a fixed 2D - 1 bytes without looking)."""
        st, handle, enc, n = self._states[g], self._obs_handle, self.env._encoder, self._enc_len
        for seat, dst in enumerate(self._dst[g]):
            lib.NewObservation(st, seat, handle)
            text = lib.EncodeObservation(enc, handle)
            length = len(ffi.string(text))
            if length != n:
                lib.DeleteString(text)
                lib.DeleteObservation(handle)
                raise RuntimeError(f"HLE encoding text has {length} bytes, expected {n}")
            ffi.memmove(dst, text, n)
            lib.DeleteString(text)
            lib.DeleteObservation(handle)

    def reset(self) -> StepOutput:
        """A new game in every slot (`HanabiVecEnv.reset`)."""
        env = self.env
        N = env.num_games
        for g in range(N):
            self._new_game(g)
            self._encode(g)
        env._acting[:] = [lib.StateCurPlayer(st) for st in self._states]
        env._draw_perms(env._arange)
        perm = env._perms[env._perm_id]
        return self._output(np.zeros(N, np.float32), np.zeros(N, bool), np.zeros(N, np.int32),
                            perm, np.zeros(N, bool))

    def step(self, act: np.ndarray) -> StepOutput:
        """Check and apply the checked actions ``act`` [N, 2] (`HanabiVecEnv.step`)."""
        env = self.env
        legal = env._legal
        assert legal is not None                         # step checked it
        ar, acting = env._arange, env._acting
        chosen = act[ar, acting]                                           # [N]
        ok = legal[ar, acting, chosen] & (act[ar, 1 - acting] == env.noop)
        if not ok.all():
            raise env._illegal(act, int(np.flatnonzero(~ok)[0]))
        uids = env._act_to_true[env._perm_id[ar, acting], chosen].tolist()  # true-frame uids
        return self._step(uids)

    def _step(self, uids: list[int]) -> StepOutput:
        env = self.env
        N = env.num_games
        prev_score = np.array(self._score, dtype=np.int64)
        final_perm = env._perms[env._perm_id]                              # [N, 2, C]
        done: list[int] = []
        final: list[int] = []
        bombed: list[bool] = []
        player = [0] * N
        # The hot loop: cffi calls only, bound to locals (attribute lookups on `lib` cost).
        apply, cur, deal, status = (lib.StateApplyMove, lib.StateCurPlayer,
                                    lib.StateDealRandomCard, lib.StateEndOfGameStatus)
        get_score, new_obs, encode = lib.StateScore, lib.NewObservation, lib.EncodeObservation
        free_text, free_obs, memmove = lib.DeleteString, lib.DeleteObservation, ffi.memmove
        states, moves, is_play, score = self._states, env._moves, env._is_play, self._score
        handle, enc, n_bytes, dsts = self._obs_handle, env._encoder, self._enc_len, self._dst
        for g in range(N):
            st = states[g]
            u = uids[g]
            apply(st, moves[u])
            p = cur(st)
            while p == _CHANCE:
                deal(st)
                p = cur(st)
            end = status(st)
            if end:
                done.append(g)
                final.append(get_score(st))
                bombed.append(end == _OUT_OF_LIFE_TOKENS)
                self._new_game(g)
                p = cur(st)
            elif is_play[u]:
                score[g] = get_score(st)
            player[g] = p
            dst0, dst1 = dsts[g]
            new_obs(st, 0, handle)
            text = encode(enc, handle)
            memmove(dst0, text, n_bytes)
            free_text(text)
            free_obs(handle)
            new_obs(st, 1, handle)
            text = encode(enc, handle)
            memmove(dst1, text, n_bytes)
            free_text(text)
            free_obs(handle)
        env._acting[:] = player

        done_mask = np.zeros(N, dtype=bool)
        final_score = np.zeros(N, dtype=np.int32)
        bombed_mask = np.zeros(N, dtype=bool)
        new_score = np.array(score, dtype=np.int64)
        if done:
            idx = np.array(done)
            done_mask[idx] = True
            final_score[idx] = final
            bombed_mask[idx] = bombed
            new_score[idx] = final              # reward of the last move, then reset to 0
            env._draw_perms(idx)
        reward = (new_score - prev_score).astype(np.float32)
        return self._output(reward, done_mask, final_score, final_perm, bombed_mask)

    def _output(self, reward: np.ndarray, done: np.ndarray, score: np.ndarray,
                final_perm: np.ndarray, bombed: np.ndarray) -> StepOutput:
        """Legal moves, aux labels and the seat-frame observations, all from the encodings."""
        env = self.env
        lay, N, ar = env.layout, env.num_games, env._arange
        H, C, R, D = env.hand_size, env.num_colors, env.num_ranks, env.obs_dim
        one = np.uint8(_ASCII_ONE)
        raw = self._scratch[:, :, 0:2 * D - 1:2]        # [N, 2, D] view: ASCII '0'/'1', true frame
        # Seat s's encoding shows seat 1 - s's hand, so reversing the seat axis gives true hands.
        hands = (raw[:, ::-1, lay.partner_cards] == one).reshape(N, 2, H, C * R)  # [N, 2, H, CR]
        present = hands.any(-1)                                            # [N, 2, H]
        fw = (raw[:, 0, lay.fireworks] == one).reshape(N, C, R)            # [N, C, R] one-hot
        level = (fw * np.arange(1, R + 1)).sum(-1)                         # [N, C] cards played
        rank = np.arange(R)
        label = np.where(rank == level[:, :, None], 0,
                         np.where(rank < level[:, :, None], 1, 2)).reshape(N, C * R)
        card = hands.argmax(-1).reshape(N, 2 * H)                          # [N, 2H] card index
        aux = np.take_along_axis(label, card, axis=1).reshape(N, 2, H).astype(np.int8)
        aux[~present] = 2

        acting = env._acting
        tokens = lay.information_tokens
        info = (raw[ar, acting, tokens.start:tokens.stop] == one).sum(-1)  # [N]
        own = present[ar, acting]                                          # [N, H]
        # Cards the partner holds, over all its slots; max over a middle axis is ~5x faster than
        # a multi-axis any here.
        partner = hands[ar, 1 - acting].reshape(N, H, C, R).max(axis=1)  # [N, C, R]
        moves = np.zeros((N, env.num_moves), dtype=bool)                   # [N, M] true frame
        moves[:, env._play_uids] = own
        moves[:, env._discard_uids] = own & (info < lay.max_information_tokens)[:, None]
        can_hint = (info > 0)[:, None]
        moves[:, env._colour_uids] = partner.any(axis=2) & can_hint
        moves[:, env._rank_uids] = partner.any(axis=1) & can_hint
        legal = np.zeros((N, 2, env.num_actions), dtype=bool)              # [N, 2, A]
        legal[ar, acting, :env.num_moves] = moves
        legal[ar, 1 - acting, env.noop] = True

        if env.cfg.other_play:
            # One gather straight from the ASCII scratch renames colours and drops commas.
            obs = np.take(self._scratch.reshape(-1), self._obs_index)
            obs -= np.uint8(_ASCII_ZERO)
            legal = np.take(legal.reshape(-1), self._act_index)
        else:
            obs = raw - np.uint8(_ASCII_ZERO)                              # [N, 2, D] 0/1
        if env.cfg.hide_last_action:
            obs[:, :, lay.last_action] = 0
        env._legal = legal.copy()       # callers may edit theirs; legality checks use ours
        return StepOutput(
            obs=obs, legal=legal, acting=acting.astype(np.int8), reward=reward, done=done,
            score=score, aux=aux, aux_mask=present,
            colour_perm=env._perms[env._perm_id], final_colour_perm=final_perm, bombed=bombed)

    def close(self) -> None:
        """Free the HLE states (the env frees the moves after)."""
        for g, st in enumerate(self._states):
            if self._live[g]:
                lib.DeleteState(st)
                self._live[g] = False
