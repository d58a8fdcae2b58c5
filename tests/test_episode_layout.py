"""The producer and the learner take the episode layout from the table
(`pbt.base.core.EPISODE_FIELDS`), as replay and collate do (tests/test_episode_spec.py):
the rollout worker's step buffers are the table's step fields, it fills every one of them,
its episodes have the table's shapes and dtypes, a field added to the table reaches the
worker's buffers and its episodes with no edit to the worker, and the learner moves every
step field of a batch to its device in the table's batch dtype."""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from agents.learner import LearnerConfig, R2D2Learner, TrajediConfig
from agents.r2d2 import ExplorationConfig, NetworkConfig, RecurrentQNet
from envs.hanabi import HanabiConfig
from pbt import rollout
from pbt.base.core import (
    EPISODE_FIELDS,
    STEP_FIELDS,
    STEP_SPECS,
    Batch,
    Episode,
    EpisodeBatch,
    FieldSpec,
    Match,
    Snapshot,
)
from replay.collate import collate

ENV = HanabiConfig(colors=2, ranks=2, hand_size=2, max_information_tokens=3, max_life_tokens=1,
                   other_play=True)
NET = NetworkConfig(ff_hidden=8, ff_layers=1, lstm_hidden=8, lstm_layers=1)

# a field the table does not have, as a new row of it would read (both seats, one per hand slot)
HINT = FieldSpec("hint", ("T", 2, "H"), np.dtype(np.int8), "a made-up extra field", np.dtype(np.int64))


def _worker(num_games: int = 3) -> rollout.RolloutWorker:
    w = rollout.RolloutWorker(0, ENV, NET, ExplorationConfig(), [0, 1], num_games, seed=5)
    w.set_matches([Match((0, 0), "sp"), Match((0, 1), "xp")])
    torch.manual_seed(0)
    env = w.env
    w.set_snapshots([Snapshot(p, 1, RecurrentQNet(env.obs_dim, env.num_actions, env.hand_size, NET).state_dict())
                     for p in (0, 1)])
    return w


def _sizes(w: rollout.RolloutWorker, T: int) -> dict[str, int]:
    env = w.env
    return {"T": T, "D": env.obs_dim, "A": env.num_actions, "H": env.hand_size, "C": env.num_colors}


def test_the_worker_buffers_are_the_table_step_fields():
    buf = rollout._EpisodeBuffers(4, 13, 7, 5, cap=6)
    assert tuple(buf.arrays) == STEP_FIELDS
    sizes = {"T": 6, "D": 13, "A": 7, "H": 5}
    for spec in STEP_SPECS:
        arr = buf.arrays[spec.name]
        assert arr.shape == (4, *spec.shape(sizes)) and arr.dtype == spec.dtype, spec.name


def test_a_run_fills_every_table_field_with_the_table_layout():
    w = _worker()
    assert w.buf is not None
    written: set[str] = set()
    write = w.buf.write

    def recording(t, **fields):
        written.update(fields)
        write(t, **fields)

    w.buf.write = recording  # type: ignore[method-assign]
    episodes, _ = w.run(40)
    assert written == set(STEP_FIELDS)  # a table field the worker did not fill would be missing
    assert episodes
    for ep in episodes:
        ep.validate()
        sizes = _sizes(w, ep.length)
        for spec in EPISODE_FIELDS:
            arr = getattr(ep, spec.name)
            assert arr.shape == spec.shape(sizes) and arr.dtype == spec.dtype, spec.name
    # and they travel to a learner's batch as any other episodes
    back = EpisodeBatch.pack(episodes).unpack()
    for a, b in zip(episodes, back, strict=True):
        for spec in EPISODE_FIELDS:
            np.testing.assert_array_equal(getattr(a, spec.name), getattr(b, spec.name))


def test_a_field_added_to_the_table_reaches_the_buffers_and_episodes(monkeypatch):
    # An Episode with the extra field, and the table with its row: nothing else of the
    # worker is changed, yet its buffers hold the field and its episodes carry it.
    Wider = dataclasses.make_dataclass("Wider", [("hint", np.ndarray, dataclasses.field(default=None))],
                                       bases=(Episode,))
    monkeypatch.setattr(rollout, "STEP_SPECS", (*STEP_SPECS, HINT))
    monkeypatch.setattr(rollout, "Episode", Wider)
    # the buffers allocate it, grow it and cut it like the others
    buf = rollout._EpisodeBuffers(2, 13, 7, 5, cap=2)
    for t in range(3):
        buf.write(np.array([t, t]), hint=np.full((2, 2, 5), t, np.int8), acting=np.ones(2, np.int8))
    cut = buf.cut(1, 3)
    assert set(cut) == {*STEP_FIELDS, "hint"} and buf.cap == 4
    assert cut["hint"].dtype == np.int8 and cut["hint"].shape == (3, 2, 5)
    np.testing.assert_array_equal(cut["hint"][:, 0, 0], [0, 1, 2])
    # the worker's episodes carry it (left at zero here: filling it is the one edit a new field needs)
    w = _worker(2)
    episodes, _ = w.run(30)
    assert episodes
    for ep in episodes:
        assert isinstance(ep, Wider)
        assert ep.hint.shape == HINT.shape(_sizes(w, ep.length)) and ep.hint.dtype == HINT.dtype
        assert not ep.hint.any()


def test_batch_declares_the_table_step_fields():
    declared = [f.name for f in dataclasses.fields(Batch)]
    assert declared[: len(STEP_FIELDS)] == list(STEP_FIELDS)


def test_the_learner_moves_every_step_field_in_its_batch_dtype():
    w = _worker()
    episodes, _ = w.run(40)
    sp = [ep for ep in episodes if ep.kind == "sp"]
    assert sp
    env = w.env
    cfg = LearnerConfig(trajedi=TrajediConfig(alpha=0.0), seed=0, n_step=2)
    learner = R2D2Learner(0, 1, env.obs_dim, env.num_actions, env.hand_size, NET, cfg)
    batch = collate(sp, 0)
    dev = learner._device_arrays(batch, "sp", np.arange(2 * len(sp)))
    for spec in STEP_SPECS:
        want = torch.from_numpy(np.empty(0, spec.batch_dtype)).dtype
        assert dev[spec.name].dtype == want, spec.name
        np.testing.assert_array_equal(dev[spec.name].numpy(), getattr(batch, spec.name))
