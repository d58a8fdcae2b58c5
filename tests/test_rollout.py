"""The rollout worker's episodes are exactly what the env and the networks produced."""

from __future__ import annotations

import collections

import numpy as np
import pytest
import torch

from agents.r2d2 import ExplorationConfig, NetworkConfig, RecurrentQNet, policy_log_probs
from envs.hanabi import HanabiConfig, HanabiVecEnv
from pbt.base.core import Match, Snapshot
from pbt.rollout import RolloutWorker
from replay.prioritized import PrioritizedEpisodeReplay, ReplayConfig

ENV = HanabiConfig(colors=2, ranks=2, hand_size=2, max_information_tokens=3, max_life_tokens=1,
                   other_play=True)
NET = NetworkConfig(ff_hidden=16, lstm_hidden=16, lstm_layers=1)


def _snapshots(policy_ids, seed=0):
    env = HanabiVecEnv(ENV, 1, seed=0)
    snaps = []
    for pid in policy_ids:
        torch.manual_seed(seed + pid)
        net = RecurrentQNet(env.obs_dim, env.num_actions, env.hand_size, NET)
        snaps.append(Snapshot(pid, 3 + pid, {k: v.clone() for k, v in net.state_dict().items()}))
    return snaps


def _worker(num_games, matches, mode="boltzmann", seed=7, policy_ids=(0, 1, 2)):
    w = RolloutWorker(0, ENV, NET, ExplorationConfig(mode=mode, act_temperature=0.7), list(policy_ids),
                      num_games, seed=seed)
    w.set_matches(matches)
    w.set_snapshots(_snapshots(policy_ids))
    return w


def test_episodes_replay_in_a_fresh_env_move_by_move():
    """One game slot: the episodes, in order, are the env's trajectory from the same seed."""
    w = _worker(1, [Match((0, 0), "sp"), Match((0, 2), "xp")])
    episodes, stats = w.run(120)
    assert len(episodes) >= 3 and stats.num_episodes == len(episodes)
    assert [r.score for r in stats.summaries()] == [ep.score for ep in episodes]
    env = HanabiVecEnv(ENV, 1, seed=7)
    out = env.reset()
    for ep in episodes:
        ep.validate()
        np.testing.assert_array_equal(out.colour_perm[0], ep.colour_perm)
        for t in range(ep.length):
            np.testing.assert_array_equal(out.obs[0], ep.obs[t])
            np.testing.assert_array_equal(out.legal[0], ep.legal[t])
            np.testing.assert_array_equal(out.aux[0], ep.aux[t])
            np.testing.assert_array_equal(out.aux_mask[0], ep.aux_mask[t])
            assert out.acting[0] == ep.acting[t]
            out = env.step(ep.action[t][None].astype(np.int64))
            assert out.reward[0] == ep.reward[t]
            assert bool(out.done[0]) == (t == ep.length - 1)
        assert out.score[0] == ep.score


def test_behaviour_log_probs_match_a_full_sequence_forward():
    """Step-by-step acting (LSTM state per slot, reset between games) equals the learner's view."""
    w = _worker(4, [Match((0, 0), "sp"), Match((1, 2), "xp"), Match((2, 2), "sp")])
    episodes, _ = w.run(60)
    nets = {s.policy_id: s for s in _snapshots((0, 1, 2))}
    checked = 0
    for ep in episodes:
        for seat in (0, 1):
            net = RecurrentQNet(ENV_DIMS[0], ENV_DIMS[1], ENV_DIMS[2], NET)
            net.load_state_dict(nets[ep.policy_ids[seat]].weights)
            obs = torch.from_numpy(ep.obs[:, seat]).float()[:, None]          # [T, 1, D]
            legal = torch.from_numpy(ep.legal[:, seat])[:, None]              # [T, 1, A]
            with torch.no_grad():
                q, _, _ = net(obs, legal)
            logp = policy_log_probs(q[:, 0], legal[:, 0], 0.7)                 # [T, A]
            steps = np.flatnonzero(ep.acting == seat)
            taken = torch.from_numpy(ep.action[steps, seat].astype(np.int64))
            expect = logp[torch.from_numpy(steps), taken].numpy()
            np.testing.assert_allclose(ep.logp_mu[steps], expect, rtol=1e-4, atol=1e-5)
            checked += len(steps)
    assert checked > 20


ENV_DIMS = (lambda e: (e.obs_dim, e.num_actions, e.hand_size))(HanabiVecEnv(ENV, 1, seed=0))


def test_matches_seats_versions_and_replay_acceptance():
    matches = [Match((0, 0), "sp"), Match((0, 2), "xp"), Match((1, 2), "xp"), Match((2, 2), "sp")]
    w = _worker(8, matches, mode="epsilon")
    episodes, stats = w.run(200)
    kinds = collections.Counter((ep.kind, ep.policy_ids) for ep in episodes)
    assert kinds[("xp", (0, 2))] > 0 and kinds[("xp", (2, 0))] > 0  # both seat orders occur
    assert set(kinds) <= {("sp", (0, 0)), ("sp", (2, 2)), ("xp", (0, 2)), ("xp", (2, 0)),
                          ("xp", (1, 2)), ("xp", (2, 1))}
    for ep in episodes:
        assert ep.policy_versions == tuple(3 + p for p in ep.policy_ids)
        assert ep.worker == 0
    buf = PrioritizedEpisodeReplay(ReplayConfig(capacity=1000), seed=0, kind="xp", owner=2)
    for ep in episodes:
        if ep.kind == "xp":
            buf.add(ep)
    batch = buf.sample(4)
    own = batch.policy_ids == 2
    np.testing.assert_array_equal(batch.train_seat, own)
    assert stats.env_steps == 200 * 8


def test_run_requires_matches_and_snapshots():
    w = RolloutWorker(0, ENV, NET, ExplorationConfig(), [0, 1], 2, seed=0)
    with pytest.raises(RuntimeError, match="set_matches"):
        w.run(1)
    w.set_matches([Match((0, 0), "sp")])
    with pytest.raises(RuntimeError, match="no snapshot"):
        w.run(1)
    with pytest.raises(ValueError, match="names policy 5"):
        w.set_matches([Match((5, 5), "sp")])
