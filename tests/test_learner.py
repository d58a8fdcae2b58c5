"""The R2D2 learner: its TD and TrajeDi terms against plain-loop references, seat and
padding invariances, validation, and an exact state round trip."""

from __future__ import annotations

import copy
import dataclasses
import io

import numpy as np
import pytest
import torch
from helpers import make_episode

import agents.learner
import pbt.base.trajedi
from agents.learner import LearnerConfig, R2D2Learner, TrajediConfig
from agents.r2d2 import NetworkConfig
from pbt.base.config import ConfigError
from pbt.base.core import Batch
from pbt.base.trajedi import trajedi_surrogate
from replay.collate import collate

D, A, H, N_MEMBERS = 12, 7, 5, 3
NET = NetworkConfig(ff_hidden=16, ff_layers=1, lstm_hidden=16, lstm_layers=2)


def make_learner(pid: int = 0, alpha: float = 0.0, seed: int = 0, **kw) -> R2D2Learner:
    tj = TrajediConfig(alpha=alpha, gamma=0.7, is_clip=kw.pop("is_clip", 2.0),
                       estimator=kw.pop("estimator", "tangent"),
                       include_score_term=kw.pop("include_score_term", False))
    cfg = LearnerConfig(trajedi=tj, seed=seed, discount=0.9, n_step=kw.pop("n_step", 3),
                        lr=1e-3, **kw)
    return R2D2Learner(pid, N_MEMBERS, D, A, H, NET, cfg)


def episodes(seed: int, B: int = 5, kind: str = "sp", pid: int = 0) -> list:
    rng = np.random.default_rng(seed)
    out = []
    for b in range(B):
        ids = (pid, pid) if kind == "sp" else ((pid, N_MEMBERS) if b % 2 else (N_MEMBERS, pid))
        out.append(make_episode(int(rng.integers(2, 9)), D, A, H, policy_ids=ids, kind=kind, rng=rng))
    return out


def batch(eps, pid: int = 0, weights=None) -> Batch:
    w = None if weights is None else np.asarray(weights, dtype=np.float32)
    return collate(eps, pid, is_weight=w)


def pad_batch(b: Batch, extra: int) -> Batch:
    """The same batch with `extra` more padding steps (collate's padding values)."""
    def ext(x, fill):
        pad = np.full((x.shape[0], extra) + x.shape[2:], fill, dtype=x.dtype)
        return np.concatenate([x, pad], axis=1)
    legal = ext(b.legal, False)
    legal[:, -extra:, :, -1] = True
    return dataclasses.replace(
        b, obs=ext(b.obs, 0), legal=legal, action=ext(b.action, A - 1), acting=ext(b.acting, 0),
        reward=ext(b.reward, 0), aux=ext(b.aux, 2), aux_mask=ext(b.aux_mask, False),
        logp_mu=ext(b.logp_mu, 0), mask=ext(b.mask, False))


def member_snapshots(seed: int = 100):
    return [make_learner(j, seed=seed + j).snapshot() for j in range(N_MEMBERS)]


def params(learner):
    return [p.detach().clone() for p in learner.net.parameters()]


def grads(learner):
    return [p.grad.detach().clone() for p in learner.net.parameters()]


def huber(x: float) -> float:
    return 0.5 * x * x if abs(x) < 1 else abs(x) - 0.5


# ---------------------------------------------------------------- references


def seat_q(net, ep, s, grad: bool = False):
    """Q [T, A] of one seat's unpadded stream, run on its own."""
    obs = torch.as_tensor(ep.obs[:, s]).unsqueeze(1)
    legal = torch.as_tensor(ep.legal[:, s]).unsqueeze(1)
    with torch.set_grad_enabled(grad):
        return net(obs, legal)[0][:, 0]


def plain_log_prob(q, legal, action: int, temperature: float):
    """log pi(action) = q_a / temp - log sum_{legal a'} exp(q_a' / temp), legal moves only."""
    z = [q[a] / temperature for a in range(len(legal)) if legal[a]]
    top = max(float(v.detach()) for v in z)
    log_norm = top + torch.log(sum(torch.exp(v - top) for v in z))
    return q[action] / temperature - log_norm


def member_nets(learner, snaps):
    """Copies of every member's network: the learner's own (now) and the snapshots of the rest."""
    nets = {j: copy.deepcopy(learner.net) for j in range(N_MEMBERS)}
    for s in snaps:
        if s.policy_id != learner.policy_id:
            nets[s.policy_id].load_state_dict(s.weights)
    return nets


def plain_logp(nets, eps, T: int, temperature: float, grad_member: int | None = None):
    """[n, B, T] log pi_j(a_t | tau_t) of the acting seat's move, one step at a time (0 masked);
    with autograd through nets[grad_member]."""
    logp = torch.zeros(N_MEMBERS, len(eps), T)
    for j in range(N_MEMBERS):
        for bi, ep in enumerate(eps):
            qs = [seat_q(nets[j], ep, s, grad=(j == grad_member)) for s in (0, 1)]
            for t in range(ep.length):
                s = int(ep.acting[t])
                logp[j, bi, t] = plain_log_prob(qs[s][t], ep.legal[t, s], int(ep.action[t, s]),
                                                temperature)
    return logp


@pytest.fixture
def surrogate_calls(monkeypatch):
    """The arguments of every `trajedi_surrogate` call the learner makes."""
    calls = []

    def spy(*args, **kwargs):
        calls.append((args, kwargs))
        return trajedi_surrogate(*args, **kwargs)

    monkeypatch.setattr(pbt.base.trajedi, "trajedi_surrogate", spy)
    monkeypatch.setattr(agents.learner, "trajedi_surrogate", spy, raising=False)
    return calls


TRAJEDI_KEYS = ("jsd", "jsd_tangent", "is_mean", "is_max", "is_ess", "is_ess_unclipped",
                "is_clipped_frac", "log_ratio_mean", "log_ratio_max")


def test_td_loss_and_priorities_match_plain_loop():
    learner = make_learner(max_grad_norm=1e9)
    eps = episodes(1)
    w = np.array([1.0, 0.5, 0.8, 0.3, 1.0])
    net, tgt, d, n, eta = learner.net, learner.target, 0.9, 3, 0.9
    total, prios = 0.0, []
    for b, ep in enumerate(eps):
        L, tds = ep.length, []
        for s in (0, 1):
            q, qt = seat_q(net, ep, s), seat_q(tgt, ep, s)
            v = [float(qt[t, int(q[t].argmax())]) for t in range(L)]
            seq = 0.0
            for t in range(L):
                g = sum(d ** k * float(ep.reward[t + k]) for k in range(n) if t + k < L)
                g += d ** n * v[t + n] if t + n < L else 0.0
                td = g - float(q[t, int(ep.action[t, s])])
                seq += huber(td)
                tds.append(abs(td))
            total += w[b] * seq
        prios.append(eta * max(tds) + (1 - eta) * np.mean(tds))
    out = learner.update(batch(eps, weights=w), None, [])
    assert out["td_loss"] == pytest.approx(total / (2 * len(eps)), rel=1e-5)
    np.testing.assert_allclose(out["sp_priorities"], prios, rtol=1e-5)


@pytest.mark.parametrize("temperature", [1.0, 0.25])
def test_trajedi_log_probs_match_plain_loop(temperature, surrogate_calls):
    # Non-unit replay weights and a truncation bound that some local weights exceed.
    learner = make_learner(alpha=0.5, temperature=temperature, is_clip=0.5)
    snaps = member_snapshots()
    eps = episodes(2)
    w = np.array([1.0, 0.3, 0.7, 0.2, 0.9], dtype=np.float32)
    b = batch(eps, weights=w)
    B, T = b.mask.shape
    logp = plain_logp(member_nets(learner, snaps), eps, T, temperature).detach()
    out = learner.update(b, None, snaps)
    # The learner's log pi_j (j = 0 live, 1 and 2 snapshots) are the plain log-softmax of
    # Q_j / temperature over the legal moves, on the acting seat, at every valid step.
    (args, kwargs), = surrogate_calls
    mask = torch.as_tensor(b.mask)
    torch.testing.assert_close(torch.where(mask, args[0].detach(), 0.0), logp,
                               rtol=1e-5, atol=1e-5)
    # The replay IS weights reach the TrajeDi term as its sample weights.
    np.testing.assert_array_equal(kwargs["sample_weight"].cpu().numpy(), w)
    kw = dict(estimator="tangent", log_mu=torch.as_tensor(b.logp_mu), is_level="local",
              is_clip=0.5)
    ref, ref_x = trajedi_surrogate(logp, 0, mask, 0.7, sample_weight=torch.as_tensor(w), **kw)
    unweighted, _ = trajedi_surrogate(logp, 0, mask, 0.7, **kw)
    assert abs(float(ref) - float(unweighted)) > 1e-3  # the weights matter here
    assert 0.0 < float(ref_x["is_clipped_frac"]) < 1.0  # truncation matters here
    assert out["trajedi_loss"] == pytest.approx(float(ref), rel=1e-5, abs=1e-6)
    for key in TRAJEDI_KEYS:
        assert out[key] == pytest.approx(float(ref_x[key]), rel=1e-5, abs=1e-6), key


def test_include_score_term_reaches_the_surrogate():
    snaps = member_snapshots()
    eps = episodes(17)
    assert len({ep.length for ep in eps}) > 1  # variable lengths: the dropped term is not 0
    b = batch(eps, weights=[0.9, 0.4, 1.0, 0.6, 0.8])
    logp = plain_logp(member_nets(make_learner(0), snaps), eps, b.mask.shape[1], 0.25).detach()
    kw = dict(estimator="tangent", log_mu=torch.as_tensor(b.logp_mu), is_level="local",
              is_clip=2.0, sample_weight=torch.as_tensor(b.is_weight))
    refs = {on: float(trajedi_surrogate(logp, 0, torch.as_tensor(b.mask), 0.7,
                                        include_score_term=on, **kw)[0]) for on in (False, True)}
    assert abs(refs[True] - refs[False]) > 1e-3
    for on in (False, True):
        out = make_learner(0, 0.5, temperature=0.25, include_score_term=on).update(b, None, snaps)
        assert out["trajedi_loss"] == pytest.approx(refs[on], rel=1e-5, abs=1e-6), on
    with pytest.raises(ConfigError, match="include_score_term"):
        TrajediConfig(estimator="exact", include_score_term=True)


# ---------------------------------------------------------------- TrajeDi gradients


@pytest.mark.parametrize("estimator,score_term", [("tangent", False), ("tangent", True),
                                                  ("exact", False)])
def test_trajedi_gradient_matches_autograd_of_plain_surrogate(estimator, score_term):
    # d(TrajeDi term) / d(member i's parameters) = (gradient with alpha = 1) - (alpha = 0), and
    # it must equal autograd of the surrogate on plain-loop log-probs through a copy of member
    # i's network only: temperature 0.25, non-unit replay weights, local IS with truncation.
    snaps = member_snapshots()
    before = [{k: v.clone() for k, v in s.weights.items()} for s in snaps]
    eps = episodes(2)
    b = batch(eps, weights=[1.0, 0.3, 0.7, 0.2, 0.9])
    kw = dict(max_grad_norm=1e9, temperature=0.25, is_clip=1.0, estimator=estimator,
              include_score_term=score_term)
    plain, tj = make_learner(0, 0.0, **kw), make_learner(0, 1.0, **kw)
    nets = member_nets(tj, snaps)
    target_before = [x.detach().clone() for x in tj.target.parameters()]
    plain.update(b, None, snaps)
    out = tj.update(b, None, snaps)
    got = [g1 - g0 for g0, g1 in zip(grads(plain), grads(tj), strict=True)]
    logp = plain_logp(nets, eps, b.mask.shape[1], 0.25, grad_member=0)
    loss, ex = trajedi_surrogate(logp, 0, torch.as_tensor(b.mask), 0.7, estimator=estimator,
                                 log_mu=torch.as_tensor(b.logp_mu), is_level="local", is_clip=1.0,
                                 sample_weight=torch.as_tensor(b.is_weight),
                                 include_score_term=score_term)
    assert 0.0 < float(ex["is_clipped_frac"]) < 1.0
    ref = torch.autograd.grad(loss, list(nets[0].parameters()), allow_unused=True)
    ref = [torch.zeros_like(p) if r is None else r for p, r in zip(nets[0].parameters(), ref,
                                                                   strict=True)]
    scale = max(float(r.abs().max()) for r in ref)
    assert scale > 1e-2
    for g, r in zip(got, ref, strict=True):
        torch.testing.assert_close(g, r, rtol=1e-3, atol=1e-4 * scale)
    assert out["trajedi_loss"] == pytest.approx(float(loss.detach()), rel=1e-5, abs=1e-6)
    # Isolation: the update moved neither the target network nor the other members (their
    # snapshot tensors and the learner's cached copies of them); member i's value is above.
    assert all(torch.equal(x, y) for x, y in zip(target_before, tj.target.parameters(), strict=True))
    for s, w in zip(snaps, before, strict=True):
        assert all(torch.equal(s.weights[k], w[k]) for k in w)
    assert set(tj._member_nets) == {1, 2}
    for j, (_, net) in tj._member_nets.items():
        torch.testing.assert_close(dict(net.state_dict()), before[j], rtol=0, atol=0)


def test_identical_members_have_zero_jsd():
    learner = make_learner(1, alpha=1.0)
    own = learner.snapshot()
    snaps = [dataclasses.replace(own, policy_id=j) for j in range(N_MEMBERS)]
    out = learner.update(batch(episodes(4, pid=1), pid=1), None, snaps)
    assert abs(out["jsd"]) < 1e-6


def test_member_networks_cached_by_version():
    learner = make_learner(0, alpha=0.5)
    snaps = member_snapshots()
    b = batch(episodes(5))
    learner.update(b, None, snaps)
    net1 = learner._member_nets[1][1]
    learner.update(b, None, snaps)
    assert learner._member_nets[1][1] is net1 and learner._member_nets[1][0] == snaps[1].version
    newer = make_learner(1, seed=7).snapshot()
    newer = dataclasses.replace(newer, version=5)
    learner.update(b, None, [snaps[2], newer])
    assert learner._member_nets[1][0] == 5
    torch.testing.assert_close(dict(net1.state_dict()), newer.weights)


def test_newest_snapshot_of_each_member_is_used():
    snaps = member_snapshots()
    old = dataclasses.replace(snaps[1], version=3)
    new = dataclasses.replace(make_learner(1, seed=7).snapshot(), version=7)
    b = batch(episodes(18))

    def jsd(members):
        learner = make_learner(0, alpha=0.5)
        out = learner.update(b, None, members)
        return out["jsd"], learner._member_nets[1][0]

    want, _ = jsd([snaps[2], new])
    assert abs(want - jsd([snaps[2], old])[0]) > 1e-4  # the two versions are distinguishable
    for members in ([snaps[2], old, new], [new, snaps[2], old]):
        got, version = jsd(members)
        assert version == 7 and got == pytest.approx(want, rel=1e-6, abs=1e-7)


def test_stacked_member_eval_matches_loop():
    snaps = member_snapshots()
    b = batch(episodes(6))
    outs = [make_learner(0, 0.5, member_eval=m).update(b, None, snaps) for m in ("loop", "stacked")]
    for key in ("loss", "trajedi_loss", "jsd", "is_ess"):
        assert outs[0][key] == pytest.approx(outs[1][key], rel=1e-4, abs=1e-6)


# ---------------------------------------------------------------- invariances


def test_xp_trains_only_own_seat():
    eps = episodes(7, kind="xp")
    perturbed = []
    rng = np.random.default_rng(0)
    for ep in eps:
        other = ep.seats_of(N_MEMBERS)[0]
        e = copy.deepcopy(ep)
        e.obs[:, other] = rng.integers(0, 2, e.obs[:, other].shape)
        e.aux[:, other] = rng.integers(0, 3, e.aux[:, other].shape)
        for t in range(e.length):  # another legal move for the partner's turns
            if e.acting[t] == other:
                e.legal[t, other, :A - 1] = True
                e.action[t, other] = rng.integers(A - 1)
        perturbed.append(e)
    outs, ps = [], []
    for es in (eps, perturbed):
        learner = make_learner(0)
        outs.append(learner.update(None, batch(es), []))
        ps.append(params(learner))
    assert outs[0]["loss"] == outs[1]["loss"]
    np.testing.assert_array_equal(outs[0]["xp_priorities"], outs[1]["xp_priorities"])
    assert all(torch.equal(a, b) for a, b in zip(*ps, strict=True))
    # Control: perturbing the learner's own seat does change the loss.
    own = copy.deepcopy(eps)
    for ep in own:
        ep.obs[:, ep.seats_of(0)[0]] ^= 1
    assert make_learner(0).update(None, batch(own), [])["loss"] != outs[0]["loss"]


def test_padding_does_not_change_update():
    snaps = member_snapshots()
    sp, xp = batch(episodes(8)), batch(episodes(9, kind="xp"))
    runs = []
    for extra in (0, 6):
        learner = make_learner(0, alpha=0.5, is_clip=0.3)
        s, x = (sp, xp) if extra == 0 else (pad_batch(sp, extra), pad_batch(xp, extra))
        runs.append((learner.update(s, x, snaps), params(learner)))
    (o0, p0), (o1, p1) = runs
    assert 0.0 < o0["is_clipped_frac"] < 1.0  # the IS statistics are not trivially 1
    for key in ("loss", "td_loss", "aux_loss", "trajedi_loss", "grad_norm", "q_mean") \
            + TRAJEDI_KEYS:
        assert o0[key] == pytest.approx(o1[key], rel=1e-5, abs=1e-7), key
    np.testing.assert_allclose(o0["sp_priorities"], o1["sp_priorities"], rtol=1e-5)
    np.testing.assert_allclose(o0["xp_priorities"], o1["xp_priorities"], rtol=1e-5)
    for a, b in zip(p0, p1, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


# ---------------------------------------------------------------- state and bookkeeping


def test_state_dict_round_trip_gives_identical_updates():
    snaps = member_snapshots()
    a = make_learner(0, alpha=0.5, target_sync=2)
    for k in range(3):
        a.update(batch(episodes(10 + k)), batch(episodes(20 + k, kind="xp")), snaps)
    buf = io.BytesIO()
    torch.save(a.state_dict(), buf)
    buf.seek(0)
    b = make_learner(0, alpha=0.5, target_sync=2, seed=99)
    b.load_state_dict(torch.load(buf, weights_only=True))
    assert b.num_updates == 3
    for k in range(2):
        sp, xp = batch(episodes(30 + k)), batch(episodes(40 + k, kind="xp"))
        oa, ob = a.update(sp, xp, snaps), b.update(sp, xp, snaps)
        assert oa["loss"] == ob["loss"] and oa["td_loss"] == ob["td_loss"]
        np.testing.assert_array_equal(oa["sp_priorities"], ob["sp_priorities"])
    assert all(torch.equal(x, y) for x, y in zip(params(a), params(b), strict=True))
    assert all(torch.equal(x, y) for x, y in zip(a.target.parameters(), b.target.parameters(), strict=True))
    assert a.snapshot().version == b.snapshot().version == 5


def test_target_sync_period():
    learner = make_learner(0, target_sync=2)
    b = batch(episodes(11))
    synced = [learner.update(b, None, [])["target_synced"] for _ in range(4)]
    assert synced == [False, True, False, True]
    assert all(torch.equal(x, y) for x, y in zip(learner.net.parameters(), learner.target.parameters(), strict=True))


def test_best_response_learner_has_no_trajedi_term():
    br = make_learner(N_MEMBERS, alpha=1.0)
    assert not br.trajedi_on
    out = br.update(None, batch(episodes(12, kind="xp"), pid=N_MEMBERS), [])
    assert "jsd" not in out and np.isfinite(out["loss"])


def test_bad_batches_are_named():
    learner = make_learner(0, alpha=0.5)
    snaps = member_snapshots()
    with pytest.raises(ValueError, match="sp_batch.policy_ids"):
        learner.update(batch(episodes(13, pid=1), pid=1), None, snaps)
    eps = episodes(14)
    eps[0].legal[0, :, :] = False
    eps[0].legal[0, :, (int(eps[0].action[0, 0]) + 1) % A] = True
    with pytest.raises(ValueError, match="sp_batch.action: illegal move"):
        learner.update(batch(eps), None, snaps)
    with pytest.raises(ValueError, match="members: TrajeDi needs the snapshots of members \\[2\\]"):
        learner.update(batch(episodes(15)), None, snaps[:2])
    with pytest.raises(ValueError, match="xp_batch.kind"):
        learner.update(None, batch(episodes(16)), snaps)
