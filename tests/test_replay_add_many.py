"""`PrioritizedEpisodeReplay.add_many` (one sum-tree update per rollout group) against its
reference, `add` called once per episode: the buffers must end bit for bit equal."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import make_episode

from replay import PrioritizedEpisodeReplay, ReplayConfig


def assert_same_state_dict(sa: dict, sb: dict) -> None:
    assert sa.keys() == sb.keys()
    for k in sa:
        va, vb = sa[k], sb[k]
        if isinstance(va, np.ndarray):
            assert va.dtype == vb.dtype and va.shape == vb.shape, k
            # bytes, so float leaves and sums compare bit for bit
            assert va.tobytes() == vb.tobytes(), k
        else:
            assert va == vb, k


def assert_same_state(a: PrioritizedEpisodeReplay, b: PrioritizedEpisodeReplay) -> None:
    assert_same_state_dict(a.state_dict(), b.state_dict())


@pytest.mark.parametrize("insert_with_max", [True, False])
def test_add_many_matches_one_by_one(insert_with_max: bool) -> None:
    # capacity 6 with groups of 4, 5, 13 (more than the capacity: slots repeat) and 1: wraps
    # around several times; priorities change in between, so the running max moves and the
    # tree's internal sums are not all equal.
    cfg = ReplayConfig(capacity=6, alpha=0.9, insert_with_max_priority=insert_with_max)
    ref = PrioritizedEpisodeReplay(cfg, seed=3, kind="sp", owner=0)
    new = PrioritizedEpisodeReplay(cfg, seed=3, kind="sp", owner=0)
    rng = np.random.default_rng(0)
    prio_rng = np.random.default_rng(1)
    for size in (4, 5, 13, 1):
        group = [make_episode(int(rng.integers(1, 6)), rng=rng) for _ in range(size)]
        ref_slots = [ref.add(ep) for ep in group]
        new_slots = new.add_many(group)
        assert new_slots.tolist() == ref_slots
        assert_same_state(ref, new)
        # the same sampling and priority updates on both
        ba, bb = ref.sample(3), new.sample(3)
        assert ba.indices.tolist() == bb.indices.tolist()
        p = prio_rng.uniform(0.0, 3.0, 3)
        ref.update_priorities(ba.indices, p, ba.generations)
        new.update_priorities(bb.indices, p, bb.generations)
        assert_same_state(ref, new)
    assert new.add_many([]).shape == (0,)


def test_add_many_checks_everything_first() -> None:
    buf = PrioritizedEpisodeReplay(ReplayConfig(capacity=8), seed=0, kind="sp", owner=0)
    buf.add(make_episode(3, rng=0))
    before = buf.state_dict()
    good = make_episode(3, rng=1)
    wider = make_episode(3, obs_dim=13, rng=2)  # the buffer holds obs D = 12
    with pytest.raises(ValueError, match="obs D"):
        buf.add_many([good, wider])
    assert_same_state_dict(before, buf.state_dict())
    # dims are checked against the group's own earlier episodes on an empty buffer too
    empty = PrioritizedEpisodeReplay(ReplayConfig(capacity=8), seed=0, kind="sp", owner=0)
    with pytest.raises(ValueError, match="obs D"):
        empty.add_many([good, wider])
    assert len(empty) == 0
    with pytest.raises(ValueError, match="'sp' buffer"):
        buf.add_many([good, make_episode(3, policy_ids=(0, 1), kind="xp", rng=3)])
    assert_same_state_dict(before, buf.state_dict())

