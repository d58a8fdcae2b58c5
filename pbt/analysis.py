"""Tables and figures over evaluation games (Table 1, Figure 5): numpy and matplotlib only.

Used by `pbt.report` (``launch/evaluate.py``) and by the training runners for
TensorBoard images at each periodic evaluation. Inputs are games of pairings
(`PairGames`: the `PairResult` records of `pbt.evaluation.play_pairs`, which
imports this module, not the other way round), keyed by the ordered pair of
policy ids ``(seat 0, seat 1)``. Figures are drawn with matplotlib's Agg canvas (no pyplot, no
display) and returned as PNG bytes.

Conventions:

- ``xp_matrix(results, agents)[i, j]`` is the mean score of agent i in seat 0
  with agent j in seat 1; the diagonal is SP; pairs not played are NaN.
- SP / XP statistics (`ScoreStats`): the unit is an agent (SP) or an ordered
  pair of different agents (XP); see `ScoreStats` for the standard errors.
- ``conditional_action_matrix(moves)[a, b]`` is P(a_{t+1} = b | a_t = a) over
  consecutive moves of the same game (a_{t+1} is the partner's reply to a_t).
"""

from __future__ import annotations

import io
import math
import re
from dataclasses import asdict, dataclass
from typing import Any, Mapping, Protocol, Sequence

import numpy as np

Pair = tuple[int, int]


class PairGames(Protocol):
    """What the tables and figures read of one pairing's games (`pbt.evaluation.PairResult`)."""

    @property
    def scores(self) -> np.ndarray:
        """[G] int final score of each game."""

    @property
    def bombed(self) -> np.ndarray | None:
        """[G] bool: the game was lost by losing the last life token (None: not recorded)."""

    @property
    def moves(self) -> np.ndarray:
        """[G, T_max] int acting seat's move per step, -1 after the game's end."""

    @property
    def max_score(self) -> int:
        """The variant's perfect score."""


# --------------------------------------------------------------------------
# Scores.


def xp_matrix(results: Mapping[Pair, PairGames], agents: Sequence[int]) -> np.ndarray:
    """[K, K] float: entry (i, j) = mean score of agents[i] in seat 0 with agents[j] in seat 1.

    Seat 0 makes the first move of every game (HLE ``random_start_player`` is off).

    The diagonal is each agent's SP score. Entry (i, j) and (j, i) are the
    two seat orders of the same two agents. Pairs missing from `results` are NaN.
    """
    k = len(agents)
    out = np.full((k, k), np.nan)
    for i, a in enumerate(agents):
        for j, b in enumerate(agents):
            r = results.get((a, b))
            if r is not None:
                out[i, j] = float(np.mean(r.scores))
    return out


@dataclass
class ScoreStats:
    """Score statistics of a set of evaluation units: agents for SP, unordered pairs of
    different agents for XP (a pair's unit pools its games in both seat orders).

    ``mean``: mean over units of each unit's mean score (every unit plays the
    same number of games, so this is also the mean over all games).

    ``se``: one standard error over units, ``std(unit means, ddof=1) /
    sqrt(n_units)`` (NaN for a single unit). This is our reading of Table 1's
    "one standard error" on "5 individual agents or 4 BRs": the spread between
    independently trained agents, which measures how reproducible a method is.
    The paper's XP intervals rule out the per-game reading: a mean score mu in
    [0, 25] has a per-game variance of at most mu (25 - mu) (Bhatia-Davis), so
    XP 23.65 over 20 pairs of >= 1000 games (Figure 5 uses 1000) has a per-game
    SE of at most sqrt(23.65 * 1.35 / 20000) = 0.040, below the reported 0.06
    (pool BR: at most 0.051 over 12 pairs, reported 0.07). For XP a unit is an
    unordered pair {a, b}, not each seat order: (a, b) and (b, a) are the same two
    agents, and counting them as two units would, with two agents, make the SE
    measure nothing but seat-order asymmetry. The K(K-1)/2 pairs still share
    agents (each agent is in K-1 of them), so treating them as independent
    understates the between-agent uncertainty. For XP, ``se`` is therefore the
    delete-one-cluster jackknife of the mean (`cluster_jackknife`): a cluster is a
    training run (one seed), and deleting it drops every pair that involves one of
    its agents. That over-pair SE is kept as ``se_pairs``, for comparison (for SP,
    whose units are agents of their own, ``se_pairs`` is NaN). With two clusters
    the jackknife is NaN (deleting one leaves no pair), as is ``se_pairs`` with
    one pair. The paper does not say which units its XP SE uses; with seat orders
    as units the pair SE would be smaller by about sqrt(2).

    ``se_games``: standard error over all games pooled, ``std(all scores,
    ddof=1) / sqrt(n_games)``: the uncertainty from the finite number of
    games only, for the agents at hand.

    ``bomb_rate``: fraction of games lost by losing the last life token (NaN
    when the end reasons were not recorded); ``perfect_rate``: fraction of
    games with the maximum score. Both are pooled over all games.
    """

    mean: float
    se: float
    se_games: float
    bomb_rate: float
    perfect_rate: float
    n_units: int
    n_games: int
    se_pairs: float = float("nan")

    def to_dict(self) -> dict[str, Any]:
        return {k: _json_float(v) for k, v in asdict(self).items()}


@dataclass(frozen=True)
class Jackknife:
    """A delete-one-cluster jackknife of a mean over units (`cluster_jackknife`)."""

    estimate: float
    """The mean over every unit."""
    se: float
    """sqrt((C - 1)/C * sum_c (theta_-c - mean_c theta_-c)^2) over the C clusters; NaN when
    C < 2 or deleting some cluster leaves no unit."""
    leave_out: dict[Any, float]
    """theta_-c: the mean over the units that involve no agent of cluster c, per cluster."""


def cluster_jackknife(values: Sequence[float] | np.ndarray, unit_clusters: Sequence[Sequence[Any]]
                      ) -> Jackknife:
    """Delete-one-cluster jackknife of the mean of `values` [U].

    `unit_clusters[u]`: the clusters unit u depends on (for an XP pair, the runs of its two
    agents). Deleting cluster c removes every unit that depends on c, so units that share an
    agent are never treated as independent; with one agent per cluster and K agents, it is the
    jackknife over agents of the mean over pairs.
    """
    v = np.asarray(values, dtype=np.float64)
    if v.ndim != 1 or len(unit_clusters) != len(v):
        raise ValueError(f"cluster_jackknife: values must be [U] with one cluster list per unit, "
                         f"got {v.shape} and {len(unit_clusters)}")
    members = [set(c) for c in unit_clusters]
    clusters = sorted({c for m in members for c in m}, key=str)
    leave_out: dict[Any, float] = {}
    for c in clusters:
        keep = np.array([c not in m for m in members], dtype=bool)
        leave_out[c] = float(v[keep].mean()) if keep.any() else float("nan")
    theta = np.array(list(leave_out.values()))
    C = len(clusters)
    se = (float(math.sqrt((C - 1) / C * ((theta - theta.mean()) ** 2).sum()))
          if C >= 2 and np.isfinite(theta).all() else float("nan"))
    return Jackknife(float(v.mean()) if len(v) else float("nan"), se, leave_out)


def jackknife_difference(a: Jackknife, b: Jackknife) -> tuple[float, float]:
    """(a - b, its jackknife SE), deleting each cluster (seed) from both methods at once.

    The clusters must be the same labels in both (seed s of method a is paired with seed s of
    method b): the pairing keeps whatever the two share per seed (the evaluation decks, for
    one) in the SE; for independent methods it estimates sqrt(se_a^2 + se_b^2).
    """
    if set(a.leave_out) != set(b.leave_out):
        raise ValueError(f"jackknife_difference: the methods' clusters differ: "
                         f"{sorted(a.leave_out, key=str)} vs {sorted(b.leave_out, key=str)}")
    keys = sorted(a.leave_out, key=str)
    d = np.array([a.leave_out[k] - b.leave_out[k] for k in keys])
    C = len(keys)
    se = (float(math.sqrt((C - 1) / C * ((d - d.mean()) ** 2).sum()))
          if C >= 2 and np.isfinite(d).all() else float("nan"))
    return a.estimate - b.estimate, se


def xp_jackknife(matrix: np.ndarray, clusters: Sequence[Any]) -> Jackknife:
    """The XP jackknife from an `xp_matrix` [K, K] (equal games per seat order): units are the
    unordered pairs {i, j} of different agents with mean (m[i, j] + m[j, i]) / 2, and agent i
    belongs to cluster `clusters[i]` (its run or seed)."""
    m = np.asarray(matrix, dtype=np.float64)
    K = m.shape[0]
    if m.shape != (K, K) or len(clusters) != K:
        raise ValueError(f"xp_jackknife: matrix must be [K, K] with K = len(clusters) = "
                         f"{len(clusters)}, got {m.shape}")
    pairs = [(i, j) for i in range(K) for j in range(i + 1, K)]
    return cluster_jackknife([(m[i, j] + m[j, i]) / 2 for i, j in pairs],
                             [(clusters[i], clusters[j]) for i, j in pairs])


def score_stats(results: Mapping[Pair, PairGames], units: Sequence[Sequence[Pair]],
                unit_clusters: Sequence[Sequence[Any]] | None = None) -> ScoreStats | None:
    """`ScoreStats` over `units`, each a list of pairings whose games pool into one unit
    (an agent's SP pairing, or both seat orders of two agents); None when there are none.

    `unit_clusters` (XP): the clusters each unit depends on; then ``se`` is the jackknife
    over clusters (`cluster_jackknife`) and ``se_pairs`` the SE over units."""
    if not units:
        return None
    pairs = [p for unit in units for p in unit]
    missing = [p for p in pairs if p not in results]
    if missing:
        raise KeyError(f"score_stats: pairs {missing[:4]} have no results")
    scores = [np.concatenate([np.asarray(results[p].scores, dtype=np.float64) for p in unit])
              for unit in units]                                                # each [G * |unit|]
    means = np.array([s.mean() for s in scores])                                # [U]
    pooled = np.concatenate(scores)                                             # [sum of games]
    n = len(units)
    se = float(means.std(ddof=1) / math.sqrt(n)) if n > 1 else float("nan")
    se_pairs = float("nan")
    if unit_clusters is not None:
        se_pairs, se = se, cluster_jackknife(means, unit_clusters).se
    se_games = float(pooled.std(ddof=1) / math.sqrt(len(pooled))) if len(pooled) > 1 else float("nan")
    bombed = [b for p in pairs if (b := results[p].bombed) is not None]
    bomb = float(np.concatenate(bombed).mean()) if len(bombed) == len(pairs) else float("nan")
    perfect = float(np.concatenate([np.asarray(results[p].scores) == results[p].max_score
                                    for p in pairs]).mean())
    return ScoreStats(float(pooled.mean()), se, se_games, bomb, perfect, n, int(len(pooled)),
                      se_pairs)


def sp_pairs(agents: Sequence[int]) -> list[Pair]:
    """SP pairings (a, a) of every agent."""
    return [(a, a) for a in agents]


def xp_pairs(agents: Sequence[int]) -> list[Pair]:
    """All ordered pairs of different agents: both seat orders of every two agents."""
    return [(a, b) for a in agents for b in agents if a != b]


def xp_units(agents: Sequence[int]) -> list[list[Pair]]:
    """One XP unit per unordered pair of different agents: [(a, b), (b, a)]."""
    return [[(a, b), (b, a)] for i, a in enumerate(agents) for b in agents[i + 1:]]


def method_summary(results: Mapping[Pair, PairGames], agents: Sequence[int],
                   clusters: Sequence[Any] | None = None) -> dict[str, ScoreStats | None]:
    """{"sp": stats over agents' SP games, "xp": stats over unordered pairs of different
    agents, both seat orders each}.

    `clusters[i]`: the training run (seed) of ``agents[i]``; default: every agent its own.
    XP's ``se`` is the jackknife over these clusters, ``se_pairs`` the SE over pairs.
    XP is None with a single agent (zero-shot coordination needs two
    independently trained agents of the method).
    """
    agents = list(agents)
    cl = list(agents) if clusters is None else list(clusters)
    if len(cl) != len(agents):
        raise ValueError(f"method_summary: {len(cl)} clusters for {len(agents)} agents")
    of = dict(zip(agents, cl, strict=True))
    units = xp_units(agents)
    return {"sp": score_stats(results, [[p] for p in sp_pairs(agents)]),
            "xp": score_stats(results, units, [(of[u[0][0]], of[u[0][1]]) for u in units])}


_STAT_FIELDS = ("mean", "se", "se_pairs", "se_games", "bomb_rate", "perfect_rate", "n_units",
                "n_games")


def table_rows(summaries: Mapping[str, Mapping[str, ScoreStats | None]]) -> list[dict[str, Any]]:
    """One flat row per method (CSV columns): method, sp_mean, sp_se, sp_se_games,
    sp_bomb_rate, sp_perfect_rate, sp_n_units (agents), sp_n_games, and the same with
    ``xp_`` (units: unordered pairs). Missing values (XP of a single agent) are None."""
    rows = []
    for method, summary in summaries.items():
        row: dict[str, Any] = {"method": method}
        for kind in ("sp", "xp"):
            stats = summary.get(kind)
            for f in _STAT_FIELDS:
                row[f"{kind}_{f}"] = None if stats is None else _json_float(getattr(stats, f))
        rows.append(row)
    return rows


def format_table(rows: Sequence[Mapping[str, Any]], pm: str = "\u00b1") -> str:
    """Table 1 as text: rows = methods; SP and XP as mean `pm` SE (over agents / ordered
    pairs), each followed by its bomb-out and perfect-game rates."""

    def score(row: Mapping[str, Any], kind: str) -> str:
        m, se = row[f"{kind}_mean"], row[f"{kind}_se"]
        if m is None:
            return "n/a"
        return f"{m:.2f} {pm} {se:.2f}" if se is not None else f"{m:.2f}"

    def rate(x: Any) -> str:
        return "n/a" if x is None else f"{100 * x:.1f}%"

    head = ["METHOD", "AGENTS", "SP", "SP BOMB", "SP PERFECT", "XP", "XP BOMB", "XP PERFECT"]
    body = [[str(r["method"]), str(r["sp_n_units"] or 0), score(r, "sp"), rate(r["sp_bomb_rate"]),
             rate(r["sp_perfect_rate"]), score(r, "xp"), rate(r["xp_bomb_rate"]),
             rate(r["xp_perfect_rate"])] for r in rows]
    widths = [max(len(x) for x in col) for col in zip(head, *body, strict=True)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(line, widths, strict=True)).rstrip() for line in [head] + body]
    return "\n".join(lines)


def _json_float(x: Any) -> Any:
    if isinstance(x, (float, np.floating)):
        return None if not math.isfinite(float(x)) else float(x)
    if isinstance(x, np.integer):
        return int(x)
    return x


def json_matrix(m: np.ndarray) -> list[list[float | None]]:
    """A float matrix as nested lists with NaN as None (strict JSON)."""
    return [[_json_float(float(v)) for v in row] for row in np.asarray(m, dtype=np.float64)]


# --------------------------------------------------------------------------
# Conditional action matrices (Figure 5).


def transition_counts(moves: np.ndarray, num_actions: int) -> np.ndarray:
    """[A, A] int64: counts of (a_t, a_{t+1}) over consecutive moves of each game.

    `moves` [G, T] int: move t of game g (any seat), -1 after the game ended
    (as `PairResult.moves`); values must lie in [-1, num_actions).
    """
    moves = np.asarray(moves)
    if moves.ndim != 2 or not np.issubdtype(moves.dtype, np.integer):
        raise ValueError(f"moves: expected an int array [G, T], got {moves.dtype} {moves.shape}")
    if moves.size and (moves.min() < -1 or moves.max() >= num_actions):
        raise ValueError(f"moves: values must lie in [-1, {num_actions}), got "
                         f"[{moves.min()}, {moves.max()}]")
    a = moves[:, :-1].astype(np.int64).ravel()  # [G * (T-1)]
    b = moves[:, 1:].astype(np.int64).ravel()
    ok = (a >= 0) & (b >= 0)
    flat = np.bincount(a[ok] * num_actions + b[ok], minlength=num_actions * num_actions)
    return flat.reshape(num_actions, num_actions)


def conditional_action_matrix(moves: np.ndarray, num_actions: int) -> np.ndarray:
    """[A, A] float: P(a_{t+1} = b | a_t = a), estimated from consecutive moves.

    `moves` as in `transition_counts`. Each row a that occurred as a_t
    (followed by another move) sums to 1. A row whose move never occurred
    (or only as a game's last move) has no estimate and is all NaN; figures
    draw it blank (grey), JSON writes it as nulls.
    """
    counts = transition_counts(moves, num_actions).astype(np.float64)
    total = counts.sum(axis=1, keepdims=True)  # [A, 1]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(total > 0, counts / np.where(total > 0, total, 1.0), np.nan)


_NAME = re.compile(r"([A-Z])(\d*)")
# Hanabi in the paper's order: discard, play, rank hint, colour hint; then the signalling
# game (envs/signal_game.py): arbitrary signal, reveal, guess.
_GROUPS = ("D", "P", "R", "C", "S", "V", "G")
_SIGNALS = "RCSV"   # moves that inform the partner (rows of the Figure 5 quadrant)
_ACTS = "DPG"       # moves that act on what one knows (its columns)


def figure5_order(move_names: Sequence[str]) -> tuple[list[int], list[int], list[int]]:
    """Index orders for plotting: (all moves grouped D, P, R, C, S, V, G; informing moves
    R, C, S, V; acting moves D, P, G).

    Names are the env's: Hanabi's ``"D1"`` .., ``"P1"`` .., ``"R1"`` .., ``"C1"`` ..; the
    signalling game's ``"S1"`` .., ``"V"``, ``"G1"`` .. (so its quadrant is P(guess | signal),
    the agent's code). Within a group, by number. Other names (such as ``"noop"``) are left out.
    """
    keyed = []
    for i, name in enumerate(move_names):
        m = _NAME.fullmatch(name)
        if m and m.group(1) in _GROUPS:
            keyed.append((_GROUPS.index(m.group(1)), int(m.group(2) or 0), i))
    keyed.sort()
    order = [i for _, _, i in keyed]
    hints = [i for g, _, i in keyed if _GROUPS[g] in _SIGNALS]
    acts = [i for g, _, i in keyed if _GROUPS[g] in _ACTS]
    return order, hints, acts


# --------------------------------------------------------------------------
# Figures.


def _figure(width: float, height: float) -> Any:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=100)
    FigureCanvasAgg(fig)
    return fig


def _png(fig: Any) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()


def _cmap(name: str) -> Any:
    import matplotlib

    # NaN: not played / never occurred
    return matplotlib.colormaps[name].with_extremes(bad="#d0d0d0")


def _annotate(ax: Any, m: np.ndarray, fmt: str, vmin: float, vmax: float) -> None:
    for (i, j), v in np.ndenumerate(m):
        if np.isfinite(v):
            dark = (v - vmin) / max(vmax - vmin, 1e-12) < 0.5
            ax.text(j, i, format(v, fmt), ha="center", va="center", fontsize=7,
                    color="white" if dark else "black")


def xp_heatmap_png(matrix: np.ndarray, labels: Sequence[str], title: str,
                   vmax: float | None = None) -> bytes:
    """PNG of an XP matrix (`xp_matrix`): row = seat 0, column = seat 1, diagonal = SP.

    Colours run from 0 to `vmax` (default: the largest entry); NaN (not
    played) is grey; entries are written in the cells for up to 16 agents.
    """
    m = np.asarray(matrix, dtype=np.float64)
    k = m.shape[0]
    if m.shape != (k, k) or len(labels) != k:
        raise ValueError(f"xp_heatmap_png: matrix must be [K, K] with K = len(labels) = {len(labels)}, "
                         f"got {m.shape}")
    top = float(vmax) if vmax is not None else (float(np.nanmax(m)) if np.isfinite(m).any() else 1.0)
    size = 2.5 + 0.5 * k
    fig = _figure(size + 1.2, size)
    ax = fig.add_subplot(1, 1, 1)
    im = ax.imshow(np.ma.masked_invalid(m), cmap=_cmap("viridis"), vmin=0.0, vmax=max(top, 1e-9))
    ax.set_xticks(range(k), labels, rotation=60, ha="right", fontsize=7)
    ax.set_yticks(range(k), labels, fontsize=7)
    ax.set_xlabel("seat 1")
    ax.set_ylabel("seat 0")
    ax.set_title(title, fontsize=9)
    if k <= 16:
        _annotate(ax, m, ".2f", 0.0, top)
    fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04, label="mean score")
    fig.tight_layout()
    return _png(fig)


def action_matrix_png(matrix: np.ndarray, move_names: Sequence[str], title: str) -> bytes:
    """PNG of a conditional action matrix P(a_{t+1} | a_t) (`conditional_action_matrix`).

    Left: the full matrix, moves grouped D (discard slot), P (play slot), R
    (rank hint), C (colour hint) (signalling game: S signal, V reveal, G
    guess); right: the quadrant of Figure 5, rows = hints a_t, columns =
    discards/plays a_{t+1} (signalling game: signals / reveal, then guesses),
    values in the cells. Rows =
    a_t, columns = a_{t+1}. Rows of moves never made are grey. `move_names`
    lists the names of the matrix's rows (a trailing ``"noop"`` beyond the
    matrix size is ignored).
    """
    m = np.asarray(matrix, dtype=np.float64)
    a = m.shape[0]
    names = list(move_names)
    if len(names) == a + 1 and names[-1] == "noop":
        names = names[:-1]
    if m.shape != (a, a) or len(names) != a:
        raise ValueError(f"action_matrix_png: matrix must be [A, A] with A = len(move_names) = "
                         f"{len(names)}, got {m.shape}")
    order, hints, acts = figure5_order(names)
    fig = _figure(12.0, 5.6)
    cmap = _cmap("magma")
    ax = fig.add_subplot(1, 2, 1)
    full = m[np.ix_(order, order)]
    im = ax.imshow(np.ma.masked_invalid(full), cmap=cmap, vmin=0.0, vmax=1.0)
    ax.set_xticks(range(len(order)), [names[i] for i in order], rotation=90, fontsize=6)
    ax.set_yticks(range(len(order)), [names[i] for i in order], fontsize=6)
    ax.set_xlabel("$a_{t+1}$")
    ax.set_ylabel("$a_t$")
    ax.set_title("P($a_{t+1}$ | $a_t$), all moves", fontsize=9)
    fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04)
    ax = fig.add_subplot(1, 2, 2)
    quad = m[np.ix_(hints, acts)] if hints and acts else np.full((1, 1), np.nan)
    ax.imshow(np.ma.masked_invalid(quad), cmap=cmap, vmin=0.0, vmax=1.0)
    ax.set_xticks(range(len(acts)), [names[i] for i in acts], fontsize=7)
    ax.set_yticks(range(len(hints)), [names[i] for i in hints], fontsize=7)
    ax.set_xlabel("$a_{t+1}$ (discard / play)")
    ax.set_ylabel("$a_t$ (hint)")
    ax.set_title("after a hint (Figure 5 quadrant)", fontsize=9)
    if quad.size <= 400:
        _annotate(ax, quad, ".2f", 0.0, 1.0)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return _png(fig)


def eval_figures(results: Mapping[Pair, PairGames], policy_names: Mapping[int, str],
                 move_names: Sequence[str], title: str = "") -> dict[str, bytes]:
    """TensorBoard images of one periodic evaluation: PNG bytes by tag.

    ``eval/xp_matrix``: `xp_heatmap_png` over the policies of `policy_names`
    (id -> name, in that order; pairs not evaluated are grey), and
    ``eval/actions/<name>``: `action_matrix_png` of each policy with SP games
    in `results`. `move_names` are the env's (`HanabiVecEnv.move_names()`).
    """
    ids = list(policy_names)
    labels = [policy_names[p] for p in ids]
    max_score = next(iter(results.values())).max_score if results else None
    prefix = f"{title}: " if title else ""
    out = {"eval/xp_matrix": xp_heatmap_png(xp_matrix(results, ids), labels,
                                            f"{prefix}mean score, seat 0 (row) x seat 1 (column)",
                                            vmax=max_score)}
    num_moves = len(move_names) - 1 if move_names and move_names[-1] == "noop" else len(move_names)
    for pid in ids:
        r = results.get((pid, pid))
        if r is not None:
            mat = conditional_action_matrix(r.moves, num_moves)
            out[f"eval/actions/{policy_names[pid]}"] = action_matrix_png(
                mat, move_names, f"{prefix}{policy_names[pid]}: {len(r.scores)} SP games")
    return out
