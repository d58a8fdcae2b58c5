"""Train a TrajeDi population and its common best response on Hanabi (Algorithm 1).

    python launch/hanabi_pool.py                                   # configs/local.yaml, local Ray
    python launch/hanabi_pool.py --config configs/smoke.yaml --logdir runs/smoke
    python launch/hanabi_pool.py --resume runs/smoke               # continue where it stopped
    python launch/hanabi_pool.py --resume runs/smoke/checkpoints/ckpt-000000012000   # from that one
    python launch/hanabi_pool.py --config configs/hanabi_op_trajedi.yaml --address auto   # on a cluster
    python launch/hanabi_pool.py --describe-config                 # every config key, documented

Local Ray by default (`ray.address: null`); `--address auto` (or an address)
joins a running cluster, as inside `ray job submit`. `runtime: serial` (or
`--runtime serial`) runs every component in this process without Ray.

`--resume` takes the config the checkpoint was made with (`--config` and `--set` may
change what a resume allows, see pbt.pool_config.RESUME_MAY_CHANGE) and continues in the
run directory that holds the checkpoint (`--logdir` continues elsewhere). Everything is
checked before anything is written: a rejected resume leaves the run directory as it was.
A damaged newest checkpoint is refused, naming the intact older one to resume explicitly.
One run at a time holds a run directory (`<logdir>/.lock`), and a fresh run never goes
into a directory that holds a run (resume it, or choose another --logdir). Ctrl-C, SIGTERM
and SIGHUP stop the run between two loop iterations, write a checkpoint (once more to stop
at once) and say what there is to resume from.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from pathlib import Path

from launch import _startup  # first: Ctrl-C while torch and Ray load is one line
from pbt.base import layout
from pbt.base.config import ConfigError, describe, load_config, load_yaml
from pbt.checkpoint import (
    MANIFEST,
    CheckpointError,
    RunDirInUse,
    latest_checkpoint,
    read_manifest,
    resume_checkpoint,
    run_dir_holder,
)
from pbt.placement import PlacementError
from pbt.pool_config import PoolConfig
from pbt.preflight import InputError, check_run, check_run_dir, cli_path
from pbt.runner import STOP_SIGNALS, Interrupted
from pbt.tb_logger import TBWriteError

DEFAULT_CONFIG = Path(__file__).resolve().parent.parent / "configs" / "local.yaml"
CHECKPOINTS = layout.CHECKPOINTS_DIR  # <logdir>/checkpoints/ckpt-*


def resumed_checkpoint(resume: Path) -> Path:
    """The checkpoint `--resume` names: a run directory's (or checkpoints root's) newest
    one, or the checkpoint directory itself. CheckpointError when there is none, when that
    one is damaged (naming the intact older one to resume explicitly), or when another run
    holds the run directory (asked first: that run may be writing its checkpoints)."""
    candidates = [resume]
    if resume.name == CHECKPOINTS:
        candidates.append(resume.parent)
    elif resume.parent.name == CHECKPOINTS:
        candidates.append(resume.parent.parent)
    for run_dir in candidates:
        pid = run_dir_holder(run_dir)
        if pid is not None:
            raise RunDirInUse(f"run directory {run_dir} is in use by another run (pid {pid})")
    return resume_checkpoint(resume)


def interrupted(logdir: Path | None) -> str:
    """The line for a run stopped by Ctrl-C: what there is to resume from, as it is on disk."""
    ckpt = latest_checkpoint(logdir) if logdir is not None and logdir.is_dir() else None
    if ckpt is None:
        return ("interrupted before the first checkpoint was written: there is nothing to "
                "resume; start the run again")
    try:
        ckpt = resume_checkpoint(logdir)
    except CheckpointError as err:
        return f"interrupted: {err}"
    steps = read_manifest(ckpt)["meta"].get("env_steps", "?")
    return f"interrupted: checkpoint {ckpt} (env step {steps}) is complete; continue with --resume {logdir}"


def run_dir_of(checkpoint: Path, resume: Path) -> Path:
    """The run directory a checkpoint belongs to: the parent of its ``checkpoints/``."""
    root = checkpoint.parent
    if root.name != CHECKPOINTS:
        raise CheckpointError(f"--resume {resume}: checkpoint {checkpoint} is not inside a run's "
                              f"{CHECKPOINTS}/ directory, so its run directory is unknown; "
                              "name one with --logdir")
    return root.parent


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", type=Path, default=None,
                   help="YAML config (default: the config of the --resume checkpoint, else "
                        "configs/local.yaml)")
    p.add_argument("--logdir", default=None,
                   help="run directory (default: the run directory of the --resume checkpoint, "
                        "else runs/<name>-<time>)")
    p.add_argument("--resume", default=None,
                   help="run directory or checkpoint to continue from (counters continue exactly)")
    p.add_argument("--address", default=None,
                   help="Ray cluster address ('auto' inside a cluster); default: start local Ray")
    p.add_argument("--runtime", choices=["serial", "ray"], default=None, help="override config runtime")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value, e.g. --set budget.total_env_steps=100000 (repeatable)")
    p.add_argument("--describe-config", action="store_true", help="print every config key and exit")
    return p.parse_args(argv)


def _raise_interrupted(signum: int, frame: object) -> None:
    raise Interrupted(signum)


def main(argv: list[str] | None = None) -> int:
    _startup.main_started()
    args = parse_args(argv)
    if args.describe_config:
        print(describe(PoolConfig))
        return 0
    # SIGTERM and SIGHUP stop the run as Ctrl-C does: before the loop (while checking and
    # building) and after it they interrupt like a KeyboardInterrupt, so the lock is released
    # and the line below says what there is to resume; inside the loop the runner's
    # StopOnInterrupt finishes the iteration and writes a checkpoint first
    previous = {}
    if threading.current_thread() is threading.main_thread():
        previous = {sig: signal.signal(sig, _raise_interrupted) for sig in STOP_SIGNALS
                    if sig != signal.SIGINT}
        previous[signal.SIGINT] = signal.getsignal(signal.SIGINT)
    try:
        return _main(args)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler if handler is not None else signal.SIG_DFL)


def _main(args: argparse.Namespace) -> int:
    overrides = list(args.overrides)
    if args.runtime:
        overrides.append(f"runtime={args.runtime}")
    logdir: Path | None = None  # once known: where an interrupted run's checkpoints are
    try:
        args.logdir = cli_path(args.logdir, "--logdir")
        args.resume = cli_path(args.resume, "--resume")
        run_dir = ckpt = None
        source: Path | dict = args.config or DEFAULT_CONFIG
        where = str(source)
        if args.config is not None:
            try:  # every way the file is unusable: one line naming the flag
                load_yaml(args.config)
            except ConfigError as err:
                raise InputError(f"--config {err}") from None
        if args.resume is not None:
            ckpt = resumed_checkpoint(args.resume)
            run_dir = args.logdir or run_dir_of(ckpt, args.resume)
            if args.config is None:
                # the checkpoint's own config, not <run>/config.yaml: that file describes the
                # last session started, the manifest what the checkpoint was made with
                source, where = read_manifest(ckpt)["config"], str(ckpt / MANIFEST)
        cfg = load_config(PoolConfig, source, overrides=overrides)
        logdir = args.logdir or run_dir or Path("runs") / f"{cfg.name}-{time.strftime('%Y%m%d-%H%M%S')}"
        # before anything is built: the run fits this machine, every path it writes is
        # usable, and no other run lives in its directory
        check_run(cfg, args.address)
        check_run_dir(logdir, "--logdir", resume=ckpt,
                      resume_run_dir=layout.RunLayout.of_checkpoint(ckpt).root
                      if ckpt is not None and layout.RunLayout.of_checkpoint(ckpt) else None)
        print(f"config {where}")
        if cfg.runtime == "serial":
            from pbt.runner import SerialRunner

            runner = SerialRunner(cfg, logdir, resume=ckpt)
        else:
            from pbt.ray_runtime import RayRunner

            runner = RayRunner(cfg, logdir, resume=ckpt, address=args.address)
        runner.run()
    except (ConfigError, CheckpointError, PlacementError, InputError, TBWriteError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as err:
        if threading.current_thread() is threading.main_thread():
            for sig in STOP_SIGNALS:  # one more quick Ctrl-C must not cut this line short
                signal.signal(sig, signal.SIG_IGN)
        print(interrupted(logdir), file=sys.stderr)
        return 128 + getattr(err, "signum", signal.SIGINT)
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except KeyboardInterrupt:  # a Ctrl-C after main's own handling (on the way out)
        sys.exit(130)
