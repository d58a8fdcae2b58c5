"""Acting: networks by policy id, stepped together for a batch of slots, Ray-free.

A slot is one seat of one game. `BatchedPolicies` holds one network per policy id and one
LSTM state per slot; every `act` runs each policy's network once, on all the slots it
controls, and picks their moves by the exploration rule. It knows nothing of games,
matches or episodes: the rollout worker (`pbt.rollout`, which records what was played) and
the evaluator (`pbt.evaluation`, fixed seats, greedy) tell it which policy sits in which slot
(`assign`) and when a slot's game restarts (`reset`).

Policies may have different LSTM sizes (agents of different runs meet in evaluation): the
state is then padded to the largest [L, S, H], and a smaller network reads and writes the
leading block of it (`PaddedStateNet`).
"""

from __future__ import annotations

from typing import Iterable, Mapping

import numpy as np
import torch

from agents.r2d2 import ExplorationConfig, RecurrentQNet, State, select_actions
from pbt.base.core import Snapshot


def acting_device(name: str | torch.device) -> torch.device:
    """The torch device of a `RolloutConfig.device` value in this process ('auto': cuda when
    torch sees a CUDA device, else cpu)."""
    if isinstance(name, torch.device):
        return name
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


class PaddedStateNet:
    """A `RecurrentQNet` acting inside an LSTM state padded to a larger [L, B, H].

    `BatchedPolicies` keeps one state tensor for all its slots, shaped by its largest
    network; a smaller one reads and writes the leading ``[:lstm_layers, :, :lstm_hidden]``
    block of it and leaves the rest at 0.
    """

    def __init__(self, net: RecurrentQNet, layers: int, hidden: int):
        if net.cfg.lstm_layers > layers or net.cfg.lstm_hidden > hidden:
            raise ValueError(f"PaddedStateNet: network LSTM [{net.cfg.lstm_layers}, {net.cfg.lstm_hidden}] "
                             f"does not fit the padded state [{layers}, {hidden}]")
        self.net, self.layers, self.hidden = net, layers, hidden

    def initial_state(self, batch_size: int) -> State:
        z = self.net.adv.weight.new_zeros((self.layers, batch_size, self.hidden))
        return z, z.clone()

    def step(self, obs: torch.Tensor, legal: torch.Tensor, state: State) -> tuple[torch.Tensor, State]:
        """obs [B, D], legal [B, A], state each [layers, B, hidden] -> q [B, A], padded state."""
        L, H = self.net.cfg.lstm_layers, self.net.cfg.lstm_hidden
        h, c = state
        q, (h1, c1) = self.net.step(obs, legal, (h[:L, :, :H].contiguous(), c[:L, :, :H].contiguous()))
        h_out, c_out = torch.zeros_like(h), torch.zeros_like(c)
        h_out[:L, :, :H] = h1
        c_out[:L, :, :H] = c1
        return q, (h_out, c_out)


class BatchedPolicies:
    """Networks by policy id acting for `num_slots` slots together; see module docstring.

    `nets`: one network per policy id (moved to `device`, in eval mode). `exploration`: the
    rule of every move; `epsilons` [S] in [0, 1] are the slots' epsilons (epsilon mode; zeros
    by default). `seed` seeds the torch generator of the random moves. `greedy`: policy ids
    that always play their greedy move whatever the rule (scripted members,
    `PopulationConfig.fixed_members`; they draw no random numbers). Every slot must be
    `assign`-ed a policy before the first `act`.
    """

    def __init__(self, nets: Mapping[int, RecurrentQNet], num_slots: int, exploration: ExplorationConfig,
                 seed: int, device: str | torch.device = "cpu", epsilons: np.ndarray | None = None,
                 greedy: Iterable[int] = ()):
        if not nets:
            raise ValueError("BatchedPolicies: no networks")
        if num_slots < 1:
            raise ValueError(f"BatchedPolicies: num_slots must be >= 1, got {num_slots}")
        self.device = acting_device(device)
        self.exploration = exploration
        self.num_slots = int(num_slots)
        self.nets: dict[int, RecurrentQNet] = dict(nets)
        self.greedy = frozenset(int(p) for p in greedy)
        unknown = sorted(self.greedy - set(self.nets))
        if unknown:
            raise ValueError(f"BatchedPolicies: greedy policies {unknown} have no network")
        self._greedy_rule = ExplorationConfig(mode="greedy")
        for net in self.nets.values():
            net.to(self.device).eval()
        self.versions: dict[int, int] = {pid: -1 for pid in self.nets}
        """Version of the snapshot each policy's network holds (-1: none loaded yet)."""
        layers = max(n.cfg.lstm_layers for n in self.nets.values())
        hidden = max(n.cfg.lstm_hidden for n in self.nets.values())
        # what steps each policy: the network itself when its LSTM fills the shared state
        self._steppers: dict[int, RecurrentQNet | PaddedStateNet] = {
            pid: net if (net.cfg.lstm_layers, net.cfg.lstm_hidden) == (layers, hidden)
            else PaddedStateNet(net, layers, hidden) for pid, net in self.nets.items()}
        self.gen = torch.Generator(device=self.device).manual_seed(int(seed))
        eps = np.zeros(num_slots, np.float32) if epsilons is None else np.asarray(epsilons, np.float32)
        if eps.shape != (num_slots,):
            raise ValueError(f"BatchedPolicies: epsilons must be [{num_slots}], got {eps.shape}")
        # checked here once, so the per-step action selection needs no check (a host-device
        # sync on an accelerator)
        if not ((eps >= 0) & (eps <= 1)).all():
            raise ValueError(f"BatchedPolicies: epsilons must be in [0, 1], got [{eps.min()}, {eps.max()}]")
        self.slot_eps = torch.from_numpy(eps).float().to(self.device)  # [S]
        z = next(iter(self.nets.values())).adv.weight.new_zeros((layers, num_slots, hidden))
        self.h, self.c = z, z.clone()  # [L, S, H] each, on the device
        self.slot_policy = np.full(num_slots, -1, np.int64)
        """[S] policy id acting in each slot (-1: none yet)."""
        # slots whose LSTM state restarts at the next step: applied inside `act`, so on an
        # accelerator the flags ride along with that step's observations
        self._reset = np.zeros(num_slots, bool)
        self._groups: tuple[np.ndarray, list[tuple[int, int, int]]] | None = None
        self._host: torch.Tensor | None = None  # pinned staging buffer (accelerators only)

    # ------------------------------------------------------------ slots and weights
    def assign(self, slots: slice | np.ndarray, policy_ids: int | np.ndarray | tuple[int, ...]) -> None:
        """Seat `policy_ids` in `slots` (a slice, indices or a [S] bool mask); their LSTM state
        restarts at the next `act` (a new game)."""
        ids = np.asarray(policy_ids, np.int64)
        unknown = sorted(set(np.unique(ids).tolist()) - set(self.nets))
        if unknown:
            raise ValueError(f"BatchedPolicies: no network for policies {unknown}; holds {sorted(self.nets)}")
        self.slot_policy[slots] = ids
        self._reset[slots] = True
        self._groups = None  # the slots' policies changed

    def reset(self, slots: slice | np.ndarray) -> None:
        """Restart the LSTM state of `slots` (a slice, indices or a [S] bool mask) at the next
        `act`; their policies stay."""
        self._reset[slots] = True

    def load(self, snapshot: Snapshot) -> bool:
        """Load a snapshot of one of these policies if it is newer than the one held; True when
        loaded. Snapshots of other policies are ignored (False)."""
        pid = snapshot.policy_id
        if pid not in self.nets or snapshot.version <= self.versions[pid]:
            return False
        self.nets[pid].load_state_dict(snapshot.weights)
        self.versions[pid] = snapshot.version
        return True

    # ----------------------------------------------------------------- acting
    def _policy_groups(self) -> tuple[np.ndarray, list[tuple[int, int, int]]]:
        """The slots sorted by policy (stable: ascending within a policy) and each policy's
        range in that order, (policy, start, end); recomputed only after slots changed
        policy. The order travels to the device with each step's inputs (`_to_device`), so a
        policy's slots are a slice of it there and no index is copied on its own (a sync)."""
        if self._groups is None:
            flat = self.slot_policy
            if (flat < 0).any():
                raise RuntimeError(f"BatchedPolicies.act: slots {np.flatnonzero(flat < 0)[:5].tolist()} "
                                   f"have no policy (call assign)")
            order = np.argsort(flat, kind="stable").astype(np.int64)
            pids, starts, counts = np.unique(flat[order], return_index=True, return_counts=True)
            self._groups = (order, [(int(p), int(a), int(a + c))
                                    for p, a, c in zip(pids, starts, counts, strict=True)])
        return self._groups

    def _to_device(self, obs: np.ndarray, legal: np.ndarray, order: np.ndarray
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """One step's inputs on the device: obs [S, D] float, legal [S, A] bool, reset [S]
        bool, slot order [S] int64 (`_policy_groups`). On an accelerator the four travel in
        one pinned host buffer and one non-blocking copy (the previous step's `.cpu()` of its
        actions has waited for the previous copy, so the buffer is free to refill)."""
        n2, D, A = self.num_slots, obs.shape[-1], legal.shape[-1]
        if self.device.type == "cpu":
            return (torch.from_numpy(obs).float(), torch.from_numpy(legal),
                    torch.from_numpy(self._reset), torch.from_numpy(order))
        width = D + A + 1
        head = -(-n2 * width // 8) * 8  # the order's int64 bytes start 8-aligned
        if self._host is None or self._host.numel() != head + 8 * n2:
            self._host = torch.empty(head + 8 * n2, dtype=torch.uint8, pin_memory=True)
        host = self._host.numpy()
        rows = host[:n2 * width].reshape(n2, width)
        rows[:, :D] = obs
        rows[:, D:D + A] = legal
        rows[:, D + A] = self._reset
        host[head:].view(np.int64)[:] = order
        dev = self._host.to(self.device, non_blocking=True)
        slots = dev[:n2 * width].view(n2, width)
        return (slots[:, :D].float(), slots[:, D:D + A].bool(), slots[:, D + A].bool(),
                dev[head:].view(torch.int64))

    def _rule(self, pid: int) -> ExplorationConfig:
        """The acting rule of policy `pid`: greedy for a `greedy` one, else `exploration`."""
        return self._greedy_rule if pid in self.greedy else self.exploration

    @torch.no_grad()
    def act(self, obs: np.ndarray, legal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """obs [S, D] uint8, legal [S, A] bool -> actions [S] int64, logp_mu [S] float32.

        Every slot's network steps, and its LSTM state with it. One transfer to the device
        (observations, legal masks, LSTM resets, the slots' order by policy) and one back (the
        actions and their log mu, stacked). Every slot must have a legal move; checked here on
        the host, so `select_actions` runs without its checks (device syncs)."""
        n2 = self.num_slots
        obs, legal = obs.reshape(n2, -1), legal.reshape(n2, -1)
        no_move = ~legal.any(-1)
        if no_move.any():
            raise ValueError(f"legal: rows {np.flatnonzero(no_move)[:5].tolist()} have no legal move")
        order, groups = self._policy_groups()
        obs_t, legal_t, reset_t, order_t = self._to_device(obs, legal, order)
        if self._reset.any():
            fresh = reset_t[None, :, None]
            self.h, self.c = self.h.masked_fill(fresh, 0.0), self.c.masked_fill(fresh, 0.0)
            self._reset[:] = False
        if len(groups) == 1:  # one policy acts in every slot: no gather / scatter
            pid = groups[0][0]
            q, (self.h, self.c) = self._steppers[pid].step(obs_t, legal_t, (self.h, self.c))
            a, lp = select_actions(q, legal_t, self.slot_eps, self._rule(pid), self.gen, check=False)
            out = torch.stack([a.to(torch.float32), lp])
        else:
            out = torch.empty((2, n2), dtype=torch.float32, device=self.device)
            for pid, start, end in groups:
                idx = order_t[start:end]  # this policy's slots, ascending
                q, (h, c) = self._steppers[pid].step(obs_t[idx], legal_t[idx],
                                                     (self.h[:, idx], self.c[:, idx]))
                self.h[:, idx] = h
                self.c[:, idx] = c
                a, lp = select_actions(q, legal_t[idx], self.slot_eps[idx], self._rule(pid), self.gen,
                                       check=False)
                out[0, idx] = a.to(torch.float32)  # move ids are small: exact in float32
                out[1, idx] = lp
        host = out.cpu().numpy()  # the step's one transfer back
        return host[0].astype(np.int64), host[1]
