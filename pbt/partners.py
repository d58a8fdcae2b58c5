"""Partners from outside the population: HLE's own agents, played against ours, Ray-free.

`hanabi-learning-environment` ships two agents, `SimpleAgent` (hint a playable card, play a
hinted card, else discard the oldest) and `RandomAgent` (a uniformly random legal move). They
act on `rl_env`'s observation dicts; our agents act on the canonical bit encoding that
`envs.hanabi.HanabiVecEnv` gave them in training. `PartnerGame` holds one pyhanabi game (inside
one `rl_env.HanabiEnv`) and gives each side what it expects:

- our agent: ``agent_view(seat)`` -> (obs [D] uint8, legal [A] bool), HLE's canonical encoding
  of the seat's observation in true colours (Other-Play is off at evaluation) with the
  last-action section zeroed when the run's variant hid it, and the legal mask with the no-op
  (index ``num_moves``) as the only move of the seat that is not acting; exactly what the env
  gives that seat for the same state (tests/test_partners.py compares them bit by bit);
- the HLE agent: ``observation_dict(seat)``, the dict `rl_env.HanabiEnv` builds for that seat
  (made by rl_env's own code, so an agent written for rl_env sees what it always sees; the
  dict's ``vectorized`` entry is rl_env's, last action included).

`play_with_partner` plays greedy games of each of our agents with one HLE agent, in both seat
orders, batched over games the way `pbt.evaluation.Evaluator` batches them: one
`pbt.policies.BatchedPolicies` slot per game, stepped at every move of the game, its own and
the partner's, as in training (the non-acting seat observes and plays the no-op). Chunk k of
``batch`` games is dealt from the decks of `play_pairs`'s chunk k (`deck_seeds`), so partner
games and SP games start from the same deals. Results are `PairResult`s keyed like
`play_pairs`'s, with `PARTNER_ID` for the HLE agent: ``(pid, PARTNER_ID)`` is our agent in
seat 0.

Only Hanabi variants that `rl_env` can play are accepted (`rl_env_config`): the signalling game
or a setting with no rl_env equivalent is a `PartnerError` naming the key.
"""

from __future__ import annotations

import dataclasses
import io
import math
import random
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import torch
from hanabi_learning_environment import pyhanabi, rl_env
from hanabi_learning_environment.agents.random_agent import RandomAgent
from hanabi_learning_environment.agents.simple_agent import SimpleAgent

from agents.r2d2 import ExplorationConfig, NetworkConfig, RecurrentQNet
from envs.factory import EnvConfig, game_name
from envs.hanabi import HanabiConfig, hle_params
from envs.hanabi_layout import EncodingLayout
from pbt.analysis import ScoreStats, score_stats
from pbt.evaluation import MAX_SEED, PairResult
from pbt.policies import BatchedPolicies, acting_device

PARTNERS: dict[str, type] = {"hle-simple": SimpleAgent, "hle-random": RandomAgent}
"""Partner name (``launch/evaluate.py --partner``) -> its HLE agent class."""
PARTNER_ID = -1
"""The HLE partner's policy id in `PairResult.seats` and the results' keys."""

# HanabiConfig fields that are HLE game parameters (hle_params passes them to rl_env), and
# fields that only shape what our agent sees or how our env runs (the partner's game is the
# same game either way). Any other field is a setting rl_env cannot be told about.
_GAME_FIELDS = ("colors", "ranks", "hand_size", "max_information_tokens", "max_life_tokens", "players")
_OUR_SIDE_FIELDS = ("other_play", "hide_last_action", "backend")
_ASCII_ZERO = 48
_BIT_VALUES = bytes.maketrans(b"01", b"\x00\x01")   # ASCII '0' / '1' -> byte 0 / 1


class PartnerError(ValueError):
    """A partner cannot play this game or variant (one line naming the key)."""


def rl_env_config(env_cfg: EnvConfig, deck_seed: int | None = None) -> dict[str, Any]:
    """The `rl_env.HanabiEnv` config of a Hanabi variant (``seed``: the deck seed, when given).

    Raises `PartnerError` for the signalling game or a variant setting rl_env cannot express.
    """
    if game_name(env_cfg) != "hanabi" or not isinstance(env_cfg, HanabiConfig):
        raise PartnerError(f"game: the HLE partners play Hanabi through rl_env; this run plays "
                           f"{game_name(env_cfg)!r}, which rl_env cannot express")
    for f in dataclasses.fields(env_cfg):
        if f.name not in _GAME_FIELDS + _OUR_SIDE_FIELDS:
            raise PartnerError(f"env.{f.name}: a variant setting that rl_env cannot express (the HLE "
                               f"partners know only {', '.join(_GAME_FIELDS)})")
    cfg: dict[str, Any] = dict(hle_params(env_cfg))
    cfg["observation_type"] = int(cfg["observation_type"])
    if deck_seed is not None:
        cfg["seed"] = int(deck_seed)
    return cfg


def check_variant(env_cfg: EnvConfig) -> None:
    """Raise `PartnerError` unless rl_env builds exactly this variant (the parameters read back
    from the game it makes)."""
    cfg = rl_env_config(env_cfg)
    assert isinstance(env_cfg, HanabiConfig)  # rl_env_config refused anything else
    game = pyhanabi.HanabiGame(cfg)
    got = {"players": game.num_players(), "colors": game.num_colors(), "ranks": game.num_ranks(),
           "hand_size": game.hand_size(), "max_information_tokens": game.max_information_tokens(),
           "max_life_tokens": game.max_life_tokens()}
    for key, value in got.items():
        if value != getattr(env_cfg, key):
            raise PartnerError(f"env.{key}: rl_env builds {value}, the run's variant has "
                               f"{getattr(env_cfg, key)}")


def make_partner(name: str, env_cfg: HanabiConfig) -> Any:
    """A fresh HLE agent for `name` (a key of `PARTNERS`) on this variant."""
    if name not in PARTNERS:
        raise PartnerError(f"--partner: expected one of {', '.join(PARTNERS)}, got {name!r}")
    cfg = rl_env_config(env_cfg)
    # SimpleAgent reads the token maximum under 'information_tokens' (8 when absent), not
    # rl_env's 'max_information_tokens': without it, a variant with fewer tokens would make
    # it discard with every token in hand, an illegal move.
    cfg["information_tokens"] = env_cfg.max_information_tokens
    return PARTNERS[name](cfg)


def deck_seeds(seed: int, n: int) -> np.ndarray:
    """[n] int64: the HLE deck seeds of the n games of ``HanabiVecEnv(cfg, n, seed)`` (its
    ``game_seeds``), so a partner game deals what the env's game in that slot deals."""
    game_seq, _ = np.random.SeedSequence(int(seed)).spawn(2)
    return (game_seq.generate_state(int(n), np.uint32) >> 1).astype(np.int64)


def _variant_of(game: pyhanabi.HanabiGame) -> tuple[int, ...]:
    """A game's parameters (its deck seed left out)."""
    return (game.num_players(), game.num_colors(), game.num_ranks(), game.hand_size(),
            game.max_information_tokens(), game.max_life_tokens(), game.max_moves())


class PartnerGame:
    """One two-player game of a Hanabi variant, seen by our agent and by an HLE agent.

    Holds one `rl_env.HanabiEnv` (one pyhanabi game, seeded `deck_seed`; each `reset` deals the
    next deck of that game's generator). Seat 0 moves first. Moves are HLE move uids, which
    are our agents' action indices in the true colour frame (`HanabiVecEnv.move_names`).
    """

    def __init__(self, env_cfg: HanabiConfig, deck_seed: int, like: PartnerGame | None = None):
        """`like`: a game of the same variant whose move tables this one shares (they depend
        only on the variant; building them is most of a new game's cost)."""
        self.rl = rl_env.HanabiEnv(rl_env_config(env_cfg, deck_seed))
        self.game: pyhanabi.HanabiGame = self.rl.game
        g = self.game
        R = g.num_ranks()
        self.layout = EncodingLayout(
            num_players=2, num_colors=g.num_colors(), num_ranks=R, hand_size=g.hand_size(),
            max_information_tokens=g.max_information_tokens(), max_life_tokens=g.max_life_tokens(),
            rank_counts=tuple(g.num_cards(0, r) for r in range(R)))
        self.hide_last_action = bool(env_cfg.hide_last_action)
        self.num_moves = g.max_moves()
        self.noop = self.num_moves
        self.num_actions = self.num_moves + 1
        self.obs_dim = self.layout.dim
        self._encoder = self.rl.observation_encoder
        self._moves: list[pyhanabi.HanabiMove]
        self._c_moves: list[Any]
        self._move_dicts: list[dict[str, Any]]
        if like is not None and _variant_of(like.game) == _variant_of(g):
            self._moves, self._c_moves, self._move_dicts = like._moves, like._c_moves, like._move_dicts
        else:
            self._moves = [g.get_move(u) for u in range(self.num_moves)]   # keeps the C moves alive
            self._c_moves = [m.c_move for m in self._moves]
            self._move_dicts = [m.to_dict() for m in self._moves]  # rl_env's dict of each uid
        self._card = pyhanabi.ffi.new("pyhanabi_card_t*")
        self._knowledge = pyhanabi.ffi.new("pyhanabi_card_knowledge_t*")
        # rl_env's colour letters by HLE colour index; index -1 (a card one cannot see) is None
        self._chars: dict[int, str | None] = {-1: None, **dict(enumerate(pyhanabi.COLOR_CHAR))}
        self.reset()

    @property
    def state(self) -> pyhanabi.HanabiState:
        return self.rl.state

    def reset(self) -> None:
        """Deal a new game (the rl_env's state; no observation dicts are built)."""
        self.rl.state = self.game.new_initial_state()
        while self.rl.state.cur_player() == pyhanabi.CHANCE_PLAYER_ID:
            self.rl.state.deal_random_card()

    @property
    def cur_player(self) -> int:
        return int(self.state.cur_player())

    @property
    def done(self) -> bool:
        return bool(self.state.is_terminal())

    @property
    def score(self) -> int:
        return int(self.state.score())

    @property
    def bombed(self) -> bool:
        """The game ended by losing the last life token."""
        return self.state.end_of_game_status() == pyhanabi.HanabiEndOfGameType.OUT_OF_LIFE_TOKENS

    def legal_uids(self) -> list[int]:
        """HLE move uids legal for the acting seat, ascending (HLE's own order)."""
        st, legal = self.state._state, pyhanabi.lib.MoveIsLegal
        return [u for u, m in enumerate(self._c_moves) if legal(st, m)]

    def agent_view(self, seat: int) -> tuple[np.ndarray, np.ndarray]:
        """(obs [D] uint8 0/1, legal [A] bool) of `seat`, as `HanabiVecEnv` gives them."""
        ob = self.state.observation(seat)
        text = pyhanabi.lib.EncodeObservation(self._encoder._encoder, ob.observation())
        try:
            raw = pyhanabi.ffi.string(text)      # b"0,1,...": bit j is byte 2j
        finally:
            pyhanabi.lib.DeleteString(text)
        obs = np.frombuffer(raw, dtype=np.uint8)[::2] - np.uint8(_ASCII_ZERO)   # [D]
        if obs.shape[0] != self.obs_dim:
            raise RuntimeError(f"PartnerGame: HLE encoding has {obs.shape[0]} bits, the layout "
                               f"{self.obs_dim}")
        if self.hide_last_action:
            obs[self.layout.last_action] = 0
        legal = np.zeros(self.num_actions, dtype=bool)
        if self.cur_player == seat:
            legal[self.legal_uids()] = True
        else:
            legal[self.noop] = True
        return obs, legal

    def observation_dict(self, seat: int) -> dict[str, Any]:
        """rl_env's observation dict of `seat`: what ``HanabiEnv.step`` returns in
        ``player_observations[seat]``, key for key and value for value.

        Made here with direct pyhanabi calls: rl_env's own builder
        (``HanabiEnv._extract_dict_from_backend``, the reference in tests/test_partners.py)
        takes about 1 ms a dict, most of a partner game's time, mostly in turning the bit
        string into a list and in wrapping every legal move and card in Python objects."""
        lib, state = pyhanabi.lib, self.state
        ob = state.observation(seat)
        c = ob.observation()
        offset = lib.ObsCurPlayerOffset(c)
        uids = self.legal_uids() if offset == 0 else []
        card, know = self._card, self._knowledge
        hands, knowledge = [], []
        chars = self._chars
        for pid in range(lib.ObsNumPlayers(c)):
            hand, hints = [], []
            for i in range(lib.ObsGetHandSize(c, pid)):
                lib.ObsGetHandCard(c, pid, i, card)
                hand.append({"color": chars[card.color], "rank": card.rank})
                lib.ObsGetHandCardKnowledge(c, pid, i, know)
                hints.append({"color": chars[lib.KnownColor(know)] if lib.ColorWasHinted(know) else None,
                              "rank": lib.KnownRank(know) if lib.RankWasHinted(know) else None})
            hands.append(hand)
            knowledge.append(hints)
        discards = []
        for i in range(lib.ObsDiscardPileSize(c)):
            lib.ObsGetDiscard(c, i, card)
            discards.append({"color": chars[card.color], "rank": card.rank})
        st = state._state
        text = lib.EncodeObservation(self._encoder._encoder, c)
        try:
            bits = list(pyhanabi.ffi.string(text)[::2].translate(_BIT_VALUES))
        finally:
            lib.DeleteString(text)
        return {
            "current_player": lib.StateCurPlayer(st),
            "current_player_offset": offset,
            "life_tokens": lib.ObsLifeTokens(c),
            "information_tokens": lib.ObsInformationTokens(c),
            "num_players": lib.ObsNumPlayers(c),
            "deck_size": lib.ObsDeckSize(c),
            "fireworks": {chars[k]: lib.StateFireworks(st, k) for k in range(self.layout.num_colors)},
            "legal_moves": [dict(self._move_dicts[u]) for u in uids],
            "legal_moves_as_int": uids,
            "observed_hands": hands,
            "discard_pile": discards,
            "card_knowledge": knowledge,
            "vectorized": bits,
            "pyhanabi": ob,
        }

    def uid_of(self, action: Any, observation: Mapping[str, Any]) -> int:
        """The uid of an HLE agent's move (an rl_env action dict or a uid) given the
        `observation_dict` it acted on; `PartnerError` if the move is not legal there."""
        legal = observation["legal_moves_as_int"]
        if isinstance(action, dict):
            for move, uid in zip(observation["legal_moves"], legal, strict=True):
                if move == action:
                    return int(uid)
        elif isinstance(action, (int, np.integer)) and int(action) in legal:
            return int(action)
        raise PartnerError(f"partner move {action!r} is not legal here; legal: "
                           f"{observation['legal_moves']}")

    def apply(self, uid: int) -> None:
        """Apply the acting seat's move `uid` and deal the card it draws."""
        self.state.apply_move(self._moves[int(uid)])
        while self.state.cur_player() == pyhanabi.CHANCE_PLAYER_ID:
            self.state.deal_random_card()


class _SeededRandom:
    """Python's global `random` (which RandomAgent draws from) seeded for a block, then put
    back as it was, so evaluation games are reproducible and leave no trace."""

    def __init__(self, seed: int):
        self.seed = int(seed)
        self._saved: Any = None

    def __enter__(self) -> None:
        self._saved = random.getstate()
        random.seed(self.seed)

    def __exit__(self, *exc: Any) -> None:
        random.setstate(self._saved)


def _play_chunk(env_cfg: HanabiConfig, net: RecurrentQNet, partner: str, agent_seat: int,
                n: int, chunk_seed: int, device: torch.device, max_moves: int
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """n games of one agent in `agent_seat` with the partner: (scores, lengths, moves, bombed)."""
    seeds = deck_seeds(chunk_seed, n)
    first = PartnerGame(env_cfg, int(seeds[0]))
    games = [first] + [PartnerGame(env_cfg, int(s), like=first) for s in seeds[1:]]
    D, A, noop = games[0].obs_dim, games[0].num_actions, games[0].noop
    hle = make_partner(partner, env_cfg)
    # torch's generator is never drawn from: greedy moves are not sampled
    policies = BatchedPolicies({0: net}, n, ExplorationConfig(mode="greedy"), chunk_seed, device)
    policies.assign(slice(None), 0)
    obs = np.zeros((n, D), np.uint8)                 # [n, D]
    legal = np.zeros((n, A), bool)                   # [n, A]
    scores = np.zeros(n, np.int64)
    lengths = np.zeros(n, np.int64)
    bombed = np.zeros(n, bool)
    moves = np.full((n, max_moves), -1, np.int16)
    running = list(range(n))
    with _SeededRandom(chunk_seed):
        for step in range(max_moves):
            for g in running:
                obs[g], legal[g] = games[g].agent_view(agent_seat)
            actions, _ = policies.act(obs, legal)   # every slot steps, finished ones too
            still = []
            for g in running:
                game = games[g]
                if game.cur_player == agent_seat:
                    uid = int(actions[g])
                else:
                    view = game.observation_dict(1 - agent_seat)
                    uid = game.uid_of(hle.act(view), view)
                moves[g, step] = uid
                game.apply(uid)
                if game.done:
                    scores[g], bombed[g], lengths[g] = game.score, game.bombed, step + 1
                    obs[g] = 0                      # a finished slot idles on the no-op
                    legal[g] = False
                    legal[g, noop] = True
                else:
                    still.append(g)
            running = still
            if not running:
                return scores, lengths, moves[:, :int(lengths.max())], bombed
    raise RuntimeError(f"play_with_partner: {len(running)} games still running after {max_moves} moves")


def play_with_partner(env_cfg: EnvConfig, net_cfgs: Mapping[int, NetworkConfig],
                      weights: Mapping[int, Any], partner: str, games: int, seed: int,
                      batch: int = 256, progress: Callable[[int, int], None] | None = None,
                      device: str | torch.device = "cpu", max_moves: int = 500
                      ) -> dict[tuple[int, int], PairResult]:
    """`games` greedy games of every policy in `weights` with the HLE agent `partner`, in each
    seat order: keys ``(pid, PARTNER_ID)`` (ours in seat 0) and ``(PARTNER_ID, pid)``.

    Chunks of at most `batch` games; chunk k deals from ``deck_seeds(seed * 1000 + k)``, as
    `play_pairs` does, and seeds RandomAgent's draws. `progress(done, total)` after each chunk.
    """
    if games < 1 or batch < 1:
        raise ValueError(f"play_with_partner: games and batch must be >= 1, got {games}, {batch}")
    if not 0 <= seed <= MAX_SEED:
        raise ValueError(f"play_with_partner: seed must be in [0, {MAX_SEED}], got {seed}")
    check_variant(env_cfg)
    assert isinstance(env_cfg, HanabiConfig)
    if partner not in PARTNERS:
        raise PartnerError(f"--partner: expected one of {', '.join(PARTNERS)}, got {partner!r}")
    dev = acting_device(device)
    probe = PartnerGame(env_cfg, 0)
    dims = (probe.obs_dim, probe.num_actions, probe.layout.hand_size)
    max_score = probe.layout.num_colors * probe.layout.num_ranks
    out: dict[tuple[int, int], PairResult] = {}
    done, total = 0, games * 2 * len(weights)
    for pid in sorted(weights):
        net = RecurrentQNet(*dims, net_cfgs[pid])
        net.load_state_dict(weights[pid])
        net = net.to(dev).eval()
        for seat in (0, 1):
            parts = []
            for k, start in enumerate(range(0, games, batch)):
                n = min(batch, games - start)
                parts.append(_play_chunk(env_cfg, net, partner, seat, n, seed * 1000 + k, dev, max_moves))
                done += n
                if progress is not None:
                    progress(done, total)
            width = max(p[2].shape[1] for p in parts)
            moves = np.concatenate([np.pad(p[2], ((0, 0), (0, width - p[2].shape[1])), constant_values=-1)
                                    for p in parts])
            key = (pid, PARTNER_ID) if seat == 0 else (PARTNER_ID, pid)
            out[key] = PairResult(key, np.concatenate([p[0] for p in parts]),
                                  np.concatenate([p[1] for p in parts]), moves, max_score,
                                  np.concatenate([p[3] for p in parts]))
    return out


def play_partner_pair(env_cfg: EnvConfig, partners: tuple[str, str], games: int, seed: int,
                      batch: int = 256, max_moves: int = 500) -> PairResult:
    """`games` games of two HLE agents (seat 0, seat 1) with each other, on the decks of
    `play_with_partner`'s chunks: the reference point (a SimpleAgent pair with itself)."""
    check_variant(env_cfg)
    assert isinstance(env_cfg, HanabiConfig)
    scores, lengths, bombed, rows = [], [], [], []
    for k, start in enumerate(range(0, games, batch)):
        n = min(batch, games - start)
        agents = [make_partner(p, env_cfg) for p in partners]
        with _SeededRandom(seed * 1000 + k):
            for s in deck_seeds(seed * 1000 + k, n):
                game = PartnerGame(env_cfg, int(s))
                row: list[int] = []
                while not game.done:
                    if len(row) >= max_moves:
                        raise RuntimeError(f"play_partner_pair: a game still running after {max_moves} moves")
                    view = game.observation_dict(game.cur_player)
                    uid = game.uid_of(agents[game.cur_player].act(view), view)
                    row.append(uid)
                    game.apply(uid)
                scores.append(game.score)
                bombed.append(game.bombed)
                lengths.append(len(row))
                rows.append(row)
    width = max(lengths)
    moves = np.full((len(rows), width), -1, np.int16)
    for g, row in enumerate(rows):
        moves[g, :len(row)] = row
    probe = PartnerGame(env_cfg, 0)
    return PairResult((PARTNER_ID, PARTNER_ID), np.array(scores), np.array(lengths), moves,
                      probe.layout.num_colors * probe.layout.num_ranks, np.array(bombed))


# --------------------------------------------------------------------------
# Statistics and outputs (used by pbt.report).

_COLUMNS = ("mean", "se", "se_games", "bomb_rate", "perfect_rate", "n_units", "n_games")


def partner_units(agents: Sequence[int]) -> list[list[tuple[int, int]]]:
    """One unit per agent: its games with the partner in both seat orders."""
    return [[(a, PARTNER_ID), (PARTNER_ID, a)] for a in agents]


def partner_summary(results: Mapping[tuple[int, int], PairResult], agents: Sequence[int]
                    ) -> ScoreStats | None:
    """`ScoreStats` over agents (se: between agents; se_games: over all games, both seats)."""
    return score_stats(results, partner_units(agents))


def partner_entry(results: Mapping[tuple[int, int], PairResult], labels: Sequence[str],
                  reference: PairResult | None = None) -> dict[str, Any]:
    """results.json entry of one partner for one method: per agent and seat order, the
    summary over agents, and the partner's own self-play on the same decks (`reference`)."""
    agents = []
    for i, label in enumerate(labels):
        entry: dict[str, Any] = {"index": i, "label": label,
                                 "both_seats": _stats(results, [[(i, PARTNER_ID), (PARTNER_ID, i)]])}
        entry["seat0"] = _stats(results, [[(i, PARTNER_ID)]])
        entry["seat1"] = _stats(results, [[(PARTNER_ID, i)]])
        entry["mean_length"] = float(np.concatenate([results[(i, PARTNER_ID)].lengths,
                                                     results[(PARTNER_ID, i)].lengths]).mean())
        agents.append(entry)
    summary = partner_summary(results, range(len(labels)))
    ref = None if reference is None else _stats({reference.seats: reference}, [[reference.seats]])
    if ref is not None and reference is not None:
        ref["mean_length"] = float(reference.lengths.mean())
    return {"agents": agents, "summary": None if summary is None else summary.to_dict(),
            "partner_self_play": ref}


def _stats(results: Mapping[tuple[int, int], PairResult], units: list[list[tuple[int, int]]]
           ) -> dict[str, Any] | None:
    s = score_stats(results, units)
    return None if s is None else s.to_dict()


def column_prefix(partner: str) -> str:
    """CSV column prefix of a partner: ``hle-simple`` -> ``hle_simple``."""
    return partner.replace("-", "_")


def partner_columns(partner: str, summary: ScoreStats | None) -> dict[str, Any]:
    """The table.csv columns of one partner for one method."""
    d = summary.to_dict() if summary is not None else {}
    return {f"{column_prefix(partner)}_{f}": d.get(f) for f in _COLUMNS}


def format_partner_table(rows: Sequence[Mapping[str, Any]], pm: str = "\u00b1") -> str:
    """Text table: one line per (partner, method): agents, mean `pm` SE over agents, SE over
    games, bomb-out rate, the two seat orders' means, the partner's self-play."""
    head = ["PARTNER", "METHOD", "AGENTS", "SCORE", "SE(GAMES)", "BOMB", "SEAT0", "SEAT1",
            "PARTNER SP"]
    body = []

    def num(x: Any, fmt: str = ".2f") -> str:
        return "n/a" if x is None else format(x, fmt)

    for r in rows:
        score = num(r["mean"]) + (f" {pm} {r['se']:.2f}" if r.get("se") is not None else "")
        body.append([r["partner"], r["method"], str(r["n_units"]), score, num(r["se_games"], ".3f"),
                     "n/a" if r["bomb_rate"] is None else f"{100 * r['bomb_rate']:.1f}%",
                     num(r["seat0"]), num(r["seat1"]), num(r.get("self_play"))])
    widths = [max(len(x) for x in col) for col in zip(head, *body, strict=True)]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(line, widths, strict=True)).rstrip()
                     for line in [head] + body)


def partner_rows(method: str, partner: str, entry: Mapping[str, Any]) -> dict[str, Any]:
    """One line of `format_partner_table` from a `partner_entry`."""
    s = entry["summary"] or {}

    def seat_mean(seat: str) -> float | None:
        vals = [a[seat]["mean"] for a in entry["agents"] if a[seat] is not None]
        return float(np.mean(vals)) if vals else None

    ref = entry.get("partner_self_play")
    return {"partner": partner, "method": method, "n_units": s.get("n_units", 0),
            "mean": s.get("mean"), "se": s.get("se"), "se_games": s.get("se_games"),
            "bomb_rate": s.get("bomb_rate"), "seat0": seat_mean("seat0"), "seat1": seat_mean("seat1"),
            "self_play": None if ref is None else ref["mean"]}


def scores_figure_png(bars: Mapping[str, Mapping[str, tuple[float | None, float | None, list[float]]]],
                      title: str) -> bytes:
    """PNG: per method a group of bars (SP, XP, one per partner), each mean +/- one SE over
    units (agents, or pairs for XP) with the units' means as dots. `bars[method][kind] =
    (mean, se, unit means)`; None / NaN entries are left out."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    methods = list(bars)
    kinds: list[str] = []
    for m in methods:
        kinds += [k for k in bars[m] if k not in kinds]
    width = 0.8 / max(len(kinds), 1)
    fig = Figure(figsize=(2.0 + 1.6 * len(methods) * max(len(kinds), 1) / 3, 4.0), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    colours = ["#4c72b0", "#dd8452", "#55a868", "#c44e52", "#8172b3", "#937860"]
    for j, kind in enumerate(kinds):
        for i, m in enumerate(methods):
            mean, se, units = bars[m].get(kind, (None, None, []))
            if mean is None or not math.isfinite(mean):
                continue
            x = i - 0.4 + width * (j + 0.5)
            err = se if se is not None and math.isfinite(se) else 0.0
            ax.bar(x, mean, width * 0.9, yerr=err, capsize=3, color=colours[j % len(colours)],
                   label=kind if i == next(k for k, mm in enumerate(methods) if kind in bars[mm]) else None)
            if units:
                ax.plot([x] * len(units), units, "k.", markersize=3)
    ax.set_xticks(range(len(methods)), methods)
    ax.set_ylabel("mean score")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()
