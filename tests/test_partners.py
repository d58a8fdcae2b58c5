"""HLE partners (pbt/partners.py, launch/evaluate.py --partner) against plain rl_env loops.

The references never touch `PartnerGame`'s fast paths: the encoding is compared with
`HanabiVecEnv`'s (the training env), the observation dict with rl_env's own builder, and whole
games with a loop over `rl_env.HanabiEnv.reset` / `step` where our network acts on rl_env's
``vectorized`` bits one game at a time.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import random

import numpy as np
import pytest
import torch
from hanabi_learning_environment import rl_env
from hanabi_learning_environment.agents.random_agent import RandomAgent
from hanabi_learning_environment.agents.simple_agent import SimpleAgent
from helpers import write_run

from agents.r2d2 import NetworkConfig, RecurrentQNet
from envs.hanabi import HanabiConfig, HanabiVecEnv
from envs.hanabi_layout import EncodingLayout
from envs.signal_game import SignalGameConfig
from launch import evaluate
from pbt import partners
from pbt.partners import PARTNER_ID, PartnerError, PartnerGame, deck_seeds, play_with_partner

# Eight lives: games run long (the untrained networks here play badly), both seat orders.
LONG = HanabiConfig(colors=3, ranks=3, hand_size=3, max_information_tokens=3, max_life_tokens=8)
SMALL = HanabiConfig(colors=2, ranks=3, hand_size=3, max_information_tokens=4, max_life_tokens=2,
                     hide_last_action=True)   # configs/study's variant
NET = NetworkConfig(ff_hidden=16, lstm_hidden=16, lstm_layers=1)


pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


def random_net(cfg: HanabiConfig, seed: int, net_cfg: NetworkConfig = NET) -> RecurrentQNet:
    env = HanabiVecEnv(cfg, 1, seed=0)
    torch.manual_seed(seed)
    net = RecurrentQNet(env.obs_dim, env.num_actions, env.hand_size, net_cfg).eval()
    env.close()
    return net


def test_deck_seeds_are_the_envs():
    for seed, n in ((0, 1), (7, 5), (2**32 - 1, 3)):
        np.testing.assert_array_equal(deck_seeds(seed, n), HanabiVecEnv(LONG, n, seed).game_seeds)


@pytest.mark.parametrize("cfg", [HanabiConfig(), SMALL, dataclasses.replace(LONG, hide_last_action=True),
                                 HanabiConfig(colors=1, ranks=2, hand_size=1)],
                         ids=["full", "small-hidden", "long-hidden", "tiny"])
def test_agent_view_and_dict_match_env_and_rl_env(cfg):
    """Along random games: our agent's view is the training env's, bit for bit, for both
    seats; the HLE agent's dict is what rl_env itself builds."""
    env = HanabiVecEnv(dataclasses.replace(cfg, backend="python"), 2, seed=11)
    out = env.reset()
    games = [PartnerGame(cfg, int(s)) for s in env.game_seeds]
    rng = np.random.default_rng(0)
    ended = 0
    for _ in range(120):
        for g, game in enumerate(games):
            for seat in (0, 1):
                obs, legal = game.agent_view(seat)
                np.testing.assert_array_equal(obs, out.obs[g, seat])
                np.testing.assert_array_equal(legal, out.legal[g, seat])
                mine = game.observation_dict(seat)
                ref = game.rl._extract_dict_from_backend(seat, game.state.observation(seat))
                assert str(mine.pop("pyhanabi")) == str(ref.pop("pyhanabi"))
                assert list(mine) == list(ref) and mine == ref
        actions = np.argmax(rng.random(out.legal.shape) * out.legal, axis=-1)   # [2, 2]
        out = env.step(actions)
        for g, game in enumerate(games):
            game.apply(int(actions[g, game.cur_player]))
            assert game.done == bool(out.done[g])
            if game.done:
                assert (game.score, game.bombed) == (int(out.score[g]), bool(out.bombed[g]))
                game.reset()          # the env's slot deals its next game from the same generator
                ended += 1
    assert ended >= 2


def plain_rl_env_games(cfg: HanabiConfig, net: RecurrentQNet, partner: type, agent_seat: int,
                       games: int, batch: int, seed: int) -> list[tuple[list[int], int, bool]]:
    """(moves, score, bombed) per game: rl_env's reset / step, one game at a time; our network
    steps on rl_env's ``vectorized`` bits at every move (last action zeroed if hidden)."""
    layout = PartnerGame(cfg, 0).layout
    assert isinstance(layout, EncodingLayout)
    out = []
    for k, start in enumerate(range(0, games, batch)):
        n = min(batch, games - start)
        random.seed(seed * 1000 + k)    # RandomAgent draws from Python's random
        agent = partner({"information_tokens": cfg.max_information_tokens})
        for s in deck_seeds(seed * 1000 + k, n):
            env = rl_env.HanabiEnv({"players": 2, "colors": cfg.colors, "ranks": cfg.ranks,
                                    "hand_size": cfg.hand_size, "random_start_player": False,
                                    "max_information_tokens": cfg.max_information_tokens,
                                    "max_life_tokens": cfg.max_life_tokens, "observation_type": 1,
                                    "seed": int(s)})
            obs = env.reset()
            state = net.initial_state(1)
            moves: list[int] = []
            done = False
            while not done:
                mine = obs["player_observations"][agent_seat]
                bits = torch.tensor(mine["vectorized"], dtype=torch.float32)
                if cfg.hide_last_action:
                    bits[layout.last_action] = 0.0
                legal = torch.zeros(env.num_moves() + 1, dtype=torch.bool)
                if obs["current_player"] == agent_seat:
                    legal[mine["legal_moves_as_int"]] = True
                else:
                    legal[-1] = True
                q, state = net.step(bits[None], legal[None], state)
                if obs["current_player"] == agent_seat:
                    uid = int(q[0].masked_fill(~legal, float("-inf")).argmax())
                    action: dict | int = uid
                else:
                    theirs = obs["player_observations"][1 - agent_seat]
                    action = agent.act(theirs)
                    uid = theirs["legal_moves_as_int"][theirs["legal_moves"].index(action)]
                moves.append(uid)
                obs, _, done, _ = env.step(action)
            out.append((moves, int(env.state.score()),
                        env.state.life_tokens() == 0))
    return out


@pytest.mark.parametrize("partner,games,batch", [("hle-simple", 7, 4), ("hle-random", 3, 1)])
def test_partner_games_match_plain_rl_env_loop_move_for_move(partner, games, batch):
    # RandomAgent draws from one stream per chunk in the order games move; with one game a
    # chunk that is the plain loop's order
    cls = {"hle-simple": SimpleAgent, "hle-random": RandomAgent}[partner]
    for cfg in (LONG, SMALL):
        net = random_net(cfg, 3)
        res = play_with_partner(cfg, {5: NET}, {5: net.state_dict()}, partner, games, seed=4, batch=batch)
        assert sorted(res) == [(PARTNER_ID, 5), (5, PARTNER_ID)]
        lengths = []
        for seat, key in ((0, (5, PARTNER_ID)), (1, (PARTNER_ID, 5))):
            ref = plain_rl_env_games(cfg, net, cls, seat, games, batch, seed=4)
            r = res[key]
            for g, (moves, score, bombed) in enumerate(ref):
                assert r.moves[g, :len(moves)].tolist() == moves, (cfg, seat, g)
                assert (r.moves[g, len(moves):] == -1).all()
                assert (r.scores[g], r.bombed[g], r.lengths[g]) == (score, bombed, len(moves))
                lengths.append(len(moves))
        assert max(lengths) >= 8      # games long enough to mean something


def test_random_partner_leaves_python_random_alone():
    random.seed(123)
    expect = random.random()
    random.seed(123)
    play_with_partner(SMALL, {0: NET}, {0: random_net(SMALL, 0).state_dict()}, "hle-random", 2, 0)
    assert random.random() == expect


def test_simple_agent_needs_the_token_maximum():
    # rl_env's config names it max_information_tokens, SimpleAgent reads information_tokens
    # (default 8): without the translation it discards with all 3 tokens in hand, illegal.
    # a first deal where seat 1 holds no 1 to hint: SimpleAgent then discards or plays
    game = next(g for g in (PartnerGame(LONG, s) for s in range(100))
                if SimpleAgent({}).act(g.observation_dict(0))["action_type"] == "DISCARD")
    view = game.observation_dict(0)
    assert view["information_tokens"] == 3
    with pytest.raises(PartnerError, match="not legal"):
        game.uid_of(SimpleAgent({}).act(view), view)
    ok = partners.make_partner("hle-simple", LONG).act(view)
    assert ok == {"action_type": "PLAY", "card_index": 0}
    assert game.uid_of(ok, view) in view["legal_moves_as_int"]


def test_variants_rl_env_cannot_express():
    with pytest.raises(PartnerError, match="game: .*'signal'"):
        partners.check_variant(SignalGameConfig())

    @dataclasses.dataclass
    class Rainbow(HanabiConfig):
        rainbow_colour: bool = True
        """a variant setting HLE has not got"""

    with pytest.raises(PartnerError, match="env.rainbow_colour: a variant setting that rl_env cannot express"):
        partners.check_variant(Rainbow())
    with pytest.raises(PartnerError, match="--partner: expected one of hle-simple, hle-random"):
        partners.make_partner("hle-smart", LONG)
    partners.check_variant(dataclasses.replace(SMALL, other_play=True))   # a training device only


def test_partner_pair_is_the_plain_loop():
    pair = partners.play_partner_pair(SMALL, ("hle-simple", "hle-simple"), 5, seed=2, batch=2)
    for g, s in enumerate(np.concatenate([deck_seeds(2000, 2), deck_seeds(2001, 2), deck_seeds(2002, 1)])):
        env = rl_env.HanabiEnv({**partners.rl_env_config(SMALL), "seed": int(s)})
        agents = [SimpleAgent({"information_tokens": 4}) for _ in range(2)]
        obs, done, n = env.reset(), False, 0
        while not done:
            cur = obs["current_player"]
            obs, _, done, _ = env.step(agents[cur].act(obs["player_observations"][cur]))
            n += 1
        assert (pair.scores[g], pair.lengths[g]) == (env.state.score(), n)
    assert pair.seats == (PARTNER_ID, PARTNER_ID)


# ------------------------------------------------------------ the CLI

TINY = {"runtime": "serial", "env": {**dataclasses.asdict(SMALL), "other_play": True},
        "network": {"ff_hidden": 8, "lstm_hidden": 8, "lstm_layers": 1},
        "learner": {"batch_size": 4}, "xp_batch_size": 4, "flow": {"warmup_episodes": 16},
        "replay": {"capacity": 16}}


def test_cli_partner_end_to_end(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    a = write_run(tmp_path / "a", {**TINY, "population": {"n_members": 2, "train_br": False}})
    out = tmp_path / "out"
    code = evaluate.main(["--method", "m", str(a), "--games", "6", "--batch", "4",
                          "--seed", "1", "--out", str(out), "--partner", "hle-simple",
                          "--partner", "hle-random"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    # 2 agents: (2 SP + 2 XP pairings) x 6 games, and 2 agents x 2 seats x 2 partners x 6 games
    assert "72/72 games" in captured.err
    assert "PARTNER" in captured.out and "hle-random" in captured.out
    report = json.loads((out / "results.json").read_text())
    entry = report["methods"]["m"]["partners"]
    assert sorted(entry) == ["hle-random", "hle-simple"]
    # the same games as the library's, agent by agent
    from pbt.report import load_method
    m = load_method("m", [a], "auto")
    direct = play_with_partner(m.env, {i: ag.net_cfg for i, ag in enumerate(m.agents)},
                               {i: ag.weights for i, ag in enumerate(m.agents)}, "hle-simple", 6, 1, batch=4)
    for i, agent in enumerate(entry["hle-simple"]["agents"]):
        assert agent["label"] == m.agents[i].label
        assert agent["seat0"]["mean"] == pytest.approx(direct[(i, PARTNER_ID)].mean)
        assert agent["seat1"]["mean"] == pytest.approx(direct[(PARTNER_ID, i)].mean)
        both = np.concatenate([direct[(i, PARTNER_ID)].scores, direct[(PARTNER_ID, i)].scores])
        assert agent["both_seats"]["n_games"] == 12
        assert agent["both_seats"]["mean"] == pytest.approx(both.mean())
        assert agent["both_seats"]["bomb_rate"] == pytest.approx(
            np.concatenate([direct[(i, PARTNER_ID)].bombed, direct[(PARTNER_ID, i)].bombed]).mean())
    means = [ag["both_seats"]["mean"] for ag in entry["hle-simple"]["agents"]]
    summary = entry["hle-simple"]["summary"]
    assert summary["mean"] == pytest.approx(np.mean(means)) and summary["n_units"] == 2
    assert summary["se"] == pytest.approx(np.std(means, ddof=1) / np.sqrt(2))
    assert entry["hle-simple"]["partner_self_play"]["n_games"] == 6
    with (out / "table.csv").open() as fh:
        row = next(csv.DictReader(fh))
    assert float(row["hle_simple_mean"]) == pytest.approx(summary["mean"])
    assert row["hle_random_bomb_rate"] != "" and row["sp_mean"] != ""
    assert (out / "partners.png").read_bytes()[:4] == b"\x89PNG"


def test_partner_refuses_the_signalling_game_before_any_game():
    from pbt.report import EvaluateError, Method, check_partners
    with pytest.raises(EvaluateError, match=r"^--partner hle-simple: method 'sig': game: the HLE partners "
                                            r"play Hanabi through rl_env; this run plays 'signal'"):
        check_partners([Method("h", SMALL, []), Method("sig", SignalGameConfig(), [])], ["hle-simple"])
    check_partners([Method("sig", SignalGameConfig(), [])], [])   # no partner, no check
