"""Packed episode batches: lossless packing, and add_batch == one add per episode."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import make_episode

from pbt.base.core import STEP_FIELDS, EpisodeBatch
from replay.prioritized import PrioritizedEpisodeReplay, ReplayConfig


def _episodes(n, kind="sp", ids=(0, 0), seed=0):
    rng = np.random.default_rng(seed)
    return [make_episode(int(rng.integers(1, 12)), policy_ids=ids, kind=kind, rng=rng) for _ in range(n)]


def _same(a, b):
    assert all(np.array_equal(getattr(a, k), getattr(b, k)) for k in (*STEP_FIELDS, "colour_perm"))
    assert (a.policy_ids, a.policy_versions, a.score, a.kind, a.worker) == \
        (b.policy_ids, b.policy_versions, b.score, b.kind, b.worker)


def test_pack_unpack_round_trip():
    eps = _episodes(7) + _episodes(3, kind="xp", ids=(0, 2), seed=1)
    back = EpisodeBatch.pack(eps).unpack()
    assert len(back) == len(eps)
    for a, b in zip(eps, back, strict=True):
        _same(a, b)


@pytest.mark.parametrize("capacity, n", [(50, 12), (8, 12), (5, 23)])
def test_add_batch_equals_sequential_adds(capacity, n):
    cfg = ReplayConfig(capacity=capacity)
    one = PrioritizedEpisodeReplay(cfg, seed=3, kind="xp", owner=2)
    many = PrioritizedEpisodeReplay(cfg, seed=3, kind="xp", owner=2)
    first, second = _episodes(4, "xp", (2, 1)), _episodes(n, "xp", (0, 2), seed=5)
    for batch in (first, second):
        for ep in batch:
            one.add(ep)
        many.add_batch(EpisodeBatch.pack(batch))
    assert len(one) == len(many) and one.num_added == many.num_added
    np.testing.assert_array_equal(one.priorities(), many.priorities())
    np.testing.assert_array_equal(one.generations(np.arange(capacity)), many.generations(np.arange(capacity)))
    for slot in range(len(one)):
        _same(one[slot], many[slot])
    a, b = one.sample(4), many.sample(4)
    np.testing.assert_array_equal(a.indices, b.indices)
    np.testing.assert_array_equal(a.obs, b.obs)


def test_add_batch_copies_unless_told_and_checks_the_batch():
    buf = PrioritizedEpisodeReplay(ReplayConfig(capacity=10), seed=0, kind="sp", owner=0)
    eps = _episodes(3)
    batch = EpisodeBatch.pack(eps)
    buf.add_batch(batch)
    for arr in batch.steps.values():  # the buffer owns its copy: overwriting the batch's
        arr[...] = np.ones_like(arr)  # arrays (packed obs bits included) changes nothing
    for slot, ep in enumerate(eps):
        _same(buf[slot], ep)
    shared = PrioritizedEpisodeReplay(ReplayConfig(capacity=10), seed=0, kind="sp", owner=0)
    batch = EpisodeBatch.pack(eps)
    shared.add_batch(batch, copy=False)  # told the arrays are its own: no copy, so they show
    batch.steps["reward"][...] = 5.0
    assert (shared[0].reward == 5.0).all()
    with pytest.raises(ValueError, match="'sp' buffer"):
        buf.add_batch(EpisodeBatch.pack(_episodes(2, "xp", (0, 1))))
    with pytest.raises(ValueError, match="owner 0"):
        buf.add_batch(EpisodeBatch.pack(_episodes(2, "sp", (1, 1))))
    bad = EpisodeBatch.pack(_episodes(2))
    bad.steps["action"] = bad.steps["action"].astype(np.int64)
    with pytest.raises(ValueError, match="action"):
        buf.add_batch(bad)
    bad = EpisodeBatch.pack(_episodes(2))
    bad.steps["acting"][0] = 3
    with pytest.raises(ValueError, match="seats 0/1"):
        buf.add_batch(bad)
    assert len(buf) == 3
