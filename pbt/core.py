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

Usage of the protocols (the serial runner does exactly this; the Ray layer
only places the same objects on processes)::

    while not done:
        for episode in worker.run(matches, snapshots):      # Actor
            replays[episode.policy_ids].add(episode)        # Replay
        batch = replay.sample(batch_size)                   # Batch
        extras = learner.update(batch, None, member_snapshots)   # Learner
        replay.update_priorities(batch.indices, extras["sp_priorities"], batch.generations)
        store.put(learner.snapshot())                       # Snapshot
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal, Protocol, Sequence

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


@dataclass
class Episode:
    """One finished two-player Hanabi game, both seats, as a learner replays it.

    ``T`` is the number of moves in the game: at every step exactly one seat
    (``acting[t]``) makes a move and the other plays the no-op. Every per-seat
    array is in that seat's own colour frame (Other-Play): seat ``s`` sees
    true colour ``c`` as ``colour_perm[s, c]``; its observations, legal masks
    and actions are all expressed in those renamed colours, so replaying an
    episode needs nothing beyond this record.
    """

    obs: np.ndarray
    """[T, 2, D] uint8: seat s's encoding before move t (last action zeroed if hidden)."""
    legal: np.ndarray
    """[T, 2, A] bool: legal moves of seat s at step t; A = game moves + 1, the last index is
    the no-op, legal for (and only for) the seat that is not acting."""
    action: np.ndarray
    """[T, 2] int16: the move seat s chose at step t (the no-op index when not acting)."""
    acting: np.ndarray
    """[T] int8: the seat that moved at step t."""
    reward: np.ndarray
    """[T] float32: score change caused by move t (HLE: losing the last life zeroes the score)."""
    aux: np.ndarray
    """[T, 2, H] int8: class of seat s's own card in each hand slot at step t:
    0 playable now, 1 discardable (already played on its firework), 2 other."""
    aux_mask: np.ndarray
    """[T, 2, H] bool: the slot holds a card."""
    logp_mu: np.ndarray
    """[T] float32: log mu(a_t | tau_t) of the acting seat's move under the behaviour policy."""
    colour_perm: np.ndarray
    """[2, C] int8: Other-Play colour permutation of each seat (identity when off)."""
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
        expect = {
            "obs": (T, 2), "legal": (T, 2), "action": (T, 2), "reward": (T,),
            "aux": (T, 2), "aux_mask": (T, 2), "logp_mu": (T,),
        }
        for name, lead in expect.items():
            arr = getattr(self, name)
            if tuple(arr.shape[: len(lead)]) != lead:
                raise ValueError(f"Episode.{name}: expected leading shape {lead}, got {arr.shape}")
        if self.colour_perm.shape[0] != 2:
            raise ValueError(f"Episode.colour_perm: expected [2, C], got {self.colour_perm.shape}")
        if self.kind == "sp" and self.policy_ids[0] != self.policy_ids[1]:
            raise ValueError(f"Episode: kind 'sp' with two policies {self.policy_ids}")
        if self.kind == "xp" and self.policy_ids[0] == self.policy_ids[1]:
            raise ValueError(f"Episode: kind 'xp' with one policy {self.policy_ids}")


STEP_FIELDS = ("obs", "legal", "action", "acting", "reward", "aux", "aux_mask", "logp_mu")
"""The per-step arrays of an `Episode` (leading axis T)."""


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

    Padding steps have ``mask`` False, zero observations, a legal mask with
    only the no-op set, and zero reward, so a network can run over them
    without NaNs; every loss must weight them by ``mask``.
    """

    obs: np.ndarray          # [B, T, 2, D] uint8
    legal: np.ndarray        # [B, T, 2, A] bool
    action: np.ndarray       # [B, T, 2] int64
    acting: np.ndarray       # [B, T] int64 (0 on padding)
    reward: np.ndarray       # [B, T] float32
    aux: np.ndarray          # [B, T, 2, H] int64
    aux_mask: np.ndarray     # [B, T, 2, H] bool
    logp_mu: np.ndarray      # [B, T] float32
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
# Protocols: what each role offers. The serial runner and the Ray actors talk
# to components only through these methods.


class Actor(Protocol):
    """Plays matches with the latest snapshots it has; returns finished games."""

    def set_snapshots(self, snapshots: Sequence[Snapshot]) -> None: ...

    def run(self, matches: Sequence[Match], num_steps: int) -> list[Episode]: ...


class Replay(Protocol):
    """Prioritized store of whole episodes."""

    def add(self, episode: Episode, priority: float | None = None) -> int: ...

    def sample(self, batch_size: int, learner_id: int | None = None) -> Batch: ...

    def update_priorities(self, indices: np.ndarray, priorities: np.ndarray,
                          generations: np.ndarray) -> int: ...

    def __len__(self) -> int: ...

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state: dict[str, Any]) -> None: ...


class Learner(Protocol):
    """Owns one policy's networks and optimiser; consumes only its own buffers."""

    policy_id: int

    def update(self, sp_batch: Batch | None, xp_batch: Batch | None,
               members: Sequence[Snapshot]) -> dict[str, Any]: ...

    def snapshot(self) -> Snapshot: ...

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state: dict[str, Any]) -> None: ...


# --------------------------------------------------------------------------
# Routing and rollout bookkeeping.


def destinations(policy_ids: tuple[int, int], kind: EpisodeKind) -> list[tuple[int, EpisodeKind]]:
    """Buffers an episode goes to (Algorithm 1): SP (i, i) -> SPB_i;
    XP (i, BR) or (BR, i) -> XPB_i and XPB_BR."""
    if kind == "sp":
        return [(policy_ids[0], "sp")]
    return [(policy_ids[0], "xp"), (policy_ids[1], "xp")]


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
