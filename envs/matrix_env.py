"""A one-shot cooperative matrix game behind the `VecEnv` interface (docs/matrix_env.md).

`MatrixVecEnv` steps N games together with exactly the conventions of
`envs.hanabi.HanabiVecEnv` and `envs.signal_game.SignalGameVecEnv` (``[N, 2, D]``
uint8 observations of both seats, ``[N, 2, A]`` legal masks with the no-op at
``A - 1`` for the waiting seat, auto-reset), so the whole system runs on it
unchanged; `envs.factory.make_vec_env` picks it for ``game: matrix``.

Rules. A game is two moves. Move 0: seat 0 (the row player) picks a row
r of the payoff matrix. Move 1: seat 1 (the column player), which does not see
r, picks a column c. Both get ``payoff[r][c]`` (the reward of move 1) and the
game ends. The default matrix is the repo's Figure 4 matrix
(`configs/matrix_game.yaml`) times 5, in integers because the env's score is
int32:

    c1 c2 c3
    r1  5  0  0      SP optima (r1,c1), (r2,c1), (r3,c2), (r4,c3), all worth 5.
    r2  5  0  0      c1 is the common best response of rows r1 and r2: the BR class
    r3  0  5  3      of size 2 that TrajeDi needs (docs/matrix_env.md, the eq. 7
    r4  0  3  5      analysis). The 3s pull independent learners into the block.

Observation of seat s (D = 4): ``move`` one-hot of the move index (2 bits),
``seat`` one-hot of s (2 bits). Nothing about the partner's move: the column
player decides blind, as in a matrix game.

Actions (A = m + k + 1 for an m x k matrix): rows ``S1..Sm`` (indices 0..m-1;
"S" because the analysis groups moves by letter and a row is the move the
partner must guess), columns ``G1..Gk`` (m..m+k-1), ``noop`` (m+k). Seat 0's
legal moves at move 0 are the rows, seat 1's at move 1 the columns; the waiting
seat has only the no-op. There are no aux targets (H = 1 slot, mask always
False) and no Other-Play symmetry (C = 1; ``other_play`` must stay False).

Nothing is random: ``seed`` only sets ``game_seeds`` (as the other envs report
them). `bombed` is always False. This module imports neither torch nor ray.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from envs.vec_env import IllegalActionError, StepOutput, check_actions
from pbt.base.config import check

DEFAULT_PAYOFF = [[5, 0, 0], [5, 0, 0], [0, 5, 3], [0, 3, 5]]


@dataclass
class MatrixEnvConfig:
    """The matrix game's payoffs (rules: `envs.matrix_env`, docs/matrix_env.md)."""

    payoff: list[list[int]] = field(default_factory=lambda: [list(r) for r in DEFAULT_PAYOFF])
    """Payoff matrix, rows = seat 0's moves, columns = seat 1's: 2-8 rows of 2-8 integers in
    [-100, 100], largest entry >= 1 (it is max_score). The default is the repo's Figure 4
    matrix (configs/matrix_game.yaml) times 5."""
    other_play: bool = False
    """Must be False: the game has no label symmetry the env relabels (the key exists because
    every game's config has it; evaluation sets it to False)."""

    def __post_init__(self) -> None:
        p = self.payoff
        ok = isinstance(p, list) and 2 <= len(p) <= 8 and all(
            isinstance(r, list) and 2 <= len(r) <= 8 and len(r) == len(p[0]) for r in p)
        check(ok, "payoff", f"must be a list of 2-8 rows of 2-8 numbers each, all rows of one "
                            f"length, got {p!r}")
        flat = [x for r in p for x in r]
        check(all(isinstance(x, int) and not isinstance(x, bool) and -100 <= x <= 100 for x in flat),
              "payoff", f"entries must be integers in [-100, 100] (the score is int32), got {p!r}")
        check(max(flat) >= 1, "payoff", f"the largest entry must be >= 1, got {max(flat)}")
        check(not self.other_play, "other_play", "must be false: the matrix game has no "
                                                 "symmetry the env relabels")


class MatrixVecEnv:
    """N one-shot matrix games stepped together (see the module docstring).

    Attributes (those of `envs.vec_env.VecEnv`): ``num_games``, ``obs_dim`` (4),
    ``num_actions`` (rows + columns + 1), ``noop``, ``hand_size`` (1), ``num_colors`` (1),
    ``max_score`` (the largest payoff), ``game_seeds``; also ``payoff`` ([m, k] int64),
    ``num_rows``, ``num_cols``.
    """

    def __init__(self, cfg: MatrixEnvConfig, num_games: int, seed: int):
        if not isinstance(cfg, MatrixEnvConfig):
            raise TypeError(f"MatrixVecEnv: cfg must be a MatrixEnvConfig, got {type(cfg).__name__}")
        if isinstance(num_games, bool) or not isinstance(num_games, (int, np.integer)) \
                or num_games < 1:
            raise ValueError(f"MatrixVecEnv: num_games must be an int >= 1, got {num_games!r}")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"MatrixVecEnv: seed must be an int >= 0, got {seed!r}")
        self.cfg = cfg
        self.payoff = np.array(cfg.payoff, np.int64)              # [m, k]
        self.num_rows, self.num_cols = m, k = self.payoff.shape
        self.num_games = N = int(num_games)
        self.num_actions = m + k + 1
        self.noop = m + k
        self.obs_dim = 4
        self.hand_size = 1
        self.num_colors = 1
        self.max_score = int(self.payoff.max())
        self.game_seeds = (np.random.SeedSequence(int(seed)).generate_state(N, np.uint32) >> 1
                           ).astype(np.int64)
        self._names = [f"S{r + 1}" for r in range(m)] + [f"G{c + 1}" for c in range(k)] + ["noop"]
        self._t = np.zeros(N, np.int64)       # move index: 0 row move, 1 column move
        self._row = np.full(N, -1, np.int64)  # the row chosen at move 0
        self._legal: np.ndarray | None = None
        self._ar = np.arange(N)
        self._closed = False

    def move_names(self) -> list[str]:
        """Names of the A actions: "S1".."Sm" the rows, "G1".."Gk" the columns, "noop"."""
        return list(self._names)

    def reset(self) -> StepOutput:
        """Start a new game in every slot; reward/done/score are zero."""
        if self._closed:
            raise RuntimeError("MatrixVecEnv.reset: the env is closed")
        self._t[:] = 0
        self._row[:] = -1
        N = self.num_games
        return self._output(np.zeros(N, np.float32), np.zeros(N, bool), np.zeros(N, np.int32))

    def step(self, actions: np.ndarray) -> StepOutput:
        """Apply one move in every game: ``actions`` [N, 2], the acting seat a legal move, the
        other seat the no-op. Raises `IllegalActionError` (game, seat, move, legal moves named)
        or ValueError / TypeError for a wrong shape or dtype."""
        if self._closed:
            raise RuntimeError("MatrixVecEnv.step: the env is closed")
        if self._legal is None:
            raise RuntimeError("MatrixVecEnv.step: call reset() first")
        act = check_actions(actions, self.num_games, self.num_actions, "MatrixVecEnv.step")
        ar, m = self._ar, self.num_rows
        acting = self._t                                           # seat t moves at move t
        chosen = act[ar, acting]
        ok = self._legal[ar, acting, chosen] & (act[ar, 1 - acting] == self.noop)
        if not ok.all():
            raise self._illegal(act, acting, int(np.flatnonzero(~ok)[0]))
        col_move = self._t == 1
        reward = np.zeros(self.num_games, np.int64)
        reward[col_move] = self.payoff[self._row[col_move], chosen[col_move] - m]
        self._row = np.where(col_move, -1, chosen)
        done = col_move
        self._t = np.where(done, 0, self._t + 1)                  # auto-reset: a new game
        score = np.where(done, reward, 0).astype(np.int32)
        return self._output(reward.astype(np.float32), done, score)

    def close(self) -> None:
        """Nothing to free (pure numpy); later reset/step calls raise."""
        self._closed = True
        self._legal = None

    def _illegal(self, act: np.ndarray, acting: np.ndarray, g: int) -> IllegalActionError:
        s = int(acting[g])
        a, other = int(act[g, s]), int(act[g, 1 - s])
        assert self._legal is not None
        if other != self.noop:
            return IllegalActionError(
                f"MatrixVecEnv.step: game {g}, seat {1 - s} is not acting and must give the "
                f"no-op (action {self.noop}), got action {other} ({self._names[other]})")
        legal = [self._names[i] for i in np.flatnonzero(self._legal[g, s])]
        return IllegalActionError(f"MatrixVecEnv.step: game {g}, seat {s} (acting): illegal "
                                  f"action {a} ({self._names[a]}); legal moves: {legal}")

    def _output(self, reward: np.ndarray, done: np.ndarray, score: np.ndarray) -> StepOutput:
        N, m, k, ar = self.num_games, self.num_rows, self.num_cols, self._ar
        t = self._t
        obs = np.zeros((N, 2, self.obs_dim), np.uint8)
        obs[ar, :, t] = 1                                          # move index, both seats
        obs[:, 0, 2] = 1                                           # seat one-hot
        obs[:, 1, 3] = 1
        legal = np.zeros((N, 2, self.num_actions), bool)
        row_move = t == 0
        legal[ar[row_move], 0, :m] = True
        legal[ar[~row_move], 1, m:m + k] = True
        legal[ar, 1 - t, self.noop] = True
        self._legal = legal.copy()      # callers may edit theirs; legality checks use ours
        perm = np.zeros((N, 2, 1), np.int8)
        return StepOutput(
            obs=obs, legal=legal, acting=t.astype(np.int8), reward=reward, done=done,
            score=score, aux=np.full((N, 2, 1), 2, np.int8), aux_mask=np.zeros((N, 2, 1), bool),
            colour_perm=perm, final_colour_perm=perm.copy(), bombed=np.zeros(N, bool))
