"""Acting apart from recording: `BatchedPolicies` steps each policy's network on its slots
exactly as the network stepped alone would, and the evaluator's greedy games are the rollout
worker's, played through the same acting code without touching a worker."""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest
import torch

from agents.r2d2 import ExplorationConfig, NetworkConfig, RecurrentQNet
from envs.hanabi import HanabiConfig, HanabiVecEnv
from pbt.base.core import Match, Snapshot
from pbt.evaluation import Evaluator
from pbt.policies import BatchedPolicies
from pbt.rollout import RolloutWorker

ENV = HanabiConfig(colors=2, ranks=2, hand_size=2, max_information_tokens=3, max_life_tokens=1)
NET = NetworkConfig(ff_hidden=16, lstm_hidden=16, lstm_layers=1)
GREEDY = ExplorationConfig(mode="greedy")


def _net(cfg: NetworkConfig, seed: int, dims=(9, 5, 2)) -> RecurrentQNet:
    torch.manual_seed(seed)
    return RecurrentQNet(*dims, cfg).eval()


def _weights(pid: int) -> dict:
    env = HanabiVecEnv(ENV, 1, seed=0)
    return _net(NET, 10 + pid, (env.obs_dim, env.num_actions, env.hand_size)).state_dict()


def test_mixed_sizes_act_as_each_network_alone():
    """Slots of two policies with different LSTM sizes, interleaved, with a reset midway: each
    slot's moves and state are those of its network stepped alone on that slot."""
    small = NetworkConfig(ff_hidden=6, lstm_hidden=4, lstm_layers=1)
    big = NetworkConfig(ff_hidden=5, lstm_hidden=7, lstm_layers=2)
    nets = {0: _net(small, 0), 1: _net(big, 1)}
    refs = {p: _net(c, p) for p, c in ((0, small), (1, big))}  # same weights, own state
    slot_policy = np.array([0, 1, 1, 0, 1, 0])
    pol = BatchedPolicies(nets, 6, GREEDY, seed=0)
    pol.assign(slice(None), slot_policy)
    assert pol.h.shape == (2, 6, 7)  # padded to the largest [L, H]
    states = [refs[int(p)].initial_state(1) for p in slot_policy]
    rng = np.random.default_rng(0)
    for t in range(8):
        obs = rng.integers(0, 2, (6, 9), dtype=np.uint8)                 # [S, D]
        legal = rng.random((6, 5)) < 0.6                                 # [S, A]
        legal[:, 0] = True
        if t == 4:
            pol.reset(np.array([1, 4]))
            for s in (1, 4):
                states[s] = refs[1].initial_state(1)
        actions, logp = pol.act(obs, legal)
        assert actions.shape == (6,) and (logp == 0).all()
        for s, p in enumerate(slot_policy):
            q, states[s] = refs[int(p)].step(torch.from_numpy(obs[s:s + 1]).float(),
                                             torch.from_numpy(legal[s:s + 1]), states[s])
            assert actions[s] == int(q.masked_fill(~torch.from_numpy(legal[s:s + 1]), -np.inf).argmax())
            L, H = refs[int(p)].cfg.lstm_layers, refs[int(p)].cfg.lstm_hidden
            torch.testing.assert_close(pol.h[:L, s:s + 1, :H], states[s][0])
            assert pol.h[L:, s].abs().sum() == 0 and pol.h[:, s, H:].abs().sum() == 0


def test_load_takes_only_newer_snapshots_of_its_policies():
    pol = BatchedPolicies({0: _net(NET, 0), 1: _net(NET, 1)}, 2, GREEDY, seed=0)
    w = _net(NET, 5).state_dict()
    assert pol.versions == {0: -1, 1: -1}
    assert pol.load(Snapshot(0, 3, w)) and pol.versions[0] == 3
    torch.testing.assert_close(pol.nets[0].adv.bias, w["adv.bias"])
    assert not pol.load(Snapshot(0, 3, _net(NET, 6).state_dict()))  # not newer: kept
    torch.testing.assert_close(pol.nets[0].adv.bias, w["adv.bias"])
    assert not pol.load(Snapshot(7, 9, w))  # not one of its policies
    assert pol.versions == {0: 3, 1: -1}


def test_slots_need_a_known_policy():
    pol = BatchedPolicies({0: _net(NET, 0)}, 4, GREEDY, seed=0)
    with pytest.raises(ValueError, match=r"no network for policies \[3\]"):
        pol.assign(slice(0, 2), (0, 3))
    pol.assign(slice(0, 2), (0, 0))
    legal = np.ones((4, 5), bool)
    with pytest.raises(RuntimeError, match=r"slots \[2, 3\] have no policy"):
        pol.act(np.zeros((4, 9), np.uint8), legal)
    legal[3] = False
    with pytest.raises(ValueError, match=r"rows \[3\] have no legal move"):
        pol.act(np.zeros((4, 9), np.uint8), legal)
    with pytest.raises(ValueError, match="epsilons must be in"):
        BatchedPolicies({0: _net(NET, 0)}, 2, ExplorationConfig(mode="epsilon"), 0,
                        epsilons=np.array([0.5, 1.5]))


def test_evaluator_plays_one_greedy_game_per_slot():
    ev = Evaluator(ENV, {0: NET, 1: NET}, {0: _weights(0), 1: _weights(1)})
    rec = ev.play((0, 1), 6, seed=4)
    scores, lengths, moves = rec.scores, rec.lengths, rec.moves
    assert scores.shape == (6,) and rec.bombed.shape == (6,) and (lengths > 0).all()
    assert (scores[rec.bombed] == 0).all()  # HLE: bombing out zeroes the score
    assert moves.shape == (6, lengths.max())
    for g in range(6):
        assert (moves[g, : lengths[g]] >= 0).all() and (moves[g, lengths[g]:] == -1).all()
    # same seed, same games: nothing of one call is left in the evaluator for the next
    again = ev.play((0, 1), 6, seed=4)
    np.testing.assert_array_equal(again.moves, moves)
    with pytest.raises(ValueError, match=r"seats name policies \[2\]"):
        ev.play((0, 2), 2, seed=0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_evaluator_games_are_the_rollout_workers_greedy_games(seed):
    """One slot: the worker's first SP episode (greedy) is the evaluator's game on that seed."""
    worker = RolloutWorker(0, ENV, NET, GREEDY, [0], 1, seed=seed)
    worker.set_matches([Match((0, 0), "sp")])
    worker.set_snapshots([Snapshot(0, 1, _weights(0))])
    episodes, _ = worker.run(40)
    ep = episodes[0]
    rec = Evaluator(ENV, {0: NET}, {0: _weights(0)}).play((0, 0), 1, seed=seed)
    taken = ep.action[np.arange(ep.length), ep.acting.astype(np.int64)]
    np.testing.assert_array_equal(rec.moves[0], taken)
    assert rec.scores[0] == ep.score and rec.lengths[0] == ep.length


def _imports(path: Path) -> set[str]:
    """Modules a file imports (absolute names, `from a import b` as both a and a.b)."""
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            out |= {node.module} | {f"{node.module}.{a.name}" for a in node.names}
    return out


def test_acting_and_analysis_import_nothing_above_them():
    """Acting knows nothing of who records or evaluates; the tables and figures know nothing of
    how games are played (pbt.evaluation imports pbt.analysis, never the reverse)."""
    root = Path(__file__).resolve().parent.parent / "pbt"
    above = {"pbt.rollout", "pbt.evaluation", "pbt.report", "pbt.runner", "pbt.ray_runtime"}
    assert not _imports(root / "policies.py") & above
    assert not {m for m in _imports(root / "analysis.py") if m.startswith("pbt")}
    assert not _imports(root / "evaluation.py") & {"pbt.rollout", "pbt.report"}
