"""Pad whole episodes of different lengths into one `Batch` (the learner's hot path).

Each step field of `pbt.base.core.STEP_SPECS` gets one preallocated array of its
``batch_dtype`` already holding its ``pad``; each episode is then copied into its rows
once. Padding steps (``t >= T_b``) hold: ``mask`` False, zero observations, a legal mask
with only the no-op (last index) set, action = the no-op, acting 0, reward 0, aux class 2
("other") with ``aux_mask`` False, and ``logp_mu`` 0. A network can run over them without
NaNs; losses weight by ``mask``.

The replay stores observations bit-packed (`pbt.base.core.pack_obs`); it passes
``obs_dim`` and collate pads the packed bytes, then unpacks the whole batch
once (zero bytes unpack to zero observations, so padding is unchanged).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from pbt.base.core import (
    EPISODE_FIELD,
    NOOP,
    STEP_SPECS,
    Batch,
    Episode,
    FieldSpec,
    packed_width,
    unpack_obs,
)

AUX_PAD = EPISODE_FIELD["aux"].pad
"""Aux class written on padding steps ('other')."""


def _padded(spec: FieldSpec, B: int, T: int, sizes: dict[str, int]) -> np.ndarray:
    """[B, T, ...] of `spec.batch_dtype` filled with its pad. A no-op pad over the moves
    (legal's last axis A) starts all False: `collate` sets the no-op column on padding."""
    shape = (B, *spec.shape(dict(sizes, T=T)))
    fill: float
    if spec.pad == NOOP:
        fill = 0 if spec.dims[-1] == "A" else sizes["A"] - 1
    else:
        fill = spec.pad
    if fill == 0:
        return np.zeros(shape, dtype=spec.batch_dtype)
    return np.full(shape, fill, dtype=spec.batch_dtype)


def _check_vector(x: np.ndarray | None, B: int, name: str, dtype: type, fill: float) -> np.ndarray:
    if x is None:
        return np.full(B, fill, dtype=dtype)
    arr = np.asarray(x)
    if arr.shape != (B,):
        raise ValueError(f"collate: {name} must have shape [B]=({B},), got {arr.shape}")
    return arr.astype(dtype, copy=False)


def collate(episodes: Sequence[Episode], learner_id: int, is_weight: np.ndarray | None = None,
            indices: np.ndarray | None = None,
            generations: np.ndarray | None = None, *, obs_dim: int | None = None) -> Batch:
    """Pad `episodes` to the longest and stack them into a `Batch`.

    Args:
        episodes: B episodes of one kind ('sp' or 'xp') with equal trailing
            dims (D, A, H); they are read, not modified.
        learner_id: the policy that will train on the batch. ``train_seat[b, s]``
            is True for the seats of episode b that `learner_id` controlled:
            both seats of an SP episode, one (or, if it sat both, two) of an
            XP episode. An episode where it controlled no seat is an error.
        is_weight: [B] importance weights (default: ones).
        indices: [B] replay slots (default: -1, not from a replay).
        generations: [B] slot generations (default: -1).
        obs_dim: None: ``episodes[b].obs`` are [T, 2, D] uint8. An int D: they are
            bit-packed, [T, 2, ceil(D / 8)] (`pbt.base.core.pack_obs`), and the batch's obs
            are unpacked to D; the result is the same as collating the unpacked episodes.

    Returns:
        A `Batch` with T = max episode length; see `pbt.base.core.Batch` for dtypes.
    """
    B = len(episodes)
    if B == 0:
        raise ValueError("collate: episodes is empty; need at least one episode")
    first = episodes[0]
    kind = first.kind
    # D: width of the obs arrays given (bytes of packed bits when obs_dim is set)
    D, A, H = first.obs.shape[2], first.legal.shape[2], first.aux.shape[2]
    if obs_dim is not None and D != packed_width(obs_dim):
        raise ValueError(f"collate: packed obs of episode 0 are {D} bytes wide; obs_dim {obs_dim} "
                         f"packs into {packed_width(obs_dim)}")
    # One pass over the episodes collects what the checks read; the checks then run on arrays.
    kinds = [ep.kind for ep in episodes]
    dims = np.array([(ep.obs.shape[2], ep.legal.shape[2], ep.aux.shape[2]) for ep in episodes])
    lengths = np.array([ep.acting.shape[0] for ep in episodes], dtype=np.int64)
    policy_ids = np.array([ep.policy_ids for ep in episodes], dtype=np.int64).reshape(B, 2)
    policy_versions = np.array([ep.policy_versions for ep in episodes], dtype=np.int64).reshape(B, 2)
    train_seat = policy_ids == learner_id                              # [B, 2]
    if kinds.count(kind) != B:
        b = next(i for i, k in enumerate(kinds) if k != kind)
        raise ValueError(f"collate: mixed kinds in one batch: episode 0 is {kind!r}, "
                         f"episode {b} is {kinds[b]!r}")
    bad = np.flatnonzero((dims != (D, A, H)).any(1))
    if bad.size:
        b = int(bad[0])
        raise ValueError(f"collate: episode {b} has (D, A, H) = {tuple(int(x) for x in dims[b])}, "
                         f"episode 0 has {(D, A, H)}")
    bad = np.flatnonzero(~train_seat.any(1))
    if bad.size:
        b = int(bad[0])
        raise ValueError(f"collate: learner {learner_id} controlled no seat of episode {b} "
                         f"(policy_ids {tuple(episodes[b].policy_ids)}, kind {kinds[b]!r}); "
                         "sample a buffer with the learner that owns it")
    T = int(lengths.max())
    noop = A - 1

    # name -> [B, T, ...]: obs [B, T, 2, D] (D: packed bytes if obs_dim), legal [B, T, 2, A],
    # action [B, T, 2], acting, reward, logp_mu [B, T], aux and aux_mask [B, T, 2, H]
    out = {spec.name: _padded(spec, B, T, {"D": D, "A": A, "H": H}) for spec in STEP_SPECS}
    # Every field is written in one scatter: the episodes' steps concatenated ([sum T_b, ...])
    # go to rows (b, t < T_b), in episode order (one numpy call per field, not per episode).
    rows_b = np.repeat(np.arange(B), lengths)                          # [sum T_b]
    rows_t = np.arange(rows_b.size) - np.repeat(np.cumsum(lengths) - lengths, lengths)
    for name, arr in out.items():
        arr[rows_b, rows_t] = np.concatenate([getattr(ep, name) for ep in episodes])
    pad_rows = np.arange(T)[None, :] >= lengths[:, None]               # [B, T] padding steps
    for s in STEP_SPECS:
        if s.pad == NOOP and s.dims[-1] == "A":
            out[s.name][pad_rows, ..., noop] = True
    if obs_dim is not None:
        out["obs"] = unpack_obs(out["obs"], obs_dim)        # [B, T, 2, obs_dim]
    mask = np.arange(T)[None, :] < lengths[:, None]         # [B, T]

    return Batch(
        **out, mask=mask, length=lengths, train_seat=train_seat,
        is_weight=_check_vector(is_weight, B, "is_weight", np.float32, 1.0),
        indices=_check_vector(indices, B, "indices", np.int64, -1),
        policy_ids=policy_ids, policy_versions=policy_versions, kind=kind,
        generations=_check_vector(generations, B, "generations", np.int64, -1),
    )
