"""HanabiVecEnv against HLE itself, move by move.

The reference for every game slot is an independent pyhanabi ``HanabiState``
built from its own ``HanabiGame`` with the env's per-game seed and stepped
through pyhanabi's Python API; HLE draws dealt cards from the game's own
generator, so the two deal the same cards exactly when the env consumes that
generator the same way. Observations are compared with HLE's
``ObservationEncoder``; Other-Play renamings with `slow_encoding`, a plain
section-by-section re-implementation of the canonical encoder written from the
HLE observation objects (it never touches the env's gather index maps).

Every test that builds an env runs on both backends (`HanabiConfig.backend`):
"c", the compiled batched step, and "python", the pure-Python reference; one
more test steps the two side by side and asserts identical outputs.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hanabi_learning_environment import pyhanabi

import envs.hanabi as hanabi_module
from envs.hanabi import HanabiConfig, HanabiVecEnv, IllegalActionError
from pbt.base.config import ConfigError, from_dict

MT = pyhanabi.HanabiMoveType

# The small variants the tests play besides full Hanabi (every rule path: 1 colour, 1 rank,
# 1 life, hands of 1..4, token limits).
VARIANTS = [
    HanabiConfig(colors=2, ranks=5, hand_size=3),
    HanabiConfig(colors=3, ranks=2, hand_size=2, max_information_tokens=4, max_life_tokens=1),
    HanabiConfig(colors=1, ranks=1, hand_size=1, max_information_tokens=1, max_life_tokens=1),
    HanabiConfig(colors=4, ranks=4, hand_size=4, max_information_tokens=5, max_life_tokens=2),
]


@pytest.fixture(params=["c", "python"])
def backend(request) -> str:
    """The env backend a test runs on."""
    return request.param


# ---------------------------------------------------------------- references

def move_name(move: pyhanabi.HanabiMove, perm=None) -> str:
    """Name of an HLE move, with colours renamed by ``perm`` (true c -> perm[c])."""
    t = move.type()
    if t == MT.PLAY:
        return f"P{move.card_index() + 1}"
    if t == MT.DISCARD:
        return f"D{move.card_index() + 1}"
    if t == MT.REVEAL_COLOR:
        c = move.color() if perm is None else int(perm[move.color()])
        return f"C{c + 1}"
    if t == MT.REVEAL_RANK:
        return f"R{move.rank() + 1}"
    raise AssertionError(f"unexpected move {move}")


def slow_encoding(game: pyhanabi.HanabiGame, obs: pyhanabi.HanabiObservation,
                  perm) -> list[list[int]]:
    """HLE's canonical encoding of ``obs`` with colours renamed, as five plain lists.

    Written from the HLE observation objects with loops; ``perm[c]`` is the
    name given to true colour c (the identity reproduces HLE's encoder, which
    the tests check first).
    """
    dims = (game.num_players(), game.num_colors(), game.num_ranks(), game.hand_size())
    return [_slow_hands(obs, perm, *dims), _slow_board(game, obs, perm, *dims),
            _slow_discards(game, obs, perm, *dims), _slow_last_action(obs, perm, *dims),
            _slow_knowledge(obs, perm, *dims)]


def _slow_hands(obs, perm, P, C, R, H):
    bits = []
    observed = obs.observed_hands()
    for card in observed[1]:
        block = [0] * (C * R)
        block[int(perm[card.color()]) * R + card.rank()] = 1
        bits += block
    bits += [0] * (C * R) * (H - len(observed[1]))
    return bits + [int(len(observed[p]) < H) for p in range(P)]


def _slow_board(game, obs, perm, P, C, R, H):
    K = sum(game.num_cards(c, r) for c in range(C) for r in range(R))
    bits = [1] * obs.deck_size() + [0] * (K - P * H - obs.deck_size())
    fireworks = [0] * C
    for c, level in enumerate(obs.fireworks()):
        fireworks[int(perm[c])] = level
    for level in fireworks:
        bits += [int(level > 0 and r == level - 1) for r in range(R)]
    info, life = obs.information_tokens(), obs.life_tokens()
    bits += [1] * info + [0] * (game.max_information_tokens() - info)
    return bits + [1] * life + [0] * (game.max_life_tokens() - life)


def _slow_discards(game, obs, perm, P, C, R, H):
    counts = {}
    for card in obs.discard_pile():
        key = (int(perm[card.color()]), card.rank())
        counts[key] = counts.get(key, 0) + 1
    bits = []
    for c in range(C):
        for r in range(R):
            n = counts.get((c, r), 0)
            bits += [1] * n + [0] * (game.num_cards(c, r) - n)
    return bits


def _slow_last_action(obs, perm, P, C, R, H):
    bits = [0] * (P + 4 + P + C + R + H + H + C * R + 2)
    items = [i for i in obs.last_moves() if i.move().type() != MT.DEAL]
    if not items:
        return bits
    item, move = items[0], items[0].move()
    t = move.type()
    hint = t in (MT.REVEAL_COLOR, MT.REVEAL_RANK)
    bits[item.player()] = 1
    off = P
    bits[off + [MT.PLAY, MT.DISCARD, MT.REVEAL_COLOR, MT.REVEAL_RANK].index(t)] = 1
    off += 4
    if hint:
        bits[off + (item.player() + move.target_offset()) % P] = 1
    off += P
    if t == MT.REVEAL_COLOR:
        bits[off + int(perm[move.color()])] = 1
    off += C
    if t == MT.REVEAL_RANK:
        bits[off + move.rank()] = 1
    off += R
    for i in (item.card_info_revealed() if hint else []):
        bits[off + i] = 1
    off += H
    if not hint:
        bits[off + move.card_index()] = 1
        bits[off + H + int(perm[item.color()]) * R + item.rank()] = 1
    off += H + C * R
    if t == MT.PLAY:
        bits[off] = int(item.scored())
        bits[off + 1] = int(item.information_token())
    return bits


def _slow_knowledge(obs, perm, P, C, R, H):
    bits = []
    for per_player in obs.card_knowledge():
        for k in per_player:
            block = [0] * (C * R)
            for c in range(C):
                for r in range(R):
                    if k.color_plausible(c) and k.rank_plausible(r):
                        block[int(perm[c]) * R + r] = 1
            colour = [0] * C
            if k.color() is not None:
                colour[int(perm[k.color()])] = 1
            rank = [0] * R
            if k.rank() is not None:
                rank[k.rank()] = 1
            bits += block + colour + rank
        bits += [0] * (C * R + C + R) * (H - len(per_player))
    return bits


class Reference:
    """Independent pyhanabi games, one per env slot, seeded like the env's."""

    def __init__(self, env: HanabiVecEnv):
        self.env = env
        self.games = [pyhanabi.HanabiGame({**env.params, "seed": int(s)})
                      for s in env.game_seeds]
        self.encoder = pyhanabi.ObservationEncoder(self.games[0])
        self.states = [self._fresh(g) for g in range(env.num_games)]

    def _fresh(self, g: int) -> pyhanabi.HanabiState:
        state = self.games[g].new_initial_state()
        while state.cur_player() == pyhanabi.CHANCE_PLAYER_ID:
            state.deal_random_card()
        return state

    def encode(self, g: int, seat: int) -> np.ndarray:
        return np.array(self.encoder.encode(self.states[g].observation(seat)), dtype=np.uint8)

    def legal_uids(self, g: int) -> list[int]:
        state = self.states[g]
        obs = state.observation(state.cur_player())
        return sorted(self.games[g].get_move_uid(m) for m in obs.legal_moves())

    def apply(self, g: int, uid: int) -> tuple[float, bool, int]:
        """Apply a true-frame move; returns (reward, done, final score) HLE-style."""
        state = self.states[g]
        before = state.score()
        state.apply_move(self.games[g].get_move(uid))
        while state.cur_player() == pyhanabi.CHANCE_PLAYER_ID:
            state.deal_random_card()
        reward = state.score() - before
        if state.is_terminal():
            score = state.score()
            self.states[g] = self._fresh(g)
            return reward, True, score
        return reward, False, 0


def pick_move(rng: np.random.Generator, ref: Reference, g: int) -> int:
    """A true-frame uid: play a card known (by peeking) to be playable, else a random
    non-play move, sometimes a random legal move, so games last to the deck's end but
    still lose lives."""
    state, game = ref.states[g], ref.games[g]
    legal = ref.legal_uids(g)
    if rng.random() < 0.05:
        return int(rng.choice(legal))
    me = state.cur_player()
    fireworks = state.fireworks()
    for i, card in enumerate(state.player_hands()[me]):
        if fireworks[card.color()] == card.rank():
            return game.get_move_uid(pyhanabi.HanabiMove.get_play_move(i))
    safe = [u for u in legal if game.get_move(u).type() != MT.PLAY]
    return int(rng.choice(safe or legal))


def expected_aux(state: pyhanabi.HanabiState, seat: int, hand_size: int):
    fireworks = state.fireworks()
    labels, mask = [2] * hand_size, [False] * hand_size
    for i, card in enumerate(state.player_hands()[seat]):
        level = fireworks[card.color()]
        labels[i] = 0 if card.rank() == level else 1 if card.rank() < level else 2
        mask[i] = True
    return labels, mask


def run_lockstep(cfg: HanabiConfig, num_games: int, steps: int, seed: int,
                 check_slow: bool = False) -> dict[str, int]:
    """Step env and reference together; assert every field at every step."""
    env = HanabiVecEnv(cfg, num_games, seed)
    ref = Reference(env)
    names = env.move_names()
    for uid in range(env.num_moves):
        assert names[uid] == move_name(ref.games[0].get_move(uid))
        assert env.move_to_uid(env.uid_to_move(uid)) == uid
    rng = np.random.default_rng(seed)
    out = env.reset()
    seen = {"done": 0, "empty_slot": 0, "no_discard": 0, "no_hint": 0, "hints": 0}
    for _ in range(steps):
        actions = np.full((num_games, 2), env.noop, dtype=np.int64)
        for g in range(num_games):
            state = ref.states[g]
            me = state.cur_player()
            assert out.acting[g] == me
            for seat in (0, 1):
                np.testing.assert_array_equal(out.obs[g, seat], ref.encode(g, seat))
                labels, mask = expected_aux(state, seat, env.hand_size)
                assert out.aux[g, seat].tolist() == labels
                assert out.aux_mask[g, seat].tolist() == mask
            if check_slow:
                for seat in (0, 1):
                    sections = slow_encoding(ref.games[g], state.observation(seat),
                                             np.arange(env.num_colors))
                    lay = env.layout
                    assert [len(x) for x in sections] == [
                        sl.stop - sl.start for sl in (lay.hands, lay.board, lay.discards,
                                                      lay.last_action, lay.card_knowledge)]
                    np.testing.assert_array_equal(np.concatenate(sections), ref.encode(g, seat))
            legal = ref.legal_uids(g)
            assert np.flatnonzero(out.legal[g, me]).tolist() == legal
            assert np.flatnonzero(out.legal[g, 1 - me]).tolist() == [env.noop]
            seen["empty_slot"] += int(not out.aux_mask[g].all())
            seen["no_discard"] += int(not out.legal[g, me, :env.hand_size].any())
            seen["no_hint"] += int(not out.legal[g, me, 2 * env.hand_size:env.noop].any())
            actions[g, me] = pick_move(rng, ref, g)
            seen["hints"] += int(actions[g, me] >= 2 * env.hand_size)
        out = env.step(actions)
        for g in range(num_games):
            reward, done, score = ref.apply(g, int(actions[g, ref_acting(actions[g], env)]))
            assert out.reward[g] == reward
            assert out.done[g] == done
            assert out.score[g] == score
            seen["done"] += int(done)
    return seen


def ref_acting(row: np.ndarray, env: HanabiVecEnv) -> int:
    return 0 if row[0] != env.noop else 1


# ---------------------------------------------------------------- tests

def test_layout_hand_computed_full_game(backend):
    env = HanabiVecEnv(HanabiConfig(backend=backend), 1, 0)
    lay = env.layout
    # Full two-player game: 2*25+2... hands = 5*25 + 2, board = 40 + 25 + 8 + 3,
    # discards = 50, last action = 2+4+2+5+5+5+5+25+2, knowledge = 2*5*(25+5+5).
    assert (lay.hands.start, lay.hands.stop) == (0, 127)
    assert (lay.board.start, lay.board.stop) == (127, 203)
    assert (lay.discards.start, lay.discards.stop) == (203, 253)
    assert (lay.last_action.start, lay.last_action.stop) == (253, 308)
    assert (lay.card_knowledge.start, lay.card_knowledge.stop) == (308, 658)
    assert (lay.fireworks.start, lay.information_tokens.start, lay.life_tokens.start) \
        == (167, 192, 200)
    assert env.obs_dim == 658 and env.num_moves == 20 and env.num_actions == 21
    assert env.noop == 20 and env.max_score == 25


def test_matches_hle_move_by_move(backend):
    seen = run_lockstep(HanabiConfig(backend=backend), num_games=3, steps=200, seed=11,
                        check_slow=True)
    # The play must have reached the situations whose rules differ: finished games
    # (auto-reset), hands shorter than H after the deck ran out, max info tokens
    # (no discard) and no info tokens (no hint).
    assert seen["done"] >= 3
    assert seen["empty_slot"] > 0 and seen["no_discard"] > 0 and seen["no_hint"] > 0


@pytest.mark.parametrize("cfg", VARIANTS)
def test_variants_follow_hle(cfg, backend):
    cfg = replace(cfg, backend=backend)
    env = HanabiVecEnv(cfg, 2, 5)
    game = pyhanabi.HanabiGame(env.params)
    assert [env.obs_dim] == pyhanabi.ObservationEncoder(game).shape()
    assert env.num_moves == game.max_moves() and env.num_actions == game.max_moves() + 1
    assert len(env.move_names()) == env.num_actions
    assert (env.num_colors, env.num_ranks, env.hand_size) == (cfg.colors, cfg.ranks,
                                                               cfg.hand_size)
    lay = env.layout
    assert lay.card_knowledge.stop == env.obs_dim
    seen = run_lockstep(cfg, num_games=2, steps=60, seed=2, check_slow=True)
    assert seen["done"] >= 1


def test_hide_last_action_zeroes_exactly_that_section(backend):
    plain = HanabiVecEnv(HanabiConfig(backend=backend), 4, 7)
    hidden = HanabiVecEnv(HanabiConfig(hide_last_action=True, backend=backend), 4, 7)
    la = plain.layout.last_action
    outside = np.ones(plain.obs_dim, dtype=bool)
    outside[la] = False
    rng = np.random.default_rng(0)
    a, b = plain.reset(), hidden.reset()
    nonzero_seen = 0
    for _ in range(60):
        np.testing.assert_array_equal(a.obs[..., outside], b.obs[..., outside])
        assert not b.obs[..., la].any()
        nonzero_seen += int(a.obs[..., la].any())
        np.testing.assert_array_equal(a.legal, b.legal)
        actions = np.argmax(rng.random(a.legal.shape) * a.legal, axis=-1)
        a, b = plain.step(actions), hidden.step(actions)
    assert nonzero_seen > 0


def op_lockstep(cfg: HanabiConfig, num_games: int, steps: int, seed: int):
    """Other-Play env against the reference, with slow renamed encodings."""
    env = HanabiVecEnv(cfg, num_games, seed)
    ref = Reference(env)
    names = env.move_names()
    rng = np.random.default_rng(seed)
    out = env.reset()
    perms_seen, colour_hints_checked = [], 0
    for _ in range(steps):
        actions = np.full((num_games, 2), env.noop, dtype=np.int64)
        chosen = []
        for g in range(num_games):
            state, game = ref.states[g], ref.games[g]
            perm = out.colour_perm[g]                                   # [2, C]
            assert sorted(perm[0].tolist()) == list(range(env.num_colors))
            assert (perm[0] == np.arange(env.num_colors)).all() or \
                   (perm[1] == np.arange(env.num_colors)).all()
            perms_seen.append(perm.copy())
            for seat in (0, 1):
                sections = slow_encoding(game, state.observation(seat), perm[seat])
                np.testing.assert_array_equal(out.obs[g, seat], np.concatenate(sections))
            me = state.cur_player()
            legal_names = sorted(move_name(game.get_move(u), perm[me]) for u in ref.legal_uids(g))
            assert sorted(names[i] for i in np.flatnonzero(out.legal[g, me])) == legal_names
            uid = pick_move(rng, ref, g)
            actions[g, me] = names.index(move_name(game.get_move(uid), perm[me]))
            chosen.append(uid)
        out_next = env.step(actions)
        for g, uid in enumerate(chosen):
            # The move HLE recorded is the intended true-colour move.
            if not out_next.done[g]:
                history = [h for h in env.hle_state(g).move_history()
                           if h.move().type() != MT.DEAL]
                assert move_name(history[-1].move()) == move_name(ref.games[g].get_move(uid))
                colour_hints_checked += int(ref.games[g].get_move(uid).type()
                                            == MT.REVEAL_COLOR)
            np.testing.assert_array_equal(out_next.final_colour_perm[g], out.colour_perm[g])
            reward, done, score = ref.apply(g, uid)
            assert (out_next.reward[g], out_next.done[g], out_next.score[g]) == \
                   (reward, done, score)
        out = out_next
    return np.array(perms_seen), colour_hints_checked


def test_other_play_renames_colours_consistently(backend):
    perms, hints = op_lockstep(HanabiConfig(other_play=True, backend=backend), num_games=3,
                               steps=150, seed=4)
    identity = np.arange(5)
    permuted_seat = [int((p[1] != identity).any()) if (p[0] == identity).all() else 0
                     for p in perms]
    # Both seats get to be the renamed one, the renamings are not all the same, and
    # colour hints (the move whose meaning the renaming changes) were exercised.
    assert 0 < sum(permuted_seat) < len(permuted_seat)
    assert len({tuple(p.ravel()) for p in perms}) >= 3
    assert hints > 5


def test_other_play_identity_reproduces_plain_env(backend):
    # One colour: the only permutation is the identity, so Other-Play must change nothing.
    cfg = dict(colors=1, ranks=5, hand_size=2, backend=backend)
    plain = HanabiVecEnv(HanabiConfig(**cfg), 3, 9)
    op = HanabiVecEnv(HanabiConfig(**cfg, other_play=True), 3, 9)
    rng = np.random.default_rng(1)
    a, b = plain.reset(), op.reset()
    for _ in range(80):
        for f in ("obs", "legal", "acting", "reward", "done", "score", "aux", "aux_mask",
                  "colour_perm"):
            np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)
        actions = np.argmax(rng.random(a.legal.shape) * a.legal, axis=-1)
        a, b = plain.step(actions), op.step(actions)
    # Five colours: the true-colour seat of each Other-Play game sees what the plain env shows.
    plain = HanabiVecEnv(HanabiConfig(backend=backend), 3, 9)
    op = HanabiVecEnv(HanabiConfig(other_play=True, backend=backend), 3, 9)
    a, b = plain.reset(), op.reset()
    identity = np.arange(5)
    for _ in range(40):
        true_seat = (b.colour_perm == identity).all(-1)                    # [N, 2]
        assert true_seat.any(-1).all()
        np.testing.assert_array_equal(a.obs[true_seat], b.obs[true_seat])
        # Only hint colours change meaning: the true-frame action of each seat
        # is its seat-frame action renamed back.
        actions = np.argmax(rng.random(a.legal.shape) * a.legal, axis=-1)  # true frame
        seat_actions = actions.copy()
        for g in range(3):
            for s in (0, 1):
                k = actions[g, s] - 2 * plain.hand_size
                if 0 <= k < 5:
                    seat_actions[g, s] = 2 * plain.hand_size + b.colour_perm[g, s, k]
        a, b = plain.step(actions), op.step(seat_actions)
        np.testing.assert_array_equal(a.reward, b.reward)


def test_seed_reproducible_and_games_differ(backend):
    def run(seed, steps=40):
        env = HanabiVecEnv(HanabiConfig(other_play=True, backend=backend), 4, seed)
        rng = np.random.default_rng(0)
        out = env.reset()
        frames = [out.obs]
        for _ in range(steps):
            out = env.step(np.argmax(rng.random(out.legal.shape) * out.legal, axis=-1))
            frames.append(out.obs)
        return np.stack(frames), out.colour_perm

    a, pa = run(3)
    b, pb = run(3)
    c, _ = run(4)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(pa, pb)
    assert not np.array_equal(a[0], c[0])
    first = a[0]                                          # [N, 2, D] initial observations
    assert len({first[g].tobytes() for g in range(4)}) == 4


def test_outputs_are_fresh_arrays(backend):
    env = HanabiVecEnv(HanabiConfig(backend=backend), 2, 0)
    out0 = env.reset()
    keep = out0.obs.copy()
    env.step(np.argmax(out0.legal, axis=-1))
    np.testing.assert_array_equal(out0.obs, keep)


def test_illegal_action_names_game_seat_and_legal_moves(backend):
    env = HanabiVecEnv(HanabiConfig(backend=backend), 2, 0)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros((2, 2), dtype=np.int64))
    out = env.reset()
    actions = np.argmax(out.legal, axis=-1)
    g = 1
    s = int(out.acting[g])
    illegal = int(np.flatnonzero(~out.legal[g, s, :env.noop])[0])     # discard at 8 tokens
    bad = actions.copy()
    bad[g, s] = illegal
    with pytest.raises(IllegalActionError) as err:
        env.step(bad)
    msg = str(err.value)
    assert f"game {g}, seat {s}" in msg and env.move_names()[illegal] in msg
    assert str([env.move_names()[i] for i in np.flatnonzero(out.legal[g, s])]) in msg
    bad = actions.copy()
    bad[g, 1 - s] = 5
    with pytest.raises(IllegalActionError, match=f"game {g}, seat {1 - s} is not acting.*no-op"):
        env.step(bad)
    bad = actions.copy()
    bad[0, 0] = env.num_actions
    with pytest.raises(IllegalActionError, match="out of range"):
        env.step(bad)
    with pytest.raises(ValueError, match=r"shape \[num_games=2, 2\].*\(2,\)"):
        env.step(actions[:, 0])
    with pytest.raises(TypeError, match="integer dtype"):
        env.step(actions.astype(np.float32))
    with pytest.raises(TypeError, match="numpy array"):
        env.step(actions.tolist())
    # The failed steps changed nothing: the legal actions still go through.
    env.step(actions)


@pytest.mark.parametrize("kwargs, key", [
    ({"players": 3}, "players"),
    ({"colors": 6}, "colors"),
    ({"ranks": 0}, "ranks"),
    ({"hand_size": 9}, "hand_size"),
    ({"max_information_tokens": 0}, "max_information_tokens"),
    ({"max_life_tokens": 0}, "max_life_tokens"),
    ({"colors": 1, "ranks": 1, "hand_size": 2}, "hand_size"),     # deck of 3 cards
])
def test_config_errors_name_the_field(kwargs, key):
    with pytest.raises(ConfigError) as err:
        HanabiConfig(**kwargs)
    assert err.value.key == key


def test_constructor_argument_errors(backend):
    with pytest.raises(ValueError, match="num_games"):
        HanabiVecEnv(HanabiConfig(backend=backend), 0, 0)
    with pytest.raises(ValueError, match="seed"):
        HanabiVecEnv(HanabiConfig(backend=backend), 1, -1)


def test_bombed_is_hles_out_of_life_tokens_status(backend):
    """`bombed` against an independent pyhanabi game's end-of-game status, move by move.

    The policy plays slot 1 with probability 1/3 (bomb-outs) and otherwise makes a
    random non-play legal move (games that run out of cards, some scoring 0 without
    bombing), so both end reasons and the score-0-but-not-bombed case occur.
    """
    cfg = HanabiConfig(colors=2, ranks=2, hand_size=2, max_information_tokens=2, max_life_tokens=1,
                       backend=backend)
    n, seed = 6, 21
    env = HanabiVecEnv(cfg, n, seed)
    ref = Reference(env)
    rng = np.random.default_rng(seed)
    out = env.reset()
    ends = {"bombed": 0, "out_of_cards": 0, "zero_not_bombed": 0}
    for _ in range(400):
        actions = np.full((n, 2), env.noop, dtype=np.int64)
        for g in range(n):
            legal = ref.legal_uids(g)
            play = [u for u in legal if env.move_names()[u].startswith("P")]
            other = [u for u in legal if u not in play] or play
            actions[g, int(out.acting[g])] = (play[0] if play and rng.random() < 1 / 3
                                              else other[int(rng.integers(len(other)))])
        out = env.step(actions)
        for g in range(n):
            state = ref.states[g]
            state.apply_move(ref.games[g].get_move(int(actions[g, ref_acting(actions[g], env)])))
            while state.cur_player() == pyhanabi.CHANCE_PLAYER_ID:
                state.deal_random_card()
            status = state.end_of_game_status()
            assert out.done[g] == state.is_terminal()
            expect = status == pyhanabi.HanabiEndOfGameType.OUT_OF_LIFE_TOKENS
            assert bool(out.bombed[g]) == expect, (g, status)
            if state.is_terminal():
                assert out.score[g] == state.score()
                ends["bombed"] += int(expect)
                ends["out_of_cards"] += int(status == pyhanabi.HanabiEndOfGameType.OUT_OF_CARDS)
                ends["zero_not_bombed"] += int(state.score() == 0 and not expect)
                ref.states[g] = ref._fresh(g)
    assert ends["bombed"] > 0 and ends["out_of_cards"] > 0 and ends["zero_not_bombed"] > 0, ends
    assert not env.reset().bombed.any()


# ---------------------------------------------------------------- the two backends

FIELDS = ("obs", "legal", "acting", "reward", "done", "score", "aux", "aux_mask", "colour_perm",
          "final_colour_perm", "bombed")


@pytest.mark.parametrize("cfg", [HanabiConfig()] + VARIANTS + [
    # The kernels' limits: the longest hand, token counts past full Hanabi's.
    HanabiConfig(hand_size=8, max_information_tokens=20, max_life_tokens=5)])
@pytest.mark.parametrize("tweak", [{}, {"other_play": True}, {"hide_last_action": True},
                                   {"other_play": True, "hide_last_action": True}])
def test_c_backend_equals_python_reference_step_by_step(cfg, tweak):
    """Both backends on the same random games: every output field identical at every step.

    The policy plays a card its aux label calls playable with probability 0.6 (long games,
    fireworks completed, information tokens won back), else a uniformly random legal move (bad
    plays, bomb-outs, hints and discards), so every rule path and auto-reset happens."""
    envs = [HanabiVecEnv(replace(cfg, backend=b, **tweak), 12, 31) for b in ("c", "python")]
    outs = [env.reset() for env in envs]
    rng = np.random.default_rng(5)
    done = 0
    for t in range(250):
        for f in FIELDS:
            a, b = getattr(outs[0], f), getattr(outs[1], f)
            assert a.dtype == b.dtype and a.shape == b.shape, f
            np.testing.assert_array_equal(a, b, err_msg=f"{f} at step {t}")
        out = outs[0]
        actions = np.argmax(rng.random(out.legal.shape) * out.legal, axis=-1)    # [N, 2]
        me = out.acting.astype(np.int64)
        playable = out.aux[np.arange(12), me] == 0                                 # [N, H]
        take = playable.any(-1) & (rng.random(12) < 0.6)
        actions[take, me[take]] = envs[0].move_names().index("P1") + playable[take].argmax(-1)
        outs = [env.step(actions) for env in envs]
        done += int(outs[0].done.sum())
    assert done >= 12


def test_backend_config_key():
    assert HanabiConfig().backend == "c"
    assert from_dict(HanabiConfig, {"backend": "python"}).backend == "python"
    with pytest.raises(ConfigError) as err:
        HanabiConfig(backend="cuda")
    assert err.value.key == "backend" and "'c' or 'python'" in str(err.value)
    with pytest.raises(ConfigError, match="backend"):
        from_dict(HanabiConfig, {"backend": "fast"})


def test_c_backend_without_extension_says_how_to_build(monkeypatch):
    # As if envs/_hanabi_c*.so were missing: importing it fails.
    monkeypatch.setattr(hanabi_module, "_C_EXT", None)
    monkeypatch.setitem(sys.modules, "envs._hanabi_c", None)
    with pytest.raises(RuntimeError) as err:
        HanabiVecEnv(HanabiConfig(), 2, 0)
    msg = str(err.value)
    assert "\n" not in msg and "not built" in msg and "make install" in msg
    assert "backend: python" in msg
    HanabiVecEnv(HanabiConfig(backend="python"), 2, 0).reset()     # the reference still works


def test_c_backend_state_copies_and_close():
    env = HanabiVecEnv(HanabiConfig(), 3, 2)
    with pytest.raises(RuntimeError, match="reset"):
        env.hle_state(0)
    out = env.reset()
    state = env.hle_state(1)
    assert state.cur_player() == out.acting[1] and state.deck_size() == 40
    env.step(np.argmax(out.legal, axis=-1))
    assert state.deck_size() == 40                   # a copy: the env's game moved on
    env.close()
    env.close()
    with pytest.raises(RuntimeError, match="closed"):
        env.step(np.argmax(out.legal, axis=-1))


def _checkout_without_build(tmp_path: Path) -> Path:
    """A copy of the repository's sources without the compiled module, as `ray job submit
    --working-dir .` uploads them (git-ignored files left out)."""
    repo = Path(hanabi_module.__file__).resolve().parents[1]
    dst = tmp_path / "checkout"
    for package in ("envs", "pbt"):
        shutil.copytree(repo / package, dst / package,
                        ignore=shutil.ignore_patterns("_hanabi_c*.so", "__pycache__"))
    return dst


def _run_env(pythonpath: list[Path]) -> subprocess.CompletedProcess:
    # Without an editable install's import hook (it would map envs._hanabi_c to this
    # checkout's build), as on a machine where the project is installed as a package.
    code = ("import sys; sys.meta_path[:] = [f for f in sys.meta_path "
            "if '__editable__' not in getattr(f, '__module__', '')]; "
            "import numpy as np; from envs.hanabi import HanabiConfig, HanabiVecEnv; "
            "env = HanabiVecEnv(HanabiConfig(), 2, 0); "
            "out = env.step(np.argmax(env.reset().legal, axis=-1)); "
            "print(sys.modules['envs._hanabi_c'].__file__)")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(map(str, pythonpath))}
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env=env, cwd=pythonpath[0], timeout=120)


def test_c_backend_uses_the_installed_build_under_a_bare_checkout(tmp_path):
    # The checkout comes first on the path (no .so in it); the "installed" package's envs/
    # holds the compiled module: the env takes that one, and the same sources pass the check.
    checkout = _checkout_without_build(tmp_path)
    installed = tmp_path / "site" / "envs"
    installed.mkdir(parents=True)
    so = Path(hanabi_module._c_extension().__file__)
    shutil.copy(so, installed / so.name)
    run = _run_env([checkout, tmp_path / "site"])
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == str(installed / so.name)
    # Changed C source next to the Python code: that build is refused, in one line.
    with open(checkout / "envs" / "hanabi_step.c", "a") as f:
        f.write("/* edited */\n")
    run = _run_env([checkout, tmp_path / "site"])
    assert run.returncode != 0
    last = run.stderr.strip().splitlines()[-1]
    assert "built from other sources" in last and "make install" in last, run.stderr
