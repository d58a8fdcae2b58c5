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
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from pbt.checkpoint import (
    MANIFEST,
    CheckpointError,
    latest_checkpoint,
    open_checkpoint,
    read_manifest,
)
from pbt.config import ConfigError, describe, load_config
from pbt.pool_config import PoolConfig

DEFAULT_CONFIG = Path(__file__).resolve().parent.parent / "configs" / "local.yaml"
CHECKPOINTS = "checkpoints"  # <logdir>/checkpoints/ckpt-*: the layout pbt.runner writes


def resumed_checkpoint(resume: Path) -> Path:
    """The checkpoint `--resume` names: a run directory's (or checkpoints root's) newest
    complete one, or the checkpoint directory itself. CheckpointError when there is none."""
    path = latest_checkpoint(resume)
    if path is None:
        open_checkpoint(resume)  # raises the precise reason (missing, incomplete, empty)
        raise CheckpointError(f"--resume {resume}: no complete checkpoint found there")
    return path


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
    p.add_argument("--logdir", type=Path, default=None,
                   help="run directory (default: the run directory of the --resume checkpoint, "
                        "else runs/<name>-<time>)")
    p.add_argument("--resume", type=Path, default=None,
                   help="run directory or checkpoint to continue from (counters continue exactly)")
    p.add_argument("--address", default=None,
                   help="Ray cluster address ('auto' inside a cluster); default: start local Ray")
    p.add_argument("--runtime", choices=["serial", "ray"], default=None, help="override config runtime")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value, e.g. --set budget.total_env_steps=100000 (repeatable)")
    p.add_argument("--describe-config", action="store_true", help="print every config key and exit")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.describe_config:
        print(describe(PoolConfig))
        return 0
    overrides = list(args.overrides)
    if args.runtime:
        overrides.append(f"runtime={args.runtime}")
    try:
        run_dir = ckpt = None
        source: Path | dict = args.config or DEFAULT_CONFIG
        where = str(source)
        if args.resume is not None:
            ckpt = resumed_checkpoint(args.resume)
            run_dir = args.logdir or run_dir_of(ckpt, args.resume)
            if args.config is None:
                # the checkpoint's own config, not <run>/config.yaml: that file describes the
                # last session started, the manifest what the checkpoint was made with
                source, where = read_manifest(ckpt)["config"], str(ckpt / MANIFEST)
        cfg = load_config(PoolConfig, source, overrides=overrides)
        logdir = args.logdir or run_dir or Path("runs") / f"{cfg.name}-{time.strftime('%Y%m%d-%H%M%S')}"
        print(f"config {where}")
        if cfg.runtime == "serial":
            from pbt.runner import SerialRunner

            runner = SerialRunner(cfg, logdir, resume=ckpt)
        else:
            from pbt.ray_runtime import RayRunner

            runner = RayRunner(cfg, logdir, resume=ckpt, address=args.address)
        runner.run()
    except (ConfigError, CheckpointError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted: the last complete checkpoint is intact; continue with --resume",
              file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
