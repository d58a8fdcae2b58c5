"""One wiring point: every Ray-free object of a run is made here.

The serial runner and the Ray actors both call these factories, so the two
runtimes cannot drift apart: the Ray layer only decides where each object
lives.
"""

from __future__ import annotations

import dataclasses
import hashlib
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from agents.learner import R2D2Learner
from agents.r2d2 import RecurrentQNet
from envs.factory import make_vec_env
from pbt.base.core import Batch, Episode, EpisodeBatch, EpisodeKind
from pbt.base.core import SampleKey as SampleKey  # where callers import them from
from pbt.base.core import sample_key as sample_key
from pbt.pool_config import PoolConfig
from pbt.rollout import RolloutWorker
from pbt.schedule import batch_plan
from replay.prioritized import PrioritizedEpisodeReplay


def derive_seed(base: int, *keys: Any) -> int:
    """A 31-bit seed for a component, stable across runs and Python versions."""
    text = ":".join([str(base), *map(str, keys)])
    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:4], "little") & 0x7FFFFFFF


@dataclass(frozen=True)
class EnvDims:
    obs_dim: int
    num_actions: int
    hand_size: int
    num_colors: int
    max_score: int


def env_dims(cfg: PoolConfig) -> EnvDims:
    env = make_vec_env(cfg, 1, seed=0)
    dims = EnvDims(env.obs_dim, env.num_actions, env.hand_size, env.num_colors, env.max_score)
    env.close()
    return dims




class PolicyBuffers:
    """A policy's SP buffer and (when it trains on XP) its XP buffer: two `PrioritizedEpisodeReplay`s.

    Whether it has an XP buffer is `pbt.schedule.batch_plan`'s decision. XP games of a policy
    that has none (a member under `population.member_xp: false`, a fixed member) are not stored
    for it: `add` and `add_batch` skip them (its partner's buffer keeps them)."""

    def __init__(self, policy_id: int, cfg: PoolConfig, seed: int):
        self.policy_id = policy_id
        plan = batch_plan(cfg.population, policy_id, cfg.learner.batch_size, cfg.xp_batch_size)
        self.sp = PrioritizedEpisodeReplay(cfg.replay, derive_seed(seed, "sp"), kind="sp", owner=policy_id)
        self.xp = (PrioritizedEpisodeReplay(cfg.replay, derive_seed(seed, "xp"), kind="xp", owner=policy_id)
                   if plan.trains_on_xp else None)
        self.sp_batch = plan.sp
        self.xp_batch = plan.xp
        self.episodes_by_worker: dict[int, int] = {}
        self.xp_partners: dict[int, int] = {}

    def buffer(self, kind: EpisodeKind) -> PrioritizedEpisodeReplay:
        buf = self.sp if kind == "sp" else self.xp
        if buf is None:
            raise ValueError(f"policy {self.policy_id} has no {kind} buffer")
        return buf

    def add(self, episodes: list[Episode], owned: bool = True) -> None:
        """Store episodes; `owned`: their arrays are fresh and not used elsewhere (no copy)."""
        kept = [ep for ep in episodes if not (ep.kind == "xp" and self.xp is None)]
        by_kind: dict[EpisodeKind, list[Episode]] = {}
        for ep in kept:  # (an xp episode is skipped: this policy does not train on XP)
            by_kind.setdefault(ep.kind, []).append(ep)
        # One sum-tree update per buffer (`add_many`: bit-identical to adding one by one; the
        # SP and XP buffers are independent, so their order between each other is irrelevant).
        for kind, group in by_kind.items():
            self.buffer(kind).add_many(group, copy=not owned)
        for ep in kept:
            self.episodes_by_worker[ep.worker] = self.episodes_by_worker.get(ep.worker, 0) + 1
            if ep.kind == "xp":
                partner = ep.policy_ids[1] if ep.policy_ids[0] == self.policy_id else ep.policy_ids[0]
                self.xp_partners[partner] = self.xp_partners.get(partner, 0) + 1

    def add_batch(self, batch: EpisodeBatch, owned: bool = False) -> None:
        """Store a packed batch of one kind; unless `owned`, its arrays are copied once (Ray
        hands over read-only views into its object store, which the buffer must not pin)."""
        kind: EpisodeKind = "xp" if bool(batch.is_xp[0]) else "sp"
        if kind == "xp" and self.xp is None:
            return  # this policy does not train on XP (see the class docstring)
        self.buffer(kind).add_batch(batch, copy=not owned)
        for w, c in zip(*np.unique(batch.worker, return_counts=True), strict=True):
            self.episodes_by_worker[int(w)] = self.episodes_by_worker.get(int(w), 0) + int(c)
        if kind == "xp":
            ids = batch.policy_ids
            partners = np.where(ids[:, 0] == self.policy_id, ids[:, 1], ids[:, 0])
            for p, c in zip(*np.unique(partners, return_counts=True), strict=True):
                self.xp_partners[int(p)] = self.xp_partners.get(int(p), 0) + int(c)

    def sample(self) -> tuple[Batch, Batch | None] | None:
        """(SP batch, XP batch or None where the policy has no XP buffer); None while a buffer
        holds fewer episodes than its batch, or only forgotten ones (`forget_after`), and then
        nothing is drawn (`core.Replay.sample`). A fixed member (batch 0, never updated) gets
        None too. (A batch is drawn with replacement, so a few drawable episodes fill one.)"""
        if (self.sp_batch < 1 or len(self.sp) < self.sp_batch or not self.sp.drawable
                or (self.xp is not None and (len(self.xp) < self.xp_batch or not self.xp.drawable))):
            return None
        sp = self.sp.sample(self.sp_batch)
        xp = self.xp.sample(self.xp_batch) if self.xp is not None else None
        return sp, xp

    def update_priorities(self, sp: SampleKey, sp_prio: np.ndarray, xp: SampleKey | None,
                          xp_prio: np.ndarray | None) -> None:
        """New priorities of sampled episodes, addressed by `sample_key(batch)` (slots and
        generations only: the batch's arrays need not travel back to the replay)."""
        self.sp.update_priorities(sp[0], sp_prio, sp[1])
        if xp is not None and self.xp is not None and xp_prio is not None:
            self.xp.update_priorities(xp[0], xp_prio, xp[1])

    def forget_after(self, version: int) -> int:
        """Priority 0 (never drawn again until overwritten) for the held SP and XP episodes in
        which this policy played only snapshots newer than `version`: the repairing guard's
        `replay_on_restore: forget`, called when the policy is restored to the snapshot of that
        version (docs/design.md §11). Returns how many drawable episodes were forgotten."""
        return sum(buf.forget(buf.played_after(self.policy_id, int(version)))
                   for buf in (self.sp, self.xp) if buf is not None)

    def counts(self) -> dict[str, int]:
        out = {"sp_added": self.sp.num_added, "sp_size": len(self.sp)}
        if self.xp is not None:
            out.update(xp_added=self.xp.num_added, xp_size=len(self.xp))
        return out

    def state_dict(self) -> dict[str, Any]:
        state = {f"sp/{k}": v for k, v in self.sp.state_dict().items()}
        if self.xp is not None:
            state.update({f"xp/{k}": v for k, v in self.xp.state_dict().items()})
        state["episodes_by_worker"] = np.array(sorted(self.episodes_by_worker.items()), np.int64).reshape(-1, 2)
        state["xp_partners"] = np.array(sorted(self.xp_partners.items()), np.int64).reshape(-1, 2)
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.sp.load_state_dict({k[3:]: v for k, v in state.items() if k.startswith("sp/")})
        if self.xp is not None:
            self.xp.load_state_dict({k[3:]: v for k, v in state.items() if k.startswith("xp/")})
        self.episodes_by_worker = {int(a): int(b) for a, b in np.asarray(state["episodes_by_worker"])}
        self.xp_partners = {int(a): int(b) for a, b in np.asarray(state["xp_partners"])}


def make_learner(cfg: PoolConfig, policy_id: int, dims: EnvDims) -> R2D2Learner:
    """The learner of `policy_id` (the BR's learner ignores the TrajeDi term by itself). A fixed
    member's (`population.fixed_members`) holds its scripted weights and is never updated."""
    seed = derive_seed(cfg.seed, "learner", cfg.learner.seed)
    plan = batch_plan(cfg.population, policy_id, cfg.learner.batch_size, cfg.xp_batch_size)
    learner = R2D2Learner(policy_id, cfg.population.n_members, dims.obs_dim, dims.num_actions,
                          dims.hand_size, cfg.network, dataclasses.replace(cfg.learner, seed=seed),
                          batch_weights=(plan.sp_weight, plan.xp_weight))
    if not plan.learns:
        row, col = cfg.population.fixed_members[policy_id]
        weights = fixed_member_weights(learner.net, len(cfg.matrix.payoff), row, col)
        learner.net.load_state_dict(weights)
        learner.target.load_state_dict(weights)
    return learner


def fixed_member_weights(net: RecurrentQNet, num_rows: int, row: int, col: int) -> dict[str, torch.Tensor]:
    """Weights for `net` (a matrix-game network) whose greedy play is joint action (row, col),
    1-based (`PopulationConfig.fixed_members`).

    Every weight is 0 but the advantage head's bias, which is 1 at move S<row> (index row - 1)
    and at move G<col> (index num_rows + col - 1), 0 elsewhere. With zero weights the feed-forward
    layers and the LSTM output 0 whatever the input (tanh(0) = 0), so Q is that bias for every
    observation (the dueling value is 0, and its mean over the legal moves shifts all of them
    alike). The greedy move over the legal ones is then S<row> as the row player (only rows are
    legal), G<col> as the column player, the no-op while waiting: exactly the cell.
    """
    weights = {k: torch.zeros_like(v) for k, v in net.state_dict().items()}
    bias = weights["adv.bias"]  # [A]: rows S1..Sm, columns G1..Gk, no-op
    bias[row - 1] = 1.0
    bias[num_rows + col - 1] = 1.0
    return weights


def make_buffers(cfg: PoolConfig, policy_id: int) -> PolicyBuffers:
    return PolicyBuffers(policy_id, cfg, derive_seed(cfg.seed, "replay", policy_id))


def worker_seed(cfg: PoolConfig, worker_id: int, *, restart: int = 0, session: int = 0) -> int:
    """Seed of rollout worker `worker_id` (its decks, Other-Play draws and exploration noise).

    `restart` > 0: a restarted worker's fresh streams. `session`: how many times the run was
    resumed (checkpoint meta ``resumes``), so a resumed session plays new decks instead of
    replaying the first session's; session 0 (a fresh run) keeps the seeds runs always had.
    """
    if session == 0:
        return derive_seed(cfg.seed, "worker", worker_id, restart)
    return derive_seed(cfg.seed, "worker", worker_id, restart, "session", session)


def make_worker(cfg: PoolConfig, worker_id: int, *, restart: int = 0, session: int = 0) -> RolloutWorker:
    """A rollout worker; `restart` and `session` select its random streams (see `worker_seed`)."""
    return RolloutWorker(worker_id, cfg.game_config, cfg.network, cfg.exploration, cfg.population.policy_ids,
                         cfg.rollout.games_per_worker,
                         seed=worker_seed(cfg, worker_id, restart=restart, session=session),
                         device=cfg.rollout.device, greedy=sorted(cfg.population.fixed_ids))
