"""The documented single-machine cluster path, end to end with Ray's own CLI (README "Running on a
cluster"): `ray start --head --num-cpus 2`, `ray job submit` of the smoke run with
`--address auto`; and the start-up checks around it: a run the cluster can never hold fails at
once in one line, a run whose actors are not placed in time fails in one line, a default run
starts its own Ray (on loopback) even where a cluster is advertised, and nothing listens on a
non-loopback address.

The cluster gets a private HOME (its auth token), a short private --temp-dir and free ports. At
the end exactly its processes are stopped: those whose command line names that temp dir or its
GCS address, and their descendants (never `ray stop`).
"""

from __future__ import annotations

import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

pytest.importorskip("ray")

from pbt.base.config import load_config  # noqa: E402
from pbt.checkpoint import latest_checkpoint  # noqa: E402
from pbt.placement import Demand  # noqa: E402
from pbt.pool_config import PoolConfig  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
SMOKE = "configs/smoke.yaml"
BIN = Path(sys.executable).parent  # the venv's bin: its `ray` and, first on PATH, its `python`


# ------------------------------------------------------------------ processes and sockets


def _free_ports(n: int) -> list[int]:
    socks = [socket.socket() for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def _processes() -> dict[int, tuple[int, str]]:
    """pid -> (parent pid, command line), from /proc."""
    out = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            cmdline = Path(f"/proc/{entry}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            ppid = int(Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            continue
        out[int(entry)] = (ppid, cmdline)
    return out


def _tree(roots: set[int], marks: tuple[str, ...] = ()) -> set[int]:
    """`roots`, the processes whose command line contains one of `marks`, and all their
    descendants (never this process)."""
    procs = _processes()
    chosen = set(roots) | {p for p, (_, cmd) in procs.items() if any(m in cmd for m in marks)}
    chosen.discard(os.getpid())
    while True:
        children = {p for p, (pp, _) in procs.items() if pp in chosen} - chosen
        if not children:
            return chosen
        chosen |= children


def _stop(pids: set[int]) -> None:
    for sig, wait_s in ((signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
        for pid in pids:
            try:
                os.kill(pid, sig)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline and any(_alive(p) for p in pids):
            time.sleep(0.2)


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"


def _listening(pids: set[int]) -> list[str]:
    """`ss` lines of the TCP and UDP sockets those processes listen on."""
    out = subprocess.run(["ss", "-ltunpH"], capture_output=True, text=True, check=True).stdout
    return [line for line in out.splitlines() if any(f"pid={p}," in line for p in pids)]


def _not_loopback(lines: list[str]) -> list[str]:
    loopback = ("127.", "[::ffff:127.", "[::1]")
    return [line for line in lines if not line.split()[4].startswith(loopback)]


def _run(cmd: list[str], env: dict[str, str], timeout: float, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([str(c) for c in cmd], env=env, cwd=REPO, capture_output=True, text=True,
                          timeout=timeout, **kw)


def _error_lines(stderr: str) -> list[str]:
    return [line for line in stderr.splitlines() if line.startswith("error:")]


# ------------------------------------------------------------------ the cluster


@pytest.fixture(scope="module")
def cli_cluster(tmp_path_factory):
    ray_cli = BIN / "ray"
    if not ray_cli.exists() or shutil.which("ss") is None:
        pytest.skip("needs the venv's `ray` CLI and `ss`")
    home = tmp_path_factory.mktemp("home")
    # Ray puts unix sockets under the temp dir, whose paths must stay under 108 bytes
    temp_dir = Path("/tmp") / f"rt-{secrets.token_hex(4)}"
    gcs, dashboard, client, agent, autoscaler_metrics, dashboard_metrics = _free_ports(6)
    env = {k: v for k, v in os.environ.items()
           if k not in ("RAY_ADDRESS", "RAY_API_SERVER_ADDRESS", "RAY_AUTH_MODE", "RAY_AUTH_TOKEN",
                        "RAY_AUTH_TOKEN_PATH")}
    env.update({
        "HOME": str(home),  # `ray get-auth-token --generate` writes $HOME/.ray/auth_token
        "PATH": f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}",  # as after `. .venv/bin/activate`
        "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0",  # README: keeps 127.0.0.1 as the node address
        # two fixed ports of Ray's own; other Ray instances on this machine may hold them
        "AUTOSCALER_METRIC_PORT": str(autoscaler_metrics), "DASHBOARD_METRIC_PORT": str(dashboard_metrics),
    })
    address = f"127.0.0.1:{gcs}"
    marks = (str(temp_dir), address)
    try:
        token = _run([ray_cli, "get-auth-token", "--generate"], env, timeout=60)
        assert token.returncode == 0, token.stderr
        started = _run([ray_cli, "start", "--head", "--num-cpus", 2, "--node-ip-address", "127.0.0.1",
                        "--port", gcs, "--dashboard-port", dashboard, "--ray-client-server-port", client,
                        "--dashboard-agent-listen-port", agent, "--temp-dir", temp_dir,
                        "--disable-usage-stats"], env, timeout=180)
        assert started.returncode == 0, started.stdout[-3000:] + started.stderr[-3000:]
        yield SimpleNamespace(env=env, ray=ray_cli, address=address, marks=marks,
                              dashboard=f"http://127.0.0.1:{dashboard}")
    finally:
        _stop(_tree(set(), marks))
        shutil.rmtree(temp_dir, ignore_errors=True)  # its sessions and ray_current_cluster


# ------------------------------------------------------------------ tests


@pytest.mark.ray
def test_cli_cluster_listens_on_loopback_only(cli_cluster):
    pids = _tree(set(), cli_cluster.marks)
    lines = _listening(pids)
    assert any("gcs_server" in line for line in lines) and any("raylet" in line for line in lines), lines
    assert not _not_loopback(lines), "\n".join(lines)


@pytest.mark.ray
def test_smoke_job_submitted_to_the_cli_cluster(cli_cluster, tmp_path):
    logdir = tmp_path / "smoke"
    t0 = time.monotonic()
    job = _run([cli_cluster.ray, "job", "submit", "--address", cli_cluster.dashboard, "--working-dir", REPO,
                "--", "python", "launch/hanabi_pool.py", "--config", SMOKE, "--address", "auto",
                "--logdir", logdir], cli_cluster.env, timeout=300)
    wall = time.monotonic() - t0
    out = job.stdout + job.stderr
    assert job.returncode == 0 and "succeeded" in out, out[-5000:]
    assert "on 1 node(s), 2 CPUs" in out, out[-5000:]  # it joined the 2-CPU cluster
    assert "Traceback" not in out, out[-5000:]
    assert list((logdir / "tb").glob("events.out.tfevents*")), list(logdir.rglob("*"))
    assert latest_checkpoint(logdir) is not None
    print(f"smoke job wall time {wall:.1f} s")


@pytest.mark.ray
def test_run_the_cluster_can_never_hold_fails_at_once(cli_cluster, tmp_path):
    t0 = time.monotonic()
    proc = _run([sys.executable, "launch/hanabi_pool.py", "--config", SMOKE, "--address", cli_cluster.address,
                 "--set", "ray.learner_num_cpus=100", "--logdir", tmp_path / "never"], cli_cluster.env,
                timeout=120)
    elapsed = time.monotonic() - t0
    errors = _error_lines(proc.stderr)
    assert proc.returncode == 2 and len(errors) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert ("the run needs 301 CPUs (3 learners x 100 + 2 workers x 0.5) and 0 GPUs, but the cluster "
            "has 2 CPUs and 0 GPUs in all") in errors[0], errors
    assert "ray.wait_for_autoscaler" in errors[0]
    assert elapsed < 20, f"took {elapsed:.1f} s"


@pytest.mark.ray
def test_unplaced_actors_time_out_in_one_line(cli_cluster, tmp_path):
    """With ray.wait_for_autoscaler and no autoscaler, the run waits ray.call_timeout_s, then
    names the actors that were not placed and the shortfall (computed before Ray is shut down)."""
    proc = _run([sys.executable, "launch/hanabi_pool.py", "--config", SMOKE, "--address", cli_cluster.address,
                 "--set", "ray.learner_num_cpus=3", "--set", "ray.wait_for_autoscaler=true",
                 "--set", "ray.call_timeout_s=4", "--logdir", tmp_path / "wait"], cli_cluster.env, timeout=120)
    errors = _error_lines(proc.stderr)
    assert proc.returncode == 2 and len(errors) == 1 and "Traceback" not in proc.stderr, proc.stderr
    # the learners can never be placed; the workers may still be starting after 4 s
    assert errors[0].startswith("error: learner br, learner member0, learner member1"), errors
    assert " not placed after 4 s (ray.call_timeout_s)" in errors[0], errors
    assert "the run needs 10 CPUs (3 learners x 3 + 2 workers x 0.5)" in errors[0], errors
    assert "the cluster has 2 CPUs and 0 GPUs in all" in errors[0], errors
    assert "waiting up to ray.call_timeout_s" in proc.stdout + proc.stderr


_PROBE = """
import sys
import ray
from pbt.base.config import load_config
from pbt.pool_config import PoolConfig
from pbt.ray_runtime import RayRunner
cfg = load_config(PoolConfig, sys.argv[1], overrides=sys.argv[3:])
runner = RayRunner(cfg, sys.argv[2])
print("READY", ray.get_runtime_context().gcs_address, flush=True)
sys.stdin.readline()
runner.shutdown()
"""


@pytest.mark.ray
def test_default_run_starts_its_own_ray_on_loopback_where_a_cluster_is_advertised(cli_cluster, tmp_path):
    """ray.address null: a new local Ray, even with RAY_ADDRESS naming the running cluster (Ray's
    default would join it, then refuse num_cpus), and every process of it, the actors' worker
    processes included, listens on 127.0.0.1 only."""
    env = {k: v for k, v in cli_cluster.env.items() if k != "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"}
    env["RAY_ADDRESS"] = cli_cluster.address
    small = ["population.n_members=1", "population.train_br=false", "learner.trajedi.alpha=0",
             "rollout.num_workers=1"]  # one learner, replay and worker: fewer processes to start
    log = tmp_path / "probe.err"  # a file, not a pipe: Ray's logs must not fill a pipe and block
    with log.open("w") as err:
        probe = subprocess.Popen([sys.executable, "-c", _PROBE, SMOKE, str(tmp_path / "run"), *small],
                                 cwd=REPO, env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                 stderr=err, text=True)
    watchdog = threading.Timer(180, probe.kill)
    watchdog.start()
    try:
        ready = ""
        while not ready.startswith("READY"):
            ready = probe.stdout.readline()
            assert ready, f"probe ended before its runner was ready: {log.read_text()[-3000:]}"
        lines = _listening(_tree({probe.pid}))
        probe.stdin.write("\n")
        probe.stdin.flush()
        assert probe.wait(timeout=120) == 0, log.read_text()[-3000:]
    finally:
        watchdog.cancel()
        if probe.poll() is None:
            _stop(_tree({probe.pid}))
    gcs_address = ready.split()[1]
    assert gcs_address != cli_cluster.address and gcs_address.startswith("127.0.0.1:"), ready
    assert any("gcs_server" in line for line in lines) and any("raylet" in line for line in lines), lines
    assert sum("ray::" in line for line in lines) >= 3, lines  # the actors' processes listen too
    assert not _not_loopback(lines), "\n".join(lines)


# ------------------------------------------------------------------ the placement arithmetic


def test_demand_of_the_shipped_small_configs_fits_two_cpus():
    for name in ("smoke", "local"):
        demand = Demand.of(load_config(PoolConfig, REPO / "configs" / f"{name}.yaml"))
        assert demand.cpus <= 2 and demand.gpus == 0, (name, demand.describe())
        assert demand.shortfall({"CPU": 2.0}, [{"CPU": 2.0}]) is None


def test_demand_names_totals_and_the_actor_that_fits_no_node():
    cfg = load_config(PoolConfig, REPO / SMOKE, overrides=["ray.learner_num_cpus=1.5", "ray.learner_num_gpus=0.5",
                                                          "ray.worker_num_cpus=1"])
    demand = Demand.of(cfg)
    assert demand.describe() == ("6.5 CPUs (3 learners x 1.5 + 2 workers x 1) and "
                                 "1.5 GPUs (3 learners x 0.5)")
    assert demand.shortfall({"CPU": 8, "GPU": 1}, [{"CPU": 8, "GPU": 1}]).startswith(
        "the run needs 6.5 CPUs (3 learners x 1.5 + 2 workers x 1) and 1.5 GPUs (3 learners x 0.5), "
        "but the cluster has 8 CPUs and 1 GPUs in all")
    # enough in all, but the GPUs sit on a node with too few CPUs for one learner
    nodes = [{"CPU": 8}, {"CPU": 1, "GPU": 2}]
    short = demand.shortfall({"CPU": 9, "GPU": 2}, nodes)
    assert short is not None and short.startswith("one learner needs 1.5 CPUs and 0.5 GPUs on one node"), short
    assert "the largest node has 8 CPUs and 2 GPUs" in short
    assert demand.shortfall({"CPU": 10, "GPU": 2}, [{"CPU": 8}, {"CPU": 2, "GPU": 2}]) is None
    workers_too_big = Demand(learners=0, workers=2, learner_cpus=0, learner_gpus=0, worker_cpus=3)
    assert workers_too_big.shortfall({"CPU": 6}, [{"CPU": 2}, {"CPU": 2}, {"CPU": 2}]).startswith(
        "one rollout worker needs 3 CPUs on one node")
    assert "\n" not in short and "\n" not in demand.describe()
