"""The repairing guard's study table (issue 22's targets), from finished pool runs.

    python launch/guard_table.py --baseline runs/zsc_restore/a0/pool_br_s{0,1,2} \\
        --runs runs/zsc_restore/a1/trajedi_s{0,1,2} --runs runs/zsc_restore/a5/trajedi_s{0,1,2}

Per run (each a run directory with a final checkpoint): every member's final greedy SP (the
run's own final evaluation, TensorBoard `eval/sp/member<i>`; and where launch/cpu_study.py
evaluated the members, `eval_members/` beside the run, that figure too), the population JSD at the end
(`trajedi/jsd_mean`), and from the final checkpoint's learner states the repairing guard's
restores, dips (two levels) and updates lost per member, its weight at the end, the member updates, and the share
of the run's wall time spent in guard evaluations (`learner/guard_eval_s`). Then, per `--runs`
group, the targets: every member's SP >= 0.9 x the baseline runs' mean member SP, and the
mean JSD >= 2 x the baseline's, and the restores the group's runs logged (the runner's
"guard: restored ..." lines in `<run>.log` beside each run directory, as launch/cpu_study.py
writes them): how many, how many at the final check, and the quartiles of the member's full
TrajeDi weight when the restore fired (alpha after the restore / `alpha_cut`) and of its greedy
SP on the guard's decks then. On the signalling game (configs/zsc) also the exact figures of
the final members by enumeration (`pbt.signal_exact`): their population JSD_gamma and greedy SP,
with no sampling noise (the logged JSD is one replay batch's estimate), and the targets on them.
Prints markdown; reads only, trains nothing.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from pbt.base import layout  # noqa: E402
from pbt.checkpoint import latest_checkpoint, open_checkpoint  # noqa: E402
from pbt.ladder import mean_se  # noqa: E402
from pbt.signal_exact import run_figures  # noqa: E402
from pbt.tb_logger import read_scalars  # noqa: E402


def _checkpoint(run: Path) -> Path:
    ckpt = latest_checkpoint(run)
    if ckpt is None:
        raise SystemExit(f"guard_table: {run}: no checkpoint found (not a finished run directory)")
    return ckpt


def run_row(run: Path) -> dict[str, Any]:
    """The figures of one finished run (see the module docstring)."""
    ckpt = open_checkpoint(_checkpoint(run))
    n = int(ckpt.config["population"]["n_members"])
    tb = layout.RunLayout(run).tb
    series = read_scalars(tb) if tb.is_dir() else {}  # the events file, read once

    def final_scalar(tag: str) -> float | None:  # its last value, None if never logged
        return float(series[tag][-1][1]) if series.get(tag) else None

    row: dict[str, Any] = {"run": str(run), "seed": ckpt.config.get("seed"),
                           "alpha": float(ckpt.config["learner"]["trajedi"]["alpha"]),
                           "mode": ckpt.config["learner"]["trajedi"]["guard"]["mode"],
                           "elapsed_s": float(ckpt.meta.get("elapsed_s", float("nan"))),
                           "sp": [], "restores": [], "dips": [], "lost": [], "weight": [], "updates": [],
                           "eval_s": []}
    for i in range(n):
        row["sp"].append(final_scalar(f"eval/sp/member{i}"))
        state = ckpt.load_state(f"learner_{i}")
        row["updates"].append(int(state["num_updates"]))
        g = state.get("restore_guard")
        row["restores"].append(int(g["restores"]) if g else None)
        row["lost"].append(int(g["updates_lost"]) if g else None)
        row["dips"].append(int(g.get("dips", 0)) if g else None)
        row["weight"].append(final_scalar(f"trajedi/alpha_eff/member{i}"))
        row["eval_s"].append(final_scalar(f"learner/guard_eval_s/member{i}"))
    row["jsd"] = final_scalar("trajedi/jsd_mean")
    row["events"] = restore_events(run, float(ckpt.config["learner"]["trajedi"]["guard"]["alpha_cut"]))
    row["study_sp"] = study_member_sp(run)
    exact = run_figures(run)  # None off the signalling game
    row["exact_jsd"] = None if exact is None else exact.jsd
    row["exact_sp"] = None if exact is None else exact.greedy_sp
    return row


def study_member_sp(run: Path) -> list[float] | None:
    """Each member's greedy SP from launch/cpu_study.py's members evaluation of the run
    (``<run>/../eval_members/<run name>/results.json``: `--games` per pairing, 500 in the
    studies, on the evaluation decks), None when there is none."""
    path = run.parent / "eval_members" / run.name / "results.json"
    if not path.exists():
        return None
    methods = json.loads(path.read_text())["methods"]
    agents = next(iter(methods.values()))["agents"]
    return [float(a["sp"]["mean"]) for a in sorted(agents, key=lambda a: a["policy_id"])
            if a["role"] == "member"]


RESTORE_LINE = re.compile(r"guard: restored the last good snapshot at update \d+( \(final check\))? "
                          r"\(greedy SP (?P<sp>-?[0-9.]+) < floor .*?alpha now (?P<alpha>[0-9.e+-]+),")


def restore_events(run: Path, alpha_cut: float) -> list[dict[str, float]]:
    """The restores `run` logged: per restore the greedy SP at it, the member's full weight
    before it (alpha after / alpha_cut) and whether it came at the final check. [] when the run
    has no `<run>.log` beside it."""
    log = run.parent / f"{run.name}.log"
    if not log.exists():
        return []
    return parse_restores(log.read_text(errors="replace"), alpha_cut)


def parse_restores(text: str, alpha_cut: float) -> list[dict[str, float]]:
    """The restore lines of a run's log `text` (see `restore_events`)."""
    events = []
    for line in text.splitlines():
        m = RESTORE_LINE.search(line)
        if m:
            events.append({"sp": float(m["sp"]), "weight": float(m["alpha"]) / alpha_cut,
                           "final": float(m.group(1) is not None)})
    return events


def _quartiles(xs: list[float]) -> str:
    import numpy as np
    q = np.percentile(np.asarray(xs), [25, 50, 75]) if xs else None
    return "-" if q is None else f"{q[1]:.2f} (quartiles {q[0]:.2f}-{q[2]:.2f})"


def _f(x: float | None, nd: int = 2) -> str:
    return "-" if x is None else f"{x:.{nd}f}"


def _ints(xs: list[int | None]) -> str:
    return " / ".join("-" if x is None else str(x) for x in xs)


def print_rows(rows: list[dict[str, Any]]) -> None:
    print("| run | alpha | guard | members' greedy SP | cpu_study's members SP | JSD | exact greedy SP "
          "| exact JSD | restores | dips | updates lost | member updates | alpha_eff at end "
          "| guard eval share of wall time |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        evals = [e for e in r["eval_s"] if e is not None]
        share = (sum(evals) / r["elapsed_s"]) if evals and r["elapsed_s"] > 0 else None
        print(f"| {Path(r['run']).parent.name}/{Path(r['run']).name} | {r['alpha']:g} | {r['mode']} "
              f"| {' / '.join(_f(s) for s in r['sp'])} "
              f"| {'-' if r['study_sp'] is None else ' / '.join(_f(s) for s in r['study_sp'])} "
              f"| {_f(r['jsd'], 3)} "
              f"| {'-' if r['exact_sp'] is None else ' / '.join(_f(s) for s in r['exact_sp'])} "
              f"| {_f(r['exact_jsd'], 3)} | {_ints(r['restores'])} | {_ints(r['dips'])} "
              f"| {_ints(r['lost'])} | {_ints(r['updates'])} "
              f"| {' / '.join(_f(w, 4) for w in r['weight'])} | {_f(share, 3)} |")


def _mean(xs: list[float]) -> float | None:
    return mean_se(xs)[0]


def target_line(g: list[dict[str, Any]], sp_key: str, jsd_key: str, base_sp: float | None,
                base_jsd: float | None) -> str:
    """Issue 22's two targets for one group of runs: every member's SP >= 0.9 x the baseline's
    mean member SP, and the group's mean JSD (+- its SE over runs) >= 2 x the baseline's."""
    sps = [s for r in g for s in r[sp_key] if s is not None]
    jsd, se = mean_se([r[jsd_key] for r in g if r[jsd_key] is not None])
    sp_ok = base_sp is not None and bool(sps) and min(sps) >= 0.9 * base_sp
    jsd_ok = base_jsd is not None and jsd is not None and jsd >= 2 * base_jsd
    alpha = g[0]["alpha"] if g else float("nan")
    ratio = None if not (jsd and base_jsd) else jsd / base_jsd
    # how many of its SEs the group's mean JSD lies above (or below) the target 2 x baseline
    z = None if jsd is None or base_jsd is None or not se else (jsd - 2 * base_jsd) / se
    return (f"alpha {alpha:g}: lowest member SP {_f(min(sps) if sps else None)} -> "
            f"{'met' if sp_ok else 'NOT met'}; mean JSD {_f(jsd, 3)} +- {_f(se, 3)} = "
            f"{_f(ratio)}x the baseline -> {'met' if jsd_ok else 'NOT met'} "
            f"({_f(z, 1)} SE from 2x)")


def paired_line(g: list[dict[str, Any]], base: list[dict[str, Any]], jsd_key: str) -> str | None:
    """The group's JSD minus the baseline run's of the same seed (a seed fixes both pools'
    initial networks), over the seeds both have: mean +- SE over seeds, and how many are above.
    None when no seed is shared."""
    by_seed = {r["seed"]: r[jsd_key] for r in base if r["seed"] is not None and r[jsd_key] is not None}
    diffs = [r[jsd_key] - by_seed[r["seed"]] for r in g
             if r["seed"] in by_seed and r[jsd_key] is not None]
    if not diffs:
        return None
    mean, se = mean_se(diffs)
    return (f"paired by seed: JSD minus the same seed's alpha-0 JSD {_f(mean, 3)} +- {_f(se, 3)} "
            f"over {len(diffs)} seeds, above 0 in {sum(d > 0 for d in diffs)}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--baseline", type=Path, nargs="+", required=True,
                   help="the alpha-0 pool runs (same config and seeds)")
    p.add_argument("--runs", type=Path, nargs="+", action="append", required=True,
                   help="one group of guarded runs (repeat for each alpha)")
    args = p.parse_args(argv)
    base = [run_row(r) for r in args.baseline]
    groups = [[run_row(r) for r in group] for group in args.runs]
    print_rows(base + [r for g in groups for r in g])
    every = base + [r for g in groups for r in g]
    exact = all(r["exact_sp"] is not None for r in every)
    study = all(r["study_sp"] is not None for r in every)
    kinds = [("evaluated SP, logged JSD", "sp", "jsd")] + (
        [("cpu_study's members SP (its --games per member), logged JSD", "study_sp", "jsd")]
        if study else []) + ([("exact SP and JSD", "exact_sp", "exact_jsd")] if exact else [])
    for label, sp_key, jsd_key in kinds:
        base_sp = _mean([s for r in base for s in r[sp_key] if s is not None])
        base_jsd, base_se = mean_se([r[jsd_key] for r in base if r[jsd_key] is not None])
        print(f"\n{label}. baseline: mean member SP {_f(base_sp)} (floor of the target 0.9 x = "
              f"{_f(None if base_sp is None else 0.9 * base_sp)}), mean JSD {_f(base_jsd, 3)} "
              f"+- {_f(base_se, 3)}")
        for g in groups:
            print(target_line(g, sp_key, jsd_key, base_sp, base_jsd))
            paired = paired_line(g, base, jsd_key)
            if paired:
                print(f"  {paired}")
    for g in groups:
        restores = [sum(x for x in r["restores"] if x is not None) for r in g]
        lost = [sum(x for x in r["lost"] if x is not None) for r in g]
        alpha = g[0]["alpha"] if g else float("nan")
        print(f"alpha {alpha:g}: restores per run {restores}, updates lost per run {lost}")
        events = [e for r in g for e in r["events"]]
        if events:
            print(f"  logged restores {len(events)} ({int(sum(e['final'] for e in events))} at the "
                  f"final check); weight at a restore: median {_quartiles([e['weight'] for e in events])}; "
                  f"greedy SP at a restore: median {_quartiles([e['sp'] for e in events])}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
