"""PolicyTrainer, the one learner step of both runtimes, against fakes (no Ray, no torch)."""

from __future__ import annotations

import ast
import types
from pathlib import Path

import numpy as np
import pytest

from pbt.base.config import load_config
from pbt.base.core import Snapshot
from pbt.pool_config import PoolConfig
from pbt.snapshots import SnapshotStore
from pbt.trainer import PolicyTrainer, TrainResult, scalar_extras

REPO = Path(__file__).resolve().parent.parent
SMOKE = REPO / "configs" / "smoke.yaml"


def _batch(start: int, size: int):
    # the trainer reads only indices and generations of a batch
    return types.SimpleNamespace(indices=np.arange(start, start + size), generations=np.zeros(size, np.int64))


class FakeReplay:
    """Hands out `batches` (SP, XP) pairs, then None; records the priority updates."""

    def __init__(self, batches: int, sp: int = 3, xp: int | None = 2):
        self.left, self.sp, self.xp = batches, sp, xp
        self.drawn = 0
        self.priorities: list[tuple] = []

    def sample(self):
        if self.left == 0:
            return None
        self.left -= 1
        self.drawn += 1
        start = 100 * self.drawn
        return _batch(start, self.sp), (_batch(start + 50, self.xp) if self.xp else None)

    def update_priorities(self, sp, sp_prio, xp, xp_prio) -> None:
        self.priorities.append((sp, sp_prio, xp, xp_prio))


class FakeLearner:
    def __init__(self, policy_id: int = 0):
        self.policy_id, self.num_updates = policy_id, 0
        self.members_seen: list[list[tuple[int, int]]] = []

    def update(self, sp, xp, members=()):
        self.num_updates += 1
        self.members_seen.append([(s.policy_id, s.version) for s in members])
        out = {"sp_priorities": sp.indices * 1.0, "loss": 0.5 * self.num_updates,
               "num_updates": self.num_updates, "target_synced": True, "q": np.float32(2.0)}
        if xp is not None:
            out["xp_priorities"] = xp.indices * 2.0
        return out

    def snapshot(self) -> Snapshot:
        return Snapshot(self.policy_id, self.num_updates, {"w": self.num_updates})

    def state_dict(self):
        return {}

    def load_state_dict(self, state) -> None:
        pass


def _trainer(replay, learner=None, store=None, publish_every=2, needs_members=False, n_members=2):
    return PolicyTrainer(learner or FakeLearner(), replay, store or SnapshotStore(), n_members=n_members,
                         publish_every=publish_every, needs_members=needs_members)


def test_train_samples_updates_hands_back_priorities_and_publishes_every_k():
    replay, store = FakeReplay(10), SnapshotStore()
    trainer = _trainer(replay, store=store, publish_every=2)
    result = trainer.train(5)
    assert isinstance(result, TrainResult)
    assert (result.policy_id, result.num_updates, result.updates, result.sampled) == (0, 5, 5, 25)
    assert result.published == 4 and store.versions() == {0: 4}  # published at 2 and 4
    # one priority update per update, addressed by the batch's slots and generations
    assert len(replay.priorities) == 5
    sp_key, sp_prio, xp_key, xp_prio = replay.priorities[-1]
    np.testing.assert_array_equal(sp_key[0], [500, 501, 502])
    np.testing.assert_array_equal(sp_prio, [500.0, 501.0, 502.0])
    np.testing.assert_array_equal(xp_key[0], [550, 551])
    np.testing.assert_array_equal(xp_prio, [1100.0, 1102.0])
    # the last update's scalars only: no arrays, no flags; numpy scalars become floats
    assert result.extras == {"loss": 2.5, "num_updates": 5.0, "q": 2.0}
    assert result.seconds >= 0
    nxt = trainer.train(1)
    assert nxt.published == 6 and nxt.num_updates == 6 and store.versions() == {0: 6}


def test_publish_boundary_is_every_publish_every_updates():
    store = SnapshotStore()
    trainer = _trainer(FakeReplay(10), store=store, publish_every=3)
    published = [trainer.train(1).published for _ in range(7)]
    assert published == [None, None, 3, None, None, 6, None]


def test_train_stops_when_the_replay_runs_short():
    replay = FakeReplay(2, xp=None)
    result = _trainer(replay, publish_every=10).train(8)
    assert (result.num_updates, result.updates, result.sampled, result.published) == (2, 2, 6, None)
    assert replay.priorities[-1][2] is None and replay.priorities[-1][3] is None
    empty = _trainer(FakeReplay(0)).train(3)
    assert (empty.updates, empty.sampled, empty.extras) == (0, 0, {})


def test_members_are_fetched_in_member_order_and_refreshed():
    store = SnapshotStore()
    for p, v in [(1, 4), (0, 2), (2, 9)]:  # 2 is the BR: never a member
        store.put(Snapshot(p, v, {}))
    learner = FakeLearner(policy_id=0)
    trainer = _trainer(FakeReplay(10), learner=learner, store=store, needs_members=True, publish_every=100)
    trainer.train(1)
    store.put(Snapshot(1, 7, {}))
    trainer.train(1)
    assert learner.members_seen == [[(0, 2), (1, 4)], [(0, 2), (1, 7)]]
    # without the TrajeDi term (or its monitor) no member is fetched or given
    quiet = FakeLearner(policy_id=2)
    _trainer(FakeReplay(1), learner=quiet, store=store, needs_members=False).train(1)
    assert quiet.members_seen == [[]]


def test_version_floor_keeps_published_versions_increasing():
    store = SnapshotStore()
    learner = FakeLearner()
    learner.num_updates = 4  # a learner rebuilt from a checkpoint at update 4
    trainer = _trainer(FakeReplay(10), learner=learner, store=store, publish_every=2)
    trainer.set_version_floor(11)  # its predecessor published up to 10
    assert trainer.publish() == 11
    assert trainer.train(2).published == 6 + 7 and store.versions() == {0: 13}


def test_needs_members_follows_the_config():
    cfg = load_config(PoolConfig, SMOKE)  # 2 members + BR
    alpha = cfg.learner.trajedi.alpha
    assert alpha > 0

    def needs(policy_id: int, *overrides: str) -> bool:
        c = load_config(PoolConfig, SMOKE, overrides=list(overrides))
        return PolicyTrainer.of(c, FakeLearner(policy_id), FakeReplay(0), SnapshotStore()).needs_members

    assert needs(0) and needs(1) and not needs(2)  # the BR has no TrajeDi term
    assert not needs(0, "learner.trajedi.alpha=0", "learner.trajedi.monitor=false")
    assert needs(0, "learner.trajedi.alpha=0", "learner.trajedi.monitor=true")
    assert PolicyTrainer.of(cfg, FakeLearner(), FakeReplay(0), SnapshotStore()).publish_every \
        == cfg.flow.publish_every
    with pytest.raises(ValueError, match="publish_every"):
        _trainer(FakeReplay(0), publish_every=0)


def test_scalar_extras():
    assert scalar_extras({"a": 1, "b": np.float64(2.5), "c": True, "d": np.ones(3), "e": np.int64(4)}) \
        == {"a": 1.0, "b": 2.5, "e": 4.0}


def test_the_trainer_imports_no_ray():
    tree = ast.parse((REPO / "pbt" / "trainer.py").read_text())
    names = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    names |= {(n.module or "").split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    assert "ray" not in names
