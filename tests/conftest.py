"""How the suite splits across pytest-xdist workers (`make test` runs `pytest -n 2`; pyproject.toml
adds `--dist loadgroup`, so the groups below are kept whole on one worker, and a plain serial
`pytest` ignores them).

Two kinds of test must not be split:
- Tests that start Ray (marker `ray`). `ray.cluster_utils.Cluster` records its address in
  /tmp/ray/ray_current_cluster, and a `ray.init()` with no address joins whatever cluster that
  file names, so a Ray test on another worker could join this one's cluster. They all run on one
  worker, one after another, as in a serial run.
- Tests that share a module- or session-scoped fixture (a trained run, a played set of games):
  on two workers the fixture would be built twice. A fixture of the test's own module groups
  that module; one defined here (`serial_smoke_run`) groups every test that uses it.
Everything else is independent: each test writes only under its own tmp_path, and process-wide
state (signal handlers, environment, cwd, torch's thread count) is per worker process and
restored by the tests that change it.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent


def _group(item: pytest.Item) -> str | None:
    if item.get_closest_marker("ray") is not None:
        return "ray"
    module = item.nodeid.split("::", 1)[0]
    info = getattr(item, "_fixtureinfo", None)
    if info is None:
        return None
    shared = None
    for name, defs in info.name2fixturedefs.items():
        for d in defs:
            if d.scope == "function":
                continue
            # baseid: the node id of the module or conftest directory that defines the fixture
            # ("" for pytest's own, such as tmp_path_factory, which no test needs to share)
            if d.baseid == module:
                return module
            if d.baseid and Path(str(item.config.rootpath), d.baseid).resolve() == HERE:
                shared = name
    return shared


@pytest.fixture(scope="session")
def serial_smoke_run(tmp_path_factory) -> Path:
    """configs/smoke.yaml with helpers.SERIAL_FAST for 2400 env steps, through the CLI: the
    trained run test_pool_serial.py and test_resume_paths.py read or copy (never change)."""
    from helpers import SERIAL_FAST, SMOKE

    from launch import hanabi_pool

    logdir = tmp_path_factory.mktemp("serial") / "run"
    argv = ["--config", str(SMOKE), "--logdir", str(logdir)]
    for item in (*SERIAL_FAST, "budget.total_env_steps=2400"):
        argv += ["--set", item]
    assert hanabi_pool.main(argv) == 0
    return logdir


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    rank = {}
    for item in items:
        group = _group(item)
        if group is not None:
            item.add_marker(pytest.mark.xdist_group(group))
        rank[item.nodeid] = 0 if group == "ray" else 1 if group is not None else 2
    if os.environ.get("PYTEST_XDIST_WORKER"):
        # xdist hands out work in collection order (pyproject.toml: --no-loadscope-reorder):
        # the longest unit first (the Ray group, about a third of the suite's time), then the
        # other groups, then single tests, which fill in the end evenly. A serial run keeps the
        # file order.
        items.sort(key=lambda item: rank[item.nodeid])


def pytest_configure(config: pytest.Config) -> None:
    workers = os.environ.get("PYTEST_XDIST_WORKER_COUNT")
    if workers is None:
        return
    # On an xdist worker: torch's default of one intra-op thread per core would put
    # workers x cores threads on the cores; give each worker its share instead. Tests that need
    # a particular count set it themselves (and put it back).
    import torch

    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    torch.set_num_threads(max(1, cores // max(1, int(workers))))


@pytest.fixture(autouse=True)
def _python_sigint_handler():
    """Each test starts with Python's own SIGINT handler, as a user's process does. A
    pytest-xdist worker runs with SIGINT ignored, and the Ctrl-C tests check that a run
    restores the handler it found (`signal.default_int_handler`)."""
    import signal

    before = signal.getsignal(signal.SIGINT)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, before)


@pytest.fixture(scope="module")
def one_thread():
    """One torch intra-op thread for a module's tests (tiny networks: more threads only contend
    on a shared 2-core machine); the count is put back afterwards. Modules opt in with
    ``pytestmark = pytest.mark.usefixtures("one_thread")``."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
