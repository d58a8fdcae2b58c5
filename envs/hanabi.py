"""Batched two-player Hanabi over the Hanabi Learning Environment (HLE), numpy in and out.

`HanabiVecEnv` steps N independent games together, each an HLE ``HanabiState``.
Two backends do the stepping, chosen by `HanabiConfig.backend`; their outputs
are identical (tests/test_hanabi_env.py runs them side by side):

- ``"c"`` (the default): `envs._hanabi_c`, a cffi extension compiled at install
  time from envs/hanabi_step.c. Per step one call checks and applies all N
  moves, deals and auto-resets; after the Other-Play draws (numpy) a second
  writes both seats' canonical encodings (its own writer of HLE's layout,
  renamed by Other-Play), legal masks and aux labels straight into the output
  arrays: no Python per game. See docs/hanabi_c.md.
- ``"python"``: the reference, in envs/hanabi_python.py (`PythonBackend`). Each
  game is driven through pyhanabi's cffi ``lib`` directly; legal moves, aux
  labels, Other-Play renaming and hiding the last action are computed from HLE's
  bit strings with numpy over all games at once.

Usage (a random legal policy)::

    env = HanabiVecEnv(HanabiConfig(), num_games=256, seed=0)
    out = env.reset()
    rng = np.random.default_rng(0)
    while True:
        actions = np.argmax(rng.random(out.legal.shape) * out.legal, axis=-1)  # [N, 2]
        out = env.step(actions)
        finished = out.done      # reward/done/score/bombed/final_colour_perm: the finished game
                                 # obs/legal/acting/aux/colour_perm: already its new game

Frames. Action index ``k < num_moves`` is HLE move uid ``k`` in the true
colour frame; ``noop == num_moves``. Under Other-Play seat s sees true colour c
as ``colour_perm[s, c]``: its observation, legal mask and chosen colour hints
are in those renamed colours (index "C{j}" means "hint what this seat calls
colour j"), and the env maps its hints back to true colours before applying
them. Without Other-Play every permutation is the identity.

Auto-reset. When a move ends game g, ``step`` starts a new game in slot g at
once. In that step's output ``reward[g]``, ``done[g]``, ``score[g]``, ``bombed[g]`` and
``final_colour_perm[g]`` describe the game that just ended; every other field
(``obs``, ``legal``, ``acting``, ``aux``, ``aux_mask``, ``colour_perm``)
describes the first position of the new game. An episode recorder therefore
keeps the obs/legal/aux it saw *before* each step and closes an episode with
the step's reward and ``final_colour_perm``.

Reproducibility. ``seed`` fixes every game's deck sequence (game g owns an HLE
game object seeded from ``SeedSequence(seed)``; HLE draws each dealt card from
that game's generator) and the Other-Play draws: same seed and same actions
give the same observations. Games get different seeds, hence different decks.

The env implements `envs.vec_env.VecEnv` (where `StepOutput` and `IllegalActionError`
live; they are re-exported here). This module imports neither torch nor ray.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.machinery
import importlib.util
import sys
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Literal

import numpy as np
from hanabi_learning_environment import pyhanabi

from envs.hanabi_layout import EncodingLayout, all_permutations
from envs.hanabi_python import PythonBackend
from envs.vec_env import IllegalActionError, StepOutput, check_actions
from pbt.base.config import check

ffi = pyhanabi.ffi
lib = pyhanabi.lib

# HLE's HanabiMove::Type values (pyhanabi.HanabiMoveType).
_PLAY, _DISCARD, _REVEAL_COLOR, _REVEAL_RANK = 1, 2, 3, 4
_CARD_KNOWLEDGE = int(pyhanabi.AgentObservationType.CARD_KNOWLEDGE)


@dataclass
class HanabiConfig:
    """Game variant and the zero-shot-coordination tweaks of the env."""

    colors: int = 5
    """Number of card colours (1-5). Full Hanabi: 5."""
    ranks: int = 5
    """Number of card ranks (1-5); copies per colour are 3, 2, ..., 2, 1 as in HLE. Full: 5."""
    hand_size: int = 5
    """Cards in each hand (1-8; HLE stores hinted slots in an 8-bit mask). Full 2-player: 5."""
    max_information_tokens: int = 8
    """Information (hint) tokens at the start, also their maximum (>= 1). Full: 8."""
    max_life_tokens: int = 3
    """Life tokens at the start (>= 1); losing the last one ends the game with score 0. Full: 3."""
    players: int = 2
    """Number of players; only 2 is supported (the episode records hold two seats)."""
    other_play: bool = False
    """Other-Play: per game one random seat sees true colours, the other a uniformly random
    colour permutation applied to its observations, legal moves and colour hints."""
    hide_last_action: bool = False
    """Zero the last-action section of both seats' encodings."""
    backend: Literal["c", "python"] = "c"
    """How `HanabiVecEnv` steps the games: "c", the compiled batched step (envs/hanabi_step.c,
    built by the install; an error says how to build it if missing), or "python", the
    pure-Python reference (pyhanabi calls per game). Outputs are identical; "c" is faster."""

    def __post_init__(self) -> None:
        check(self.backend in ("c", "python"), "backend",
              f"must be 'c' or 'python', got {self.backend!r}")
        check(self.players == 2, "players",
              f"only two-player Hanabi is supported, got players={self.players}")
        check(1 <= self.colors <= 5, "colors", f"must be in 1..5, got {self.colors}")
        check(1 <= self.ranks <= 5, "ranks", f"must be in 1..5, got {self.ranks}")
        check(1 <= self.hand_size <= 8, "hand_size", f"must be in 1..8, got {self.hand_size}")
        check(self.max_information_tokens >= 1, "max_information_tokens",
              f"must be >= 1, got {self.max_information_tokens}")
        check(self.max_life_tokens >= 1, "max_life_tokens",
              f"must be >= 1, got {self.max_life_tokens}")
        deck = self.colors * sum(_rank_counts(self.ranks))
        check(deck >= self.players * self.hand_size, "hand_size",
              f"a deck of {deck} cards ({self.colors} colours x {self.ranks} ranks) cannot deal "
              f"{self.players} hands of {self.hand_size}")


_C_EXT: ModuleType | None = None       # envs._hanabi_c once loaded and bound to pyhanabi's lib
_HERE = Path(__file__).resolve().parent
_BUILD_HINT = ('with `make install` (or `.venv/bin/pip install -c constraints.txt -e ".[dev]"`), '
               'or set env.backend: python')


def _installed_extension() -> Path | None:
    """A compiled envs/_hanabi_c in another ``envs`` folder on sys.path: the installed
    package's, when a checkout without the build comes first on the path (``ray job submit
    --working-dir .`` does that: the upload leaves out git-ignored files)."""
    for entry in sys.path:
        folder = Path(entry or ".").resolve() / "envs"
        if folder == _HERE:
            continue
        for suffix in importlib.machinery.EXTENSION_SUFFIXES:
            path = folder / f"_hanabi_c{suffix}"
            if path.is_file():
                return path
    return None


def _import_extension() -> ModuleType:
    try:
        return importlib.import_module("envs._hanabi_c")
    except ImportError as err:
        path = _installed_extension()
        spec = importlib.util.spec_from_file_location("envs._hanabi_c", path) if path else None
        if spec is None or spec.loader is None:
            raise RuntimeError(f"HanabiVecEnv: backend 'c' needs the compiled extension "
                               f"envs._hanabi_c, which is not built ({err}); build it "
                               f"{_BUILD_HINT}") from None
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        sys.modules["envs._hanabi_c"] = module
        return module


def _source_digest() -> str | None:
    """envs/_hanabi_c_build.py's `source_digest` of the sources next to this file (None where
    they are not: an installed package ships no C source)."""
    h = hashlib.sha256()
    try:
        for name in ("hanabi_step.c", "_hanabi_c_build.py"):
            h.update((_HERE / name).read_bytes())
    except OSError:
        return None
    return h.hexdigest()


def _c_extension() -> ModuleType:
    """`envs._hanabi_c`, its HLE function pointers bound to the libpyhanabi pyhanabi loaded."""
    global _C_EXT
    if _C_EXT is None:
        ext = _import_extension()
        built, here = ext.ffi.string(ext.lib.hb_source_digest()).decode(), _source_digest()
        if here is not None and built != here:
            raise RuntimeError(f"HanabiVecEnv: envs._hanabi_c ({ext.__file__}) was built from "
                               f"other sources than envs/hanabi_step.c and "
                               f"envs/_hanabi_c_build.py here; rebuild it {_BUILD_HINT}")
        names = ext.ffi.string(ext.lib.hb_function_names()).decode().split()
        addrs = [int(ffi.cast("uintptr_t", ffi.addressof(lib, name))) for name in names]
        if ext.lib.hb_bind(ext.ffi.new("uint64_t[]", addrs), len(addrs)) != 0:
            raise RuntimeError("HanabiVecEnv: envs._hanabi_c could not bind pyhanabi's functions")
        _C_EXT = ext
    return _C_EXT


def _rank_counts(num_ranks: int) -> tuple[int, ...]:
    # HLE's NumberCardInstances: three of the lowest rank, one of the highest, two of others.
    return tuple(3 if r == 0 else 1 if r == num_ranks - 1 else 2 for r in range(num_ranks))


def hle_params(cfg: HanabiConfig) -> dict[str, int | bool]:
    """HLE game parameters of the variant (without the per-game ``seed``)."""
    return {
        "players": cfg.players,
        "colors": cfg.colors,
        "ranks": cfg.ranks,
        "hand_size": cfg.hand_size,
        "max_information_tokens": cfg.max_information_tokens,
        "max_life_tokens": cfg.max_life_tokens,
        "observation_type": _CARD_KNOWLEDGE,
        "random_start_player": False,
    }


class HanabiVecEnv:
    """N independent two-player Hanabi games stepped together (see the module docstring).

    Attributes: ``num_games``, ``obs_dim`` (D), ``num_moves`` (HLE MaxMoves),
    ``num_actions`` (A = num_moves + 1), ``noop`` (A - 1), ``hand_size`` (H),
    ``num_colors`` (C), ``num_ranks``, ``max_score`` (C * ranks), ``layout``
    (`EncodingLayout`), ``game_seeds`` ([N] HLE seed of each game's deck),
    ``params`` (HLE parameters without seed), ``backend`` ("c" or "python").
    """

    def __init__(self, cfg: HanabiConfig, num_games: int, seed: int):
        if not isinstance(cfg, HanabiConfig):
            raise TypeError(f"HanabiVecEnv: cfg must be a HanabiConfig, got {type(cfg).__name__}")
        if isinstance(num_games, bool) or not isinstance(num_games, (int, np.integer)) \
                or num_games < 1:
            raise ValueError(f"HanabiVecEnv: num_games must be an int >= 1, got {num_games!r}")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"HanabiVecEnv: seed must be an int >= 0, got {seed!r}")
        if not (pyhanabi.cdef_loaded() and pyhanabi.lib_loaded()):
            raise RuntimeError("HanabiVecEnv: pyhanabi could not load libpyhanabi / pyhanabi.h")
        self.backend = cfg.backend
        self._cext = _c_extension() if cfg.backend == "c" else None    # fail before any work
        self.cfg = cfg
        self.num_games = N = int(num_games)
        self.params = hle_params(cfg)

        game_seq, op_seq = np.random.SeedSequence(int(seed)).spawn(2)
        # HLE seeds are C ints; -1 would mean "system entropy", so keep them in [0, 2^31).
        self.game_seeds = (game_seq.generate_state(N, np.uint32) >> 1).astype(np.int64)
        self._rng = np.random.default_rng(op_seq)
        self._hle_games = [pyhanabi.HanabiGame({**self.params, "seed": int(s)})
                           for s in self.game_seeds]
        self._cgames = [g.c_game for g in self._hle_games]
        game0 = self._hle_games[0]
        # One encoder serves all games: it reads only the (shared) game parameters.
        self._encoder_obj = pyhanabi.ObservationEncoder(game0)
        self._encoder = self._encoder_obj._encoder

        C, R, H = game0.num_colors(), game0.num_ranks(), game0.hand_size()
        self.layout = EncodingLayout(
            num_players=2, num_colors=C, num_ranks=R, hand_size=H,
            max_information_tokens=game0.max_information_tokens(),
            max_life_tokens=game0.max_life_tokens(),
            rank_counts=tuple(game0.num_cards(0, r) for r in range(R)))
        D = self.obs_dim = self.layout.dim
        if [D] != self._encoder_obj.shape():
            raise RuntimeError(f"HanabiVecEnv: layout gives {D} bits but HLE's encoder has shape "
                               f"{self._encoder_obj.shape()}")
        self.num_colors, self.num_ranks, self.hand_size = C, R, H
        self.num_moves = M = game0.max_moves()
        self.num_actions = M + 1
        self.noop = M
        self.max_score = C * R
        self._build_move_tables()

        # Other-Play tables: row p of each is for permutation self._perms[p] (row 0: identity).
        self._perms = all_permutations(C)                                        # [P!, C]
        self._obs_src = np.stack([self.layout.colour_source_index(p) for p in self._perms])
        self._act_to_true = np.stack([self._seat_to_true_moves(p) for p in self._perms])
        self._perm_id = np.zeros((N, 2), dtype=np.int64)                         # [N, 2]
        self._acting = np.zeros(N, dtype=np.int64)
        self._legal: np.ndarray | None = None            # [N, 2, A] of the last output
        self._arange = np.arange(N)
        self._closed = False
        self._py: PythonBackend | None = None
        if self._cext is not None:
            self._init_c()
        else:
            self._py = PythonBackend(self)

    def _init_c(self) -> None:
        """The extension's env: it copies every table, and owns the N HLE states."""
        c = self._cext
        assert c is not None
        cffi_c, lay, N = c.ffi, self.layout, self.num_games
        R = self.num_ranks
        dims = cffi_c.new("hb_dims *", {
            "num_games": N, "num_moves": self.num_moves, "hand_size": self.hand_size,
            "colors": self.num_colors, "ranks": R, "dim": self.obs_dim,
            "board": lay.board.start, "fireworks": lay.fireworks.start,
            "info": lay.information_tokens.start, "life": lay.life_tokens.start,
            "discards": lay.discards.start, "last_action": lay.last_action.start,
            "knowledge": lay.card_knowledge.start, "last_action_stop": lay.last_action.stop,
            "deck_bits": lay.max_deck_size - 2 * self.hand_size,
            "max_info": lay.max_information_tokens, "max_life": lay.max_life_tokens,
            "rank_counts": list(lay.rank_counts) + [0] * (5 - R),
            "hide_last_action": int(self.cfg.hide_last_action), "num_perms": len(self._perms)})

        def address(ptr) -> int:
            return int(ffi.cast("uintptr_t", ptr))

        games = np.array([address(g.game) for g in self._cgames], dtype=np.uint64)       # [N]
        moves = np.array([address(m.move) for m in self._moves], dtype=np.uint64)        # [M]
        uid_table = np.concatenate([self._play_uids, self._discard_uids, self._colour_uids,
                                    self._rank_uids]).astype(np.int32)           # [2H + C + R]
        obs_src = np.ascontiguousarray(self._obs_src, dtype=np.int32)             # [P, D]
        act_src = np.ascontiguousarray(self._act_to_true, dtype=np.int32)        # [P, A]
        buf = cffi_c.from_buffer
        env = c.lib.hb_env_new(dims, buf("uint64_t[]", games), buf("uint64_t[]", moves),
                               buf("int32_t[]", uid_table), buf("int32_t[]", obs_src),
                               buf("int32_t[]", act_src))
        if env == cffi_c.NULL:
            raise RuntimeError("HanabiVecEnv: envs._hanabi_c could not create its env")
        self._cenv = cffi_c.gc(env, c.lib.hb_env_free)
        # Arrays the kernels read and write in place on every call (buffers made once):
        # the env's own copy of the legal masks, written next to the caller's; the seat to
        # move; each game's colour permutations, copied out per step (numpy's fancy-index
        # gather from self._perms costs ~0.1 us a game).
        self._legal_keep = np.zeros((N, 2, self.num_actions), dtype=bool)       # [N, 2, A]
        self._acting = np.zeros(N, dtype=np.int8)                                # [N]
        self._colour_perm = np.repeat(self._perms[:1], 2 * N, axis=0).reshape(N, 2, -1)
        self._perm_buf = buf("int64_t[]", self._perm_id)
        self._keep_buf = buf("uint8_t[]", self._legal_keep)
        self._acting_buf = buf("int8_t[]", self._acting)

    # ------------------------------------------------------------------ moves

    def _build_move_tables(self) -> None:
        """Read every move uid's kind from HLE, so names and legality follow its layout."""
        game = self._cgames[0]
        H, C, R, M = self.hand_size, self.num_colors, self.num_ranks, self.num_moves
        self._moves = []
        kind = np.zeros(M, dtype=np.int64)
        arg = np.zeros(M, dtype=np.int64)
        names = []
        for uid in range(M):
            move = ffi.new("pyhanabi_move_t*")
            lib.GetMoveByUid(game, uid, move)
            self._moves.append(move)
            t = lib.MoveType(move)
            if lib.TargetOffset(move) not in (-1, 1):
                raise RuntimeError(f"unexpected HLE move {uid}: target offset "
                                   f"{lib.TargetOffset(move)} in a two-player game")
            kind[uid] = t
            if t == _PLAY:
                arg[uid] = lib.CardIndex(move)
                names.append(f"P{arg[uid] + 1}")
            elif t == _DISCARD:
                arg[uid] = lib.CardIndex(move)
                names.append(f"D{arg[uid] + 1}")
            elif t == _REVEAL_COLOR:
                arg[uid] = lib.MoveColor(move)
                names.append(f"C{arg[uid] + 1}")
            elif t == _REVEAL_RANK:
                arg[uid] = lib.MoveRank(move)
                names.append(f"R{arg[uid] + 1}")
            else:
                raise RuntimeError(f"unexpected HLE move type {t} for uid {uid}")
        self._names = names + ["noop"]
        self._kind = kind

        def uids(t: int, n: int) -> np.ndarray:
            out = np.array([int(np.flatnonzero((kind == t) & (arg == i))[0]) for i in range(n)])
            return out

        self._play_uids = uids(_PLAY, H)          # [H]
        self._discard_uids = uids(_DISCARD, H)    # [H]
        self._colour_uids = uids(_REVEAL_COLOR, C)  # [C]
        self._rank_uids = uids(_REVEAL_RANK, R)   # [R]
        self._is_play = [bool(t == _PLAY) for t in kind]

    def _seat_to_true_moves(self, perm: np.ndarray) -> np.ndarray:
        """[A] int64: the true-frame action of each action index in a seat frame ``perm``."""
        out = np.arange(self.num_actions, dtype=np.int64)
        for c in range(self.num_colors):
            # Seat-frame colour perm[c] is true colour c.
            out[self._colour_uids[int(perm[c])]] = self._colour_uids[c]
        return out

    def move_names(self) -> list[str]:
        """Names of the A actions: "D1".."DH" discard slot, "P1".."PH" play slot,
        "C1".."CC" hint colour, "R1".."RR" hint rank (all to the partner), "noop".

        In the true colour frame; in a seat's frame "Cj" is that seat's colour j.
        """
        return list(self._names)

    def uid_to_move(self, uid: int) -> pyhanabi.HanabiMove:
        """The HLE move of true-frame action ``uid`` (0 <= uid < num_moves)."""
        if not 0 <= int(uid) < self.num_moves:
            raise ValueError(f"uid_to_move: uid must be in [0, {self.num_moves}), got {uid}")
        return self._hle_games[0].get_move(int(uid))

    def move_to_uid(self, move: pyhanabi.HanabiMove) -> int:
        """The true-frame action index of an HLE move (HLE's move uid)."""
        uid = self._hle_games[0].get_move_uid(move)
        if uid < 0:
            raise ValueError(f"move_to_uid: {move} is not a move of this game")
        return int(uid)

    # ------------------------------------------------------------------ games

    def hle_state(self, game: int) -> pyhanabi.HanabiState:
        """A copy of game ``game``'s current HLE state (for tests and debugging)."""
        if not 0 <= game < self.num_games:
            raise IndexError(f"hle_state: game must be in [0, {self.num_games}), got {game}")
        if self._closed:
            raise RuntimeError("hle_state: the env is closed")
        if self._cext is not None:
            if not self._cext.lib.hb_is_live(self._cenv, game):
                raise RuntimeError("hle_state: call reset() first")
            state = ffi.cast("pyhanabi_state_t *",
                             self._cext.lib.hb_state_address(self._cenv, game))
            return pyhanabi.HanabiState(None, state)
        assert self._py is not None
        return self._py.hle_state(game)

    def _draw_perms(self, games: np.ndarray) -> None:
        """New Other-Play permutations for ``games`` (identity for both seats when off)."""
        k = games.shape[0]
        if k == 0:
            return
        ids = np.zeros((k, 2), dtype=np.int64)
        if self.cfg.other_play:
            true_seat = self._rng.integers(0, 2, size=k)
            ids[np.arange(k), 1 - true_seat] = self._rng.integers(0, len(self._perms), size=k)
        self._perm_id[games] = ids
        if self._cext is not None:
            self._colour_perm[games] = self._perms[ids]
        else:
            assert self._py is not None
            self._py.set_perms(games, ids)

    # ------------------------------------------------------------------ API

    def reset(self) -> StepOutput:
        """Start a new game in every slot; reward/done/score are zero."""
        if self._closed:
            raise RuntimeError("HanabiVecEnv.reset: the env is closed")
        N = self.num_games
        if self._cext is not None:
            self._cext.lib.hb_reset(self._cenv, self._acting_buf)
            self._draw_perms(self._arange)
            return self._observe_c(np.zeros(N, np.float32), np.zeros(N, bool),
                                   np.zeros(N, np.int32), self._colour_perm.copy(),
                                   np.zeros(N, bool))
        assert self._py is not None
        return self._py.reset()

    def step(self, actions: np.ndarray) -> StepOutput:
        """Apply one move in every game.

        ``actions``: [N, 2] integer array, each seat's choice in its own colour
        frame; the acting seat gives a legal move, the other seat the no-op.
        Raises `IllegalActionError` (game, seat, action and legal moves named)
        or ValueError / TypeError for a wrong shape or dtype.
        """
        if self._closed:
            raise RuntimeError("HanabiVecEnv.step: the env is closed")
        if self._legal is None:
            raise RuntimeError("HanabiVecEnv.step: call reset() first")
        act = self._check_actions(actions)                                 # [N, 2] int64
        if self._cext is not None:
            return self._step_c(act)
        assert self._py is not None
        return self._py.step(act)

    def _step_c(self, act: np.ndarray) -> StepOutput:
        """The kernel checks legality, renames to true colours and applies, all in C."""
        N, c = self.num_games, self._cext
        assert c is not None
        buf = c.ffi.from_buffer
        act = np.ascontiguousarray(act)
        final_perm = self._colour_perm.copy()                              # [N, 2, C]
        reward = np.empty(N, dtype=np.float32)
        done = np.empty(N, dtype=bool)
        score = np.empty(N, dtype=np.int32)
        bombed = np.empty(N, dtype=bool)
        finished = c.lib.hb_apply(self._cenv, buf("int64_t[]", act), self._perm_buf,
                                  self._keep_buf, buf("float[]", reward), buf("uint8_t[]", done),
                                  buf("int32_t[]", score), buf("uint8_t[]", bombed),
                                  self._acting_buf)
        if finished < 0:                    # nothing was applied
            raise self._illegal(act, -finished - 1)
        if finished:
            # Drawn for the new games before they are encoded, as the Python backend does.
            self._draw_perms(np.flatnonzero(done))
        return self._observe_c(reward, done, score, final_perm, bombed)

    def _observe_c(self, reward: np.ndarray, done: np.ndarray, score: np.ndarray,
                   final_perm: np.ndarray, bombed: np.ndarray) -> StepOutput:
        """The kernel's encodings, legal masks and aux labels of every game, in fresh arrays."""
        N, H, c = self.num_games, self.hand_size, self._cext
        assert c is not None
        buf = c.ffi.from_buffer
        obs = np.empty((N, 2, self.obs_dim), dtype=np.uint8)
        legal = np.empty((N, 2, self.num_actions), dtype=bool)
        aux = np.empty((N, 2, H), dtype=np.int8)
        aux_mask = np.empty((N, 2, H), dtype=bool)
        rc = c.lib.hb_observe(self._cenv, self._acting_buf, self._perm_buf,
                              buf("uint8_t[]", obs), buf("uint8_t[]", legal), self._keep_buf,
                              buf("int8_t[]", aux), buf("uint8_t[]", aux_mask))
        if rc != 0:
            raise RuntimeError(f"HanabiVecEnv: envs._hanabi_c: bad permutation id in game "
                               f"{-rc - 1}")
        self._legal = self._legal_keep
        return StepOutput(
            obs=obs, legal=legal, acting=self._acting.copy(), reward=reward, done=done,
            score=score, aux=aux, aux_mask=aux_mask, colour_perm=self._colour_perm.copy(),
            final_colour_perm=final_perm, bombed=bombed)

    # ------------------------------------------------------------------ internals

    def _check_actions(self, actions: np.ndarray) -> np.ndarray:
        return check_actions(actions, self.num_games, self.num_actions, "HanabiVecEnv.step")

    def _illegal(self, act: np.ndarray, g: int) -> IllegalActionError:
        s = int(self._acting[g])
        a, other = int(act[g, s]), int(act[g, 1 - s])
        assert self._legal is not None                  # step checked it
        legal = [self._names[i] for i in np.flatnonzero(self._legal[g, s])]
        if other != self.noop:
            return IllegalActionError(
                f"HanabiVecEnv.step: game {g}, seat {1 - s} is not acting and must give the "
                f"no-op (action {self.noop}), got action {other} ({self._names[other]})")
        return IllegalActionError(
            f"HanabiVecEnv.step: game {g}, seat {s} (acting): illegal action {a} "
            f"({self._names[a]}, in the seat's own colour frame); legal moves: {legal}")

    def close(self) -> None:
        """Free the HLE states and moves (also done when the env is garbage-collected)."""
        if lib is None or getattr(self, "_closed", True):
            return
        self._closed = True
        self._legal = None
        cenv = getattr(self, "_cenv", None)
        if cenv is not None and self._cext is not None:
            self._cext.ffi.release(cenv)       # hb_env_free: the states, before their moves go
            self._cenv = None
        py = getattr(self, "_py", None)
        if py is not None:
            py.close()                         # the states, before their moves go
        for move in getattr(self, "_moves", []):
            lib.DeleteMove(move)
        self._moves = []

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # interpreter shutdown may have torn down the cffi lib
            pass
