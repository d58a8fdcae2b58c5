"""Steps per second of the Hanabi env against HLE's own Python paths (full 2-player game).

One "step" is one move in one game; every loop plays uniformly random legal
moves and starts a new game when one ends. Measured in one run, same machine:

- ``rl_env``: HLE's ``rl_env.HanabiEnv`` (dict observations, both seats encoded);
- ``raw``: pyhanabi's Python API, no encoding (legal_moves, apply_move,
  deal_random_card): the Python-side limit of driving HLE;
- ``raw_cffi``: the same loop on pyhanabi's cffi ``lib`` directly, no encoding;
- ``env``: `HanabiVecEnv`, both seats encoded, legal masks and aux labels,
  random legal actions drawn with numpy, at several N; also with Other-Play.

Usage::

    python benchmarks/bench_env.py --seconds 3

Prints a table, then as the last line a JSON object.
"""

from __future__ import annotations

import argparse
import json
import random
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hanabi_learning_environment import pyhanabi, rl_env  # noqa: E402

from envs.factory import make_vec_env  # noqa: E402
from envs.hanabi import HanabiConfig  # noqa: E402

ffi, lib = pyhanabi.ffi, pyhanabi.lib


def bench_rl_env(seconds: float, seed: int) -> float:
    env = rl_env.make("Hanabi-Full", num_players=2)
    rng = random.Random(seed)
    obs = env.reset()
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        for _ in range(100):
            me = obs["current_player"]
            action = rng.choice(obs["player_observations"][me]["legal_moves_as_int"])
            obs, _, done, _ = env.step(int(action))
            if done:
                obs = env.reset()
        steps += 100
    return steps / (time.perf_counter() - start)


def bench_raw(seconds: float, seed: int) -> float:
    game = pyhanabi.HanabiGame({"players": 2, "seed": seed})
    rng = random.Random(seed)

    def fresh():
        s = game.new_initial_state()
        while s.cur_player() == pyhanabi.CHANCE_PLAYER_ID:
            s.deal_random_card()
        return s

    state = fresh()
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        for _ in range(100):
            state.apply_move(rng.choice(state.legal_moves()))
            while state.cur_player() == pyhanabi.CHANCE_PLAYER_ID:
                state.deal_random_card()
            if state.is_terminal():
                state = fresh()
        steps += 100
    return steps / (time.perf_counter() - start)


def bench_raw_cffi(seconds: float, seed: int) -> float:
    game = pyhanabi.HanabiGame({"players": 2, "seed": seed})
    rng = random.Random(seed)
    state = ffi.new("pyhanabi_state_t*")
    move = ffi.new("pyhanabi_move_t*")
    lib.NewState(game.c_game, state)
    while lib.StateCurPlayer(state) == -1:
        lib.StateDealRandomCard(state)
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        for _ in range(100):
            moves = lib.StateLegalMoves(state)
            lib.GetMove(moves, rng.randrange(lib.NumMoves(moves)), move)
            lib.StateApplyMove(state, move)
            lib.DeleteMove(move)
            lib.DeleteMoveList(moves)
            while lib.StateCurPlayer(state) == -1:
                lib.StateDealRandomCard(state)
            if lib.StateEndOfGameStatus(state):
                lib.DeleteState(state)
                lib.NewState(game.c_game, state)
                while lib.StateCurPlayer(state) == -1:
                    lib.StateDealRandomCard(state)
        steps += 100
    lib.DeleteState(state)
    return steps / (time.perf_counter() - start)


def bench_env(seconds: float, seed: int, num_games: int, other_play: bool = False) -> float:
    env = make_vec_env(HanabiConfig(other_play=other_play), num_games, seed)
    rng = np.random.default_rng(seed)
    out = env.reset()
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        actions = np.argmax(rng.random(out.legal.shape) * out.legal, axis=-1)   # [N, 2]
        out = env.step(actions)
        steps += num_games
    rate = steps / (time.perf_counter() - start)
    env.close()
    return rate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=3.0, help="wall time per measurement")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--sizes", type=int, nargs="+", default=[1, 64, 256],
                        help="numbers of games N for the env")
    args = parser.parse_args()

    rows = []
    rl = bench_rl_env(args.seconds, args.seed)
    rows.append(("rl_env (HLE wrapper, encoded)", rl))
    raw = bench_raw(args.seconds, args.seed)
    rows.append(("raw pyhanabi Python API, no encoding", raw))
    raw_cffi = bench_raw_cffi(args.seconds, args.seed)
    rows.append(("raw cffi lib, no encoding", raw_cffi))
    env_rates = {}
    for n in args.sizes:
        env_rates[str(n)] = bench_env(args.seconds, args.seed, n)
        rows.append((f"HanabiVecEnv N={n}, both seats encoded", env_rates[str(n)]))
    n_op = max(args.sizes)
    op = bench_env(args.seconds, args.seed, n_op, other_play=True)
    rows.append((f"HanabiVecEnv N={n_op}, Other-Play", op))

    print(f"{'loop':<44} {'steps/s':>10} {'x raw':>7} {'x rl_env':>9}")
    for name, rate in rows:
        print(f"{name:<44} {rate:>10.0f} {rate / raw:>7.2f} {rate / rl:>9.2f}")
    result = {
        "rl_env_steps_per_s": round(rl, 1),
        "raw_steps_per_s": round(raw, 1),
        "env_steps_per_s": {k: round(v, 1) for k, v in env_rates.items()},
        "raw_cffi_steps_per_s": round(raw_cffi, 1),
        f"env_other_play_steps_per_s_{n_op}": round(op, 1),
        "seconds_per_measurement": args.seconds,
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
