"""Figure 3: do TrajeDi populations find every solution of the two trees of Figure 2?

For each tree (complete binary tree of depth 4; the 'incomplete' chain of 16 leaves), train
``num_populations`` populations of ``population_size`` tabular softmax policies in four settings:
baseline / TrajeDi x random / entropic initialisation. Member i trains on its own sampled
trajectories only (as a learner does in the distributed setting)::

    loss_i = -REINFORCE(own B trajectories, leave-one-out baseline)
             + alpha * trajedi_surrogate(logp of every member on them, member=i, gamma)

(alpha = 0 for the baselines). Reported per setting: the population-average trajectory
distribution pi_hat(tau), averaged over populations with its standard deviation (the bars of
Figure 3), and ``full_coverage`` = the number of populations in which every solution leaf
(reward == high_reward) has probability >= coverage_threshold under at least one member.

Vectorisation: all populations x members of one tree are one logits tensor [G, n, I, A], and
the TrajeDi surrogate of every (population, member) pair is one call
(`agents.tabular.population_trajedi_loss`, which gives each member exactly the gradient of its
own ``trajedi_surrogate(..., member=i)`` call).

Usage::

    python launch/toy_trees.py                                  # both estimators, ~minutes
    python launch/toy_trees.py --set estimator=exact --out results/trees_exact
    python launch/toy_trees.py --set iterations=20 --set num_populations=2 --out /tmp/t

Writes ``OUT/results.json``::

    {"complete"|"incomplete": {"baseline_random"|...|"trajedi_entropic":
        {"pi_hat": [16 floats, leaf 1 first], "pi_hat_std": [...], "full_coverage": int, ...}},
     "estimator": "exact", "by_estimator": {"tangent": {...same layout...}, "exact": {...}},
     "config": {...}, "wall_s": float}

The top-level tree keys hold the headline estimator's results (``exact`` when ``estimator:
both``, the default: it found more solutions at no cost in return on the measured tables);
``by_estimator`` holds every estimator run side by side (the baselines do not use TrajeDi, so
they are trained once, in the tangent run that goes first, and appear under every estimator). Figures:
``OUT/toy_trees_<estimator>.png`` and ``OUT/toy_trees_curves.png``.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Sequence

import numpy as np
import torch

if __package__ in (None, ""):  # run as a script: make the repo importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from agents.guard import RewardGuard, TrajediGuardConfig  # noqa: E402
from agents.tabular import (  # noqa: E402
    TableSpec,
    init_logits,
    policy_log_probs,
    population_trajedi_loss,
    reinforce_loss,
    sample_trajectories,
    step_log_probs,
    trajectory_log_probs,
)
from envs.toys import ToyGame, complete_tree, incomplete_tree  # noqa: E402
from launch import toy_common  # noqa: E402
from pbt.base.config import check  # noqa: E402
from pbt.base.trajedi import jsd_gamma_exact  # noqa: E402

_EST_SEED = {"tangent": 17, "exact": 29}  # sampling-stream offsets (hash() is salted per process)
SETTINGS = ("baseline_random", "baseline_entropic", "trajedi_random", "trajedi_entropic")
TreeName = Literal["complete", "incomplete"]


@dataclass
class ToyTreesConfig(toy_common.TabularPGConfig):
    """Figure 3 experiment (section 5.1)."""

    trees: list[TreeName] = field(default_factory=lambda: ["complete", "incomplete"])
    """Which trees of Figure 2 to run."""
    depth: int = 4
    """Depth of the complete binary tree (2^depth leaves; the paper: 4, 16 leaves)."""
    incomplete_leaves: int = 16
    """Number of leaves of the incomplete tree (the paper: 16)."""
    high_reward: float = 1.0
    """Reward at leaves whose 1-based index is a power of 2 (the solutions)."""
    low_reward: float = 0.1
    """Reward at the other leaves."""
    num_populations: int = 10
    """Independent populations per setting (the paper: 10)."""
    population_size: int = 5
    """Members per population, n (the paper: the number of solutions, 5)."""
    alpha: float = 4.0
    """TrajeDi weight in the TrajeDi settings (the paper: 4 on the incomplete tree; used for
    both trees here). The baselines use 0."""
    gamma: float = 1.0
    """Action discount of eq. 4 (the paper: 1, the plain trajectory JSD)."""
    estimator: Literal["tangent", "exact", "both"] = "both"
    """TrajeDi gradient estimator: 'tangent' (eq. 6), 'exact' (docs/design.md §6) or 'both'
    (the default: two runs of the TrajeDi settings side by side; the top-level results are the
    exact run, which found more solutions than tangent at no cost in return)."""
    coverage_threshold: float = 0.5
    """A solution leaf is covered if some member puts at least this probability on it."""
    guard: TrajediGuardConfig = field(default_factory=TrajediGuardConfig)
    """Reward guard of the TrajeDi settings (agents/guard.py, the same rule as the R2D2
    learner's): each member's weight is alpha_eff = alpha / (1 + lambda_i), keeping its return
    above (1 - tolerance) x its own best EMA return; the guard observes the mean return of the
    member's own sampled batch. Off by default."""

    def __post_init__(self) -> None:
        super().__post_init__()
        check(len(self.trees) >= 1, "trees", "must name at least one tree")
        check(len(set(self.trees)) == len(self.trees), "trees", f"duplicates in {self.trees}")
        check(1 <= self.depth <= 8, "depth", f"must be in [1, 8], got {self.depth}")
        check(2 <= self.incomplete_leaves <= 64, "incomplete_leaves",
              f"must be in [2, 64], got {self.incomplete_leaves}")
        check(self.high_reward > self.low_reward, "high_reward",
              f"must exceed low_reward ({self.low_reward}), got {self.high_reward}")
        check(self.num_populations >= 1, "num_populations", f"must be >= 1, got {self.num_populations}")
        toy_common.check_population(self.population_size, self.alpha, self.gamma)
        check(0 < self.coverage_threshold <= 1, "coverage_threshold",
              f"must be in (0, 1], got {self.coverage_threshold}")


def make_tree(name: str, cfg: ToyTreesConfig) -> ToyGame:
    if name == "complete":
        return complete_tree(cfg.depth, cfg.high_reward, cfg.low_reward)
    return incomplete_tree(cfg.incomplete_leaves, cfg.high_reward, cfg.low_reward)


def train_settings(game: ToyGame, cfg: ToyTreesConfig, settings: Sequence[str], estimator: str,
                   log_prefix: str, clock: toy_common.Clock) -> dict[str, Any]:
    """Train every population of every named setting on ``game`` at once; exact final stats."""
    spec = TableSpec.from_game(game)
    P, n = cfg.num_populations, cfg.population_size
    inits, alphas = [], []
    for name in settings:
        init = name.split("_")[1]
        # Init seed depends on (setting's init, population) only, so the baseline and TrajeDi
        # runs with the same init start from the same policies (paired comparison).
        g = torch.Generator().manual_seed(cfg.seed * 1000 + (0 if init == "random" else 1))
        inits.append(init_logits(game, (P, n), init, sigma=cfg.init_sigma, generator=g))
        alphas.append(cfg.alpha if name.startswith("trajedi") else 0.0)
    logits = torch.nn.Parameter(torch.cat(inits, 0))  # [S*P, n, I, A]
    alpha = torch.tensor(alphas, dtype=torch.float64).repeat_interleave(P)  # [S*P]
    td = alpha > 0  # [S*P] which groups use TrajeDi
    opt = (torch.optim.Adam([logits], lr=cfg.lr) if cfg.optimizer == "adam"
           else torch.optim.SGD([logits], lr=cfg.lr))
    # One guard entry per (TrajeDi population, member); None: the weight is cfg.alpha.
    guard = (RewardGuard(cfg.guard, cfg.alpha, shape=(int(td.sum()), n))
             if cfg.guard.mode != "off" and bool(td.any()) else None)
    gs = None  # the guard's latest state
    gen = torch.Generator().manual_seed(cfg.seed * 7919 + _EST_SEED[estimator])
    sol = torch.as_tensor(game.leaf_reward >= cfg.high_reward)  # [K]
    curves: dict[str, dict[str, list[float]]] = {s: {"iteration": [], "return": [], "jsd": [],
                                                     "solutions_covered": []} for s in settings}
    td_row = torch.cumsum(td.long(), 0) - 1  # row of each TrajeDi group in the guard's arrays

    def guard_mean(key: str, s_i: int) -> float:
        rows = td_row[s_i * P:(s_i + 1) * P].numpy()
        return float(np.mean(getattr(gs, key)[rows]))
    mask = spec.mask

    def exact_stats():
        with torch.no_grad():
            lp = trajectory_log_probs(step_log_probs(policy_log_probs(logits, spec.legal), spec), spec)
            p = torch.exp(lp)  # [S*P, n, K]
            ret = (p * spec.reward).sum(-1).mean(-1)  # [S*P]
            covered = ((p.max(1).values >= cfg.coverage_threshold) & sol).sum(-1)  # [S*P]
            stepl = step_log_probs(policy_log_probs(logits, spec.legal), spec)
            if n >= 2:
                jsd = torch.stack([jsd_gamma_exact(stepl[g], mask, cfg.gamma)
                                   for g in range(stepl.shape[0])])
            else:
                jsd = torch.zeros(stepl.shape[0], dtype=torch.float64)
        return p, ret, covered, jsd

    for it in range(cfg.iterations + 1):
        if it % cfg.log_every == 0 or it == cfg.iterations:
            _, ret, covered, jsd = exact_stats()
            parts = []
            for s_i, s in enumerate(settings):
                sl = slice(s_i * P, (s_i + 1) * P)
                c = curves[s]
                c["iteration"].append(it)
                c["return"].append(float(ret[sl].mean()))
                c["jsd"].append(float(jsd[sl].mean()))
                c["solutions_covered"].append(float(covered[sl].float().mean()))
                parts.append(f"{s} J={c['return'][-1]:.3f} jsd={c['jsd'][-1]:.3f} "
                             f"cov={c['solutions_covered'][-1]:.1f}")
                if gs is not None and s.startswith("trajedi"):  # the last update's weights
                    c.setdefault("guard_iteration", []).append(it)
                    c.setdefault("alpha_eff", []).append(guard_mean("weight", s_i))
                    c.setdefault("guard_lambda", []).append(guard_mean("lam", s_i))
                    parts[-1] += f" a_eff={c['alpha_eff'][-1]:.2f}"
            print(f"[{clock():6.1f}s] {log_prefix} it {it:5d}  " + " | ".join(parts), flush=True)
        if it == cfg.iterations:
            break
        logp_act = policy_log_probs(logits, spec.legal)  # [G, n, I, A]
        step = step_log_probs(logp_act, spec)  # [G, n, K, T]
        log_p = trajectory_log_probs(step, spec)  # [G, n, K]
        idx = sample_trajectories(log_p, cfg.batch_size, gen)  # [G, n, B]
        rl, _ = reinforce_loss(log_p.gather(-1, idx), spec.reward[idx], baseline=cfg.baseline)
        loss = rl.sum()
        if bool(td.any()) and guard is None:
            td_loss, _ = population_trajedi_loss(step[td], idx[td], mask, cfg.gamma, estimator)
            # Every TrajeDi group uses the same alpha (cfg.alpha).
            loss = loss + cfg.alpha * td_loss
        elif guard is not None:
            # each member's observed return: the mean of its own sampled batch
            gs = guard.update(spec.reward[idx[td]].mean(-1).numpy())
            td_loss, _ = population_trajedi_loss(step[td], idx[td], mask, cfg.gamma, estimator,
                                                 member_weight=torch.as_tensor(gs.weight))
            loss = loss + td_loss
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    p, ret, covered, jsd = exact_stats()
    out: dict[str, Any] = {}
    n_sol = int(sol.sum())
    for s_i, s in enumerate(settings):
        sl = slice(s_i * P, (s_i + 1) * P)
        pi_hat = p[sl].mean(1)  # [P, K] population-average trajectory distribution
        out[s] = {
            "pi_hat": [float(x) for x in pi_hat.mean(0)],
            "pi_hat_std": [float(x) for x in pi_hat.std(0, unbiased=False)],
            "full_coverage": int((covered[sl] == n_sol).sum()),
            "solutions_covered": [int(x) for x in covered[sl]],
            "mean_return": float(ret[sl].mean()),
            "jsd": float(jsd[sl].mean()),
            "jsd_per_population": [float(x) for x in jsd[sl]],
            "member_probs": [[[round(float(x), 6) for x in mem] for mem in pop] for pop in p[sl]],
            "curves": curves[s],
            "alpha": float(alphas[s_i]),
            **({"alpha_eff_final": guard_mean("weight", s_i),
                "guard_lambda_final": guard_mean("lam", s_i),
                "guard_reference_final": guard_mean("reference", s_i)}
               if gs is not None and s.startswith("trajedi") else {}),
            "estimator": estimator if s.startswith("trajedi") else None,
        }
    return out


def plot_bars(results: dict[str, Any], trees: Sequence[str], title: str, path: Path) -> None:
    plt = toy_common.matplotlib_pyplot()
    colors = {"baseline_random": "#9ecae1", "baseline_entropic": "#3182bd",
              "trajedi_random": "#fc9272", "trajedi_entropic": "#de2d26"}
    fig, axes = plt.subplots(len(trees), 1, figsize=(10, 3.2 * len(trees)), squeeze=False)
    for ax, tree in zip(axes[:, 0], trees, strict=True):
        res = results[tree]
        K = len(res[SETTINGS[0]]["pi_hat"])
        x = np.arange(K)
        w = 0.8 / len(SETTINGS)
        for s_i, s in enumerate(SETTINGS):
            ax.bar(x + (s_i - 1.5) * w, res[s]["pi_hat"], w, yerr=res[s]["pi_hat_std"],
                   color=colors[s], label=f"{s} (full cover {res[s]['full_coverage']})",
                   error_kw={"elinewidth": 0.7, "capsize": 1.5})
        ax.set_xticks(x, [str(k + 1) for k in range(K)])
        for k in range(K):
            if (k + 1) & k == 0:  # solution leaves (power of 2)
                ax.get_xticklabels()[k].set_color("green")
                ax.get_xticklabels()[k].set_fontweight("bold")
        ax.set_ylabel(r"$\hat\pi(\tau)$")
        ax.set_xlabel("leaf (solutions in green)")
        ax.set_title(f"{tree} tree")
        ax.legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_curves(by_est: dict[str, Any], trees: Sequence[str], path: Path) -> None:
    plt = toy_common.matplotlib_pyplot()
    fig, axes = plt.subplots(len(trees), 2, figsize=(11, 3.2 * len(trees)), squeeze=False)
    for row, tree in zip(axes, trees, strict=True):
        for est, res in by_est.items():
            for s, r in res[tree].items():
                if est != next(iter(by_est)) and not s.startswith("trajedi"):
                    continue  # baselines are shared between estimators
                lab = s if not s.startswith("trajedi") else f"{s} [{est}]"
                c = r["curves"]
                row[0].plot(c["iteration"], c["return"], label=lab)
                row[1].plot(c["iteration"], c["solutions_covered"], label=lab)
        row[0].set_title(f"{tree}: mean exact return J")
        row[1].set_title(f"{tree}: solutions covered (of {1 + int(math.log2(len(r['pi_hat'])))})")
        for ax in row:
            ax.set_xlabel("iteration")
        row[1].legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(cfg: ToyTreesConfig, out: Path) -> dict[str, Any]:
    """Run the experiment of ``cfg``; write results.json and figures under ``out``."""
    torch.set_num_threads(1)  # tiny tensors: threads only add overhead
    clock = toy_common.Clock()
    estimators = ["tangent", "exact"] if cfg.estimator == "both" else [cfg.estimator]
    by_est: dict[str, dict[str, Any]] = {e: {} for e in estimators}
    for tree in cfg.trees:
        game = make_tree(tree, cfg)
        for e_i, est in enumerate(estimators):
            settings = SETTINGS if e_i == 0 else [s for s in SETTINGS if s.startswith("trajedi")]
            res = train_settings(game, cfg, settings, est, f"{tree}/{est}", clock)
            if e_i > 0:  # baselines do not depend on the estimator: share the first run's
                res = {**{s: by_est[estimators[0]][tree][s] for s in SETTINGS
                          if s.startswith("baseline")}, **res}
            by_est[est][tree] = {s: res[s] for s in SETTINGS}
            summary = ", ".join(f"{s}: {res[s]['full_coverage']}/{cfg.num_populations}"
                                for s in SETTINGS)
            print(f"[{clock():6.1f}s] {tree}/{est} full coverage: {summary}", flush=True)
    # the headline results: 'exact' when both run (it beats 'tangent' on the measured tables,
    # RESULTS.md, "The reward guard"); the training order (tangent first) keeps every number as is
    headline = "exact" if cfg.estimator == "both" else cfg.estimator
    results: dict[str, Any] = dict(by_est[headline])
    results["estimator"] = headline
    results["by_estimator"] = by_est
    results["config"] = toy_common.config_block(cfg)
    results["wall_s"] = clock()
    out.mkdir(parents=True, exist_ok=True)
    for est in estimators:
        plot_bars(by_est[est], cfg.trees,
                  f"Figure 3: mean over {cfg.num_populations} populations of n="
                  f"{cfg.population_size} (TrajeDi estimator: {est}, alpha={cfg.alpha}, "
                  f"gamma={cfg.gamma})", out / f"toy_trees_{est}.png")
    plot_curves(by_est, cfg.trees, out / "toy_trees_curves.png")
    path = toy_common.write_results(out, results)
    print(f"[{clock():6.1f}s] wrote {path}", flush=True)
    return results


def main(argv: Sequence[str] | None = None) -> None:
    args = toy_common.parse_args("toy_trees", __doc__.splitlines()[0], argv)
    cfg = toy_common.load(ToyTreesConfig, args)
    run(cfg, Path(args.out))


if __name__ == "__main__":
    sys.exit(toy_common.main_guard(main))
