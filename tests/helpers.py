"""Shared test fixtures: small synthetic records with the shapes and dtypes of pbt.base.core, and
run directories as the runner writes them."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import numpy as np
import yaml

from pbt.base.config import load_config, to_dict
from pbt.base.core import Episode, EpisodeKind
from pbt.builder import env_dims, make_learner
from pbt.checkpoint import CheckpointWriter
from pbt.pool_config import PoolConfig
from pbt.schedule import Coordinator
from pbt.snapshots import SnapshotStore

SMOKE = Path(__file__).resolve().parent.parent / "configs" / "smoke.yaml"
# configs/smoke.yaml made fast for serial runs through the CLI: one loop iteration plays
# 2 workers x 8 games x 25 steps = 400 env steps. The `serial_smoke_run` fixture
# (tests/conftest.py) is one such run of 2400 steps.
SERIAL_FAST = ["runtime=serial", "eval.games=8", "eval.every_env_steps=0", "rollout.games_per_worker=8",
               "rollout.steps_per_call=25", "checkpoint.every_s=0"]


def make_episode(T: int, obs_dim: int = 12, num_actions: int = 7, hand_size: int = 5,
                 colours: int = 5, policy_ids: tuple[int, int] = (0, 0),
                 kind: EpisodeKind = "sp",
                 rng: np.random.Generator | int | None = None) -> Episode:
    """A random but well-formed `Episode` of `T` steps.

    Seats alternate from a random first seat; the acting seat picks a legal
    non-no-op move, the other seat has only the no-op (index num_actions - 1)
    legal and plays it. num_actions counts the no-op. Other arrays are random
    with the documented dtypes.
    """
    rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    A, noop = num_actions, num_actions - 1
    first = int(rng.integers(2))
    acting = ((first + np.arange(T)) % 2).astype(np.int8)                  # [T]
    obs = rng.integers(0, 2, size=(T, 2, obs_dim), dtype=np.uint8)        # [T, 2, D]
    legal = np.zeros((T, 2, A), dtype=bool)                                # [T, 2, A]
    action = np.full((T, 2), noop, dtype=np.int16)                         # [T, 2]
    for t in range(T):
        s = int(acting[t])
        legal[t, s, :noop] = rng.random(noop) < 0.6
        a = int(rng.integers(noop))
        legal[t, s, a] = True
        action[t, s] = a
        legal[t, 1 - s, noop] = True
    aux = rng.integers(0, 3, size=(T, 2, hand_size), dtype=np.int8)       # [T, 2, H]
    aux_mask = rng.random((T, 2, hand_size)) < 0.9                         # [T, 2, H]
    colour_perm = np.stack([rng.permutation(colours) for _ in range(2)]).astype(np.int8)
    return Episode(
        obs=obs, legal=legal, action=action, acting=acting,
        reward=rng.integers(0, 2, size=T).astype(np.float32),
        aux=aux, aux_mask=aux_mask,
        logp_mu=(-rng.random(T) * 2).astype(np.float32),
        colour_perm=colour_perm, policy_ids=tuple(int(p) for p in policy_ids),  # type: ignore[arg-type]
        policy_versions=(int(rng.integers(100)), int(rng.integers(100))),
        score=int(rng.integers(26)), kind=kind, worker=int(rng.integers(4)),
    )


def write_run(logdir: Path, config: Mapping[str, Any],
              weights: Mapping[int, Mapping[str, Any]] | None = None) -> Path:
    """A run directory as the runner lays it out (config.yaml, checkpoints/ckpt-000000000100/
    with learner_<pid>, store and coordinator) holding untrained learners of `config` (a
    `PoolConfig` as a dict); `weights[pid]` replaces policy pid's network."""
    cfg = load_config(PoolConfig, dict(config))
    logdir.mkdir(parents=True)
    (logdir / "config.yaml").write_text(yaml.safe_dump(to_dict(cfg), sort_keys=False))
    dims = env_dims(cfg)
    store = SnapshotStore()
    writer = CheckpointWriter(logdir / "checkpoints")
    coord = Coordinator(cfg.population, cfg.flow, cfg.learner.batch_size, cfg.xp_batch_size)
    with writer.begin("000000000100") as stage:
        stage.save_state("coordinator", coord.state_dict())
        for pid in cfg.population.policy_ids:
            learner = make_learner(cfg, pid, dims)
            if weights and pid in weights:
                learner.net.load_state_dict(weights[pid])
            store.put(learner.snapshot())
            stage.save_state(f"learner_{pid}", learner.state_dict())
        stage.save_state("store", store.state_dict())
        stage.commit(config=to_dict(cfg), meta={"env_steps": 100})
    return logdir


def signal_in_first_rollout(monkeypatch, sig: int, times: int = 1) -> None:
    """Send `sig` to this process `times` times while the first loop iteration's first
    rollout worker plays (a Ctrl-C, SIGTERM or SIGHUP at the most awkward moment)."""
    import os

    from pbt.rollout import RolloutWorker

    real = RolloutWorker.run
    state = {"sent": False}

    def run(self, *args, **kwargs):
        if not state["sent"]:
            state["sent"] = True
            for _ in range(times):
                os.kill(os.getpid(), sig)
        return real(self, *args, **kwargs)

    monkeypatch.setattr(RolloutWorker, "run", run)
