"""Table 1 and Figure 5 from trained checkpoints: the library behind ``launch/evaluate.py``.

- Loading (`load_run`, `load_method`): a run's agents from its checkpoint, each network rebuilt
  from its ``net_meta``; one method's runs must share the game variant (``game`` and every field
  of its section but ``other_play``, a training device) and be independently trained (not two
  checkpoints of one run, not byte-identical copies).
- Playing (`play_methods`): per method, every agent's SP games and every ordered pair of
  different agents' XP games, through `pbt.evaluation.play_pairs`, in this process or one Ray
  task per pairing; with ``--partner``, every agent with an HLE agent (`play_partners`,
  `pbt.partners`, in this process).
- Writing (`method_report`, `write_outputs`): ``table.csv`` (columns of
  `pbt.analysis.table_rows`), ``results.json``, the XP matrix and conditional action matrices
  as PNGs; the layout is described in ``launch/evaluate.py``.

Errors in the input are `EvaluateError`, one line naming the path or argument.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import torch

from agents.r2d2 import NetworkConfig, RecurrentQNet
from envs.factory import GAMES, EnvConfig, game_config_from_dict, game_name, make_vec_env
from pbt import analysis
from pbt import partners as hle_partners
from pbt.base import layout
from pbt.base.config import ConfigError, first_line, from_dict, to_dict
from pbt.base.core import br_id, policy_name
from pbt.checkpoint import CheckpointError, latest_checkpoint, open_checkpoint
from pbt.evaluation import PairResult, play_pairs

AGENT_MODES = ("auto", "br", "members")
"""`load_run`'s ``agents``: auto = the BR if the run trained one, else every member; br; members."""
# Not part of the game: Other-Play renames colours during training only.
_NOT_VARIANT = ("other_play",)


class EvaluateError(Exception):
    """Bad input to the evaluation (the message is one line naming the path or argument)."""


@dataclass
class Agent:
    """One evaluated policy: a network loaded from a run's checkpoint."""

    label: str
    """Unique within its method: ``<run>/<policy>``, e.g. ``a/br``."""
    run: str
    """Name of its run within the method (the run directory's, made unique)."""
    checkpoint: Path
    """The checkpoint directory it was loaded from."""
    policy_id: int
    """Policy id inside its run (members 0..n-1, BR n)."""
    role: str
    """'br' or 'member'."""
    net_cfg: NetworkConfig
    """Its network's sizes (from the checkpoint's ``net_meta``)."""
    weights: dict[str, Any]
    """Online network state_dict."""


@dataclass
class Method:
    """Agents of one method and the game variant they share."""

    name: str
    """As given on the command line (``--method NAME ...``)."""
    env: EnvConfig
    """The game's env config (`envs.factory`: Hanabi or the signalling game)."""
    agents: list[Agent]
    """In command-line order of their runs; their index is their policy id in `play_methods`."""


# --------------------------------------------------------------------------
# Loading.


def one_line(err: BaseException) -> str:
    """An exception's message on one line."""
    return " ".join(str(err).split())


def _run_dir_of(ckpt: Path) -> Path:
    """The run directory of a checkpoint ``<run>/checkpoints/ckpt-*``, else the checkpoint's parent."""
    run = layout.RunLayout.of_checkpoint(ckpt)
    return run.root if run is not None else ckpt.parent


def _variant(env: EnvConfig) -> dict[str, Any]:
    """The game and its settings by dotted config key ("game", "env.colors", "signal.rounds")."""
    game = game_name(env)
    section = GAMES[game][0]
    return {"game": game, **{f"{section}.{k}": v for k, v in to_dict(env).items()
                             if k not in _NOT_VARIANT}}


def load_run(path: str | Path, agents: str) -> tuple[Path, EnvConfig, list[Agent]]:
    """Open the checkpoint at `path` (checkpoint dir or run dir) and load its agents.

    Returns (checkpoint directory, env config, agents with ``label`` = policy
    name; the caller prefixes the run). Raises EvaluateError naming the path.
    """
    if agents not in AGENT_MODES:
        raise EvaluateError(f"--agents: expected one of {', '.join(AGENT_MODES)}, got {agents!r}")
    p = Path(path)
    if not p.exists():
        raise EvaluateError(f"{p}: no such file or directory")
    ckpt = latest_checkpoint(p)
    if ckpt is None:
        raise EvaluateError(f"{p}: no checkpoint found (expected a checkpoint directory holding "
                            f"manifest.json, or a run directory with checkpoints/ckpt-*)")
    try:
        reader = open_checkpoint(ckpt)
    except CheckpointError as err:
        raise EvaluateError(one_line(err)) from None
    config = reader.config
    try:
        env = game_config_from_dict(config)
        pop = config["population"]
        n_members, train_br = int(pop["n_members"]), bool(pop["train_br"])
    except (ConfigError, KeyError, TypeError, ValueError) as err:
        raise EvaluateError(f"{ckpt}: the manifest's config is not a training run's config "
                            f"({type(err).__name__}: {one_line(err)})") from None
    if agents == "br" and not train_br:
        raise EvaluateError(f"{ckpt}: --agents br, but this run trained no BR (population.train_br "
                            f"is false); use --agents members or auto")
    if agents == "br" or (agents == "auto" and train_br):
        ids = [br_id(n_members)]
    else:
        ids = list(range(n_members))
    probe = make_vec_env(env, 1, seed=0)
    dims = {"obs_dim": probe.obs_dim, "num_actions": probe.num_actions, "hand_size": probe.hand_size}
    probe.close()
    out = []
    for pid in ids:
        name = layout.learner_state(pid)
        try:
            state = reader.load_state(name)
        except CheckpointError as err:
            raise EvaluateError(one_line(err)) from None
        if not isinstance(state, dict) or "net" not in state or "net_meta" not in state:
            raise EvaluateError(f"{ckpt}: {name}.pt holds no 'net' / 'net_meta' entries "
                                f"(not a learner state)")
        meta = state["net_meta"]
        try:
            net_cfg = from_dict(NetworkConfig, dict(meta["net_cfg"]))
            shape = {k: int(meta[k]) for k in dims}
        except (ConfigError, KeyError, TypeError, ValueError) as err:
            raise EvaluateError(f"{ckpt}: {name}.pt net_meta is malformed ({one_line(err)})") from None
        if shape != dims:
            raise EvaluateError(f"{ckpt}: {name}.pt network was built for {shape}, but the run's env "
                                f"variant gives {dims}")
        # the shapes net_meta declares, checked against the weights stored before anything is
        # allocated (on the meta device): a crafted lstm_hidden of 200000 would be a 640 GB net
        with torch.device("meta"):
            shell = RecurrentQNet(dims["obs_dim"], dims["num_actions"], dims["hand_size"], net_cfg)
        stored = state["net"] if isinstance(state["net"], Mapping) else {}
        wrong = sorted(k for k, v in shell.state_dict().items()
                       if not (isinstance(stored.get(k), torch.Tensor) and stored[k].shape == v.shape))
        if wrong:
            raise EvaluateError(f"{ckpt}: {name}.pt net_meta declares a network whose "
                                f"{wrong[0]} is shaped {tuple(shell.state_dict()[wrong[0]].shape)}, "
                                f"which its stored weights do not hold ({len(wrong)} tensor(s) "
                                "differ)")
        net = RecurrentQNet(dims["obs_dim"], dims["num_actions"], dims["hand_size"], net_cfg)
        try:
            net.load_state_dict(state["net"])
        except (RuntimeError, KeyError, TypeError) as err:
            first = first_line(err)
            raise EvaluateError(f"{ckpt}: {name}.pt weights do not fit its net_meta ({first})") from None
        role = "br" if (train_br and pid == br_id(n_members)) else "member"
        out.append(Agent(policy_name(pid, n_members), "", ckpt, pid, role, net_cfg,
                         {k: v.detach().clone() for k, v in net.state_dict().items()}))
    return ckpt, env, out


def agent_nets(env_cfg: EnvConfig, agents: Sequence[Agent]) -> list[RecurrentQNet]:
    """Each of `agents`' networks (from `load_run`), weights loaded, in eval mode on the CPU."""
    probe = make_vec_env(env_cfg, 1, seed=0)
    dims = (probe.obs_dim, probe.num_actions, probe.hand_size)
    probe.close()
    nets = []
    for a in agents:
        net = RecurrentQNet(*dims, a.net_cfg)
        net.load_state_dict(a.weights)
        nets.append(net.eval())
    return nets


def weights_digest(state: Mapping[str, Any]) -> str:
    """sha256 of a state_dict: every tensor's name, dtype, shape and bytes, in sorted name order."""
    h = hashlib.sha256()
    for key in sorted(state):
        t = state[key].detach().cpu().contiguous()
        h.update(f"{key}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def _unique(names: Sequence[str]) -> list[str]:
    seen: dict[str, int] = {}
    out = []
    for n in names:
        seen[n] = seen.get(n, 0) + 1
        out.append(n if seen[n] == 1 else f"{n}-{seen[n]}")
    return out


def load_method(name: str, paths: Sequence[str | Path], agents: str) -> Method:
    """Load every run of one method; refuse different game variants, naming the field."""
    loaded = [load_run(p, agents) for p in paths]
    env0, path0 = loaded[0][1], paths[0]
    for (_, env, _), p in zip(loaded[1:], paths[1:], strict=True):
        a, b = _variant(env0), _variant(env)
        diff = [k for k in a if a.get(k) != b.get(k)]
        if diff:
            k = diff[0]  # "game" first: settings of two different games are not compared
            raise EvaluateError(f"method {name!r}: {path0} and {p} were trained on different game "
                                f"variants: {k} = {a[k]!r} vs {b[k]!r} (XP needs one variant)")
    seen: dict[Path, str | Path] = {}
    for (ckpt, _, _), p in zip(loaded, paths, strict=True):
        run_dir = _run_dir_of(ckpt).resolve()
        if run_dir in seen:
            # two checkpoints of one training run are not independently trained agents:
            # their "XP" would be (nearly) self-play
            raise EvaluateError(f"method {name!r}: {seen[run_dir]} and {p} are checkpoints of the "
                                f"same run ({run_dir}); XP needs independently trained runs")
        seen[run_dir] = p
    first: dict[str, tuple[str | Path, str]] = {}
    for (_, _, agents_), p in zip(loaded, paths, strict=True):
        for ag in agents_:
            # a copied run directory passes the same-run test above: compare the weights
            digest = weights_digest(ag.weights)
            if digest in first:
                q, label = first[digest]
                raise EvaluateError(f"method {name!r}: {q} ({label}) and {p} ({ag.label}) have "
                                    f"byte-identical network weights: a copy of one agent is not an "
                                    f"independent agent (their XP would be SP)")
            first[digest] = (p, ag.label)
    runs = _unique([_run_dir_of(ckpt).name or str(ckpt) for ckpt, _, _ in loaded])
    out: list[Agent] = []
    for run, (_, _, agents_) in zip(runs, loaded, strict=True):
        for ag in agents_:
            out.append(dataclasses.replace(ag, run=run, label=f"{run}/{ag.label}"))
    return Method(name, env0, out)


# --------------------------------------------------------------------------
# Playing.


def _play_remote(env: EnvConfig, net_cfg: NetworkConfig, weights: Mapping[int, Any],
                 pair: tuple[int, int], games: int, seed: int, batch: int,
                 net_cfgs: Mapping[int, NetworkConfig], device: str = "cpu") -> dict[tuple[int, int], PairResult]:
    """One pairing as a Ray task: `play_pairs` on that pair, one intra-op thread."""
    torch.set_num_threads(1)
    return play_pairs(env, net_cfg, weights, [pair], games, seed, batch=batch, net_cfgs=net_cfgs,
                      device=device)


def method_pairs(k: int) -> list[tuple[int, int]]:
    """SP of each of k agents, then every ordered pair of different agents."""
    return analysis.sp_pairs(range(k)) + analysis.xp_pairs(range(k))


def play_methods(methods: Sequence[Method], games: int, seed: int, batch: int, use_ray: bool,
                 on_games: Callable[[int], None] | None = None, device: str = "cpu"
                 ) -> dict[str, dict[tuple[int, int], PairResult]]:
    """Every method's pairings (agents indexed by position): in this process, or one Ray
    task per pairing when `use_ray` (Ray must be initialised; with `device` 'cuda' each task
    reserves one GPU). `on_games(n)` reports finished games. `device`: where the networks act."""
    out: dict[str, dict[tuple[int, int], PairResult]] = {}
    if not use_ray:
        for m in methods:
            weights = {i: a.weights for i, a in enumerate(m.agents)}
            cfgs = {i: a.net_cfg for i, a in enumerate(m.agents)}
            last = [0]

            def progress(done: int, total: int, last: list[int] = last) -> None:
                if on_games is not None:
                    on_games(done - last[0])
                last[0] = done

            out[m.name] = play_pairs(m.env, cfgs[0], weights, method_pairs(len(m.agents)), games, seed,
                                     batch=batch, progress=progress, net_cfgs=cfgs, device=device)
        return out
    import ray

    # a task sees a GPU only when it reserves one ('auto' plays on the CPU there otherwise)
    remote = ray.remote(num_cpus=1, num_gpus=1 if device == "cuda" else 0)(_play_remote)
    pending: dict[Any, str] = {}
    for m in methods:
        weights_ref = ray.put({i: a.weights for i, a in enumerate(m.agents)})
        cfgs = {i: a.net_cfg for i, a in enumerate(m.agents)}
        out[m.name] = {}
        for pair in method_pairs(len(m.agents)):
            ref = remote.remote(m.env, cfgs[0], weights_ref, pair, games, seed, batch, cfgs, device)
            pending[ref] = m.name
    while pending:
        ready, _ = ray.wait(list(pending), num_returns=1)
        for ref in ready:
            name = pending.pop(ref)
            out[name].update(ray.get(ref))
            if on_games is not None:
                on_games(games)
    return out


def check_partners(methods: Sequence[Method], partners: Sequence[str]) -> None:
    """EvaluateError (one line) unless every method's game variant is one the HLE partners
    can play (`pbt.partners.check_variant`); called before any game."""
    for p in partners:
        if p not in hle_partners.PARTNERS:
            raise EvaluateError(f"--partner: expected one of {', '.join(hle_partners.PARTNERS)}, got {p!r}")
    if not partners:
        return
    for m in methods:
        try:
            hle_partners.check_variant(m.env)
        except hle_partners.PartnerError as err:
            raise EvaluateError(f"--partner {partners[0]}: method {m.name!r}: {one_line(err)}") from None


def play_partners(methods: Sequence[Method], partners: Sequence[str], games: int, seed: int, batch: int,
                  on_games: Callable[[int], None] | None = None, device: str = "cpu"
                  ) -> tuple[dict[str, dict[str, dict[tuple[int, int], PairResult]]], dict[str, dict[str, PairResult]]]:
    """Every agent of every method with each HLE partner, `games` games in each seat order
    (`pbt.partners.play_with_partner`, in this process), and each partner with itself on the
    same decks. Returns ({method: {partner: results}}, {method: {partner: self-play}})."""
    out: dict[str, dict[str, dict[tuple[int, int], PairResult]]] = {}
    ref: dict[str, dict[str, PairResult]] = {}
    for m in methods:
        weights = {i: a.weights for i, a in enumerate(m.agents)}
        cfgs = {i: a.net_cfg for i, a in enumerate(m.agents)}
        out[m.name], ref[m.name] = {}, {}
        for p in partners:
            last = [0]

            def progress(done: int, total: int, last: list[int] = last) -> None:
                if on_games is not None:
                    on_games(done - last[0])
                last[0] = done

            out[m.name][p] = hle_partners.play_with_partner(m.env, cfgs, weights, p, games, seed, batch=batch,
                                                            progress=progress, device=device)
            ref[m.name][p] = hle_partners.play_partner_pair(m.env, (p, p), games, seed, batch=batch)
    return out, ref


# --------------------------------------------------------------------------
# Outputs.


def _file_part(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("_") or "x"


def method_report(m: Method, results: Mapping[tuple[int, int], PairResult], move_names: list[str],
                  out: Path) -> dict[str, Any]:
    """Write the method's figures under `out`; return its results.json entry."""
    k = len(m.agents)
    labels = [a.label for a in m.agents]
    summary = analysis.method_summary(results, list(range(k)), [a.run for a in m.agents])
    matrix = analysis.xp_matrix(results, list(range(k)))
    max_score = next(iter(results.values())).max_score
    (out / f"xp_{_file_part(m.name)}.png").write_bytes(analysis.xp_heatmap_png(
        matrix, labels, f"{m.name}: mean score, seat 0 (row) x seat 1 (column); diagonal = SP",
        vmax=max_score))
    num_moves = len(move_names) - 1  # the no-op is never an acting move
    agents_json = []
    for i, a in enumerate(m.agents):
        r = results[(i, i)]
        cond = analysis.conditional_action_matrix(r.moves, num_moves)
        (out / f"actions_{_file_part(m.name)}_{_file_part(a.label)}.png").write_bytes(
            analysis.action_matrix_png(cond, move_names[:num_moves],
                                       f"{m.name} {a.label}: P(a_t+1 | a_t) over {len(r.scores)} SP games"))
        agents_json.append({
            "index": i, "label": a.label, "run": a.run, "checkpoint": str(a.checkpoint),
            "policy_id": a.policy_id, "role": a.role, "net_cfg": to_dict(a.net_cfg),
            "sp": analysis.score_stats(results, [[(i, i)]]).to_dict(),  # type: ignore[union-attr]
            "action_matrix": analysis.json_matrix(cond),
            "action_counts": analysis.transition_counts(r.moves, num_moves).tolist(),
        })
    pairs_json = []
    for i, j in sorted(results):
        if i != j:
            pairs_json.append({"seats": [labels[i], labels[j]], "index": [i, j],
                               "same_run": m.agents[i].run == m.agents[j].run,
                               **analysis.score_stats(results, [[(i, j)]]).to_dict()})  # type: ignore[union-attr]
    return {
        "game": game_name(m.env), "env": to_dict(m.env), "max_score": max_score,
        "move_names": move_names[:num_moves],
        "agents": agents_json, "xp_pairs": pairs_json,
        "xp_matrix": analysis.json_matrix(matrix), "xp_matrix_labels": labels,
        "summary": {k_: (None if s is None else s.to_dict()) for k_, s in summary.items()},
    }


def write_outputs(methods: Sequence[Method], results: Mapping[str, Mapping[tuple[int, int], PairResult]],
                  out: Path, args_json: dict[str, Any],
                  partner_results: Mapping[str, Mapping[str, Mapping[tuple[int, int], PairResult]]] | None = None,
                  partner_reference: Mapping[str, Mapping[str, PairResult]] | None = None,
                  ) -> tuple[list[dict[str, Any]], Path]:
    """Figures, table.csv and results.json under `out`; returns (table rows, results path).

    `partner_results` / `partner_reference` (`play_partners`): each method's games with HLE
    partners go into its results.json entry (``partners``), table.csv (``<partner>_*``
    columns) and ``partners.png`` (beside SP and XP)."""
    out.mkdir(parents=True, exist_ok=True)
    report: dict[str, Any] = {**args_json, "standard_errors": (
        "se (SP): std(agent means, ddof=1)/sqrt(agents); se (XP): delete-one-run jackknife of the "
        "mean over unordered pairs of different agents (both seat orders pooled); "
        "deleting a run drops every pair with one of its agents; se_pairs (XP): std(pair means, "
        "ddof=1)/sqrt(pairs), which treats pairs that share an agent as independent; se_games: "
        "std(all games, ddof=1)/sqrt(games)"), "methods": {}}
    summaries = {}
    for m in methods:
        probe = make_vec_env(dataclasses.replace(m.env, other_play=False), 1, seed=0)
        names = probe.move_names()
        probe.close()
        entry = method_report(m, results[m.name], names, out)
        report["methods"][m.name] = entry
        summaries[m.name] = analysis.method_summary(results[m.name], list(range(len(m.agents))),
                                                    [a.run for a in m.agents])
    rows = analysis.table_rows(summaries)
    if partner_results and any(partner_results.values()):  # --partner given
        _partner_outputs(methods, summaries, results, partner_results, partner_reference or {},
                         report, rows, out)
    with (out / "table.csv").open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        for row in rows:
            writer.writerow({k: ("" if v is None else v) for k, v in row.items()})
    path = out / "results.json"
    path.write_text(json.dumps(report, indent=1, allow_nan=False) + "\n")
    return rows, path


def _partner_outputs(methods: Sequence[Method], summaries: Mapping[str, Mapping[str, Any]],
                     results: Mapping[str, Mapping[tuple[int, int], PairResult]],
                     partner_results: Mapping[str, Mapping[str, Mapping[tuple[int, int], PairResult]]],
                     partner_reference: Mapping[str, Mapping[str, PairResult]],
                     report: dict[str, Any], rows: list[dict[str, Any]], out: Path) -> None:
    """The partner games' parts of results.json, table.csv (in place) and partners.png."""
    bars: dict[str, dict[str, tuple[float | None, float | None, list[float]]]] = {}
    for m, row in zip(methods, rows, strict=True):
        k = len(m.agents)
        labels = [a.label for a in m.agents]
        entry = report["methods"][m.name].setdefault("partners", {})
        sp, xp = summaries[m.name]["sp"], summaries[m.name]["xp"]
        bars[m.name] = {"SP": (sp.mean, sp.se, [float(results[m.name][(i, i)].scores.mean()) for i in range(k)])}
        if xp is not None:
            units = analysis.xp_units(list(range(k)))
            bars[m.name]["XP"] = (xp.mean, xp.se, [float(np.mean([results[m.name][p].scores.mean() for p in u]))
                                                   for u in units])
        for p, res in partner_results.get(m.name, {}).items():
            entry[p] = hle_partners.partner_entry(res, labels, partner_reference.get(m.name, {}).get(p))
            summary = hle_partners.partner_summary(res, range(k))
            row.update(hle_partners.partner_columns(p, summary))
            per_agent = [float(np.concatenate([res[u].scores for u in unit]).mean())
                         for unit in hle_partners.partner_units(range(k))]
            bars[m.name][p] = (None if summary is None else summary.mean,
                               None if summary is None else summary.se, per_agent)
    (out / "partners.png").write_bytes(hle_partners.scores_figure_png(
        bars, "mean score +/- one SE (table.csv se); dots: agents (XP: pairs of agents)"))
