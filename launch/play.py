"""Play one game of Hanabi in the terminal with a trained agent.

Usage::

    python launch/play.py RUN [--agent auto|br|member0|...] [--seed S] [--seat 0|1] [--replay PATH]

RUN is a run directory or a checkpoint directory (as for ``launch/evaluate.py``). The agent
(``--agent``; ``auto``: the BR if the run trained one, else ``member0``) sits in the other seat
and plays greedily, seeing exactly what it saw in training (`pbt.partners.PartnerGame`; Other-Play
off). Seat 0 moves first. ``--seed`` picks the deck: the game is dealt like the first game of
``launch/evaluate.py``'s chunk ``--seed``.

Each of your turns shows the fireworks, the tokens, the deck, the discard pile, the agent's
hand (you see it; with what the agent knows of it) and what you know of your own hand (hinted
colour and rank, and which colours and ranks each card can still be), then numbers your legal
moves in words; type a number. Bad input asks again. The agent's move is named after it plays.
At the end: the score, and a replay (seed, deck seed, every move) written as JSON to
``--replay`` (default ``replays/play-<run>-<agent>-seed<S>-<time>.json``).

Exit status: 0 after a finished game, 1 when the input ends or is interrupted (Ctrl-C / EOF:
one line, no replay), 2 for bad arguments (one line).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Any, Callable, Sequence, TextIO

if __package__ in (None, ""):  # run as a script: make the repo importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import torch  # noqa: E402
from hanabi_learning_environment import pyhanabi  # noqa: E402

from agents.r2d2 import ExplorationConfig, RecurrentQNet  # noqa: E402
from envs.hanabi import HanabiConfig  # noqa: E402
from pbt.base.config import to_dict  # noqa: E402
from pbt.checkpoint import CheckpointError  # noqa: E402
from pbt.evaluation import MAX_SEED  # noqa: E402
from pbt.partners import PartnerError, PartnerGame, check_variant, deck_seeds  # noqa: E402
from pbt.policies import BatchedPolicies  # noqa: E402
from pbt.report import Agent, EvaluateError, load_run, one_line  # noqa: E402

COLOUR_NAMES = {"R": "red", "Y": "yellow", "G": "green", "W": "white", "B": "blue"}
_MOVE = pyhanabi.HanabiMoveType


class PlayError(Exception):
    """Bad arguments (one line)."""


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="play.py", description=__doc__.splitlines()[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run", help="run directory or checkpoint directory")
    p.add_argument("--agent", default="auto",
                   help="br, member0, member1, ... (default auto: the BR if trained, else member0)")
    p.add_argument("--seed", type=int, default=0, help=f"deck seed, 0..{MAX_SEED} (default 0)")
    p.add_argument("--seat", type=int, choices=(0, 1), default=0,
                   help="your seat; seat 0 moves first (default 0)")
    p.add_argument("--replay", default=None, help="where to write the replay JSON")
    args = p.parse_args(argv)
    if not 0 <= args.seed <= MAX_SEED:
        p.error(f"--seed: must be in [0, {MAX_SEED}], got {args.seed}")
    return args


def load_agent(run: str, name: str) -> tuple[HanabiConfig, Agent]:
    """The run's variant and the agent `name` (auto, br, memberK)."""
    ckpt, env, members = load_run(run, "members")
    try:
        _, _, brs = load_run(run, "br")
    except EvaluateError:
        brs = []
    agents = {a.label: a for a in members + brs}
    if name == "auto":
        name = "br" if brs else members[0].label
    if name not in agents:
        raise PlayError(f"--agent: {ckpt} has {', '.join(agents)}; got {name!r}")
    try:
        check_variant(env)
    except PartnerError as err:
        raise PlayError(f"{run}: {one_line(err)}") from None
    assert isinstance(env, HanabiConfig)
    return env, agents[name]


# ------------------------------------------------------------------ words


def card_name(card: pyhanabi.HanabiCard) -> str:
    return str(card)   # "R1"; "XX" for a card the observer cannot see


def colour_word(index: int) -> str:
    return COLOUR_NAMES[pyhanabi.COLOR_CHAR[index]]


def knowledge_text(know: pyhanabi.HanabiCardKnowledge, colors: int, ranks: int) -> str:
    """What a player knows of one of its cards: e.g. ``R?`` (hinted red) with the colours and
    ranks still possible when hints ruled some out: ``R? (rank 2/3)``."""
    c, r = know.color(), know.rank()
    text = (pyhanabi.COLOR_CHAR[c] if c is not None else "?") + (str(r + 1) if r is not None else "?")
    could = []
    if c is None:
        cs = [pyhanabi.COLOR_CHAR[i] for i in range(colors) if know.color_plausible(i)]
        if len(cs) < colors:
            could.append("colour " + "/".join(cs))
    if r is None:
        rs = [str(i + 1) for i in range(ranks) if know.rank_plausible(i)]
        if len(rs) < ranks:
            could.append("rank " + "/".join(rs))
    return text + (f" ({', '.join(could)})" if could else "")


def touched(hand: list[pyhanabi.HanabiCard], move: pyhanabi.HanabiMove) -> list[int]:
    """1-based slots of `hand` a hint touches."""
    if move.type() == _MOVE.REVEAL_COLOR:
        return [i + 1 for i, c in enumerate(hand) if c.color() == move.color()]
    return [i + 1 for i, c in enumerate(hand) if c.rank() == move.rank()]


def move_words(move: pyhanabi.HanabiMove, target_hand: list[pyhanabi.HanabiCard], target: str,
               owner: str = "") -> str:
    """A move in words: "play card 2", "hint red to partner: cards 1, 3" (`owner` "your ":
    "hint red to you: your cards 1, 3")."""
    t = move.type()
    if t == _MOVE.PLAY:
        return f"play card {move.card_index() + 1}"
    if t == _MOVE.DISCARD:
        return f"discard card {move.card_index() + 1}"
    what = colour_word(move.color()) if t == _MOVE.REVEAL_COLOR else f"rank {move.rank() + 1}"
    slots = touched(target_hand, move)
    plural = "s" if len(slots) > 1 else ""
    return f"hint {what} to {target}: {owner}card{plural} {', '.join(map(str, slots))}"


# ------------------------------------------------------------------ the game


class Session:
    """One game: you in `seat`, the agent in the other; `say` prints, `ask` reads one line."""

    def __init__(self, env_cfg: HanabiConfig, agent: Agent, seed: int, seat: int,
                 say: Callable[[str], None], ask: Callable[[str], str]):
        self.cfg, self.agent, self.seed, self.seat = env_cfg, agent, seed, seat
        self.deck_seed = int(deck_seeds(seed, 1)[0])
        self.game = PartnerGame(env_cfg, self.deck_seed)
        self.say, self.ask = say, ask
        net = RecurrentQNet(self.game.obs_dim, self.game.num_actions, self.game.layout.hand_size,
                            agent.net_cfg)
        net.load_state_dict(agent.weights)
        self.policy = BatchedPolicies({0: net}, 1, ExplorationConfig(mode="greedy"), 0, "cpu")
        self.policy.assign(slice(None), 0)
        self.moves: list[dict[str, Any]] = []

    def hands(self) -> list[list[pyhanabi.HanabiCard]]:
        return self.state.player_hands()

    @property
    def state(self) -> pyhanabi.HanabiState:
        return self.game.state

    def show(self) -> None:
        st, lay = self.state, self.game.layout
        C, R = lay.num_colors, lay.num_ranks
        fw = st.fireworks()
        self.say("")
        self.say(f"--- turn {len(self.moves) + 1} | deck {st.deck_size()} | hint tokens "
                 f"{st.information_tokens()}/{lay.max_information_tokens} | life tokens "
                 f"{st.life_tokens()}/{lay.max_life_tokens} | score {st.score()}")
        self.say("fireworks: " + "  ".join(f"{pyhanabi.COLOR_CHAR[c]}{fw[c]}" for c in range(C)))
        pile = [card_name(c) for c in st.discard_pile()]
        self.say("discards:  " + (" ".join(sorted(pile)) if pile else "(none)"))
        me = st.observation(self.seat)
        know = me.card_knowledge()          # [0]: mine, [1]: the agent's (relative to me)
        theirs = self.hands()[1 - self.seat]
        self.say("agent's hand: " + "  ".join(
            f"{i + 1}:{card_name(c)} [knows {knowledge_text(k, C, R)}]"
            for i, (c, k) in enumerate(zip(theirs, know[1], strict=True))))
        self.say("your hand:    " + "  ".join(
            f"{i + 1}:{knowledge_text(k, C, R)}" for i, k in enumerate(know[0])))

    def agent_move(self) -> int:
        obs, legal = self.game.agent_view(1 - self.seat)
        action, _ = self.policy.act(obs[None], legal[None])
        return int(action[0])

    def human_move(self) -> int:
        uids = self.game.legal_uids()
        theirs = self.hands()[1 - self.seat]
        words = [move_words(self.game._moves[u], theirs, "partner") for u in uids]
        self.say("your moves:")
        for i, w in enumerate(words):
            self.say(f"  {i + 1:2d}. {w}")
        while True:
            line = self.ask(f"your move [1-{len(uids)}]: ").strip()
            if line.isdigit() and 1 <= int(line) <= len(uids):
                return uids[int(line) - 1]
            self.say(f"please type a number from 1 to {len(uids)} (got {line!r})")

    def outcome(self, uid: int, who: str) -> str:
        """Apply `uid` for the acting seat and say what happened, from your point of view."""
        st, seat = self.state, self.game.cur_player
        move = self.game._moves[uid]
        hands = self.hands()
        before_lives = st.life_tokens()
        t = move.type()
        if t in (_MOVE.PLAY, _MOVE.DISCARD):
            card = hands[seat][move.card_index()]
            self.game.apply(uid)
            if t == _MOVE.DISCARD:
                text = f"discard card {move.card_index() + 1}: {card_name(card)}"
            elif self.state.life_tokens() < before_lives or (self.done and self.game.bombed):
                text = f"play card {move.card_index() + 1}: {card_name(card)}, misplayed: a life token lost"
            else:
                text = f"play card {move.card_index() + 1}: {card_name(card)}, played"
        else:
            text = (move_words(move, hands[1 - seat], "you", "your ") if who == "agent"
                    else move_words(move, hands[1 - seat], "partner"))
            self.game.apply(uid)
        self.moves.append({"turn": len(self.moves) + 1, "seat": seat, "player": who, "uid": uid,
                           "move": text})
        return text

    @property
    def done(self) -> bool:
        return self.game.done

    def play(self) -> dict[str, Any]:
        lay = self.game.layout
        self.say(f"Hanabi, {lay.num_colors} colours x {lay.num_ranks} ranks, {lay.hand_size} cards "
                 f"each; you are seat {self.seat} ({'first' if self.seat == 0 else 'second'}), "
                 f"the agent is {self.agent.label} ({self.agent.checkpoint})")
        while not self.done:
            agent_uid = self.agent_move()   # the agent observes every move, as in training
            if self.game.cur_player == self.seat:
                self.show()
                text = self.outcome(self.human_move(), "human")
                self.say(f"you: {text}")
            else:
                self.say(f"agent: {self.outcome(agent_uid, 'agent')}")
        score, bombed = self.game.score, self.game.bombed
        self.say("")
        self.say(f"game over: score {score} of {lay.num_colors * lay.num_ranks}"
                 + (" (the last life token was lost)" if bombed else ""))
        return {"run": str(self.agent.checkpoint), "agent": self.agent.label, "seed": self.seed,
                "deck_seed": self.deck_seed, "human_seat": self.seat,
                "env": to_dict(dataclasses.replace(self.cfg, other_play=False)),
                "moves": self.moves, "score": score, "bombed": bool(bombed)}


def replay_path(args: argparse.Namespace, agent: Agent) -> Path:
    if args.replay:
        return Path(args.replay)
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    run = Path(args.run).resolve().name or "run"
    return Path("replays") / f"play-{run}-{agent.label}-seed{args.seed}-{stamp}.json"


def main(argv: Sequence[str] | None = None, stdin: TextIO | None = None) -> int:
    args = parse_args(argv)
    try:
        env, agent = load_agent(args.run, args.agent)
    except (PlayError, EvaluateError, CheckpointError) as err:
        print(f"play.py: error: {one_line(err)}", file=sys.stderr)
        return 2
    torch.set_num_threads(1)
    stream = stdin if stdin is not None else sys.stdin

    def ask(prompt: str) -> str:
        print(prompt, end="", flush=True)
        line = stream.readline()
        if not line:
            raise EOFError
        if stream is not sys.stdin or not sys.stdin.isatty():
            print(line.rstrip("\n"))   # echo piped input, so a transcript reads like a session
        return line

    session = Session(env, agent, args.seed, args.seat, print, ask)
    try:
        record = session.play()
    except (EOFError, KeyboardInterrupt):
        print("")
        print("play.py: game abandoned (end of input or Ctrl-C), no replay written", file=sys.stderr)
        return 1
    path = replay_path(args, agent)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(record, indent=1) + "\n")
    except OSError as err:
        print(f"play.py: error: cannot write the replay to {path}: {one_line(err)}", file=sys.stderr)
        return 2
    print(f"replay: {path}")
    return 0


def replay_score(record: dict[str, Any]) -> tuple[int, bool]:
    """Re-apply a replay's moves on its deck: (score, bombed), for checking a replay."""
    cfg = HanabiConfig(**{k: v for k, v in record["env"].items()})
    game = PartnerGame(cfg, int(record["deck_seed"]))
    for m in record["moves"]:
        if m["uid"] not in game.legal_uids() or game.cur_player != m["seat"]:
            raise ValueError(f"replay: move {m['turn']} ({m['move']}) is not legal there")
        game.apply(int(m["uid"]))
    return game.score, game.bombed


if __name__ == "__main__":
    try:
        sys.exit(main())
    except KeyboardInterrupt:   # during start-up, before the game's own handler
        print("\nplay.py: interrupted", file=sys.stderr)
        sys.exit(1)
