"""Exact self-play figures of trained networks on the signalling game, by enumeration.

The signalling game (envs/signal_game.py) without Other-Play has K^R chance outcomes and
((M + 1) K)^R move sequences: 1,296 trajectories at the configs/zsc sizes (3 cards, 3
signals, 2 rounds). `pbt.eq7.signal_game` lists them. `member_logs` drives a network through
all of them at once, one env slot per trajectory, with the cards set (`reset_with_cards`) and
each move forced to the trajectory's, and records the log-probability its softmax head
(softmax(Q / temperature) over legal moves, `agents.r2d2.policy_log_probs`, the policy
TrajeDi differentiates) gives the forced move, and whether it is the greedy move. Both seats'
LSTMs step on every move, as in evaluation and rollouts.

From these, with no sampling noise:

- the population JSD_gamma of eq. 5 (`pbt.eq7.jsd_gamma_logs`), the quantity the learners'
  TensorBoard `trajedi/jsd_mean` estimates from one replay batch (its last logged value is
  one noisy draw, and can be negative);
- each member's greedy self-play score (the sum over the trajectories every one of whose
  moves is greedy, of chance x return), what the final evaluation estimates from its games.

Used by `launch/guard_table.py` (issue 22's targets on configs/zsc). No Ray; torch only
inside the functions that run networks.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from pbt import eq7


class SignalExactError(Exception):
    """A run that cannot be enumerated (a one-line message naming it)."""


@dataclass(frozen=True)
class ExactFigures:
    """Exact self-play figures of a population's members (see the module docstring)."""

    jsd: float
    """Population JSD_gamma (eq. 5) of the members' softmax policies, their own SP games."""
    greedy_sp: list[float]
    """[n] each member's greedy self-play score."""


def enum_game(env_cfg: Any) -> eq7.EnumGame:
    """The trajectory table of a signalling-game config (Other-Play must be off: with it the
    seats see permuted signals and one table per permutation pair would be needed)."""
    from envs.signal_game import SignalGameConfig

    if not isinstance(env_cfg, SignalGameConfig):
        raise SignalExactError(f"exact figures need the signalling game, got {type(env_cfg).__name__}")
    if env_cfg.other_play:
        raise SignalExactError("exact figures need signal.other_play false (Other-Play permutes "
                               "the signals each seat sees)")
    return eq7.signal_game(num_cards=env_cfg.num_cards, num_signals=env_cfg.num_signals,
                           rounds=env_cfg.rounds, guess_reward=float(env_cfg.guess_reward),
                           reveal_cost=float(env_cfg.reveal_cost))


def trajectory_cards(game: eq7.EnumGame, rounds: int) -> np.ndarray:
    """[K, rounds] each trajectory's cards, read from its senders' coarse keys ("send", card)."""
    K = game.mask.shape[0]
    out = np.zeros((K, rounds), np.int64)
    for k in range(K):
        for r in range(rounds):
            key = game.coarse_keys[int(game.coarse_of[int(game.infoset[k, 2 * r])])]
            assert isinstance(key, tuple) and key[0] == "send", key
            out[k, r] = int(key[1])
    return out


def member_logs(net: Any, env_cfg: Any, game: eq7.EnumGame, temperature: float
                ) -> tuple[np.ndarray, np.ndarray]:
    """(lp [K, T] log pi(a_t | history) of the trajectory's move under `net`'s softmax head,
    0 on padding; greedy [K, T] bool, the move is the greedy one, True on padding) for every
    trajectory of `game`, `net` playing both seats. Raises SignalExactError when the env and
    the table disagree (seat to move, or a trajectory's return)."""
    import torch

    from agents.r2d2 import policy_log_probs
    from envs.signal_game import SignalGameVecEnv

    K, T = game.mask.shape
    env = SignalGameVecEnv(env_cfg, K, seed=0)
    lp = np.zeros((K, T))
    greedy = np.ones((K, T), bool)
    score = np.zeros(K)
    try:
        out = env.reset_with_cards(trajectory_cards(game, env.rounds))
        states = [net.initial_state(K), net.initial_state(K)]
        rows = np.arange(K)
        for t in range(T):
            if not game.mask[:, t].all():
                raise SignalExactError(f"{game.name}: trajectories of unequal length")
            acting = out.acting.astype(np.int64)                       # [K]
            if not np.array_equal(acting, game.seat[:, t]):
                raise SignalExactError(f"{game.name}: the env's seat to move at step {t} is not "
                                       "the table's")
            move = game.action[:, t]                                   # [K]
            actions = np.full((K, 2), env.noop, np.int64)
            actions[rows, acting] = move
            for s in (0, 1):
                obs = torch.as_tensor(out.obs[:, s])                   # [K, D]
                legal = torch.as_tensor(out.legal[:, s])               # [K, A] bool
                q, states[s] = net.step(obs, legal, states[s])         # q [K, A]
                mine = acting == s
                if mine.any():
                    logp = policy_log_probs(q.double(), legal, temperature).numpy()   # [K, A], in double: P(tau) sums to 1 to 1e-12
                    best = q.masked_fill(~legal, -float("inf")).argmax(dim=1).numpy()  # [K]
                    lp[mine, t] = logp[rows[mine], move[mine]]
                    greedy[mine, t] = best[mine] == move[mine]
            out = env.step(actions)
            score += out.reward
        if not out.done.all():
            raise SignalExactError(f"{game.name}: the env's games did not end with the table's")
    finally:
        env.close()
    if not np.allclose(score, game.ret):
        raise SignalExactError(f"{game.name}: the env's returns differ from the table's")
    return lp, greedy


def figures(nets: Sequence[Any], env_cfg: Any, temperature: float, gamma: float) -> ExactFigures:
    """`ExactFigures` of the members `nets` (each a RecurrentQNet in eval mode)."""
    game = enum_game(env_cfg)
    logs = [member_logs(net, env_cfg, game, temperature) for net in nets]
    lp = np.stack([x[0] for x in logs])                                # [n, K, T]
    greedy_sp = [float((game.env_prob * g.all(axis=1)) @ game.ret) for _, g in logs]
    jsd = eq7.jsd_gamma_logs(lp, game.mask, game.env_prob, gamma) if len(nets) >= 2 else float("nan")
    return ExactFigures(jsd=jsd, greedy_sp=greedy_sp)


def run_figures(run: Path) -> ExactFigures | None:
    """`ExactFigures` of a pool run's members at its last checkpoint, with the run's own
    temperature and TrajeDi gamma; None when the run is not on the signalling game."""
    import torch

    from pbt.checkpoint import open_checkpoint
    from pbt.report import EvaluateError, agent_nets, load_run

    try:
        ckpt, env_cfg, members = load_run(run, "members")
    except EvaluateError as err:
        raise SignalExactError(f"{run}: {err}") from None
    config = open_checkpoint(ckpt).config
    if config.get("game") != "signal":
        return None
    with torch.no_grad():
        return figures(agent_nets(env_cfg, members), env_cfg, float(config["learner"]["temperature"]),
                       float(config["learner"]["trajedi"]["gamma"]))
