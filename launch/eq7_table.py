"""Exact eq. 7 tables of a small game (pbt/eq7.py; definitions in docs/design.md §12).

    python launch/eq7_table.py --game signal [--gamma 0.5] [--n 2 3] [--alpha-max 100]

For n in --n, every multiset of n members drawn from the game's candidate conventions gets
its best BR per BR class (memory: any policy of the whole observation history; memoryless:
the current round only) and per weighting (eq7: J_SP(BR) + sum_i J_XP(BR, pi_i); equal:
J_SP(BR) + mean_i J_XP(BR, pi_i)). Printed per (n, class, weighting): the best configuration
of each kind (collapse, diverse with a common BR, diverse without) at alpha = 0, and the alpha
windows where each kind (and which configuration) is eq. 7's global optimum. The last line is
the whole analysis as JSON. numpy only; the signalling game takes about a minute.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from pbt import eq7  # noqa: E402


def _fmt(x: float) -> str:
    return f"{x:.3f}".rstrip("0").rstrip(".") if abs(x) < 1e6 else f"{x:.3g}"


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--game", required=True, choices=sorted(eq7.GAMES))
    p.add_argument("--gamma", type=float, default=0.5, help="JSD_gamma's action discount "
                   "(default %(default)s, as configs/zsc and configs/zsc2)")
    p.add_argument("--n", type=int, nargs="+", default=[2, 3], help="population sizes")
    p.add_argument("--alpha-max", type=float, default=100.0, help="right end of the alpha axis")
    p.add_argument("--classes", nargs="+", choices=eq7.BR_CLASSES, default=list(eq7.BR_CLASSES))
    args = p.parse_args(argv)
    if not 0.0 <= args.gamma <= 1.0:
        p.error(f"--gamma: must be in [0, 1], got {args.gamma}")
    if any(n < 2 or n > 4 for n in args.n):
        p.error(f"--n: each must be in 2..4, got {args.n}")
    if args.alpha_max <= 0:
        p.error(f"--alpha-max: must be > 0, got {args.alpha_max}")
    spec = eq7.GAMES[args.game]
    t0 = time.time()
    game = spec.build()
    cands = spec.candidates(game)

    def namer(g: eq7.EnumGame, probs) -> str:
        return eq7.policy_summary(g, probs, [c.probs for c in cands])

    res = eq7.analyse(game, cands, ns=args.n, gamma=args.gamma, classes=args.classes,
                      namer=namer, alpha_max=args.alpha_max)
    res["about"] = spec.about
    res["seconds"] = round(time.time() - t0, 2)
    print(f"# eq. 7 on {game.name}: {spec.about}; gamma {args.gamma}; SP optimum {_fmt(game.sp_max)}")
    print("candidates (SP): " + ", ".join(f"{k} {_fmt(v)}" for k, v in res["candidates"].items()))
    print("XP with the uniform policy (the pull before a partner settles): " + ", ".join(
        f"{k} {_fmt(v)}" for k, v in res["xp_with_uniform"].items()))
    for n, per in res["n"].items():
        for key, s in per.items():
            print(f"\n## n = {n}, BR class {key.split('/')[0]}, weighting {key.split('/')[1]}"
                  + ("" if s["all_certified"] else " (some BRs not certified optimal)"))
            print("| kind | members | best BR | BR SP | BR XP per member | sum SP | BR part | "
                  "value at alpha 0 | JSD |")
            print("|---|---|---|---|---|---|---|---|---|")
            for kind, b in s["best"].items():
                print(f"| {kind} | {' + '.join(b['members'])} | {b['br']} | {_fmt(b['sp'])} | "
                      f"{', '.join(_fmt(x) for x in b['xp'])} | {_fmt(b['sp_sum'])} | "
                      f"{_fmt(b['value'])} | {_fmt(b['value_at_alpha0'])} | {_fmt(b['jsd'])} |")
            print("eq. 7's optimum by alpha: " + "; ".join(
                f"[{_fmt(w['from'])}, {_fmt(w['to'])}] {w['label']}" for w in s["windows"]))
            print("  configurations: " + "; ".join(
                f"[{_fmt(w['from'])}, {_fmt(w['to'])}] {w['label']}" for w in s["winners"]))
    print(f"({res['seconds']} s)")
    print(json.dumps(res))
    return res


if __name__ == "__main__":
    main()
