"""Evaluation games: greedy play of fixed pairings on fixed seeds, Ray-free.

Evaluation uses the training code paths (the batched env and the acting of
`pbt.policies.BatchedPolicies`, which the rollout worker also plays with) with
greedy moves, fixed seats and true colours (Other-Play permutations are a
training device, not part of the game; the hidden last action is a game
variant and stays as configured). `Evaluator` plays; it records moves and
scores, not episodes.

Policies of one call may have different network sizes (`play_pairs`'s
``net_cfgs``): agents trained by different runs of one method meet in
cross-play. Figures and tables over the results are in `pbt.analysis`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import torch

from agents.r2d2 import ExplorationConfig, NetworkConfig, RecurrentQNet
from envs.factory import EnvConfig, make_vec_env
from envs.vec_env import VecEnv
from pbt.analysis import eval_figures
from pbt.base.core import MAX_EVAL_SEED as MAX_SEED  # where callers import it from
from pbt.base.core import policy_name
from pbt.policies import BatchedPolicies, acting_device


@dataclass
class PairResult:
    """Games of one ordered pairing: `seats[0]` plays seat 0, `seats[1]` seat 1."""

    seats: tuple[int, int]
    """(policy id in seat 0, policy id in seat 1)."""
    scores: np.ndarray
    """[G] int final score of each game."""
    lengths: np.ndarray
    """[G] int moves per game."""
    moves: np.ndarray
    """[G, T_max] int16 acting seat's move per step, -1 after the end."""
    max_score: int
    """The variant's perfect score."""
    bombed: np.ndarray | None = None
    """[G] bool: the game ended by losing the last life token (None: not recorded)."""

    @property
    def mean(self) -> float:
        return float(self.scores.mean())

    @property
    def sem(self) -> float:
        n = len(self.scores)
        return float(self.scores.std(ddof=1) / np.sqrt(n)) if n > 1 else float("nan")

    @property
    def perfect_rate(self) -> float:
        return float((self.scores == self.max_score).mean())

    @property
    def zero_rate(self) -> float:
        """Games scoring 0 (bombing out, or running out of cards with nothing played)."""
        return float((self.scores == 0).mean())

    @property
    def bomb_rate(self) -> float:
        """Games lost by losing the last life token (the env's end-of-game status)."""
        if self.bombed is None:
            raise ValueError(f"PairResult {self.seats}: no end-of-game reasons recorded")
        return float(self.bombed.mean())


@dataclass
class GameRecords:
    """One game per slot of an `Evaluator.play` call."""

    scores: np.ndarray
    """[N] int64 final scores."""
    lengths: np.ndarray
    """[N] int64 moves per game."""
    moves: np.ndarray
    """[N, T_max] int16 acting seat's move per step (own colour frame), -1 after the end."""
    bombed: np.ndarray
    """[N] bool: the game ended by losing the last life token."""


class Evaluator:
    """Greedy games of fixed seat pairings between policies of given weights.

    `weights[pid]` is a network state_dict; its network has the sizes `net_cfgs[pid]`. The
    networks are built and loaded once; each `play` deals its own games. `env_cfg` is used
    as given (`play_pairs` turns Other-Play off).
    """

    def __init__(self, env_cfg: EnvConfig, net_cfgs: Mapping[int, NetworkConfig], weights: Mapping[int, Any],
                 device: str | torch.device = "cpu"):
        missing = sorted(set(weights) - set(net_cfgs))
        if missing:
            raise ValueError(f"Evaluator: no network config for policies {missing}")
        self.env_cfg = env_cfg
        self.device = acting_device(device)
        self.greedy = ExplorationConfig(mode="greedy")
        probe = make_vec_env(env_cfg, 1, seed=0)
        dims = (probe.obs_dim, probe.num_actions, probe.hand_size)
        self.max_score = int(probe.max_score)
        probe.close()
        self.nets: dict[int, RecurrentQNet] = {}
        for pid in sorted(weights):
            net = RecurrentQNet(*dims, net_cfgs[pid])
            net.load_state_dict(weights[pid])
            self.nets[pid] = net.to(self.device).eval()

    def play(self, seats: tuple[int, int], num_games: int, seed: int, max_moves: int = 500) -> GameRecords:
        """Exactly one game in each of `num_games` slots of an env seeded `seed`, `seats[s]`
        in seat s of every game (never swapped).

        A slot whose game ended keeps playing new games (ignored), so every step acts on the
        same batch. A game still running after `max_moves` raises (a policy stuck in a loop
        is a bug)."""
        unknown = sorted(set(seats) - set(self.nets))
        if unknown:
            raise ValueError(f"Evaluator.play: seats name policies {unknown}; it holds {sorted(self.nets)}")
        n = int(num_games)
        env = make_vec_env(self.env_cfg, n, seed=seed)
        try:
            # the torch generator is never drawn from: greedy moves are not sampled
            policies = BatchedPolicies({pid: self.nets[pid] for pid in sorted(set(seats))}, 2 * n,
                                       self.greedy, seed, self.device)
            policies.assign(slice(None), np.tile(np.asarray(seats, np.int64), n))  # slot 2g + s: seats[s]
            return self._play(env, policies, n, max_moves)
        finally:
            env.close()

    @staticmethod
    def _play(env: VecEnv, policies: BatchedPolicies, n: int, max_moves: int) -> GameRecords:
        rows = np.arange(n)
        scores = np.zeros(n, np.int64)
        bombed = np.zeros(n, bool)
        lengths = np.zeros(n, np.int64)
        moves = np.full((n, max_moves), -1, np.int16)
        running = np.ones(n, bool)
        out = env.reset()
        for step in range(max_moves):
            actions, _ = policies.act(out.obs, out.legal)
            actions = actions.reshape(n, 2)
            taken = actions[rows, out.acting.astype(np.int64)]
            moves[running, step] = taken[running]
            out = env.step(actions)
            ended = out.done & running
            scores[ended] = out.score[ended]
            bombed[ended] = out.bombed[ended]
            lengths[ended] = step + 1
            running &= ~out.done
            policies.reset(np.repeat(out.done, 2))  # a slot's next game starts from a fresh LSTM
            if not running.any():
                return GameRecords(scores, lengths, moves[:, : int(lengths.max())], bombed)
        raise RuntimeError(f"Evaluator.play: {int(running.sum())} games still running after "
                           f"{max_moves} moves")


def play_pairs(env_cfg: EnvConfig, net_cfg: NetworkConfig, weights: Mapping[int, Any],
               pairs: Sequence[tuple[int, int]], games: int, seed: int, batch: int = 256,
               progress: Callable[[int, int], None] | None = None,
               net_cfgs: Mapping[int, NetworkConfig] | None = None,
               device: str | torch.device = "cpu") -> dict[tuple[int, int], PairResult]:
    """Play `games` greedy games for each ordered pair of policy ids.

    `weights[pid]` is a network state_dict; its network has the sizes
    `net_cfgs[pid]` where given, else `net_cfg`. Games are played in chunks
    of at most `batch` parallel games; chunk k of every pairing uses env seed
    ``seed * 1000 + k``, so all pairings see the same decks (for the same
    moves). `progress(games_done, games_total)` is called after each chunk. `device`: where
    the networks act ('cpu', 'cuda', or 'auto' as `pbt.rollout.RolloutConfig.device`; greedy
    moves are the same up to floating-point ties).
    """
    if games < 1 or batch < 1:
        raise ValueError(f"play_pairs: games and batch must be >= 1, got games={games}, batch={batch}")
    if not 0 <= seed <= MAX_SEED:
        raise ValueError(f"play_pairs: seed must be in [0, {MAX_SEED}], got {seed}")
    missing = sorted({p for pair in pairs for p in pair} - set(weights))
    if missing:
        raise ValueError(f"play_pairs: pairs name policies {missing} that `weights` lacks "
                         f"(it holds {sorted(weights)})")
    env_cfg = dataclasses.replace(env_cfg, other_play=False)
    cfgs = {pid: (net_cfgs or {}).get(pid, net_cfg) for pid in weights}
    played = sorted({p for pair in pairs for p in pair})
    evaluator = Evaluator(env_cfg, cfgs, {pid: weights[pid] for pid in played}, device)
    results: dict[tuple[int, int], PairResult] = {}
    done_games, total = 0, games * len(pairs)
    for pair in pairs:
        pair = (int(pair[0]), int(pair[1]))
        scores, lengths, moves, bombed = [], [], [], []
        for k, start in enumerate(range(0, games, batch)):
            n = min(batch, games - start)
            games_ = evaluator.play(pair, n, seed * 1000 + k)
            scores.append(games_.scores)
            lengths.append(games_.lengths)
            moves.append(games_.moves)
            bombed.append(games_.bombed)
            done_games += n
            if progress is not None:
                progress(done_games, total)
        width = max(m.shape[1] for m in moves)
        moves = [np.pad(m, ((0, 0), (0, width - m.shape[1])), constant_values=-1) for m in moves]
        results[pair] = PairResult(pair, np.concatenate(scores), np.concatenate(lengths),
                                   np.concatenate(moves), evaluator.max_score, np.concatenate(bombed))
    return results


def population_pairs(n_members: int, br: int | None) -> list[tuple[int, int]]:
    """SP of every policy and XP of every member with the BR in both seat orders."""
    ids = list(range(n_members)) + ([br] if br is not None else [])
    pairs = [(p, p) for p in ids]
    if br is not None:
        for i in range(n_members):
            pairs += [(i, br), (br, i)]
    return pairs


def summarize(results: Mapping[tuple[int, int], PairResult], n_members: int, br: int | None
              ) -> dict[str, float]:
    """TensorBoard scalars: eval/sp/<p>, eval/xp/<member> (both seat orders), eval/xp_mean, and
    per policy's SP games eval/perfect_rate/<p>, eval/zero_rate/<p>, eval/bomb_rate/<p>."""
    out: dict[str, float] = {}
    for (a, b), r in results.items():
        if a == b:
            name = policy_name(a, n_members)
            out[f"eval/sp/{name}"] = r.mean
            out[f"eval/perfect_rate/{name}"] = r.perfect_rate
            out[f"eval/zero_rate/{name}"] = r.zero_rate
            if r.bombed is not None:
                out[f"eval/bomb_rate/{name}"] = r.bomb_rate
    if br is not None:
        xp = []
        for i in range(n_members):
            both = [results[p].scores for p in ((i, br), (br, i)) if p in results]
            if both:
                v = float(np.concatenate(both).mean())
                out[f"eval/xp/{policy_name(i, n_members)}"] = v
                xp.append(v)
        if xp:
            out["eval/xp_mean"] = float(np.mean(xp))
    return out


def evaluation_report(env_cfg: EnvConfig, net_cfg: NetworkConfig, weights: Mapping[int, Any],
                      n_members: int, br: int | None, games: int, seed: int, figures: bool,
                      device: str | torch.device = "cpu") -> tuple[dict[str, float], dict[str, bytes]]:
    """A training run's periodic evaluation: scalars (`summarize`) and, if `figures`, the XP
    matrix and conditional action matrices as PNG bytes by TensorBoard tag; played on `device`."""
    results = play_pairs(env_cfg, net_cfg, weights, population_pairs(n_members, br), games, seed,
                         device=device)
    images: dict[str, bytes] = {}
    if figures:
        env = make_vec_env(env_cfg, 1, seed=0)
        names = {p: policy_name(p, n_members) for p in sorted(weights)}
        images = eval_figures(results, names, env.move_names())
        env.close()
    return summarize(results, n_members, br), images
