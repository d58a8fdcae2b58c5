"""Figure 4 over alpha x init sigma: the robust-class fraction of the TrajeDi BR against the pool BR.

    python launch/matrix_game_sweep.py --set gradients=exact            # issue 20, item 8
    python launch/matrix_game_sweep.py --alphas 1 --sigmas 1 --set num_runs=10

Runs `launch/matrix_game.py`'s three schemes (config file and ``--set`` overrides as there)
once per (alpha, init_sigma), writes each run's results under OUT/a<alpha>_s<sigma>/, and
prints one markdown row per run: the number of output agents (the BR, or the individual agent)
whose greedy joint action is in the robust class (`matrix_game.robust_cells`), of num_runs,
per scheme. pool_br (alpha 0) and individual do not depend on alpha; they are rerun with each
row's seed and sigma, so every row is self-contained.

Then, to explain the fractions from the objective itself, eq. 7's value over the *pure*
configurations (every member and the BR on one joint action each), for n = population_size:
the global optimum and every configuration no single policy can improve by moving to another
pure joint action (a "pure local optimum"; gradient ascent on a softmax policy does not
leave a strict one), per alpha. The last printed line is JSON of the whole table.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from collections import Counter
from pathlib import Path
from typing import Any, Sequence

import numpy as np

if __package__ in (None, ""):  # run as a script: make the repo importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from launch import matrix_game, toy_common  # noqa: E402
from launch.matrix_game import SCHEMES, MatrixGameConfig  # noqa: E402


def pure_value(M: np.ndarray, members: Sequence[tuple[int, int]], br: tuple[int, int],
               alpha: float) -> float:
    """Eq. 7 for pure policies: sum_i (J(pi_i) + J_XP(BR, pi_i)) + J(BR) + alpha * JSD.

    A pure member is one joint action (row, col); J_XP (eq. 1) is the mean of the two seat
    orders. The JSD of deterministic members is the entropy of the mixture: log n for n
    distinct joint actions, 0 for identical ones (gamma does not matter: one trajectory each).
    """
    v = sum(M[r, c] for r, c in members) + M[br]
    v += sum(0.5 * (M[r, br[1]] + M[br[0], c]) for r, c in members)
    p = np.array(list(Counter(members).values()), dtype=np.float64) / len(members)
    return float(v + alpha * -(p * np.log(p)).sum())


def pure_local_optima(M: np.ndarray, n: int, alpha: float) -> list[dict[str, Any]]:
    """Every pure configuration (n members + BR) that no single policy can strictly improve by
    switching to another pure joint action, best first (members as unordered multisets)."""
    cells = [(r, c) for r in range(M.shape[0]) for c in range(M.shape[1])]
    name = lambda x: f"r{x[0] + 1}c{x[1] + 1}"  # noqa: E731
    seen: set[tuple[tuple[str, ...], str]] = set()
    out = []
    for members in itertools.combinations_with_replacement(cells, n):
        for br in cells:
            v = pure_value(M, members, br, alpha)
            stable = True
            for who in range(n + 1):
                for d in cells:
                    mem, b = list(members), br
                    if who < n:
                        mem[who] = d
                    else:
                        b = d
                    if pure_value(M, mem, b, alpha) > v + 1e-9:
                        stable = False
                        break
                if not stable:
                    break
            key = (tuple(sorted(map(name, members))), name(br))
            if stable and key not in seen:
                seen.add(key)
                out.append({"members": list(key[0]), "br": key[1], "value": round(v, 4)})
    return sorted(out, key=lambda e: -e["value"])


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default=str(toy_common.REPO / "configs" / "matrix_game.yaml"))
    p.add_argument("--out", default=str(toy_common.REPO / "results" / "matrix_game_sweep"))
    p.add_argument("--alphas", type=float, nargs="+", default=[0.25, 1.0, 4.0])
    p.add_argument("--sigmas", type=float, nargs="+", default=[0.1, 1.0])
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    args = p.parse_args(argv)
    out = Path(args.out)
    rows = []
    cfg = None
    for sigma in args.sigmas:
        for alpha in args.alphas:
            ns = argparse.Namespace(config=args.config, seed=None, overrides=[
                *args.overrides, f"alpha={alpha}", f"init_sigma={sigma}"])
            cfg = toy_common.load(MatrixGameConfig, ns)
            res = matrix_game.run(cfg, out / f"a{alpha:g}_s{sigma:g}")
            rows.append({"alpha": alpha, "init_sigma": sigma, "num_runs": cfg.num_runs,
                         **{s: {"robust": round(res[s]["robust_fraction"] * cfg.num_runs),
                                "sp": res[s]["sp"], "xp": res[s]["xp"],
                                "final_joint_actions": res[s]["final_joint_actions"]}
                            for s in SCHEMES}})
    assert cfg is not None
    M = np.asarray(cfg.payoff, dtype=np.float64)
    optima = {f"{a:g}": pure_local_optima(M, cfg.population_size, a) for a in [0.0, *args.alphas]}
    print(f"\ngradients={cfg.gradients}, estimator={cfg.estimator}, {cfg.iterations} updates, "
          f"{cfg.optimizer} lr {cfg.lr}; output agents in the robust class, of {cfg.num_runs}:")
    print("| alpha | init sigma | trajedi_br | pool_br (alpha 0) | individual | trajedi_br XP | pool_br XP |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['alpha']:g} | {r['init_sigma']:g} | {r['trajedi_br']['robust']} "
              f"| {r['pool_br']['robust']} | {r['individual']['robust']} "
              f"| {r['trajedi_br']['xp']:.3f} | {r['pool_br']['xp']:.3f} |")
    print(f"\npure local optima of eq. 7 (n = {cfg.population_size}):")
    for a, opt in optima.items():
        print(f"  alpha {a}: " + "; ".join(f"{'+'.join(e['members'])} / BR {e['br']}: {e['value']}"
                                           for e in opt))
    summary = {"rows": rows, "pure_local_optima": optima, "config": toy_common.config_block(cfg)}
    out.mkdir(parents=True, exist_ok=True)
    (out / "sweep.json").write_text(json.dumps(summary, indent=1) + "\n")
    print(json.dumps({"rows": [{k: r[k] for k in ("alpha", "init_sigma")}
                               | {s: r[s]["robust"] for s in SCHEMES} for r in rows]}))
    return 0


if __name__ == "__main__":
    sys.exit(toy_common.main_guard(main))
