"""The vocabulary of the system: records that cross component boundaries.

Everything that travels between an environment, a rollout worker, a replay
buffer, a learner, the snapshot store and the coordinator is one of the typed
records below. They hold numpy arrays (or, for weights, CPU tensors) and no
behaviour beyond validation, so they pickle cheaply across Ray and load the
same way in serial mode. This module imports neither torch nor ray.

Data flows one way::

    rollout worker --Episode--> replay --Batch--> learner --Snapshot--> store
         ^                                                                |
         +---------------------- Snapshot (latest weights) ---------------+

Policy ids: population members are ``0 .. n-1``; the common best response
(BR) is ``n`` (see `br_id`). A match names the policy in each seat.

Usage of the protocols below (`pbt.runner.SerialRunner` does exactly this; the Ray runtime
only places the same objects on processes, with proxies that make the calls remote)::

    for worker in workers:                                   # Actor (RolloutWorker)
        worker.set_matches(coordinator.matches())
    while budget_left:
        for worker in workers:
            worker.set_snapshots(store.newer_than(worker.versions))        # Store
            episodes, stats = worker.run(num_steps)
            for (policy_id, kind), group in route(episodes).items():
                buffers[policy_id].add(group)                # SP -> SPB_i; XP -> XPB_i, XPB_BR
            coordinator.record_rollout(stats)
        for ready in coordinator.serial_round():             # passes, while any may update
            for policy_id in ready:
                result = trainers[policy_id].train(1)        # pbt.trainer.PolicyTrainer
                coordinator.record_update(policy_id, result.num_updates, result.sampled)

and one `PolicyTrainer.train` step is::

    sp, xp = replay.sample()                                 # Replay -> Batch, Batch | None
                                                             # (None: too few stored, stop)
    extras = learner.update(sp, xp, member_snapshots)        # Learner
    replay.update_priorities(sample_key(sp), extras["sp_priorities"],
                             sample_key(xp), extras.get("xp_priorities"))
    if learner.num_updates % publish_every == 0:
        store.put(learner.snapshot())                        # Snapshot
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Iterable, Literal, Protocol, Sequence, overload

import numpy as np

EpisodeKind = Literal["sp", "xp"]


def br_id(n_members: int) -> int:
    """Policy id of the common best response in a population of n members."""
    return n_members


def policy_name(policy_id: int, n_members: int) -> str:
    """Stable human name: ``member0`` .. ``member{n-1}``, ``br``."""
    return "br" if policy_id == n_members else f"member{policy_id}"


@dataclass(frozen=True)
class Match:
    """Who sits where in one game: SP is (i, i); XP is (i, BR) or (BR, i)."""

    seats: tuple[int, int]
    kind: EpisodeKind


# --------------------------------------------------------------------------
# The episode spec table: shape, dtype and meaning of every array of an `Episode`, written
# once. `Episode.validate`, `EpisodeBatch`, the replay's checks, storage and state file
# (`replay.prioritized`), `replay.collate.collate` and the learner's batch check read it.

NOOP: Literal["noop"] = "noop"
"""`FieldSpec.pad` meaning "the no-op move": index A - 1 in a move index, and in a mask over
the moves (last axis A) only that index set."""


@dataclass(frozen=True)
class FieldSpec:
    """One array field of an `Episode`."""

    name: str
    dims: tuple[int | str, ...]
    """Axis sizes: an int is fixed (2 seats); a letter is set by the game: T moves in the
    episode, D observation bits, A moves + the no-op, H hand slots, C colours."""
    dtype: np.dtype[Any]
    """Exact dtype in an Episode, in replay memory and in a replay state file."""
    doc: str
    batch_dtype: np.dtype[Any] | None
    """Dtype in a `Batch` (seat and move indices widen to int64 for torch); None: the field
    is not part of a Batch."""
    pad: float | Literal["noop"] = 0
    """Value of a Batch's padding steps (t >= the episode's T)."""

    @property
    def per_step(self) -> bool:
        """Leading axis T: concatenated along time in `EpisodeBatch` and the replay state."""
        return self.dims[0] == "T"

    @property
    def ndim(self) -> int:
        return len(self.dims)

    def shape(self, sizes: dict[str, int]) -> tuple[int, ...]:
        """The shape with each letter replaced by ``sizes[letter]``."""
        return tuple(d if isinstance(d, int) else int(sizes[d]) for d in self.dims)

    def leading(self, T: int) -> tuple[int, ...]:
        """The leading axes known from T alone: (T, 2) of [T, 2, D]; (2,) of [2, C]."""
        out: list[int] = []
        for d in self.dims:
            if d != "T" and not isinstance(d, int):
                break
            out.append(T if d == "T" else int(d))
        return tuple(out)

    def describe(self, *lead: str) -> str:
        """``[T, 2, D] uint8``, the shape and dtype as the docs write them; `lead` names axes
        in front (``describe("N")``: ``[N, 2, C] int8``, N of them stacked)."""
        return f"[{', '.join(str(d) for d in (*lead, *self.dims))}] {self.dtype}"


def _field(name: str, dims: tuple[int | str, ...], dtype: Any, batch_dtype: Any, doc: str,
           pad: float | Literal["noop"] = 0) -> FieldSpec:
    return FieldSpec(name, dims, np.dtype(dtype), doc,
                     None if batch_dtype is None else np.dtype(batch_dtype), pad)


EPISODE_FIELDS: tuple[FieldSpec, ...] = (
    _field("obs", ("T", 2, "D"), np.uint8, np.uint8,
           "seat s's encoding before move t (last action zeroed if hidden); binary, stored "
           "bit-packed in replay (`pack_obs`: last axis ceil(D / 8))"),
    _field("legal", ("T", 2, "A"), np.bool_, np.bool_,
           "legal moves of seat s at step t; A = game moves + 1, the last index is the no-op, "
           "legal for (and only for) the seat that is not acting", pad=NOOP),
    _field("action", ("T", 2), np.int16, np.int64,
           "the move seat s chose at step t (the no-op index when not acting)", pad=NOOP),
    _field("acting", ("T",), np.int8, np.int64, "the seat that moved at step t"),
    _field("reward", ("T",), np.float32, np.float32,
           "score change caused by move t (HLE: losing the last life zeroes the score)"),
    _field("aux", ("T", 2, "H"), np.int8, np.int64,
           "class of seat s's own card in each hand slot at step t: 0 playable now, "
           "1 discardable (already played on its firework), 2 other", pad=2),
    _field("aux_mask", ("T", 2, "H"), np.bool_, np.bool_, "the slot holds a card"),
    _field("logp_mu", ("T",), np.float32, np.float32,
           "log mu(a_t | tau_t) of the acting seat's move under the behaviour policy"),
    _field("colour_perm", (2, "C"), np.int8, None,
           "Other-Play colour permutation of each seat (identity when off)"),
)
"""Every array field of `Episode`, in its declaration order (the replay state file's order)."""

EPISODE_FIELD: dict[str, FieldSpec] = {f.name: f for f in EPISODE_FIELDS}

STEP_SPECS: tuple[FieldSpec, ...] = tuple(f for f in EPISODE_FIELDS if f.per_step)


@dataclass
class Episode:
    """One finished two-player Hanabi game, both seats, as a learner replays it.

    ``T`` is the number of moves in the game: at every step exactly one seat
    (``acting[t]``) makes a move and the other plays the no-op. Every per-seat
    array is in that seat's own colour frame (Other-Play): seat ``s`` sees
    true colour ``c`` as ``colour_perm[s, c]``; its observations, legal masks
    and actions are all expressed in those renamed colours, so replaying an
    episode needs nothing beyond this record.

    The arrays, as `EPISODE_FIELDS` specifies them (s is the seat, t the step):
    """

    # Arrays: shape, dtype and meaning of each are in EPISODE_FIELDS (above), appended to
    # this docstring after the class; validate() and the replay check them from there.
    obs: np.ndarray
    legal: np.ndarray
    action: np.ndarray
    acting: np.ndarray
    reward: np.ndarray
    aux: np.ndarray
    aux_mask: np.ndarray
    logp_mu: np.ndarray
    colour_perm: np.ndarray
    policy_ids: tuple[int, int]
    """Policy that controlled seat 0 and seat 1."""
    policy_versions: tuple[int, int]
    """Oldest snapshot version of each seat's policy that acted in this game."""
    score: int
    """Final score of the game (HLE's score: 0 after losing all lives)."""
    kind: EpisodeKind
    """'sp' (both seats the same policy) or 'xp' (a member and the BR)."""
    worker: int = -1
    """Rollout worker that played the game (-1: not recorded)."""

    @property
    def length(self) -> int:
        return int(self.acting.shape[0])

    def seats_of(self, policy_id: int) -> list[int]:
        """Seats that `policy_id` controlled (both in SP, one in XP)."""
        return [s for s in (0, 1) if self.policy_ids[s] == policy_id]

    def validate(self) -> None:
        """Raise ValueError naming the field whose shape is inconsistent."""
        T = self.length
        if T < 1:
            raise ValueError("Episode: empty episode (T = 0)")
        for spec in EPISODE_FIELDS:  # leading axes only; the replay checks ndim and dtype
            lead, arr = spec.leading(T), getattr(self, spec.name)
            if tuple(arr.shape[: len(lead)]) != lead:
                raise ValueError(f"Episode.{spec.name}: expected leading shape {lead} of "
                                 f"{spec.describe()}, got {arr.shape}")
        if self.kind == "sp" and self.policy_ids[0] != self.policy_ids[1]:
            raise ValueError(f"Episode: kind 'sp' with two policies {self.policy_ids}")
        if self.kind == "xp" and self.policy_ids[0] == self.policy_ids[1]:
            raise ValueError(f"Episode: kind 'xp' with one policy {self.policy_ids}")


if Episode.__doc__ is not None:  # None under python -OO
    Episode.__doc__ += "".join(f"\n    - ``{f.name}`` {f.describe()}: {f.doc}." for f in EPISODE_FIELDS)

STEP_FIELDS: tuple[str, ...] = tuple(f.name for f in STEP_SPECS)
"""The per-step arrays of an `Episode` (leading axis T), in `EPISODE_FIELDS` order."""


# --------------------------------------------------------------------------
# Bit-packed observations. HLE's canonical encoding is binary, one uint8 0/1 per bit; what
# travels from workers and sits in replay is packed 8 bits a byte along the last axis (D =
# 658 for full Hanabi becomes 83 bytes), and only a sampled batch is unpacked again.


def packed_width(obs_dim: int) -> int:
    """Bytes that `pack_obs` makes of `obs_dim` bits: ceil(D / 8)."""
    return (int(obs_dim) + 7) // 8


def check_binary_obs(obs: np.ndarray, where: str) -> None:
    """Raise ValueError if `obs` (uint8) holds anything but 0 and 1, naming the first such
    value and its index; `where` says whose observations they are ("add: Episode.obs")."""
    if obs.size and obs.max() > 1:
        idx = np.unravel_index(int(np.argmax(obs > 1)), obs.shape)
        at = ", ".join(str(int(i)) for i in idx)
        raise ValueError(f"{where}: observations must be binary (0/1, HLE's canonical encoding) to be "
                         f"bit-packed; found value {int(obs[idx])} at index [{at}]")


def pack_obs(obs: np.ndarray) -> np.ndarray:
    """[..., D] binary uint8 -> [..., ceil(D / 8)] uint8, 8 bits a byte, first bit highest
    (np.packbits order); trailing bits of the last byte are 0. Does not check the values
    (`check_binary_obs`): packbits would silently read any nonzero byte as 1."""
    return np.packbits(obs, axis=-1)


def unpack_obs(bits: np.ndarray, obs_dim: int) -> np.ndarray:
    """Inverse of `pack_obs`: [..., ceil(D / 8)] uint8 -> [..., D] uint8 of 0/1 (a new array)."""
    if bits.shape[-1] != packed_width(obs_dim):
        raise ValueError(f"unpack_obs: {bits.shape[-1]} bytes cannot hold D = {obs_dim} bits "
                         f"(need {packed_width(obs_dim)})")
    return np.unpackbits(bits, axis=-1, count=int(obs_dim))


def _check_obs_arrays(episodes: Sequence[Episode]) -> None:
    """Raise ValueError naming the first episode whose obs is not [T, 2, D] uint8 of episode
    0's D (EpisodeBatch.pack's diagnosis, run only when the arrays did not concatenate)."""
    D = None
    for i, e in enumerate(episodes):
        o = e.obs
        if not isinstance(o, np.ndarray) or o.ndim != 3 or o.dtype != np.uint8:
            raise ValueError(f"EpisodeBatch.pack: episode {i}: obs must be a [T, 2, D] uint8 array, "
                             f"got {getattr(o, 'shape', None)} {getattr(o, 'dtype', type(o).__name__)}")
        if D is None:
            D = o.shape[2]
        elif o.shape[2] != D:
            raise ValueError(f"EpisodeBatch.pack: episode {i} has obs width D = {o.shape[2]}, "
                             f"episode 0 has {D}")


_PER_EPISODE = ("lengths", "colour_perm", "policy_ids", "policy_versions", "score", "is_xp", "worker")


@dataclass
class EpisodeBatch:
    """Episodes packed along time, one array per field: what a rollout worker sends a replay.

    Pickling a few large arrays is far cheaper than thousands of small ones (short games of
    small variants made per-episode transfer cost more than playing them), and the receiver
    copies each field once instead of once per episode. Observations travel bit-packed
    (`pack_obs`: 8x fewer bytes; they were most of the payload). `unpack` returns `Episode`s
    with unpacked observations; their other arrays are views into this batch.

    Usage (a worker sends, a replay receives)::

        batch = EpisodeBatch.pack(episodes)      # concatenates, checks obs are 0/1, packs
        replay.add_batch(batch)                  # stores the packed bits as they are
        episodes = batch.unpack()                # Episodes again, obs [T, 2, D] uint8
    """

    steps: dict[str, np.ndarray]
    """Field of STEP_FIELDS -> [sum of T, ...] the episodes' arrays concatenated along time;
    ``steps['obs']`` is bit-packed: [sum of T, 2, ceil(obs_dim / 8)] uint8 (`pack_obs`)."""
    obs_dim: int
    """D, the number of observation bits per seat and step (the unpacked width)."""
    lengths: np.ndarray        # [E] int64
    colour_perm: np.ndarray    # [E, 2, C] int8
    policy_ids: np.ndarray     # [E, 2] int64
    policy_versions: np.ndarray  # [E, 2] int64
    score: np.ndarray          # [E] int64
    is_xp: np.ndarray          # [E] bool
    worker: np.ndarray         # [E] int64

    @staticmethod
    def pack(episodes: Sequence[Episode]) -> EpisodeBatch:
        """Concatenate `episodes` along time and bit-pack their observations, which must be
        [T, 2, D] uint8 of 0/1 with one D (ValueError naming the episode otherwise)."""
        if not episodes:
            raise ValueError("EpisodeBatch.pack: no episodes")
        try:
            steps = {k: np.concatenate([getattr(e, k) for e in episodes]) for k in STEP_FIELDS}
        except (ValueError, TypeError, AttributeError) as err:
            _check_obs_arrays(episodes)  # names the episode if its obs are the cause
            raise ValueError(f"EpisodeBatch.pack: step arrays do not concatenate along time ({err})") from err
        obs = steps["obs"]
        if obs.ndim != 3 or obs.dtype != np.uint8:
            _check_obs_arrays(episodes)  # names the offending episode
            raise ValueError(f"EpisodeBatch.pack: obs must be [T, 2, D] uint8, got {obs.dtype} with {obs.ndim} dims")
        if obs.size and obs.max() > 1:  # name the episode: find it by its first bad step
            bounds = np.cumsum([e.length for e in episodes])
            t = int(np.flatnonzero((obs > 1).any(axis=(1, 2)))[0])
            i = int(np.searchsorted(bounds, t, side="right"))
            check_binary_obs(episodes[i].obs, f"EpisodeBatch.pack: episode {i} (worker "
                             f"{episodes[i].worker}, policies {tuple(episodes[i].policy_ids)}), obs")
        steps["obs"] = pack_obs(obs)
        return EpisodeBatch(
            steps=steps, obs_dim=int(obs.shape[2]),
            lengths=np.array([e.length for e in episodes], np.int64),
            colour_perm=np.stack([e.colour_perm for e in episodes]),
            policy_ids=np.array([e.policy_ids for e in episodes], np.int64),
            policy_versions=np.array([e.policy_versions for e in episodes], np.int64),
            score=np.array([e.score for e in episodes], np.int64),
            is_xp=np.array([e.kind == "xp" for e in episodes], bool),
            worker=np.array([e.worker for e in episodes], np.int64))

    def __len__(self) -> int:
        return int(self.lengths.shape[0])

    def copy(self) -> EpisodeBatch:
        """The same batch in freshly allocated (writable, owned) arrays."""
        return EpisodeBatch(steps={k: np.array(v) for k, v in self.steps.items()}, obs_dim=int(self.obs_dim),
                            **{f: np.array(getattr(self, f)) for f in _PER_EPISODE})

    def unpack(self) -> list[Episode]:
        """The episodes, obs unpacked to [T, 2, D] uint8 (one unpack for the whole batch)."""
        steps = dict(self.steps, obs=unpack_obs(self.steps["obs"], self.obs_dim))
        bounds = np.concatenate([[0], np.cumsum(self.lengths)])
        out = []
        for i in range(len(self)):
            a, b = int(bounds[i]), int(bounds[i + 1])
            out.append(Episode(
                **{k: v[a:b] for k, v in steps.items()}, colour_perm=self.colour_perm[i],
                policy_ids=(int(self.policy_ids[i, 0]), int(self.policy_ids[i, 1])),
                policy_versions=(int(self.policy_versions[i, 0]), int(self.policy_versions[i, 1])),
                score=int(self.score[i]), kind="xp" if self.is_xp[i] else "sp", worker=int(self.worker[i])))
        return out


@dataclass
class Batch:
    """Episodes sampled from one replay buffer, padded to the longest (T).

    The step fields (obs .. logp_mu) are those of `EPISODE_FIELDS` with B in front, in each
    spec's ``batch_dtype``; padding steps hold the spec's ``pad``: ``mask`` False, zero
    observations, a legal mask with only the no-op set, and zero reward, so a network can
    run over them without NaNs; every loss must weight them by ``mask``.
    """

    obs: np.ndarray          # [B, T, 2, D]
    legal: np.ndarray        # [B, T, 2, A]
    action: np.ndarray       # [B, T, 2]
    acting: np.ndarray       # [B, T]
    reward: np.ndarray       # [B, T]
    aux: np.ndarray          # [B, T, 2, H]
    aux_mask: np.ndarray     # [B, T, 2, H]
    logp_mu: np.ndarray      # [B, T]
    mask: np.ndarray         # [B, T] bool: step t exists in episode b
    length: np.ndarray       # [B] int64
    train_seat: np.ndarray   # [B, 2] bool: seats whose transitions the learner trains on
    is_weight: np.ndarray    # [B] float32: prioritized-replay importance weight (max-normalised)
    indices: np.ndarray      # [B] int64: replay slot of each episode, for priority updates
    policy_ids: np.ndarray   # [B, 2] int64
    policy_versions: np.ndarray  # [B, 2] int64
    kind: EpisodeKind = "sp"
    # [B] int64: times each slot in `indices` had been written when sampled; handed back
    # with the priorities so updates to since-overwritten slots are dropped (None: not
    # from a replay buffer).
    generations: np.ndarray | None = None


MAX_EVAL_SEED = 2**32 - 1
"""Largest evaluation seed (the smallest is 0, as for every env seed). Chunk k of a pairing
plays env seed ``seed * 1000 + k``, which also seeds a torch generator (at most 2^64 - 1);
32 bits keep every chunk's seed far inside that for any number of games."""


SampleKey = tuple[np.ndarray, np.ndarray]
"""(slots [B], generations [B]) of a sampled batch: what a priority update needs."""


@overload
def sample_key(batch: Batch) -> SampleKey: ...
@overload
def sample_key(batch: None) -> None: ...
@overload
def sample_key(batch: Batch | None) -> SampleKey | None: ...


def sample_key(batch: Batch | None) -> SampleKey | None:
    """The batch's (indices, generations); None for no batch. A batch that did not come
    from a replay buffer (no generations) has no key: ValueError."""
    if batch is None:
        return None
    if batch.generations is None:
        raise ValueError("sample_key: the batch has no generations (not sampled from a replay buffer)")
    return (batch.indices, batch.generations)


@dataclass
class Snapshot:
    """Versioned weights of one policy, as published by its learner."""

    policy_id: int
    version: int
    """Learner updates done when the snapshot was taken."""
    weights: dict[str, Any]
    """state_dict of the online network (CPU tensors)."""
    meta: dict[str, Any] = field(default_factory=dict)


# --------------------------------------------------------------------------
# Protocols: what each role offers, as the runners and `pbt.trainer.PolicyTrainer` use it.
# The classes named in each docstring satisfy them structurally; the Ray runtime's proxies
# (`pbt.ray_runtime`) satisfy them by forwarding each call to an actor.


class Actor(Protocol):
    """Plays matches with the latest snapshots it was given (`pbt.rollout.RolloutWorker`)."""

    @property
    def versions(self) -> dict[int, int]:
        """Snapshot version held per policy id (-1: none yet); what `Store.newer_than` compares."""
        ...

    def set_matches(self, matches: Sequence[Match]) -> None: ...

    def set_snapshots(self, snapshots: dict[int, Snapshot] | Sequence[Snapshot]) -> None: ...

    def run(self, num_steps: int) -> tuple[list[Episode], RolloutStats]:
        """Step every game `num_steps` times; the games that finished, and the call's stats."""
        ...


class Replay(Protocol):
    """A policy's SP and XP buffers as its learner reads them (`pbt.builder.PolicyBuffers`).

    Episodes go in through `PolicyBuffers.add` (serial) or the replay actor's `add_batch`
    (Ray), at the destinations `route` gives.
    """

    def sample(self) -> tuple[Batch, Batch | None] | None:
        """(SP batch, XP batch or None where the policy trains on no XP), or None while a
        buffer holds fewer episodes than its batch: then nothing is drawn (no random draw, no
        sample counted), and the caller stops and asks again later (`PolicyTrainer.train`
        ends its call early). The coordinator's warm-up (`Coordinator.may_update`) keeps the
        runtimes from asking before the buffers hold a batch, so None is the fallback for a
        replay rebuilt or restored behind the coordinator's counts, not a gate to check first."""
        ...

    def update_priorities(self, sp: tuple[np.ndarray, np.ndarray], sp_prio: np.ndarray,
                          xp: tuple[np.ndarray, np.ndarray] | None,
                          xp_prio: np.ndarray | None) -> None:
        """New priorities ([B] float64) of a sampled batch, addressed by its (slots [B],
        generations [B]) (`sample_key`)."""
        ...

    def forget_after(self, version: int) -> int:
        """Never draw again the held episodes in which this policy played only snapshots newer
        than `version` (the repairing guard's restore to that version); how many."""
        ...


class Learner(Protocol):
    """Owns one policy's networks and optimiser (`agents.learner.R2D2Learner`)."""

    policy_id: int
    num_updates: int
    """Gradient steps taken; the version of the next snapshot."""

    def update(self, sp_batch: Batch | None, xp_batch: Batch | None,
               members: Sequence[Snapshot] = ()) -> dict[str, Any]:
        """One gradient step; scalars for the logger plus "sp_priorities" / "xp_priorities"."""
        ...

    def snapshot(self) -> Snapshot: ...

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state: dict[str, Any]) -> None: ...


class Store(Protocol):
    """Versioned weights of every policy (`pbt.snapshots.SnapshotStore`)."""

    def put(self, snapshot: Snapshot) -> int:
        """Keep `snapshot` unless a newer version is held; the version held."""
        ...

    def newer_than(self, held: dict[int, int], policy_ids: Iterable[int] | None = None
                   ) -> dict[int, Snapshot]:
        """The snapshots newer than `held[policy_id]` (missing ids count as -1)."""
        ...


# --------------------------------------------------------------------------
# Routing and rollout bookkeeping.


def destinations(policy_ids: tuple[int, int], kind: EpisodeKind) -> list[tuple[int, EpisodeKind]]:
    """Buffers an episode goes to (Algorithm 1): SP (i, i) -> SPB_i;
    XP (i, BR) or (BR, i) -> XPB_i and XPB_BR."""
    if kind == "sp":
        return [(policy_ids[0], "sp")]
    return [(policy_ids[0], "xp"), (policy_ids[1], "xp")]


def route(episodes: Sequence[Episode]) -> dict[tuple[int, EpisodeKind], list[Episode]]:
    """Episodes grouped by the buffer (policy id, kind) they go to (`destinations`), each group
    in the order the episodes were given. An XP episode is in two groups (the same object)."""
    out: dict[tuple[int, EpisodeKind], list[Episode]] = {}
    for ep in episodes:
        for dest in destinations(ep.policy_ids, ep.kind):
            out.setdefault(dest, []).append(ep)
    return out


def route_counts(policy_ids: np.ndarray, is_xp: np.ndarray) -> dict[tuple[int, EpisodeKind], int]:
    """How many episodes each buffer receives, from packed rows (`RolloutStats`): `route`
    without the episodes. policy_ids [E, 2] int64 (seat 0, seat 1), is_xp [E] bool.

    Applies `destinations` once per distinct (seats, kind) row, not once per game: a call
    of a small variant finishes thousands of games."""
    out: dict[tuple[int, EpisodeKind], int] = {}
    if len(is_xp) == 0:
        return out
    rows = np.concatenate([np.asarray(policy_ids, np.int64).reshape(-1, 2),
                           np.asarray(is_xp, np.int64).reshape(-1, 1)], axis=1)  # [E, 3]
    for (a, b, xp), n in zip(*np.unique(rows, axis=0, return_counts=True), strict=True):
        kind: EpisodeKind = "xp" if xp else "sp"
        for dest in destinations((int(a), int(b)), kind):
            out[dest] = out.get(dest, 0) + int(n)
    return out


@dataclass
class EpisodeSummary:
    """What the coordinator and logger need of a finished game (no arrays)."""

    policy_ids: tuple[int, int]
    kind: EpisodeKind
    score: int
    length: int
    policy_versions: tuple[int, int]
    worker: int


@dataclass
class RolloutStats:
    """Result of one rollout call of one worker: totals and one row per finished game.

    The per-game rows are packed arrays rather than a list of objects: a call of a small
    variant finishes thousands of games, and the driver reads every call's stats.
    """

    worker: int
    env_steps: int
    """Moves made (summed over the worker's games) during the call."""
    seconds: float
    policy_ids: np.ndarray       # [E, 2] int64 policy in seat 0 and seat 1
    is_xp: np.ndarray            # [E] bool
    score: np.ndarray            # [E] int64 final score
    length: np.ndarray           # [E] int64 moves
    policy_versions: np.ndarray  # [E, 2] int64 snapshot version of each seat's policy
    snapshot_versions: dict[int, int] = field(default_factory=dict)
    """Version of each policy the worker acted with at the end of the call."""

    @staticmethod
    def collect(worker: int, env_steps: int, seconds: float, episodes: Sequence[EpisodeSummary],
                snapshot_versions: dict[int, int] | None = None) -> RolloutStats:
        return RolloutStats(
            worker, env_steps, seconds,
            policy_ids=np.array([e.policy_ids for e in episodes], np.int64).reshape(-1, 2),
            is_xp=np.array([e.kind == "xp" for e in episodes], bool),
            score=np.array([e.score for e in episodes], np.int64),
            length=np.array([e.length for e in episodes], np.int64),
            policy_versions=np.array([e.policy_versions for e in episodes], np.int64).reshape(-1, 2),
            snapshot_versions=dict(snapshot_versions or {}))

    @property
    def num_episodes(self) -> int:
        return int(self.score.shape[0])

    def summaries(self) -> list[EpisodeSummary]:
        """The rows as objects (tests, debugging)."""
        return [EpisodeSummary((int(a), int(b)), "xp" if x else "sp", int(s), int(n), (int(va), int(vb)),
                               self.worker)
                for (a, b), x, s, n, (va, vb) in zip(self.policy_ids, self.is_xp, self.score, self.length,
                                                      self.policy_versions, strict=True)]
