"""The signalling game (envs/signal_game.py): the batched env against a plain per-game
reference of the rules, its errors, Other-Play frames, seeds, and the whole system on it
(a serial training run, its checkpoint, resume, and launch/evaluate.py)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from envs.factory import game_config_from_dict, make_vec_env
from envs.signal_game import SignalGameConfig, SignalGameVecEnv
from envs.vec_env import IllegalActionError
from launch import evaluate, hanabi_pool
from pbt import analysis
from pbt.base.config import ConfigError, load_config, to_dict
from pbt.checkpoint import CheckpointError, CheckpointWriter, open_checkpoint
from pbt.pool_config import RESUME_MAY_CHANGE, PoolConfig, config_defaults

ROOT = Path(__file__).resolve().parent.parent

# ------------------------------------------------------------------ reference


class RefGame:
    """One game by the rules in plain Python: a list per observation, one move at a time.

    `rng` is the slot's own card generator (shared by the slot's successive games); `perm[s]`
    the Other-Play permutation of seat s (seat s calls true signal j ``perm[s][j]``).
    """

    def __init__(self, cfg: SignalGameConfig, rng: np.random.Generator, perm: list[list[int]]):
        self.K, self.M, self.R = cfg.num_cards, cfg.num_signals, cfg.rounds
        self.cfg = cfg
        self.cards = [int(c) for c in rng.integers(0, self.K, size=self.R)]
        self.perm = perm
        self.t = 0
        self.signal = None       # this round's true sender move: 0..M-1 a signal, M the reveal
        self.last = None         # (seat, true-frame action) of the game's last move
        self.prev_right = None   # the previous round's guess was right
        self.score = 0

    def round(self) -> tuple[int, int, int]:
        r = self.t // 2
        sender = r % 2
        return r, sender, sender if self.t % 2 == 0 else 1 - sender

    def in_frame(self, s: int, move: int) -> int:
        return self.perm[s][move] if move < self.M else move

    def obs(self, s: int) -> list[int]:
        K, M, R = self.K, self.M, self.R
        r, sender, _ = self.round()

        def one_hot(n: int, i: int | None) -> list[int]:
            return [int(i is not None and j == i) for j in range(n)]

        bits = one_hot(2 * R, self.t)
        bits += one_hot(2, 0 if s == sender else 1)
        bits += one_hot(K, self.cards[r] if s == sender else None)
        bits += one_hot(M + 1, None if self.signal is None else self.in_frame(s, self.signal))
        bits += one_hot(K, self.cards[r] if self.signal == M else None)
        bits += one_hot(2, None if self.last is None else (0 if self.last[0] == s else 1))
        bits += one_hot(M + 1 + K, None if self.last is None else self.in_frame(s, self.last[1]))
        bits += one_hot(2, None if self.prev_right is None else (0 if self.prev_right else 1))
        return bits

    def legal(self, s: int) -> list[bool]:
        K, M = self.K, self.M
        _, _, acting = self.round()
        if s != acting:
            return [False] * (M + 1 + K) + [True]
        if self.t % 2 == 0:
            return [True] * (M + 1) + [False] * (K + 1)
        return [False] * (M + 1) + [True] * K + [False]

    def aux(self, s: int) -> tuple[list[int], list[bool]]:
        r, sender, _ = self.round()
        if s == sender:
            return [2] * self.K, [False] * self.K
        return [0 if k == self.cards[r] else 2 for k in range(self.K)], [True] * self.K

    def step(self, action: int) -> tuple[int, bool]:
        """The acting seat's move (its own frame) -> (reward, game over)."""
        M = self.M
        r, _, acting = self.round()
        if self.t % 2 == 0:
            true = self.perm[acting].index(action) if action < M else action
            reward = -self.cfg.reveal_cost if true == M else 0
            self.signal = true
        else:
            true = action
            self.prev_right = (action - (M + 1)) == self.cards[r]
            reward = self.cfg.guess_reward if self.prev_right else 0
            self.signal = None
        self.last = (acting, true)
        self.score += reward
        self.t += 1
        return reward, self.t == 2 * self.R


def _check_against_reference(cfg: SignalGameConfig, n: int, seed: int, steps: int) -> int:
    env = SignalGameVecEnv(cfg, n, seed)
    rngs = [np.random.default_rng(int(s)) for s in env.game_seeds]
    out = env.reset()
    games = [RefGame(cfg, rngs[g], out.colour_perm[g].tolist()) for g in range(n)]
    pick = np.random.default_rng(seed + 1)
    finished = 0
    for _ in range(steps):
        for g, ref in enumerate(games):
            assert out.colour_perm[g].tolist() == ref.perm
            assert int(out.acting[g]) == ref.round()[2]
            for s in (0, 1):
                assert out.obs[g, s].tolist() == ref.obs(s)
                assert out.legal[g, s].tolist() == ref.legal(s)
                aux, mask = ref.aux(s)
                assert out.aux[g, s].tolist() == aux and out.aux_mask[g, s].tolist() == mask
        actions = np.argmax(pick.random(out.legal.shape) * out.legal, axis=-1)   # random legal
        perms = [ref.perm for ref in games]
        out = env.step(actions)
        assert out.reward.dtype == np.float32 and out.score.dtype == np.int32
        assert not out.bombed.any()
        for g, ref in enumerate(games):
            reward, over = ref.step(int(actions[g, ref.round()[2]]))
            assert out.reward[g] == reward and bool(out.done[g]) == over
            assert out.final_colour_perm[g].tolist() == perms[g]
            assert int(out.score[g]) == (ref.score if over else 0)
            if over:
                finished += 1
                games[g] = RefGame(cfg, rngs[g], out.colour_perm[g].tolist())
    return finished


@pytest.mark.parametrize("cfg", [
    SignalGameConfig(),
    SignalGameConfig(rounds=3, num_cards=4, num_signals=2, guess_reward=5, reveal_cost=2),
    SignalGameConfig(rounds=1, num_cards=2, num_signals=5, other_play=True),
    SignalGameConfig(other_play=True),
], ids=["default", "k4m2r3", "k2m5r1_op", "default_op"])
def test_env_matches_reference(cfg):
    assert _check_against_reference(cfg, n=6, seed=3, steps=40) >= 6 * (40 // (2 * cfg.rounds))


def test_layout_and_names():
    env = make_vec_env(SignalGameConfig(), 2, 0)
    assert isinstance(env, SignalGameVecEnv)
    assert env.obs_dim == 27 and env.num_actions == 8 and env.noop == 7
    assert env.hand_size == 3 and env.num_colors == 3 and env.max_score == 8
    assert env.move_names() == ["S1", "S2", "S3", "V", "G1", "G2", "G3", "noop"]
    # the analysis groups: the quadrant of the action matrix is P(guess | signal or reveal)
    _, rows, cols = analysis.figure5_order(env.move_names())
    assert rows == [0, 1, 2, 3] and cols == [4, 5, 6]
    cfg = SignalGameConfig(num_cards=5)
    assert cfg.num_signals == 5
    with pytest.raises(ConfigError, match="reveal_cost"):
        SignalGameConfig(reveal_cost=4)
    with pytest.raises(ConfigError, match="num_cards"):
        SignalGameConfig(num_cards=1)


def test_payoffs_of_code_and_reveal():
    """A shared code scores guess_reward a round, the reveal guess_reward - reveal_cost."""
    env = SignalGameVecEnv(SignalGameConfig(), 64, 1)
    M = env.num_signals
    for use_reveal, expected in ((False, 8), (True, 6)):
        out = env.reset()
        for _ in range(4):                                  # sections: card 6:9, signal 9:13,
            actions = np.full((64, 2), env.noop)
            rows = np.arange(64)                            # revealed 13:16
            if out.legal[rows, out.acting, 0].all():        # senders: the code card k -> S(k+1)
                sent = out.obs[rows, out.acting, 6:9].argmax(-1)
                actions[rows, out.acting] = M if use_reveal else sent
            else:                                           # receivers: read signal or card
                sig = out.obs[rows, out.acting, 9:13].argmax(-1)
                shown = out.obs[rows, out.acting, 13:16].argmax(-1)
                actions[rows, out.acting] = M + 1 + np.where(sig == M, shown, sig)
            out = env.step(actions)
        assert out.done.all() and (out.score == expected).all()


def test_illegal_moves_raise():
    env = SignalGameVecEnv(SignalGameConfig(), 3, 0)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros((3, 2), np.int64))
    out = env.reset()
    ok = np.argmax(out.legal, axis=-1)
    bad = ok.copy()
    bad[1, 0] = 4                                           # a guess on the sender's move
    with pytest.raises(IllegalActionError, match=r"game 1, seat 0 \(acting\): illegal action 4 "
                                                 r"\(G1.*legal moves: \['S1', 'S2', 'S3', 'V'\]"):
        env.step(bad)
    bad = ok.copy()
    bad[2, 1] = 0                                           # the waiting seat must pass
    with pytest.raises(IllegalActionError, match="game 2, seat 1 is not acting.*no-op"):
        env.step(bad)
    bad[2, 1] = 8
    with pytest.raises(IllegalActionError, match="out of range"):
        env.step(bad)
    with pytest.raises(ValueError, match="shape"):
        env.step(ok[:2])
    with pytest.raises(TypeError, match="integer"):
        env.step(ok.astype(np.float32))
    env.step(ok)                                            # a refused step changed nothing
    with pytest.raises(TypeError):
        SignalGameVecEnv(PoolConfig, 1, 0)  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        SignalGameVecEnv(SignalGameConfig(), 0, 0)
    env.close()
    with pytest.raises(RuntimeError, match="closed"):
        env.reset()


def test_other_play_frames_are_consistent():
    """What the sender calls S(i+1) is, in the receiver's observation, the receiver's name of
    the same true signal; its own observation shows S(i+1)."""
    cfg = SignalGameConfig(num_cards=4, num_signals=4, other_play=True)
    env = SignalGameVecEnv(cfg, 200, 5)
    out = env.reset()
    perm = out.colour_perm.astype(np.int64)                 # [N, 2, M]
    assert all(sorted(p) == list(range(4)) for p in perm.reshape(-1, 4).tolist())
    assert len({tuple(p) for p in perm.reshape(-1, 4).tolist()}) > 12   # random, not fixed
    rng = np.random.default_rng(0)
    choice = rng.integers(0, 4, size=200)                    # sender (seat 0) plays S(choice+1)
    actions = np.stack([choice, np.full(200, env.noop)], axis=1)
    out = env.step(actions)
    sig = env.sections["signal"]
    true = np.argsort(perm[:, 0], axis=1)[np.arange(200), choice]   # inverse of seat 0's frame
    assert (out.obs[:, 0, sig].argmax(-1) == choice).all()
    assert (out.obs[:, 1, sig].argmax(-1) == perm[np.arange(200), 1, true]).all()
    # without Other-Play every frame is the identity
    plain = SignalGameVecEnv(SignalGameConfig(), 5, 5).reset()
    assert (plain.colour_perm == np.arange(3)).all()


def test_seeds_reproduce():
    cfg = SignalGameConfig(other_play=True)

    def trace(seed: int) -> list[np.ndarray]:
        env = SignalGameVecEnv(cfg, 8, seed)
        out, rng, seen = env.reset(), np.random.default_rng(9), []
        for _ in range(12):
            seen += [out.obs.copy(), out.colour_perm.copy()]
            out = env.step(np.argmax(rng.random(out.legal.shape) * out.legal, axis=-1))
            seen.append(out.reward.copy())
        return seen

    a, b, c = trace(4), trace(4), trace(5)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert not all(np.array_equal(x, y) for x, y in zip(a, c, strict=True))
    e1, e2 = SignalGameVecEnv(cfg, 8, 4), SignalGameVecEnv(cfg, 8, 5)
    assert len(set(e1.game_seeds.tolist())) == 8
    assert not np.array_equal(e1.game_seeds, e2.game_seeds)


# ------------------------------------------------------------------ config and checkpoints


def test_config_selects_the_game():
    cfg = load_config(PoolConfig, {"game": "signal", "signal": {"num_cards": 4},
                                   "learner": {"batch_size": 8}, "xp_batch_size": 8,
                                   "flow": {"warmup_episodes": 8}})
    assert cfg.game_config == SignalGameConfig(num_cards=4)
    assert load_config(PoolConfig, ROOT / "configs" / "local.yaml").game_config.colors == 2
    with pytest.raises(ConfigError, match="^game: expected one of"):
        load_config(PoolConfig, {"game": "chess"})
    with pytest.raises(ConfigError, match=r"^signal\.rounds: must be in 1\.\.32"):
        load_config(PoolConfig, {"signal": {"rounds": 0}})
    # a manifest's config without the keys (written before they existed) means Hanabi
    assert game_config_from_dict({"env": {"colors": 2}}).colors == 2
    assert game_config_from_dict({"game": "signal", "signal": {"rounds": 3}}).rounds == 3


def test_old_checkpoints_without_game_keys_still_resume(tmp_path):
    cfg = load_config(PoolConfig, ROOT / "configs" / "smoke.yaml")
    old = to_dict(cfg)
    del old["game"], old["signal"]
    writer = CheckpointWriter(tmp_path / "checkpoints")
    with writer.begin("000000000001") as stage:
        stage.save_state("x", {"a": 1})
        stage.commit(config=old, meta={})
    now = to_dict(cfg)
    open_checkpoint(tmp_path, expected_config=now, ignore=RESUME_MAY_CHANGE, defaults=config_defaults())
    with pytest.raises(CheckpointError, match="game: 'hanabi' .checkpoint. vs 'signal' .now."):
        open_checkpoint(tmp_path, expected_config={**now, "game": "signal"}, ignore=RESUME_MAY_CHANGE,
                        defaults=config_defaults())


# ------------------------------------------------------------------ the whole system

TINY = {"name": "sig", "runtime": "serial", "game": "signal", "signal": {"other_play": True},
        "network": {"ff_hidden": 8, "lstm_hidden": 8, "lstm_layers": 1},
        "exploration": {"mode": "boltzmann", "act_temperature": 0.25},
        "learner": {"batch_size": 4, "temperature": 0.25,
                    "trajedi": {"alpha": 0.01, "estimator": "exact"}},
        "xp_batch_size": 4, "replay": {"capacity": 100},
        "population": {"n_members": 2, "train_br": True},
        "rollout": {"num_workers": 1, "games_per_worker": 16, "steps_per_call": 8},
        "flow": {"warmup_episodes": 8, "publish_every": 2, "max_samples_per_insert": 0.5},
        "budget": {"total_env_steps": 256}, "eval": {"every_env_steps": 0, "games": 4, "figures": False},
        "checkpoint": {"every_s": 0}, "logging": {"progress_every_s": 60}}


def test_training_checkpoint_resume_and_evaluate(tmp_path, capsys):
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(TINY))
    run = tmp_path / "run"
    assert hanabi_pool.main(["--config", str(path), "--logdir", str(run)]) == 0
    assert hanabi_pool.main(["--resume", str(run), "--set", "budget.total_env_steps=384"]) == 0
    ckpts = sorted((run / "checkpoints").glob("ckpt-*"))
    assert ckpts[-1].name.endswith("000000000384")
    capsys.readouterr()
    for agents, method in (("members", "pool"), ("br", "br")):
        out = tmp_path / f"eval_{agents}"
        code = evaluate.main(["--method", method, str(run), "--agents", agents, "--games", "8",
                              "--batch", "8", "--out", str(out)])
        assert code == 0, capsys.readouterr().err
        report = json.loads((out / "results.json").read_text())["methods"][method]
        assert report["game"] == "signal" and report["max_score"] == 8
        assert report["move_names"] == ["S1", "S2", "S3", "V", "G1", "G2", "G3"]
        assert len(report["agents"]) == (2 if agents == "members" else 1)
        for agent in report["agents"]:
            assert -2 <= agent["sp"]["mean"] <= 8
        assert sorted(p.name for p in out.glob("actions_*.png"))
    # a Hanabi run and a signal run are not one variant
    with pytest.raises(evaluate.EvaluateError, match="game = 'signal' vs 'hanabi'"):
        _load_two(run, ROOT / "configs" / "smoke.yaml", tmp_path)


def _load_two(run: Path, hanabi_yaml: Path, tmp_path: Path) -> None:
    """load_method over the signal run and a Hanabi run (written with untrained learners)."""
    from pbt.builder import env_dims, make_learner
    from pbt.snapshots import SnapshotStore

    cfg = load_config(PoolConfig, hanabi_yaml, overrides=["network.ff_hidden=8", "network.lstm_hidden=8",
                                                          "network.lstm_layers=1"])
    logdir = tmp_path / "hanabi_ckpt"
    writer = CheckpointWriter(logdir / "checkpoints")
    dims, store = env_dims(cfg), SnapshotStore()
    with writer.begin("000000000001") as stage:
        for pid in cfg.population.policy_ids:
            learner = make_learner(cfg, pid, dims)
            store.put(learner.snapshot())
            stage.save_state(f"learner_{pid}", learner.state_dict())
        stage.commit(config=to_dict(cfg), meta={})
    evaluate.load_method("m", [run, logdir], "members")
