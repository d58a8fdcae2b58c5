"""Issue 20's ladder table and alpha curve, read from outputs already on disk (no training).

Two read-only analyses, each behind a thin CLI:

- `launch/ladder_table.py` (issue 20, item 4): one row per rung of the ladder from the tabular
  Figure 4 runs to the full system, each with SP, XP and the fraction of runs whose output agent
  ends in the robust class. The rungs' inputs are `launch/matrix_game.py` outputs
  (``results.json``: the exact-gradient and the sampled REINFORCE rungs) and `launch/evaluate.py`
  outputs (``OUT/eval/results.json`` of `launch/cpu_study.py`: the serial and the Ray rungs).
- `launch/alpha_curve.py` (issue 20, item 5): per alpha and per seed of a pool method, how far
  the members' greedy and softmax policies moved apart: the population JSD the run logged, the
  intra-pool XP / SP, the distinct greedy conventions and the total variation between the
  members' softmax policies, computed from the run's final checkpoint.

The robust class (matrix game, `robust_cells`): the SP-optimal cells that share a row or a
column with another SP-optimal cell, (r1,c1) and (r2,c1) on the Figure 4 matrix (and on it
times 5, the configs/zsc2 testbed). A full-system agent's cell is read from its greedy SP games
in evaluate.py's ``action_counts`` (`greedy_cell`): row = the S move (seat 0's first move),
column = the G move that follows it (seat 1's). Matrix play has no chance, so a greedy agent's
SP games are all one cell; an agent is in the robust class when that cell is robust. A tabular
run's cell is matrix_game.py's argmax row and argmax column of the output agent (the BR, or the
individual agent), the same reading.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np


class LadderError(Exception):
    """Bad input to the ladder or the alpha curve (a one-line message naming the argument)."""


# --------------------------------------------------------------------------
# Small statistics and the matrix game's cells.


def mean_se(xs: Iterable[float | None]) -> tuple[float | None, float | None]:
    """(mean, std(ddof=1) / sqrt(n)) over the values that are not None; SE None for n < 2,
    both None for n = 0. The unit is a seed (one training run)."""
    v = np.array([x for x in xs if x is not None], dtype=np.float64)
    if len(v) == 0:
        return None, None
    se = float(v.std(ddof=1) / math.sqrt(len(v))) if len(v) > 1 else None
    return float(v.mean()), se


def cell_name(row: int, col: int) -> str:
    """'r<row+1>c<col+1>' (the names matrix_game.py writes)."""
    return f"r{row + 1}c{col + 1}"


def robust_cells(payoff: Sequence[Sequence[float]]) -> set[str]:
    """The SP-optimal cells that share their row or their column with another SP-optimal cell
    (an agent on one is a common BR to two optimal conventions); the same rule as
    `launch.matrix_game.robust_cells`, which the tests compare."""
    M = np.asarray(payoff, dtype=np.float64)
    opt = np.isclose(M, M.max())  # [m, k]
    return {cell_name(r, c) for r, c in zip(*np.nonzero(opt), strict=True)
            if opt[r].sum() >= 2 or opt[:, c].sum() >= 2}


def greedy_cell(action_counts: Sequence[Sequence[int]], num_rows: int) -> str | None:
    """The matrix-game cell of an agent's greedy SP games, from evaluate.py's ``action_counts``
    [A, A] (counts of consecutive moves (a_t, a_{t+1}); moves S1..Sm are rows 0..m-1, G1..Gk
    columns m..m+k-1, `envs.matrix_env`): the (row, column) with the most counts, None when no
    game was recorded. Greedy matrix play is deterministic, so all counts are in one cell."""
    c = np.asarray(action_counts, dtype=np.int64)
    block = c[:num_rows, num_rows:]  # [m, A - m]: row move followed by a column move
    if block.size == 0 or block.sum() == 0:
        return None
    r, col = np.unravel_index(int(block.argmax()), block.shape)
    return cell_name(int(r), int(col))


# --------------------------------------------------------------------------
# The ladder.

RUNGS = ("exact", "sampled", "serial", "ray")
RUNG_NAMES = {"exact": "exact expected gradients (tabular)",
              "sampled": "sampled tabular REINFORCE",
              "serial": "full system, serial runtime",
              "ray": "full system, Ray runtime (2 workers)"}
# matrix_game.py's schemes under the names of cpu_study's methods
TABULAR_METHODS = {"trajedi_br": "trajedi", "pool_br": "pool_br", "individual": "independent"}


@dataclass
class RungRow:
    """One method at one rung."""

    rung: str
    method: str
    runs: int | None = None
    """Output agents (tabular: runs; full system: the BRs, or the independent agents)."""
    sp: float | None = None
    sp_se: float | None = None
    xp: float | None = None
    xp_se: float | None = None
    """Tabular: SE over per-agent XP means (matrix_game.py's xp_sem); full system: the
    delete-one-seed jackknife (evaluate.py's summary.xp.se)."""
    max_score: float | None = None
    robust: int | None = None
    """Output agents whose greedy cell is in the robust class."""
    cells: dict[str, int] = field(default_factory=dict)
    """Output agents per greedy cell."""
    setting: str = ""
    status: str = "ok"
    """'ok' or 'not run'."""

    @property
    def robust_fraction(self) -> float | None:
        return None if self.robust is None or not self.runs else self.robust / self.runs

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "robust_fraction": self.robust_fraction}


def _read_json(path: Path, what: str) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise LadderError(f"{what}: cannot read {path} ({type(err).__name__}: "
                          f"{' '.join(str(err).split())})") from None


def tabular_rows(rung: str, results: Mapping[str, Any], expect: str, where: str) -> list[RungRow]:
    """The rows of a tabular rung from a matrix_game.py ``results.json``; `expect` is the
    ``gradients`` value the rung must have ('exact' or 'sampled')."""
    cfg = results.get("config")
    if not isinstance(cfg, Mapping) or "gradients" not in cfg:
        raise LadderError(f"--{rung} {where}: results.json is not a launch/matrix_game.py output "
                          f"(no config.gradients)")
    if cfg["gradients"] != expect:
        raise LadderError(f"--{rung} {where}: gradients is {cfg['gradients']!r}, this rung needs "
                          f"{expect!r}")
    n = int(cfg["num_runs"])
    robust = set(results.get("robust_cells") or robust_cells(cfg["payoff"]))
    rows = []
    for scheme, method in TABULAR_METHODS.items():
        r = results.get(scheme)
        if not isinstance(r, Mapping):
            continue
        cells = {str(k): int(v) for k, v in r["final_joint_actions"].items()}
        alpha = cfg.get("alpha") if scheme == "trajedi_br" else 0.0
        setting = (f"alpha {alpha:g}, sigma {cfg.get('init_sigma'):g}, {cfg.get('estimator')}, "
                   f"{cfg.get('iterations')} updates")
        rows.append(RungRow(rung, method, n, float(r["sp"]), _opt(r.get("sp_sem")), float(r["xp"]),
                            _opt(r.get("xp_sem")), float(results["optimal"]),
                            sum(v for k, v in cells.items() if k in robust), cells, setting))
    return rows


def full_system_rows(rung: str, results: Mapping[str, Any], where: str) -> list[RungRow]:
    """The rows of a full-system rung from an evaluate.py ``results.json``: one per method (its
    Table 1 agents: the BR of each pool run, the members of each independent run)."""
    methods = results.get("methods")
    if not isinstance(methods, Mapping) or not methods:
        raise LadderError(f"--{rung} {where}: results.json is not a launch/evaluate.py output "
                          f"(no methods)")
    rows = []
    for name, m in methods.items():
        s = m["summary"]
        sp, xp = s.get("sp") or {}, s.get("xp") or {}
        cells: dict[str, int] = {}
        robust: int | None = None
        setting = f"game {m.get('game')}" + _run_settings(m.get("agents") or [])
        if m.get("game") == "matrix":
            payoff = m["env"]["payoff"]
            good = robust_cells(payoff)
            robust = 0
            for a in m["agents"]:
                cell = greedy_cell(a["action_counts"], len(payoff)) or "none"
                cells[cell] = cells.get(cell, 0) + 1
                robust += cell in good
        rows.append(RungRow(rung, str(name), len(m["agents"]), _opt(sp.get("mean")),
                            _opt(sp.get("se")), _opt(xp.get("mean")), _opt(xp.get("se")),
                            _opt(m.get("max_score")), robust, dict(sorted(cells.items())), setting))
    return rows


def _run_settings(agents: Sequence[Mapping[str, Any]]) -> str:
    """', alpha A, runtime R, seeds S...' read from the agents' checkpoint manifests, where
    they can be read (paths in results.json are as evaluate.py was given them); '' if none."""
    from pbt.checkpoint import CheckpointError, read_manifest

    alphas, runtimes, seeds = set(), set(), []
    for a in agents:
        try:
            cfg = read_manifest(Path(a["checkpoint"]))["config"]
            alphas.add(float(cfg["learner"]["trajedi"]["alpha"]))
            runtimes.add(str(cfg["runtime"]))
            seeds.append(int(cfg["seed"]))
        except (CheckpointError, OSError, KeyError, TypeError, ValueError):
            return ""  # best effort: the setting is a label only
    if not seeds:
        return ""
    return (f", alpha {'/'.join(f'{x:g}' for x in sorted(alphas))}, runtime "
            f"{'/'.join(sorted(runtimes))}, seeds {' '.join(map(str, sorted(set(seeds))))}")


def _opt(x: Any) -> float | None:
    return None if x is None else float(x)


def evaluate_results_path(rung: str, path: Path) -> Path:
    """An evaluate.py results.json from a cpu_study out dir (OUT/eval/results.json), an
    evaluate.py out dir, or the file itself."""
    for p in (path / "eval" / "results.json", path / "results.json", path):
        if p.is_file():
            return p
    raise LadderError(f"--{rung} {path}: no eval/results.json or results.json there (a "
                      f"launch/cpu_study.py or launch/evaluate.py output dir)")


def tabular_results_path(rung: str, path: Path) -> Path:
    """A matrix_game.py results.json from its out dir (e.g. results/matrix_game_sweep/a1_s1) or
    the file itself."""
    for p in (path / "results.json", path):
        if p.is_file():
            return p
    hint = " (a sweep dir: name one of its a<alpha>_s<sigma> dirs)" if (path / "sweep.json").is_file() else ""
    raise LadderError(f"--{rung} {path}: no results.json there (a launch/matrix_game.py output "
                      f"dir){hint}")


def ladder(paths: Mapping[str, Path | None]) -> list[RungRow]:
    """Every rung's rows, in `RUNGS` order; a rung without a path is one 'not run' row.

    Raises LadderError (one line, naming the rung) when a given path holds no usable output."""
    unknown = sorted(set(paths) - set(RUNGS))
    if unknown:
        raise LadderError(f"ladder: unknown rungs {unknown}; expected {list(RUNGS)}")
    for rung in RUNGS:  # every input is checked before any is read
        p = paths.get(rung)
        if p is not None and not Path(p).exists():
            raise LadderError(f"--{rung} {p}: no such file or directory")
    rows: list[RungRow] = []
    for rung in RUNGS:
        p = paths.get(rung)
        if p is None:
            rows.append(RungRow(rung, "-", status="not run"))
        elif rung in ("exact", "sampled"):
            f = tabular_results_path(rung, Path(p))
            rows += tabular_rows(rung, _read_json(f, f"--{rung}"), rung, str(p))
        else:
            f = evaluate_results_path(rung, Path(p))
            rows += full_system_rows(rung, _read_json(f, f"--{rung}"), str(p))
    return rows


def format_ladder(rows: Sequence[RungRow]) -> str:
    """The ladder as a markdown table."""
    def pm(m: float | None, se: float | None) -> str:
        if m is None:
            return "-"
        return f"{m:.3f}" + ("" if se is None else f" +- {se:.3f}")

    out = ["| rung | method | runs | SP | XP | XP / SP | robust class | greedy cells | setting |",
           "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if r.status != "ok":
            out.append(f"| {RUNG_NAMES[r.rung]} | not run | | | | | | | |")
            continue
        ratio = "-" if r.sp is None or r.xp is None or r.sp == 0 else f"{r.xp / r.sp:.2f}"
        rob = "n/a" if r.robust is None else f"{r.robust} / {r.runs} ({100 * r.robust / max(r.runs or 1, 1):.0f} %)"
        cells = ", ".join(f"{k} x{v}" for k, v in r.cells.items()) or "-"
        out.append(f"| {RUNG_NAMES[r.rung]} | {r.method} | {r.runs} | {pm(r.sp, r.sp_se)} "
                   f"| {pm(r.xp, r.xp_se)} | {ratio} | {rob} | {cells} | {r.setting} |")
    return "\n".join(out)


# --------------------------------------------------------------------------
# The alpha curve: per seed of a pool run.

_RUN = re.compile(r"^(?P<label>.+)_s(?P<seed>\d+)$")


def pool_runs(folder: Path, label: str | None) -> list[tuple[int, Path]]:
    """The seed runs ``<label>_s<seed>`` in `folder` that hold a checkpoint, by seed. With
    `label` None the folder must hold runs of one label only."""
    from pbt.checkpoint import latest_checkpoint

    found: dict[str, list[tuple[int, Path]]] = {}
    for d in sorted(folder.iterdir()) if folder.is_dir() else []:
        m = _RUN.match(d.name)
        if m and d.is_dir() and latest_checkpoint(d) is not None:
            found.setdefault(m["label"], []).append((int(m["seed"]), d))
    if label is not None:
        if label not in found:
            raise LadderError(f"--runs {folder}: no runs {label}_s<seed> with a checkpoint there "
                              f"(found: {sorted(found) or 'none'})")
        return sorted(found[label])
    if len(found) != 1:
        raise LadderError(f"--runs {folder}: expected the runs of one method, found "
                          f"{sorted(found) or 'none'}; name one as ALPHA=DIR:LABEL")
    return sorted(next(iter(found.values())))


def final_scalar(run: Path, tag: str) -> float | None:
    """The last value of TensorBoard scalar `tag` in the run's tb/ dir, None if never logged."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from pbt.base import layout

    tb = layout.RunLayout(run).tb
    if not tb.is_dir():
        return None
    acc = EventAccumulator(str(tb), size_guidance={"scalars": 0})
    acc.Reload()
    if tag not in acc.Tags().get("scalars", []):
        return None
    events = acc.Scalars(tag)
    return float(events[-1].value) if events else None


def total_variation(p: np.ndarray, q: np.ndarray) -> float:
    """0.5 * sum |p - q| of two distributions [K]."""
    return float(0.5 * np.abs(np.asarray(p, np.float64) - np.asarray(q, np.float64)).sum())


def jsd(dists: np.ndarray) -> float:
    """Exact JSD (nats) of n distributions [n, K]: H(mean) - mean H."""
    d = np.asarray(dists, dtype=np.float64)

    def h(x: np.ndarray) -> np.ndarray:
        return -np.where(x > 0, x * np.log(np.where(x > 0, x, 1.0)), 0.0).sum(-1)

    return float(h(d.mean(0)) - h(d).mean())


def mean_pairwise(values: np.ndarray, f: Callable[[np.ndarray, np.ndarray], float]) -> float | None:
    """Mean of f(values[i], values[j]) over the unordered pairs i < j (None for one member)."""
    n = len(values)
    out = [f(values[i], values[j]) for i in range(n) for j in range(i + 1, n)]
    return float(np.mean(out)) if out else None


@dataclass
class SeedPoint:
    """One pool run's members at the end of training (the alpha curve's unit)."""

    alpha: float
    seed: int
    run: str
    jsd_logged: float | None
    """TensorBoard ``trajedi/jsd_mean``, last value (the learners' own estimate of the
    population JSD; logged when TrajeDi is on or ``learner.trajedi.monitor`` is true)."""
    member_sp: float
    """Mean greedy SP of the members."""
    intra_xp: float | None
    """Mean greedy XP over ordered pairs of different members (both seat orders)."""
    intra_xp_over_sp: float | None
    distinct_greedy: int
    """Distinct greedy conventions among the members: distinct move sequences of their greedy
    SP games on the same decks (the matrix game: distinct joint actions)."""
    greedy_differ: float | None
    """Mean over member pairs of the fraction of their greedy SP games (same decks) whose move
    sequences differ (the matrix game: 0 or 1 per pair)."""
    cells: list[str]
    """Matrix game: each member's greedy cell; other games: empty."""
    tv_first: float | None
    """Mean over member pairs of the total variation between their softmax(Q / temperature)
    distributions at the game's first move (seat 0, the fresh LSTM state)."""
    tv_joint: float | None
    """Matrix game: the same for the joint action, row x column (seat 1's move, taken blind,
    does not depend on the row); None elsewhere."""
    jsd_softmax: float | None
    """Matrix game: exact JSD of the members' softmax joint-action distributions (what the
    TrajeDi term measures, exactly, at gamma-independent one-step trajectories); None elsewhere."""


def softmax_first_moves(net: Any, env_cfg: Any, temperature: float, moves: int = 2
                        ) -> list[np.ndarray]:
    """The acting seat's softmax(Q / temperature) [A] over legal moves at each of the first
    `moves` moves of one greedy SP game of `net` (both seats' LSTMs step on every move, as in
    `pbt.evaluation.Evaluator`; a game that ends earlier gives fewer)."""
    import torch

    from agents.r2d2 import policy_log_probs
    from envs.factory import make_vec_env

    env = make_vec_env(env_cfg, 1, seed=0)
    try:
        out = env.reset()
        states = [net.initial_state(1), net.initial_state(1)]
        probs = []
        for _ in range(moves):
            acting = int(out.acting[0])
            actions = np.zeros((1, 2), np.int64)
            for s in (0, 1):
                obs = torch.as_tensor(out.obs[:, s])          # [1, D]
                legal = torch.as_tensor(out.legal[:, s])      # [1, A] bool
                q, states[s] = net.step(obs, legal, states[s])
                actions[0, s] = int(torch.argmax(q[0].masked_fill(~legal[0], -math.inf)))
                if s == acting:
                    probs.append(torch.exp(policy_log_probs(q, legal, temperature))[0].double().numpy())
            out = env.step(actions)
            if bool(out.done[0]):
                break
        return probs
    finally:
        env.close()


def pool_point(run: Path, alpha: float, seed: int, games: int, eval_seed: int = 0) -> SeedPoint:
    """A `SeedPoint` from a pool run's final checkpoint: greedy games between its members
    (`pbt.evaluation.play_pairs`), their softmax policies, and the logged JSD."""
    import torch

    from envs.factory import make_vec_env
    from pbt.checkpoint import open_checkpoint
    from pbt.evaluation import play_pairs
    from pbt.report import EvaluateError, agent_nets, load_run

    try:
        ckpt, env_cfg, members = load_run(run, "members")
    except EvaluateError as err:
        raise LadderError(f"--runs {run}: {err}") from None
    config = open_checkpoint(ckpt).config
    temperature = float(config["learner"]["temperature"])
    game = config.get("game")
    weights = {i: a.weights for i, a in enumerate(members)}
    net_cfgs = {i: a.net_cfg for i, a in enumerate(members)}
    n = len(members)
    pairs = [(i, j) for i in range(n) for j in range(n)]
    torch.set_num_threads(1)
    res = play_pairs(env_cfg, members[0].net_cfg, weights, pairs, games, eval_seed,
                     net_cfgs=net_cfgs)
    V = np.array([[float(np.mean(res[(i, j)].scores)) for j in range(n)] for i in range(n)])  # [n, n]
    sp = float(np.diag(V).mean())
    off = ~np.eye(n, dtype=bool)
    xp = float(V[off].mean()) if n > 1 else None
    sigs = [res[(i, i)].moves.tobytes() + bytes(res[(i, i)].moves.shape) for i in range(n)]
    seqs = [_padded(res[(i, i)].moves) for i in range(n)]  # each [G, T_max]
    width = max(x.shape[1] for x in seqs)
    seqs = [np.pad(x, ((0, 0), (0, width - x.shape[1])), constant_values=-1) for x in seqs]
    probe = make_vec_env(env_cfg, 1, seed=0)
    m_rows = int(getattr(probe, "num_rows", 0))
    probe.close()
    firsts, joints, cells = [], [], []
    for i, net in enumerate(agent_nets(env_cfg, members)):
        ps = softmax_first_moves(net, env_cfg, temperature, moves=2)
        firsts.append(ps[0])
        if game == "matrix":
            row, col = ps[0][:m_rows], ps[1][m_rows:-1]            # [m], [k] (the no-op dropped)
            joints.append(np.outer(row, col).ravel())              # [m * k]
            mv = res[(i, i)].moves                                 # [G, 2]
            cells.append(cell_name(int(mv[0, 0]), int(mv[0, 1]) - m_rows))
    J = np.array(joints) if joints else None
    return SeedPoint(
        alpha=alpha, seed=seed, run=str(run), jsd_logged=final_scalar(run, "trajedi/jsd_mean"),
        member_sp=sp, intra_xp=xp, intra_xp_over_sp=(xp / sp if xp is not None and sp > 0 else None),
        distinct_greedy=len(set(sigs)),
        greedy_differ=mean_pairwise(np.array(seqs), lambda a, b: float((a != b).any(1).mean())),
        cells=cells,
        tv_first=mean_pairwise(np.array(firsts), total_variation),
        tv_joint=None if J is None else mean_pairwise(J, total_variation),
        jsd_softmax=None if J is None else jsd(J))


def _padded(moves: np.ndarray) -> np.ndarray:
    """[G, T] moves as int64 (-1 after a game's end)."""
    return np.asarray(moves, dtype=np.int64)


CURVE_FIELDS = ("jsd_logged", "jsd_softmax", "tv_first", "tv_joint", "distinct_greedy",
                "greedy_differ", "member_sp", "intra_xp", "intra_xp_over_sp")


def curve(points: Sequence[SeedPoint]) -> list[dict[str, Any]]:
    """Per alpha (ascending): seeds, and mean / SE over seeds of every `CURVE_FIELDS` entry."""
    out = []
    for a in sorted({p.alpha for p in points}):
        pts = sorted((p for p in points if p.alpha == a), key=lambda p: p.seed)
        row: dict[str, Any] = {"alpha": a, "seeds": [p.seed for p in pts]}
        for f in CURVE_FIELDS:
            m, se = mean_se(getattr(p, f) for p in pts)
            row[f] = {"mean": m, "se": se}
        row["cells"] = {str(p.seed): p.cells for p in pts}
        out.append(row)
    return out


def format_curve(rows: Sequence[Mapping[str, Any]]) -> str:
    """The alpha curve as a markdown table (mean +- SE over seeds)."""
    def pm(e: Mapping[str, Any], nd: int = 3) -> str:
        if e["mean"] is None:
            return "-"
        return f"{e['mean']:.{nd}f}" + ("" if e["se"] is None else f" +- {e['se']:.{nd}f}")

    out = ["| alpha | seeds | JSD logged (end) | JSD softmax (joint) | TV first move | TV joint "
           "| distinct greedy | greedy games differ | member SP | intra XP | intra XP / SP "
           "| greedy cells per seed |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        cells = "; ".join(f"s{s}: {' '.join(c)}" for s, c in r["cells"].items() if c) or "-"
        out.append(f"| {r['alpha']:g} | {' '.join(map(str, r['seeds']))} | {pm(r['jsd_logged'])} "
                   f"| {pm(r['jsd_softmax'])} | {pm(r['tv_first'])} | {pm(r['tv_joint'])} "
                   f"| {pm(r['distinct_greedy'], 2)} | {pm(r['greedy_differ'], 2)} "
                   f"| {pm(r['member_sp'], 2)} "
                   f"| {pm(r['intra_xp'], 2)} | {pm(r['intra_xp_over_sp'], 2)} | {cells} |")
    return "\n".join(out)


def curve_png(rows: Sequence[Mapping[str, Any]], path: Path) -> None:
    """Two panels against alpha (symmetric log x axis, so alpha 0 is drawn): the JSDs and the
    softmax TV; the intra-pool XP / SP and the distinct greedy conventions per member."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10, 4), dpi=100)
    FigureCanvasAgg(fig)
    x = np.array([r["alpha"] for r in rows], dtype=np.float64)
    pos = x[x > 0]
    lin = float(pos.min()) if len(pos) else 1.0

    def series(ax: Any, key: str, label: str, scale: float = 1.0) -> None:
        m = np.array([np.nan if r[key]["mean"] is None else r[key]["mean"] * scale for r in rows])
        se = np.array([0.0 if r[key]["se"] is None else r[key]["se"] * scale for r in rows])
        if np.isfinite(m).any():
            ax.errorbar(x, m, yerr=se, marker="o", capsize=3, label=label)

    ax = fig.add_subplot(1, 2, 1)
    series(ax, "jsd_logged", "JSD logged (trajedi/jsd_mean)")
    series(ax, "jsd_softmax", "JSD of softmax joint actions")
    series(ax, "tv_joint", "TV of softmax joint actions")
    series(ax, "tv_first", "TV of softmax first move")
    ax.axhline(math.log(2), color="gray", ls=":", lw=0.8, label="log 2")
    ax.set_title("softmax policies apart", fontsize=9)
    ax2 = fig.add_subplot(1, 2, 2)
    series(ax2, "intra_xp_over_sp", "intra-pool XP / SP (greedy)")
    n_mem = max((len(c) for r in rows for c in r["cells"].values()), default=0)
    series(ax2, "distinct_greedy", "distinct greedy conventions / members",
           1.0 / n_mem if n_mem else 1.0)
    ax2.set_ylim(-0.05, 1.1)
    ax2.set_title("greedy policies apart", fontsize=9)
    for a in (ax, ax2):
        a.set_xscale("symlog", linthresh=lin)
        a.set_xticks(x, [f"{v:g}" for v in x])
        a.minorticks_off()
        a.set_xlabel("alpha")
        a.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png")
