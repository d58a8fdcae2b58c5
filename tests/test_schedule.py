"""Coordinator decisions: match mix, warm-up, samples per insert, BR ratio and staleness."""

from __future__ import annotations

import ast
import collections
import types
from pathlib import Path

import numpy as np
import pytest

from pbt.base.config import ConfigError, from_dict
from pbt.base.core import EpisodeSummary, Match, RolloutStats, destinations, route, route_counts
from pbt.schedule import Coordinator, FlowConfig, PopulationConfig, weighted_cycle

REPO = Path(__file__).resolve().parent.parent


def test_weighted_cycle_counts_follow_weights():
    a, b, c = Match((0, 0), "sp"), Match((0, 2), "xp"), Match((2, 2), "sp")
    cyc = weighted_cycle([(a, 1.0), (b, 2.0), (c, 1.0)], 40)
    counts = collections.Counter(cyc)
    assert counts == {a: 10, b: 20, c: 10}
    # smooth: b never appears three times in a row
    assert all(not (cyc[i] == cyc[i + 1] == cyc[i + 2] == b) for i in range(38))


def test_matches_of_algorithm_1():
    coord = Coordinator(PopulationConfig(n_members=3), FlowConfig(), 8, 8)
    counts = collections.Counter(coord.matches())
    # one SP game per policy and one XP game per member per "iteration"
    per = {m: n for m, n in counts.items()}
    sp = [per[Match((i, i), "sp")] for i in range(4)]
    xp = [per[Match((i, 3), "xp")] for i in range(3)]
    assert len(set(sp + xp)) == 1
    no_br = Coordinator(PopulationConfig(n_members=2, train_br=False), FlowConfig(), 8, 8)
    assert set(no_br.matches()) == {Match((0, 0), "sp"), Match((1, 1), "sp")}


def test_destinations():
    assert destinations((1, 1), "sp") == [(1, "sp")]
    assert destinations((2, 0), "xp") == [(2, "xp"), (0, "xp")]


def _stats(episodes, worker=0, steps=100):
    return RolloutStats.collect(worker, steps, 1.0, episodes)


def _ep(ids, kind, versions=(0, 0)):
    return EpisodeSummary(ids, kind, 3, 20, versions, 0)


def test_warmup_samples_per_insert_and_br_rules():
    flow = FlowConfig(warmup_episodes=2, max_samples_per_insert=2.0, br_updates_per_member_update=1.0,
                      br_max_staleness=5)
    coord = Coordinator(PopulationConfig(n_members=2), flow, sp_batch=2, xp_batch=2)
    br = 2
    assert not coord.may_update(0) and coord.blocked[0] == "warmup"
    coord.record_rollout(_stats([_ep((0, 0), "sp")] * 2 + [_ep((1, 1), "sp")] * 2 + [_ep((2, 2), "sp")] * 2))
    assert not coord.may_update(0) and coord.blocked[0] == "warmup"  # XP buffers still empty
    coord.record_rollout(_stats([_ep((0, 2), "xp")] * 2 + [_ep((2, 1), "xp")] * 2))
    # member 0: inserted 2 SP + 2 XP = 4 episodes; bound 2 * 4 = 8 samples; an update draws 4
    assert coord.may_update(0)
    coord.record_update(0, 1, 4)
    assert coord.may_update(0)
    coord.record_update(0, 2, 4)
    assert not coord.may_update(0) and coord.blocked[0] == "samples_per_insert"
    # BR: inserted 2 SP + 4 XP; ratio bound: updates <= 1 * min(member updates), so its k-th
    # update waits for the slowest member's k-th
    assert not coord.may_update(br) and coord.blocked[br] == "br_ratio"  # member 1 has 0: 1 > 0
    coord.record_update(1, 1, 4)
    assert coord.may_update(br)  # 1 <= 1
    coord.record_update(br, 1, 4)
    assert not coord.may_update(br) and coord.blocked[br] == "br_ratio"  # 2 > 1
    coord.record_update(1, 2, 4)
    assert coord.may_update(br)  # 2 <= min(2, 2)
    # staleness: member 0 publishes version 9 while the BR's XP data has member 0 at version 0
    coord.record_publish(0, 9)
    assert coord.member_staleness() == {0: 9, 1: 0}
    assert not coord.may_update(br) and coord.blocked[br] == "member_staleness"
    coord.record_rollout(_stats([_ep((2, 0), "xp", versions=(1, 6))]))
    assert coord.member_staleness()[0] == 3
    assert coord.may_update(br)


def test_state_round_trip_and_warmup_from_stored_sizes():
    flow = FlowConfig(warmup_episodes=2, max_samples_per_insert=0.0, min_samples_per_insert=0.0)
    coord = Coordinator(PopulationConfig(n_members=2), flow, 1, 1)
    coord.record_rollout(_stats([_ep((0, 0), "sp")] * 3 + [_ep((0, 2), "xp", (3, 1))] * 3))
    coord.record_update(0, 5, 10)
    assert coord.may_update(0)
    other = Coordinator(PopulationConfig(n_members=2), flow, 1, 1)
    other.load_state_dict(coord.state_dict())
    assert other.state_dict() == coord.state_dict()
    assert other.may_update(0)
    # restored buffers that hold fewer episodes than were counted (replay not saved, or
    # a rebuilt replay): warm-up counts from what they hold
    other.set_stored({0: {"sp_size": 0, "xp_size": 1}})
    assert not other.may_update(0) and other.blocked[0] == "warmup"
    other.record_rollout(_stats([_ep((0, 0), "sp")] * 2))
    assert not other.may_update(0)  # SP now holds 2, XP still 1 < 2
    other.record_rollout(_stats([_ep((0, 2), "xp", (3, 1))]))
    assert other.may_update(0)
    other.set_stored({0: {"sp_size": 5, "xp_size": 4}})  # restored full: no warm-up
    assert other.may_update(0)


@pytest.mark.parametrize("data, key", [
    ({"n_members": 0}, "n_members"),
    ({"xp_weight": 0.0}, "xp_weight"),
    ({"nmembers": 2}, "nmembers"),
])
def test_population_config_errors(data, key):
    with pytest.raises(ConfigError) as info:
        from_dict(PopulationConfig, data)
    assert info.value.key == key


def test_min_samples_per_insert_holds_rollouts_only_for_free_learners():
    flow = FlowConfig(warmup_episodes=1, min_samples_per_insert=1.0, max_samples_per_insert=4.0)
    coord = Coordinator(PopulationConfig(n_members=1, train_br=False), flow, sp_batch=2, xp_batch=2)
    assert coord.rollouts_allowed()  # nothing inserted yet
    coord.record_rollout(_stats([_ep((0, 0), "sp")] * 4))
    assert not coord.rollouts_allowed()  # learner 0 could update and has sampled 0 < 1 * 4
    coord.record_update(0, 1, 2)
    assert not coord.rollouts_allowed()
    coord.record_update(0, 2, 2)
    assert coord.rollouts_allowed()  # 4 samples >= 1 * 4 inserted
    # a learner held back by warm-up never blocks rollouts
    coord = Coordinator(PopulationConfig(n_members=1, train_br=False),
                        FlowConfig(warmup_episodes=8, min_samples_per_insert=1.0), 2, 2)
    coord.record_rollout(_stats([_ep((0, 0), "sp")] * 4))
    assert coord.rollouts_allowed()
    with pytest.raises(ConfigError, match="min_samples_per_insert"):
        FlowConfig(min_samples_per_insert=5.0, max_samples_per_insert=4.0)


def test_rollout_stats_pack_their_rows():
    rows = [_ep((0, 0), "sp", (1, 1)), _ep((2, 1), "xp", (4, 5))]
    stats = _stats(rows, worker=3)
    assert stats.num_episodes == 2
    assert [r.policy_ids for r in stats.summaries()] == [(0, 0), (2, 1)]
    assert [r.kind for r in stats.summaries()] == ["sp", "xp"]
    coord = Coordinator(PopulationConfig(n_members=2), FlowConfig(), 1, 1)
    coord.record_rollout(stats)
    assert coord.inserted == {(0, "sp"): 1, (2, "xp"): 1, (1, "xp"): 1}
    assert coord.xp_member_version == {0: -1, 1: 5} and coord.xp_partners_of_br == {0: 0, 1: 1}
    assert coord.episodes_by_worker == {3: 2}


# ------------------------------------------------------------------ routing: one rule


def _route_ep(ids, kind):
    # route reads only policy_ids and kind of an episode
    return types.SimpleNamespace(policy_ids=ids, kind=kind)


def test_route_groups_episodes_by_destination_in_order():
    eps = [_route_ep((0, 0), "sp"), _route_ep((0, 2), "xp"), _route_ep((2, 1), "xp"),
           _route_ep((2, 2), "sp"), _route_ep((0, 0), "sp"), _route_ep((1, 2), "xp")]
    groups = route(eps)
    assert groups == {(0, "sp"): [eps[0], eps[4]], (0, "xp"): [eps[1]], (2, "xp"): [eps[1], eps[2], eps[5]],
                      (1, "xp"): [eps[2], eps[5]], (2, "sp"): [eps[3]]}
    assert route([]) == {}


def test_route_counts_agree_with_route():
    rng = np.random.default_rng(0)
    rows = [((0, 0), "sp"), ((1, 1), "sp"), ((2, 2), "sp"), ((0, 2), "xp"), ((2, 0), "xp"), ((2, 1), "xp")]
    picks = [rows[i] for i in rng.integers(0, len(rows), 200)]
    by_route = {dest: len(group) for dest, group in route([_route_ep(*r) for r in picks]).items()}
    ids = np.array([r[0] for r in picks], np.int64)
    is_xp = np.array([r[1] == "xp" for r in picks])
    assert route_counts(ids, is_xp) == by_route
    assert route_counts(np.zeros((0, 2), np.int64), np.zeros(0, bool)) == {}
    # the coordinator counts inserts by the same rule
    coord = Coordinator(PopulationConfig(n_members=2), FlowConfig(), 1, 1)
    coord.record_rollout(_stats([_ep(ids_, kind) for ids_, kind in picks]))
    assert coord.inserted == by_route


def test_routing_is_written_once():
    """`destinations` is called only by `core.route` / `core.route_counts`: every runtime
    routes through those."""
    callers = []
    for path in sorted((REPO / "pbt").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if (isinstance(node, ast.Call) and isinstance(node.func, ast.Name)
                    and node.func.id == "destinations"):
                callers.append(path.name)
    assert callers == ["core.py", "core.py"], callers


# ------------------------------------------------------------------ one owner of flow state


def _writes_into_coord(target: ast.AST) -> bool:
    """Whether an assignment target writes inside a coordinator (`x.coord.attr = ...`,
    `coord.attr[k] += ...`), as opposed to binding the coordinator itself (`self.coord = ...`)."""
    node, chain = target, []
    while isinstance(node, (ast.Attribute, ast.Subscript)):
        chain.append(node.attr if isinstance(node, ast.Attribute) else "[]")
        node = node.value
    if isinstance(node, ast.Name):
        chain.append(node.id)
    return "coord" in chain[1:]


def test_no_code_outside_the_coordinator_writes_its_state():
    offenders = []
    for path in sorted([*(REPO / "pbt").rglob("*.py"), *(REPO / "launch").glob("*.py")]):
        if path.name == "schedule.py":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            targets = (node.targets if isinstance(node, ast.Assign) else
                       [node.target] if isinstance(node, (ast.AugAssign, ast.AnnAssign)) else [])
            offenders += [f"{path.name}:{node.lineno}" for t in targets if _writes_into_coord(t)]
    assert not offenders, f"coordinator state written from outside: {offenders}"
    # the check sees such a write
    assert _writes_into_coord(ast.parse("self.coord.sampled[p] += 3").body[0].target)  # type: ignore[attr-defined]
    assert not _writes_into_coord(ast.parse("self.coord = c").body[0].targets[0])  # type: ignore[attr-defined]


# ------------------------------------------------------------------ Ray: calls in flight


def _ray_coord(cap: int = 2) -> Coordinator:
    """2 members + BR (2); batches of 1 SP + 1 XP episode (2 samples per update); at most
    1 sample per insert; 3 SP games per policy and 3 XP games of each member with the BR."""
    flow = FlowConfig(warmup_episodes=2, max_samples_per_insert=1.0, br_updates_per_member_update=1.0,
                      br_max_staleness=5, max_updates_per_call=cap)
    coord = Coordinator(PopulationConfig(n_members=2), flow, sp_batch=1, xp_batch=1)
    coord.record_rollout(_stats([_ep((0, 0), "sp")] * 3 + [_ep((1, 1), "sp")] * 3 + [_ep((2, 2), "sp")] * 3
                                + [_ep((0, 2), "xp")] * 3 + [_ep((2, 1), "xp")] * 3))
    return coord


# Each row: an operation of the driver, then updates_allowed() of (member0, member1, BR) and
# the updates in flight of each. Inserted: members 3 SP + 3 XP = 6 (bound 6 samples = 3
# updates); BR 3 SP + 6 XP = 9 (bound 9 samples = 4 updates); cap 2 updates per call.
# BR ratio room = 1 * (slowest member's updates) - BR updates - BR updates in flight (exact,
# issue 18 B1: the BR's k-th update waits until the slowest member has finished its k-th; a
# member's updates in flight are not finished, so they do not count for the slowest).
RAY_TABLE = [
    # op                            allowed     in flight   why
    (None,                          (2, 2, 0), (0, 0, 0)),  # cap 2 < room 3; BR: 1*0 - 0 - 0 = 0
    (("reserve", 0, 2),             (1, 2, 0), (2, 0, 0)),  # m0: (6 - 2*2) // 2 = 1
    (("reserve", 0, 1),             (0, 2, 0), (3, 0, 0)),  # m0: 6 committed, 6 + 2 > 6
    (("settle", 0, 2, 1, 2),        (1, 2, 0), (1, 0, 0)),  # drew only 1 of 2: 2 + 1*2 = 4; slowest m1 0
    (("cancel", 0, 1),              (2, 2, 0), (0, 0, 0)),  # m0: (6 - 2) // 2 = 2
    (("reserve", 1, 2),             (2, 1, 0), (0, 2, 0)),  # m1: (6 - 4) // 2 = 1; slowest still 0
    (("settle", 1, 2, 2, 4),        (2, 1, 1), (0, 0, 0)),  # slowest m0 1: BR 1*1 - 0 - 0 = 1
    (("reserve", 2, 1),             (2, 1, 0), (0, 0, 1)),  # BR: 1 - 0 - 1 = 0
    (("cancel", 2, 1),              (2, 1, 1), (0, 0, 0)),  # a lost call frees its room
    (("reserve", 2, 1),             (2, 1, 0), (0, 0, 1)),  # BR: 1 - 0 - 1 = 0
    (("settle", 2, 1, 1, 2),        (2, 1, 0), (0, 0, 0)),  # BR: 1 - 1 - 0 = 0
]


def test_ray_scheduling_table():
    coord = _ray_coord()
    for op, allowed, in_flight in RAY_TABLE:
        if op is not None:
            getattr(coord, op[0])(*op[1:])
        got = tuple(coord.updates_allowed(p) for p in (0, 1, 2))
        assert got == allowed and tuple(coord.in_flight[p] for p in (0, 1, 2)) == in_flight, (op, got)
    assert coord.updates == {0: 1, 1: 2, 2: 1} and coord.sampled == {0: 2, 1: 4, 2: 2}
    # a member held by samples per insert says so, and so does a BR at its ratio bound (m0's 2
    # updates in flight are not done: the slowest is still m0 with 1)
    coord.reserve(0, 2)
    assert coord.updates_allowed(0) == 0 and coord.blocked[0] == "samples_per_insert"
    assert not coord.may_update(2) and coord.blocked[2] == "br_ratio"
    # once they are (m0 3, m1 2: slowest 2), the BR has room 2 - 1 = 1, which a call in flight
    # takes (in flight counts the same way for both bounds)
    coord.settle(0, 2, 3, 4)
    assert coord.updates_allowed(2) == 1
    coord.reserve(2, 1)
    assert not coord.may_update(2) and coord.blocked[2] == "br_ratio"


def test_ray_reservations_are_checked_and_not_checkpointed():
    coord = _ray_coord()
    with pytest.raises(ValueError, match="reserve"):
        coord.reserve(0, 0)
    with pytest.raises(ValueError, match="were not reserved"):
        coord.settle(0, 1, 1, 2)
    coord.reserve(0, 2)
    with pytest.raises(ValueError, match="were not reserved"):
        coord.cancel(0, 3)
    state = coord.state_dict()
    assert set(state) == {"env_steps", "episodes", "inserted", "sampled", "updates", "published",
                          "xp_member_version", "episodes_by_worker", "xp_partners_of_br"}
    other = Coordinator(coord.pop, coord.flow, 1, 1)
    other.load_state_dict(state)
    assert other.in_flight == {0: 0, 1: 0, 2: 0} and other.sampled == coord.sampled


def test_ray_cap_is_a_config_key():
    assert FlowConfig().max_updates_per_call == 8
    assert _ray_coord(cap=1).updates_allowed(0) == 1
    big = _ray_coord(cap=100)
    assert big.updates_allowed(0) == 3 and big.updates_allowed(2) == 0  # room, not the cap
    big.record_update(0, 3, 0)
    big.record_update(1, 3, 0)
    assert big.updates_allowed(2) == 3  # BR ratio room 1 x 3 < samples room 9 // 2 = 4
    with pytest.raises(ConfigError) as info:
        from_dict(FlowConfig, {"max_updates_per_call": 0})
    assert info.value.key == "max_updates_per_call" and "\n" not in str(info.value)


# ------------------------------------------------------------------ boundaries


def _br_coord(**flow) -> Coordinator:
    """2 members + BR, warm, no samples-per-insert bound; the BR's XP data has both members at
    version 0 (published -1 counts as 0)."""
    coord = Coordinator(PopulationConfig(n_members=2),
                        FlowConfig(warmup_episodes=1, max_samples_per_insert=0.0, **flow), 1, 1)
    coord.record_rollout(_stats([_ep((2, 2), "sp"), _ep((0, 0), "sp"), _ep((1, 1), "sp"),
                                 _ep((0, 2), "xp"), _ep((2, 1), "xp")]))
    return coord


@pytest.mark.parametrize("version, allowed", [(0, True), (4, True), (5, True), (6, False), (7, False)])
def test_br_staleness_boundary(version, allowed):
    """The BR waits only while a member is staler than br_max_staleness (5): 5 updates old
    is fine, 6 is not."""
    coord = _br_coord(br_max_staleness=5, br_updates_per_member_update=0.0)
    coord.record_publish(0, version)
    assert coord.member_staleness() == {0: version, 1: 0}
    assert coord.may_update(2) is allowed
    assert (coord.updates_allowed(2) > 0) is allowed
    assert coord.blocked.get(2) == (None if allowed else "member_staleness")


def test_br_waits_for_xp_data_of_every_member():
    # no ratio bound: the members have no updates, which would hold the BR first
    coord = Coordinator(PopulationConfig(n_members=2), FlowConfig(warmup_episodes=1, max_samples_per_insert=0.0,
                                                                  br_updates_per_member_update=0.0), 1, 1)
    coord.record_rollout(_stats([_ep((2, 2), "sp"), _ep((0, 2), "xp")]))
    assert coord.member_staleness() == {0: 0, 1: -1}
    assert not coord.may_update(2) and coord.blocked[2] == "member_staleness"


@pytest.mark.parametrize("ratio, slowest, br_updates, allowed, room", [
    (1.0, 2, 1, True, 1), (1.0, 2, 2, False, 0), (1.0, 1, 0, True, 1), (1.0, 0, 0, False, 0),
    (0.5, 3, 0, True, 1), (0.5, 3, 1, False, 0), (2.0, 2, 3, True, 1), (2.0, 2, 4, False, 0),
    (1.0, 5, 0, True, 5),
])
def test_br_ratio_boundary(ratio, slowest, br_updates, allowed, room):
    """BR updates <= ratio * (slowest member's updates) after its next update, exactly (issue
    18 B1; at ratio 1 the BR's k-th update waits for the slowest member's k-th): 1 x 2 allows a
    2nd, not a 3rd; 0 allows none; 0.5 x 3 = 1.5 a 1st, not a 2nd. The room of one call is what
    is left of that bound (int of it)."""
    coord = _br_coord(br_updates_per_member_update=ratio, max_updates_per_call=100)
    coord.record_update(0, slowest, 0)
    coord.record_update(1, slowest + 7, 0)
    coord.record_update(2, br_updates, 0)
    coord.record_publish(0, slowest)  # keep staleness at 0: the BR data saw this version
    coord.record_publish(1, slowest + 7)
    coord.record_rollout(_stats([_ep((0, 2), "xp", (slowest, 0)), _ep((2, 1), "xp", (0, slowest + 7))]))
    assert coord.may_update(2) is allowed
    assert coord.blocked.get(2) == (None if allowed else "br_ratio")
    assert coord.updates_allowed(2) == room


@pytest.mark.parametrize("sampled, allowed, room", [(0, True, 4), (4, True, 2), (5, True, 1), (6, True, 1),
                                                    (7, False, 0), (8, False, 0)])
def test_samples_per_insert_boundary(sampled, allowed, room):
    """One member, 4 SP episodes inserted, 2 samples per insert: a bound of 8 samples. An
    update (2 samples) may bring the count to the bound exactly, not one sample past it."""
    coord = Coordinator(PopulationConfig(n_members=1, train_br=False),
                        FlowConfig(warmup_episodes=1, max_samples_per_insert=2.0), sp_batch=2, xp_batch=2)
    coord.record_rollout(_stats([_ep((0, 0), "sp")] * 4))
    coord.record_update(0, 1, sampled)
    assert coord.may_update(0) is allowed
    assert coord.blocked.get(0) == (None if allowed else "samples_per_insert")
    assert coord.updates_allowed(0) == room


def test_samples_per_insert_counts_calls_in_flight():
    coord = Coordinator(PopulationConfig(n_members=1, train_br=False),
                        FlowConfig(warmup_episodes=1, max_samples_per_insert=2.0), sp_batch=2, xp_batch=2)
    coord.record_rollout(_stats([_ep((0, 0), "sp")] * 4))
    coord.reserve(0, 3)  # 6 of the 8 samples reserved
    assert coord.may_update(0) and coord.updates_allowed(0) == 1
    coord.reserve(0, 1)
    assert not coord.may_update(0) and coord.updates_allowed(0) == 0


@pytest.mark.parametrize("sp, xp, allowed", [(3, 3, True), (2, 3, False), (3, 2, False), (4, 4, True),
                                             (0, 0, False)])
def test_warmup_boundary(sp, xp, allowed):
    """warmup_episodes = 3: a learner updates once its SP buffer and its XP buffer each hold 3."""
    coord = Coordinator(PopulationConfig(n_members=1),
                        FlowConfig(warmup_episodes=3, max_samples_per_insert=0.0), 1, 1)
    coord.record_rollout(_stats([_ep((0, 0), "sp")] * sp + [_ep((0, 1), "xp")] * xp))
    assert coord.may_update(0) is allowed
    assert coord.blocked.get(0) == (None if allowed else "warmup")


def test_warmup_boundary_after_a_restore():
    """Warm-up counts what the buffers hold (set_stored), with the same boundary."""
    coord = Coordinator(PopulationConfig(n_members=1, train_br=False),
                        FlowConfig(warmup_episodes=3, max_samples_per_insert=0.0), 1, 1)
    coord.record_rollout(_stats([_ep((0, 0), "sp")] * 10))
    coord.set_stored({0: {"sp_size": 0}})
    coord.record_rollout(_stats([_ep((0, 0), "sp")] * 2))
    assert not coord.may_update(0)
    coord.record_rollout(_stats([_ep((0, 0), "sp")]))
    assert coord.may_update(0)


@pytest.mark.parametrize("sampled, allowed", [(3, False), (4, True), (5, True)])
def test_min_samples_per_insert_boundary(sampled, allowed):
    """Rollouts wait while a free learner has sampled fewer than 1.0 x its 4 inserts."""
    coord = Coordinator(PopulationConfig(n_members=1, train_br=False),
                        FlowConfig(warmup_episodes=1, min_samples_per_insert=1.0, max_samples_per_insert=4.0),
                        sp_batch=1, xp_batch=1)
    coord.record_rollout(_stats([_ep((0, 0), "sp")] * 4))
    coord.record_update(0, 1, sampled)
    assert coord.rollouts_allowed() is allowed
