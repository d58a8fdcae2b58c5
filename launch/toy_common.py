"""Shared command line and output plumbing of the toy experiments (trees, matrix game)."""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Sequence, TypeVar

from pbt.base.config import ConfigError, check, load_config, to_dict

C = TypeVar("C")

REPO = Path(__file__).resolve().parent.parent


@dataclass
class TabularPGConfig:
    """Optimisation shared by the toy experiments: tabular softmax policies, REINFORCE."""

    init_sigma: float = 1.0
    """Standard deviation of the N(0, sigma^2) initial logits of the random initialisation."""
    batch_size: int = 32
    """Trajectories (games) a policy samples per update from its own policy; in cross-play,
    per (member, BR, seat order) pair."""
    iterations: int = 1000
    """Updates."""
    lr: float = 1.0
    """Learning rate (per update, on the logits)."""
    optimizer: Literal["adam", "sgd"] = "sgd"
    """Optimiser of the logits: plain SGD (the default: the step is proportional to the
    gradient, so alpha keeps its meaning as the relative weight of the diversity term) or
    Adam with default betas (per-coordinate normalisation rescales the two terms unevenly)."""
    baseline: Literal["leave_one_out", "mean", "none"] = "leave_one_out"
    """REINFORCE baseline (see agents.tabular.reinforce_loss)."""
    log_every: int = 100
    """Iterations between progress lines (and learning-curve points where an experiment says so)."""
    seed: int = 0
    """Seed of initialisation and sampling."""

    def __post_init__(self) -> None:
        check(self.init_sigma >= 0, "init_sigma", f"must be >= 0, got {self.init_sigma}")
        check(self.batch_size >= 2, "batch_size",
              f"must be >= 2 (leave-one-out baseline), got {self.batch_size}")
        check(self.iterations >= 1, "iterations", f"must be >= 1, got {self.iterations}")
        check(self.lr > 0, "lr", f"must be > 0, got {self.lr}")
        check(self.log_every >= 1, "log_every", f"must be >= 1, got {self.log_every}")


def check_population(population_size: int, alpha: float, gamma: float) -> None:
    """The population checks both experiments share (TrajeDi needs n >= 2; gamma in [0, 1])."""
    check(population_size >= 1, "population_size", f"must be >= 1, got {population_size}")
    check(alpha >= 0, "alpha", f"must be >= 0, got {alpha}")
    check(not (alpha > 0 and population_size < 2), "population_size",
          f"TrajeDi (alpha = {alpha} > 0) needs a population of at least 2, got {population_size}")
    check(0.0 <= gamma <= 1.0, "gamma", f"must be in [0, 1], got {gamma}")


def parse_args(script: str, description: str, argv: Sequence[str] | None) -> argparse.Namespace:
    """``--config`` (default configs/<script>.yaml), ``--out`` (default results/<script>),
    repeated ``--set key=value`` overrides, ``--seed``."""
    p = argparse.ArgumentParser(prog=f"{script}.py", description=description)
    p.add_argument("--config", default=str(REPO / "configs" / f"{script}.yaml"),
                   help="YAML config (default: %(default)s)")
    p.add_argument("--out", default=str(REPO / "results" / script),
                   help="output directory for results.json and the figures (default: %(default)s)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key (YAML value), repeatable")
    p.add_argument("--seed", type=int, default=None, help="overrides the config's seed")
    return p.parse_args(argv)


def load(cls: type[C], args: argparse.Namespace) -> C:
    """The config from ``args`` (file, then --set, then --seed)."""
    overrides = list(args.overrides)
    if args.seed is not None:
        overrides.append(f"seed={args.seed}")
    return load_config(cls, args.config, overrides=overrides)


def write_results(out: Path, results: dict[str, Any]) -> Path:
    """Write ``out/results.json`` (NaN/inf refused: the layout is plain JSON)."""
    out.mkdir(parents=True, exist_ok=True)
    path = out / "results.json"
    path.write_text(json.dumps(results, indent=1, allow_nan=False) + "\n")
    return path


def config_block(cfg: Any) -> dict[str, Any]:
    return to_dict(cfg)


def matplotlib_pyplot():
    """pyplot on the Agg backend (no display), with a private cache dir if HOME is read-only."""
    os.environ.setdefault("MPLCONFIGDIR", str(Path(os.environ.get("TMPDIR", "/tmp")) / "mpl"))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


class Clock:
    """Wall time since construction, for progress lines."""

    def __init__(self) -> None:
        self.t0 = time.perf_counter()

    def __call__(self) -> float:
        return time.perf_counter() - self.t0


def main_guard(fn, argv: Sequence[str] | None = None) -> int:
    """Run ``fn(argv)``, turning a ConfigError into a one-line message and exit status 2."""
    try:
        fn(argv)
    except ConfigError as err:
        print(f"config error: {err}")
        return 2
    return 0
