"""launch/play.py driven through stdin: a scripted game, bad input, the end of input, bad args."""

from __future__ import annotations

import io
import json
import re

import pytest
from helpers import write_run

from launch import play
from pbt.partners import PartnerGame

TINY = {"runtime": "serial",
        "env": {"colors": 2, "ranks": 3, "hand_size": 3, "max_information_tokens": 4,
                "max_life_tokens": 2, "other_play": True, "hide_last_action": True},
        "network": {"ff_hidden": 8, "lstm_hidden": 8, "lstm_layers": 1},
        "learner": {"batch_size": 4}, "xp_batch_size": 4, "flow": {"warmup_episodes": 16},
        "replay": {"capacity": 16}, "population": {"n_members": 2, "train_br": True}}


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    return write_run(tmp_path_factory.mktemp("play") / "run", TINY)


def test_scripted_game(run, tmp_path, capsys):
    # bad answers first (a word, 0, out of range, blank), then always the first move listed
    script = "red\n0\n99\n\n" + "1\n" * 60
    path = tmp_path / "replay.json"
    code = play.main([str(run), "--seed", "3", "--replay", str(path)], stdin=io.StringIO(script))
    out = capsys.readouterr().out
    assert code == 0
    assert out.count("please type a number") == 4
    assert "the agent is br" in out and "game over: score" in out
    assert "fireworks: R0  Y0" in out and "discards:  (none)" in out and "agent's hand: 1:" in out
    assert "   1. " in out and "agent: " in out
    record = json.loads(path.read_text())
    assert (record["seed"], record["human_seat"], record["agent"]) == (3, 0, "br")
    assert record["env"]["other_play"] is False
    # the replay is the game: its moves are legal in turn on its deck and give its score
    assert play.replay_score(record) == (record["score"], record["bombed"])
    assert f"game over: score {record['score']} of 6" in out
    # every human move was the first legal move of its position
    game = PartnerGame(play.load_agent(str(run), "br")[0], record["deck_seed"])
    for m in record["moves"]:
        assert (m["player"] == "human") == (m["seat"] == 0)
        if m["player"] == "human":
            assert m["uid"] == game.legal_uids()[0]
        game.apply(m["uid"])
    assert [m["turn"] for m in record["moves"]] == list(range(1, len(record["moves"]) + 1))


def test_second_seat_and_a_member(run, tmp_path, capsys):
    path = tmp_path / "r.json"
    code = play.main([str(run), "--seat", "1", "--agent", "member1", "--replay", str(path)],
                     stdin=io.StringIO("2\n" * 60))
    out = capsys.readouterr().out
    assert code == 0 and "you are seat 1 (second)" in out and "the agent is member1" in out
    record = json.loads(path.read_text())
    assert record["moves"][0]["player"] == "agent" and record["moves"][0]["seat"] == 0
    assert play.replay_score(record) == (record["score"], record["bombed"])


def test_input_ends(run, capsys):
    code = play.main([str(run)], stdin=io.StringIO("nonsense\n"))
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and err == ["play.py: game abandoned (end of input or Ctrl-C), no replay written"]


def test_hint_words_name_the_touched_cards(run):
    from hanabi_learning_environment import pyhanabi

    hand = [pyhanabi.HanabiCard(0, 0), pyhanabi.HanabiCard(1, 0), pyhanabi.HanabiCard(0, 2)]
    red = pyhanabi.HanabiMove.get_reveal_color_move(1, 0)
    one = pyhanabi.HanabiMove.get_reveal_rank_move(1, 0)
    assert play.move_words(red, hand, "partner") == "hint red to partner: cards 1, 3"
    assert play.move_words(one, hand, "you", "your ") == "hint rank 1 to you: your cards 1, 2"
    assert play.move_words(pyhanabi.HanabiMove.get_play_move(1), hand, "x") == "play card 2"


@pytest.mark.parametrize("argv,match", [
    (["{tmp}/nowhere"], "nowhere: no such file or directory"),
    (["{run}", "--agent", "member7"], "--agent: .* has member0, member1, br; got 'member7'"),
])
def test_bad_arguments(run, tmp_path, capsys, argv, match):
    argv = [a.format(tmp=tmp_path, run=run) for a in argv]
    assert play.main(argv, stdin=io.StringIO("")) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("play.py: error: ")
    assert re.search(match, err[0])


def test_ctrl_c_ends_in_one_line(run, capsys):
    class Interrupted(io.StringIO):
        def readline(self, *args):   # what the terminal does on Ctrl-C at the prompt
            raise KeyboardInterrupt

    assert play.main([str(run)], stdin=Interrupted()) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["play.py: game abandoned (end of input or Ctrl-C), no replay written"]
