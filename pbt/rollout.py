"""Rollout worker: a batched env (`envs.factory.make_vec_env`) played by the networks.

A worker holds N games. Each game slot plays a `Match` (who sits in which
seat); when a game ends its slot takes the next match of the worker's cycle
(see `pbt.schedule.Coordinator.matches`), with a random seat order for XP.
Every step, each policy's network acts for all the (game, seat) slots it
controls in one batched call, carrying one LSTM state per slot; both seats
step their LSTM every move (the non-acting seat plays the no-op), which is
what the learner replays.

Moves are written into per-game preallocated buffers (vectorised over games)
and cut into `Episode` records when a game ends. Ray-free: the Ray actor in
`pbt.ray_runtime` only wraps this object.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Literal, Sequence

import numpy as np
import torch

from agents.r2d2 import (
    ExplorationConfig,
    NetworkConfig,
    RecurrentQNet,
    per_game_epsilons,
    select_actions,
)
from envs.factory import EnvConfig, make_vec_env
from pbt.config import check
from pbt.core import Episode, EpisodeSummary, Match, RolloutStats, Snapshot


@dataclass
class RolloutConfig:
    """Rollout workers (each runs one batched env)."""

    num_workers: int = 2
    """Rollout workers (Ray actors, or objects stepped in turn in serial mode)."""
    games_per_worker: int = 64
    """Games each worker steps together (the env's batch N; acting batch is 2N slots)."""
    steps_per_call: int = 100
    """Env batch steps per rollout call (each makes one move in each of the N games). A call is
    the unit of work the coordinator hands out, and snapshots refresh between calls."""
    torch_threads: int = 1
    """Intra-op threads for acting. 1: workers are parallel across processes, not inside one."""
    device: Literal["cpu", "cuda", "auto"] = "cpu"
    """Torch device of the workers' batched networks: 'cpu', 'cuda', or 'auto' (cuda where the
    worker's process sees a CUDA device, else cpu). Under Ray a worker sees a GPU only when it
    reserves one (ray.worker_num_gpus > 0; fractions let workers share a GPU). Observations go
    to the device once per step and actions come back once per step."""

    def __post_init__(self) -> None:
        check(self.num_workers >= 1, "num_workers", f"must be >= 1, got {self.num_workers}")
        check(self.games_per_worker >= 1, "games_per_worker", f"must be >= 1, got {self.games_per_worker}")
        check(self.steps_per_call >= 1, "steps_per_call", f"must be >= 1, got {self.steps_per_call}")
        check(self.torch_threads >= 1, "torch_threads", f"must be >= 1, got {self.torch_threads}")
        check(self.device in ("cpu", "cuda", "auto"), "device",
              f"must be 'cpu', 'cuda' or 'auto', got {self.device!r}")


def acting_device(name: str | torch.device) -> torch.device:
    """The torch device of a `RolloutConfig.device` value in this process ('auto': cuda when
    torch sees a CUDA device, else cpu)."""
    if isinstance(name, torch.device):
        return name
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


class _EpisodeBuffers:
    """Per-game growing arrays: field[g, t] holds move t of game g's current episode."""

    def __init__(self, n: int, obs_dim: int, num_actions: int, hand: int, cap: int = 96):
        self.n, self.cap = n, cap
        self.shapes = {
            "obs": ((2, obs_dim), np.uint8), "legal": ((2, num_actions), np.bool_),
            "action": ((2,), np.int16), "acting": ((), np.int8), "reward": ((), np.float32),
            "aux": ((2, hand), np.int8), "aux_mask": ((2, hand), np.bool_), "logp_mu": ((), np.float32),
        }
        self.arrays = {k: np.zeros((n, cap) + s, d) for k, (s, d) in self.shapes.items()}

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
        return {k: a[g, :length].copy() for k, a in self.arrays.items()}


class RolloutWorker:
    """Plays matches with the latest snapshots it was given; see module docstring."""

    def __init__(self, worker_id: int, env_cfg: EnvConfig, net_cfg: NetworkConfig,
                 exploration: ExplorationConfig, policy_ids: Sequence[int], num_games: int,
                 seed: int, record: bool = True, device: str | torch.device = "cpu"):
        self.worker_id = worker_id
        self.record = record
        self.device = acting_device(device)
        self.env = make_vec_env(env_cfg, num_games, seed=seed)
        self.n = num_games
        self.exploration = exploration
        self.policy_ids = list(policy_ids)
        self.nets = {pid: RecurrentQNet(self.env.obs_dim, self.env.num_actions, self.env.hand_size, net_cfg)
                     for pid in self.policy_ids}
        for net in self.nets.values():
            net.to(self.device).eval()
        self.versions: dict[int, int] = {pid: -1 for pid in self.policy_ids}
        self.gen = torch.Generator(device=self.device).manual_seed(int(seed))
        self.rng = np.random.default_rng(seed)
        # one epsilon per game, shared by its two seats: [2N]; checked here once, so the
        # per-step action selection needs no check (a host-device sync on an accelerator)
        eps = np.repeat(per_game_epsilons(num_games, exploration), 2)
        if not ((eps >= 0) & (eps <= 1)).all():
            raise ValueError(f"RolloutWorker: epsilons must be in [0, 1], got [{eps.min()}, {eps.max()}]")
        self.slot_eps = torch.from_numpy(eps).float().to(self.device)
        h, c = next(iter(self.nets.values())).initial_state(2 * num_games)
        self.h, self.c = h, c  # [L, 2N, H], on the device
        # slots whose LSTM state restarts at the next step (a new game began): applied inside
        # `_act`, so on an accelerator the flags ride along with that step's observations
        self.reset = np.zeros(2 * num_games, bool)
        self._groups: tuple[np.ndarray, list[tuple[int, int, int]]] | None = None
        self._host: torch.Tensor | None = None  # pinned staging buffer (accelerators only)
        self.matches: list[Match] = []
        self.cursor = int(worker_id)  # workers start at different points of the cycle
        self.slot_policy = np.full((num_games, 2), -1, np.int64)
        self.slot_kind = ["sp"] * num_games
        self.slot_versions = np.zeros((num_games, 2), np.int64)
        self.slot_perm = np.zeros((num_games, 2, self.env.num_colors), np.int8)
        self.buf = (_EpisodeBuffers(num_games, self.env.obs_dim, self.env.num_actions, self.env.hand_size)
                    if record else None)
        self.t = np.zeros(num_games, np.int64)  # moves made in each game's current episode
        self.out = None
        self.total_steps = 0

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
            if snap.policy_id in self.nets and snap.version > self.versions[snap.policy_id]:
                self.nets[snap.policy_id].load_state_dict(snap.weights)
                self.versions[snap.policy_id] = snap.version

    def _assign(self, g: int) -> None:
        m = self.matches[self.cursor % len(self.matches)]
        self.cursor += 1
        seats = m.seats
        if m.kind == "xp" and self.rng.random() < 0.5:
            seats = (seats[1], seats[0])
        self.slot_policy[g] = seats
        self.slot_kind[g] = m.kind
        self.slot_versions[g] = [self.versions[seats[0]], self.versions[seats[1]]]
        self.reset[2 * g: 2 * g + 2] = True
        self._groups = None  # the slots' policies changed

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
    def _policy_groups(self) -> tuple[np.ndarray, list[tuple[int, int, int]]]:
        """The slots sorted by policy (stable: ascending within a policy) and each policy's
        range in that order, (policy, start, end); recomputed only after slots changed
        policy. The order travels to the device with each step's inputs (`_to_device`), so a
        policy's slots are a slice of it there and no index is copied on its own (a sync)."""
        if self._groups is None:
            flat = self.slot_policy.reshape(2 * self.n)
            order = np.argsort(flat, kind="stable").astype(np.int64)
            pids, starts, counts = np.unique(flat[order], return_index=True, return_counts=True)
            self._groups = (order, [(int(p), int(a), int(a + c))
                                    for p, a, c in zip(pids, starts, counts, strict=True)])
        return self._groups

    def _to_device(self, obs: np.ndarray, legal: np.ndarray, order: np.ndarray
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """One step's inputs on the device: obs [2N, D] float, legal [2N, A] bool, reset [2N]
        bool, slot order [2N] int64 (`_policy_groups`). On an accelerator the four travel in
        one pinned host buffer and one non-blocking copy (the previous step's `.cpu()` of its
        actions has waited for the previous copy, so the buffer is free to refill)."""
        n2, D, A = 2 * self.n, obs.shape[-1], legal.shape[-1]
        if self.device.type == "cpu":
            return (torch.from_numpy(obs.reshape(n2, D)).float(), torch.from_numpy(legal.reshape(n2, A)),
                    torch.from_numpy(self.reset), torch.from_numpy(order))
        width = D + A + 1
        head = -(-n2 * width // 8) * 8  # the order's int64 bytes start 8-aligned
        if self._host is None or self._host.numel() != head + 8 * n2:
            self._host = torch.empty(head + 8 * n2, dtype=torch.uint8, pin_memory=True)
        host = self._host.numpy()
        rows = host[:n2 * width].reshape(n2, width)
        rows[:, :D] = obs.reshape(n2, D)
        rows[:, D:D + A] = legal.reshape(n2, A)
        rows[:, D + A] = self.reset
        host[head:].view(np.int64)[:] = order
        dev = self._host.to(self.device, non_blocking=True)
        slots = dev[:n2 * width].view(n2, width)
        return (slots[:, :D].float(), slots[:, D:D + A].bool(), slots[:, D + A].bool(),
                dev[head:].view(torch.int64))

    @torch.no_grad()
    def _act(self, obs: np.ndarray, legal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """obs [N, 2, D] uint8, legal [N, 2, A] -> actions [N, 2] int64, logp_mu [N, 2].

        One transfer to the device (observations, legal masks, LSTM resets, the slots' order
        by policy) and one back (the actions and their log mu, stacked). Every slot must have
        a legal move; checked here on the host, so `select_actions` runs without its checks
        (device syncs)."""
        n2 = 2 * self.n
        no_move = ~legal.reshape(n2, -1).any(-1)
        if no_move.any():
            raise ValueError(f"legal: rows {np.flatnonzero(no_move)[:5].tolist()} have no legal move")
        order, groups = self._policy_groups()
        obs_t, legal_t, reset_t, order_t = self._to_device(obs, legal, order)
        if self.reset.any():
            fresh = reset_t[None, :, None]
            self.h, self.c = self.h.masked_fill(fresh, 0.0), self.c.masked_fill(fresh, 0.0)
            self.reset[:] = False
        if len(groups) == 1:  # one policy acts in every slot: no gather / scatter
            pid = groups[0][0]
            q, (self.h, self.c) = self.nets[pid].step(obs_t, legal_t, (self.h, self.c))
            a, lp = select_actions(q, legal_t, self.slot_eps, self.exploration, self.gen, check=False)
            out = torch.stack([a.to(torch.float32), lp])
        else:
            out = torch.empty((2, n2), dtype=torch.float32, device=self.device)
            for pid, start, end in groups:
                idx = order_t[start:end]  # this policy's slots, ascending
                q, (h, c) = self.nets[pid].step(obs_t[idx], legal_t[idx], (self.h[:, idx], self.c[:, idx]))
                self.h[:, idx] = h
                self.c[:, idx] = c
                a, lp = select_actions(q, legal_t[idx], self.slot_eps[idx], self.exploration, self.gen,
                                       check=False)
                out[0, idx] = a.to(torch.float32)  # move ids are small: exact in float32
                out[1, idx] = lp
        host = out.cpu().numpy()  # the step's one transfer back
        return host[0].astype(np.int64).reshape(self.n, 2), host[1].reshape(self.n, 2)

    def run(self, num_steps: int) -> tuple[list[Episode], RolloutStats]:
        """Step all N games `num_steps` times; return the episodes that finished."""
        if self.out is None:
            self._start()
        t0 = time.perf_counter()
        episodes: list[Episode] = []
        summaries: list[EpisodeSummary] = []  # packed into RolloutStats at the end
        rows = np.arange(self.n)
        for _ in range(num_steps):
            out = self.out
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
            for g in np.flatnonzero(nxt.done):
                g = int(g)
                ids = (int(self.slot_policy[g, 0]), int(self.slot_policy[g, 1]))
                vers = (int(self.slot_versions[g, 0]), int(self.slot_versions[g, 1]))
                length = int(self.t[g])
                if buf is not None:
                    f = buf.cut(g, length)
                    episodes.append(Episode(
                        obs=f["obs"], legal=f["legal"], action=f["action"], acting=f["acting"],
                        reward=f["reward"], aux=f["aux"], aux_mask=f["aux_mask"], logp_mu=f["logp_mu"],
                        colour_perm=self.slot_perm[g].copy(), policy_ids=ids, policy_versions=vers,
                        score=int(nxt.score[g]), kind=self.slot_kind[g], worker=self.worker_id))
                self.t[g] = 0
                summaries.append(EpisodeSummary(ids, self.slot_kind[g], int(nxt.score[g]), length,
                                                vers, self.worker_id))
                self._assign(g)
                self.slot_perm[g] = nxt.colour_perm[g]
            self.out = nxt
        steps = num_steps * self.n
        self.total_steps += steps
        stats = RolloutStats.collect(self.worker_id, steps, time.perf_counter() - t0, summaries,
                                     self.versions)
        return episodes, stats

    # ------------------------------------------------------------- evaluation
    def play_one_game_per_slot(self, seats: tuple[int, int], max_moves: int = 500) -> GameRecords:
        """Reset and play exactly one game in every slot with `seats` fixed (no seat swap).

        The same acting code as training; later games a slot starts while
        others finish are ignored. A game still running after `max_moves`
        raises (a policy stuck in a loop is a bug).
        """
        kind = "sp" if seats[0] == seats[1] else "xp"
        saved = (self.matches, self.cursor, self.rng)
        self.matches, self.cursor = [Match(tuple(seats), kind)], 0
        self.rng = _NoSwap()
        try:
            self._start()
        finally:
            self.matches, self.cursor, self.rng = saved
        n = self.n
        rows = np.arange(n)
        scores = np.zeros(n, np.int64)
        bombed = np.zeros(n, bool)
        lengths = np.zeros(n, np.int64)
        moves = np.full((n, max_moves), -1, np.int16)
        running = np.ones(n, bool)
        for step in range(max_moves):
            out = self.out
            actions, _ = self._act(out.obs, out.legal)
            taken = actions[rows, out.acting.astype(np.int64)]
            moves[running, step] = taken[running]
            nxt = self.env.step(actions)
            ended = nxt.done & running
            scores[ended] = nxt.score[ended]
            bombed[ended] = nxt.bombed[ended]
            lengths[ended] = step + 1
            running &= ~nxt.done
            # finished slots keep playing new games that are ignored; their LSTM must restart
            self.reset |= np.repeat(nxt.done, 2)
            self.out = nxt
            if not running.any():
                self.out = None  # the next run() starts from fresh games
                return GameRecords(scores, lengths, moves[:, : int(lengths.max())], bombed)
        raise RuntimeError(f"play_one_game_per_slot: {int(running.sum())} games still running after "
                           f"{max_moves} moves")


@dataclass
class GameRecords:
    """One game per slot (evaluation)."""

    scores: np.ndarray   # [N] int64 final scores
    lengths: np.ndarray  # [N] int64 moves per game
    moves: np.ndarray    # [N, T_max] int16 acting seat's move per step (own colour frame), -1 after the end
    bombed: np.ndarray   # [N] bool the game ended by losing the last life token


class _NoSwap:
    """Stand-in for the seat-order RNG during evaluation: never swaps seats."""

    def random(self) -> float:
        return 1.0
