"""The real learner learns: a memory task that needs the LSTM (fast) and a tiny Hanabi (slow).

Both feed the learner through the real prioritized replay (add -> sample ->
update -> update_priorities), acting with the real network and select_actions.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from agents.learner import LearnerConfig, R2D2Learner
from agents.r2d2 import ExplorationConfig, NetworkConfig, RecurrentQNet, select_actions
from pbt.base.core import Episode, Match
from replay import PrioritizedEpisodeReplay, ReplayConfig

# ---------------------------------------------------------------- memory task
#
# A two-seat game of T moves, seats alternating from seat 0. At step 0 both
# seats see a random cue c in {0, 1}; afterwards the cue bits are zero. Steps
# 0..T-2 offer the acting seat one move ("pass", 0); at the last step the
# acting seat (seat (T-1) % 2) chooses 0 or 1 and the team scores 1 iff it
# names c. The last step's observation is the same for both cues, so any
# policy that sees only the current observation (a feed-forward net, or the
# LSTM with its state zeroed) names c with probability exactly 1/2.

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


T_MEM, D_MEM, A_MEM = 8, 4, 3  # obs bits: cue0, cue1, last-step flag, constant 1; moves: 0, 1, no-op
NOOP = A_MEM - 1


def memory_obs(cues: np.ndarray) -> np.ndarray:
    """[G] cues -> [T, G, 2, D] uint8 observations (both seats see the same)."""
    G = cues.shape[0]
    obs = np.zeros((T_MEM, G, 2, D_MEM), np.uint8)
    obs[0, np.arange(G), :, cues] = 1
    obs[T_MEM - 1, :, :, 2] = 1
    obs[..., 3] = 1
    return obs


def memory_legal(t: int) -> np.ndarray:
    """[2, A] legal moves at step t."""
    legal = np.zeros((2, A_MEM), bool)
    s = t % 2
    legal[s, :2 if t == T_MEM - 1 else 1] = True
    legal[1 - s, NOOP] = True
    return legal


def play_memory(net: RecurrentQNet, cues: np.ndarray, explore: ExplorationConfig, eps: float,
                gen: torch.Generator, zero_state_at_last: bool = False) -> list[Episode]:
    """Play len(cues) games in one batch (2 slots per game); return the episodes."""
    G = cues.shape[0]
    obs = memory_obs(cues)
    state = net.initial_state(2 * G)
    actions = np.zeros((T_MEM, G, 2), np.int16)
    logp_mu = np.zeros((T_MEM, G), np.float32)
    for t in range(T_MEM):
        legal = np.broadcast_to(memory_legal(t), (G, 2, A_MEM))
        legal_t = torch.as_tensor(legal.reshape(2 * G, A_MEM).copy())
        if zero_state_at_last and t == T_MEM - 1:
            state = net.initial_state(2 * G)
        q, state = net.step(torch.as_tensor(obs[t].reshape(2 * G, D_MEM)), legal_t, state)
        a, lp = select_actions(q, legal_t, torch.full((2 * G,), eps), explore, gen)
        actions[t] = a.view(G, 2).numpy()
        logp_mu[t] = lp.view(G, 2)[:, t % 2].numpy()
    s_last = (T_MEM - 1) % 2
    episodes = []
    for g in range(G):
        reward = np.zeros(T_MEM, np.float32)
        reward[-1] = float(actions[-1, g, s_last] == cues[g])
        episodes.append(Episode(
            obs=obs[:, g].copy(), legal=np.stack([memory_legal(t) for t in range(T_MEM)]),
            action=actions[:, g].copy(), acting=(np.arange(T_MEM) % 2).astype(np.int8),
            reward=reward, aux=np.full((T_MEM, 2, 1), 2, np.int8),
            aux_mask=np.zeros((T_MEM, 2, 1), bool), logp_mu=logp_mu[:, g].copy(),
            colour_perm=np.zeros((2, 1), np.int8), policy_ids=(0, 0), policy_versions=(0, 0),
            score=int(reward[-1]), kind="sp"))
    return episodes


def test_memory_task_needs_and_gets_the_lstm():
    # By construction, the decision step's observation does not depend on the cue.
    obs = memory_obs(np.array([0, 1]))
    assert np.array_equal(obs[-1, 0], obs[-1, 1]) and not np.array_equal(obs[0, 0], obs[0, 1])

    net_cfg = NetworkConfig(ff_hidden=32, ff_layers=1, lstm_hidden=32, lstm_layers=1,
                            dueling=True, aux=False)
    # Settings for a quick toy run (not the Hanabi defaults): fast lr and target sync.
    cfg = LearnerConfig(lr=3e-3, discount=0.99, n_step=3, target_sync=25, batch_size=32,
                        aux_weight=0.0, seed=0)
    learner = R2D2Learner(0, 1, D_MEM, A_MEM, 1, net_cfg, cfg)
    replay = PrioritizedEpisodeReplay(ReplayConfig(capacity=2000), seed=0, kind="sp", owner=0)
    actor = RecurrentQNet(D_MEM, A_MEM, 1, net_cfg).eval()
    explore = ExplorationConfig(mode="epsilon")
    gen = torch.Generator().manual_seed(0)
    rng = np.random.default_rng(0)
    for _ in range(120):  # seeds 0-5 solved it by iteration 70 (checked once)
        actor.load_state_dict(learner.snapshot().weights)
        for ep in play_memory(actor, rng.integers(0, 2, 16), explore, 0.3, gen):
            replay.add(ep)
        if len(replay) < 4 * cfg.batch_size:  # warm-up
            continue
        for _ in range(5):
            batch = replay.sample(cfg.batch_size)
            out = learner.update(batch, None, [])
            replay.update_priorities(batch.indices, out["sp_priorities"], batch.generations)

    actor.load_state_dict(learner.snapshot().weights)
    cues = np.array([0, 1] * 100)
    greedy = ExplorationConfig(mode="greedy")
    wins = np.mean([ep.score for ep in play_memory(actor, cues, greedy, 0.0, gen)])
    assert wins >= 0.95, f"memory task: greedy success {wins:.3f} after training"
    # The same trained network with its memory wiped before the decision: exactly chance.
    wiped = np.mean([ep.score for ep in play_memory(actor, cues, greedy, 0.0, gen,
                                                    zero_state_at_last=True)])
    assert wiped == 0.5


# ---------------------------------------------------------------- tiny Hanabi


@pytest.mark.slow
def test_tiny_hanabi_beats_random():
    from envs.hanabi import HanabiConfig
    from pbt.rollout import RolloutWorker

    env_cfg = HanabiConfig(colors=2, ranks=3, hand_size=2, max_information_tokens=3,
                           max_life_tokens=1)
    net_cfg = NetworkConfig(ff_hidden=64, ff_layers=1, lstm_hidden=64, lstm_layers=1, aux=True)
    explore = ExplorationConfig(mode="epsilon", eps_base=0.4, eps_alpha=7.0)
    G = 32

    def worker(exploration: ExplorationConfig, seed: int) -> RolloutWorker:
        w = RolloutWorker(0, env_cfg, net_cfg, exploration, [0], G, seed=seed)
        w.set_matches([Match((0, 0), "sp")])
        return w

    def mean_score(w: RolloutWorker, games: int) -> float:
        scores: list[int] = []
        while len(scores) < games:
            _, stats = w.run(50)
            scores += stats.score.tolist()
        return float(np.mean(scores[:games]))

    train = worker(explore, seed=1)
    dims = (train.env.obs_dim, train.env.num_actions, train.env.hand_size)
    cfg = LearnerConfig(lr=1e-3, target_sync=100, batch_size=32, seed=0)
    learner = R2D2Learner(0, 1, *dims, net_cfg, cfg)
    # Uniform random legal play through the same rollout path (epsilon = 1 in every game).
    rand = worker(ExplorationConfig(mode="epsilon", eps_base=1.0, eps_alpha=0.0), seed=2)
    rand.set_snapshots([learner.snapshot()])
    random_score = mean_score(rand, 400)

    replay = PrioritizedEpisodeReplay(ReplayConfig(capacity=4000), seed=0, kind="sp", owner=0)
    # ~2 minutes on one core; greedy score ~3.4 of 6 by then (random: < 0.1).
    for _ in range(800):
        train.set_snapshots([learner.snapshot()])
        episodes, _ = train.run(10)
        for ep in episodes:
            replay.add(ep)
        if len(replay) < 200:
            continue
        for _ in range(4):
            batch = replay.sample(cfg.batch_size)
            out = learner.update(batch, None, [])
            replay.update_priorities(batch.indices, out["sp_priorities"], batch.generations)

    evaluate = worker(ExplorationConfig(mode="greedy"), seed=3)
    evaluate.set_snapshots([learner.snapshot()])
    trained_score = mean_score(evaluate, 400)
    print(f"tiny Hanabi: random {random_score:.3f}, trained {trained_score:.3f}")
    # Scores lie in [0, 6]; std of a 400-game mean is at most 3 / 20 = 0.15, so a margin of
    # 1.0 point is > 6 standard errors of the difference.
    assert trained_score > random_score + 1.0, (trained_score, random_score)
