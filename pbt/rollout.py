"""Rollout worker: a batched env (`envs.factory.make_vec_env`) played by the networks.

A worker holds N games. Each game slot plays a `Match` (who sits in which
seat); when a game ends its slot takes the next match of the worker's cycle
(see `pbt.schedule.Coordinator.matches`), with a random seat order for XP.
Acting is `pbt.policies.BatchedPolicies`: every step, each policy's network
acts for all the (game, seat) slots it controls in one batched call, carrying
one LSTM state per slot (slot 2g + s is seat s of game g); both seats step
their LSTM every move (the non-acting seat plays the no-op), which is what the
learner replays. This worker decides who plays where and records what was
played.

Moves are written into per-game preallocated buffers (vectorised over games),
one per step field of the episode table (`pbt.base.core.EPISODE_FIELDS`: names,
shapes and dtypes come from there), and cut into `Episode` records when a game
ends; a field added to the table needs only the line of `run` that fills it.
Ray-free: the Ray actor in `pbt.ray_actors` only wraps this object.
"""

from __future__ import annotations

import time
from typing import Sequence

import numpy as np
import torch

from agents.r2d2 import ExplorationConfig, NetworkConfig, RecurrentQNet, per_game_epsilons
from envs.factory import EnvConfig, make_vec_env
from envs.vec_env import StepOutput
from pbt.base.core import (
    STEP_SPECS,
    Episode,
    EpisodeKind,
    EpisodeSummary,
    Match,
    RolloutStats,
    Snapshot,
)
from pbt.policies import BatchedPolicies
from pbt.policies import acting_device as acting_device  # RolloutConfig.device's meaning
from pbt.rollout_config import RolloutConfig as RolloutConfig  # torch-free; imported here too


class _EpisodeBuffers:
    """Per-game growing arrays of the per-step Episode fields (`pbt.base.core.STEP_SPECS`):
    field[g, t] holds move t of game g's current episode. The fields, their per-step shapes
    and dtypes come from the table; the worker only fills them (`RolloutWorker.run`)."""

    def __init__(self, n: int, obs_dim: int, num_actions: int, hand: int, cap: int = 96):
        self.n, self.cap = n, cap
        sizes = {"T": 1, "D": obs_dim, "A": num_actions, "H": hand}
        # name -> (one step's shape, dtype): the spec's dims after T, e.g. obs ((2, D), uint8)
        self.shapes: dict[str, tuple[tuple[int, ...], np.dtype]] = {
            spec.name: (spec.shape(sizes)[1:], spec.dtype) for spec in STEP_SPECS}
        self.arrays: dict[str, np.ndarray] = {k: np.zeros((n, cap) + s, d) for k, (s, d) in self.shapes.items()}

    def write(self, t: np.ndarray, **fields: np.ndarray) -> None:
        """Write one move of every game at its own time index t [N] (growing when needed)."""
        if int(t.max()) >= self.cap:
            for k, (s, d) in self.shapes.items():
                self.arrays[k] = np.concatenate([self.arrays[k], np.zeros((self.n, self.cap) + s, d)], axis=1)
            self.cap *= 2
        rows = np.arange(self.n)
        for k, v in fields.items():
            self.arrays[k][rows, t] = v

    def cut(self, g: int, length: int) -> dict[str, np.ndarray]:
        """Every step field of game g's first `length` moves (copies): the keyword arguments
        of its `Episode` that have a time axis."""
        return {k: a[g, :length].copy() for k, a in self.arrays.items()}


class RolloutWorker:
    """Plays matches with the latest snapshots it was given; see module docstring."""

    def __init__(self, worker_id: int, env_cfg: EnvConfig, net_cfg: NetworkConfig,
                 exploration: ExplorationConfig, policy_ids: Sequence[int], num_games: int,
                 seed: int, record: bool = True, device: str | torch.device = "cpu",
                 greedy: Sequence[int] = ()):
        self.worker_id = worker_id
        self.record = record
        self.env = make_vec_env(env_cfg, num_games, seed=seed)
        self.n = num_games
        self.policy_ids = list(policy_ids)
        nets = {pid: RecurrentQNet(self.env.obs_dim, self.env.num_actions, self.env.hand_size, net_cfg)
                for pid in self.policy_ids}
        # one epsilon per game, shared by its two seats: [2N]
        eps = np.repeat(per_game_epsilons(num_games, exploration), 2)
        # `greedy`: scripted policies (fixed members), which never explore
        self.policies = BatchedPolicies(nets, 2 * num_games, exploration, seed, device, epsilons=eps,
                                        greedy=greedy)
        self.rng = np.random.default_rng(seed)  # XP seat orders
        self.matches: list[Match] = []
        self.cursor = int(worker_id)  # workers start at different points of the cycle
        self.slot_kind: list[EpisodeKind] = ["sp"] * num_games
        self.slot_versions = np.zeros((num_games, 2), np.int64)
        self.slot_perm = np.zeros((num_games, 2, self.env.num_colors), np.int8)
        self.buf = (_EpisodeBuffers(num_games, self.env.obs_dim, self.env.num_actions, self.env.hand_size)
                    if record else None)
        self.t = np.zeros(num_games, np.int64)  # moves made in each game's current episode
        self.out: StepOutput | None = None  # the env's latest output; None: deal new games first
        self.total_steps = 0

    # --------------------------------------------------- what the policies hold
    @property
    def device(self) -> torch.device:
        """Where the networks act."""
        return self.policies.device

    @property
    def nets(self) -> dict[int, RecurrentQNet]:
        """The network of each policy id."""
        return self.policies.nets

    @property
    def versions(self) -> dict[int, int]:
        """Snapshot version each policy's network holds (-1: none yet)."""
        return self.policies.versions

    @property
    def slot_policy(self) -> np.ndarray:
        """[N, 2] policy id in each seat of each game (a view of the policies' slots)."""
        return self.policies.slot_policy.reshape(self.n, 2)

    # ------------------------------------------------------------ assignment
    def set_matches(self, matches: Sequence[Match]) -> None:
        """Cycle for new games; games in progress finish with their current match."""
        if not matches:
            raise ValueError("RolloutWorker.set_matches: empty match list")
        for m in matches:
            for pid in m.seats:
                if pid not in self.nets:
                    raise ValueError(f"RolloutWorker: match {m} names policy {pid}; "
                                     f"this worker holds {sorted(self.nets)}")
        self.matches = list(matches)

    def set_snapshots(self, snapshots: dict[int, Snapshot] | Sequence[Snapshot]) -> None:
        items = snapshots.values() if isinstance(snapshots, dict) else snapshots
        for snap in items:
            self.policies.load(snap)

    def _assign(self, g: int) -> None:
        m = self.matches[self.cursor % len(self.matches)]
        self.cursor += 1
        seats = m.seats
        if m.kind == "xp" and self.rng.random() < 0.5:
            seats = (seats[1], seats[0])
        self.policies.assign(slice(2 * g, 2 * g + 2), seats)
        self.slot_kind[g] = m.kind
        self.slot_versions[g] = [self.versions[seats[0]], self.versions[seats[1]]]

    def _start(self) -> None:
        if not self.matches:
            raise RuntimeError("RolloutWorker.run: no matches assigned (call set_matches)")
        missing = [pid for pid, v in self.versions.items() if v < 0]
        if missing:
            raise RuntimeError(f"RolloutWorker.run: no snapshot yet for policies {missing}")
        self.out = self.env.reset()
        self.t[:] = 0
        for g in range(self.n):
            self._assign(g)
        self.slot_perm[:] = self.out.colour_perm

    # ----------------------------------------------------------------- acting
    def _act(self, obs: np.ndarray, legal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """obs [N, 2, D] uint8, legal [N, 2, A] -> actions [N, 2] int64, logp_mu [N, 2]."""
        actions, logp = self.policies.act(obs, legal)
        return actions.reshape(self.n, 2), logp.reshape(self.n, 2)

    def run(self, num_steps: int) -> tuple[list[Episode], RolloutStats]:
        """Step all N games `num_steps` times; return the episodes that finished."""
        if self.out is None:
            self._start()
        out = self.out
        assert out is not None  # dealt by _start
        t0 = time.perf_counter()
        episodes: list[Episode] = []
        summaries: list[EpisodeSummary] = []  # packed into RolloutStats at the end
        rows = np.arange(self.n)
        for _ in range(num_steps):
            actions, logp = self._act(out.obs, out.legal)
            buf = self.buf
            if buf is not None:  # before stepping: the env may reuse its output arrays
                buf.write(self.t, obs=out.obs, legal=out.legal, action=actions, acting=out.acting,
                          aux=out.aux, aux_mask=out.aux_mask,
                          logp_mu=logp[rows, out.acting.astype(np.int64)])
            nxt = self.env.step(actions)
            if buf is not None:
                buf.write(self.t, reward=nxt.reward)
            self.t += 1
            for done in np.flatnonzero(nxt.done):
                g = int(done)
                ids = (int(self.slot_policy[g, 0]), int(self.slot_policy[g, 1]))
                vers = (int(self.slot_versions[g, 0]), int(self.slot_versions[g, 1]))
                length = int(self.t[g])
                if buf is not None:
                    # the step fields as the table lists them; the per-episode ones by hand
                    episodes.append(Episode(
                        **buf.cut(g, length),
                        colour_perm=self.slot_perm[g].copy(), policy_ids=ids, policy_versions=vers,
                        score=int(nxt.score[g]), kind=self.slot_kind[g], worker=self.worker_id))
                self.t[g] = 0
                summaries.append(EpisodeSummary(ids, self.slot_kind[g], int(nxt.score[g]), length,
                                                vers, self.worker_id))
                self._assign(g)
                self.slot_perm[g] = nxt.colour_perm[g]
            self.out = out = nxt
        steps = num_steps * self.n
        self.total_steps += steps
        stats = RolloutStats.collect(self.worker_id, steps, time.perf_counter() - t0, summaries,
                                     self.versions)
        return episodes, stats
