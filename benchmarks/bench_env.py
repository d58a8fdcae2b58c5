"""Steps per second of the Hanabi env against HLE's own Python paths and JaxMARL (full 2-player game).

Commands (BENCHMARKS.md's env section records their output)::

    # ours (both backends) against HLE's Python paths, N = 1 ... 8192
    python benchmarks/bench_env.py --seconds 4
    # ours against JaxMARL's Hanabi, in one run, at N = 256, 2048, 8192
    pip install -c constraints.txt -e ".[bench]"        # jax[cpu], jaxmarl; once
    python benchmarks/bench_env.py --seconds 4 --against jaxmarl

One "step" is one move in one game; every loop plays uniformly random legal
moves and starts a new game when one ends. Measured in one run, same machine:

- ``rl_env``: HLE's ``rl_env.HanabiEnv`` (dict observations, both seats encoded);
- ``raw``: pyhanabi's Python API, no encoding (legal_moves, apply_move,
  deal_random_card): the Python-side limit of driving HLE;
- ``raw_cffi``: the same loop on pyhanabi's cffi ``lib`` directly, no encoding;
- ``env``: `HanabiVecEnv` on its C backend (the default), both seats encoded,
  legal masks and aux labels, random legal actions drawn with numpy, at each N;
  also with Other-Play at the largest N;
- ``env_python``: the same on the pure-Python reference backend (``--backends``);
- ``jaxmarl`` (``--against jaxmarl``): JaxMARL's Hanabi, N games under
  ``jax.vmap``, one jitted call per step that draws a uniformly random legal
  move per game and steps with JaxMARL's own auto-reset; compile time excluded.

Rates are wall-clock; each measurement warms up first (a few steps, JIT
compilation). Prints a table, then as the last line a JSON object.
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
JAXMARL_INSTALL = 'pip install -c constraints.txt -e ".[bench]"'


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


def bench_env(seconds: float, seed: int, num_games: int, other_play: bool = False,
              backend: str = "c") -> float:
    env = make_vec_env(HanabiConfig(other_play=other_play, backend=backend), num_games, seed)
    rng = np.random.default_rng(seed)
    out = env.reset()
    for _ in range(3):                                  # warm-up: first-touch of the arrays
        out = env.step(np.argmax(rng.random(out.legal.shape) * out.legal, axis=-1))
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        actions = np.argmax(rng.random(out.legal.shape) * out.legal, axis=-1)   # [N, 2]
        out = env.step(actions)
        steps += num_games
    rate = steps / (time.perf_counter() - start)
    env.close()
    return rate


def load_jaxmarl():
    """(jax, jaxmarl) or an exit with the install command."""
    try:
        import jax
        import jaxmarl
    except ImportError as err:
        raise SystemExit(f"bench_env.py --against jaxmarl needs JaxMARL ({err}); install the "
                         f"optional extra: {JAXMARL_INSTALL}") from None
    return jax, jaxmarl


def bench_jaxmarl(seconds: float, seed: int, num_games: int) -> float:
    """JaxMARL's Hanabi (its default: full two-player game), N games vmapped on the CPU."""
    jax, jaxmarl = load_jaxmarl()
    jnp = jax.numpy
    env = jaxmarl.make("hanabi")
    agents = list(env.agents)

    def random_legal(key, state):
        # One uniform draw over each agent's legal mask (the waiting agent's is the no-op).
        legal = env.get_legal_moves(state)
        keys = jax.random.split(key, len(agents))
        return {a: jax.random.categorical(k, jnp.where(legal[a], 0.0, -jnp.inf))
                for a, k in zip(agents, keys, strict=True)}

    def one_game(key, state):
        k_act, k_step = jax.random.split(key)
        _, state, _, _, _ = env.step(k_step, state, random_legal(k_act, state))
        return state

    step = jax.jit(jax.vmap(one_game))
    key = jax.random.PRNGKey(seed)
    key, k_reset = jax.random.split(key)
    _, state = jax.jit(jax.vmap(env.reset))(jax.random.split(k_reset, num_games))
    for _ in range(3):                                  # compile and warm up
        key, k = jax.random.split(key)
        state = step(jax.random.split(k, num_games), state)
    jax.block_until_ready(state)
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        key, k = jax.random.split(key)
        state = step(jax.random.split(k, num_games), state)
        jax.block_until_ready(state)
        steps += num_games
    return steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=3.0, help="wall time per measurement")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--sizes", type=int, nargs="+", default=None,
                        help="numbers of games N for the env (default 1 64 256 2048 8192; "
                             "with --against jaxmarl 256 2048 8192)")
    parser.add_argument("--backends", nargs="+", choices=["c", "python"], default=["c", "python"],
                        help="HanabiVecEnv backends to measure (env.backend)")
    parser.add_argument("--against", choices=["jaxmarl"], default=None,
                        help="also measure JaxMARL's Hanabi at the same N, in the same run "
                             f"(needs: {JAXMARL_INSTALL})")
    args = parser.parse_args()
    if args.sizes is None:
        args.sizes = [256, 2048, 8192] if args.against else [1, 64, 256, 2048, 8192]
    if args.against == "jaxmarl":
        load_jaxmarl()                                  # fail before measuring anything

    rows = []
    rl = bench_rl_env(args.seconds, args.seed)
    rows.append(("rl_env (HLE wrapper, encoded)", rl))
    raw = bench_raw(args.seconds, args.seed)
    rows.append(("raw pyhanabi Python API, no encoding", raw))
    raw_cffi = bench_raw_cffi(args.seconds, args.seed)
    rows.append(("raw cffi lib, no encoding", raw_cffi))
    rates: dict[str, dict[str, float]] = {b: {} for b in args.backends}
    jax_rates: dict[str, float] = {}
    for n in args.sizes:
        # Interleaved per N, so a change in the machine's load hits every loop alike.
        for b in args.backends:
            rates[b][str(n)] = bench_env(args.seconds, args.seed, n, backend=b)
            rows.append((f"HanabiVecEnv N={n}, {b} backend", rates[b][str(n)]))
        if args.against == "jaxmarl":
            jax_rates[str(n)] = bench_jaxmarl(args.seconds, args.seed, n)
            rows.append((f"JaxMARL hanabi N={n}, jit + vmap", jax_rates[str(n)]))
    n_op = max(args.sizes)
    op = bench_env(args.seconds, args.seed, n_op, other_play=True, backend=args.backends[0])
    rows.append((f"HanabiVecEnv N={n_op}, {args.backends[0]}, Other-Play", op))

    print(f"{'loop':<44} {'steps/s':>10} {'x raw':>7} {'x rl_env':>9} {'x raw_cffi':>11}")
    for name, rate in rows:
        print(f"{name:<44} {rate:>10.0f} {rate / raw:>7.2f} {rate / rl:>9.2f} "
              f"{rate / raw_cffi:>11.2f}")
    first = args.backends[0]
    result: dict[str, object] = {
        "rl_env_steps_per_s": round(rl, 1),
        "raw_steps_per_s": round(raw, 1),
        # The first backend's rates (the C backend by default), as before backends existed.
        "env_steps_per_s": {k: round(v, 1) for k, v in rates[first].items()},
        "env_backend": first,
        "raw_cffi_steps_per_s": round(raw_cffi, 1),
        f"env_other_play_steps_per_s_{n_op}": round(op, 1),
        "seconds_per_measurement": args.seconds,
    }
    if "python" in rates and first != "python":
        result["env_python_steps_per_s"] = {k: round(v, 1) for k, v in rates["python"].items()}
    if jax_rates:
        jax, jaxmarl = load_jaxmarl()
        result["jaxmarl_steps_per_s"] = {k: round(v, 1) for k, v in jax_rates.items()}
        result["env_over_jaxmarl"] = {k: round(rates[first][k] / v, 2)
                                      for k, v in jax_rates.items()}
        result["jaxmarl_version"] = getattr(jaxmarl, "__version__", "?")
        result["jax_version"] = jax.__version__
    print(json.dumps(result))


if __name__ == "__main__":
    main()
