"""The R2D2 learner of one population member (or of the best response).

One update consumes one SP batch (member i's self-play episodes, both seats
trained: the shared policy played both) and/or one XP batch (games against
the partner policy, only the learner's own seat trained, per
``Batch.train_seat``), and minimises

    TD(sp) + TD(xp) + aux_weight * (aux(sp) + aux(xp)) + alpha * TrajeDi(sp)

Each batch's TD and aux terms are means over its trained seat-sequences
(see agents/losses.py), so an SP and an XP batch of equal size weigh the
same. The TrajeDi term (members only, alpha > 0) is the surrogate of
pbt/base/trajedi.py on member i's SP episodes: log pi_j(a_t | tau_t) of every
member j on the acting seat's history, with pi_j = softmax over legal moves
of Q_j / temperature; j = i is the live network (the same forward pass as the
TD loss, so it carries the gradient), the others are their latest snapshots
(no gradient), evaluated in one batched pass or one by one
(`LearnerConfig.member_eval`) and cached by snapshot version.

With the reward guard on (`TrajediConfig.guard`, agents/guard.py), alpha is
replaced by alpha_eff = alpha / (1 + lambda_i) (or the 'gate' variant), which
keeps member i's SP score above (1 - tolerance) times its own best so far;
the guard observes the mean score of each SP batch (`sp_return`). Guard mode 'restore'
(agents/guard.py `RestoreGuard`) instead keeps the last networks and optimiser state that met a
floor and restores them (`guard_check`, called by pbt/trainer.py with a greedy evaluation).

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
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
import torch

# the configs live in agents/config.py (torch-free); callers import them from here too
from agents.config import LearnerConfig as LearnerConfig
from agents.config import TrajediConfig as TrajediConfig
from agents.guard import RestoreGuard, RewardGuard
from agents.losses import aux_loss, double_q_bootstrap, n_step_targets, sequence_priorities, td_loss
from agents.r2d2 import NetworkConfig, RecurrentQNet, StackedQNets, network_meta, policy_log_probs
from pbt.base.config import to_dict
from pbt.base.core import STEP_SPECS, Batch, Snapshot

# Batches that arrive through Ray are read-only views into its object store; the learner
# only reads them, so torch's warning about non-writable arrays does not apply.
warnings.filterwarnings("ignore", message="The given NumPy array is not writable")


JOIN_MAX_PAD = 0.0
"""Largest fraction of padding sequence-steps with which `R2D2Learner._joint_forward` still runs
the SP and XP batches in one pass (more: one pass each). 0: only batches of equal length join,
so the joint pass never adds arithmetic. Measured (benchmarks/profile_update.py): at the
512-unit Hanabi network 97 % of the update is matmul/LSTM kernels, so any padding costs more
than the saved call; at the signalling game's size both batches almost always have the game's
full length, so they join anyway."""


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
    cols: torch.Tensor       # [K] int64 index into the 2B (b, s) columns (on the device)
    all_seats: bool


class R2D2Learner:
    """R2D2 with an aux head and the TrajeDi term, for policy `policy_id` of n members.

    policy_id in 0..n_members-1 is a member; policy_id == n_members is the
    best response (never gets the TrajeDi term). See the module docstring.
    """

    def __init__(self, policy_id: int, n_members: int, obs_dim: int, num_actions: int,
                 hand_size: int, net_cfg: NetworkConfig, cfg: LearnerConfig,
                 batch_weights: tuple[float, float] = (1.0, 1.0)):
        if n_members < 1 or not 0 <= policy_id <= n_members:
            raise ValueError(f"policy_id: must be in [0, {n_members}] (n_members = {n_members}), "
                             f"got {policy_id}")
        self.policy_id, self.n_members = policy_id, n_members
        self.net_cfg, self.cfg = net_cfg, cfg
        # (SP, XP) weights of the two batches' TD + aux losses: 1:1, except the BR under
        # population.br_weighting eq7 (pbt.schedule.batch_plan, docs/design.md §10)
        if len(batch_weights) != 2 or min(batch_weights) < 0:
            raise ValueError(f"batch_weights: expected two weights >= 0, got {batch_weights}")
        self.batch_weights = {"sp": float(batch_weights[0]), "xp": float(batch_weights[1])}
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
        # foreach: multi-tensor Adam and clipping, torch's default on CUDA (fewer kernel
        # launches); on the CPU it gives the same bits as the per-tensor loop and about its speed
        self.opt = torch.optim.Adam(self.net.parameters(), lr=cfg.lr, eps=cfg.adam_eps, foreach=True)
        self.num_updates = 0
        self._member_nets: dict[int, tuple[int, RecurrentQNet]] = {}
        self._stacked: tuple[tuple[tuple[int, int], ...], StackedQNets] | None = None
        # pinned host buffers of the batch transfer, one per batch kind, and the event that
        # marks the last copy out of each (accelerators only; see `_device_arrays`)
        self._pinned: dict[str, tuple[torch.Tensor, Any]] = {}
        # The reward guard of the TrajeDi weight (members with the term on, guard mode not 'off').
        self.guard: RewardGuard | None = None
        # the repairing guard (mode 'restore'): its rule, and the last good networks and
        # optimiser state it restores (CPU copies; None until a check meets the floor)
        self.restorer: RestoreGuard | None = None
        self._good: dict[str, Any] | None = None
        if self.trajedi_on and cfg.trajedi.guard.mode == "restore":
            self.restorer = RestoreGuard(cfg.trajedi.guard, cfg.trajedi.alpha)
        elif self.trajedi_on and cfg.trajedi.guard.mode != "off":
            self.guard = RewardGuard(cfg.trajedi.guard, cfg.trajedi.alpha)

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
        pi_i(tau); see `pbt.base.trajedi.trajedi_surrogate`); with the reward guard on
        (`TrajediConfig.guard`) and an SP batch: alpha_eff (the weight used), guard_slack,
        guard_lambda, guard_reference, guard_estimate (agents/guard.py); "sp_priorities" /
        "xp_priorities" ([B] float64 numpy) for each batch given.
        """
        if sp_batch is None and xp_batch is None:
            raise ValueError("update: got neither an SP nor an XP batch")
        with_trajedi = self.trajedi_on or (self.is_member and self.n_members >= 2
                                           and self.cfg.trajedi.monitor)
        self.net.train()
        total = torch.zeros((), device=self.device)
        out: dict[str, Any] = {}
        # Everything read back from the device this update (priorities and logged scalars) is
        # gathered here and comes back in one transfer at the end: no other host-device sync.
        prios: dict[str, torch.Tensor] = {}
        logs: list[tuple[str, torch.Tensor]] = []
        parts = []
        for name, batch in (("sp", sp_batch), ("xp", xp_batch)):
            if batch is None:
                continue
            trajedi_batch = name == "sp" and with_trajedi
            self._check_batch(batch, name, weights=trajedi_batch)
            seqs, dev = self._sequences(batch, all_seats=trajedi_batch, name=name)
            parts.append((name, batch, seqs, dev, trajedi_batch))
        # one online and one target pass over both batches (`_joint_forward`)
        passes = self._joint_forward([p[2] for p in parts])
        for (name, batch, seqs, dev, trajedi_batch), (q, aux_logits, q_tgt) in zip(
                parts, passes, strict=True):
            td, td_x = self._td_terms(seqs, q, q_tgt)
            bw = self.batch_weights[name]  # 1.0 but for an eq7 BR; 1.0 keeps the graph as it was
            total = total + (td if bw == 1.0 else bw * td)
            q_taken = q.detach().gather(-1, seqs.action[..., None]).squeeze(-1)
            logs += [("td", td.detach()), ("q_sum", (q_taken * seqs.train).sum()),
                     ("q_count", seqs.train.sum())]
            prios[name] = self._priorities(batch, seqs, td_x["td_abs"])
            if aux_logits is not None and self.cfg.aux_weight > 0.0:
                al, ax = aux_loss(aux_logits, seqs.aux, seqs.aux_mask, sync=False)
                total = total + (bw * self.cfg.aux_weight) * al
                logs += [("aux", al.detach()), ("aux_correct", ax["aux_correct"]),
                         ("aux_count", ax["aux_count"])]
            if trajedi_batch:
                tl, tx = self._trajedi_term(dev, seqs, q, members)
                if self.trajedi_on:
                    total = total + self._trajedi_weight(batch, out) * tl
                logs.append(("trajedi_loss", tl.detach()))
                logs += [(k, v) for k, v in tx.items() if _is_scalar(v)]
        self.opt.zero_grad(set_to_none=True)
        total.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(self.net.parameters(), self.cfg.max_grad_norm,
                                                   foreach=True)
        self.opt.step()
        self.num_updates += 1
        synced = self.num_updates % self.cfg.target_sync == 0
        if synced:
            self.target.load_state_dict(self.net.state_dict())
        logs += [("loss", total.detach()), ("grad_norm", grad_norm)]
        host_prios, values = _read_back(prios, logs)
        for name, pri in host_prios.items():
            out[f"{name}_priorities"] = pri
        out.update(_logged_scalars(values))
        out.update({"num_updates": self.num_updates, "target_synced": synced})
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
            **({"guard": self.guard.state_dict()} if self.guard is not None else {}),
            **({"restore_guard": {**self.restorer.state_dict(), "good": self._good}}
               if self.restorer is not None else {}),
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
        if (self.guard is None) != ("guard" not in state):
            raise ValueError("load_state_dict: " + ("the state has no reward-guard state, this "
                             "learner's guard is on" if self.guard is not None else "the state "
                             "holds reward-guard state, this learner's guard is off"))
        if self.guard is not None:
            self.guard.load_state_dict(state["guard"])
        if (self.restorer is None) != ("restore_guard" not in state):
            raise ValueError("load_state_dict: " + ("the state has no restore-guard state, this "
                             "learner's guard mode is 'restore'" if self.restorer is not None
                             else "the state holds restore-guard state, this learner's guard "
                             "mode is not 'restore'"))
        if self.restorer is not None:
            self.restorer.load_state_dict(state["restore_guard"])
            self._good = state["restore_guard"]["good"]

    def guard_due(self) -> bool:
        """The repairing guard wants a greedy evaluation of the weights now (mode 'restore')."""
        return self.restorer is not None and self.restorer.due(self.num_updates)

    def guard_final_due(self) -> bool:
        """The repairing guard's final check at the end of the run has work to do (mode
        'restore'; `RestoreGuard.final_due`)."""
        return self.restorer is not None and self.restorer.final_due(self.num_updates)

    def guard_check(self, estimate: float, final: bool = False) -> dict[str, float]:
        """Hand the repairing guard the greedy evaluation `estimate` of the current weights and
        act on its decision: weights that meet the floor become the last good snapshot (online
        and target network and optimiser state, copied to the CPU); a restore loads that
        snapshot back. `num_updates` is not rewound, so the next snapshot published is a new
        version (docs/design.md §11). `final`: the run's last check (no patience). Returns the
        guard's scalars plus "restored" (1.0 / 0.0) and "updates_lost_now"."""
        if self.restorer is None:
            raise ValueError("guard_check: this learner's guard mode is not 'restore'")
        d = self.restorer.check(estimate, self.num_updates, final)
        if d.keep:
            cpu = lambda sd: {k: v.detach().to("cpu", copy=True) for k, v in sd.items()}  # noqa: E731
            self._good = {"net": cpu(self.net.state_dict()), "target": cpu(self.target.state_dict()),
                          "opt": copy.deepcopy(_to_cpu(self.opt.state_dict()))}
        if d.restore:
            assert self._good is not None  # a restore needs a check that met the floor
            self.net.load_state_dict(self._good["net"])
            self.target.load_state_dict(self._good["target"])
            self.opt.load_state_dict(copy.deepcopy(self._good["opt"]))
        return {**self._restore_scalars(), "restored": float(d.restore),
                "updates_lost_now": float(d.lost)}

    def _restore_scalars(self) -> dict[str, float]:
        """The repairing guard's state for the logger (TensorBoard: trajedi/alpha_eff = the
        weight of the update in progress or the next one, ramp included, learner/guard_alpha =
        the full weight the ramp rises to, trajedi/guard_estimate = the last evaluation,
        trajedi/guard_reference = its floor, learner/guard_checked_at = the update it was made
        after (so the estimate pairs with its update, `launch/guard_curve.py`),
        learner/guard_restores, learner/guard_updates_lost, learner/guard_dips: checks in the
        band of two levels, `break_margin`)."""
        r = self.restorer
        assert r is not None
        # num_updates is counted after the loss, so the update in progress is num_updates + 1
        return {"alpha_eff": r.weight_at(self.num_updates + 1), "guard_alpha": r.weight,
                "guard_estimate": r.last_eval, "guard_checked_at": float(r.last_check),
                "guard_reference": r.last_floor, "guard_restores": float(r.restores),
                "guard_updates_lost": float(r.updates_lost), "guard_dips": float(r.dips)}

    # ---------------------------------------------------------------- internals

    def _trajedi_weight(self, sp_batch: Batch, out: dict[str, Any]) -> float:
        """The TrajeDi weight of this update: alpha, or with the reward guard alpha_eff.

        The guard observes `sp_return(sp_batch)`, this member's return on the SP games it just
        sampled. Those games were played by the acting policy mu (an older snapshot, with
        exploration, some of them several snapshots old in replay), so the estimate lags the
        current policy a little and includes exploration. That is acceptable here: the guard
        is slow by design (an EMA over ~1 / (1 - ema) updates, lambda moving by lr x slack per
        update), so a lag of a few snapshots is small against its own time scale, and the
        reference is formed from the same kind of data, so the lag largely cancels in the slack.
        """
        if self.restorer is not None:
            out.update(self._restore_scalars())
            return out["alpha_eff"]
        if self.guard is None:
            return self.cfg.trajedi.alpha
        g = self.guard.update(sp_return(sp_batch))
        out.update({"alpha_eff": g.weight, "guard_slack": g.slack, "guard_lambda": g.lam,
                    "guard_reference": g.reference, "guard_estimate": g.estimate})
        return g.weight

    def _check_batch(self, batch: Batch, name: str, weights: bool = False) -> None:
        """Shapes, policy ids and legality of the taken moves; with `weights` (a batch the
        TrajeDi term reads) also the values `trajedi_surrogate` requires of its sample weights,
        checked here on the host so the device copy needs no check. ValueError naming the field."""
        n = self.net
        B, T = batch.mask.shape
        sizes = {"T": T, "D": n.obs_dim, "A": n.num_actions, "H": n.hand_size}
        expect = {spec.name: (B, *spec.shape(sizes)) for spec in STEP_SPECS}  # obs [B, T, 2, D], ...
        expect.update({"length": (B,), "train_seat": (B, 2), "is_weight": (B,), "policy_ids": (B, 2)})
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
        if weights:
            w = np.asarray(batch.is_weight, dtype=np.float32)  # the dtype the surrogate gets
            if not (np.isfinite(w).all() and (w >= 0).all()):
                raise ValueError(f"{name}_batch.is_weight: TrajeDi's sample weights must be finite "
                                 "and non-negative")
            if not w.sum() > 0:
                raise ValueError(f"{name}_batch.is_weight: TrajeDi's sample weights must have a "
                                 "positive sum")

    def _device_arrays(self, batch: Batch, name: str, cols: np.ndarray) -> dict[str, torch.Tensor]:
        """Every step field of `batch` (the table's, `STEP_SPECS`) and the per-episode arrays the
        update reads, on the learner's device, moved once.

        On the CPU these are views of the batch's arrays. On an accelerator they are packed
        into one pinned host buffer (kept per batch kind and reused) and sent in one
        non-blocking copy; the tensors returned are views into its device copy. Before a
        buffer is refilled, the event recorded after its last copy is waited on (it has long
        completed: every update ends by reading its results back)."""
        # every step field of the table (STEP_SPECS: obs [B, T, 2, D] .. logp_mu [B, T]) in
        # its batch dtype, as collate makes them (no copy then), and the per-episode arrays
        arrays = {spec.name: np.asarray(getattr(batch, spec.name), dtype=spec.batch_dtype)
                  for spec in STEP_SPECS}
        arrays.update({
            "mask": np.asarray(batch.mask, dtype=bool),
            "train_seat": np.asarray(batch.train_seat, dtype=bool),
            "length": np.asarray(batch.length, dtype=np.int64),
            "is_weight": np.asarray(batch.is_weight, dtype=np.float32),
            "cols": np.asarray(cols, dtype=np.int64),
        })
        if self.device.type == "cpu":
            return {k: torch.as_tensor(v) for k, v in arrays.items()}
        spans, total = {}, 0
        for k, v in arrays.items():
            spans[k] = (total, v)
            total += -(-v.nbytes // 8) * 8  # 8-byte aligned, so each field views as its dtype
        held = self._pinned.get(name)
        if held is not None:
            held[1].synchronize()
        if held is None or held[0].numel() < total:
            held = (torch.empty(max(total, 1), dtype=torch.uint8, pin_memory=True), None)
        buf = held[0]
        host = buf.numpy()
        for off, v in spans.values():
            host[off:off + v.nbytes].view(v.dtype).reshape(v.shape)[...] = v
        dev = buf[:total].to(self.device, non_blocking=True)
        event = torch.cuda.Event()
        event.record()
        self._pinned[name] = (buf, event)
        out = {}
        for k, (off, v) in spans.items():
            dtype = torch.from_numpy(np.empty(0, v.dtype)).dtype
            out[k] = dev[off:off + v.nbytes].view(dtype).view(v.shape)
        return out

    def _sequences(self, batch: Batch, all_seats: bool, name: str = "sp"
                   ) -> tuple[_Seqs, dict[str, torch.Tensor]]:
        """Time-major seat-sequences of `batch` (all 2B, or only the trained seats), and the
        batch's arrays on the device (`_device_arrays`; the batch moves there once)."""
        B, T = batch.mask.shape
        ts = np.asarray(batch.train_seat, dtype=bool).reshape(-1)  # [2B], k = 2b + s
        dev = self._device_arrays(batch, name, np.arange(2 * B) if all_seats else np.flatnonzero(ts))
        cols = dev["cols"]
        ep = cols // 2  # episode of each sequence

        def seq(t: torch.Tensor, dtype: torch.dtype | None = None) -> torch.Tensor:
            t = t.transpose(0, 1).reshape(T, 2 * B, *t.shape[3:])  # [B, T, 2, ...] -> [T, 2B, ...]
            t = t if all_seats else t[:, cols]
            return t if dtype is None else t.to(dtype)

        mask = dev["mask"].T[:, ep]  # [T, K]
        train = mask & dev["train_seat"].reshape(-1)[cols][None, :]
        return _Seqs(
            # float once here, not in each of the 2-4 forward passes over these sequences
            obs=seq(dev["obs"], torch.float32), legal=seq(dev["legal"], torch.bool),
            action=seq(dev["action"], torch.int64),
            reward=dev["reward"].T[:, ep],
            length=dev["length"][ep],
            train=train,
            weight=dev["is_weight"][ep],
            aux=seq(dev["aux"], torch.int64),
            aux_mask=seq(dev["aux_mask"], torch.bool) & train[..., None],
            cols=cols, all_seats=all_seats), dev

    def _joint_forward(self, seqs: Sequence[_Seqs]
                       ) -> list[tuple[torch.Tensor, torch.Tensor | None, torch.Tensor]]:
        """(q [T_i, K_i, A], aux_logits [T_i, K_i, H, 3] or None, q_target [T_i, K_i, A]) of
        each batch's sequences, from one online and one target pass over all of them.

        The batches sit side by side along K (the shorter padded at its end with zero
        observations and only the no-op legal) and each output is sliced back. The LSTM is
        causal and every column is its own sequence, so a slice is exactly that batch's own
        forward pass up to float order: the batched GEMMs, and in the backward pass the
        weight gradients summed over both batches' rows at once (tests/test_learner_joint.py
        compares both against separate passes). One LSTM call instead of one per batch is
        what pays at small sizes, where each call's fixed cost dominates. The padding is wasted
        arithmetic, so batches whose lengths differ by more than `JOIN_MAX_PAD` of the joint
        pass's sequence-steps run separately (as before): at Hanabi sizes the arithmetic, not
        the per-call cost, is the update (benchmarks/profile_update.py)."""
        T = max(s.obs.shape[0] for s in seqs)
        pad_steps = sum((T - s.obs.shape[0]) * s.obs.shape[1] for s in seqs)
        if len(seqs) == 1 or pad_steps > JOIN_MAX_PAD * T * sum(s.obs.shape[1] for s in seqs):
            out = []
            for s in seqs:
                q, aux, _ = self.net(s.obs, s.legal)
                with torch.no_grad():
                    q_tgt, _, _ = self.target(s.obs, s.legal)
                out.append((q, aux, q_tgt))
            return out

        def pad(x: torch.Tensor, noop: bool = False) -> torch.Tensor:
            if x.shape[0] == T:
                return x
            fill = x.new_zeros(T - x.shape[0], *x.shape[1:])
            if noop:
                fill[..., -1] = True
            return torch.cat([x, fill])

        obs = torch.cat([pad(s.obs) for s in seqs], dim=1)  # [T, K, D]
        legal = torch.cat([pad(s.legal, noop=True) for s in seqs], dim=1)  # [T, K, A]
        q, aux, _ = self.net(obs, legal)
        with torch.no_grad():
            q_tgt, _, _ = self.target(obs, legal)
        out, at = [], 0
        for s in seqs:
            t, k = s.obs.shape[0], s.obs.shape[1]
            out.append((q[:t, at:at + k], None if aux is None else aux[:t, at:at + k],
                        q_tgt[:t, at:at + k]))
            at += k
        return out

    def _td_terms(self, seqs: _Seqs, q: torch.Tensor, q_tgt: torch.Tensor
                  ) -> tuple[torch.Tensor, dict[str, Any]]:
        """The TD loss of `seqs` from the online q [T, K, A] and the target network's q_tgt
        [T, K, A] (both from `_joint_forward`)."""
        boot = double_q_bootstrap(q, q_tgt)
        target = n_step_targets(seqs.reward, boot, seqs.length, self.cfg.discount, self.cfg.n_step)
        q_taken = q.gather(-1, seqs.action[..., None]).squeeze(-1)  # [T, K]
        return td_loss(q_taken, target, seqs.train, seqs.weight, sync=False)

    def _priorities(self, batch: Batch, seqs: _Seqs, td_abs: torch.Tensor) -> torch.Tensor:
        """Per-episode priority [B] over the |td| of all its trained steps (both seats in SP),
        on the device (read back with the update's other results)."""
        B, T = batch.mask.shape
        full = td_abs.new_zeros(T, 2 * B)
        fmask = torch.zeros(T, 2 * B, dtype=torch.bool, device=td_abs.device)
        cols = seqs.cols
        full[:, cols] = td_abs
        fmask[:, cols] = seqs.train
        # [T, 2B] -> [T, B, 2] -> [2T, B]: both seats' steps form one sequence per episode.
        flat = lambda x: x.view(T, B, 2).permute(0, 2, 1).reshape(2 * T, B)  # noqa: E731
        return sequence_priorities(flat(full), flat(fmask), self.cfg.priority_eta)

    def _acting_log_probs(self, q: torch.Tensor, seqs: _Seqs, acting: torch.Tensor) -> torch.Tensor:
        """log pi(a_t | tau_t) of the acting seat's move: q [T, 2B, A] (all seats) -> [B, T]."""
        T, K, A = q.shape
        pick = acting.T[:, :, None, None].expand(T, K // 2, 1, A)  # [T, B, 1, A]
        q_act = q.view(T, K // 2, 2, A).gather(2, pick).squeeze(2)  # [T, B, A]
        legal_act = seqs.legal.view(T, K // 2, 2, A).gather(2, pick).squeeze(2)
        a_act = seqs.action.view(T, K // 2, 2).gather(2, acting.T[:, :, None]).squeeze(2)
        logp = policy_log_probs(q_act, legal_act, self.cfg.temperature)
        return logp.gather(-1, a_act[..., None]).squeeze(-1).T  # [B, T]

    def _trajedi_term(self, dev: dict[str, torch.Tensor], seqs: _Seqs, q: torch.Tensor,
                      members: Sequence[Snapshot]) -> tuple[torch.Tensor, dict[str, Any]]:
        """The surrogate on the SP batch whose device arrays are `dev` (`_device_arrays`)."""
        from pbt.base.trajedi import trajedi_surrogate

        tc = self.cfg.trajedi
        acting = dev["acting"].to(torch.int64)  # [B, T]
        others = self._other_member_q(seqs, members)  # {j: q_j [T, 2B, A]}
        logp = []
        for j in range(self.n_members):
            if j == self.policy_id:
                logp.append(self._acting_log_probs(q, seqs, acting))
            else:
                logp.append(self._acting_log_probs(others[j], seqs, acting))
        # is_weight's values were checked on the host (`_check_batch`): no device syncs here
        return trajedi_surrogate(torch.stack(logp), self.policy_id, dev["mask"], tc.gamma,
                                 estimator=tc.estimator, log_mu=dev["logp_mu"], is_level=tc.is_level,
                                 is_clip=tc.is_clip, sample_weight=dev["is_weight"],
                                 include_score_term=tc.include_score_term, check_weights=False)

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


def sp_return(batch: Batch) -> float:
    """Mean final score of the batch's episodes: each episode's rewards summed over its moves
    (HLE rewards are score changes, and losing the last life gives back the whole score, so
    the sum is the final score), weighted by `Batch.is_weight`, so prioritized replay's
    over-sampling is corrected as it is for the TD and TrajeDi terms (with equal weights, the
    plain mean)."""
    mask = np.asarray(batch.mask, dtype=bool)
    score = np.where(mask, np.asarray(batch.reward, dtype=np.float64), 0.0).sum(1)  # [B]
    w = np.asarray(batch.is_weight, dtype=np.float64)
    return float((w * score).sum() / w.sum()) if w.sum() > 0 else float(score.mean())


def _read_back(prios: dict[str, torch.Tensor], logs: Sequence[tuple[str, torch.Tensor]]
               ) -> tuple[dict[str, np.ndarray], list[tuple[str, float]]]:
    """One device-to-host transfer of an update's results: the priorities ([B] float64 numpy
    each) and the logged 0-dim tensors (as Python floats, in order)."""
    parts = [p.detach().to(torch.float64).reshape(-1) for p in prios.values()]
    if logs:
        parts.append(torch.stack([v.detach().to(torch.float64).reshape(()) for _, v in logs]))
    flat = torch.cat(parts).cpu().numpy() if parts else np.zeros(0)
    out, at = {}, 0
    for name, p in prios.items():
        out[name] = flat[at:at + p.numel()].copy()
        at += p.numel()
    return out, [(k, float(x)) for (k, _), x in zip(logs, flat[at:], strict=True)]


def _logged_scalars(values: Sequence[tuple[str, float]]) -> dict[str, float]:
    """The update's logged scalars from the values `_read_back` returned: the per-batch parts
    combined with the same host arithmetic, in the same order, as reading each one itself."""
    out: dict[str, float] = {}
    td_sum = aux_sum = q_sum = acc_hits = correct = 0.0
    q_count = acc_count = 0
    for key, v in values:
        if key == "td":
            td_sum += v
        elif key == "q_sum":
            q_sum += v
        elif key == "q_count":
            q_count += int(v)
        elif key == "aux":
            aux_sum += v
        elif key == "aux_correct":
            correct = v
        elif key == "aux_count":
            count = int(v)
            acc_hits += (correct / count * count) if count else 0.0  # = aux_acc x count
            acc_count += count
        else:  # trajedi_loss and the surrogate's extras; loss and grad_norm (once each)
            out[key] = v
    out.update({"td_loss": td_sum, "aux_loss": aux_sum,
                "aux_acc": acc_hits / acc_count if acc_count else float("nan"),
                "q_mean": q_sum / max(q_count, 1)})
    return out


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
