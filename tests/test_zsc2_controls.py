"""The two controls of the matrix-game study (configs/zsc2, docs/matrix_env.md, issue 20 item 7).

- `trajedi_no_xp` (`population.member_xp: false`): the members' learners get no XP batches and
  keep no XP buffer; the BR still trains on every XP game. Checked against counts by hand.
- `fixed_pool_br` (`population.fixed_members`): scripted members that play their [row, col]
  cell (1-based) exactly, never explore and never update; only the BR learns.

Both are decided by `pbt.schedule.batch_plan` alone (the coordinator, the buffers, the learners,
the preflight estimate and PoolConfig's checks ask it).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from pbt.base.config import ConfigError, load_config
from pbt.base.core import EpisodeSummary, Match, RolloutStats
from pbt.builder import env_dims, fixed_member_weights, make_learner, make_worker
from pbt.pool_config import PoolConfig
from pbt.runner import SerialRunner
from pbt.schedule import BatchPlan, Coordinator, FlowConfig, PopulationConfig, batch_plan

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

ZSC2 = ROOT / "configs" / "zsc2"
# a run of a few seconds: small batches and warm-up, a step budget instead of CPU seconds
TINY = ["budget.max_cpu_s=0", "budget.total_env_steps=960", "rollout.games_per_worker=16",
        "rollout.steps_per_call=10", "flow.warmup_episodes=16", "learner.batch_size=8",
        "xp_batch_size=8", "eval.games=8", "logging.progress_every_s=600",
        "flow.max_samples_per_insert=1.0", "eval.figures=false"]


def _cfg(name: str, *overrides: str) -> PoolConfig:
    return load_config(PoolConfig, ZSC2 / f"{name}.yaml", overrides=[*TINY, *overrides])


def _evaluate(method: str, run: Path, out: Path, agents: str = "auto") -> dict:
    from launch import evaluate

    assert evaluate.main(["--method", method, str(run), "--games", "8", "--threads", "1",
                          "--agents", agents, "--out", str(out)]) == 0
    return json.loads((out / "results.json").read_text())["methods"][method]


# ------------------------------------------------------------------ member_xp: false

def test_batch_plan_without_member_xp():
    """Members: (sp, 0), no XP buffer; the BR's eq7 plan is unchanged (43 + 85 of 64 + 64)."""
    on, off = PopulationConfig(n_members=2), PopulationConfig(n_members=2, member_xp=False)
    for p in (0, 1):
        assert batch_plan(on, p, 64, 64) == BatchPlan(64, 64, 1.0, 1.0)
        assert batch_plan(off, p, 64, 64) == BatchPlan(64, 0, 1.0, 1.0)
        assert not batch_plan(off, p, 64, 64).trains_on_xp
    assert batch_plan(off, 2, 64, 64) == batch_plan(on, 2, 64, 64) == BatchPlan(43, 85, 2 / 3, 4 / 3)


def _summary(ids: tuple[int, int], kind: str) -> EpisodeSummary:
    return EpisodeSummary(ids, kind, 5, 2, (0, 0), 0)  # type: ignore[arg-type]


def test_coordinator_counts_no_member_xp_inserts():
    """By hand: 3 SP games of member 0, 2 of member 1, 1 of the BR, and 4 XP games with the BR
    (3 with member 0, one of them BR in seat 0; 1 with member 1). Without member XP the BR's
    XP buffer gets all 4 and the members' none; with it, each member its own."""
    games = ([((0, 0), "sp")] * 3 + [((1, 1), "sp")] * 2 + [((2, 2), "sp")]
             + [((0, 2), "xp"), ((2, 0), "xp"), ((0, 2), "xp"), ((1, 2), "xp")])
    stats = RolloutStats.collect(0, 20, 0.1, [_summary(i, k) for i, k in games], {0: 0, 1: 0, 2: 0})
    off = Coordinator(PopulationConfig(n_members=2, member_xp=False), FlowConfig(), 8, 8)
    off.record_rollout(stats)
    assert off.inserted == {(0, "sp"): 3, (1, "sp"): 2, (2, "sp"): 1, (2, "xp"): 4}
    assert off.xp_partners_of_br == {0: 3, 1: 1}
    assert [off.batch_sizes(p) for p in (0, 1, 2)] == [(8, 0), (8, 0), (5, 11)]  # 16 * 2/3 = 10.7
    on = Coordinator(PopulationConfig(n_members=2), FlowConfig(), 8, 8)
    on.record_rollout(stats)
    assert on.inserted == {**off.inserted, (0, "xp"): 3, (1, "xp"): 1}
    # the match cycle (what is played) does not change
    assert off.matches() == on.matches()


def test_no_member_xp_serial_run(tmp_path: Path):
    """A tiny serial run of configs/zsc2/trajedi_no_xp.yaml: each member's learner gets SP
    batches only, the BR an XP batch with every update; the BR's XP buffer holds every XP game
    played (a hand count of the rollout stats), the members have no XP buffer. The run
    evaluates as a study does it (launch/evaluate.py writes results.json with the BR)."""
    cfg = _cfg("trajedi_no_xp")
    assert cfg.population.member_xp is False and cfg.learner.trajedi.alpha > 0
    runner = SerialRunner(cfg, tmp_path / "run", log=lambda _: None)
    batches: dict[int, list[tuple[int, int]]] = {p: [] for p in runner.policy_ids}
    for p, lrn in runner.learners.items():
        def counted(sp, xp, members=(), _p=p, _update=lrn.update):  # type: ignore[no-untyped-def]
            batches[_p].append((len(sp.indices), 0 if xp is None else len(xp.indices)))
            return _update(sp, xp, members)
        lrn.update = counted  # type: ignore[method-assign]
    xp_games = {"n": 0}
    record = runner.coord.record_rollout

    def count_xp(stats: RolloutStats) -> None:
        xp_games["n"] += int(stats.is_xp.sum())
        record(stats)
    runner.coord.record_rollout = count_xp  # type: ignore[method-assign]
    summary = runner.run()
    assert xp_games["n"] > 0
    for m in (0, 1):
        assert batches[m] and all(b == (8, 0) for b in batches[m]), batches[m][:3]
        assert runner.buffers[m].xp is None
        assert summary.updates[m] == len(batches[m])
    br = runner.br
    assert batches[br] and all(b == (5, 11) for b in batches[br])  # eq7: 16 * 2/3 -> 11 XP
    assert runner.buffers[br].xp is not None and runner.buffers[br].xp.num_added == xp_games["n"]
    assert runner.coord.inserted[(br, "xp")] == xp_games["n"]
    assert (0, "xp") not in runner.coord.inserted and (1, "xp") not in runner.coord.inserted
    res = _evaluate("trajedi_no_xp", tmp_path / "run", tmp_path / "eval")
    assert [a["role"] for a in res["agents"]] == ["br"] and res["summary"]["sp"] is not None


# ------------------------------------------------------------------ fixed members

def test_fixed_members_batch_plan_and_matches():
    pop = PopulationConfig(n_members=2, fixed_members=[[1, 1], [2, 1]])
    assert pop.fixed_ids == {0, 1}
    for p in (0, 1):
        plan = batch_plan(pop, p, 64, 64)
        assert not plan.learns and (plan.sp, plan.xp) == (0, 0)
    assert batch_plan(pop, 2, 64, 64) == BatchPlan(43, 85, 2 / 3, 4 / 3)
    coord = Coordinator(pop, FlowConfig(warmup_episodes=1), 8, 8)  # BR: 5 SP + 11 XP
    # no SP games of the scripted members: XP with each, SP of the BR, one of each per cycle
    assert sorted(set(coord.matches()), key=str) == sorted(
        {Match((0, 2), "xp"), Match((1, 2), "xp"), Match((2, 2), "sp")}, key=str)
    assert not coord.may_update(0) and coord.blocked[0] == "fixed"
    # the BR's ratio bound counts learning members only: with none, it does not hold the BR
    stats = RolloutStats.collect(0, 40, 0.1, [_summary((2, 2), "sp")] * 10
                                 + [_summary((0, 2), "xp")] * 6 + [_summary((2, 1), "xp")] * 6,
                                 {0: 0, 1: 0, 2: 0})
    coord.record_publish(0, 0)
    coord.record_publish(1, 0)
    coord.record_rollout(stats)
    assert coord.may_update(2), coord.blocked
    assert coord.updates_allowed(2) >= 1


def test_fixed_member_weights_play_the_cell():
    """Q of the scripted network is the same for every observation: its greedy move over the
    legal ones is S<row> at the row move, G<col> at the column move."""
    import torch

    cfg = _cfg("fixed_pool_br")
    lrn = make_learner(cfg, 0, env_dims(cfg))
    m = len(cfg.matrix.payoff)
    for row, col in [(1, 1), (2, 1), (4, 3)]:
        lrn.net.load_state_dict(fixed_member_weights(lrn.net, m, row, col))
        obs = torch.tensor([[1, 0, 1, 0], [0, 1, 0, 1]], dtype=torch.uint8)  # seat 0 move 0, seat 1 move 1
        legal = torch.zeros(2, 8, dtype=torch.bool)
        legal[0, :m] = True
        legal[1, m:m + 3] = True
        q = lrn.net.step(obs, legal, lrn.net.initial_state(2))[0]
        assert q.argmax(-1).tolist() == [row - 1, m + col - 1]


def test_fixed_members_act_exactly_their_cells(tmp_path: Path):
    """Rollouts with every game's epsilon 1 (the BR's moves uniform): the scripted members'
    moves are exactly their cells, with log mu 0; the BR's are not all one move."""
    cfg = _cfg("fixed_pool_br", "exploration.eps_base=1.0", "exploration.eps_alpha=0.0")
    dims = env_dims(cfg)
    worker = make_worker(cfg, 0)
    coord = Coordinator(cfg.population, cfg.flow, cfg.learner.batch_size, cfg.xp_batch_size)
    worker.set_matches(coord.matches())
    worker.set_snapshots([make_learner(cfg, p, dims).snapshot() for p in cfg.population.policy_ids])
    episodes, _ = worker.run(40)
    m, noop = len(cfg.matrix.payoff), 4 + 3
    cells = {0: (0, m + 0), 1: (1, m + 0)}  # [1, 1] and [2, 1], 0-based move ids
    seen = {0: 0, 1: 0}
    br_moves = set()
    for ep in episodes:
        assert ep.kind == "xp" or ep.policy_ids == (2, 2)  # no SP games of fixed members
        for seat in (0, 1):
            pid = ep.policy_ids[seat]
            move = int(ep.action[seat, seat])  # seat s acts at move s
            assert int(ep.action[1 - seat, seat]) == noop
            if pid in cells:
                assert move == cells[pid][seat], (pid, seat, move)
                assert float(ep.logp_mu[seat]) == 0.0
                seen[pid] += 1
            else:
                br_moves.add((seat, move))
    assert min(seen.values()) > 20
    assert len(br_moves) > 2


@pytest.mark.parametrize("overrides, message", [
    (["game=signal"], "only valid with game: matrix"),
    (["population.fixed_members=[[1, 1]]"], "needs one [row, col] per member (2), got 1"),
    (["population.fixed_members=[[1, 1], [5, 1]]"], "member 1: [5, 1] is outside the 4 x 3"),
    (["population.fixed_members=[[0, 1], [2, 1]]"], "member 0: [0, 1] is outside"),
    (["population.fixed_members=[[1, 1], [2, 4]]"], "member 1: [2, 4] is outside"),
    (["population.fixed_members=[[1, 1], [2]]"], "member 1: expected [row, col], got [2]"),
    (["population.train_br=false"], "needs train_br: true"),
])
def test_fixed_members_errors_are_one_line(overrides, message):
    with pytest.raises(ConfigError) as err:
        _cfg("fixed_pool_br", *overrides)
    text = str(err.value)
    assert "\n" not in text and text.startswith("population.fixed_members: ")
    assert message in text, text


def test_member_xp_key_is_typed():
    with pytest.raises(ConfigError, match=r"^population.member_xp: expected bool"):
        _cfg("trajedi_no_xp", "population.member_xp=1")


# ------------------------------------------------------------------ tiny runs and results.json

def test_fixed_pool_br_tiny_run_writes_results(tmp_path: Path):
    """The scripted members never update and end on their scripted weights; results.json
    reports the BR (Table 1 agent) and, with --agents members, the members: SP 5 and XP 5 (both
    cells in the robust class), as for pool_br."""
    cfg = _cfg("fixed_pool_br")
    runner = SerialRunner(cfg, tmp_path / "run", log=lambda _: None)
    summary = runner.run()
    assert summary.updates[0] == summary.updates[1] == 0 and summary.updates[2] > 0
    for p, (row, col) in enumerate(cfg.population.fixed_members):
        want = fixed_member_weights(runner.learners[p].net, 4, row, col)
        got = runner.store.get()[p].weights
        assert all(np.array_equal(got[k].numpy(), want[k].numpy()) for k in want)
    assert summary.eval["eval/sp/member0"] == summary.eval["eval/sp/member1"] == 5.0
    br = _evaluate("fixed_pool_br", tmp_path / "run", tmp_path / "eval")
    assert [a["role"] for a in br["agents"]] == ["br"]
    members = _evaluate("fixed_pool_br", tmp_path / "run", tmp_path / "eval_m", agents="members")
    assert members["summary"]["sp"]["mean"] == 5.0 and members["summary"]["xp"]["mean"] == 5.0


@pytest.mark.slow
@pytest.mark.ray
def test_both_controls_under_ray(tmp_path: Path):
    """The Ray runtime builds the same objects (`pbt.builder`), so it honours both keys: the
    fixed members never update and play their cells (eval SP 5), and without member XP the
    members' replay actors store no XP games while the BR's stores all of them (saved replay)."""
    ray = pytest.importorskip("ray")
    import shutil
    import tempfile

    from pbt.base import layout
    from pbt.checkpoint import latest_checkpoint, open_checkpoint
    from pbt.ray_runtime import RayRunner

    started = not ray.is_initialized()
    # a session directory of its own (removed afterwards), short enough for Ray's socket paths
    temp = tempfile.mkdtemp(prefix="ray_zsc2_", dir="/tmp") if started else None
    if started:
        ray.init(num_cpus=4, include_dashboard=False, log_to_driver=False, _temp_dir=temp)
    try:
        cfg = _cfg("fixed_pool_br", "runtime=ray")
        s = RayRunner(cfg, tmp_path / "fixed", log=lambda _: None).run()
        assert s.updates[0] == s.updates[1] == 0 and s.updates[2] > 0
        assert s.eval["eval/sp/member0"] == s.eval["eval/sp/member1"] == 5.0
        cfg = _cfg("trajedi_no_xp", "runtime=ray", "checkpoint.save_replay=true")
        s = RayRunner(cfg, tmp_path / "no_xp", log=lambda _: None).run()
        assert min(s.updates.values()) > 0
        ckpt = open_checkpoint(latest_checkpoint(tmp_path / "no_xp"))
        stored = {}
        for p in (0, 1, 2):
            with np.load(ckpt.file(layout.replay_file(p))) as z:
                stored[p] = int(z["xp/ep_length"].shape[0]) if "xp/ep_length" in z.files else None
        assert stored[0] is None and stored[1] is None
        assert stored[2] == sum(s.br_xp_partners.values()) > 0
    finally:
        if started:
            ray.shutdown()
            shutil.rmtree(temp, ignore_errors=True)
