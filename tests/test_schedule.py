"""Coordinator decisions: match mix, warm-up, samples per insert, BR ratio and staleness."""

from __future__ import annotations

import collections

import pytest

from pbt.config import ConfigError, from_dict
from pbt.core import EpisodeSummary, Match, RolloutStats, destinations
from pbt.schedule import Coordinator, FlowConfig, PopulationConfig, weighted_cycle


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
    # BR: inserted 2 SP + 4 XP; ratio bound: updates <= 1 * min(member updates) + 1
    assert coord.may_update(br)  # member 1 has 0 updates: BR may do its first
    coord.record_update(br, 1, 4)
    assert not coord.may_update(br) and coord.blocked[br] == "br_ratio"
    coord.record_update(1, 1, 4)
    assert coord.may_update(br)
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
