"""Flow control has one owner (issue 18 B1, B3): the Coordinator's bounds against plain-loop
references, its serial passes and Ray decisions on hand-worked sequences, the serial runtime
honouring min_samples_per_insert, and `Replay.sample`'s one behaviour while a buffer is short."""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest
from helpers import make_episode

from pbt.base.config import load_config
from pbt.base.core import EpisodeSummary, RolloutStats
from pbt.builder import make_buffers
from pbt.pool_config import PoolConfig
from pbt.runner import SerialRunner
from pbt.schedule import (
    MATCH_CYCLE_MAX,
    SERIAL_MAX_PASSES,
    Coordinator,
    FlowConfig,
    PopulationConfig,
)

REPO = Path(__file__).resolve().parent.parent
POOL_BR = REPO / "configs" / "zsc2" / "pool_br.yaml"
TINY = ["budget.max_cpu_s=0", "budget.total_env_steps=960", "rollout.games_per_worker=16",
        "rollout.steps_per_call=10", "flow.warmup_episodes=16", "learner.batch_size=8",
        "xp_batch_size=8", "eval.games=8", "logging.progress_every_s=600", "eval.figures=false"]


def _stats(rows: list[tuple[tuple[int, int], str]], versions=(0, 0)) -> RolloutStats:
    return RolloutStats.collect(0, 10, 1.0, [EpisodeSummary(ids, kind, 3, 2, versions, 0)  # type: ignore[arg-type]
                                             for ids, kind in rows])


def _insert(coord: Coordinator, sp: dict[int, int], xp: dict[int, int]) -> None:
    """Route sp[p] SP games of policy p, and xp[i] XP games of member i with the BR (member
    versions at their latest publication, so the BR sees no staleness)."""
    rows = [((p, p), "sp") for p, n in sp.items() for _ in range(n)]
    rows += [((i, coord.br), "xp") for i, n in xp.items() for _ in range(n)]
    for ids, kind in rows:
        coord.record_rollout(_stats([(ids, kind)], versions=(max(coord.published.get(ids[0], 0), 0), 0)))


# ------------------------------------------------------------------ the bounds, by a plain loop


def _reference_allowed(c: Coordinator, p: int, cap: int) -> int:
    """updates_allowed by counting updates one at a time while every rule of docs/design.md §9
    still holds after the next one (calls in flight counted as done)."""
    plan = c.plans[p]
    if not plan.learns:
        return 0
    sp_now = c.inserted.get((p, "sp"), 0) - c.warm_offset.get((p, "sp"), 0)
    xp_now = c.inserted.get((p, "xp"), 0) - c.warm_offset.get((p, "xp"), 0)
    warm = c.flow.warmup_episodes
    if sp_now < max(warm, plan.sp) or (plan.xp > 0 and xp_now < max(warm, plan.xp)):
        return 0
    if p == c.br:
        stale = c.member_staleness()
        if any(s < 0 or s > c.flow.br_max_staleness for s in stale.values()):
            return 0
    inserted = c.inserted.get((p, "sp"), 0) + c.inserted.get((p, "xp"), 0)
    learning = [c.updates[i] for i in range(c.pop.n_members) if i not in c.pop.fixed_ids]
    k = 0
    while k < cap:
        drawn = c.sampled[p] + (c.in_flight[p] + k + 1) * (plan.sp + plan.xp)
        if c.flow.max_samples_per_insert > 0 and drawn > c.flow.max_samples_per_insert * inserted:
            break
        br_updates = c.updates[p] + c.in_flight[p] + k + 1
        if (p == c.br and c.flow.br_updates_per_member_update > 0 and learning
                and br_updates > c.flow.br_updates_per_member_update * min(learning)):
            break
        k += 1
    return k


def test_bounds_match_a_plain_loop_on_random_states():
    rng = np.random.default_rng(0)
    for _ in range(1500):
        flow = FlowConfig(warmup_episodes=int(rng.integers(1, 6)),
                          max_samples_per_insert=float(rng.choice([0.0, 0.7, 1.0, 1.3, 2.0, 6.0])),
                          br_updates_per_member_update=float(rng.choice([0.0, 0.5, 1.0, 1.5, 3.0])),
                          br_max_staleness=int(rng.integers(0, 4)), max_updates_per_call=int(rng.integers(1, 12)))
        coord = Coordinator(PopulationConfig(n_members=2, br_weighting="equal"), flow,
                            int(rng.integers(1, 4)), int(rng.integers(1, 4)))
        for p in coord.policy_ids:  # a state as the runtimes leave it (writes test-side only)
            for kind in ("sp", "xp"):
                coord.inserted[(p, kind)] = int(rng.integers(0, 12))
            coord.sampled[p] = int(rng.integers(0, 30))
            coord.updates[p] = int(rng.integers(0, 8))
            coord.in_flight[p] = int(rng.integers(0, 3))
        for i in range(2):
            coord.published[i] = int(rng.integers(-1, 6))
            coord.xp_member_version[i] = int(rng.integers(-1, 6))
        for p in coord.policy_ids:
            want = _reference_allowed(coord, p, flow.max_updates_per_call)
            assert coord.updates_allowed(p) == want, (p, coord.state_dict(), coord.in_flight)
            assert coord.may_update(p) == (_reference_allowed(coord, p, 1) == 1)
            assert (p in coord.blocked) == (want == 0)


def test_ray_driver_never_breaks_a_bound():
    """A random Ray-like driver (decide, reserve, then settle / short settle / cancel in any
    order, rollouts landing between): after every step the BR's updates, its calls in flight
    counted, stay <= ratio x slowest member, and every learner's drawn plus reserved
    samples <= max_samples_per_insert x its inserts."""
    rng = np.random.default_rng(1)
    flow = FlowConfig(warmup_episodes=2, max_samples_per_insert=1.5, br_updates_per_member_update=1.0,
                      br_max_staleness=1000, max_updates_per_call=3, max_inflight_updates=2)
    coord = Coordinator(PopulationConfig(n_members=2, br_weighting="equal"), flow, 1, 1)
    calls: list[tuple[int, int]] = []  # (policy, updates asked)
    for _ in range(600):
        step = rng.integers(3)
        if step == 0:
            _insert(coord, {p: int(rng.integers(0, 2)) for p in coord.policy_ids},
                    {i: int(rng.integers(0, 2)) for i in range(2)})
        elif step == 1:
            busy = {p: sum(1 for q, _ in calls if q == p) for p in coord.policy_ids}
            for p, k in coord.decide({0: 0}, busy).updates.items():
                assert busy[p] < flow.max_inflight_updates
                if k > 0:
                    coord.reserve(p, k)
                    calls.append((p, k))
        elif calls:
            p, k = calls.pop(int(rng.integers(len(calls))))
            if rng.random() < 0.2:
                coord.cancel(p, k)
            else:
                done = int(rng.integers(0, k + 1))  # a call may stop early
                coord.settle(p, k, coord.updates[p] + done, 2 * done)
        slowest = min(coord.updates[0], coord.updates[1])
        assert coord.updates[2] + coord.in_flight[2] <= 1.0 * slowest
        for p in coord.policy_ids:
            inserted = coord.inserted.get((p, "sp"), 0) + coord.inserted.get((p, "xp"), 0)
            assert coord.sampled[p] + 2 * coord.in_flight[p] <= 1.5 * inserted
    assert min(coord.updates.values()) > 10  # the driver did run updates


# ------------------------------------------------------------------ serial passes


def _run_round(coord: Coordinator, per_update: int) -> list[list[int]]:
    passes = []
    for ready in coord.serial_round():
        passes.append(ready)
        for p in ready:
            coord.record_update(p, coord.updates[p] + 1, per_update)
    return passes


def test_serial_round_hand_worked():
    """1 member + BR, batches 1 SP + 1 XP, 1 sample per insert. Member: 2 SP + 2 XP = room for
    2 updates. BR: 6 SP + 2 XP = room for 4, but ratio 1: its k-th update waits for the
    member's k-th, counted at the start of each pass (a pass decides before any update runs),
    so the BR is always one pass behind the member."""
    flow = FlowConfig(warmup_episodes=1, max_samples_per_insert=1.0, br_updates_per_member_update=1.0)
    coord = Coordinator(PopulationConfig(n_members=1, br_weighting="equal"), flow, 1, 1)
    _insert(coord, {0: 2, 1: 6}, {0: 2})
    # BR's next update n+1 <= 1 x member's updates m at the pass start:
    # pass 1 (m 0): BR 1 > 0 waits; pass 2 (m 1): 1 <= 1; pass 3: member at its bound (4 + 2 > 4),
    # BR 2 <= 2; pass 4: BR 3 > 2, member still at its bound: no pass
    assert _run_round(coord, 2) == [[0], [0, 1], [1]]
    assert coord.updates == {0: 2, 1: 2} and coord.blocked == {0: "samples_per_insert", 1: "br_ratio"}
    _insert(coord, {0: 2}, {})  # room for the member's 3rd update (6 inserted: 6 >= 2 x 3)
    # pass 1 (m 2): BR 3 > 2 waits; pass 2 (m 3): 3 <= 3, member at its bound (6 + 2 > 6);
    # then BR 4 > 3: held by the ratio, though its samples allow one more (6 + 2 <= 8)
    assert _run_round(coord, 2) == [[0], [1]]
    assert coord.updates == {0: 3, 1: 3} and coord.blocked == {0: "samples_per_insert", 1: "br_ratio"}
    _insert(coord, {0: 2}, {})  # room for the member's 4th (8 inserted)
    # pass 1 (m 3): BR 4 > 3 waits; pass 2 (m 4): 4 <= 4 and 6 + 2 <= 8; then BR 8 + 2 > 8
    assert _run_round(coord, 2) == [[0], [1]]
    assert coord.updates == {0: 4, 1: 4} and coord.blocked[1] == "samples_per_insert"  # 8 of 8


def _old_serial_round(c: Coordinator) -> list[list[int]]:
    """The serial loop before issue 18 (pbt/runner.py), with its may_update inlined and its
    BR ratio bound made exact as issue 18 B1 asks: passes of every policy allowed by the
    bounds, decided before any of them updates; without a samples-per-insert bound, one pass."""
    passes = []
    for _ in range(10_000):
        ready = []
        for p in c.policy_ids:
            spb, xpb = c.batch_sizes(p)
            sp_in, xp_in = c.inserted.get((p, "sp"), 0), c.inserted.get((p, "xp"), 0)
            warm = c.flow.warmup_episodes
            if sp_in < max(warm, spb) or (xpb > 0 and xp_in < max(warm, xpb)):
                continue
            spi = c.flow.max_samples_per_insert
            if spi > 0 and c.sampled[p] + spb + xpb > spi * (sp_in + xp_in):
                continue
            if p == c.br:
                slowest = min(c.updates[i] for i in range(c.pop.n_members))
                ratio = c.flow.br_updates_per_member_update
                # the old loop allowed ratio x slowest + 1; the bound is now exact (issue 18
                # B1), the rest of the loop is as it was
                if ratio > 0 and c.updates[p] + 1 > ratio * slowest:
                    continue
                if any(s < 0 or s > c.flow.br_max_staleness for s in c.member_staleness().values()):
                    continue
            ready.append(p)
        if not ready:
            break
        passes.append(ready)
        for p in ready:
            c.record_update(p, c.updates[p] + 1, sum(c.batch_sizes(p)))
        if c.flow.max_samples_per_insert <= 0:
            break
    return passes


@pytest.mark.parametrize("spi, ratio", [(1.0, 1.0), (2.5, 1.0), (1.3, 0.5), (0.0, 1.0), (3.0, 2.0)])
def test_serial_round_is_the_old_loop_without_min_samples(spi, ratio):
    """min_samples_per_insert 0 (the default): the same passes as the loop it replaced (with
    the exact BR bound), round after round of random inserts: serial_round changes no serial
    result beyond what the bound itself changes (tests/test_digest.py)."""
    rng = np.random.default_rng(int(spi * 10 + ratio))
    flow = FlowConfig(warmup_episodes=3, max_samples_per_insert=spi, br_updates_per_member_update=ratio,
                      br_max_staleness=1000)
    new, old = (Coordinator(PopulationConfig(n_members=2, br_weighting="equal"), flow, 2, 1) for _ in "ab")
    for _ in range(40):
        sp = {p: int(rng.integers(0, 4)) for p in new.policy_ids}
        xp = {i: int(rng.integers(0, 4)) for i in range(2)}
        _insert(new, sp, xp)
        _insert(old, sp, xp)
        assert _run_round(new, 3) == _old_serial_round(old)
        assert new.updates == old.updates
    assert min(new.updates.values()) > 5


@pytest.mark.parametrize("low, passes", [(0.0, 1), (1.0, 2), (1.5, 3), (2.0, 4)])
def test_serial_round_honours_min_samples_per_insert(low, passes):
    """One member, SP batch 2, no upper bound, 4 games inserted: one pass per round, unless the
    member must first sample low x 4 episodes (2 per update) before the next rollouts."""
    flow = FlowConfig(warmup_episodes=1, max_samples_per_insert=0.0, min_samples_per_insert=low)
    coord = Coordinator(PopulationConfig(n_members=1, train_br=False), flow, 2, 2)
    _insert(coord, {0: 4}, {})
    assert _run_round(coord, 2) == [[0]] * passes
    assert coord.rollouts_allowed()
    _insert(coord, {0: 2}, {})  # 6 inserted, 2 * passes drawn
    need = max(int(np.ceil((low * 6 - 2 * passes) / 2)), 1)
    assert _run_round(coord, 2) == [[0]] * need


def test_serial_round_stops_at_its_pass_cap():
    """Updates that draw nothing (a replay that cannot fill a batch) never satisfy
    min_samples_per_insert: the round stops after SERIAL_MAX_PASSES passes all the same."""
    flow = FlowConfig(warmup_episodes=1, max_samples_per_insert=0.0, min_samples_per_insert=1.0)
    coord = Coordinator(PopulationConfig(n_members=1, train_br=False), flow, 1, 1)
    _insert(coord, {0: 2}, {})
    assert len(_run_round(coord, 0)) == SERIAL_MAX_PASSES


def test_serial_runtime_holds_rollouts_until_learners_catch_up(tmp_path: Path):
    """A tiny serial matrix-game run without an upper bound: with min_samples_per_insert 2,
    every round of rollouts after the first starts with every learner that may update at
    >= 2 samples per insert; without it the learners fall behind (one update per round)."""

    def behind_at_rollouts(low: float) -> int:
        cfg = load_config(PoolConfig, POOL_BR, overrides=[*TINY, "flow.max_samples_per_insert=0",
                                                          f"flow.min_samples_per_insert={low}"])
        runner = SerialRunner(cfg, tmp_path / f"run{low}", log=lambda _: None)
        c, behind = runner.coord, [0]
        worker = runner.workers[0]
        play = worker.run

        def run(num_steps):  # type: ignore[no-untyped-def]
            for p in c.policy_ids:
                inserted = c.inserted.get((p, "sp"), 0) + c.inserted.get((p, "xp"), 0)
                if c.may_update(p) and c.sampled[p] < 2.0 * inserted:
                    behind[0] += 1
            return play(num_steps)

        worker.run = run  # type: ignore[method-assign]
        summary = runner.run()
        assert all(u > 0 for u in summary.updates.values()), summary.updates
        return behind[0]

    assert behind_at_rollouts(2.0) == 0
    assert behind_at_rollouts(0.0) > 0  # the check above can fail


# ------------------------------------------------------------------ Ray decisions


def test_decide_applies_the_inflight_caps():
    flow = FlowConfig(warmup_episodes=1, max_samples_per_insert=10.0, max_inflight_rollouts=2,
                      max_inflight_updates=1, max_updates_per_call=3, br_max_staleness=1000)
    coord = Coordinator(PopulationConfig(n_members=2, br_weighting="equal"), flow, 1, 1)
    _insert(coord, {0: 2, 1: 2, 2: 2}, {0: 2, 1: 2})
    d = coord.decide({0: 0, 1: 1, 2: 3}, {0: 1})
    assert d.rollouts == {0: 2, 1: 1, 2: 0}
    # member 0 is at its cap (not asked); BR: 0 + 1 > 1 x 0, its 1st waits for the slowest's 1st
    assert d.updates == {1: 3, 2: 0}
    coord.record_update(0, 1, 2)
    coord.record_update(1, 1, 2)
    assert coord.decide({0: 0, 1: 1, 2: 3}, {0: 1}).updates == {1: 3, 2: 1}  # BR: 1 x 1 - 0
    # min_samples_per_insert holds every rollout call while a free learner is below it
    low = Coordinator(coord.pop, FlowConfig(warmup_episodes=1, max_samples_per_insert=10.0,
                                            min_samples_per_insert=1.0, br_max_staleness=1000), 1, 1)
    _insert(low, {0: 2, 1: 2, 2: 2}, {0: 2, 1: 2})
    assert low.decide({0: 0, 1: 0}, {}).rollouts == {0: 0, 1: 0}


def test_match_cycle_length():
    """8 positions for the rarest match, at most MATCH_CYCLE_MAX in all."""
    assert len(Coordinator(PopulationConfig(n_members=2), FlowConfig(), 1, 1).matches()) == 5 * 8
    rare = Coordinator(PopulationConfig(n_members=2, xp_weight=0.5), FlowConfig(), 1, 1)
    assert len(rare.matches()) == round(8 * 4 / 0.5)
    tiny = Coordinator(PopulationConfig(n_members=2, xp_weight=0.01), FlowConfig(), 1, 1)
    assert len(tiny.matches()) == MATCH_CYCLE_MAX


def test_runtimes_enforce_no_flow_rule():
    """The runners and actors name no bound, cap or gate: they ask the coordinator (decide,
    serial_round) and enforce nothing themselves."""
    rules = {"can_sample", "may_update", "updates_allowed", "rollouts_allowed", "max_inflight_rollouts",
             "max_inflight_updates", "max_samples_per_insert", "min_samples_per_insert",
             "br_updates_per_member_update", "warmup_episodes"}
    found = []
    for name in ("runner.py", "ray_runtime.py", "ray_actors.py", "supervisor.py", "trainer.py"):
        tree = ast.parse((REPO / "pbt" / name).read_text())
        found += [f"{name}:{n.lineno} {n.attr}" for n in ast.walk(tree)
                  if isinstance(n, ast.Attribute) and n.attr in rules]
        found += [f"{name}:{n.lineno} range({n.args[0].value})" for n in ast.walk(tree)
                  if isinstance(n, ast.Call) and isinstance(n.func, ast.Name) and n.func.id == "range"
                  and n.args and isinstance(n.args[0], ast.Constant)]
    assert not found, found


# ------------------------------------------------------------------ Replay.sample while short


def test_replay_sample_is_none_while_a_buffer_is_short():
    """`PolicyBuffers.sample` (core.Replay): None while either buffer holds fewer episodes than
    its batch, drawing nothing; the first batch after is the one a buffer never asked early
    draws."""
    cfg = load_config(PoolConfig, POOL_BR, overrides=TINY)  # batches 8 SP + 8 XP for member 0
    asked, fresh = make_buffers(cfg, 0), make_buffers(cfg, 0)
    sp = [make_episode(4, policy_ids=(0, 0), kind="sp", rng=i) for i in range(8)]
    xp = [make_episode(4, policy_ids=(0, 2), kind="xp", rng=100 + i) for i in range(8)]
    asked.add(sp[:7] + xp[:7])
    assert asked.sample() is None  # both short
    asked.add(sp[7:])
    assert asked.sample() is None  # SP full, XP short: the SP batch is not drawn either
    assert asked.xp is not None and asked.sp.num_sampled == 0 and asked.xp.num_sampled == 0
    asked.add(xp[7:])
    fresh.add(sp + xp)
    got, want = asked.sample(), fresh.sample()
    assert got is not None and want is not None
    assert np.array_equal(got[0].indices, want[0].indices)
    assert got[1] is not None and want[1] is not None
    assert np.array_equal(got[1].indices, want[1].indices)
