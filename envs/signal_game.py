"""A small two-player signalling game behind the `VecEnv` interface of `HanabiVecEnv`.

`SignalGameVecEnv` steps N games together, numpy in and out, with exactly the
conventions of `envs.hanabi.HanabiVecEnv` (``[N, 2, D]`` uint8 observations of
both seats, ``[N, 2, A]`` legal masks with the no-op at ``A - 1`` for the
waiting seat, auto-reset, Other-Play permutations in ``colour_perm``), so the
whole system (rollout workers, replay, learners, both runtimes, checkpoints,
evaluation and analysis) runs on it unchanged; `envs.factory.make_vec_env`
picks it when a run's config says ``game: signal``.

Rules (K = ``num_cards``, M = ``num_signals``, R = ``rounds``; defaults 3, 3, 2).
A game has R rounds of two moves each, 2R moves in all, then ends:

* Round r: the sender is seat ``r mod 2``, the receiver the other seat. The
  sender privately sees a card c, uniform in {0..K-1} (one per round, drawn
  when the game starts).
* Move 1: the sender plays one of M arbitrary signals ``S1..SM`` (free), or
  the grounded reveal ``V``, which shows c to the receiver and costs
  ``reveal_cost`` points.
* Move 2: the receiver guesses a card ``G1..GK``; a right guess scores
  ``guess_reward`` points.

Payoffs (defaults ``guess_reward = 4``, ``reveal_cost = 1``, all integers: the
env's score is int32 and episodes store it as an int). The final score is the
sum of the moves' rewards: 4 per right guess, -1 per reveal; ``max_score`` =
R x guess_reward = 8 (every guess right with arbitrary signals only; a game
can score -R, revealing and guessing wrong every round). Why these: a shared
arbitrary code (a bijection cards -> signals, one of K! = 6) is worth 4 a
round, strictly more than the reveal's 3, so self-play learns a code; two
independently trained agents almost surely learned different codes and, in
cross-play, guess right 1/K of the time (E[fixed points of a random
permutation] = 1 of K cards): 4/3 a round, far below both. The reveal's 3 is
guaranteed with any partner that reads a revealed card; the cost (1 of 4) is
small enough to beat 4/3 and large enough that self-play prefers a code. The
reveal shows the true card, which no relabelling of signals changes: the
grounded signal. It is NOT the best response to a pool on different codes:
an exact analysis of eq. 7 (``launch/eq7_table.py --game signal``,
docs/signal_game.md) shows that a best response with memory identifies its
partner's code in round 1 and plays it in round 2, beating the reveal, and
that no two codes share a best response, so on this game diversity always
costs cross-play (the game is kept as the control for that case).

Observation of seat s (D bits; sections in this order, `SignalGameVecEnv.sections`):

=============== ========= =========================================================
section         bits      contents
=============== ========= =========================================================
move            2R        one-hot move index t of the game (round t // 2, move t % 2)
role            2         this round: [sender, receiver]
card            K         one-hot card of this round, only while s is its sender
signal          M + 1     this round's sender move once made (both seats): S1..SM in
                          s's frame, then V
revealed        K         one-hot card of this round when its sender revealed
last_actor      2         who made the game's last move: [me, partner] (zero at t = 0)
last_move       M + 1 + K that move: S1..SM in s's frame, V, G1..GK (zero at t = 0)
prev_outcome    2         the previous round's guess: [right, wrong] (zero in round 0)
=============== ========= =========================================================

27 bits at the defaults. The last move and the previous outcome give the LSTM
history something to carry (who guessed what across rounds), but a round
can be played from its own bits.

Actions (A = M + K + 2): ``S1..SM`` (indices 0..M-1), ``V`` (M), ``G1..GK``
(M+1..M+K), ``noop`` (M+K+1). The sender's legal moves are S1..SM and V, the
receiver's G1..GK, the waiting seat's only the no-op.

Aux targets (H = K slots, one per card value; the aux head's 3 classes): the
receiver of the current round predicts the sender's card, slot k class 0 if
the card is k, else 2 (class 1 is unused); ``aux_mask`` is True for the
receiver's slots on both moves of the round, False for the sender (it sees
the card). Like Hanabi's "which of my cards is playable", it is a
supervised target about hidden information the agent must act on.

Other-Play. The game's symmetry is the labelling of the M arbitrary signals
(the reveal and the cards are grounded by the reward). With ``other_play``
every game draws, per seat, a uniformly random permutation: seat s calls true
signal j ``colour_perm[s, j]`` (C = M). Its observation and its own signal
moves are in its frame (action ``S{i+1}`` is the true signal j with
``colour_perm[s, j] = i``), and the receiver sees the true signal through its
own permutation. Without Other-Play both are the identity. Under Other-Play no
arbitrary code survives the relabelling, so the grounded reveal is what it
learns: the zero-shot-coordination answer of this game.

Reproducibility. ``seed`` fixes everything: game slot g draws the cards of
each new game from its own generator ``default_rng(game_seeds[g])`` (R draws
``integers(0, K, size=R)`` per game), and the Other-Play permutations come
from one env generator, drawn for the games that start, in slot order.

`bombed` is always False (no lives). This module imports neither torch nor ray.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from envs.hanabi_layout import all_permutations
from envs.vec_env import IllegalActionError, StepOutput, check_actions
from pbt.base.config import check

_AUX_IS, _AUX_NOT = 0, 2


@dataclass
class SignalGameConfig:
    """The signalling game's size, payoffs and Other-Play (rules: `envs.signal_game`)."""

    rounds: int = 2
    """Rounds per game (>= 1); round r's sender is seat r mod 2, so a game has 2 x rounds moves."""
    num_cards: int = 3
    """Card values K (2-16): the sender's private card is uniform over them every round."""
    num_signals: Optional[int] = None
    """Arbitrary signals M (1-8), free to send and meaningless until a code gives them a
    meaning; null = num_cards (enough for a bijective code)."""
    guess_reward: int = 4
    """Points for a right guess (>= 1). max_score = rounds x guess_reward."""
    reveal_cost: int = 1
    """Points the grounded reveal move costs (0 <= cost < guess_reward, so revealing still
    pays); with the defaults a code is worth 4 a round, the reveal 3."""
    other_play: bool = False
    """Other-Play: every game, per seat, a uniformly random relabelling of the arbitrary
    signals in that seat's observations and moves."""

    def __post_init__(self) -> None:
        check(1 <= self.rounds <= 32, "rounds", f"must be in 1..32, got {self.rounds}")
        check(2 <= self.num_cards <= 16, "num_cards", f"must be in 2..16, got {self.num_cards}")
        if self.num_signals is None:
            self.num_signals = self.num_cards
        check(1 <= self.num_signals <= 8, "num_signals",
              f"must be in 1..8 (or null = num_cards), got {self.num_signals}")
        check(self.guess_reward >= 1, "guess_reward", f"must be >= 1, got {self.guess_reward}")
        check(0 <= self.reveal_cost < self.guess_reward, "reveal_cost",
              f"must be in [0, guess_reward = {self.guess_reward}), got {self.reveal_cost}")


def signal_layout(cfg: SignalGameConfig) -> dict[str, slice]:
    """Section name -> slice of a seat's observation (the module docstring's table)."""
    K, M, R = cfg.num_cards, int(cfg.num_signals or cfg.num_cards), cfg.rounds
    sizes = {"move": 2 * R, "role": 2, "card": K, "signal": M + 1, "revealed": K,
             "last_actor": 2, "last_move": M + 1 + K, "prev_outcome": 2}
    out, start = {}, 0
    for name, n in sizes.items():
        out[name] = slice(start, start + n)
        start += n
    return out


class SignalGameVecEnv:
    """N independent signalling games stepped together (see the module docstring).

    Attributes (those of `envs.vec_env.VecEnv`): ``num_games``, ``obs_dim`` (D),
    ``num_moves`` (M + 1 + K), ``num_actions`` (A = num_moves + 1), ``noop`` (A - 1),
    ``hand_size`` (H = K aux slots), ``num_colors`` (C = M, the Other-Play permutation
    length), ``max_score`` (rounds x guess_reward), ``game_seeds`` ([N] seed of each
    slot's card generator); also ``num_cards``, ``num_signals``, ``rounds``,
    ``sections`` (`signal_layout`).
    """

    def __init__(self, cfg: SignalGameConfig, num_games: int, seed: int):
        if not isinstance(cfg, SignalGameConfig):
            raise TypeError(f"SignalGameVecEnv: cfg must be a SignalGameConfig, got {type(cfg).__name__}")
        if isinstance(num_games, bool) or not isinstance(num_games, (int, np.integer)) \
                or num_games < 1:
            raise ValueError(f"SignalGameVecEnv: num_games must be an int >= 1, got {num_games!r}")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"SignalGameVecEnv: seed must be an int >= 0, got {seed!r}")
        self.cfg = cfg
        self.num_games = N = int(num_games)
        self.num_cards = K = cfg.num_cards
        self.num_signals = M = int(cfg.num_signals or K)
        self.rounds = cfg.rounds
        self.num_moves = M + 1 + K
        self.num_actions = self.num_moves + 1
        self.noop = self.num_moves
        self.reveal = M
        self.hand_size = K
        self.num_colors = M
        self.max_score = cfg.rounds * cfg.guess_reward
        self.sections = signal_layout(cfg)
        self.obs_dim = self.sections["prev_outcome"].stop
        self._names = ([f"S{i + 1}" for i in range(M)] + ["V"] + [f"G{k + 1}" for k in range(K)]
                       + ["noop"])

        game_seq, op_seq = np.random.SeedSequence(int(seed)).spawn(2)
        self.game_seeds = (game_seq.generate_state(N, np.uint32) >> 1).astype(np.int64)
        self._game_rngs = [np.random.default_rng(int(s)) for s in self.game_seeds]
        self._rng = np.random.default_rng(op_seq)
        self._perms = all_permutations(M).astype(np.int64)             # [M!, M], row 0 identity
        self._inv = np.argsort(self._perms, axis=1)                     # seat-frame i -> true j

        self._t = np.zeros(N, np.int64)             # move index of the current position
        self._cards = np.zeros((N, cfg.rounds), np.int64)
        self._signal = np.full(N, -1, np.int64)     # this round's true sender move (M = reveal)
        self._last_actor = np.full(N, -1, np.int64)
        self._last_move = np.full(N, -1, np.int64)  # true-frame action index
        self._prev_right = np.full(N, -1, np.int64)  # 1 right, 0 wrong, -1 no previous round
        self._score = np.zeros(N, np.int64)
        self._perm_id = np.zeros((N, 2), np.int64)
        self._legal: np.ndarray | None = None
        self._arange = np.arange(N)
        self._closed = False

    def move_names(self) -> list[str]:
        """Names of the A actions: "S1".."SM" arbitrary signal (in the seat's own frame), "V"
        reveal the card, "G1".."GK" guess card k, "noop"."""
        return list(self._names)

    # ------------------------------------------------------------------ games

    def _new_games(self, games: np.ndarray, cards: np.ndarray | None = None) -> None:
        """Fresh games in slots `games` (ascending): cards from each slot's generator (or
        `cards` [len(games), rounds], drawing none), then the Other-Play permutations from the
        env's generator."""
        if games.size == 0:
            return
        if cards is not None:
            self._cards[games] = cards
        else:
            for g in games.tolist():
                self._cards[g] = self._game_rngs[g].integers(0, self.num_cards, size=self.rounds)
        self._t[games] = 0
        self._signal[games] = -1
        self._last_actor[games] = -1
        self._last_move[games] = -1
        self._prev_right[games] = -1
        self._score[games] = 0
        if self.cfg.other_play:
            self._perm_id[games] = self._rng.integers(0, len(self._perms), size=(games.size, 2))
        else:
            self._perm_id[games] = 0

    def _acting(self) -> np.ndarray:
        """[N] seat to move: the round's sender on move 1, the receiver on move 2."""
        sender = (self._t // 2) % 2
        return np.where(self._t % 2 == 0, sender, 1 - sender)

    # ------------------------------------------------------------------ API

    def reset(self) -> StepOutput:
        """Start a new game in every slot; reward/done/score are zero."""
        if self._closed:
            raise RuntimeError("SignalGameVecEnv.reset: the env is closed")
        return self._start(None)

    def _start(self, cards: np.ndarray | None) -> StepOutput:
        """New games in every slot (`_new_games`), and their first observations."""
        N = self.num_games
        self._new_games(self._arange, cards=cards)
        return self._output(np.zeros(N, np.float32), np.zeros(N, bool), np.zeros(N, np.int32),
                            self._perms[self._perm_id].astype(np.int8))

    def reset_with_cards(self, cards: np.ndarray) -> StepOutput:
        """Start a new game in every slot with the given cards instead of drawn ones, for exact
        enumeration (`pbt.signal_exact`): ``cards`` [N, rounds] ints in [0, num_cards), row g
        the cards of slot g's rounds. The slots' card generators are not advanced (games that
        `step` starts later draw as they would have); with Other-Play on, the permutations are
        drawn as in `reset`. Raises ValueError on a wrong shape or an out-of-range card."""
        c = np.asarray(cards)
        if c.shape != (self.num_games, self.rounds) or not np.issubdtype(c.dtype, np.integer):
            raise ValueError(f"SignalGameVecEnv.reset_with_cards: cards must be an int array of "
                             f"shape [{self.num_games}, {self.rounds}], got {c.dtype} {list(c.shape)}")
        if c.size and (c.min() < 0 or c.max() >= self.num_cards):
            raise ValueError(f"SignalGameVecEnv.reset_with_cards: cards must be in "
                             f"[0, {self.num_cards}), got values in [{c.min()}, {c.max()}]")
        if self._closed:
            raise RuntimeError("SignalGameVecEnv.reset_with_cards: the env is closed")
        return self._start(c.astype(np.int64))

    def step(self, actions: np.ndarray) -> StepOutput:
        """Apply one move in every game.

        ``actions``: [N, 2] integer array, each seat's choice in its own frame;
        the acting seat gives a legal move, the other seat the no-op. Raises
        `IllegalActionError` (game, seat, action and legal moves named) or
        ValueError / TypeError for a wrong shape or dtype.
        """
        if self._closed:
            raise RuntimeError("SignalGameVecEnv.step: the env is closed")
        if self._legal is None:
            raise RuntimeError("SignalGameVecEnv.step: call reset() first")
        N, M, ar = self.num_games, self.num_signals, self._arange
        act = self._check_actions(actions)
        acting = self._acting()
        chosen = act[ar, acting]
        ok = self._legal[ar, acting, chosen] & (act[ar, 1 - acting] == self.noop)
        if not ok.all():
            raise self._illegal(act, acting, int(np.flatnonzero(~ok)[0]))
        # The true-frame move: a signal in the actor's frame goes through its inverse permutation.
        is_signal = chosen < M
        true = chosen.copy()
        pid = self._perm_id[ar, acting]
        true[is_signal] = self._inv[pid[is_signal], chosen[is_signal]]

        reward = np.zeros(N, np.int64)
        send = self._t % 2 == 0
        reward[send & (true == self.reveal)] = -self.cfg.reveal_cost
        guess = ~send
        rnd = np.minimum(self._t // 2, self.rounds - 1)
        right = (true - (M + 1)) == self._cards[ar, rnd]
        reward[guess & right] = self.cfg.guess_reward
        self._signal = np.where(send, true, -1)
        self._prev_right = np.where(guess, right.astype(np.int64), self._prev_right)
        self._last_actor = acting.copy()
        self._last_move = true
        self._score += reward
        self._t += 1

        done = self._t == 2 * self.rounds
        score = np.where(done, self._score, 0).astype(np.int32)
        final_perm = self._perms[self._perm_id].astype(np.int8)
        self._new_games(np.flatnonzero(done))
        return self._output(reward.astype(np.float32), done, score, final_perm)

    def close(self) -> None:
        """Nothing to free (pure numpy); later reset/step calls raise."""
        self._closed = True
        self._legal = None

    # ------------------------------------------------------------------ internals

    def _check_actions(self, actions: np.ndarray) -> np.ndarray:
        return check_actions(actions, self.num_games, self.num_actions, "SignalGameVecEnv.step")

    def _illegal(self, act: np.ndarray, acting: np.ndarray, g: int) -> IllegalActionError:
        s = int(acting[g])
        a, other = int(act[g, s]), int(act[g, 1 - s])
        assert self._legal is not None  # step() checked reset() ran before calling this
        if other != self.noop:
            return IllegalActionError(
                f"SignalGameVecEnv.step: game {g}, seat {1 - s} is not acting and must give the "
                f"no-op (action {self.noop}), got action {other} ({self._names[other]})")
        legal = [self._names[i] for i in np.flatnonzero(self._legal[g, s])]
        return IllegalActionError(
            f"SignalGameVecEnv.step: game {g}, seat {s} (acting): illegal action {a} "
            f"({self._names[a]}, in the seat's own frame); legal moves: {legal}")

    def _output(self, reward: np.ndarray, done: np.ndarray, score: np.ndarray,
                final_perm: np.ndarray) -> StepOutput:
        """Observations, legal moves and aux targets of the current positions."""
        N, K, M, ar = self.num_games, self.num_cards, self.num_signals, self._arange
        sec = self.sections
        t = self._t
        rnd = t // 2
        sender = rnd % 2                                          # [N]
        acting = np.where(t % 2 == 0, sender, 1 - sender)
        card = self._cards[ar, rnd]                               # [N]
        perm = self._perms[self._perm_id]                         # [N, 2, M] true -> seat frame
        seat = np.arange(2)[None, :]                              # [1, 2]
        rows = np.repeat(ar, 2).reshape(N, 2)

        obs = np.zeros((N, 2, self.obs_dim), np.uint8)
        obs[ar, :, sec["move"].start + t] = 1
        is_sender = seat == sender[:, None]                       # [N, 2]
        obs[rows, seat, sec["role"].start + np.where(is_sender, 0, 1)] = 1
        obs[ar, sender, sec["card"].start + card] = 1

        def frame(move: np.ndarray) -> np.ndarray:
            """[N] true-frame action (or -1) -> [N, 2] each seat's index of it."""
            is_signal = (move >= 0) & (move < M)
            in_frame = perm[ar[:, None], seat, np.clip(move, 0, M - 1)[:, None]]
            return np.where(is_signal[:, None], in_frame, move[:, None])

        sent = self._signal >= 0
        sig_seat = frame(self._signal)                            # [N, 2]
        g = np.flatnonzero(sent)
        for s in (0, 1):
            obs[g, s, sec["signal"].start + sig_seat[g, s]] = 1
        rev = np.flatnonzero(self._signal == self.reveal)
        obs[rev, :, sec["revealed"].start + card[rev]] = 1
        moved = np.flatnonzero(self._last_actor >= 0)
        who = np.where(seat == self._last_actor[:, None], 0, 1)  # [N, 2] 0 me, 1 partner
        last_seat = frame(self._last_move)
        for s in (0, 1):
            obs[moved, s, sec["last_actor"].start + who[moved, s]] = 1
            obs[moved, s, sec["last_move"].start + last_seat[moved, s]] = 1
        had = np.flatnonzero(self._prev_right >= 0)
        obs[had, :, sec["prev_outcome"].start + 1 - self._prev_right[had]] = 1

        legal = np.zeros((N, 2, self.num_actions), bool)
        send = t % 2 == 0
        legal[ar[send], acting[send], :M + 1] = True
        legal[ar[~send], acting[~send], M + 1:M + 1 + K] = True
        legal[ar, 1 - acting, self.noop] = True

        receiver = 1 - sender
        aux = np.full((N, 2, K), _AUX_NOT, np.int8)
        aux[ar, receiver, card] = _AUX_IS
        aux_mask = np.zeros((N, 2, K), bool)
        aux_mask[ar, receiver] = True

        self._legal = legal.copy()      # callers may edit theirs; legality checks use ours
        return StepOutput(
            obs=obs, legal=legal, acting=acting.astype(np.int8), reward=reward, done=done,
            score=score, aux=aux, aux_mask=aux_mask, colour_perm=perm.astype(np.int8),
            final_colour_perm=final_perm, bombed=np.zeros(N, bool))
