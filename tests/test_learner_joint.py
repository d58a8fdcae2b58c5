"""The learner's joint forward pass (SP and XP batches in one online and one target pass,
`R2D2Learner._joint_forward`) against the path it replaced: one pass per batch.

The two differ only in float order (batched GEMMs; the weight gradients summed over both
batches' rows at once), so losses, priorities and gradients must agree to float32 rounding:
relative 1e-5 of each tensor's scale (float32 eps is 1.2e-7; the update sums a few hundred
terms, so a few hundred eps of difference is rounding, while a wrong slice or padding bug
moves them by O(1))."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from test_learner import N_MEMBERS, batch, episodes, make_learner, member_snapshots

import agents.learner
from agents.learner import R2D2Learner


def separate_passes(self: R2D2Learner, seqs):
    """The old path: the online and the target network over each batch by itself."""
    out = []
    for s in seqs:
        q, aux, _ = self.net(s.obs, s.legal)
        with torch.no_grad():
            q_tgt, _, _ = self.target(s.obs, s.legal)
        out.append((q, aux, q_tgt))
    return out


def close(a: torch.Tensor | np.ndarray, b: torch.Tensor | np.ndarray) -> bool:
    a = torch.as_tensor(a).detach().to(torch.float64)
    b = torch.as_tensor(b).detach().to(torch.float64)
    scale = max(float(a.abs().max()), float(b.abs().max()), 1e-6)
    return bool((a - b).abs().max() <= 1e-5 * scale)


@pytest.mark.parametrize("pid, alpha", [(0, 0.5), (0, 0.0), (N_MEMBERS, 0.0)])
def test_joint_forward_matches_separate_passes(monkeypatch, pid: int, alpha: float):
    snaps = member_snapshots()
    # SP and XP of different lengths (8 vs 5 episodes, lengths 2-8 each), so the shorter
    # batch is padded in time inside the joint pass
    sp = batch(episodes(1, B=8, pid=pid), pid) if pid < N_MEMBERS else None
    xp_eps = episodes(2, B=5, kind="xp", pid=pid) if pid < N_MEMBERS else [
        e for e in episodes(3, B=6, kind="xp", pid=0)]
    xp = batch(xp_eps, pid)
    if sp is not None:
        assert sp.mask.shape[1] != xp.mask.shape[1]
    monkeypatch.setattr(agents.learner, "JOIN_MAX_PAD", 1.0)  # join whatever the padding
    joint = make_learner(pid, alpha)
    joint.update(sp, xp, snaps)  # one step first: target != online from here on
    ref = copy.deepcopy(joint)
    got = joint.update(sp, xp, snaps)
    monkeypatch.setattr(R2D2Learner, "_joint_forward", separate_passes)
    want = ref.update(sp, xp, snaps)
    for key in ("loss", "td_loss", "aux_loss", "q_mean", "grad_norm", *(
            ("trajedi_loss", "jsd") if alpha > 0 else ())):
        assert close(torch.tensor(got[key]), torch.tensor(want[key])), key
    for key in ("sp_priorities", "xp_priorities"):
        if key in want:
            assert close(got[key], want[key]), key
    for (name, p), q in zip(joint.net.named_parameters(), ref.net.parameters(), strict=True):
        assert p.grad is not None and q.grad is not None
        assert close(p.grad, q.grad), name
        assert close(p, q), name


def test_batches_of_very_different_lengths_run_separately(monkeypatch):
    """Above JOIN_MAX_PAD of padding the joint pass falls back to one pass per batch: the
    update is then bit-identical to the separate passes."""
    snaps = member_snapshots()
    sp, xp = batch(episodes(1, B=8), 0), batch(episodes(2, B=5, kind="xp"), 0)
    monkeypatch.setattr(agents.learner, "JOIN_MAX_PAD", 0.0)  # any padding: separate
    a = make_learner(0, 0.5)
    b = copy.deepcopy(a)
    got = a.update(sp, xp, snaps)
    monkeypatch.setattr(R2D2Learner, "_joint_forward", separate_passes)
    want = b.update(sp, xp, snaps)
    assert got["loss"] == want["loss"]
    for p, q in zip(a.net.parameters(), b.net.parameters(), strict=True):
        assert torch.equal(p, q)
