"""The repairing guard's floor curve (`learner.trajedi.guard.floor: curve`) from pilot runs.

    python launch/guard_curve.py runs/curve_pilot/trajedi_s100 runs/curve_pilot/trajedi_s101 \\
        --factor 0.9 --bin 250

The pilot runs are the method's own runs with the guard evaluating but never restoring and
(almost) no TrajeDi weight, e.g. ``--set learner.trajedi.alpha=1e-9 --set
learner.trajedi.guard.mode=restore --set learner.trajedi.guard.floor_value=-1000``: their
members learn as alpha-0 members do, and the guard logs a greedy evaluation every
`check_every` updates (TensorBoard `trajedi/guard_estimate/<member>`, with the update it was
made after in `learner/guard_checked_at/<member>`). Every check of every member of every run is
one point (update, estimate). The points are grouped in bins of `--bin` updates; the curve has
one point per bin, (the mean update of its checks, `--factor` x the mean estimate). Bins with
fewer than `--min-points` checks are dropped (the budget's last, partial bins). Prints a table
per bin (checks, mean, SE over checks) and the curve as the `--set` argument. Reads only.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from pbt.base import layout  # noqa: E402
from pbt.tb_logger import read_scalars  # noqa: E402


def check_points(run: Path) -> list[tuple[int, float]]:
    """Every distinct guard check (update, estimate) of every member of `run`, from its TB."""
    tb = layout.RunLayout(run).tb
    if not tb.is_dir():
        raise SystemExit(f"guard_curve: {run}: no tb/ directory (not a run directory)")
    series = read_scalars(tb)
    points: list[tuple[int, float]] = []
    members = sorted(t.rsplit("/", 1)[1] for t in series if t.startswith("trajedi/guard_estimate/"))
    for m in members:
        at = dict(series.get(f"learner/guard_checked_at/{m}", []))
        mine = set()  # a check logged in several records counts once
        for step, est in series[f"trajedi/guard_estimate/{m}"]:
            u = at.get(step)
            if u is not None and u >= 0 and math.isfinite(est):
                mine.add((int(u), float(est)))
        points.extend(mine)
    if not points:
        raise SystemExit(f"guard_curve: {run}: no guard checks logged (needs guard mode restore "
                         "and learner/guard_checked_at, logged since the floor curve existed)")
    return sorted(points)


def curve(points: list[tuple[int, float]], width: int, factor: float, min_points: int
          ) -> list[dict[str, float]]:
    """Per bin of `width` updates with >= `min_points` checks: its mean update, checks, mean
    estimate, SE over checks, and the floor (factor x mean)."""
    by_bin: dict[int, list[tuple[int, float]]] = {}
    for u, e in points:
        by_bin.setdefault(u // width, []).append((u, e))
    rows = []
    for b in sorted(by_bin):
        pts = by_bin[b]
        if len(pts) < min_points:
            continue
        us, es = np.array([p[0] for p in pts], float), np.array([p[1] for p in pts], float)
        se = float(es.std(ddof=1) / math.sqrt(len(es))) if len(es) > 1 else float("nan")
        rows.append({"update": float(us.mean()), "checks": float(len(pts)), "mean": float(es.mean()),
                     "se": se, "floor": factor * float(es.mean())})
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", type=Path, nargs="+", help="pilot run directories")
    p.add_argument("--factor", type=float, default=0.9, help="floor = factor x the pilot's mean (0.9)")
    p.add_argument("--bin", type=int, default=250, help="bin width in learner updates (250)")
    p.add_argument("--min-points", type=int, default=4, help="drop bins with fewer checks (4)")
    args = p.parse_args(argv)
    if not (math.isfinite(args.factor) and args.factor > 0):
        p.error(f"--factor: must be finite and > 0, got {args.factor}")
    if args.bin < 1 or args.min_points < 1:
        p.error("--bin and --min-points must be >= 1")
    points = [pt for run in args.runs for pt in check_points(run)]
    rows = curve(points, args.bin, args.factor, args.min_points)
    if not rows:
        raise SystemExit(f"guard_curve: no bin has {args.min_points} checks")
    print("| updates (mean) | checks | mean greedy SP | SE | floor |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['update']:.0f} | {r['checks']:.0f} | {r['mean']:.3f} | {r['se']:.3f} | {r['floor']:.3f} |")
    pts = ", ".join(f"[{r['update']:.0f}, {r['floor']:.3f}]" for r in rows)
    print(f"\n--set 'learner.trajedi.guard.floor_curve=[{pts}]'")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
