"""Prioritized replay of whole two-seat episodes (proportional variant, sum tree).

One instance is one buffer; each learner owns two of them, an SP buffer and
an XP buffer, both of this class. Priorities are raw non-negative numbers
(the learner computes them, e.g. R2D2's mix of max and mean |TD| over an
episode); the buffer stores ``(p + eps) ** alpha`` and samples slot i with

    P(i) = (p_i + eps)^alpha / sum_j (p_j + eps)^alpha

and gives it the importance weight

    w_i = (N * P(i))^(-beta) / max w,   N = len(buffer),

where "max w" is, by `ReplayConfig.is_weight_norm`, the largest weight in
the batch ('batch': the batch's max weight is exactly 1) or the largest
possible weight in the buffer, that of its least likely slot ('buffer',
Schaul et al. 2016; weights <= 1, a batch may have none equal to 1).

Usage::

    sp = PrioritizedEpisodeReplay(cfg, seed=1, kind="sp", owner=0)
    slot = sp.add(episode)                       # new episodes: running max priority
    batch = sp.sample(64)                        # learner_id defaults to owner
    ...                                          # learner computes per-episode priorities
    sp.update_priorities(batch.indices, prios, batch.generations)
    sp.save("ckpt/replay_sp0.npz"); sp.load("ckpt/replay_sp0.npz")

Observations are binary (HLE's canonical encoding) and are stored bit-packed
along their last axis (`pbt.base.core.pack_obs`, 8x smaller: they were ~95% of an
episode's bytes); `add` packs, `add_batch` stores a worker's packed bits as
they are, and `sample` unpacks once per batch (in `collate`). Everything that
hands out episodes (`sample`, ``buf[slot]``) gives them unpacked.

Not thread-safe: one process (the learner's) adds and samples.
"""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass
from typing import Any, Literal, cast

import numpy as np

from pbt.base.config import check
from pbt.base.core import (
    EPISODE_FIELD,
    EPISODE_FIELDS,
    STEP_FIELDS,
    STEP_SPECS,
    Batch,
    Episode,
    EpisodeBatch,
    EpisodeKind,
    check_binary_obs,
    pack_obs,
    packed_width,
    unpack_obs,
)
from replay.checkpoint import StateFileError, load_state, save_state
from replay.collate import collate
from replay.sum_tree import SumTree

STATE_FORMAT = "trajedi-replay-v2"
"""v2: ``ep_obs`` holds bit-packed observations [sum T, 2, ceil(D / 8)]."""
_OLD_FORMATS = {"trajedi-replay-v1": "one byte per observation bit"}

# What an Episode must be to be stored is `pbt.base.core.EPISODE_FIELDS` (ndim and dtype checked
# exactly, so that memory use is what the table says and a saved buffer restores bit for
# bit). Stored records have the same fields with obs bit-packed (still 3-d uint8, last axis
# ceil(D / 8)); per-step fields are concatenated along T in the state dict, in table order.
_COLOUR_PERM = EPISODE_FIELD["colour_perm"]


class ReplayStateError(StateFileError):
    """A replay state dict or file does not fit this buffer or is damaged."""


@dataclass
class ReplayConfig:
    """Prioritized episode replay (one buffer; SP and XP buffers share the config)."""

    capacity: int = 16384
    """Maximum number of episodes held; the oldest is overwritten first (FIFO). Memory is
    about 17 kB per 70-step Hanabi episode: 241 bytes a step, of which the bit-packed obs
    are 2 x 83 (unpacked they would be 2 x 658, ~97 kB an episode); see `stored_bytes`."""
    alpha: float = 0.9
    """Priority exponent: P(i) is proportional to (p_i + priority_eps)^alpha; 0 is uniform.
    R2D2 (Kapturowski et al. 2019) uses 0.9."""
    beta: float = 0.6
    """Importance-sampling exponent in w_i = (N P(i))^-beta, in [0, 1]; 1 fully corrects the
    non-uniform sampling. R2D2 uses 0.6."""
    priority_eps: float = 1e-6
    """Added to every raw priority (|TD|-based, >= 0) before the exponent, so no stored
    episode has probability 0."""
    initial_priority: float = 1.0
    """Raw priority the running maximum starts from (what the first episodes get)."""
    insert_with_max_priority: bool = True
    """New episodes added without a priority get the largest raw priority seen so far
    (in add or update_priorities; never below initial_priority), so each is likely to be
    replayed soon. False: they get initial_priority."""
    is_weight_norm: Literal["batch", "buffer"] = "batch"
    """Divide importance weights by the largest weight in the batch ('batch') or by the
    largest weight any stored episode could get ('buffer', i.e. that of the least likely
    one; costs an O(N) pass per sample)."""
    stratified: bool = True
    """Draw one prefix sum uniformly from each of B equal segments of the total priority
    (lower variance within a batch) instead of B independent uniform draws."""
    copy_on_add: bool = True
    """Copy an episode's arrays once on add, so the buffer owns them. Needed when episodes
    arrive from Ray: deserialised arrays are read-only views that pin the object store.
    False stores the caller's arrays as they are (the caller must not modify them)."""

    def __post_init__(self) -> None:
        check(self.capacity >= 1, "capacity", f"must be >= 1 episode, got {self.capacity}")
        check(np.isfinite(self.alpha) and self.alpha >= 0, "alpha",
              f"must be finite and >= 0, got {self.alpha}")
        check(0.0 <= self.beta <= 1.0, "beta", f"must be in [0, 1], got {self.beta}")
        check(np.isfinite(self.priority_eps) and self.priority_eps > 0, "priority_eps",
              f"must be finite and > 0, got {self.priority_eps}")
        check(np.isfinite(self.initial_priority) and self.initial_priority > 0,
              "initial_priority", f"must be finite and > 0, got {self.initial_priority}")
        check(self.is_weight_norm in ("batch", "buffer"), "is_weight_norm",
              f"must be 'batch' or 'buffer', got {self.is_weight_norm!r}")


def _check_raw_priorities(priorities: Any, n: int, name: str) -> np.ndarray:
    p = np.asarray(priorities, dtype=np.float64)
    if p.shape != (n,):
        raise ValueError(f"{name}: expected shape ({n},) (one per index), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{name}: must be finite, got NaN/inf at positions "
                         f"{np.flatnonzero(~np.isfinite(p))[:5].tolist()}")
    if np.any(p < 0):
        raise ValueError(f"{name}: must be >= 0 (raw |TD|-style priorities), got "
                         f"{p[p < 0][:5].tolist()}")
    return p


def _stored_episodes(steps: dict[str, np.ndarray], lengths: np.ndarray, colour_perm: np.ndarray,
                     policy_ids: np.ndarray, policy_versions: np.ndarray, score: np.ndarray,
                     kind: np.ndarray, worker: np.ndarray) -> list[Episode]:
    """Stored records (obs packed) of episodes concatenated along time; arrays are views."""
    bounds = np.concatenate([[0], np.cumsum(lengths)])
    out = []
    for i in range(lengths.shape[0]):
        a, b = int(bounds[i]), int(bounds[i + 1])
        out.append(Episode(
            **{name: arr[a:b] for name, arr in steps.items()}, colour_perm=colour_perm[i],
            policy_ids=(int(policy_ids[i, 0]), int(policy_ids[i, 1])),
            policy_versions=(int(policy_versions[i, 0]), int(policy_versions[i, 1])),
            # kind holds 'sp' / 'xp': from is_xp, or a state file's ep_kind written by state_dict
            score=int(score[i]), kind=cast(EpisodeKind, str(kind[i])), worker=int(worker[i])))
    return out


def _episodes_from_state(need: Any, size: int, cap: int, obs_dim: int) -> list[Episode | None]:
    """Rebuild slots 0..size-1 from the concatenated ``ep_*`` arrays (views, no copy)."""
    lengths = np.asarray(need("ep_length"), dtype=np.int64)
    if lengths.shape != (size,) or (size and lengths.min() < 1):
        raise ReplayStateError(f"replay state: ep_length must be ({size},) positive ints, "
                               f"got shape {lengths.shape}")
    total = int(lengths.sum())
    steps = {}
    for spec in STEP_SPECS:
        arr = np.asarray(need(f"ep_{spec.name}"))
        if arr.ndim != spec.ndim or arr.shape[0] != total or arr.dtype != spec.dtype:
            raise ReplayStateError(f"replay state: ep_{spec.name} has shape {arr.shape} dtype "
                                   f"{arr.dtype}; expected {spec.ndim} dims, {total} steps, {spec.dtype}")
        steps[spec.name] = arr
    if size and steps["obs"].shape[1:] != (2, packed_width(obs_dim)):
        raise ReplayStateError(f"replay state: ep_obs has shape {steps['obs'].shape}; bit-packed "
                               f"obs of D = {obs_dim} need [{total}, 2, {packed_width(obs_dim)}]")
    per_ep = {k: np.asarray(need(f"ep_{k}")) for k in
              ("colour_perm", "policy_ids", "policy_versions", "score", "worker", "kind")}
    for k, v in per_ep.items():
        if v.shape[:1] != (size,):
            raise ReplayStateError(f"replay state: ep_{k} has {v.shape[:1]} entries, expected {size}")
    cp = _COLOUR_PERM
    if per_ep["colour_perm"].dtype != cp.dtype or per_ep["colour_perm"].ndim != 1 + cp.ndim:
        raise ReplayStateError(f"replay state: ep_colour_perm must be {cp.describe('N')}, got "
                               f"{per_ep['colour_perm'].shape} {per_ep['colour_perm'].dtype}")
    episodes: list[Episode | None] = [None] * cap
    episodes[:size] = _stored_episodes(steps, lengths, **per_ep)
    return episodes


def _check_batch_steps(batch: EpisodeBatch, total: int) -> int:
    """Check `batch.steps` against `STEP_SPECS` (obs bit-packed); returns obs_dim."""
    D = batch.obs_dim
    if isinstance(D, bool) or not isinstance(D, (int, np.integer)) or D < 1:
        raise ValueError(f"add_batch: obs_dim must be a positive int, got {D!r}")
    D = int(D)
    for spec in STEP_SPECS:
        name, ndim = spec.name, spec.ndim
        arr = batch.steps.get(name)
        if not isinstance(arr, np.ndarray) or arr.ndim != ndim or arr.dtype != spec.dtype:
            raise ValueError(f"add_batch: steps[{name!r}] must be a {ndim}-d {spec.dtype} array, "
                             f"got {getattr(arr, 'shape', None)} {getattr(arr, 'dtype', type(arr).__name__)}")
        if arr.shape[0] != total or (ndim >= 2 and arr.shape[1] != 2):
            raise ValueError(f"add_batch: steps[{name!r}] has shape {arr.shape}; expected "
                             f"[{total} (sum of lengths){', 2' if ndim >= 2 else ''}, ...]")
    bits = batch.steps["obs"]
    if bits.shape[2] != packed_width(D):
        raise ValueError(f"add_batch: steps['obs'] must be bit-packed, [{total}, 2, "
                         f"{packed_width(D)}] for obs_dim {D}; got {bits.shape}")
    if D % 8 and np.any(bits[:, :, -1] & np.uint8((1 << (8 - D % 8)) - 1)):
        raise ValueError(f"add_batch: steps['obs'] has bits set past obs_dim {D} (not "
                         "EpisodeBatch.pack output, or the wrong obs_dim)")
    return D


class PrioritizedEpisodeReplay:
    """Proportional prioritized replay of whole `Episode`s (both seats, variable length).

    Args:
        cfg: the buffer's `ReplayConfig`.
        seed: seeds the buffer's own numpy Generator (PCG64), used only for sampling.
        kind: if given, `add` refuses episodes of the other kind (an SP buffer takes 'sp').
        owner: if given, `add` refuses episodes where this policy controlled no seat, and
            `sample` uses it as the default learner_id.
    """

    def __init__(self, cfg: ReplayConfig, seed: int, *, kind: EpisodeKind | None = None,
                 owner: int | None = None):
        if not isinstance(cfg, ReplayConfig):
            raise TypeError(f"PrioritizedEpisodeReplay: cfg must be a ReplayConfig, got {type(cfg).__name__}")
        if kind not in (None, "sp", "xp"):
            raise ValueError(f"PrioritizedEpisodeReplay: kind must be 'sp', 'xp' or None, got {kind!r}")
        self.cfg = cfg
        self.kind = kind
        self.owner = owner
        self._rng = np.random.Generator(np.random.PCG64(seed))
        self._tree = SumTree(cfg.capacity)
        self._episodes: list[Episode | None] = [None] * cfg.capacity
        self._generation = np.zeros(cfg.capacity, dtype=np.int64)  # [capacity] writes per slot
        self._dims: tuple[int, int, int, int] | None = None          # (D, A, H, C) of stored episodes
        self._ptr = 0
        self._size = 0
        self._max_priority = float(cfg.initial_priority)
        self.num_added = 0
        """Episodes ever added (including overwritten ones)."""
        self.num_sampled = 0
        """Episodes ever drawn (sum of batch sizes), so num_sampled / num_added is the replay ratio."""

    # ------------------------------------------------------------------ basic access

    def __len__(self) -> int:
        return self._size

    def _held(self) -> list[Episode]:
        """The episodes of slots 0..len-1 (a list copy); none of these slots is empty: slots
        fill in order from 0 and are only ever overwritten."""
        return cast("list[Episode]", self._episodes[: self._size])

    def __getitem__(self, slot: int) -> Episode:
        """The episode stored in `slot` (0 <= slot < len), obs unpacked to [T, 2, D] (a new
        array); its other arrays are the stored ones and must not be modified."""
        if not 0 <= slot < self._size:
            raise IndexError(f"slot {slot} out of range [0, {self._size})")
        ep = self._episodes[slot]
        assert ep is not None and self._dims is not None
        return dataclasses.replace(ep, obs=unpack_obs(ep.obs, self._dims[0]))

    def stored_bytes(self) -> dict[str, int]:
        """Bytes of the arrays held for slots 0..len-1, by field ('obs' is bit-packed), and
        'total'. Counts each episode's own arrays (views into a batch by their own size)."""
        fields = tuple(f.name for f in EPISODE_FIELDS)
        out = dict.fromkeys(fields, 0)
        for ep in self._episodes[: self._size]:
            for k in fields:
                out[k] += getattr(ep, k).nbytes
        out["total"] = sum(out.values())
        return out

    @property
    def max_priority(self) -> float:
        """Largest raw priority seen so far (>= cfg.initial_priority)."""
        return self._max_priority

    def priorities(self) -> np.ndarray:
        """[len] float64: stored (p + eps)^alpha of slots 0..len-1."""
        return self._tree.get(np.arange(self._size))

    def probabilities(self) -> np.ndarray:
        """[len] float64: sampling probability P(i) of slots 0..len-1."""
        if self._size == 0:
            return np.zeros(0)
        return self.priorities() / self._tree.total

    def generations(self, slots: np.ndarray) -> np.ndarray:
        """[B] int64: how many episodes have been written to each of `slots`."""
        return self._generation[np.asarray(slots, dtype=np.int64)]

    def stats(self) -> dict[str, float]:
        """Scalars for the logger."""
        pr = self.probabilities()
        return {
            "size": float(self._size), "num_added": float(self.num_added),
            "num_sampled": float(self.num_sampled), "max_priority": self._max_priority,
            "total_priority": self._tree.total,
            # effective sample size of P relative to N: 1 uniform, -> 1/N when peaked
            "ess_fraction": float(1.0 / (np.sum(pr ** 2) * self._size)) if self._size else 0.0,
        }

    # ------------------------------------------------------------------ add

    def _check_episode(self, ep: Episode, held: tuple[int, int, int, int] | None = None
                       ) -> tuple[int, int, int, int]:
        if not isinstance(ep, Episode):
            raise TypeError(f"add: episode must be a pbt.base.core.Episode, got {type(ep).__name__}")
        for spec in STEP_SPECS:
            name, arr = spec.name, getattr(ep, spec.name)
            if not isinstance(arr, np.ndarray):
                raise TypeError(f"add: Episode.{name} must be a numpy array, got {type(arr).__name__}")
            if arr.ndim != spec.ndim:
                raise ValueError(f"add: Episode.{name} must have {spec.ndim} dims, got shape {arr.shape}")
            if arr.dtype != spec.dtype:
                raise ValueError(f"add: Episode.{name} must have dtype {spec.dtype}, got {arr.dtype}")
        cp = ep.colour_perm
        if not isinstance(cp, np.ndarray) or cp.ndim != _COLOUR_PERM.ndim or cp.dtype != _COLOUR_PERM.dtype:
            raise ValueError(f"add: Episode.colour_perm must be a {_COLOUR_PERM.describe()} array, got "
                             f"{getattr(cp, 'shape', None)} {getattr(cp, 'dtype', type(cp).__name__)}")
        ep.validate()  # leading [T, 2] shapes, kind vs policy_ids
        if ep.kind not in ("sp", "xp"):
            raise ValueError(f"add: Episode.kind must be 'sp' or 'xp', got {ep.kind!r}")
        if ep.aux_mask.shape != ep.aux.shape:
            raise ValueError(f"add: Episode.aux_mask shape {ep.aux_mask.shape} != aux shape {ep.aux.shape}")
        if len(ep.policy_ids) != 2 or len(ep.policy_versions) != 2:
            raise ValueError(f"add: policy_ids and policy_versions must have 2 entries, got "
                             f"{ep.policy_ids}, {ep.policy_versions}")
        if np.any((ep.acting != 0) & (ep.acting != 1)):
            raise ValueError(f"add: Episode.acting must hold seats 0/1, got values {np.unique(ep.acting)}")
        check_binary_obs(ep.obs, f"add: Episode.obs (worker {ep.worker}, policies {tuple(ep.policy_ids)})")
        dims = (ep.obs.shape[2], ep.legal.shape[2], ep.aux.shape[2], cp.shape[1])
        held = self._dims if held is None else held  # add_many: the dims of its earlier episodes
        if held is not None and dims != held:
            raise ValueError(f"add: episode has (obs D, actions A, hand H, colours C) = {dims}, "
                             f"the buffer holds {held}")
        if self.kind is not None and ep.kind != self.kind:
            raise ValueError(f"add: this is a {self.kind!r} buffer, got a {ep.kind!r} episode")
        if self.owner is not None and self.owner not in tuple(ep.policy_ids):
            raise ValueError(f"add: owner {self.owner} controlled no seat of this episode "
                             f"(policy_ids {tuple(ep.policy_ids)})")
        return dims

    def add(self, episode: Episode, priority: float | None = None, *, copy: bool | None = None) -> int:
        """Store `episode` (validated) and return its slot; at capacity the oldest is overwritten.

        `priority` is a raw priority (>= 0); None gives the running max (see
        `ReplayConfig.insert_with_max_priority`). A given priority also raises the running max.
        `copy` overrides `ReplayConfig.copy_on_add` (False: the caller hands over arrays it
        will not modify, e.g. views into a batch it already copied once).
        """
        dims = self._check_episode(episode)
        if priority is None:
            raw = self._max_priority if self.cfg.insert_with_max_priority else self.cfg.initial_priority
        else:
            raw = float(_check_raw_priorities([priority], 1, "add: priority")[0])
            self._max_priority = max(self._max_priority, raw)
        slot = self._ptr
        self._episodes[slot] = self._record(episode, copy)
        self._generation[slot] += 1
        self._tree.set(np.array([slot]), np.array([(raw + self.cfg.priority_eps) ** self.cfg.alpha]))
        self._dims = dims
        self._ptr = (slot + 1) % self.cfg.capacity
        self._size = min(self._size + 1, self.cfg.capacity)
        self.num_added += 1
        return slot

    def _record(self, episode: Episode, copy: bool | None) -> Episode:
        """The stored form of a checked episode: obs bit-packed, the other arrays copied
        (`copy`, None: `ReplayConfig.copy_on_add`)."""
        do_copy = self.cfg.copy_on_add if copy is None else copy
        copies = ({f.name: getattr(episode, f.name).copy() for f in EPISODE_FIELDS if f.name != "obs"}
                  if do_copy else {})
        # Packed obs are a new array either way. Plain-int tuples, so a restored buffer
        # holds equal records.
        return dataclasses.replace(
            episode, **copies, obs=pack_obs(episode.obs),
            policy_ids=(int(episode.policy_ids[0]), int(episode.policy_ids[1])),
            policy_versions=(int(episode.policy_versions[0]), int(episode.policy_versions[1])),
            score=int(episode.score), worker=int(episode.worker))

    def add_many(self, episodes: list[Episode], *, copy: bool | None = None) -> np.ndarray:
        """`add` of each episode in turn (no priorities given), with one sum-tree update for
        all of them; returns the slots [E].

        The buffer ends bit for bit as after ``for ep in episodes: add(ep, copy=copy)``: every
        new episode gets the same raw priority (`add` without one leaves the running max as it
        is), the slots follow one another (the last of repeated slots wins, as in `add`), and
        the sum tree's internal nodes are each the same left + right of the same final leaves
        (tests/test_replay_add_many.py). One difference: every episode is checked before any is
        stored, so a bad one leaves the buffer unchanged.
        """
        E = len(episodes)
        if E == 0:
            return np.zeros(0, np.int64)
        dims = self._dims
        for ep in episodes:
            dims = self._check_episode(ep, dims)
        raw = self._max_priority if self.cfg.insert_with_max_priority else self.cfg.initial_priority
        slots = (self._ptr + np.arange(E)) % self.cfg.capacity
        for slot, ep in zip(slots.tolist(), episodes, strict=True):
            self._episodes[slot] = self._record(ep, copy)
        np.add.at(self._generation, slots, 1)
        self._tree.set(slots, np.full(E, (raw + self.cfg.priority_eps) ** self.cfg.alpha))
        self._dims = dims
        self._ptr = int((self._ptr + E) % self.cfg.capacity)
        self._size = min(self._size + E, self.cfg.capacity)
        self.num_added += E
        return slots

    def add_batch(self, batch: EpisodeBatch, *, copy: bool = True) -> np.ndarray:
        """Store every episode of a packed batch (checked once, as a whole); returns the slots.

        The vectorised form of `add` for what rollout workers send: one copy of each field
        (unless `copy` is False: the caller hands over arrays it owns and will not modify),
        one sum-tree update, and the checks of `add` done on the packed arrays. The bit-packed
        obs are stored as they are (never unpacked; `EpisodeBatch.pack` checked they were
        0/1). New episodes get the running max priority (`ReplayConfig.insert_with_max_priority`).
        """
        if not isinstance(batch, EpisodeBatch):
            raise TypeError(f"add_batch: expected a pbt.base.core.EpisodeBatch, got {type(batch).__name__}")
        E = len(batch)
        if E == 0:
            return np.zeros(0, np.int64)
        lengths = np.asarray(batch.lengths)
        total = int(lengths.sum())
        if lengths.min() < 1:
            raise ValueError("add_batch: every episode needs at least one step")
        D = _check_batch_steps(batch, total)
        cp = batch.colour_perm
        if cp.ndim != 1 + _COLOUR_PERM.ndim or cp.shape[:2] != (E, 2) or cp.dtype != _COLOUR_PERM.dtype:
            raise ValueError(f"add_batch: colour_perm must be {_COLOUR_PERM.describe(str(E))}, "
                             f"got {cp.shape} {cp.dtype}")
        acting = batch.steps["acting"]
        if np.any((acting != 0) & (acting != 1)):
            raise ValueError(f"add_batch: acting must hold seats 0/1, got values {np.unique(acting)}")
        ids = np.asarray(batch.policy_ids)
        same = ids[:, 0] == ids[:, 1]
        if np.any(same == batch.is_xp):
            raise ValueError("add_batch: 'sp' episodes need one policy in both seats and 'xp' episodes two")
        kinds = set(np.where(batch.is_xp, "xp", "sp").tolist())
        if self.kind is not None and kinds != {self.kind}:
            raise ValueError(f"add_batch: this is a {self.kind!r} buffer, got {sorted(kinds)} episodes")
        if self.owner is not None and not np.all((ids == self.owner).any(axis=1)):
            raise ValueError(f"add_batch: owner {self.owner} controlled no seat of some episodes")
        s = batch.steps
        dims = (D, s["legal"].shape[2], s["aux"].shape[2], cp.shape[2])
        if self._dims is not None and dims != self._dims:
            raise ValueError(f"add_batch: episodes have (obs D, actions A, hand H, colours C) = {dims}, "
                             f"the buffer holds {self._dims}")
        src = batch.copy() if copy else batch
        episodes = _stored_episodes(
            {k: src.steps[k] for k in STEP_FIELDS}, lengths, src.colour_perm, src.policy_ids,
            src.policy_versions, src.score, np.where(src.is_xp, "xp", "sp"), src.worker)
        raw = self._max_priority if self.cfg.insert_with_max_priority else self.cfg.initial_priority
        slots = (self._ptr + np.arange(E)) % self.cfg.capacity
        for slot, ep in zip(slots.tolist(), episodes, strict=True):
            self._episodes[slot] = ep
        np.add.at(self._generation, slots, 1)
        self._tree.set(slots, np.full(E, (raw + self.cfg.priority_eps) ** self.cfg.alpha))
        self._dims = dims
        self._ptr = int((self._ptr + E) % self.cfg.capacity)
        self._size = min(self._size + E, self.cfg.capacity)
        self.num_added += E
        return slots

    # ------------------------------------------------------------------ forgetting

    def played_after(self, policy_id: int, version: int) -> np.ndarray:
        """[k] int64 slots of the held episodes in which `policy_id` played a seat with a
        snapshot version > `version` (`Episode.policy_versions`: the oldest version of the
        seat's policy in the game, so every move of that seat came from a later snapshot)."""
        out = [slot for slot, ep in enumerate(self._held())
               if any(int(pid) == policy_id and int(v) > version
                      for pid, v in zip(ep.policy_ids, ep.policy_versions, strict=True))]
        return np.array(out, dtype=np.int64)

    def forget(self, slots: np.ndarray) -> int:
        """Priority 0 for the held episodes in `slots`: they are never drawn again, until a new
        episode overwrites the slot (the ring's order is unchanged). Returns how many were
        drawable before. The repairing guard's `replay_on_restore: forget` (docs/design.md §11)."""
        idx = np.asarray(slots, dtype=np.int64)
        if idx.size == 0:
            return 0
        if idx.min() < 0 or idx.max() >= self._size:
            raise IndexError(f"forget: slots must be in [0, {self._size}), got {idx.min()}..{idx.max()}")
        before = int(np.count_nonzero(self._tree.get(idx)))
        self._tree.set(idx, np.zeros(idx.size))
        return before

    @property
    def drawable(self) -> bool:
        """Some held episode has a priority > 0 (False when empty, or when every held one was
        forgotten and none overwritten yet). O(1): the sum tree's total."""
        return self._tree.total > 0

    # ------------------------------------------------------------------ sample

    def sample_indices(self, batch_size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Draw `batch_size` slots with replacement, proportional to priority.

        Returns ``(slots [B] int64, generations [B] int64, is_weight [B] float32)``;
        `sample` is this plus `collate`. Counts toward `num_sampled`.
        """
        if isinstance(batch_size, bool) or not isinstance(batch_size, (int, np.integer)):
            raise TypeError(f"sample: batch_size must be an int, got {batch_size!r}")
        if batch_size < 1:
            raise ValueError(f"sample: batch_size must be >= 1, got {batch_size}")
        if batch_size > self._size:
            raise ValueError(f"sample: batch_size {batch_size} > episodes stored ({self._size}); "
                             "wait for more episodes (replay warm-up)")
        B, n = int(batch_size), self._size
        total = self._tree.total
        if not total > 0:
            raise ValueError("sample: every stored episode has priority 0 (forgotten); wait for "
                             "new episodes")
        u = self._rng.random(B)  # [B] in [0, 1)
        if self.cfg.stratified:
            u = (np.arange(B) + u) / B
        slots = self._tree.find(u * total)                      # [B]
        prob = self._tree.get(slots) / total                    # [B] P(i)
        beta = self.cfg.beta
        w = (n * prob) ** (-beta)                               # [B]
        if self.cfg.is_weight_norm == "batch":
            w_max = w.max()
        else:
            w_max = (n * self._tree.min_positive(n) / total) ** (-beta)
        self.num_sampled += B
        return slots, self._generation[slots].copy(), (w / w_max).astype(np.float32)

    def sample(self, batch_size: int, learner_id: int | None = None) -> Batch:
        """Draw a padded `Batch` of `batch_size` episodes (see `sample_indices`, `collate`).

        `learner_id` picks `Batch.train_seat` (the seats it controlled); default: `owner`.
        """
        if learner_id is None:
            if self.owner is None:
                raise ValueError("sample: learner_id is required for a buffer without an owner")
            learner_id = self.owner
        slots, gens, w = self.sample_indices(batch_size)
        assert self._dims is not None
        return collate([self._episodes[s] for s in slots], learner_id, is_weight=w,
                       indices=slots, generations=gens, obs_dim=self._dims[0])

    # ------------------------------------------------------------------ priorities

    def update_priorities(self, indices: np.ndarray, priorities: np.ndarray,
                          generations: np.ndarray) -> int:
        """Set raw priorities of sampled slots; returns how many updates were applied.

        `indices` and `generations` are the batch's (`Batch.indices`,
        `Batch.generations`); an entry whose slot has been overwritten since
        it was sampled (its generation moved on) is skipped, since its
        priority belongs to an episode that is gone. A slot repeated in one
        call takes its last priority. Applied priorities raise the running max.
        """
        idx = np.asarray(indices)
        if idx.ndim != 1 or (idx.size and not np.issubdtype(idx.dtype, np.integer)):
            raise ValueError(f"update_priorities: indices must be a 1-d int array, got "
                             f"shape {idx.shape} dtype {idx.dtype}")
        idx = idx.astype(np.int64, copy=False)
        n = idx.shape[0]
        p = _check_raw_priorities(priorities, n, "update_priorities: priorities")
        gens = np.asarray(generations)
        if gens.shape != (n,) or (n and not np.issubdtype(gens.dtype, np.integer)):
            raise ValueError(f"update_priorities: generations must be ({n},) ints like indices, "
                             f"got shape {gens.shape} dtype {gens.dtype}")
        if n == 0:
            return 0
        if idx.min() < 0 or idx.max() >= self._size:
            bad = idx[(idx < 0) | (idx >= self._size)][0]
            raise ValueError(f"update_priorities: slot {int(bad)} is not a stored slot [0, {self._size})")
        current = self._generation[idx]
        if np.any(gens > current):
            raise ValueError("update_priorities: generations newer than the buffer's; "
                             "was the batch sampled from another buffer?")
        fresh = gens == current
        if not fresh.any():
            return 0
        pf = p[fresh]
        self._tree.set(idx[fresh], (pf + self.cfg.priority_eps) ** self.cfg.alpha)
        self._max_priority = max(self._max_priority, float(pf.max()))
        return int(fresh.sum())

    # ------------------------------------------------------------------ state

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue exactly: flat dict of numpy arrays and python scalars.

        Episodes in slots 0..len-1 are concatenated along time (``ep_obs``
        [sum T, 2, ceil(D / 8)] bit-packed, ``ep_legal`` [sum T, 2, A], ...;
        ``ep_length`` [N] splits them; ``dims`` holds (D, A, H, C)); the numpy
        Generator state is a JSON string. Safe for ``np.savez`` (no pickle).
        """
        eps = self._held()
        D, A, H, C = self._dims if self._dims is not None else (0, 0, 0, 0)
        state: dict[str, Any] = {
            "format": STATE_FORMAT,
            "capacity": self.cfg.capacity, "alpha": self.cfg.alpha,
            "priority_eps": self.cfg.priority_eps,
            "size": self._size, "write_ptr": self._ptr,
            "num_added": self.num_added, "num_sampled": self.num_sampled,
            "max_priority": self._max_priority,
            "rng_state": json.dumps(self._rng.bit_generator.state),
            "tree": self._tree.tree.copy(),
            "generation": self._generation.copy(),
            "dims": np.array(self._dims if self._dims is not None else (-1, -1, -1, -1), np.int64),
            "ep_length": np.array([e.length for e in eps], dtype=np.int64),
            "ep_colour_perm": (np.stack([e.colour_perm for e in eps]) if eps
                               else np.zeros((0, *_COLOUR_PERM.shape({"C": C})), _COLOUR_PERM.dtype)),
            "ep_policy_ids": np.array([e.policy_ids for e in eps], np.int64).reshape(-1, 2),
            "ep_policy_versions": np.array([e.policy_versions for e in eps], np.int64).reshape(-1, 2),
            "ep_score": np.array([e.score for e in eps], np.int64),
            "ep_worker": np.array([e.worker for e in eps], np.int64),
            "ep_kind": np.array([e.kind for e in eps], dtype="<U2"),
        }
        empty = {"T": 0, "D": packed_width(D), "A": A, "H": H}  # stored obs are bit-packed
        for spec in STEP_SPECS:
            state[f"ep_{spec.name}"] = (np.concatenate([getattr(e, spec.name) for e in eps]) if eps
                                        else np.zeros(spec.shape(empty), spec.dtype))
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a `state_dict` exactly; the buffer is unchanged if the state is rejected.

        capacity, alpha and priority_eps must equal this buffer's config (they
        define what is stored); beta and the other settings may differ.
        Restored episodes are views into the state's arrays (no extra copy).
        """
        def need(key: str) -> Any:
            if key not in state:
                raise ReplayStateError(f"replay state: missing key {key!r}")
            return state[key]

        fmt = need("format")
        if fmt in _OLD_FORMATS:
            raise ReplayStateError(f"replay state: format {fmt!r} is from an older version of this code "
                                   f"({_OLD_FORMATS[fmt]}); this version reads {STATE_FORMAT!r} "
                                   "(bit-packed observations) and does not convert old replay states")
        if fmt != STATE_FORMAT:
            raise ReplayStateError(f"replay state: format {fmt!r}, expected {STATE_FORMAT!r}")
        for key in ("capacity", "alpha", "priority_eps"):
            if need(key) != getattr(self.cfg, key):
                raise ReplayStateError(f"replay state: {key} is {state[key]!r} in the state but "
                                       f"{getattr(self.cfg, key)!r} in this buffer's config")
        size, ptr = int(need("size")), int(need("write_ptr"))
        cap = self.cfg.capacity
        if not (0 <= size <= cap and 0 <= ptr < cap and (size == cap or ptr == size)):
            raise ReplayStateError(f"replay state: inconsistent size {size} / write_ptr {ptr} "
                                   f"for capacity {cap}")
        tree = SumTree(cap)
        try:
            tree.load_state_dict({"capacity": cap, "tree": need("tree")})
        except ValueError as err:
            raise ReplayStateError(f"replay state: {err}") from err
        leaves = tree.get(np.arange(cap))
        if not (np.all(leaves[:size] > 0) and np.all(leaves[size:] == 0)):
            raise ReplayStateError(f"replay state: tree leaves must be > 0 for the {size} stored "
                                   "slots and 0 elsewhere")
        generation = np.asarray(need("generation"), dtype=np.int64)
        if generation.shape != (cap,):
            raise ReplayStateError(f"replay state: generation shape {generation.shape} != ({cap},)")
        rng = np.random.Generator(np.random.PCG64())
        try:
            rng.bit_generator.state = json.loads(need("rng_state"))
        except (TypeError, ValueError, KeyError) as err:
            raise ReplayStateError(f"replay state: bad rng_state ({err})") from err
        dims_arr = np.asarray(need("dims"), dtype=np.int64)
        if dims_arr.shape != (4,):
            raise ReplayStateError(f"replay state: dims must be (D, A, H, C), got shape {dims_arr.shape}")
        dims: tuple[int, int, int, int] | None = None
        if dims_arr[0] >= 0:
            dims = (int(dims_arr[0]), int(dims_arr[1]), int(dims_arr[2]), int(dims_arr[3]))
        if size and dims is None:
            raise ReplayStateError(f"replay state: {size} episodes but no dims")

        episodes = _episodes_from_state(need, size, cap, dims[0] if dims is not None else 0)
        max_priority = float(need("max_priority"))
        num_added, num_sampled = int(need("num_added")), int(need("num_sampled"))
        # All checks passed: commit.
        self._tree, self._generation, self._rng = tree, generation.copy(), rng
        self._episodes, self._dims = episodes, dims
        self._size, self._ptr = size, ptr
        self._max_priority = max_priority
        self.num_added, self.num_sampled = num_added, num_sampled

    def save(self, path: str | os.PathLike, compress: bool = False) -> None:
        """Write `state_dict` to `path` (.npz, no pickle), atomically (temp file + os.replace)."""
        save_state(path, self.state_dict(), compress=compress)

    def load(self, path: str | os.PathLike) -> None:
        """Restore from a file written by `save`; a damaged file raises `StateFileError`."""
        state = load_state(path)
        self.load_state_dict(state)
