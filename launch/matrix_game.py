"""Figure 4: a common best response to a TrajeDi population finds the ZSC-robust solution.

Three schemes on the one-step cooperative matrix game ``payoff`` (row player = seat 0, column
player = seat 1, both get ``payoff[row][col]``), each ``num_runs`` independent runs:

- ``trajedi_br``: a population of ``population_size`` joint policies plus a common BR, trained
  on eq. 7: members on J(pi_i) + J_XP(BR, pi_i) + alpha * JSD_gamma, the BR on
  J(BR) + sum_i J_XP(BR, pi_i), J_XP as in eq. 1 (both seat orders, 1/2 each);
- ``pool_br``: the same with alpha = 0 (BR to an unregularised population);
- ``individual``: one joint policy per run trained in SP only.

All gradients are REINFORCE on sampled joint actions (leave-one-out baseline): every policy
samples ``batch_size`` SP games per step, and every (member, BR) pair samples ``batch_size``
games in each seat order; a cross-play game's log-probability is the row owner's plus the
column owner's, so both get their part of the gradient. The TrajeDi term of member i uses its
own SP samples only (`agents.tabular.population_trajedi_loss`).

With ``gradients: exact`` there is no sampling: every scheme ascends its exact expected
objective, eq. 7 summed over runs (`exact_objective`: expected returns and JSD_gamma, or its
tangent bound, by enumeration of the 12 joint actions), so the gradient is the expectation of
the sampled one and each run is deterministic given its initial logits. This separates the
method from the sampling noise (issue 20; `launch/matrix_game_sweep.py` runs the alpha x sigma
table).

Evaluation is exact (expected payoffs from the policy tables, no sampling), of the scheme's
output agent (the BR, or the individual agent): SP = mean over runs of J(a, a); XP = mean over
all ordered pairs of *different runs of the same scheme* of J(a^1, b^2); averaging over ordered
pairs covers both seat orders, i.e. it is the mean of J_XP(a, b) of eq. 1 over unordered pairs.

Usage::

    python launch/matrix_game.py
    python launch/matrix_game.py --set "payoff=[[1,0],[0,1]]" --set num_runs=10 --out /tmp/m
    python launch/matrix_game.py --set gradients=exact --set alpha=4 --set init_sigma=0.1

Writes ``OUT/results.json``::

    {"optimal": max payoff, "chance": mean payoff,
     "trajedi_br"|"pool_br"|"individual": {"sp": final SP, "xp": final XP, "sp_curve": [...],
        "xp_curve": [...], "sp_sem"/"xp_sem": ..., "final_joint_actions": {"r1c1": count, ...},
        "robust_fraction": share of runs whose output agent's greedy cell is robust, ...},
     "robust_cells": ["r1c1", "r2c1"] (`robust_cells`),
     "iterations": [...the curves' x axis...], "config": {...}, "wall_s": float}

and ``OUT/matrix_game.png`` (payoff matrix, SP and XP curves).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Sequence

import numpy as np
import torch

if __package__ in (None, ""):  # run as a script: make the repo importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from agents.guard import GuardState, RewardGuard, TrajediGuardConfig  # noqa: E402
from agents.tabular import (  # noqa: E402
    TableSpec,
    compose_seats,
    expected_return,
    init_logits,
    policy_log_probs,
    population_trajedi_loss,
    reinforce_loss,
    sample_trajectories,
    step_log_probs,
    trajectory_log_probs,
)
from envs.toys import check_payoff, matrix_game  # noqa: E402
from launch import toy_common  # noqa: E402
from pbt.base.config import ConfigError, check  # noqa: E402
from pbt.base.trajedi import jsd_gamma_exact, jsd_gamma_tangent_exact  # noqa: E402

SCHEMES = ("trajedi_br", "pool_br", "individual")

# The default payoff matrix; the reasoning behind it is in configs/matrix_game.yaml and in
# RESULTS.md ("Matrix game (Figure 4)").
DEFAULT_PAYOFF = [
    [1.0, 0.0, 0.0],
    [1.0, 0.0, 0.0],
    [0.0, 1.0, 0.6],
    [0.0, 0.6, 1.0],
]


@dataclass
class MatrixGameConfig(toy_common.TabularPGConfig):
    """Figure 4 experiment (section 5.2)."""

    payoff: list[list[float]] = field(default_factory=lambda: [list(r) for r in DEFAULT_PAYOFF])
    """Payoff matrix, a list of m >= 2 rows of k >= 2 numbers: payoff[row][col] is the common
    reward when the row player (seat 0) plays row and the column player (seat 1) plays col."""
    num_runs: int = 50
    """Independent runs per scheme (the paper: 50)."""
    population_size: int = 2
    """Members of each TrajeDi / pool population, excluding the BR (the paper: 2)."""
    alpha: float = 1.0
    """TrajeDi weight of the trajedi_br scheme (the pool_br scheme uses 0)."""
    gamma: float = 1.0
    """Action discount of eq. 4. The game is played as two steps (row, then column), so gamma
    < 1 would weight the two moves' kernels differently; at 1 it is the JSD of joint actions,
    as in the paper ('the same regardless of gamma' there, where the joint action is one step)."""
    estimator: Literal["tangent", "exact"] = "tangent"
    """TrajeDi gradient estimator: 'tangent' (eq. 6, the paper's) or 'exact'
    (docs/design.md §6). With gradients 'exact': the term whose gradient is ascended,
    JSD~_gamma (the tangent bound, what eq. 6 estimates) or JSD_gamma itself."""
    gradients: Literal["sampled", "exact"] = "sampled"
    """'sampled': REINFORCE on batch_size sampled games per policy and pairing (the default).
    'exact': the expected gradient, by enumeration of every joint action: ascend
    sum_i [J(pi_i) + J_XP(BR, pi_i)] + J(BR) + alpha * JSD_gamma (eq. 7) with autograd of the
    exact expected returns and of the exact JSD (`exact_objective`); no sampling, so each run
    is deterministic given its initial logits (batch_size and baseline are unused)."""
    eval_every: int = 10
    """Iterations between exact SP/XP evaluations (the learning curves' resolution)."""
    guard: TrajediGuardConfig = field(default_factory=TrajediGuardConfig)
    """Reward guard of the trajedi_br members (agents/guard.py, the same rule as the R2D2
    learner's): member i's weight is alpha_eff = alpha / (1 + lambda_i), keeping its SP return
    above (1 - tolerance) x its own best EMA SP return; the guard observes the mean return of
    the member's own sampled SP games. Off by default."""

    def __post_init__(self) -> None:
        super().__post_init__()
        try:
            check_payoff(self.payoff)
        except ValueError as err:
            raise ConfigError(str(err).removeprefix("payoff: "), key="payoff") from None
        check(self.num_runs >= 2, "num_runs",
              f"must be >= 2 (XP pairs different runs), got {self.num_runs}")
        toy_common.check_population(self.population_size, self.alpha, self.gamma)
        check(self.eval_every >= 1, "eval_every", f"must be >= 1, got {self.eval_every}")
        check(self.gradients == "sampled" or self.guard.mode == "off", "guard.mode",
              f"{self.guard.mode!r} needs gradients 'sampled' (the guard observes sampled SP "
              "returns); use guard.mode: off with gradients 'exact'")


def sp_xp(p_row: torch.Tensor, q_col: torch.Tensor, M: torch.Tensor) -> tuple[float, float, float, float]:
    """Exact SP and XP of R agents: p_row [R, m], q_col [R, k], M [m, k].

    V[a, b] = J(a^1, b^2) = p_a M q_b. SP = mean_a V[a, a]; XP = mean over a != b of V[a, b]
    (every ordered pair, so both seat orders). Also the standard errors of the means over runs
    (SP: over agents; XP: over the per-agent averages of J_XP with every other agent).
    """
    V = p_row @ M @ q_col.T  # [R, R]
    R = V.shape[0]
    diag = torch.diagonal(V)
    off = ~torch.eye(R, dtype=torch.bool)
    per_agent = 0.5 * ((V * off).sum(1) + (V * off).sum(0)) / (R - 1)  # [R] mean J_XP(a, .)
    sem = lambda x: float(x.std(unbiased=True) / np.sqrt(len(x))) if len(x) > 1 else 0.0  # noqa: E731
    return float(diag.mean()), float(V[off].mean()), sem(diag), sem(per_agent)


def scheme_loss(logits: torch.Tensor, n: int, alpha: float, spec: TableSpec,
                cfg: MatrixGameConfig, gen: torch.Generator,
                guard: RewardGuard | None = None) -> tuple[torch.Tensor, GuardState | None]:
    """The eq.-7 surrogate loss of one scheme's R runs, from freshly sampled games.

    Args:
        logits: [R, P, I, A]; with n > 0 members 0..n-1 and the BR at index n (P = n + 1),
            with n = 0 one individual agent per run (P = 1, SP only).
        alpha: TrajeDi weight (0 = no diversity term).
        guard: the members' reward guard ([R, n]) or None (weight alpha).

    Returns:
        (loss, the guard's state after this update or None).
    """
    lp = policy_log_probs(logits, spec.legal)  # [R, P, I, A]
    step = step_log_probs(lp, spec)  # [R, P, K, T]
    log_p = trajectory_log_probs(step, spec)  # [R, P, K]
    idx = sample_trajectories(log_p, cfg.batch_size, gen)  # [R, P, B]
    rl, _ = reinforce_loss(log_p.gather(-1, idx), spec.reward[idx], baseline=cfg.baseline)
    loss = rl.sum()  # SP of every policy (members and BR)
    if n > 0:
        mem, br = lp[:, :n], lp[:, n:]  # [R, n, I, A], [R, 1, I, A]
        xp = torch.stack([compose_seats(mem, br.expand_as(mem), spec),  # member plays the row
                          compose_seats(br.expand_as(mem), mem, spec)], 1)  # BR plays the row
        log_xp = trajectory_log_probs(step_log_probs(xp, spec), spec)  # [R, 2, n, K]
        idx_xp = sample_trajectories(log_xp, cfg.batch_size, gen)  # [R, 2, n, B]
        rl_xp, _ = reinforce_loss(log_xp.gather(-1, idx_xp), spec.reward[idx_xp],
                                  baseline=cfg.baseline)
        # J_XP (eq. 1) is the mean of the two seat orders; a cross-play game's log-probability
        # is the row owner's plus the column owner's, so member and BR both get gradient.
        loss = loss + 0.5 * rl_xp.sum()
    gs = None
    if alpha > 0 and guard is None:
        td, _ = population_trajedi_loss(step[:, :n], idx[:, :n], spec.mask, cfg.gamma,
                                        cfg.estimator)
        loss = loss + alpha * td
    elif alpha > 0:
        gs = guard.update(spec.reward[idx[:, :n]].mean(-1).numpy())  # own SP games' mean return
        td, _ = population_trajedi_loss(step[:, :n], idx[:, :n], spec.mask, cfg.gamma,
                                        cfg.estimator, member_weight=torch.as_tensor(gs.weight))
        loss = loss + td
    return loss, gs


def exact_objective(logits: torch.Tensor, n: int, alpha: float, spec: TableSpec,
                    cfg: MatrixGameConfig) -> torch.Tensor:
    """Eq. 7's value, summed over the R runs of one scheme, by enumeration (differentiable).

    sum_r [ sum_i (J(pi_i) + J_XP(BR, pi_i)) + J(BR) + alpha * JSD_gamma(pi_1..pi_n) ], with
    J_XP of eq. 1 (both seat orders, 1/2 each) and JSD_gamma exact (`jsd_gamma_exact`), or its
    tangent bound JSD~ with ``cfg.estimator`` 'tangent' (what eq. 6 estimates). Its gradient is
    the expectation of `scheme_loss`'s sampled gradient, negated. With n = 0 (one individual
    agent per run, P = 1): sum_r J(pi_r).

    Args:
        logits: [R, P, I, A] as in `scheme_loss`.
    """
    lp = policy_log_probs(logits, spec.legal)  # [R, P, I, A]
    step = step_log_probs(lp, spec)  # [R, P, K, T]
    obj = expected_return(trajectory_log_probs(step, spec), spec.reward).sum()  # SP of all
    if n > 0:
        mem, br = lp[:, :n], lp[:, n:]  # [R, n, I, A], [R, 1, I, A]
        xp = torch.stack([compose_seats(mem, br.expand_as(mem), spec),
                          compose_seats(br.expand_as(mem), mem, spec)], 1)  # [R, 2, n, I, A]
        log_xp = trajectory_log_probs(step_log_probs(xp, spec), spec)  # [R, 2, n, K]
        obj = obj + 0.5 * expected_return(log_xp, spec.reward).sum()
    if alpha > 0:
        R, K, T = step.shape[0], spec.num_trajectories, spec.mask.shape[1]
        # JSD is a sum over trajectories of terms that use only the n members' rows there, so
        # the R populations stack along the trajectory axis: one call gives sum_r JSD_r.
        logp = step[:, :n].permute(1, 0, 2, 3).reshape(n, R * K, T)  # [n, R*K, T]
        jsd = jsd_gamma_exact if cfg.estimator == "exact" else jsd_gamma_tangent_exact
        obj = obj + alpha * jsd(logp, spec.mask.repeat(R, 1), cfg.gamma, spec.log_env.repeat(R))
    return obj


def _update_loss(logits: torch.Tensor, n: int, alpha: float, spec: TableSpec,
                 cfg: MatrixGameConfig, gen: torch.Generator, guard: RewardGuard | None
                 ) -> tuple[torch.Tensor, GuardState | None]:
    """One scheme's loss for this update: minus the exact objective, or the sampled one."""
    if cfg.gradients == "exact":
        return -exact_objective(logits, n, alpha, spec, cfg), None
    return scheme_loss(logits, n, alpha, spec, cfg, gen, guard)


def run(cfg: MatrixGameConfig, out: Path) -> dict[str, Any]:
    """Run the three schemes of ``cfg``; write results.json and the figure under ``out``."""
    torch.set_num_threads(1)  # tiny tensors: threads only add overhead
    clock = toy_common.Clock()
    game = matrix_game(cfg.payoff)
    spec = TableSpec.from_game(game)
    M = torch.as_tensor(check_payoff(cfg.payoff))  # [m, k]
    m, k = M.shape
    R, n = cfg.num_runs, cfg.population_size
    gen = torch.Generator().manual_seed(cfg.seed)
    # Policies per scheme: [R, n + 1, I, A] for the populations (index n is the BR, as
    # pbt.base.core.br_id), [R, 1, I, A] for the individual agents.
    sizes = {"trajedi_br": n + 1, "pool_br": n + 1, "individual": 1}
    logits = {s: torch.nn.Parameter(init_logits(game, (R, sizes[s]), "random",
                                                sigma=cfg.init_sigma, generator=gen))
              for s in SCHEMES}
    params = list(logits.values())
    opt = (torch.optim.Adam(params, lr=cfg.lr) if cfg.optimizer == "adam"
           else torch.optim.SGD(params, lr=cfg.lr))
    alpha = {"trajedi_br": cfg.alpha, "pool_br": 0.0, "individual": 0.0}
    # the trajedi_br members' reward guard, one entry per (run, member); None: weight alpha
    guard = (RewardGuard(cfg.guard, cfg.alpha, shape=(R, n))
             if cfg.guard.mode != "off" and cfg.alpha > 0 and n >= 2 else None)
    gs = None  # its latest state
    curves: dict[str, dict[str, list[float]]] = {
        s: {"sp": [], "xp": [], "sp_sem": [], "xp_sem": [], "member_sp": [], "member_jsd": []}
        for s in SCHEMES}
    iters: list[int] = []

    def output_agent(s: str, lp: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        e = lp[:, -1]  # [R, I, A]: the BR (last index) or the individual agent
        return torch.exp(e[:, 0, :m]), torch.exp(e[:, 1, :k])

    def evaluate(it: int) -> None:
        iters.append(it)
        parts = []
        with torch.no_grad():
            for s in SCHEMES:
                lp = policy_log_probs(logits[s], spec.legal)
                sp, xp, sp_se, xp_se = sp_xp(*output_agent(s, lp), M)
                c = curves[s]
                c["sp"].append(sp)
                c["xp"].append(xp)
                c["sp_sem"].append(sp_se)
                c["xp_sem"].append(xp_se)
                if sizes[s] > 1:
                    mem = torch.exp(lp[:, :n])  # [R, n, I, A]
                    pm, qm = mem[:, :, 0, :m], mem[:, :, 1, :k]
                    c["member_sp"].append(float(torch.einsum("rnm,mk,rnk->rn", pm, M, qm).mean()))
                    joint = (pm[..., :, None] * qm[..., None, :]).reshape(R, n, m * k)
                    c["member_jsd"].append(float(_jsd(joint).mean()) if n >= 2 else 0.0)
                parts.append(f"{s} SP={sp:.3f} XP={xp:.3f}")
                if s == "trajedi_br" and gs is not None:
                    parts[-1] += f" a_eff={float(np.mean(gs.weight)):.2f}"
        if it % cfg.log_every == 0 or it == cfg.iterations:
            print(f"[{clock():6.1f}s] it {it:5d}  " + " | ".join(parts), flush=True)

    for it in range(cfg.iterations + 1):
        if it % cfg.eval_every == 0 or it == cfg.iterations:
            evaluate(it)
        if it == cfg.iterations:
            break
        loss = 0
        for s in SCHEMES:
            part, state = _update_loss(logits[s], n if sizes[s] > 1 else 0, alpha[s], spec, cfg,
                                       gen, guard if s == "trajedi_br" else None)
            loss = loss + part
            gs = state if state is not None else gs
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    robust = robust_cells(M.numpy())
    results: dict[str, Any] = {"optimal": float(M.max()), "chance": float(M.mean()),
                               "robust_cells": sorted(robust)}
    with torch.no_grad():
        for s in SCHEMES:
            lp = policy_log_probs(logits[s], spec.legal)
            p, q = output_agent(s, lp)
            cells: dict[str, int] = {}
            for r_, c_ in zip(p.argmax(1).tolist(), q.argmax(1).tolist(), strict=True):
                key = f"r{r_ + 1}c{c_ + 1}"
                cells[key] = cells.get(key, 0) + 1
            c = curves[s]
            results[s] = {
                "sp": c["sp"][-1], "xp": c["xp"][-1], "sp_sem": c["sp_sem"][-1],
                "xp_sem": c["xp_sem"][-1], "sp_curve": c["sp"], "xp_curve": c["xp"],
                "final_joint_actions": dict(sorted(cells.items())),
                "robust_fraction": sum(v for k_, v in cells.items() if k_ in robust) / R,
                "final_row_probs": [[round(float(x), 4) for x in r_] for r_ in p],
                "final_col_probs": [[round(float(x), 4) for x in r_] for r_ in q],
            }
            if sizes[s] > 1:
                results[s]["member_sp_curve"] = c["member_sp"]
                results[s]["member_jsd_curve"] = c["member_jsd"]
                mem = torch.exp(lp[:, :n])
                results[s]["member_joint_actions"] = [
                    [f"r{int(mm[0, :m].argmax()) + 1}c{int(mm[1, :k].argmax()) + 1}" for mm in run_]
                    for run_ in mem]
            results[s].update(_guard_summary(gs if s == "trajedi_br" else None))
    results["iterations"] = iters
    results["config"] = toy_common.config_block(cfg)
    results["wall_s"] = clock()
    out.mkdir(parents=True, exist_ok=True)
    plot(results, M.numpy(), out / "matrix_game.png")
    path = toy_common.write_results(out, results)
    for s in SCHEMES:
        print(f"{s:11s} SP={results[s]['sp']:.3f}+-{results[s]['sp_sem']:.3f} "
              f"XP={results[s]['xp']:.3f}+-{results[s]['xp_sem']:.3f} "
              f"final joint actions {results[s]['final_joint_actions']}"
              + (f" member SP={results[s]['member_sp_curve'][-1]:.3f}"
                 if "member_sp_curve" in results[s] else ""))
    print(f"optimal={results['optimal']:.3f} chance={results['chance']:.3f}")
    print(f"[{clock():6.1f}s] wrote {path}", flush=True)
    return results


def robust_cells(M: np.ndarray) -> set[str]:
    """The SP-optimal cells that share their row or column with another optimal cell: an
    agent playing one is a common BR to two optimal conventions (r1c1 and r2c1 of the default
    matrix, whose c1 answers both r1 and r2; docs in configs/matrix_game.yaml)."""
    opt = np.isclose(M, M.max())  # [m, k]
    return {f"r{r + 1}c{c + 1}" for r, c in zip(*np.nonzero(opt), strict=True)
            if opt[r].sum() >= 2 or opt[:, c].sum() >= 2}


def _guard_summary(gs: GuardState | None) -> dict[str, float]:
    """The final guard state's means over runs and members ({} without a guard)."""
    if gs is None:
        return {}
    return {"alpha_eff_final": float(np.mean(gs.weight)), "guard_lambda_final": float(np.mean(gs.lam)),
            "guard_reference_final": float(np.mean(gs.reference))}


def _jsd(joint: torch.Tensor) -> torch.Tensor:
    """[R] exact JSD (nats) of R populations of joint-action distributions joint [R, n, K]."""
    mix = joint.mean(1, keepdim=True)  # [R, 1, K]
    kl = torch.where(joint > 0, joint * (torch.log(joint.clamp_min(1e-300))
                                         - torch.log(mix.clamp_min(1e-300))), 0.0)
    return kl.sum(-1).mean(-1)


def plot(results: dict[str, Any], M: np.ndarray, path: Path) -> None:
    plt = toy_common.matplotlib_pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(14, 3.8), gridspec_kw={"width_ratios": [0.8, 1, 1]})
    ax = axes[0]
    ax.imshow(M, cmap="Greens")
    for (r, c), v in np.ndenumerate(M):
        ax.text(c, r, f"{v:g}", ha="center", va="center", fontsize=9)
    ax.set_xticks(range(M.shape[1]), [f"c{c + 1}" for c in range(M.shape[1])])
    ax.set_yticks(range(M.shape[0]), [f"r{r + 1}" for r in range(M.shape[0])])
    ax.set_title("a) payoff (row: seat 0, col: seat 1)")
    x = np.array(results["iterations"])
    names = {"trajedi_br": "BR to TrajeDi population", "pool_br": "BR to plain population",
             "individual": "individual agents"}
    for ax, key in zip(axes[1:], ("sp", "xp"), strict=True):
        for s in SCHEMES:
            y = np.array(results[s][f"{key}_curve"])
            ax.plot(x, y, label=names[s])
        ax.axhline(results["optimal"], color="k", ls=":", lw=0.8, label="optimal")
        ax.axhline(results["chance"], color="gray", ls="--", lw=0.8, label="chance")
        ax.set_xlabel("iteration")
        ax.set_title(f"b) {key.upper()} (exact, {results['config']['num_runs']} runs"
                     + (", pairs of different runs)" if key == "xp" else ")"))
    axes[2].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: Sequence[str] | None = None) -> None:
    args = toy_common.parse_args("matrix_game", __doc__.splitlines()[0], argv)
    cfg = toy_common.load(MatrixGameConfig, args)
    run(cfg, Path(args.out))


if __name__ == "__main__":
    sys.exit(toy_common.main_guard(main))
