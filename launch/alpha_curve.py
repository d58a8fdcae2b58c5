"""Issue 20, item 5: how far a pool's members move apart per unit alpha (no training).

    python launch/alpha_curve.py --runs 2=runs/zsc2_alpha/a2.0 5=runs/zsc2_alpha/a5.0 \
        10=runs/zsc2_alpha/a10.0 --out runs/zsc2_alpha/alpha_curve.png

Each --runs item is ALPHA=DIR or ALPHA=DIR:LABEL: a launch/cpu_study.py out dir holding seed
runs <LABEL>_s<seed> of one pool method (LABEL may be left out when DIR holds one method's runs;
alpha 0 is a pool_br dir, e.g. 0=runs/zsc2:pool_br). Per alpha and seed, from the run's final
checkpoint and its TensorBoard events (pbt.ladder.pool_point):
  - JSD logged: the last trajedi/jsd_mean (the learners' own estimate; pool_br logs it when
    learner.trajedi.monitor is true);
  - JSD softmax / TV joint (matrix game): the exact JSD and the mean pairwise total variation of
    the members' softmax(Q / temperature) joint-action distributions (row x column);
  - TV first move: the same TV at the game's first move (any game);
  - distinct greedy: distinct conventions among the members' greedy SP games (same decks);
  - member SP, intra XP, intra XP / SP: greedy games between the members, --games per pairing.
Printed: mean +- SE over seeds per alpha (a markdown table), the figure to --out (JSDs and TV;
XP / SP and distinct conventions; symmetric-log alpha axis), and, last, JSON of every seed.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from pbt import ladder  # noqa: E402


def parse_runs(items: list[str]) -> list[tuple[float, Path, str | None]]:
    """ALPHA=DIR[:LABEL] items -> (alpha, dir, label or None); LadderError on a bad one."""
    out = []
    for item in items:
        alpha_s, sep, rest = item.partition("=")
        try:
            alpha = float(alpha_s)
        except ValueError:
            alpha = float("nan")
        if not sep or not rest or not alpha >= 0:
            raise ladder.LadderError(f"--runs {item!r}: expected ALPHA=DIR or ALPHA=DIR:LABEL "
                                     f"with ALPHA a number >= 0")
        folder, label = Path(rest), None
        if not folder.is_dir() and ":" in rest:
            head, _, label = rest.rpartition(":")
            folder = Path(head)
        if not folder.is_dir():
            raise ladder.LadderError(f"--runs {item!r}: {folder} is not a directory")
        out.append((alpha, folder, label or None))
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", nargs="+", required=True, metavar="ALPHA=DIR[:LABEL]")
    p.add_argument("--out", type=Path, default=None, help="the figure (PNG); none if not given")
    p.add_argument("--games", type=int, default=200, help="greedy games per member pairing "
                   "(the matrix game is deterministic: 1 is enough there)")
    p.add_argument("--seed", type=int, default=0, help="evaluation deck seed")
    args = p.parse_args(argv)
    try:
        if args.games < 1:
            raise ladder.LadderError(f"--games: must be >= 1, got {args.games}")
        if args.out is not None and args.out.suffix.lower() != ".png":
            raise ladder.LadderError(f"--out {args.out}: must name a .png file")
        specs = parse_runs(args.runs)
        runs = [(a, s, r) for a, folder, label in specs for s, r in ladder.pool_runs(folder, label)]
        points = [ladder.pool_point(r, a, s, args.games, args.seed) for a, s, r in runs]
    except ladder.LadderError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    rows = ladder.curve(points)
    print(ladder.format_curve(rows))
    if args.out is not None:
        ladder.curve_png(rows, args.out)
        print(f"figure: {args.out}")
    print(json.dumps({"alphas": rows, "seeds": [asdict(p) for p in points]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
