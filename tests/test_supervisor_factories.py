"""The supervisor rebuilds actors through the runner's public factories and never writes the
runner's handle maps: `RayRunner.replace_learner` / `replace_replay` / `restart_worker` kill,
install and hand back; the supervisor brings the new actor up to date. Ray-free: the actors
are stand-ins that record their calls, and `ray.get` / `ray.kill` are replaced."""

from __future__ import annotations

import ast
import types
from pathlib import Path

import pytest
import ray
from helpers import SMOKE

from pbt import ray_runtime
from pbt.base.config import load_config
from pbt.pool_config import PoolConfig
from pbt.supervisor import Call, Supervisor

REPO = Path(__file__).resolve().parent.parent


class FakeActor:
    """An actor handle whose ``.method.remote(*args)`` records the call and returns
    ``returns[method]`` (what `ray.get` of it gives, as `ray.get` is the identity here)."""

    def __init__(self, name: str, **returns):
        self.name, self.returns, self.calls = name, returns, []

    def __getattr__(self, method: str):
        if method.startswith("_"):
            raise AttributeError(method)
        actor = self

        class _Method:
            @staticmethod
            def remote(*args):
                actor.calls.append((method, args))
                return actor.returns.get(method)
        return _Method

    def __repr__(self) -> str:
        return self.name


@pytest.fixture
def runner(monkeypatch, tmp_path):
    """A `RayRunner` without Ray: its real factory methods over stand-in actors."""
    killed: list[tuple[str, bool]] = []
    monkeypatch.setattr(ray, "get", lambda x, timeout=None: x)
    monkeypatch.setattr(ray, "kill", lambda a, no_restart=True: killed.append((a.name, no_restart)))
    cfg = load_config(PoolConfig, SMOKE)
    r = object.__new__(ray_runtime.RayRunner)
    made = {"learner": 0, "replay": 0}

    def new(kind):
        def make(policy_id):
            made[kind] += 1
            return FakeActor(f"{kind}{policy_id}.{made[kind]}", num_updates=7, publish=3, counts={"sp": 5})
        return make

    r.cfg, r.n, r.ckpt_root = cfg, cfg.population.n_members, tmp_path / "checkpoints"
    r.log_lines = []
    r.log = r.log_lines.append
    r.store = FakeActor("store", versions={1: 4})
    coord = types.SimpleNamespace(calls=[])
    for m in ("record_update", "record_publish", "set_stored"):
        setattr(coord, m, lambda *a, _m=m: coord.calls.append((_m, a)))
    r.coord = coord
    r.new_learner, r.new_replay = new("learner"), new("replay")
    r.learners = {p: FakeActor(f"learner{p}.0") for p in (0, 1, 2)}
    r.replays = {p: FakeActor(f"replay{p}.0") for p in (0, 1, 2)}
    r.workers = {w: FakeActor(f"worker{w}", process_id=100 + w) for w in (0, 1)}
    r.worker_restarts = 0
    r.killed = killed
    return r


def test_replace_learner_kills_installs_and_hands_back(runner):
    old = runner.learners[1]
    new = ray_runtime.RayRunner.replace_learner(runner, 1)
    assert runner.killed == [(old.name, True)]
    assert runner.learners[1] is new and new.name == "learner1.1"
    assert runner.learners[0].name == "learner0.0"  # the others untouched


def test_rebuild_learner_goes_through_the_factory(runner):
    sup = Supervisor(runner)
    maps = {k: dict(getattr(runner, k)) for k in ("learners", "replays", "workers")}
    sup.rebuild_learner(1, reason="test")
    new = runner.learners[1]
    assert new.name == "learner1.1" and sup.learner_rebuilds == 1
    assert runner.killed == [("learner1.0", True)]
    # brought up to date: from scratch (no checkpoint), past the store's version, published
    assert [c[0] for c in new.calls] == ["num_updates", "set_version_floor", "publish"]
    assert new.calls[1][1] == (5,)
    assert runner.coord.calls == [("record_update", (1, 7, 0)), ("record_publish", (1, 3))]
    assert {k: v for k, v in runner.learners.items() if k != 1} == {k: v for k, v in maps["learners"].items()
                                                                       if k != 1}
    assert runner.replays == maps["replays"] and runner.workers == maps["workers"]
    assert "rebuilt from scratch (no checkpoint yet) at update 7" in runner.log_lines[-1]


def test_rebuild_replay_goes_through_the_factory_and_hands_the_handle_out(runner):
    sup = Supervisor(runner)
    sup.rebuild_replay(0)
    new = runner.replays[0]
    assert new.name == "replay0.1" and sup.replay_rebuilds == 1
    assert runner.killed == [("replay0.0", True)]
    assert runner.coord.calls == [("set_stored", ({0: {"sp": 5}},))]
    assert runner.learners[0].calls == [("set_replay", (new,))]
    for w in runner.workers.values():  # every worker gets the maps with the new handle
        assert w.calls == [("set_replays", (runner.replays,))]


def test_worker_restarts_are_counted_by_the_runner(runner):
    sup = Supervisor(runner)
    sup.actor_died(Call("worker", 1, 0.0), RuntimeError("gone"))
    assert runner.worker_restarts == 1 and runner.killed == []  # Ray restarts a dead worker itself
    sup.recover_hung(None, Call("worker", 0, 0.0))
    assert runner.worker_restarts == 2 and runner.killed == [("worker0", False)]  # killed to restart
    for w in runner.workers.values():  # a restarted worker gets the current replay handles
        assert w.calls == [("process_id", ()), ("set_replays", (runner.replays,))]
    assert runner.learners == {p: runner.learners[p] for p in (0, 1, 2)}
    assert all(a.name.endswith(".0") for a in [*runner.learners.values(), *runner.replays.values()])


def test_the_supervisor_never_writes_the_runner_or_calls_its_privates():
    tree = ast.parse((REPO / "pbt" / "supervisor.py").read_text())
    bad = []
    for node in ast.walk(tree):
        # r.learners[p] = ..., self.r.worker_restarts += 1, r.replays = ...
        targets = (node.targets if isinstance(node, ast.Assign)
                   else [node.target] if isinstance(node, (ast.AugAssign, ast.AnnAssign)) else [])
        for t in targets:
            base = t.value if isinstance(t, ast.Subscript) else t
            if isinstance(base, ast.Attribute) and ast.unparse(base.value) in ("r", "self.r"):
                bad.append(ast.unparse(t))
        if (isinstance(node, ast.Attribute) and node.attr.startswith("_")
                and ast.unparse(node.value) in ("r", "self.r")):
            bad.append(ast.unparse(node))
    assert not bad, bad
