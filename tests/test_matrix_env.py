"""The matrix game env (envs/matrix_env.py): the batched env against a plain per-game reference,
the VecEnv contract, errors, config selection, and its eq. 7 analysis (docs/matrix_env.md)."""

from __future__ import annotations

import numpy as np
import pytest

from envs.factory import game_config, game_config_from_dict, game_name, make_vec_env
from envs.matrix_env import DEFAULT_PAYOFF, MatrixEnvConfig, MatrixVecEnv
from envs.vec_env import IllegalActionError
from pbt import eq7
from pbt.base.config import ConfigError, from_dict


class RefGame:
    """One game by the rules, one move at a time, in plain Python lists."""

    def __init__(self, payoff: list[list[int]]):
        self.payoff = payoff
        self.m, self.k = len(payoff), len(payoff[0])
        self.t = 0
        self.row = -1

    def obs(self, s: int) -> list[int]:
        return [int(self.t == 0), int(self.t == 1), int(s == 0), int(s == 1)]

    def legal(self, s: int) -> list[bool]:
        A = self.m + self.k + 1
        if s != self.t:
            return [a == A - 1 for a in range(A)]
        lo, hi = (0, self.m) if self.t == 0 else (self.m, self.m + self.k)
        return [lo <= a < hi for a in range(A)]

    def step(self, a: int) -> tuple[int, bool]:
        """Returns (reward, done); starts the next game itself when done."""
        if self.t == 0:
            self.row, self.t = a, 1
            return 0, False
        r = self.payoff[self.row][a - self.m]
        self.t, self.row = 0, -1
        return r, True


@pytest.mark.parametrize("payoff", [DEFAULT_PAYOFF, [[1, -2], [3, 4], [0, 7]]])
def test_env_matches_reference(payoff):
    N = 7
    env = MatrixVecEnv(MatrixEnvConfig(payoff=[list(r) for r in payoff]), N, seed=3)
    refs = [RefGame(payoff) for _ in range(N)]
    rng = np.random.default_rng(0)
    out = env.reset()
    scores = 0
    for _ in range(40):
        for g, ref in enumerate(refs):
            for s in (0, 1):
                assert out.obs[g, s].tolist() == ref.obs(s)
                assert out.legal[g, s].tolist() == ref.legal(s)
            assert out.acting[g] == ref.t
        assert out.obs.dtype == np.uint8 and out.obs.shape == (N, 2, env.obs_dim)
        assert not out.aux_mask.any() and out.colour_perm.shape == (N, 2, env.num_colors)
        act = np.full((N, 2), env.noop, np.int64)
        for g in range(N):
            s = int(out.acting[g])
            act[g, s] = rng.choice(np.flatnonzero(out.legal[g, s]))
        want = [ref.step(int(act[g, ref.t])) for g, ref in enumerate(refs)]
        out = env.step(act)
        assert out.reward.tolist() == [float(r) for r, _ in want]
        assert out.done.tolist() == [d for _, d in want]
        assert out.score.tolist() == [r if d else 0 for r, d in want]
        assert not out.bombed.any()
        scores += int(out.done.sum())
    assert scores == N * 20           # every game is two moves


def test_contract_and_names():
    env = make_vec_env(MatrixEnvConfig(), 3, seed=0)
    assert isinstance(env, MatrixVecEnv)
    assert env.move_names() == ["S1", "S2", "S3", "S4", "G1", "G2", "G3", "noop"]
    assert (env.num_actions, env.noop, env.max_score, env.hand_size) == (8, 7, 5, 1)
    assert env.game_seeds.shape == (3,)
    env.close()
    with pytest.raises(RuntimeError, match="closed"):
        env.reset()


def test_illegal_moves_raise():
    env = MatrixVecEnv(MatrixEnvConfig(), 2, seed=0)
    env.reset()
    with pytest.raises(IllegalActionError, match="seat 0 .*illegal action 4 \\(G1\\)"):
        env.step(np.array([[4, 7], [0, 7]]))
    with pytest.raises(IllegalActionError, match="seat 1 is not acting"):
        env.step(np.array([[0, 0], [0, 7]]))
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros((3, 2), np.int64))


@pytest.mark.parametrize("payoff, msg", [
    ([[1, 2]], "2-8 rows"), ([[1, 2], [3]], "2-8 rows"), ([[1.5, 0], [0, 1]], "expected int"),
    ([[0, 0], [0, 0]], "largest entry"), ([[1, 2], [3, 999]], "integers")])
def test_config_errors_name_the_key(payoff, msg):
    with pytest.raises(ConfigError, match=f"payoff.*{msg}"):
        from_dict(MatrixEnvConfig, {"payoff": payoff})
    with pytest.raises(ConfigError, match="other_play"):
        from_dict(MatrixEnvConfig, {"other_play": True})


def test_config_selects_the_game():
    cfg = game_config_from_dict({"game": "matrix", "matrix": {"payoff": [[1, 0], [0, 1]]}})
    assert isinstance(cfg, MatrixEnvConfig) and cfg.payoff == [[1, 0], [0, 1]]
    assert game_name(cfg) == "matrix"
    from pbt.base.config import load_config
    from pbt.pool_config import PoolConfig

    run = load_config(PoolConfig, "configs/zsc2/trajedi.yaml")
    assert run.game == "matrix" and game_config(run).payoff == DEFAULT_PAYOFF


def test_analysis_of_the_testbed():
    """docs/matrix_env.md's claims, from the exact eq. 7 analysis (hand values in the doc)."""
    g = eq7.GAMES["testbed"].build()
    c = {x.name: x.probs for x in eq7.GAMES["testbed"].candidates(g)}
    # r1c1 and r2c1: distinct SP optima (5 each) with the common BR r1c1: XP 5 with both
    assert g.sp(c["r1c1"]) == g.sp(c["r2c1"]) == 5
    assert g.xp(c["r1c1"], c["r2c1"]) == 5
    # inside the block the two conventions cross-play at the off-diagonal 3 (both seat orders)
    assert g.xp(c["r3c2"], c["r4c3"]) == 3
    res = eq7.analyse(g, eq7.GAMES["testbed"].candidates(g), ns=(2, 3), gamma=0.5,
                      classes=("memoryless",), alpha_max=100.0)
    for wt in eq7.WEIGHTINGS:
        s2 = res["n"]["2"][f"memoryless/{wt}"]
        assert s2["windows"] == [{"from": 0.0, "to": 100.0, "label": "diverse_common_br"}]
        s3 = res["n"]["3"][f"memoryless/{wt}"]
        assert s3["windows"][0]["label"] == "diverse_common_br"
    # n = 3, eq7: the class member pays alpha (log 3 - H(2/3, 1/3)) against 5 (a lost
    # member's SP-optimal XP with the BR): alpha* = 5 / (log 3 - H(1/3, 2/3))
    h = -(1 / 3) * np.log(1 / 3) - (2 / 3) * np.log(2 / 3)
    assert res["n"]["3"]["memoryless/eq7"]["windows"][0]["to"] == pytest.approx(5 / (np.log(3) - h))
