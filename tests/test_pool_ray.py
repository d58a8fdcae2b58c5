"""The system on a real two-node local Ray cluster: the CI smoke run, resume, and faults.

One `ray.cluster_utils.Cluster` (a head and a second node, each a separate raylet on
loopback) is shared by the module and shut down at the end; nothing else is stopped.
"""

from __future__ import annotations

import os
import re
import signal
from pathlib import Path

import pytest

ray = pytest.importorskip("ray")

from test_pool_serial import REQUIRED_TAGS  # noqa: E402

from pbt.base.config import load_config  # noqa: E402
from pbt.checkpoint import latest_checkpoint, open_checkpoint  # noqa: E402
from pbt.pool_config import PoolConfig  # noqa: E402
from pbt.ray_runtime import RayRunner  # noqa: E402
from pbt.tb_logger import read_scalars  # noqa: E402

pytestmark = pytest.mark.ray
SMOKE = Path(__file__).resolve().parent.parent / "configs" / "smoke.yaml"


@pytest.fixture(scope="module")
def cluster():
    from ray.cluster_utils import Cluster

    c = Cluster(initialize_head=True, head_node_args={"num_cpus": 3, "include_dashboard": False})
    c.add_node(num_cpus=3)
    ray.init(address=c.address)
    yield c
    ray.shutdown()
    c.shutdown()


def _cfg(*overrides: str) -> PoolConfig:
    return load_config(PoolConfig, SMOKE, overrides=["eval.games=8", *overrides])


class _Watch:
    """Tick hook: records worker nodes and checks replay insertions never decrease."""

    def __init__(self):
        self.nodes: dict[int, str] = {}
        self.added: list[int] = []
        self.active = True  # off once a replay is killed on purpose (it restarts from a checkpoint)

    def __call__(self, runner: RayRunner) -> None:
        if not self.nodes:
            self.nodes = {w: ray.get(a.node.remote()) for w, a in runner.workers.items()}
        if not self.active:
            return
        counts = ray.get([a.counts.remote() for a in runner.replays.values()])
        total = sum(c["sp_added"] + c.get("xp_added", 0) for c in counts)
        assert not self.added or total >= self.added[-1], "episodes in replay decreased"
        self.added.append(total)


@pytest.fixture(scope="module")
def smoke_run(cluster, tmp_path_factory):
    logdir = tmp_path_factory.mktemp("ray") / "smoke"
    runner = RayRunner(_cfg(), logdir)
    watch = _Watch()
    runner.on_tick.append(watch)
    summary = runner.run()
    return logdir, summary, watch


def test_two_worker_smoke_on_two_nodes(smoke_run):
    logdir, summary, watch = smoke_run
    assert len(set(watch.nodes.values())) == 2, f"workers not spread over both nodes: {watch.nodes}"
    by_worker = summary.replay_episodes_by_worker
    assert by_worker.get(0, 0) > 0 and by_worker.get(1, 0) > 0, by_worker
    assert all(u > 0 for u in summary.updates.values()), summary.updates
    # the BR's XP buffer holds games with every member, and the BR trained (its warm-up and
    # staleness rules need XP data with every member before its first update)
    assert summary.br_xp_partners.get(0, 0) > 0 and summary.br_xp_partners.get(1, 0) > 0
    assert summary.updates[2] > 0
    tags = read_scalars(logdir / "tb")
    missing = [t for t in REQUIRED_TAGS if t not in tags]
    assert not missing, f"missing TensorBoard tags: {missing}"
    assert latest_checkpoint(logdir) is not None


def test_resume_on_the_cluster_continues_counters(smoke_run, tmp_path):
    logdir, summary, _ = smoke_run
    before = open_checkpoint(latest_checkpoint(logdir))
    cfg = _cfg(f"budget.total_env_steps={before.meta['env_steps'] + 1600}")
    runner = RayRunner(cfg, logdir, resume=logdir)
    assert runner.coord.env_steps == before.meta["env_steps"]
    assert {str(k): v for k, v in runner.coord.updates.items()} == before.meta["updates"]
    after = runner.run()
    assert after.env_steps >= before.meta["env_steps"] + 1600
    assert all(after.updates[p] > int(before.meta["updates"][str(p)]) for p in after.updates)


def test_killed_worker_learner_and_replay_are_restarted_or_rebuilt(cluster, tmp_path):
    lines: list[str] = []
    cfg = _cfg("budget.total_env_steps=20000", "checkpoint.every_s=3", "ray.worker_max_restarts=2")
    runner = RayRunner(cfg, tmp_path / "faults", log=lines.append)
    watch = _Watch()
    state = {"worker_killed_at": None, "learner_killed_at": None, "ckpt_updates": None,
             "replay_killed_at": None, "updates_at_replay_kill": None, "version_before": None,
             "version_after": None}

    def faults(r: RayRunner) -> None:
        if state["worker_killed_at"] is None and r.coord.env_steps > 3000:
            os.kill(ray.get(r.workers[0].process_id.remote()), signal.SIGKILL)
            state["worker_killed_at"] = r.coord.env_steps
        if (state["learner_killed_at"] is None and state["worker_killed_at"] is not None
                and r.last_checkpoint is not None and r.coord.updates[1] > 0):
            ckpt = open_checkpoint(r.last_checkpoint)
            state["ckpt_updates"] = ckpt.load_state("learner_1")["num_updates"]
            state["version_before"] = ray.get(r.store.versions.remote())[1]
            os.kill(ray.get(r.learners[1].process_id.remote()), signal.SIGKILL)
            state["learner_killed_at"] = r.coord.env_steps
        if state["version_after"] is None and r.learner_rebuilds == 1:
            state["version_after"] = ray.get(r.store.versions.remote())[1]
        if (state["replay_killed_at"] is None and r.learner_rebuilds >= 1
                and r.coord.env_steps > state["learner_killed_at"] + 2000):
            watch.active = False
            state["updates_at_replay_kill"] = r.coord.updates[0]
            os.kill(ray.get(r.replays[0].process_id.remote()), signal.SIGKILL)
            state["replay_killed_at"] = r.coord.env_steps

    runner.on_tick += [watch, faults]
    summary = runner.run()
    log = "\n".join(lines)
    assert state["worker_killed_at"] is not None and state["learner_killed_at"] is not None
    assert summary.worker_restarts >= 1 and "rollout worker 0 died" in log
    assert summary.env_steps >= 16000  # training continued to the budget
    assert summary.replay_episodes_by_worker.get(0, 0) > 0
    # only what was killed was restarted or rebuilt: the replay's death made the calls of live
    # workers and learners fail, which must not be taken for their own deaths
    assert summary.worker_restarts == 1 and len(re.findall(r"rollout worker \d+ died", log)) == 1, log
    assert summary.learner_rebuilds == 1, log
    assert "learner member1 died" in log and "rebuilt from checkpoint" in log
    # the rebuilt learner is behind its predecessor's published versions, yet publishes newer
    # ones (the store keeps only newer versions; workers and peers key on them)
    assert state["version_after"] > state["version_before"] >= 0
    # the rebuilt learner restarted from the checkpoint's counter (not from zero) and went on
    rebuilt = re.search(r"learner member1 died .*rebuilt from checkpoint \S+ at update (\d+)", log)
    assert rebuilt and int(rebuilt.group(1)) == state["ckpt_updates"], log
    assert summary.updates[1] > state["ckpt_updates"]
    assert len(watch.added) > 3  # the monotonicity check ran until the replay was killed
    # the replay of member 0 was rebuilt from a checkpoint, and its learner went on training
    assert state["replay_killed_at"] is not None, log
    assert "replay of member0 died; rebuilt from checkpoint" in log
    assert summary.updates[0] > state["updates_at_replay_kill"]
