"""A CPU study: the paper's three methods at equal CPU per run, evaluated as in Table 1.

    python launch/cpu_study.py --configs configs/zsc --out runs/zsc --seeds 0 1 2 3 4   # the ZSC study
    python launch/cpu_study.py --out runs/study                   # small Hanabi (configs/study)
    python launch/cpu_study.py --configs configs/study_no_op --out runs/study_no_op

Trains, for every seed, one run of each method with the configs in the `--configs` folder:
`independent.yaml` (independently trained self-play agents; an older folder's `op.yaml` is taken
for it, and `--methods op` is an alias), `pool_br.yaml` (a pool with a common BR, no diversity)
and `trajedi.yaml` (the same pool with TrajeDi); on request (`--methods`), the controls of the
matrix-game study (configs/zsc2, docs/matrix_env.md): `trajedi_no_xp.yaml` (TrajeDi members
without cross-play training) and `fixed_pool_br.yaml` (a BR of fixed scripted members). Every run uses the serial runtime with one
thread and the wall-clock budget of its config (`budget.max_wall_s`), so at equal budgets each
costs the same CPU time; `--parallel` runs go side by side (one per core). Runs that already
finished (a final checkpoint exists) are skipped, so an interrupted study continues.

Then, with `launch/evaluate.py`:
- OUT/eval: Table 1 (each method's agents: the BR of a pool run, the members of an independent
  run), SP and within-method XP (both seat orders), XP heatmaps, action matrices;
- OUT/eval_members/<run>: for every pool run, its members against each other (`--agents
  members`): the intra-pool XP matrix;
and writes OUT/summary.json and prints, per method, the Table 1 figures, the intra-pool XP / SP
ratio and the pool's final JSD estimate (TensorBoard's `trajedi/jsd_mean`; logged when TrajeDi
is on or `learner.trajedi.monitor` is true), and the BR-vs-BR difference in units of its
standard error (and each control's BR against the pool BR the same way). Every XP SE is a delete-one-seed jackknife (`pbt.analysis.cluster_jackknife`:
deleting a seed drops every pair with its agent, so pairs that share an agent are not counted
as independent); the difference's SE deletes each seed from both methods at once
(`pbt.analysis.jackknife_difference`). The older over-pairs SEs stay beside them as
``se_pairs`` / ``se_diff_pairs``.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
METHODS = ("independent", "pool_br", "trajedi")
CONTROLS = ("trajedi_no_xp", "fixed_pool_br")
"""The controls of the matrix-game study (configs/zsc2): run only when named in --methods."""
ALIASES = {"op": "independent"}  # the name of the independent method in the older studies


def finished(run: Path) -> bool:
    sys.path.insert(0, str(REPO))
    from pbt.checkpoint import CheckpointError, latest_checkpoint, open_checkpoint

    try:
        path = latest_checkpoint(run) if run.exists() else None
        return path is not None and bool(open_checkpoint(path).meta.get("final"))
    except CheckpointError:
        return False


def method_config(folder: Path, method: str) -> Path:
    """The config file of a method in `folder`; the independent method may be `op.yaml`."""
    names = [method] + [alias for alias, m in ALIASES.items() if m == method]
    for name in names:
        if (folder / f"{name}.yaml").is_file():
            return folder / f"{name}.yaml"
    raise SystemExit(f"error: --configs {folder}: no {' or '.join(n + '.yaml' for n in names)}")


def final_scalar(run: Path, tag: str) -> float | None:
    """The last value of a TensorBoard scalar of a run, or None when it was never logged
    (`pbt.ladder.final_scalar`)."""
    sys.path.insert(0, str(REPO))
    from pbt.ladder import final_scalar as last_value

    return last_value(run, tag)


def _mean(xs: list[float]) -> float | None:
    return sum(xs) / len(xs) if xs else None


def summarise(out: Path, labels: dict[str, str], seeds: list[int]) -> dict[str, Any]:
    """Table 1 figures, intra-pool XP / SP and JSD per method, from the evaluation outputs."""
    table = json.loads((out / "eval" / "results.json").read_text())["methods"]
    jack = {}
    summary: dict[str, Any] = {}
    for method, label in labels.items():
        entry: dict[str, Any] = {"config": label, "table1": table[label]["summary"]}
        if table[label]["summary"]["xp"] is not None:
            jack[method] = method_jackknife(table[label])
        intra, jsd = [], []
        for seed in seeds:
            run = out / f"{label}_s{seed}"
            members = out / "eval_members" / run.name / "results.json"
            if members.is_file():
                s = json.loads(members.read_text())["methods"][run.name]["summary"]
                if s["xp"] is not None and s["sp"]["mean"]:
                    intra.append({"seed": seed, "sp": s["sp"]["mean"], "xp": s["xp"]["mean"],
                                  "xp_over_sp": s["xp"]["mean"] / s["sp"]["mean"]})
            value = final_scalar(run, "trajedi/jsd_mean")
            if value is not None:
                jsd.append(value)
        entry["intra_pool"] = intra
        entry["intra_xp_over_sp_mean"] = _mean([r["xp_over_sp"] for r in intra])
        entry["jsd_final_mean"] = _mean(jsd)
        summary[method] = entry
    for method in ("trajedi", *CONTROLS):
        if not {method, "pool_br"} <= summary.keys():
            continue
        a, b = (summary[m]["table1"]["xp"] for m in (method, "pool_br"))
        if a and b:
            # the SE of the difference: a delete-one-seed jackknife over both methods at once
            # (pbt.analysis.jackknife_difference); the old one, from the pair SEs, beside it
            diff, se = _jackknife_diff(jack[method], jack["pool_br"])
            entry = {"diff": a["mean"] - b["mean"], "se_diff": se,
                     "z": diff / se if se is not None and se > 0 else None}
            if a.get("se_pairs") is not None and b.get("se_pairs") is not None:
                entry["se_diff_pairs"] = math.sqrt(a["se_pairs"] ** 2 + b["se_pairs"] ** 2)
            summary[f"{method}_minus_pool_br_xp"] = entry
    return summary


def run_seed(run: str) -> str:
    """The seed of a study run from its name (``<method>_s<seed>``), else the name itself:
    the cluster the jackknife deletes, the same label in every method."""
    m = re.search(r"_s(\d+)$", run)
    return m.group(1) if m else run


def method_jackknife(entry: dict[str, Any]):
    """The XP jackknife over seeds of one method's evaluate.py results.json entry."""
    sys.path.insert(0, str(REPO))
    import numpy as np

    from pbt import analysis

    matrix = np.array([[np.nan if x is None else x for x in row] for row in entry["xp_matrix"]])
    return analysis.xp_jackknife(matrix, [run_seed(a["run"]) for a in entry["agents"]])


def _jackknife_diff(a: Any, b: Any) -> tuple[float, float | None]:
    sys.path.insert(0, str(REPO))
    from pbt import analysis

    diff, se = analysis.jackknife_difference(a, b)
    return diff, (se if math.isfinite(se) else None)


def print_summary(summary: dict[str, Any]) -> None:
    def fmt(x: float | None, nd: int = 2) -> str:
        return "-" if x is None else f"{x:.{nd}f}"

    def cell(s: dict[str, Any] | None) -> str:
        return "-" if s is None else f"{s['mean']:.2f} +- {fmt(s['se'])}"

    print("| method | SP | XP | intra-pool XP / SP | JSD (final) |")
    print("|---|---|---|---|---|")
    for method, e in summary.items():
        if method.endswith("_minus_pool_br_xp"):
            continue
        sp, xp = e["table1"]["sp"], e["table1"]["xp"]
        print(f"| {method} | {cell(sp)} | {cell(xp)} | {fmt(e['intra_xp_over_sp_mean'])} "
              f"| {fmt(e['jsd_final_mean'], 3)} |")
    for method in ("trajedi", *CONTROLS):
        d = summary.get(f"{method}_minus_pool_br_xp")
        if d:
            name = "TrajeDi" if method == "trajedi" else method
            print(f"{name} BR XP - pool BR XP = {d['diff']:.3f} +- {fmt(d['se_diff'], 3)} "
                  f"({fmt(d['z'])} jackknife standard errors; over pairs: +- "
                  f"{fmt(d.get('se_diff_pairs'), 3)})")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=REPO / "runs" / "study")
    p.add_argument("--configs", type=Path, default=REPO / "configs" / "study",
                   help="folder holding independent.yaml (or op.yaml), pool_br.yaml, trajedi.yaml")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--methods", nargs="+", choices=METHODS + CONTROLS + tuple(ALIASES), default=list(METHODS),
                   help=f"default: {' '.join(METHODS)}; the controls {' and '.join(CONTROLS)} run when named")
    p.add_argument("--parallel", type=int, default=2, help="runs trained side by side")
    p.add_argument("--games", type=int, default=1000, help="evaluation games per pairing")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="extra config override for every run")
    args = p.parse_args(argv)
    if args.parallel < 1:
        p.error("--parallel must be >= 1")
    methods = list(dict.fromkeys(ALIASES.get(m, m) for m in args.methods))
    configs = {m: method_config(args.configs, m) for m in methods}
    labels = {m: configs[m].stem for m in methods}  # run and table names: op_s0 in older studies
    args.out.mkdir(parents=True, exist_ok=True)
    jobs = [(m, s) for s in args.seeds for m in methods]
    running: list[tuple[subprocess.Popen, str, float]] = []
    t0 = time.monotonic()
    for method, seed in jobs:
        run = args.out / f"{labels[method]}_s{seed}"
        if finished(run):
            print(f"{run.name}: already finished", flush=True)
            continue
        while len(running) >= args.parallel:
            running = _reap(running)
        cmd = [sys.executable, str(REPO / "launch" / "hanabi_pool.py"), "--config",
               str(configs[method]), "--logdir", str(run),
               "--set", f"seed={seed}", "--set", f"name={run.name}"]
        for item in args.overrides:
            cmd += ["--set", item]
        log = open(args.out / f"{run.name}.log", "w")  # noqa: SIM115 - closed with the process
        print(f"[{time.monotonic() - t0:6.0f}s] start {run.name}", flush=True)
        running.append((subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT), run.name, time.monotonic()))
    while running:
        running = _reap(running)
    print(f"[{time.monotonic() - t0:6.0f}s] training done; evaluating", flush=True)
    evaluate = [sys.executable, str(REPO / "launch" / "evaluate.py"), "--games", str(args.games),
                "--threads", "1"]
    cmd = evaluate + ["--out", str(args.out / "eval")]
    for method in methods:
        cmd += ["--method", labels[method], *[str(args.out / f"{labels[method]}_s{s}") for s in args.seeds]]
    rc = subprocess.call(cmd)
    if rc != 0:
        return rc
    for method in methods:
        if method == "independent":
            continue  # its members are the Table 1 agents already
        for seed in args.seeds:
            run = args.out / f"{labels[method]}_s{seed}"
            print(f"[{time.monotonic() - t0:6.0f}s] intra-pool XP of {run.name}", flush=True)
            rc = subprocess.call(evaluate + ["--agents", "members", "--out", str(args.out / "eval_members" / run.name),
                                             "--method", run.name, str(run)], stdout=subprocess.DEVNULL)
            if rc != 0:
                return rc
    summary = summarise(args.out, labels, args.seeds)
    (args.out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    print_summary(summary)
    return 0


def _reap(running: list[tuple[subprocess.Popen, str, float]]) -> list[tuple[subprocess.Popen, str, float]]:
    time.sleep(2.0)
    still = []
    for proc, name, start in running:
        rc = proc.poll()
        if rc is None:
            still.append((proc, name, start))
        elif rc != 0:
            raise SystemExit(f"{name} failed with exit code {rc}; see its log")
        else:
            print(f"{name}: done in {time.monotonic() - start:.0f}s", flush=True)
    return still


if __name__ == "__main__":
    sys.exit(main())
