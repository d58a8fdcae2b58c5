"""The episode spec table (`pbt.base.core.EPISODE_FIELDS`) is the one description of an Episode's
arrays: the records, the replay's storage and state file, collate and the learner's batch
check all agree with it, and a replay state is byte for byte what it was before the table."""

from __future__ import annotations

import dataclasses
import hashlib

import numpy as np
import pytest
from helpers import make_episode

from pbt.base.core import EPISODE_FIELDS, STEP_FIELDS, STEP_SPECS, Batch, Episode, EpisodeBatch
from pbt.preflight import Dims, stored_step_bytes
from replay.prioritized import PrioritizedEpisodeReplay, ReplayConfig


def _digest(arrays: dict) -> str:
    """Keys in order, dtypes, shapes and bytes of a flat dict of arrays and scalars."""
    h = hashlib.sha256()
    for k, v in arrays.items():
        a = np.asarray(v)
        h.update(f"{k}:{a.dtype.str}:{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _filled_buffer() -> tuple[PrioritizedEpisodeReplay, Batch]:
    """An XP buffer filled by add and add_batch, sampled once and its priorities updated."""
    rng = np.random.default_rng(3)
    buf = PrioritizedEpisodeReplay(ReplayConfig(capacity=8), seed=1, kind="xp", owner=2)
    for _ in range(5):
        buf.add(make_episode(int(rng.integers(1, 9)), obs_dim=13, policy_ids=(0, 2), kind="xp", rng=rng))
    buf.add_batch(EpisodeBatch.pack([make_episode(int(rng.integers(1, 9)), obs_dim=13, policy_ids=(2, 1),
                                                  kind="xp", rng=rng) for _ in range(6)]))
    batch = buf.sample(5)
    buf.update_priorities(batch.indices, np.arange(5.0), batch.generations)
    return buf, batch


# Recorded on the code before the spec table (the hand-written per-field dicts): a replay
# state file written now has the same members, in the same order, with the same bytes.
STATE_DIGEST = "b77a3bb47ad16075808071b6ee400e19625be5b7066c84e11cbb1e80d7b18c18"
BATCH_DIGEST = "b115651ba495b583003d3e89d12f0573e4454b1cb760cce27041e83a80798aa2"
EMPTY_STATE_DIGEST = "d934aa0b8c23a3c536a140e4f45a5225365dc6c92749d7d05e047d46094bf986"


def test_replay_state_and_batch_are_byte_identical_to_before_the_table():
    buf, batch = _filled_buffer()
    assert _digest(buf.state_dict()) == STATE_DIGEST
    assert _digest(vars(batch)) == BATCH_DIGEST
    empty = PrioritizedEpisodeReplay(ReplayConfig(capacity=4), seed=1)
    assert _digest(empty.state_dict()) == EMPTY_STATE_DIGEST


def test_saved_state_loads_back_bit_for_bit(tmp_path):
    buf, _ = _filled_buffer()
    buf.save(tmp_path / "r.npz")
    back = PrioritizedEpisodeReplay(ReplayConfig(capacity=8), seed=9, kind="xp", owner=2)
    back.load(tmp_path / "r.npz")
    assert _digest(back.state_dict()) == STATE_DIGEST


def test_table_lists_every_array_of_episode_in_declaration_order():
    arrays = [f.name for f in dataclasses.fields(Episode) if f.type in ("np.ndarray", np.ndarray)]
    assert [f.name for f in EPISODE_FIELDS] == arrays
    assert STEP_FIELDS == tuple(f.name for f in EPISODE_FIELDS if f.dims[0] == "T")
    for f in EPISODE_FIELDS:  # the generated docs name each field with its shape and dtype
        assert f"``{f.name}`` {f.describe()}" in (Episode.__doc__ or f.name)


def test_records_have_the_table_dtypes():
    ep = make_episode(6)
    for f in EPISODE_FIELDS:
        arr = getattr(ep, f.name)
        assert arr.dtype == f.dtype and arr.shape[: len(f.leading(6))] == f.leading(6), f.name


def test_collate_allocates_the_table_batch_dtypes_and_pads():
    buf, batch = _filled_buffer()
    B, T = batch.mask.shape
    sizes = {"T": T, "D": 13, "A": 7, "H": 5}
    for f in STEP_SPECS:
        arr = getattr(batch, f.name)
        assert arr.dtype == f.batch_dtype and arr.shape == (B, *f.shape(sizes)), f.name
    pad = ~batch.mask                                          # [B, T]
    assert pad.any()
    assert (batch.legal[pad] == np.eye(7, dtype=bool)[6]).all()  # only the no-op legal
    assert (batch.action[pad] == 6).all() and (batch.aux[pad] == 2).all()
    assert not batch.obs[pad].any() and not batch.aux_mask[pad].any()


@pytest.mark.parametrize("name", [f.name for f in EPISODE_FIELDS])
def test_validate_checks_each_table_field(name):
    ep = make_episode(5)
    short = dataclasses.replace(ep, **{name: getattr(ep, name)[:3] if name != "colour_perm"
                                       else getattr(ep, name)[:1]})
    if name == "acting":  # acting defines T: shortening it makes every other field wrong
        name = "obs"
    with pytest.raises(ValueError, match=f"Episode.{name}: expected leading shape"):
        short.validate()


def test_stored_bytes_match_the_preflight_estimate():
    D, A, H, T = 13, 7, 5, 9
    buf = PrioritizedEpisodeReplay(ReplayConfig(capacity=2), seed=0)
    buf.add(make_episode(T, obs_dim=D, num_actions=A, hand_size=H))
    held = buf.stored_bytes()
    assert held["total"] - held["colour_perm"] == T * stored_step_bytes(Dims(D, A, H, T))
    # Hanabi: the 241 bytes a step that ReplayConfig.capacity's doc quotes
    assert stored_step_bytes(Dims(658, 21, 5, 80)) == 241
