"""Prioritized episode replay: sum tree, sampling law, IS weights, priorities, state, collate,
bit-packed observations."""

from __future__ import annotations

import dataclasses
import math
import os
import struct
import zipfile

import numpy as np
import pytest
from helpers import make_episode

from pbt.base.config import ConfigError, field_docs, from_dict
from pbt.base.core import EpisodeBatch, pack_obs, packed_width, unpack_obs
from replay import (
    PrioritizedEpisodeReplay,
    ReplayConfig,
    ReplayStateError,
    StateFileError,
    SumTree,
    collate,
    save_state,
)

# ----------------------------------------------------------------------------- references


def ref_find(leaves: list[float], p: float) -> int:
    """Plain loop: leaf i owns [c_{i-1}, c_i); p >= total gives the last positive leaf."""
    c = 0.0
    last_pos = -1
    for i, v in enumerate(leaves):
        if v > 0:
            last_pos = i
            if p < c + v:
                return i
        c += v
    return last_pos


def chi2_sf_even(x: float, dof: int) -> float:
    """Chi-square survival function for even dof: Q(k/2, x/2) = e^{-x/2} sum_{j<k/2} (x/2)^j / j!."""
    assert dof % 2 == 0 and dof > 0
    h = x / 2.0
    term, acc = 1.0, 1.0
    for j in range(1, dof // 2):
        term *= h / j
        acc += term
    return math.exp(-h) * acc


def make_buffer(capacity=8, seed=0, n=0, **cfg):
    buf = PrioritizedEpisodeReplay(ReplayConfig(capacity=capacity, **cfg), seed=seed)
    rng = np.random.default_rng(1000 + seed)
    for _ in range(n):
        buf.add(make_episode(int(rng.integers(1, 9)), rng=rng))
    return buf


def assert_batches_equal(a, b):
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and np.array_equal(x, y), f.name
        else:
            assert x == y, f.name


# ----------------------------------------------------------------------------- SumTree


@pytest.mark.parametrize("capacity", [1, 2, 5, 8, 13, 100])
def test_sumtree_total_get_vs_loop(capacity):
    rng = np.random.default_rng(capacity)
    tree = SumTree(capacity)
    leaves = [0.0] * capacity
    for _ in range(5):
        idx = rng.integers(0, capacity, size=rng.integers(1, 2 * capacity + 1))
        vals = rng.random(idx.size) * (rng.random(idx.size) < 0.7)  # ~30% zeros
        tree.set(idx, vals)
        for i, v in zip(idx, vals, strict=True):  # repeated slot: the last value wins
            leaves[int(i)] = float(v)
        assert np.array_equal(tree.get(np.arange(capacity)), leaves)
        assert tree.total == pytest.approx(sum(leaves), rel=1e-12, abs=0)
    # The one-slot path (used by add) builds the identical tree, bit for bit.
    one_by_one = SumTree(capacity)
    for i, v in enumerate(leaves):
        one_by_one.set([i], [v])
    assert np.array_equal(one_by_one.tree, tree.tree)


def test_sumtree_find_exact_boundaries():
    # Integer leaves: every partial sum is exact in float64, so boundaries are exact.
    leaves = [0, 3, 0, 0, 1, 2, 0, 4, 0, 0, 5, 0, 0]
    tree = SumTree(len(leaves))
    tree.set(np.arange(len(leaves)), np.array(leaves, float))
    total = sum(leaves)
    prefixes = np.concatenate([np.arange(total + 1), np.arange(total) + 0.5])
    got = tree.find(prefixes)
    want = [ref_find(leaves, float(p)) for p in prefixes]
    assert got.tolist() == want
    assert tree.find(np.array([0.0, float(total)])).tolist() == [1, 10]  # edges: first/last positive


def test_sumtree_find_random_floats_and_right_edge():
    rng = np.random.default_rng(7)
    for capacity in (3, 17, 64, 300):
        vals = rng.random(capacity) * (rng.random(capacity) < 0.6)
        vals[-1] = 0.0  # zero leaves at the right edge must not catch the round-off surplus
        vals[0] = max(vals[0], 0.1)
        tree = SumTree(capacity)
        tree.set(np.arange(capacity), vals)
        leaves = vals.tolist()
        total = tree.total
        p = rng.random(2000) * total
        assert tree.find(p).tolist() == [ref_find(leaves, float(x)) for x in p]
        last_pos = int(np.flatnonzero(vals > 0)[-1])
        # total itself, a hair above it (round-off), and the cumulative sum computed in the
        # other order, which can differ from the tree's total in the last bits.
        edge = np.array([total, np.nextafter(total, np.inf), float(np.cumsum(vals)[-1])])
        assert tree.find(edge).tolist() == [last_pos] * 3
        # no zero leaf is ever returned
        u = np.linspace(0, total, 5001)
        assert np.all(vals[tree.find(u)] > 0)


def test_sumtree_errors():
    with pytest.raises(ValueError, match="capacity"):
        SumTree(0)
    tree = SumTree(4)
    with pytest.raises(ValueError, match="total is 0"):
        tree.find(np.array([0.0]))
    with pytest.raises(ValueError, match=">= 0"):
        tree.set([0], [-1.0])
    with pytest.raises(ValueError, match="finite"):
        tree.set([0], [np.nan])
    with pytest.raises(ValueError, match="out of range"):
        tree.set([4], [1.0])
    with pytest.raises(ValueError, match="shape"):
        tree.set([0, 1], [1.0])
    tree.set([0], [1.0])
    with pytest.raises(ValueError, match=r"\[0, total"):
        tree.find(np.array([-0.5]))
    with pytest.raises(ValueError, match=r"\[0, total"):
        tree.find(np.array([1.5]))


# ----------------------------------------------------------------------------- sampling law


def test_chi2_sf_matches_tables():
    # Upper critical values of chi-square with 20 dof (standard tables) and the 2-dof closed form.
    assert chi2_sf_even(31.410, 20) == pytest.approx(0.05, abs=2e-4)
    assert chi2_sf_even(37.566, 20) == pytest.approx(0.01, abs=5e-5)
    assert chi2_sf_even(45.315, 20) == pytest.approx(0.001, abs=5e-6)
    assert chi2_sf_even(3.0, 2) == pytest.approx(math.exp(-1.5), rel=1e-12)


@pytest.mark.parametrize("stratified", [False, True])
def test_sampling_frequencies_follow_p_alpha(stratified):
    # 21 slots -> 20 dof (even, so the survival function has the closed form above).
    # Under the null the p-value is uniform, so a seeded run fails with prob 1e-3 before
    # seeding; stratified draws are less variable than multinomial ones, which only makes
    # the statistic smaller (the test is conservative for them).
    K, draws, bs = 21, 200_000, 20  # batch_size may not exceed len(buffer)
    buf = make_buffer(capacity=K, seed=3, n=K, alpha=0.9, stratified=stratified)
    raw = np.random.default_rng(5).uniform(0.1, 2.0, size=K)
    buf.update_priorities(np.arange(K), raw, buf.generations(np.arange(K)))
    counts = np.zeros(K)
    for _ in range(draws // bs):
        slots, _, _ = buf.sample_indices(bs)
        counts += np.bincount(slots, minlength=K)
    assert buf.num_sampled == draws

    def pvalue(q):
        expected = draws * q / q.sum()
        return chi2_sf_even(float(np.sum((counts - expected) ** 2 / expected)), K - 1)

    assert pvalue((raw + 1e-6) ** 0.9) > 1e-3
    # Power check: the same counts reject the law without the exponent (p^1).
    assert pvalue(raw + 1e-6) < 1e-3


@pytest.mark.parametrize("norm", ["batch", "buffer"])
def test_is_weights_equal_formula(norm):
    K, alpha, beta, eps = 6, 0.7, 0.6, 1e-3
    buf = make_buffer(capacity=10, n=K, alpha=alpha, beta=beta, priority_eps=eps,
                      is_weight_norm=norm)
    raw = np.array([0.0, 0.5, 1.0, 2.0, 4.0, 8.0])
    buf.update_priorities(np.arange(K), raw, buf.generations(np.arange(K)))
    # by hand, from the raw priorities
    q = (raw + eps) ** alpha
    P = q / q.sum()
    assert np.allclose(buf.probabilities(), P, rtol=1e-12)
    for _ in range(5):
        slots, _, w = buf.sample_indices(K)
        w_ref = (K * P[slots]) ** (-beta)
        w_ref /= w_ref.max() if norm == "batch" else (K * P.min()) ** (-beta)
        assert w.dtype == np.float32
        assert np.allclose(w, w_ref, rtol=1e-6)
        assert w.max() <= 1.0 + 1e-6
        if norm == "batch":
            assert w.max() == pytest.approx(1.0)


def test_update_priorities_changes_distribution():
    # 20k draws: each frequency is within 5 binomial standard deviations of its P.
    buf = make_buffer(capacity=5, n=5, alpha=1.0)
    assert np.allclose(buf.probabilities(), 0.2)  # all got the same (max) priority
    raw = np.array([1.0, 2.0, 3.0, 4.0, 0.0])
    assert buf.update_priorities(np.arange(5), raw, buf.generations(np.arange(5))) == 5
    P = (raw + 1e-6) / (raw + 1e-6).sum()
    assert np.allclose(buf.probabilities(), P, rtol=1e-12)
    n = 20_000
    slots = np.concatenate([buf.sample_indices(5)[0] for _ in range(n // 5)])
    freq = np.bincount(slots, minlength=5) / n
    assert np.all(np.abs(freq - P) <= 5 * np.sqrt(P * (1 - P) / n) + 1e-12)
    assert freq[4] == 0.0  # raw 0 -> probability ~1e-7


def test_stale_updates_are_ignored():
    buf = make_buffer(capacity=4, n=4, alpha=1.0)
    idx = np.arange(4)
    gens = buf.generations(idx).copy()       # as a batch would carry them
    before_max = buf.max_priority
    buf.add(make_episode(3, rng=1))          # overwrites slot 0
    buf.add(make_episode(3, rng=2))          # overwrites slot 1
    fresh_prio = buf.priorities()[:2].copy()
    applied = buf.update_priorities(idx, np.array([100.0, 100.0, 3.0, 5.0]), gens)
    assert applied == 2
    pr = buf.priorities()
    assert np.array_equal(pr[:2], fresh_prio)               # new episodes keep their priority
    assert np.allclose(pr[2:], np.array([3.0, 5.0]) + 1e-6)
    assert buf.max_priority == max(before_max, 5.0)          # stale 100s did not count
    with pytest.raises(ValueError, match="another buffer"):
        buf.update_priorities(idx, np.ones(4), gens + 5)


def test_repeated_slot_takes_last_priority():
    buf = make_buffer(capacity=3, n=3, alpha=1.0)
    idx = np.array([1, 1, 1])
    buf.update_priorities(idx, np.array([5.0, 0.5, 2.0]), buf.generations(idx))
    assert buf.priorities()[1] == pytest.approx(2.0 + 1e-6)


def test_fifo_eviction_and_capacity():
    buf = make_buffer(capacity=3)
    slots = []
    for i in range(7):
        ep = make_episode(2, rng=i)
        ep.score = i
        slots.append(buf.add(ep))
        assert len(buf) == min(i + 1, 3)
    assert slots == [0, 1, 2, 0, 1, 2, 0]
    assert [buf[s].score for s in range(3)] == [6, 4, 5]
    assert buf.generations(np.arange(3)).tolist() == [3, 2, 2]
    assert buf.num_added == 7
    with pytest.raises(IndexError):
        buf[3]


def test_new_episode_priority():
    buf = make_buffer(capacity=8, n=2, alpha=0.5)
    assert buf.priorities()[1] == pytest.approx((1.0 + 1e-6) ** 0.5)  # initial_priority
    buf.update_priorities(np.array([0]), np.array([7.0]), buf.generations([0]))
    buf.add(make_episode(2, rng=0))
    assert buf.priorities()[2] == pytest.approx((7.0 + 1e-6) ** 0.5)
    buf.add(make_episode(2, rng=0), priority=9.0)
    assert buf.priorities()[3] == pytest.approx((9.0 + 1e-6) ** 0.5) and buf.max_priority == 9.0
    off = make_buffer(capacity=8, n=1, insert_with_max_priority=False, alpha=1.0)
    off.update_priorities(np.array([0]), np.array([7.0]), off.generations([0]))
    off.add(make_episode(2, rng=0))
    assert off.priorities()[1] == pytest.approx(1.0 + 1e-6)


# ----------------------------------------------------------------------------- sample / collate


def test_sample_is_sample_indices_plus_collate():
    buf = make_buffer(capacity=6, n=9)
    twin = make_buffer(capacity=6, seed=99)
    twin.load_state_dict(buf.state_dict())
    batch = buf.sample(5, learner_id=0)
    slots, gens, w = twin.sample_indices(5)
    ref = collate([twin[s] for s in slots], 0, is_weight=w, indices=slots, generations=gens)
    assert_batches_equal(batch, ref)
    assert batch.obs.shape[:2] == (5, int(batch.length.max()))


def ref_collate_check(batch, episodes, learner_id):
    """Plain per-episode, per-step loop over the padded batch."""
    A = episodes[0].legal.shape[2]
    for b, ep in enumerate(episodes):
        assert batch.length[b] == ep.length
        for t in range(batch.mask.shape[1]):
            if t < ep.length:
                assert batch.mask[b, t]
                assert np.array_equal(batch.obs[b, t], ep.obs[t])
                assert np.array_equal(batch.legal[b, t], ep.legal[t])
                assert np.array_equal(batch.action[b, t], ep.action[t])
                assert batch.acting[b, t] == ep.acting[t]
                assert batch.reward[b, t] == ep.reward[t]
                assert np.array_equal(batch.aux[b, t], ep.aux[t])
                assert np.array_equal(batch.aux_mask[b, t], ep.aux_mask[t])
                assert batch.logp_mu[b, t] == ep.logp_mu[t]
            else:
                assert not batch.mask[b, t]
                assert not batch.obs[b, t].any()
                assert batch.legal[b, t].tolist() == [[False] * (A - 1) + [True]] * 2
                assert batch.action[b, t].tolist() == [A - 1, A - 1]
                assert batch.acting[b, t] == 0 and batch.reward[b, t] == 0
                assert np.all(batch.aux[b, t] == 2) and not batch.aux_mask[b, t].any()
                assert batch.logp_mu[b, t] == 0
        assert batch.train_seat[b].tolist() == [p == learner_id for p in ep.policy_ids]
        assert batch.policy_ids[b].tolist() == list(ep.policy_ids)
        assert batch.policy_versions[b].tolist() == list(ep.policy_versions)


def test_collate_sp_against_loop():
    rng = np.random.default_rng(0)
    eps = [make_episode(T, policy_ids=(2, 2), rng=rng) for T in (5, 1, 9, 3)]
    before = [e.obs.copy() for e in eps]
    batch = collate(eps, learner_id=2, is_weight=np.full(4, 0.5), indices=np.arange(4))
    B, T, D, A, H = 4, 9, 12, 7, 5
    assert batch.obs.shape == (B, T, 2, D) and batch.obs.dtype == np.uint8
    assert batch.legal.shape == (B, T, 2, A) and batch.legal.dtype == bool
    assert batch.aux.shape == (B, T, 2, H) and batch.aux.dtype == np.int64
    assert batch.action.dtype == batch.acting.dtype == np.int64
    assert batch.train_seat.all() and batch.kind == "sp"
    assert batch.is_weight.dtype == np.float32 and np.all(batch.is_weight == 0.5)
    assert batch.generations.tolist() == [-1] * 4
    ref_collate_check(batch, eps, 2)
    assert all(np.array_equal(e.obs, o) for e, o in zip(eps, before, strict=True))


def test_collate_xp_train_seat():
    rng = np.random.default_rng(1)
    eps = [make_episode(4, policy_ids=(0, 3), kind="xp", rng=rng),
           make_episode(6, policy_ids=(3, 0), kind="xp", rng=rng)]
    batch = collate(eps, learner_id=3)
    assert batch.train_seat.tolist() == [[False, True], [True, False]]
    ref_collate_check(batch, eps, 3)
    assert collate(eps, learner_id=0).train_seat.tolist() == [[True, False], [False, True]]
    with pytest.raises(ValueError, match="learner 1 controlled no seat of episode 0"):
        collate(eps, learner_id=1)
    with pytest.raises(ValueError, match="mixed kinds"):
        collate([eps[0], make_episode(3, policy_ids=(0, 0), rng=rng)], learner_id=0)
    with pytest.raises(ValueError, match="is_weight"):
        collate(eps, learner_id=0, is_weight=np.ones(3))
    with pytest.raises(ValueError, match="empty"):
        collate([], learner_id=0)


def test_collate_on_sample_xp_buffer():
    rng = np.random.default_rng(2)
    buf = PrioritizedEpisodeReplay(ReplayConfig(capacity=4), seed=0, kind="xp", owner=3)
    for i in range(4):
        buf.add(make_episode(3 + i, policy_ids=(3, 1) if i % 2 else (1, 3), kind="xp", rng=rng))
    batch = buf.sample(4)  # learner_id defaults to the owner
    ref_collate_check(batch, [buf[int(s)] for s in batch.indices], 3)
    with pytest.raises(ValueError, match="'xp' buffer"):
        buf.add(make_episode(3, policy_ids=(3, 3), rng=rng))
    with pytest.raises(ValueError, match="owner 3 controlled no seat"):
        buf.add(make_episode(3, policy_ids=(1, 2), kind="xp", rng=rng))


# ----------------------------------------------------------------------------- state


def run_calls(buf, seed):
    """The same mixed sequence of calls; returns everything observable."""
    rng = np.random.default_rng(seed)
    out = []
    for step in range(4):
        batch = buf.sample(5, learner_id=0)
        out.append(batch)
        buf.update_priorities(batch.indices, rng.random(5) * 3, batch.generations)
        buf.add(make_episode(int(rng.integers(1, 9)), rng=rng),
                priority=None if step % 2 else float(rng.random()))
    out.append(buf.sample_indices(6))
    return out


def exercised_buffer(**cfg):
    buf = make_buffer(capacity=6, n=9, seed=4, **cfg)
    run_calls(buf, seed=11)
    return buf


def assert_same_future(a, b):
    ra, rb = run_calls(a, seed=12), run_calls(b, seed=12)
    for x, y in zip(ra[:-1], rb[:-1], strict=True):
        assert_batches_equal(x, y)
    for x, y in zip(ra[-1], rb[-1], strict=True):
        assert np.array_equal(x, y)
    assert (a.num_added, a.num_sampled, a.max_priority) == (b.num_added, b.num_sampled, b.max_priority)


def assert_states_equal(s1, s2):
    assert s1.keys() == s2.keys()
    for k in s1:
        if isinstance(s1[k], np.ndarray):
            assert s1[k].dtype == s2[k].dtype and np.array_equal(s1[k], s2[k]), k
        else:
            assert s1[k] == s2[k] and type(s1[k]) is type(s2[k]), k


@pytest.mark.parametrize("norm", ["batch", "buffer"])
def test_state_dict_restores_exactly(norm):
    buf = exercised_buffer(is_weight_norm=norm)
    state = buf.state_dict()
    for v in state.values():  # safe-format contents only
        assert isinstance(v, (np.ndarray, int, float, str))
        assert not (isinstance(v, np.ndarray) and v.dtype.hasobject)
    other = make_buffer(capacity=6, seed=123, n=2, is_weight_norm=norm)
    other.load_state_dict(state)
    assert_states_equal(other.state_dict(), state)
    assert len(other) == len(buf)
    assert_same_future(buf, other)


def test_save_load_file(tmp_path):
    buf = exercised_buffer()
    path = tmp_path / "replay.npz"
    buf.save(path)
    assert sorted(os.listdir(tmp_path)) == ["replay.npz"]  # no temp file left behind
    other = make_buffer(capacity=6, seed=5)
    other.load(path)
    assert_states_equal(other.state_dict(), buf.state_dict())
    assert_same_future(buf, other)
    # overwriting is atomic and a compressed file loads the same
    buf.save(path, compress=True)
    third = make_buffer(capacity=6, seed=6)
    third.load(path)
    assert_states_equal(third.state_dict(), buf.state_dict())


def test_empty_buffer_state_roundtrip(tmp_path):
    buf = make_buffer(capacity=3)
    buf.save(tmp_path / "e.npz")
    other = make_buffer(capacity=3, seed=9)
    other.load(tmp_path / "e.npz")
    assert len(other) == 0
    assert_states_equal(other.state_dict(), buf.state_dict())


def test_damaged_files_raise_clear_errors(tmp_path):
    buf = exercised_buffer()
    path = tmp_path / "r.npz"
    buf.save(path)
    data = path.read_bytes()
    (tmp_path / "trunc.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(StateFileError, match="trunc.npz: truncated or corrupted"):
        make_buffer(capacity=6).load(tmp_path / "trunc.npz")
    with zipfile.ZipFile(path) as zf:
        members = {i.filename: i for i in zf.infolist()}
    for name in ("ep_obs.npy", "tree.npy", "rng_state.npy", "generation.npy"):
        # Flip a byte in the middle of the member's data (after its local header, whose
        # size is 30 + name length + extra-field length, the last two read from the header).
        info = members[name]
        h = info.header_offset
        name_len, extra_len = struct.unpack("<HH", data[h + 26:h + 30])
        pos = h + 30 + name_len + extra_len + info.file_size // 2
        bad = bytearray(data)
        bad[pos] ^= 0xFF
        (tmp_path / "flip.npz").write_bytes(bytes(bad))
        with pytest.raises(StateFileError, match="flip.npz"):
            make_buffer(capacity=6).load(tmp_path / "flip.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip file at all")
    with pytest.raises(StateFileError, match="junk.npz"):
        make_buffer(capacity=6).load(tmp_path / "junk.npz")
    with pytest.raises(FileNotFoundError):
        make_buffer(capacity=6).load(tmp_path / "missing.npz")


def test_bad_state_dicts_name_the_problem():
    state = exercised_buffer().state_dict()
    target = make_buffer(capacity=6, n=1)
    snapshot = target.state_dict()
    for key, value, words in [
        ("tree", None, "missing key 'tree'"),
        ("alpha", 0.5, "alpha is 0.5 in the state"),
        ("capacity", 7, "capacity is 7"),
        ("ep_obs", state["ep_obs"][:-1], "ep_obs has shape"),
        ("size", 99, "inconsistent size"),
        ("rng_state", "{}", "bad rng_state"),
        ("tree", np.zeros(3), "tree shape"),
        ("tree", np.zeros_like(state["tree"]), "tree leaves must be > 0"),
        ("tree", state["tree"] + np.eye(1, len(state["tree"]), 1)[0], "node 1 is .* not the sum"),
    ]:
        broken = dict(state)
        if value is None:
            del broken[key]
        else:
            broken[key] = value
        with pytest.raises(ReplayStateError, match=words):
            target.load_state_dict(broken)
    assert_states_equal(target.state_dict(), snapshot)  # rejected states change nothing


# ----------------------------------------------------------------------------- bad input


def test_bad_episodes_are_rejected():
    buf = make_buffer(capacity=4, n=1)
    ep = make_episode(4, rng=0)
    cases = [
        (dataclasses.replace(ep, obs=ep.obs[:, 0]), "Episode.obs must have 3 dims"),
        (dataclasses.replace(ep, obs=ep.obs.astype(np.float32)), "Episode.obs must have dtype uint8"),
        (dataclasses.replace(ep, legal=ep.legal[:3]), "Episode.legal: expected leading shape"),
        (dataclasses.replace(ep, action=ep.action.astype(np.int64)), "Episode.action must have dtype int16"),
        (dataclasses.replace(ep, acting=np.full(4, 2, np.int8)), "seats 0/1"),
        (dataclasses.replace(ep, policy_ids=(0, 1)), "kind 'sp' with two policies"),
        (make_episode(4, obs_dim=13, rng=0), "buffer holds"),
        ("not an episode", "pbt.base.core.Episode"),
    ]
    for bad, words in cases:
        with pytest.raises((ValueError, TypeError), match=words):
            buf.add(bad)  # type: ignore[arg-type]
    assert len(buf) == 1 and buf.num_added == 1
    for prio, words in [(-1.0, ">= 0"), (float("nan"), "finite")]:
        with pytest.raises(ValueError, match=f"add: priority.*{words}"):
            buf.add(ep, priority=prio)


def test_bad_sample_and_update_arguments():
    buf = make_buffer(capacity=4, n=3)
    with pytest.raises(ValueError, match="batch_size must be >= 1, got 0"):
        buf.sample(0, learner_id=0)
    with pytest.raises(ValueError, match=r"batch_size 4 > episodes stored \(3\)"):
        buf.sample(4, learner_id=0)
    with pytest.raises(ValueError, match="learner_id is required"):
        buf.sample(2)
    idx = np.arange(3)
    g = buf.generations(idx)
    for prios, words in [(np.ones(2), r"expected shape \(3,\)"), (np.array([1, -1, 1.0]), ">= 0"),
                         (np.array([1, np.nan, 1.0]), "finite")]:
        with pytest.raises(ValueError, match=f"priorities: .*{words}"):
            buf.update_priorities(idx, prios, g)
    with pytest.raises(ValueError, match="generations must be"):
        buf.update_priorities(idx, np.ones(3), g[:2])
    with pytest.raises(ValueError, match="slot 3 is not a stored slot"):
        buf.update_priorities(np.array([3]), np.ones(1), np.ones(1, np.int64))
    with pytest.raises(ValueError, match="1-d int"):
        buf.update_priorities(np.array([0.5]), np.ones(1), np.ones(1, np.int64))


def test_config_is_validated_and_documented():
    for data, key in [({"alpha": -1.0}, "alpha"), ({"beta": 1.5}, "beta"), ({"capacity": 0}, "capacity"),
                      ({"priority_eps": 0.0}, "priority_eps"), ({"is_weight_norm": "max"}, "is_weight_norm")]:
        with pytest.raises(ConfigError) as err:
            from_dict(ReplayConfig, data)
        assert err.value.key == key
    docs = field_docs(ReplayConfig)
    assert set(docs) == {f.name for f in dataclasses.fields(ReplayConfig)}
    assert from_dict(ReplayConfig, {"alpha": 0.9, "beta": 0.6}) == ReplayConfig()


# ----------------------------------------------------------------------------- bit-packed obs


def ref_pack(obs):
    """Plain loop: byte j of a row holds bits 8j .. 8j+7, the first in the highest place."""
    *lead, D = obs.shape
    flat = obs.reshape(-1, D)
    out = np.zeros((flat.shape[0], (D + 7) // 8), np.uint8)
    for r in range(flat.shape[0]):
        for d in range(D):
            if flat[r, d]:
                out[r, d // 8] |= 1 << (7 - d % 8)
    return out.reshape(*lead, -1)


def ref_pad_obs(episodes, T):
    """Plain loop: episode b's obs in rows :T_b, zeros after."""
    D = episodes[0].obs.shape[2]
    out = np.zeros((len(episodes), T, 2, D), np.uint8)
    for b, ep in enumerate(episodes):
        for t in range(ep.length):
            for s in range(2):
                out[b, t, s] = ep.obs[t, s]
    return out


@pytest.mark.parametrize("D", [1, 7, 8, 9, 658])
def test_pack_unpack_round_trip_vs_loop(D):
    rng = np.random.default_rng(D)
    obs = rng.integers(0, 2, (6, 2, D), dtype=np.uint8)
    obs[0] = 0
    obs[1] = 1
    bits = pack_obs(obs)
    assert bits.dtype == np.uint8 and bits.shape == (6, 2, packed_width(D)) == (6, 2, -(-D // 8))
    assert np.array_equal(bits, ref_pack(obs))
    back = unpack_obs(bits, D)
    assert back.dtype == np.uint8 and np.array_equal(back, obs)
    # through an EpisodeBatch: the obs travel packed and come back equal
    eps = [make_episode(int(rng.integers(1, 6)), obs_dim=D, rng=rng) for _ in range(4)]
    batch = EpisodeBatch.pack(eps)
    assert batch.obs_dim == D
    assert np.array_equal(batch.steps["obs"], ref_pack(np.concatenate([e.obs for e in eps])))
    for e, u in zip(eps, batch.copy().unpack(), strict=True):
        assert u.obs.dtype == np.uint8 and np.array_equal(u.obs, e.obs)
    with pytest.raises(ValueError, match="cannot hold"):
        unpack_obs(bits, D + 8)


@pytest.mark.parametrize("D", [9, 658])
def test_sample_equals_collate_of_unpacked_episodes(D):
    rng = np.random.default_rng(D)
    cap = 7
    buf = PrioritizedEpisodeReplay(ReplayConfig(capacity=cap), seed=3, kind="sp", owner=0)
    slots: dict[int, object] = {}
    singles = [make_episode(int(rng.integers(1, 9)), obs_dim=D, rng=rng) for _ in range(4)]
    for ep in singles:
        slots[buf.add(ep)] = ep
    packed = [make_episode(int(rng.integers(1, 9)), obs_dim=D, rng=rng) for _ in range(5)]
    for s, ep in zip(buf.add_batch(EpisodeBatch.pack(packed)).tolist(), packed, strict=True):
        slots[s] = ep  # FIFO: overwrites slots 0 and 1
    for s, ep in slots.items():
        assert np.array_equal(buf[s].obs, ep.obs)
    twin = PrioritizedEpisodeReplay(ReplayConfig(capacity=cap), seed=3, kind="sp", owner=0)
    twin.load_state_dict(buf.state_dict())
    for _ in range(3):
        batch = buf.sample(6)
        idx, gens, w = twin.sample_indices(6)
        originals = [slots[int(s)] for s in idx]
        assert_batches_equal(batch, collate(originals, 0, is_weight=w, indices=idx, generations=gens))
        assert np.array_equal(batch.obs, ref_pad_obs(originals, batch.obs.shape[1]))
        ref_collate_check(batch, originals, 0)


def test_collate_packed_equals_collate_unpacked():
    rng = np.random.default_rng(4)
    eps = [make_episode(T, obs_dim=13, rng=rng) for T in (3, 7, 1)]
    records = [dataclasses.replace(e, obs=pack_obs(e.obs)) for e in eps]
    assert_batches_equal(collate(records, 0, obs_dim=13), collate(eps, 0))
    with pytest.raises(ValueError, match="obs_dim 20 packs into 3"):
        collate(records, 0, obs_dim=20)


def test_stored_obs_are_packed():
    rng = np.random.default_rng(5)
    buf = PrioritizedEpisodeReplay(ReplayConfig(capacity=8), seed=0)
    eps = [make_episode(int(rng.integers(1, 9)), obs_dim=658, rng=rng) for _ in range(3)]
    for ep in eps:
        buf.add(ep)
    buf.add_batch(EpisodeBatch.pack(eps))
    steps = 2 * sum(e.length for e in eps)
    nbytes = buf.stored_bytes()
    assert nbytes["obs"] == steps * 2 * 83  # not 2 x 658 a step
    assert nbytes["legal"] == steps * 2 * 7 and nbytes["total"] == sum(
        v for k, v in nbytes.items() if k != "total")
    state = buf.state_dict()
    assert state["dims"][0] == 658 and state["ep_obs"].shape == (steps, 2, 83)
    assert np.array_equal(state["ep_obs"], ref_pack(np.concatenate([e.obs for e in eps + eps])))


def test_non_binary_obs_are_rejected():
    rng = np.random.default_rng(6)
    buf = PrioritizedEpisodeReplay(ReplayConfig(capacity=8), seed=0)
    buf.add(make_episode(3, obs_dim=9, rng=rng))
    before = buf.state_dict()
    bad = make_episode(4, obs_dim=9, rng=rng)
    bad.obs[2, 1, 5] = 7
    with pytest.raises(ValueError, match=r"add: Episode.obs .*binary.*value 7 at index \[2, 1, 5\]"):
        buf.add(bad)
    eps = [make_episode(int(rng.integers(1, 5)), obs_dim=9, rng=rng) for _ in range(4)]
    eps[2].obs[0, 0, 8] = 2
    with pytest.raises(ValueError, match=r"EpisodeBatch.pack: episode 2 .*value 2 at index \[0, 0, 8\]"):
        EpisodeBatch.pack(eps)
    eps[2].obs[0, 0, 8] = 1
    with pytest.raises(ValueError, match="episode 1 has obs width D = 10"):
        EpisodeBatch.pack([eps[0], make_episode(2, obs_dim=10, rng=rng)])
    with pytest.raises(ValueError, match="episode 0: obs must be a .* uint8"):
        EpisodeBatch.pack([dataclasses.replace(eps[0], obs=eps[0].obs.astype(np.int64))])
    with pytest.raises(ValueError, match="step arrays do not concatenate"):
        EpisodeBatch.pack([eps[0], make_episode(2, obs_dim=9, num_actions=8, rng=rng)])
    # add_batch gets bits: it refuses what EpisodeBatch.pack cannot have made
    batch = EpisodeBatch.pack(eps)
    batch.steps["obs"][1, 0, -1] |= 1  # bit 15 of a D = 9 row
    with pytest.raises(ValueError, match="bits set past obs_dim 9"):
        buf.add_batch(batch)
    batch = EpisodeBatch.pack(eps)
    batch.steps["obs"] = unpack_obs(batch.steps["obs"], 9)  # someone forgot to pack
    with pytest.raises(ValueError, match=r"must be bit-packed, \[\d+, 2, 2\] for obs_dim 9"):
        buf.add_batch(batch)
    batch = EpisodeBatch.pack(eps)
    batch.obs_dim = 0
    with pytest.raises(ValueError, match="obs_dim must be a positive int"):
        buf.add_batch(batch)
    assert_states_equal(buf.state_dict(), before)


def test_old_format_state_is_refused(tmp_path):
    buf = exercised_buffer()
    state = buf.state_dict()
    # what a v1 buffer wrote: one byte per observation bit
    old = dict(state, format="trajedi-replay-v1",
               ep_obs=unpack_obs(state["ep_obs"], int(state["dims"][0])))
    target = make_buffer(capacity=6, n=2)
    snapshot = target.state_dict()
    with pytest.raises(ReplayStateError, match="'trajedi-replay-v1' is from an older version"):
        target.load_state_dict(old)
    save_state(tmp_path / "v1.npz", old)
    with pytest.raises(StateFileError, match="older version"):
        target.load(tmp_path / "v1.npz")
    assert_states_equal(target.state_dict(), snapshot)
    with pytest.raises(ReplayStateError, match="format 'something-else', expected 'trajedi-replay-v2'"):
        target.load_state_dict(dict(state, format="something-else"))
    bad_width = dict(state, ep_obs=np.zeros((*state["ep_obs"].shape[:2], 3), np.uint8))
    with pytest.raises(ReplayStateError, match="bit-packed obs of D = 12 need"):
        target.load_state_dict(bad_width)
