"""Issue 20's ladder: one row per rung, SP, XP and the robust-class fraction (no training).

    python launch/ladder_table.py --exact results/matrix_game_sweep/a4_s0.1 \
        --sampled results/matrix_game_sampled/a4_s0.1 --serial runs/zsc2 --ray runs/zsc2_ray

Rungs (each optional; one not given is printed as "not run"):
  --exact    a launch/matrix_game.py output dir run with gradients=exact (e.g. one a<alpha>_s<sigma>
             dir of launch/matrix_game_sweep.py --set gradients=exact): exact expected gradients
  --sampled  the same with gradients=sampled: sampled tabular REINFORCE
  --serial   a launch/cpu_study.py out dir (its eval/results.json) or a launch/evaluate.py out dir:
             the full system, serial runtime
  --ray      the same for a run with the Ray runtime and 2 workers

Per rung and method (trajedi, pool_br, independent; the tabular schemes trajedi_br, pool_br,
individual under those names): the output agents (the BR of each pool run, the independent
agents), their SP and XP (mean +- SE: tabular, over runs; full system, evaluate.py's
delete-one-seed jackknife for XP), XP / SP (scale-free: the testbed is the tabular matrix
times 5), and how many output agents end in the robust class: their greedy cell is (r1,c1) or
(r2,c1), the SP optima that share a column (pbt.ladder.robust_cells; the full system's cell is
read from the agent's greedy SP games, pbt.ladder.greedy_cell). The last line is JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from pbt import ladder  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    for rung in ladder.RUNGS:
        p.add_argument(f"--{rung}", type=Path, default=None, metavar="DIR",
                       help=f"{ladder.RUNG_NAMES[rung]}")
    args = p.parse_args(argv)
    try:
        rows = ladder.ladder({r: getattr(args, r) for r in ladder.RUNGS})
    except ladder.LadderError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(ladder.format_ladder(rows))
    print(json.dumps({"rows": [r.to_dict() for r in rows]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
