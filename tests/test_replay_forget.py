"""Forgetting episodes at a restore (`PrioritizedEpisodeReplay.played_after` / `forget`,
`PolicyBuffers.forget_after`; the guard's `replay_on_restore: forget`, docs/design.md §11),
against a plain loop over the stored episodes."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from helpers import make_episode

from pbt.base.config import load_config
from pbt.builder import PolicyBuffers
from pbt.pool_config import PoolConfig
from replay import PrioritizedEpisodeReplay, ReplayConfig


def _episodes(rng: np.random.Generator, n: int, policy_ids=(0, 0), kind="sp"):
    """n episodes with random versions in 0..9 per seat."""
    out = []
    for _ in range(n):
        ep = make_episode(int(rng.integers(1, 6)), policy_ids=policy_ids, kind=kind, rng=rng)
        v = tuple(int(x) for x in rng.integers(0, 10, size=2))
        out.append(dataclasses.replace(ep, policy_versions=v))
    return out


def test_played_after_and_forget_match_a_plain_loop():
    rng = np.random.default_rng(0)
    buf = PrioritizedEpisodeReplay(ReplayConfig(capacity=64), seed=0)
    eps = _episodes(rng, 40) + _episodes(rng, 20, policy_ids=(0, 3), kind="xp")
    for ep in eps:
        buf.add(ep)
    # the reference: every seat policy 0 played came from a snapshot newer than 5
    ref = [k for k, ep in enumerate(eps)
           if any(p == 0 and v > 5 for p, v in zip(ep.policy_ids, ep.policy_versions, strict=True))]
    slots = buf.played_after(0, 5)
    assert slots.tolist() == ref and 0 < len(ref) < len(eps)
    assert buf.played_after(3, 100).size == 0  # no seat of policy 3 is that new
    assert buf.forget(slots) == len(ref) and buf.forget(slots) == 0  # twice: none left to forget
    pr = buf.priorities()
    assert (pr[ref] == 0).all() and (np.delete(pr, ref) > 0).all()
    assert np.count_nonzero(pr) == len(eps) - len(ref) and buf.drawable
    drawn = np.concatenate([buf.sample_indices(60)[0] for _ in range(60)])
    assert not set(drawn.tolist()) & set(ref)  # zero-width leaves are never drawn
    # a new episode in a forgotten slot is drawable again (the ring keeps its order)
    buf2 = PrioritizedEpisodeReplay(ReplayConfig(capacity=4), seed=0)
    for ep in eps[:4]:
        buf2.add(ep)
    buf2.forget(np.arange(4))
    assert not buf2.drawable
    with pytest.raises(ValueError, match="priority 0"):
        buf2.sample_indices(1)
    buf2.add(eps[4])  # overwrites slot 0
    assert buf2.drawable and set(buf2.sample_indices(4)[0].tolist()) == {0}
    with pytest.raises(IndexError):
        buf2.forget(np.array([7]))


def test_policy_buffers_forget_after_and_sample_short():
    cfg = load_config(PoolConfig, "configs/zsc/trajedi.yaml", ["learner.batch_size=8", "xp_batch_size=8"])
    pb = PolicyBuffers(0, cfg, seed=0)
    rng = np.random.default_rng(1)
    sp, xp = _episodes(rng, 12), _episodes(rng, 12, policy_ids=(2, 0), kind="xp")
    pb.add(sp + xp)
    assert pb.sample() is not None
    newer = sum(any(p == 0 and v > 4 for p, v in zip(e.policy_ids, e.policy_versions, strict=True))
                for e in sp + xp)
    assert pb.forget_after(4) == newer
    drawable = np.count_nonzero(pb.sp.priorities()) + np.count_nonzero(pb.xp.priorities())  # type: ignore[union-attr]
    assert drawable == 24 - newer
    assert pb.sample() is not None  # a few drawable episodes still fill a batch (with replacement)
    # once every held episode is forgotten, sample reports the buffer short (None), no error
    pb.forget_after(-1)
    assert pb.sample() is None
