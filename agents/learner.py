"""The R2D2 learner of one population member (or of the best response).

One update consumes one SP batch (member i's self-play episodes, both seats
trained: the shared policy played both) and/or one XP batch (games against
the partner policy, only the learner's own seat trained, per
``Batch.train_seat``), and minimises

    TD(sp) + TD(xp) + aux_weight * (aux(sp) + aux(xp)) + alpha * TrajeDi(sp)

Each batch's TD and aux terms are means over its trained seat-sequences
(see agents/losses.py), so an SP and an XP batch of equal size weigh the
same. The TrajeDi term (members only, alpha > 0) is the surrogate of
pbt/trajedi.py on member i's SP episodes: log pi_j(a_t | tau_t) of every
member j on the acting seat's history, with pi_j = softmax over legal moves
of Q_j / temperature; j = i is the live network (the same forward pass as the
TD loss, so it carries the gradient), the others are their latest snapshots
(no gradient), evaluated in one batched pass or one by one
(`LearnerConfig.member_eval`) and cached by snapshot version.

Prioritized replay's importance weights (``Batch.is_weight``) scale each
episode's TD term and enter the TrajeDi surrogate as its ``sample_weight``;
the aux term (supervised) is not reweighted. Our choice.

Usage (the serial runner does this)::

    learner = R2D2Learner(i, n, obs_dim, num_actions, hand_size, net_cfg, cfg)
    out = learner.update(sp_replay.sample(B), xp_replay.sample(B), store.latest_members())
    sp_replay.update_priorities(sp_batch.indices, out["sp_priorities"])
    xp_replay.update_priorities(xp_batch.indices, out["xp_priorities"])
    store.put(learner.snapshot())
"""

from __future__ import annotations

import copy
import warnings
from dataclasses import dataclass, field
from typing import Any, Literal, Sequence

import numpy as np
import torch

from agents.losses import aux_loss, double_q_bootstrap, n_step_targets, sequence_priorities, td_loss
from agents.r2d2 import NetworkConfig, RecurrentQNet, StackedQNets, network_meta, policy_log_probs
from pbt.config import check, to_dict
from pbt.core import Batch, Snapshot

# Batches that arrive through Ray are read-only views into its object store; the learner
# only reads them, so torch's warning about non-writable arrays does not apply.
warnings.filterwarnings("ignore", message="The given NumPy array is not writable")


@dataclass
class TrajediConfig:
    """The TrajeDi diversity term of a member's loss (pbt/trajedi.py, DESIGN.md sections 1-3)."""

    alpha: float = 0.0
    """Weight of the TrajeDi surrogate in the loss (eq. 7's alpha); 0 turns the term off."""
    gamma: float = 0.5
    """Action discount of the local action kernel (eq. 4, exponent gamma^|t - t'|), in [0, 1];
    1 = whole-trajectory JSD, 0 = per-action JSD. Our choice (the paper gives no Hanabi value)."""
    estimator: Literal["tangent", "exact"] = "tangent"
    """'tangent': the paper's eq. 6; 'exact': the exact gradient of DESIGN.md section 2b."""
    include_score_term: bool = False
    """'tangent' only. False = eq. 6 exactly as printed in the paper, the default every existing
    config and measured result uses. Eq. 6 drops (1/n) E_{pi_i}[(1/T) sum_t grad log delta_i,t],
    which is zero when every game has the same length T (or gamma = 1) but not in expectation
    when T(tau) varies and gamma < 1, as Hanabi game lengths do: False is then biased.
    True = keep that term: unbiased for grad JSD~_gamma on variable-length games
    (pbt/trajedi.py `trajedi_surrogate`)."""
    is_level: Literal["trajectory", "local"] = "local"
    """Off-policy importance weights: 'trajectory' = pi_i(tau) / mu(tau); 'local' = the
    gamma-kernel version rho_t (DESIGN.md section 3). Our choice."""
    is_clip: float | None = 1.0
    """Truncation bound of the importance weights (null: no truncation, unbiased but wild);
    1.0 follows V-trace's rho-bar (Espeholt et al. 2018)."""
    monitor: bool = False
    """Compute and log the JSD estimate even when alpha = 0 (costs the other members'
    forward passes): lets unregularised baseline pools report their diversity too."""

    def __post_init__(self) -> None:
        check(self.alpha >= 0.0, "alpha", f"must be >= 0, got {self.alpha}")
        check(0.0 <= self.gamma <= 1.0, "gamma", f"must be in [0, 1], got {self.gamma}")
        check(not self.include_score_term or self.estimator == "tangent", "include_score_term",
              f"applies only to estimator 'tangent' (the exact estimator drops nothing), got "
              f"estimator {self.estimator!r}")
        check(self.is_clip is None or self.is_clip > 0.0, "is_clip",
              f"must be > 0 or null, got {self.is_clip}")


@dataclass
class LearnerConfig:
    """Optimisation settings of one R2D2 learner."""

    lr: float = 6.25e-5
    """Adam learning rate (SAD, Hu & Foerster 2020; Other-Play, Hu et al. 2020: 6.25e-5)."""
    adam_eps: float = 1.5e-5
    """Adam epsilon (SAD / Other-Play: 1.5e-5)."""
    discount: float = 0.999
    """Reward discount per move, in [0, 1] (SAD / Other-Play: 0.999)."""
    n_step: int = 3
    """Steps of the n-step TD target (SAD / Other-Play: 3)."""
    target_sync: int = 2500
    """Updates between copies of the online network into the target network
    (R2D2, Kapturowski et al. 2019: 2500)."""
    batch_size: int = 128
    """Episodes per sampled batch, SP and XP each (SAD / Other-Play: 128). The learner takes
    whatever batch it is given; the runner samples this many."""
    max_grad_norm: float = 5.0
    """Gradient clipping by global L2 norm (SAD / Other-Play: 5)."""
    priority_eta: float = 0.9
    """Sequence priority eta * max_t |td| + (1 - eta) * mean_t |td| (R2D2: 0.9)."""
    aux_weight: float = 0.25
    """Weight of the aux card-class cross-entropy in the loss (0 = off). Our choice."""
    temperature: float = 1.0
    """Temperature of the softmax head pi = softmax(Q / temperature) over legal moves, used by
    TrajeDi (dimensionless, > 0). Our choice."""
    trajedi: TrajediConfig = field(default_factory=TrajediConfig)
    """The TrajeDi diversity term."""
    member_eval: Literal["loop", "stacked"] = "loop"
    """How the other members' snapshots are evaluated for TrajeDi: 'loop' = one cuDNN/oneDNN
    LSTM pass per member; 'stacked' = all members in one pass with stacked weights (LSTM
    unrolled by hand). Outputs agree; pick the faster on your hardware (benchmarks/bench_learner.py)."""
    device: str = "cpu"
    """Torch device of the networks ('cpu', 'cuda', 'cuda:1', ...)."""
    seed: int = 0
    """Seed of the network initialisation, mixed with the policy id (and of the learner's
    generator, which the update does not draw from today: it is deterministic)."""

    def __post_init__(self) -> None:
        check(self.lr > 0.0, "lr", f"must be > 0, got {self.lr}")
        check(self.adam_eps > 0.0, "adam_eps", f"must be > 0, got {self.adam_eps}")
        check(0.0 <= self.discount <= 1.0, "discount", f"must be in [0, 1], got {self.discount}")
        check(self.n_step >= 1, "n_step", f"must be >= 1, got {self.n_step}")
        check(self.target_sync >= 1, "target_sync", f"must be >= 1, got {self.target_sync}")
        check(self.batch_size >= 1, "batch_size", f"must be >= 1, got {self.batch_size}")
        check(self.max_grad_norm > 0.0, "max_grad_norm", f"must be > 0, got {self.max_grad_norm}")
        check(0.0 <= self.priority_eta <= 1.0, "priority_eta",
              f"must be in [0, 1], got {self.priority_eta}")
        check(self.aux_weight >= 0.0, "aux_weight", f"must be >= 0, got {self.aux_weight}")
        check(self.temperature > 0.0, "temperature", f"must be > 0, got {self.temperature}")
        check(self.seed >= 0, "seed", f"must be >= 0, got {self.seed}")
        check(self.device == "cpu" or self.device.startswith("cuda"), "device",
              f"must be 'cpu' or 'cuda[:k]', got {self.device!r}")


@dataclass
class _Seqs:
    """A batch as time-major seat-sequences, k = 2 * b + s over the selected (b, s)."""

    obs: torch.Tensor        # [T, K, D] float32 (converted once for all forward passes)
    legal: torch.Tensor      # [T, K, A] bool
    action: torch.Tensor     # [T, K] int64
    reward: torch.Tensor     # [T, K]
    length: torch.Tensor     # [K]
    train: torch.Tensor      # [T, K] bool: valid step of a trained seat
    weight: torch.Tensor     # [K] IS weight of the sequence's episode
    aux: torch.Tensor        # [T, K, H] int64
    aux_mask: torch.Tensor   # [T, K, H] bool
    cols: np.ndarray         # [K] index into the 2B (b, s) columns
    all_seats: bool


class R2D2Learner:
    """R2D2 with an aux head and the TrajeDi term, for policy `policy_id` of n members.

    policy_id in 0..n_members-1 is a member; policy_id == n_members is the
    best response (never gets the TrajeDi term). See the module docstring.
    """

    def __init__(self, policy_id: int, n_members: int, obs_dim: int, num_actions: int,
                 hand_size: int, net_cfg: NetworkConfig, cfg: LearnerConfig):
        if n_members < 1 or not 0 <= policy_id <= n_members:
            raise ValueError(f"policy_id: must be in [0, {n_members}] (n_members = {n_members}), "
                             f"got {policy_id}")
        self.policy_id, self.n_members = policy_id, n_members
        self.net_cfg, self.cfg = net_cfg, cfg
        self.device = torch.device(cfg.device)
        self.is_member = policy_id < n_members
        self.generator = torch.Generator().manual_seed(cfg.seed)
        # Members differ at initialisation even when they share cfg.seed.
        init_seed = int(np.random.SeedSequence([cfg.seed, policy_id]).generate_state(1)[0])
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(init_seed)
            net = RecurrentQNet(obs_dim, num_actions, hand_size, net_cfg)
        self.net = net.to(self.device)
        self.target = copy.deepcopy(self.net).requires_grad_(False)
        self.opt = torch.optim.Adam(self.net.parameters(), lr=cfg.lr, eps=cfg.adam_eps)
        self.num_updates = 0
        self._member_nets: dict[int, tuple[int, RecurrentQNet]] = {}
        self._stacked: tuple[tuple[tuple[int, int], ...], StackedQNets] | None = None

    # ------------------------------------------------------------------ public

    @property
    def trajedi_on(self) -> bool:
        """The TrajeDi term enters this learner's loss."""
        return self.is_member and self.n_members >= 2 and self.cfg.trajedi.alpha > 0.0

    def update(self, sp_batch: Batch | None, xp_batch: Batch | None,
               members: Sequence[Snapshot] = ()) -> dict[str, Any]:
        """One gradient step; returns scalars for the logger and the new priorities.

        members: latest snapshots of the population (needed when the TrajeDi
        term or its monitor is on: every member other than this one; extra
        entries such as the BR or this learner's own snapshot are ignored).
        Keys: loss, td_loss, aux_loss, aux_acc, q_mean, grad_norm, num_updates,
        target_synced; with TrajeDi: trajedi_loss, jsd, jsd_tangent, is_mean,
        is_max, is_ess (after truncation), is_ess_unclipped (before),
        is_clipped_frac, log_ratio_mean and log_ratio_max (of log pi_hat(tau) /
        pi_i(tau); see `pbt.trajedi.trajedi_surrogate`); "sp_priorities" /
        "xp_priorities" ([B] float64 numpy) for each batch given.
        """
        if sp_batch is None and xp_batch is None:
            raise ValueError("update: got neither an SP nor an XP batch")
        with_trajedi = self.trajedi_on or (self.is_member and self.n_members >= 2
                                           and self.cfg.trajedi.monitor)
        self.net.train()
        total = torch.zeros((), device=self.device)
        out: dict[str, Any] = {}
        td_sum = aux_sum = 0.0
        q_sum, q_count, acc_hits, acc_count = 0.0, 0, 0.0, 0
        for name, batch in (("sp", sp_batch), ("xp", xp_batch)):
            if batch is None:
                continue
            self._check_batch(batch, name)
            seqs = self._sequences(batch, all_seats=(name == "sp" and with_trajedi))
            q, aux_logits, _ = self.net(seqs.obs, seqs.legal)  # [T, K, A]
            td, td_x = self._td_terms(seqs, q)
            total = total + td
            td_sum += float(td.detach())
            q_taken = q.detach().gather(-1, seqs.action[..., None]).squeeze(-1)
            q_sum += float((q_taken * seqs.train).sum())
            q_count += int(seqs.train.sum())
            out[f"{name}_priorities"] = self._priorities(batch, seqs, td_x["td_abs"])
            if aux_logits is not None and self.cfg.aux_weight > 0.0:
                al, ax = aux_loss(aux_logits, seqs.aux, seqs.aux_mask)
                total = total + self.cfg.aux_weight * al
                aux_sum += float(al.detach())
                acc_hits += (ax["aux_acc"] * ax["aux_count"]) if ax["aux_count"] else 0.0
                acc_count += ax["aux_count"]
            if name == "sp" and with_trajedi:
                tl, tx = self._trajedi_term(batch, seqs, q, members)
                if self.trajedi_on:
                    total = total + self.cfg.trajedi.alpha * tl
                out["trajedi_loss"] = float(tl.detach())
                out.update({k: float(v) for k, v in tx.items() if _is_scalar(v)})
        self.opt.zero_grad(set_to_none=True)
        total.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(self.net.parameters(), self.cfg.max_grad_norm)
        self.opt.step()
        self.num_updates += 1
        synced = self.num_updates % self.cfg.target_sync == 0
        if synced:
            self.target.load_state_dict(self.net.state_dict())
        out.update({
            "loss": float(total.detach()), "td_loss": td_sum, "aux_loss": aux_sum,
            "aux_acc": acc_hits / acc_count if acc_count else float("nan"),
            "q_mean": q_sum / max(q_count, 1), "grad_norm": float(grad_norm),
            "num_updates": self.num_updates, "target_synced": synced,
        })
        return out

    def snapshot(self) -> Snapshot:
        """CPU copy of the online network, version = updates done; meta rebuilds the net."""
        weights = {k: v.detach().to("cpu", copy=True) for k, v in self.net.state_dict().items()}
        return Snapshot(policy_id=self.policy_id, version=self.num_updates, weights=weights,
                        meta=network_meta(self.net))

    def state_dict(self) -> dict[str, Any]:
        """Everything to resume bit-identically; loadable with torch.load(weights_only=True)."""
        cpu = lambda sd: {k: v.detach().cpu() for k, v in sd.items()}  # noqa: E731
        return {
            "policy_id": self.policy_id, "n_members": self.n_members,
            "net_meta": network_meta(self.net), "cfg": to_dict(self.cfg),
            "net": cpu(self.net.state_dict()), "target": cpu(self.target.state_dict()),
            "opt": _to_cpu(self.opt.state_dict()), "num_updates": self.num_updates,
            "generator": self.generator.get_state(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore `state_dict()`'s output; the network shapes must match this learner's."""
        if state.get("net_meta") != network_meta(self.net):
            raise ValueError(f"load_state_dict: network shape {state.get('net_meta')} does not "
                             f"match this learner's {network_meta(self.net)}")
        if state.get("policy_id") != self.policy_id:
            raise ValueError(f"load_state_dict: state of policy {state.get('policy_id')}, "
                             f"this learner is policy {self.policy_id}")
        self.net.load_state_dict(state["net"])
        self.target.load_state_dict(state["target"])
        self.opt.load_state_dict(state["opt"])
        self.num_updates = int(state["num_updates"])
        self.generator.set_state(state["generator"])

    # ---------------------------------------------------------------- internals

    def _check_batch(self, batch: Batch, name: str) -> None:
        """Shapes, policy ids and legality of the taken moves; ValueError naming the field."""
        n = self.net
        B, T = batch.mask.shape
        expect = {"obs": (B, T, 2, n.obs_dim), "legal": (B, T, 2, n.num_actions),
                  "action": (B, T, 2), "acting": (B, T), "reward": (B, T),
                  "aux": (B, T, 2, n.hand_size), "aux_mask": (B, T, 2, n.hand_size),
                  "logp_mu": (B, T), "length": (B,), "train_seat": (B, 2), "is_weight": (B,),
                  "policy_ids": (B, 2)}
        for key, shape in expect.items():
            got = tuple(np.shape(getattr(batch, key)))
            if got != shape:
                raise ValueError(f"{name}_batch.{key}: expected shape {list(shape)}, got {list(got)}")
        if batch.kind != name:
            raise ValueError(f"{name}_batch.kind: expected {name!r}, got {batch.kind!r}")
        ids, ts = np.asarray(batch.policy_ids), np.asarray(batch.train_seat, dtype=bool)
        if name == "sp" and not (ids == self.policy_id).all():
            raise ValueError(f"sp_batch.policy_ids: expected all {self.policy_id}, got "
                             f"{np.unique(ids).tolist()}")
        if name == "sp" and not ts.all():
            raise ValueError("sp_batch.train_seat: self-play trains both seats; got some False")
        if (ts & (ids != self.policy_id)).any():
            raise ValueError(f"{name}_batch.train_seat: marks a seat not played by policy "
                             f"{self.policy_id}")
        a = np.asarray(batch.action)
        if a.min() < 0 or a.max() >= n.num_actions:
            raise ValueError(f"{name}_batch.action: values must be in [0, {n.num_actions}), got "
                             f"[{a.min()}, {a.max()}]")
        taken_legal = np.take_along_axis(np.asarray(batch.legal), a[..., None], -1)[..., 0]
        bad = np.asarray(batch.mask, dtype=bool)[..., None] & ~taken_legal  # [B, T, 2]
        if bad.any():
            b, t, s = np.argwhere(bad)[0]
            raise ValueError(f"{name}_batch.action: illegal move {a[b, t, s]} at episode {b}, "
                             f"step {t}, seat {s}")

    def _sequences(self, batch: Batch, all_seats: bool) -> _Seqs:
        """Time-major seat-sequences of `batch`: all 2B, or only the trained seats."""
        dev = self.device
        B, T = batch.mask.shape
        ts = np.asarray(batch.train_seat, dtype=bool).reshape(-1)  # [2B], k = 2b + s
        cols = np.arange(2 * B) if all_seats else np.flatnonzero(ts)
        ep = cols // 2  # episode of each sequence

        def seq(x: np.ndarray, dtype: torch.dtype | None = None) -> torch.Tensor:
            t = torch.as_tensor(np.asarray(x)).to(dev)  # [B, T, 2, ...]
            t = t.transpose(0, 1).reshape(T, 2 * B, *t.shape[3:])[:, torch.as_tensor(cols)]
            return t if dtype is None else t.to(dtype)

        mask = torch.as_tensor(np.asarray(batch.mask, dtype=bool)).to(dev).T[:, ep]  # [T, K]
        train = mask & torch.as_tensor(ts[cols]).to(dev)[None, :]
        return _Seqs(
            # float once here, not in each of the 2-4 forward passes over these sequences
            obs=seq(batch.obs, torch.float32), legal=seq(batch.legal, torch.bool),
            action=seq(batch.action, torch.int64),
            reward=torch.as_tensor(np.asarray(batch.reward, dtype=np.float32)).to(dev).T[:, ep],
            length=torch.as_tensor(np.asarray(batch.length, dtype=np.int64)).to(dev)[ep],
            train=train,
            weight=torch.as_tensor(np.asarray(batch.is_weight, dtype=np.float32)).to(dev)[ep],
            aux=seq(batch.aux, torch.int64),
            aux_mask=seq(batch.aux_mask, torch.bool) & train[..., None],
            cols=cols, all_seats=all_seats)

    def _td_terms(self, seqs: _Seqs, q: torch.Tensor) -> tuple[torch.Tensor, dict[str, Any]]:
        with torch.no_grad():
            q_tgt, _, _ = self.target(seqs.obs, seqs.legal)
        boot = double_q_bootstrap(q, q_tgt)
        target = n_step_targets(seqs.reward, boot, seqs.length, self.cfg.discount, self.cfg.n_step)
        q_taken = q.gather(-1, seqs.action[..., None]).squeeze(-1)  # [T, K]
        return td_loss(q_taken, target, seqs.train, seqs.weight)

    def _priorities(self, batch: Batch, seqs: _Seqs, td_abs: torch.Tensor) -> np.ndarray:
        """Per-episode priority over the |td| of all its trained steps (both seats in SP)."""
        B, T = batch.mask.shape
        full = td_abs.new_zeros(T, 2 * B)
        fmask = torch.zeros(T, 2 * B, dtype=torch.bool, device=td_abs.device)
        cols = torch.as_tensor(seqs.cols, device=td_abs.device)
        full[:, cols] = td_abs
        fmask[:, cols] = seqs.train
        # [T, 2B] -> [T, B, 2] -> [2T, B]: both seats' steps form one sequence per episode.
        flat = lambda x: x.view(T, B, 2).permute(0, 2, 1).reshape(2 * T, B)  # noqa: E731
        pri = sequence_priorities(flat(full), flat(fmask), self.cfg.priority_eta)
        return pri.cpu().numpy().astype(np.float64)

    def _acting_log_probs(self, q: torch.Tensor, seqs: _Seqs, acting: torch.Tensor) -> torch.Tensor:
        """log pi(a_t | tau_t) of the acting seat's move: q [T, 2B, A] (all seats) -> [B, T]."""
        T, K, A = q.shape
        pick = acting.T[:, :, None, None].expand(T, K // 2, 1, A)  # [T, B, 1, A]
        q_act = q.view(T, K // 2, 2, A).gather(2, pick).squeeze(2)  # [T, B, A]
        legal_act = seqs.legal.view(T, K // 2, 2, A).gather(2, pick).squeeze(2)
        a_act = seqs.action.view(T, K // 2, 2).gather(2, acting.T[:, :, None]).squeeze(2)
        logp = policy_log_probs(q_act, legal_act, self.cfg.temperature)
        return logp.gather(-1, a_act[..., None]).squeeze(-1).T  # [B, T]

    def _trajedi_term(self, batch: Batch, seqs: _Seqs, q: torch.Tensor,
                      members: Sequence[Snapshot]) -> tuple[torch.Tensor, dict[str, Any]]:
        from pbt.trajedi import trajedi_surrogate

        tc = self.cfg.trajedi
        dev = self.device
        acting = torch.as_tensor(np.asarray(batch.acting, dtype=np.int64)).to(dev)  # [B, T]
        others = self._other_member_q(seqs, members)  # {j: q_j [T, 2B, A]}
        logp = []
        for j in range(self.n_members):
            if j == self.policy_id:
                logp.append(self._acting_log_probs(q, seqs, acting))
            else:
                logp.append(self._acting_log_probs(others[j], seqs, acting))
        mask = torch.as_tensor(np.asarray(batch.mask, dtype=bool)).to(dev)
        log_mu = torch.as_tensor(np.asarray(batch.logp_mu, dtype=np.float32)).to(dev)
        weight = torch.as_tensor(np.asarray(batch.is_weight, dtype=np.float32)).to(dev)
        return trajedi_surrogate(torch.stack(logp), self.policy_id, mask, tc.gamma,
                                 estimator=tc.estimator, log_mu=log_mu, is_level=tc.is_level,
                                 is_clip=tc.is_clip, sample_weight=weight,
                                 include_score_term=tc.include_score_term)

    def _latest_members(self, members: Sequence[Snapshot]) -> dict[int, Snapshot]:
        latest: dict[int, Snapshot] = {}
        for s in members:
            if s.policy_id < self.n_members and s.policy_id != self.policy_id:
                if s.policy_id not in latest or s.version > latest[s.policy_id].version:
                    latest[s.policy_id] = s
        missing = sorted(set(range(self.n_members)) - {self.policy_id} - set(latest))
        if missing:
            raise ValueError(f"members: TrajeDi needs the snapshots of members {missing}; got "
                             f"policy ids {sorted(s.policy_id for s in members)}")
        return latest

    def _member_net(self, snap: Snapshot) -> RecurrentQNet:
        """The cached network of another member, reloaded only when its version changed."""
        cached = self._member_nets.get(snap.policy_id)
        if cached is not None and cached[0] == snap.version:
            return cached[1]
        net = cached[1] if cached is not None else copy.deepcopy(self.target)
        net.load_state_dict(snap.weights)
        net.eval().requires_grad_(False)
        self._member_nets[snap.policy_id] = (snap.version, net)
        return net

    def _other_member_q(self, seqs: _Seqs, members: Sequence[Snapshot]) -> dict[int, torch.Tensor]:
        latest = self._latest_members(members)
        ids = sorted(latest)
        nets = [self._member_net(latest[j]) for j in ids]
        if self.cfg.member_eval == "stacked":
            key = tuple((j, latest[j].version) for j in ids)
            if self._stacked is None or self._stacked[0] != key:
                self._stacked = (key, StackedQNets(nets))
            q = self._stacked[1].forward(seqs.obs, seqs.legal)  # [m, T, 2B, A]
            return {j: q[k] for k, j in enumerate(ids)}
        with torch.no_grad():
            return {j: net(seqs.obs, seqs.legal)[0] for j, net in zip(ids, nets, strict=True)}


def _is_scalar(v: Any) -> bool:
    return isinstance(v, (int, float)) or (isinstance(v, torch.Tensor) and v.numel() == 1)


def _to_cpu(x: Any) -> Any:
    """Optimizer state with every tensor on the CPU (containers kept)."""
    if isinstance(x, torch.Tensor):
        return x.detach().cpu()
    if isinstance(x, dict):
        return {k: _to_cpu(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_to_cpu(v) for v in x]
    if isinstance(x, tuple):
        return tuple(_to_cpu(v) for v in x)
    return x
