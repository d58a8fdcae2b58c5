"""Evaluation (pbt.evaluation, pbt.analysis, launch/evaluate.py) on agents of known behaviour.

Scripted agents are real `RecurrentQNet`s with every weight zero except the
advantage head's bias: the LSTM output is then 0, Q = bias (up to a constant
over legal moves) and the greedy move is the legal move of highest bias, i.e.
a fixed priority list over move names ("play slot 1", "discard slot 1 when
allowed, else hint"). The reference is a plain-Python loop over pyhanabi
games seeded like the env's games, applying the same priority lists to HLE's
own legal moves; it never touches the env, the worker or the networks.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from hanabi_learning_environment import pyhanabi
from helpers import write_run

from agents.r2d2 import NetworkConfig, RecurrentQNet
from envs.hanabi import HanabiConfig, HanabiVecEnv
from launch import evaluate
from pbt import analysis, report
from pbt.base.config import load_config, to_dict
from pbt.evaluation import play_pairs
from pbt.policies import PaddedStateNet
from pbt.pool_config import PoolConfig

# Eight lives on an 18-card deck: blind plays score, and games end both ways (bombed / out of cards).
VARIANT = HanabiConfig(colors=3, ranks=3, hand_size=3, max_information_tokens=3, max_life_tokens=8)
NAMES = [f"{k}{i}" for k in "DP" for i in (1, 2, 3)] + [f"{k}{i}" for k in "CR" for i in (1, 2, 3)]
HINTS = [f"R{i}" for i in (1, 2, 3)] + [f"C{i}" for i in (1, 2, 3)]


def priority(*first: str) -> list[str]:
    """A full priority list: `first`, then every other move in a fixed order."""
    return list(first) + [n for n in NAMES if n not in first]


PLAY1 = priority("P1")                          # always play slot 1
DISCARD1 = priority("D1", *HINTS)               # discard slot 1 when allowed, else hint a rank
HINTER = priority(*HINTS, "P1")                 # hint whenever a token is left, else play slot 1
SIZES = [NetworkConfig(ff_hidden=4, lstm_hidden=4, lstm_layers=1),
         NetworkConfig(ff_hidden=6, lstm_hidden=7, lstm_layers=2),
         NetworkConfig(ff_hidden=5, lstm_hidden=3, lstm_layers=1, dueling=False, aux=False),
         NetworkConfig(ff_hidden=4, lstm_hidden=5, lstm_layers=3)]


def env_of(cfg: HanabiConfig = VARIANT) -> HanabiVecEnv:
    return HanabiVecEnv(cfg, 1, seed=0)


def scripted_weights(rule: list[str], net_cfg: NetworkConfig, cfg: HanabiConfig = VARIANT) -> dict:
    """State dict of a network whose greedy move is the first legal move of `rule`."""
    env = env_of(cfg)
    net = RecurrentQNet(env.obs_dim, env.num_actions, env.hand_size, net_cfg)
    with torch.no_grad():
        for p in net.parameters():
            p.zero_()
        names = env.move_names()
        for rank, name in enumerate(rule):
            net.adv.bias[names.index(name)] = float(len(rule) - rank)
    env.close()
    return net.state_dict()


# ------------------------------------------------------------ slow reference

def hle_name(move: pyhanabi.HanabiMove) -> str:
    t = move.type()
    kind = {pyhanabi.HanabiMoveType.PLAY: "P", pyhanabi.HanabiMoveType.DISCARD: "D",
            pyhanabi.HanabiMoveType.REVEAL_COLOR: "C", pyhanabi.HanabiMoveType.REVEAL_RANK: "R"}[t]
    if kind in "PD":
        return f"{kind}{move.card_index() + 1}"
    return f"{kind}{(move.color() if kind == 'C' else move.rank()) + 1}"


def reference_games(cfg: HanabiConfig, rules: tuple[list[str], list[str]], games: int, batch: int,
                    seed: int) -> tuple[np.ndarray, np.ndarray, list[list[str]]]:
    """(scores [G], bombed [G], move names per game) of seat s playing `rules[s]`, in plain
    pyhanabi, on the decks of play_pairs's chunks (chunk k: env seed seed * 1000 + k)."""
    scores, bombed, moves = [], [], []
    for k, start in enumerate(range(0, games, batch)):
        n = min(batch, games - start)
        deck_seeds = HanabiVecEnv(cfg, n, seed * 1000 + k).game_seeds
        for s in deck_seeds:
            game = pyhanabi.HanabiGame({"players": 2, "colors": cfg.colors, "ranks": cfg.ranks,
                                        "hand_size": cfg.hand_size, "random_start_player": False,
                                        "max_information_tokens": cfg.max_information_tokens,
                                        "max_life_tokens": cfg.max_life_tokens, "seed": int(s)})
            state = game.new_initial_state()
            names: list[str] = []
            while True:
                while state.cur_player() == pyhanabi.CHANCE_PLAYER_ID:
                    state.deal_random_card()
                if state.is_terminal():
                    break
                legal = {hle_name(m): m for m in state.legal_moves()}
                name = next(x for x in rules[state.cur_player()] if x in legal)
                state.apply_move(legal[name])
                names.append(name)
            scores.append(state.score())
            bombed.append(state.end_of_game_status() == pyhanabi.HanabiEndOfGameType.OUT_OF_LIFE_TOKENS)
            moves.append(names)
    return np.array(scores), np.array(bombed), moves


# ------------------------------------------------------------ fixtures


@pytest.fixture(autouse=True)
def no_ray_address(monkeypatch):
    # the CLI turns to Ray when RAY_ADDRESS is set; these tests choose the path themselves
    monkeypatch.delenv("RAY_ADDRESS", raising=False)


pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


RULES = [PLAY1, DISCARD1, HINTER, PLAY1]  # agent 3 plays agent 0's rule with another network size
GAMES, BATCH, SEED = 40, 16, 3            # 40 = 16 + 16 + 8: uneven chunks


@pytest.fixture(scope="module")
def played():
    weights = {i: scripted_weights(r, SIZES[i]) for i, r in enumerate(RULES)}
    cfgs = dict(enumerate(SIZES))
    pairs = [(a, b) for a in range(4) for b in range(4)]
    calls = []
    res = play_pairs(VARIANT, SIZES[0], weights, pairs, GAMES, SEED, batch=BATCH,
                     progress=lambda d, t: calls.append((d, t)), net_cfgs=cfgs)
    refs = {p: reference_games(VARIANT, (RULES[p[0]], RULES[p[1]]), GAMES, BATCH, SEED) for p in pairs}
    return res, refs, calls


def test_scripted_games_match_plain_hle_reference(played):
    res, refs, calls = played
    names = env_of().move_names()
    for pair, r in res.items():
        scores, bombed, moves = refs[pair]
        assert r.seats == pair
        np.testing.assert_array_equal(r.scores, scores, err_msg=str(pair))
        np.testing.assert_array_equal(r.bombed, bombed, err_msg=str(pair))
        np.testing.assert_array_equal(r.lengths, [len(m) for m in moves])
        for g, m in enumerate(moves):
            assert [names[a] for a in r.moves[g, :len(m)]] == m
            assert (r.moves[g, len(m):] == -1).all()
        assert r.max_score == 9
    # the rules give different outcomes, so the bookkeeping below can tell pairs apart
    assert len({tuple(r.scores) for r in res.values()}) >= 4
    assert calls[-1] == (16 * GAMES, 16 * GAMES) and len(calls) == 16 * 3


def test_xp_matrix_mean_and_standard_errors_against_numpy(played):
    res, refs, _ = played
    agents = [0, 1, 2, 3]
    m = analysis.xp_matrix(res, agents)
    expect = np.array([[refs[(a, b)][0].mean() for b in agents] for a in agents])
    np.testing.assert_allclose(m, expect)
    s = analysis.method_summary(res, agents)
    sp_means = np.array([refs[(a, a)][0].mean() for a in agents])
    xp = [(a, b) for a in agents for b in agents if a != b]
    # an XP unit is two agents, both seat orders: 6 unordered pairs of 4 agents
    xp_means = np.array([(refs[(a, b)][0].mean() + refs[(b, a)][0].mean()) / 2
                         for a in agents for b in agents if a < b])
    assert s["sp"].n_units == 4 and s["xp"].n_units == 6 and s["xp"].n_games == 12 * GAMES
    assert s["sp"].mean == pytest.approx(sp_means.mean())
    assert s["sp"].se == pytest.approx(np.std(sp_means, ddof=1) / 2)
    assert s["xp"].mean == pytest.approx(m[~np.eye(4, dtype=bool)].mean())
    assert s["xp"].se_pairs == pytest.approx(np.std(xp_means, ddof=1) / math.sqrt(6))
    # se: the jackknife over agents (tests/test_jackknife.py checks it by hand)
    assert s["xp"].se == pytest.approx(analysis.xp_jackknife(m, agents).se)
    pooled = np.concatenate([refs[p][0] for p in xp])
    assert s["xp"].se_games == pytest.approx(np.std(pooled, ddof=1) / math.sqrt(len(pooled)))
    assert s["xp"].bomb_rate == pytest.approx(np.concatenate([refs[p][1] for p in xp]).mean())
    assert s["sp"].perfect_rate == pytest.approx(np.mean([refs[(a, a)][0] == 9 for a in agents]))
    # a single agent has no XP; its SP SE over agents is undefined
    one = analysis.method_summary(res, [2])
    assert one["xp"] is None and math.isnan(one["sp"].se)
    # two agents are one pair: no between-pair spread, whatever the seat orders' scores
    two = analysis.method_summary(res, [0, 1])
    assert two["xp"].n_units == 1 and math.isnan(two["xp"].se)
    assert two["xp"].mean == pytest.approx((m[0, 1] + m[1, 0]) / 2)
    missing = analysis.xp_matrix({(0, 0): res[(0, 0)]}, [0, 1])
    assert np.isnan(missing[0, 1]) and np.isnan(missing[1, 1]) and missing[0, 0] == m[0, 0]


def test_seat_orders(played):
    res, _, _ = played
    m = analysis.xp_matrix(res, [0, 1, 2, 3])
    # agents 0 and 3 play the same rule (different network sizes): both seat orders, and SP,
    # are the same games
    for p in [(0, 3), (3, 0), (3, 3)]:
        np.testing.assert_array_equal(res[p].scores, res[(0, 0)].scores)
    assert m[0, 3] == m[3, 0] == m[0, 0]
    # entry (a, b) is a in seat 0: the discard-first rule cannot discard at the start (all
    # tokens held) and hints, so (1, 0) and (0, 1) are different games
    assert not np.array_equal(res[(1, 0)].moves, res[(0, 1)].moves)
    names = env_of().move_names()
    assert {names[a] for a in res[(1, 0)].moves[:, 0]} <= set(HINTS)
    assert {names[a] for a in res[(0, 1)].moves[:, 0]} == {"P1"}


def test_bomb_rate_is_the_end_reason_not_a_zero_score(played):
    res, _, _ = played
    # discard / hint only: nothing is ever played, every game runs out of cards at score 0
    assert res[(1, 1)].zero_rate == 1.0 and res[(1, 1)].bomb_rate == 0.0
    # always playing slot 1 loses both lives in most games
    assert res[(0, 0)].bomb_rate > 0.5


def test_conditional_action_matrix_hand_computed():
    moves = np.array([[0, 1, 0, -1], [1, 1, -1, -1], [2, -1, -1, -1]])
    counts = analysis.transition_counts(moves, 4)
    expect = np.zeros((4, 4), int)
    expect[0, 1], expect[1, 0], expect[1, 1] = 1, 1, 1
    np.testing.assert_array_equal(counts, expect)
    p = analysis.conditional_action_matrix(moves, 4)
    np.testing.assert_allclose(p[0], [0, 1, 0, 0])
    np.testing.assert_allclose(p[1], [0.5, 0.5, 0, 0])
    # 2 occurs only as a game's last move and 3 never: no estimate
    assert np.isnan(p[2]).all() and np.isnan(p[3]).all()
    with pytest.raises(ValueError, match=r"values must lie in \[-1, 4\)"):
        analysis.transition_counts(np.array([[0, 4]]), 4)
    with pytest.raises(ValueError, match="int array"):
        analysis.transition_counts(np.zeros(3), 4)


def test_conditional_action_matrix_of_scripted_agents(played):
    res, refs, _ = played
    names = env_of().move_names()
    idx = {n: i for i, n in enumerate(names)}
    A = len(names) - 1
    # SP of the discard-first rule: a hint leaves a free token, so the reply is always D1
    p = analysis.conditional_action_matrix(res[(1, 1)].moves, A)
    seen_hints = [h for h in HINTS if not np.isnan(p[idx[h]]).all()]
    assert seen_hints
    for h in seen_hints:
        assert p[idx[h], idx["D1"]] == 1.0
    # the D1 row against the reference's transition counts
    after = [b for m in refs[(1, 1)][2] for a, b in zip(m[:-1], m[1:], strict=True) if a == "D1"]
    for name in NAMES:
        assert p[idx["D1"], idx[name]] == pytest.approx(after.count(name) / len(after))
    assert np.isnan(p[idx["P2"]]).all()  # never played
    # XP of the hinter (seat 0) with play-slot-1 (seat 1): every hint is answered by P1
    q = analysis.conditional_action_matrix(res[(2, 0)].moves, A)
    for h in HINTS:
        if not np.isnan(q[idx[h]]).all():
            assert q[idx[h], idx["P1"]] == 1.0
    np.testing.assert_allclose(np.nansum(q, axis=1)[~np.isnan(q).all(axis=1)], 1.0)


def test_figure5_order_and_pngs(played):
    res, _, _ = played
    names = env_of().move_names()
    order, hints, acts = analysis.figure5_order(names)
    assert [names[i] for i in order] == ["D1", "D2", "D3", "P1", "P2", "P3", "R1", "R2", "R3",
                                         "C1", "C2", "C3"]
    assert [names[i] for i in hints] == HINTS and [names[i] for i in acts] == NAMES[:6]
    mat = analysis.conditional_action_matrix(res[(1, 1)].moves, len(names) - 1)
    png = analysis.action_matrix_png(mat, names, "x")
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    assert analysis.xp_heatmap_png(analysis.xp_matrix(res, [0, 1]), ["a", "b"], "t")[:4] == b"\x89PNG"
    with pytest.raises(ValueError, match="len\\(labels\\)"):
        analysis.xp_heatmap_png(np.zeros((2, 2)), ["a"], "t")
    figs = analysis.eval_figures({p: res[p] for p in [(0, 0), (0, 2), (2, 0), (2, 2)]},
                                 {0: "member0", 2: "br"}, names)
    assert sorted(figs) == ["eval/actions/br", "eval/actions/member0", "eval/xp_matrix"]


def test_padded_state_net_acts_like_the_plain_net():
    torch.manual_seed(0)
    net = RecurrentQNet(9, 5, 2, NetworkConfig(ff_hidden=6, lstm_hidden=4, lstm_layers=1)).eval()
    pad = PaddedStateNet(net, layers=3, hidden=7)
    state, padded = net.initial_state(3), pad.initial_state(3)
    for _ in range(5):
        obs = torch.randint(0, 2, (3, 9)).float()
        legal = torch.rand(3, 5) < 0.7
        legal[:, 0] = True
        q1, state = net.step(obs, legal, state)
        q2, padded = pad.step(obs, legal, padded)
        torch.testing.assert_close(q1, q2)
        torch.testing.assert_close(padded[0][:1, :, :4], state[0])
        assert padded[0][1:].abs().sum() == 0 and padded[1][:, :, 4:].abs().sum() == 0
    with pytest.raises(ValueError, match="does not fit"):
        PaddedStateNet(net, layers=1, hidden=3)


def test_table_rows_and_format():
    sp = analysis.ScoreStats(24.2412, 0.0203, 0.01, 0.004, 0.5, 5, 5000)
    rows = analysis.table_rows({"OP": {"sp": sp, "xp": None}})
    assert rows[0]["sp_mean"] == 24.2412 and rows[0]["xp_mean"] is None
    text = analysis.format_table(rows)
    assert text.splitlines()[0].split()[:3] == ["METHOD", "AGENTS", "SP"]
    assert "24.24 \u00b1 0.02" in text and "0.4%" in text and "50.0%" in text and "n/a" in text
    assert "+/-" in analysis.format_table(rows, pm="+/-")


# ------------------------------------------------------------ the CLI, end to end

TINY = {"runtime": "serial", "env": {**to_dict(VARIANT), "other_play": True},
        "network": {"ff_hidden": 8, "lstm_hidden": 8, "lstm_layers": 1},
        "learner": {"batch_size": 4}, "xp_batch_size": 4, "flow": {"warmup_episodes": 4},
        "replay": {"capacity": 16}}


def scripted_run(logdir: Path, *, train_br: bool, n_members: int = 2, rules: dict | None = None,
                 env: dict | None = None, network: dict | None = None) -> Path:
    """A run directory (`helpers.write_run`) of untrained learners on TINY; `rules[pid]`
    scripts one."""
    data = {**TINY, "population": {"n_members": n_members, "train_br": train_br}}
    if env:
        data["env"] = {**data["env"], **env}
    if network:
        data["network"] = {**data["network"], **network}
    cfg = load_config(PoolConfig, data)
    weights = {pid: scripted_weights(rule, cfg.network, cfg.env) for pid, rule in (rules or {}).items()}
    return write_run(logdir, data, weights)


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("runs")
    return {
        # two pools with a BR each; the BRs are scripted so their games are known
        "pool_a": scripted_run(root / "pool_a", train_br=True, rules={2: HINTER}),
        "pool_b": scripted_run(root / "pool_b", train_br=True, rules={2: PLAY1},
                            network={"lstm_hidden": 12, "lstm_layers": 2}),
        # one run of two independent agents (no BR); a random and a scripted network
        "indep": scripted_run(root / "indep", train_br=False, rules={1: DISCARD1}),
    }


def test_cli_end_to_end(runs, tmp_path, capsys):
    out = tmp_path / "out"
    ckpt_dir = sorted((runs["pool_b"] / "checkpoints").glob("ckpt-*"))[0]
    code = evaluate.main(["--method", "pool", str(runs["pool_a"]), str(ckpt_dir),
                          "--method", "indep", str(runs["indep"]),
                          "--games", "12", "--batch", "8", "--seed", "5", "--out", str(out)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert "96/96 games" in captured.err  # progress bar: 2 methods x (2 SP + 2 XP) pairings x 12
    lines = captured.out.splitlines()
    head = next(i for i, line in enumerate(lines) if line.startswith("METHOD"))
    assert lines[head + 1].split()[:2] == ["pool", "2"] and lines[head + 2].split()[:2] == ["indep", "2"]
    assert "\u00b1" in lines[head + 1] or "+/-" in lines[head + 1]
    report = json.loads((out / "results.json").read_text())
    pool = report["methods"]["pool"]
    assert [a["label"] for a in pool["agents"]] == ["pool_a/br", "pool_b/br"]
    assert [a["role"] for a in pool["agents"]] == ["br", "br"]
    assert pool["agents"][1]["net_cfg"]["lstm_layers"] == 2
    # the two scripted BRs: every number is the plain-HLE reference's
    ref = {(i, j): reference_games(VARIANT, ((HINTER, PLAY1)[i], (HINTER, PLAY1)[j]), 12, 8, 5)[0]
           for i in (0, 1) for j in (0, 1)}
    np.testing.assert_allclose(np.array(pool["xp_matrix"], dtype=float),
                               [[ref[(i, j)].mean() for j in (0, 1)] for i in (0, 1)])
    xp_means = [ref[(0, 1)].mean(), ref[(1, 0)].mean()]
    assert pool["summary"]["xp"]["mean"] == pytest.approx(np.mean(xp_means))
    assert pool["summary"]["xp"]["se"] is None  # two BRs are one pair: NaN, written as null
    indep = report["methods"]["indep"]
    assert [a["label"] for a in indep["agents"]] == ["indep/member0", "indep/member1"]
    assert indep["xp_pairs"][0]["same_run"] is True
    names = indep["move_names"]
    d1 = np.array(indep["agents"][1]["action_matrix"], dtype=float)
    assert all(d1[names.index(h), names.index("D1")] == 1.0 for h in HINTS
               if not np.isnan(d1[names.index(h)]).all())
    with (out / "table.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [r["method"] for r in rows] == ["pool", "indep"]
    assert float(rows[0]["xp_mean"]) == pytest.approx(np.mean(xp_means))
    assert int(rows[0]["xp_n_units"]) == 1 and int(rows[1]["sp_n_games"]) == 24
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert pngs == ["actions_indep_indep_member0.png", "actions_indep_indep_member1.png",
                    "actions_pool_pool_a_br.png", "actions_pool_pool_b_br.png",
                    "xp_indep.png", "xp_pool.png"]
    assert all((out / p).read_bytes()[:4] == b"\x89PNG" for p in pngs)


def test_agents_modes(runs):
    _, _, members = report.load_run(runs["pool_a"], "members")
    assert [(a.label, a.role) for a in members] == [("member0", "member"), ("member1", "member")]
    _, _, auto = report.load_run(runs["indep"], "auto")
    assert [a.policy_id for a in auto] == [0, 1]
    with pytest.raises(report.EvaluateError, match="trained no BR"):
        report.load_run(runs["indep"], "br")


def _fails(argv: list[str], capsys) -> str:
    code = evaluate.main(argv + ["--games", "2"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and err[0].startswith("evaluate.py: error: ")
    return err[0]


def test_bad_inputs(runs, tmp_path, capsys):
    msg = _fails(["--method", "m", str(tmp_path / "nowhere")], capsys)
    assert "nowhere: no such file or directory" in msg
    (tmp_path / "empty").mkdir()
    assert "no checkpoint found" in _fails(["--method", "m", str(tmp_path / "empty")], capsys)
    # a corrupted learner file: the checkpoint's sha256 check names it
    bad = tmp_path / "bad"
    scripted_run(bad, train_br=True)
    ckpt = next((bad / "checkpoints").glob("ckpt-*"))
    blob = bytearray((ckpt / "learner_2.pt").read_bytes())
    blob[len(blob) // 2] ^= 0xFF
    (ckpt / "learner_2.pt").write_bytes(bytes(blob))
    msg = _fails(["--method", "m", str(bad)], capsys)
    assert "learner_2.pt" in msg and "corrupted" in msg
    # two runs of one method on different game variants
    other = scripted_run(tmp_path / "other", train_br=True, env={"hide_last_action": True})
    msg = _fails(["--method", "m", str(runs["pool_a"]), str(other)], capsys)
    assert "env.hide_last_action = False vs True" in msg
    # Other-Play is a training device, not a variant: no complaint
    op_off = scripted_run(tmp_path / "op_off", train_br=True, env={"other_play": False})
    assert report.load_method("m", [runs["pool_a"], op_off], "auto").agents[1].label == "op_off/br"
    # one run twice, or a run and one of its own checkpoints: not two trained agents
    ckpt_a = next((runs["pool_a"] / "checkpoints").glob("ckpt-*"))
    for dup in (runs["pool_a"], ckpt_a):
        msg = _fails(["--method", "m", str(runs["pool_a"]), str(dup)], capsys)
        assert "checkpoints of the same run" in msg and "independently trained" in msg
    with pytest.raises(SystemExit):
        evaluate.parse_args(["--method", "only_a_name"])


def test_games_and_batch_are_refused_past_the_memory_bound(runs, tmp_path, capsys, monkeypatch):
    method = report.load_method("m", [runs["pool_a"]], "auto")  # its BR alone: one SP pairing
    assert len(method.agents) == 1
    obs_dim = env_of().obs_dim
    # 64 parallel games x (1000 B of moves + 2 x obs_dim B of obs) + 100 games x 1 pairing x 17 B
    need = 64 * (1000 + 2 * obs_dim) + 100 * 17
    evaluate.check_memory([method], 0, games=100, batch=64, available=need)  # fits exactly
    with pytest.raises(evaluate.InputError, match=r"--games 100 / --batch 64: needs at least"):
        evaluate.check_memory([method], 0, games=100, batch=64, available=need - 1)
    # a --batch above --games plays --games in parallel; one HLE partner adds 2 pairings
    evaluate.check_memory([method], 0, games=10, batch=10**9, available=10 * (1000 + 2 * obs_dim) + 170)
    with pytest.raises(evaluate.InputError):
        evaluate.check_memory([method], 1, games=10, batch=10, available=10 * (1000 + 2 * obs_dim) + 170)
    # through the command line: one line, before any game (10^15 games kept: ~15,000 TiB)
    out = tmp_path / "out"
    code = evaluate.main(["--method", "m", str(runs["pool_a"]), "--games", str(10**15), "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "--batch 256: needs at least" in err[0]
    assert not out.exists() or not any(out.iterdir())
    monkeypatch.setattr(evaluate, "available_memory_bytes", lambda: 1000)
    assert evaluate.main(["--method", "m", str(runs["pool_a"]), "--games", "2", "--out", str(out)]) == 2
    assert "this machine has 0.0 GiB available" in capsys.readouterr().err


@pytest.mark.ray
def test_ray_path_matches_in_process(runs, tmp_path, capsys):
    ray = pytest.importorskip("ray")
    if ray.is_initialized():
        pytest.skip("a Ray instance is already running in this process")
    argv = ["--method", "pool", str(runs["pool_a"]), str(runs["pool_b"]), "--games", "6",
            "--batch", "6", "--out"]
    local = evaluate.run(evaluate.parse_args(argv + [str(tmp_path / "local")]), use_ray=False)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        remote = evaluate.run(evaluate.parse_args(argv + [str(tmp_path / "ray")]), use_ray=True)
    finally:
        ray.shutdown()
    assert "24/24 games" in capsys.readouterr().err
    a = json.loads(Path(local["results"]).read_text())["methods"]["pool"]
    b = json.loads(Path(remote["results"]).read_text())["methods"]["pool"]
    assert a["xp_matrix"] == b["xp_matrix"] and a["agents"] == b["agents"]
