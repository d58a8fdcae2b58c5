"""Crash-safe checkpoints of a whole run, written and read by the driver.

The training driver gathers the state of every component (each learner's
network, target network, optimiser, counters and RNG state; each replay
buffer's contents; the coordinator's schedule) and writes ONE checkpoint
directory. Ray actors lose their state when they restart, so whatever must
survive goes through here; this module itself imports no ray.

Layout under ``root = <logdir>/checkpoints``::

    LATEST                      one line: the name of the newest complete checkpoint
    ckpt-<tag>/manifest.json    format version, seq, config, meta (counters), per-file size + sha256
    ckpt-<tag>/<name>.pt        one file per `save_state` (torch.save, loads with weights_only)
    ckpt-<tag>/<name>           one file per `save_file` (written by the component itself)
    ckpt-<tag>+<seq>/           a newer checkpoint of a tag that already existed
    .staging-<tag>-<pid>-<rand> a checkpoint being written (hidden, never read)
    .trash-...                  a directory being deleted (hidden, never read)

Why it survives a crash at any instant: files are written into a hidden
staging directory, fsynced, the manifest last, and only then renamed to
``ckpt-<tag>`` (a rename is atomic), after which ``LATEST`` is replaced
atomically (temp file + ``os.replace``). Old checkpoints, including one that a
new checkpoint of the same tag supersedes, are renamed to ``.trash-*`` and
deleted only after the new one is published, so every ``ckpt-*`` directory is
always complete and one always exists once the first commit is done. Only
checkpoints older than the new one, which is first read back (manifest, every
file with its size), are deleted, only those of the same run (the manifest's
``run`` id: another run's checkpoints in the same root are never touched), and
never a damaged one (one that is reported instead: a resume must not lose it
silently).
`latest_checkpoint` returns the complete checkpoint with the highest sequence
number (what ``LATEST`` names, unless a kill came between the two renames).
`resume_checkpoint` is what a resume takes: the newest checkpoint, refused (naming
the newest intact older one) when it is damaged, never an older one in silence.
A write that fails (a full disk) is one CheckpointError naming the checkpoint and
what is left to resume from; the staging directory goes.

Why it is safe to load: every state file is read with
``torch.load(weights_only=True)``, which unpickles only tensors and plain
containers, and only from inside its checkpoint directory (a manifest entry
that is absolute, holds ``..`` or resolves outside through a symlink is refused). Numpy arrays are stored as a raw byte tensor plus a dtype marker
and rebuilt on load, so no numpy globals need allow-listing.

Usage (the driver)::

    writer = CheckpointWriter(logdir / "checkpoints", keep=2)
    with writer.begin(f"step{step:09d}") as stage:
        stage.save_state("learner0", learner.state_dict())       # nested tensors/arrays/ints
        stage.save_file("replay0.npz", replay0.save)              # component writes its own file
        stage.commit(config=to_dict(cfg), meta={"step": step, "frames": frames})

    # --resume
    ckpt = open_checkpoint(logdir, expected_config=to_dict(cfg), ignore=["logging."])
    learner.load_state_dict(ckpt.load_state("learner0"))
    replay0.load(ckpt.file("replay0.npz"))
    step = ckpt.meta["step"]

The modules, one job each (this one re-exports their public names, which callers import
from here):

    pbt/checkpoint_format.py   names on disk, the state encoding, the manifest, finding checkpoints
    pbt/checkpoint_write.py    StagedCheckpoint, CheckpointWriter: write, publish, prune
    pbt/checkpoint_read.py     CheckpointReader, open_checkpoint; what a resume continues from
    pbt/checkpoint_lock.py     RunDirLock: one run at a time in a run directory
"""

from __future__ import annotations

# os, shutil and torch: the modules the checkpoint code writes through, reachable here for
# the tests that make them fail (a full disk, a failing rename or fsync)
import os as os
import shutil as shutil

import torch as torch

from pbt.checkpoint_format import _MARKER as _MARKER
from pbt.checkpoint_format import (
    CKPT_PREFIX,
    FORMAT,
    FORMAT_VERSION,
    LATEST,
    LATEST_TMP_PREFIX,
    MANIFEST,
    SAME_TAG_SEP,
    STAGING_PREFIX,
    TRASH_PREFIX,
    CheckpointError,
    latest_checkpoint,
    read_manifest,
    run_of,
)
from pbt.checkpoint_format import _sha256 as _sha256
from pbt.checkpoint_lock import LOCK_FILE, RunDirInUse, RunDirLock, run_dir_holder
from pbt.checkpoint_read import (
    CheckpointReader,
    checkpoint_problem,
    intact_older,
    open_checkpoint,
    resume_checkpoint,
    resume_hint,
)
from pbt.checkpoint_write import CheckpointWriter, StagedCheckpoint

__all__ = [
    "CKPT_PREFIX", "FORMAT", "FORMAT_VERSION", "LATEST", "LATEST_TMP_PREFIX", "LOCK_FILE",
    "MANIFEST", "SAME_TAG_SEP", "STAGING_PREFIX", "TRASH_PREFIX", "CheckpointError",
    "CheckpointReader", "CheckpointWriter", "RunDirInUse", "RunDirLock", "StagedCheckpoint",
    "checkpoint_problem", "intact_older", "latest_checkpoint", "open_checkpoint", "read_manifest",
    "resume_checkpoint", "resume_hint", "run_dir_holder", "run_of",
]
