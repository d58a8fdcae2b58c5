"""Evaluation games: greedy play of fixed pairings on fixed seeds, Ray-free.

Evaluation uses the training code paths (the batched env and
`RolloutWorker`'s acting) with greedy moves and true colours (Other-Play
permutations are a training device, not part of the game; the hidden last
action is a game variant and stays as configured).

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

from agents.r2d2 import ExplorationConfig, NetworkConfig, RecurrentQNet, State
from envs.factory import EnvConfig, make_vec_env
from pbt.core import policy_name
from pbt.rollout import RolloutWorker

MAX_SEED = 2**32 - 1
"""Largest evaluation seed (the smallest is 0, as for every env seed). Chunk k of a pairing
plays env seed ``seed * 1000 + k``, which also seeds a torch generator (at most 2^64 - 1);
32 bits keep every chunk's seed far inside that for any number of games."""


@dataclass
class PairResult:
    """Games of one ordered pairing: `seats[0]` plays seat 0, `seats[1]` seat 1."""

    seats: tuple[int, int]
    scores: np.ndarray    # [G] int
    lengths: np.ndarray   # [G] int
    moves: np.ndarray     # [G, T_max] int16 acting seat's move per step, -1 after the end
    max_score: int
    bombed: np.ndarray | None = None  # [G] bool: game ended by losing the last life token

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


class PaddedStateNet:
    """A `RecurrentQNet` acting inside an LSTM state padded to a larger [L, B, H].

    A `RolloutWorker` keeps one state tensor for all its slots, shaped by its
    first network; policies with smaller LSTMs read and write the leading
    ``[:lstm_layers, :, :lstm_hidden]`` block of it and leave the rest at 0.
    """

    def __init__(self, net: RecurrentQNet, layers: int, hidden: int):
        if net.cfg.lstm_layers > layers or net.cfg.lstm_hidden > hidden:
            raise ValueError(f"PaddedStateNet: network LSTM [{net.cfg.lstm_layers}, {net.cfg.lstm_hidden}] "
                             f"does not fit the padded state [{layers}, {hidden}]")
        self.net, self.layers, self.hidden = net, layers, hidden

    def load_state_dict(self, state: Mapping[str, Any]) -> Any:
        return self.net.load_state_dict(state)

    def initial_state(self, batch_size: int) -> State:
        z = self.net.adv.weight.new_zeros((self.layers, batch_size, self.hidden))
        return z, z.clone()

    def step(self, obs: torch.Tensor, legal: torch.Tensor, state: State) -> tuple[torch.Tensor, State]:
        """obs [B, D], legal [B, A], state each [layers, B, hidden] -> q [B, A], padded state."""
        L, H = self.net.cfg.lstm_layers, self.net.cfg.lstm_hidden
        h, c = state
        q, (h1, c1) = self.net.step(obs, legal, (h[:L, :, :H].contiguous(), c[:L, :, :H].contiguous()))
        h_out, c_out = torch.zeros_like(h), torch.zeros_like(c)
        h_out[:L, :, :H] = h1
        c_out[:L, :, :H] = c1
        return q, (h_out, c_out)


def _worker_for(env_cfg: EnvConfig, net_cfgs: Mapping[int, NetworkConfig], weights: Mapping[int, Any],
                ids: Sequence[int], n: int, seed: int, device: str | torch.device = "cpu") -> RolloutWorker:
    """A greedy evaluation worker holding `ids`' networks, each of its own size, on `device`."""
    cfgs = [net_cfgs[pid] for pid in ids]
    worker = RolloutWorker(-1, env_cfg, cfgs[0], ExplorationConfig(mode="greedy"), ids, n, seed=seed,
                           record=False, device=device)
    if any(c != cfgs[0] for c in cfgs[1:]):
        layers = max(c.lstm_layers for c in cfgs)
        hidden = max(c.lstm_hidden for c in cfgs)
        env = worker.env
        for pid, cfg in zip(ids, cfgs, strict=True):
            net = RecurrentQNet(env.obs_dim, env.num_actions, env.hand_size, cfg) if cfg != cfgs[0] \
                else worker.nets[pid]
            worker.nets[pid] = PaddedStateNet(net.to(worker.device).eval(), layers, hidden)  # type: ignore[assignment]
        worker.h, worker.c = worker.nets[ids[0]].initial_state(2 * n)  # [L_max, 2N, H_max]
    for pid in ids:
        worker.nets[pid].load_state_dict(weights[pid])
        worker.versions[pid] = 0
    return worker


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
    results: dict[tuple[int, int], PairResult] = {}
    done_games, total = 0, games * len(pairs)
    for pair in pairs:
        pair = (int(pair[0]), int(pair[1]))
        ids = sorted(set(pair))
        scores, lengths, moves, bombed = [], [], [], []
        for k, start in enumerate(range(0, games, batch)):
            n = min(batch, games - start)
            worker = _worker_for(env_cfg, cfgs, weights, ids, n, seed * 1000 + k, device)
            games_ = worker.play_one_game_per_slot(pair)
            scores.append(games_.scores)
            lengths.append(games_.lengths)
            moves.append(games_.moves)
            bombed.append(games_.bombed)
            max_score = worker.env.max_score
            worker.env.close()
            done_games += n
            if progress is not None:
                progress(done_games, total)
        width = max(m.shape[1] for m in moves)
        moves = [np.pad(m, ((0, 0), (0, width - m.shape[1])), constant_values=-1) for m in moves]
        results[pair] = PairResult(pair, np.concatenate(scores), np.concatenate(lengths),
                                   np.concatenate(moves), max_score, np.concatenate(bombed))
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
    from pbt.analysis import eval_figures

    results = play_pairs(env_cfg, net_cfg, weights, population_pairs(n_members, br), games, seed,
                         device=device)
    images: dict[str, bytes] = {}
    if figures:
        env = make_vec_env(env_cfg, 1, seed=0)
        names = {p: policy_name(p, n_members) for p in sorted(weights)}
        images = eval_figures(results, names, env.move_names())
        env.close()
    return summarize(results, n_members, br), images
