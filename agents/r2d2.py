"""The R2D2 recurrent Q-network, its softmax head, and batched action selection.

One network serves one seat's observation stream: feed-forward layer(s), a
multi-layer LSTM, then a dueling value/advantage head and (optionally) an aux
head predicting each own card's class. In a two-player game the rollout and
the learner run it over both seats' streams as separate sequences of one
batch (SAD/Other-Play style: the non-acting seat sees every step and plays
the no-op).

Illegal moves are masked inside the network: ``forward`` writes `ILLEGAL_Q`
into their Q-values, so an argmax can never pick them and a softmax gives
them probability exactly 0 (``exp(-1e9 - max)`` underflows to 0 in float32,
so the legal moves' log-probabilities are exact). The value is finite on
purpose: products such as ``p * log p`` stay 0 instead of NaN. Every step has
at least one legal move (padding steps: the no-op), so nothing divides by 0.

Acting (a rollout worker, per batch of games and both seats)::

    net = network_from_snapshot(snapshot)            # or RecurrentQNet(...)
    state = net.initial_state(2 * N)                 # one LSTM state per (game, seat)
    eps = np.repeat(per_game_epsilons(N, explore), 2)  # [2N], seat-major within a game
    gen = torch.Generator().manual_seed(seed)
    while ...:
        q, state = net.step(obs.reshape(2 * N, D), legal.reshape(2 * N, A), state)
        action, logp_mu = select_actions(q, legal_2n, eps, explore, gen)   # [2N], [2N]
        ... step the env with action.view(N, 2); for finished games:
        state = net.reset_state(state, done.repeat_interleave(2))
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np
import torch
from torch import nn

# the configs live in agents/config.py (torch-free); callers import them from here too
from agents.config import ExplorationConfig as ExplorationConfig
from agents.config import NetworkConfig as NetworkConfig
from pbt.base.config import from_dict
from pbt.base.core import Snapshot

ILLEGAL_Q = -1e9
"""Q-value written into illegal moves (finite, so 0 * ILLEGAL_Q is 0, not NaN)."""
ILLEGAL_LOGIT = -1e9
"""Logit given to illegal moves in the softmax head; their probability is exactly 0."""
AUX_CLASSES = 3
"""Aux head classes per own card: 0 playable, 1 discardable, 2 other."""

State = tuple[torch.Tensor, torch.Tensor]
"""LSTM state (h, c), each [lstm_layers, B, lstm_hidden]."""


def _check_shape(name: str, x: torch.Tensor, shape: Sequence[int | None]) -> None:
    """Raise ValueError unless x.shape matches `shape` (None = any size)."""
    ok = x.dim() == len(shape) and all(s is None or s == d
                                       for s, d in zip(shape, x.shape, strict=True))
    if not ok:
        want = "[" + ", ".join("?" if s is None else str(s) for s in shape) + "]"
        raise ValueError(f"{name}: expected shape {want}, got {list(x.shape)}")


class RecurrentQNet(nn.Module):
    """R2D2 Q-network over one seat's observation stream, illegal moves masked.

    obs_dim: length D of a seat's observation vector; num_actions: A (game
    moves + 1; the last index is the no-op); hand_size: H (aux head slots).
    """

    def __init__(self, obs_dim: int, num_actions: int, hand_size: int, cfg: NetworkConfig):
        super().__init__()
        if obs_dim < 1 or num_actions < 2 or hand_size < 1:
            raise ValueError(f"RecurrentQNet: need obs_dim >= 1, num_actions >= 2, hand_size >= 1; "
                             f"got {obs_dim}, {num_actions}, {hand_size}")
        self.obs_dim, self.num_actions, self.hand_size, self.cfg = obs_dim, num_actions, hand_size, cfg
        sizes = [obs_dim] + [cfg.ff_hidden] * cfg.ff_layers
        self.ff = nn.ModuleList(nn.Linear(a, b)
                                for a, b in zip(sizes[:-1], sizes[1:], strict=True))
        self.lstm = nn.LSTM(cfg.ff_hidden, cfg.lstm_hidden, cfg.lstm_layers)
        self.adv = nn.Linear(cfg.lstm_hidden, num_actions)
        self.value = nn.Linear(cfg.lstm_hidden, 1) if cfg.dueling else None
        self.aux_head = nn.Linear(cfg.lstm_hidden, hand_size * AUX_CLASSES) if cfg.aux else None

    def initial_state(self, batch_size: int) -> State:
        """Zero LSTM state for `batch_size` sequences, on the network's device."""
        p = self.adv.weight
        shape = (self.cfg.lstm_layers, batch_size, self.cfg.lstm_hidden)
        return (p.new_zeros(shape), p.new_zeros(shape))

    @staticmethod
    def reset_state(state: State, reset: torch.Tensor) -> State:
        """Zero the state of sequences where reset [B] (bool) is True (a new game began)."""
        keep = (~reset.to(torch.bool)).to(state[0].dtype).view(1, -1, 1)  # [1, B, 1]
        return (state[0] * keep, state[1] * keep)

    def heads(self, z: torch.Tensor, legal: torch.Tensor) -> torch.Tensor:
        """Masked dueling Q from LSTM outputs z [..., lstm_hidden] and legal [..., A]."""
        adv = self.adv(z)  # [..., A]
        if self.value is not None:
            legal_f = legal.to(adv.dtype)
            # Mean over legal moves only: illegal advantages are untrained noise.
            mean = (adv * legal_f).sum(-1, keepdim=True) / legal_f.sum(-1, keepdim=True).clamp(min=1.0)
            adv = self.value(z) + adv - mean
        return adv.masked_fill(~legal, ILLEGAL_Q)

    def forward(self, obs: torch.Tensor, legal: torch.Tensor, state: State | None = None
                ) -> tuple[torch.Tensor, torch.Tensor | None, State]:
        """Run over whole sequences.

        obs [T, B, D] (uint8 or float), legal [T, B, A] bool, state: (h, c) or
        None for zeros. Returns q [T, B, A] (illegal = ILLEGAL_Q), aux_logits
        [T, B, H, 3] (None if the aux head is off), and the final state.
        """
        _check_shape("obs", obs, [None, None, self.obs_dim])
        _check_shape("legal", legal, [obs.shape[0], obs.shape[1], self.num_actions])
        if legal.dtype != torch.bool:
            raise ValueError(f"legal: expected dtype bool, got {legal.dtype}")
        x = obs.to(self.adv.weight.dtype)
        for layer in self.ff:
            x = torch.relu(layer(x))
        if state is None:
            state = self.initial_state(obs.shape[1])
        z, state = self.lstm(x, state)  # [T, B, lstm_hidden]
        q = self.heads(z, legal)
        aux = None
        if self.aux_head is not None:
            aux = self.aux_head(z).view(*z.shape[:2], self.hand_size, AUX_CLASSES)
        return q, aux, state

    def step(self, obs: torch.Tensor, legal: torch.Tensor, state: State
             ) -> tuple[torch.Tensor, State]:
        """One acting step: obs [B, D], legal [B, A], state -> (q [B, A], new state). No grad."""
        _check_shape("obs", obs, [None, self.obs_dim])
        with torch.no_grad():
            q, _, state = self.forward(obs.unsqueeze(0), legal.unsqueeze(0), state)
        return q[0], state


def policy_log_probs(q: torch.Tensor, legal: torch.Tensor, temperature: float) -> torch.Tensor:
    """Softmax head: log pi [..., A] = log_softmax over legal moves of q / temperature.

    Exact for legal moves; illegal moves get about ILLEGAL_LOGIT (probability
    exactly 0). q and legal have the same shape [..., A].
    """
    if not temperature > 0:
        raise ValueError(f"temperature: must be > 0, got {temperature}")
    if q.shape != legal.shape:
        raise ValueError(f"q and legal: shapes differ, {list(q.shape)} vs {list(legal.shape)}")
    logits = (q / temperature).masked_fill(~legal, ILLEGAL_LOGIT)
    return torch.log_softmax(logits, dim=-1)


# --------------------------------------------------------------------------
# Evaluating several members' networks at once.


class StackedQNets:
    """Q-values of m same-shaped networks on the same inputs, in one batched pass.

    The weights of the m networks are stacked along a leading member axis and
    every layer runs as one batched matmul; the LSTM is unrolled by hand
    (torch.func.vmap has no batching rule for aten::lstm). Inference only.
    """

    def __init__(self, nets: Sequence[RecurrentQNet]):
        if not nets:
            raise ValueError("StackedQNets: need at least one network")
        ref = nets[0]
        self.cfg, self.num_actions = ref.cfg, ref.num_actions
        for n in nets:
            if n.cfg != ref.cfg or n.obs_dim != ref.obs_dim or n.num_actions != ref.num_actions:
                raise ValueError("StackedQNets: networks differ in shape")
        sds = [{k: v.detach() for k, v in n.state_dict().items()} for n in nets]
        self.p = {k: torch.stack([sd[k] for sd in sds]) for k in sds[0]}  # each [m, ...]
        self.m = len(nets)

    @torch.no_grad()
    def forward(self, obs: torch.Tensor, legal: torch.Tensor) -> torch.Tensor:
        """obs [T, B, D], legal [T, B, A] -> q [m, T, B, A] (illegal = ILLEGAL_Q), zero start state."""
        p, m, cfg = self.p, self.m, self.cfg
        T, B, _ = obs.shape
        x = obs.to(p["adv.weight"].dtype)
        # The first layer shares its input: one matmul against all members' weights.
        w0 = p["ff.0.weight"]  # [m, F, D]
        h = torch.relu((x.reshape(T * B, -1) @ w0.reshape(m * cfg.ff_hidden, -1).T)
                       .view(T * B, m, cfg.ff_hidden).permute(1, 0, 2) + p["ff.0.bias"][:, None])
        for i in range(1, cfg.ff_layers):  # h [m, T*B, F]
            h = torch.relu(torch.baddbmm(p[f"ff.{i}.bias"][:, None], h,
                                         p[f"ff.{i}.weight"].transpose(1, 2)))
        H = cfg.lstm_hidden
        for layer in range(cfg.lstm_layers):
            w_ih, w_hh = p[f"lstm.weight_ih_l{layer}"], p[f"lstm.weight_hh_l{layer}"]  # [m, 4H, *]
            bias = (p[f"lstm.bias_ih_l{layer}"] + p[f"lstm.bias_hh_l{layer}"])[:, None]  # [m, 1, 4H]
            gx = torch.baddbmm(bias, h, w_ih.transpose(1, 2)).view(m, T, B, 4 * H)
            w_hh_t = w_hh.transpose(1, 2)  # [m, H, 4H]
            hs = h.new_zeros(m, B, H)
            cs = h.new_zeros(m, B, H)
            outs = []
            for t in range(T):
                g = torch.baddbmm(gx[:, t], hs, w_hh_t)  # [m, B, 4H], PyTorch gate order i, f, g, o
                i_g, f_g, g_g, o_g = g.chunk(4, dim=-1)
                cs = torch.sigmoid(f_g) * cs + torch.sigmoid(i_g) * torch.tanh(g_g)
                hs = torch.sigmoid(o_g) * torch.tanh(cs)
                outs.append(hs)
            h = torch.stack(outs, dim=1).view(m, T * B, H)
        adv = torch.baddbmm(p["adv.bias"][:, None], h, p["adv.weight"].transpose(1, 2))
        adv = adv.view(m, T, B, self.num_actions)
        legal_b = legal.unsqueeze(0)
        if cfg.dueling:
            value = torch.baddbmm(p["value.bias"][:, None], h, p["value.weight"].transpose(1, 2))
            legal_f = legal_b.to(adv.dtype)
            mean = (adv * legal_f).sum(-1, keepdim=True) / legal_f.sum(-1, keepdim=True).clamp(min=1.0)
            adv = value.view(m, T, B, 1) + adv - mean
        return adv.masked_fill(~legal_b, ILLEGAL_Q)


def network_meta(net: RecurrentQNet) -> dict[str, Any]:
    """What `network_from_snapshot` needs to rebuild `net` (plain data, rides in Snapshot.meta)."""
    from pbt.base.config import to_dict

    return {"obs_dim": net.obs_dim, "num_actions": net.num_actions, "hand_size": net.hand_size,
            "net_cfg": to_dict(net.cfg)}


def network_from_snapshot(snapshot: Snapshot, device: str | torch.device = "cpu") -> RecurrentQNet:
    """Build a RecurrentQNet from a learner's Snapshot (its meta names the shapes), in eval mode."""
    meta: Mapping[str, Any] = snapshot.meta
    missing = [k for k in ("obs_dim", "num_actions", "hand_size", "net_cfg") if k not in meta]
    if missing:
        raise ValueError(f"Snapshot.meta of policy {snapshot.policy_id}: missing keys {missing}")
    net = RecurrentQNet(meta["obs_dim"], meta["num_actions"], meta["hand_size"],
                        from_dict(NetworkConfig, dict(meta["net_cfg"])))
    net.load_state_dict(snapshot.weights)
    return net.to(device).eval()


# --------------------------------------------------------------------------
# Acting.


def per_game_epsilons(num_games: int, cfg: ExplorationConfig) -> np.ndarray:
    """[N] float32 epsilons, eps_i = eps_base ** (1 + eps_alpha * i / (N - 1)) (Ape-X).

    N = 1 gives eps_base. Zeros in the 'boltzmann' and 'greedy' modes (where
    select_actions ignores epsilon), so a rollout can always call this.
    """
    if num_games < 1:
        raise ValueError(f"num_games: must be >= 1, got {num_games}")
    if cfg.mode != "epsilon":
        return np.zeros(num_games, dtype=np.float32)
    frac = np.arange(num_games) / max(num_games - 1, 1)
    return (cfg.eps_base ** (1.0 + cfg.eps_alpha * frac)).astype(np.float32)


def select_actions(q: torch.Tensor, legal: torch.Tensor, eps: torch.Tensor | np.ndarray | None,
                   cfg: ExplorationConfig, generator: torch.Generator, check: bool = True
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """Pick one legal move per row and report its probability under the rule used.

    q [B, A], legal [B, A] bool (>= 1 legal move per row), eps [B] in [0, 1]
    (epsilon mode only; ignored otherwise). `generator` must live on q's
    device. Returns action [B] int64 and logp_mu [B] float32 = log mu(a | tau):
    epsilon: log((1 - eps) * 1[a = greedy] + eps / |legal|); boltzmann: the
    log-softmax of q / act_temperature at a; greedy: 0.

    `check`: verify that every row has a legal move and that eps is in [0, 1] (two reads of
    device values: host-device syncs on an accelerator). False for callers that checked
    both on the host (`pbt.rollout.RolloutWorker`: legal masks per step, eps once).
    """
    _check_shape("q", q, [None, None])
    _check_shape("legal", legal, list(q.shape))
    if legal.dtype != torch.bool:
        raise ValueError(f"legal: expected dtype bool, got {legal.dtype}")
    n_legal = legal.sum(-1)  # [B]
    if check and bool((n_legal == 0).any()):
        rows = torch.nonzero(n_legal == 0).flatten()[:5].tolist()
        raise ValueError(f"legal: rows {rows} have no legal move")
    B = q.shape[0]
    q = q.detach().float()
    greedy = q.masked_fill(~legal, float("-inf")).argmax(-1)  # [B]
    if cfg.mode == "greedy":
        return greedy, torch.zeros(B, dtype=torch.float32, device=q.device)
    if cfg.mode == "boltzmann":
        logp = policy_log_probs(q, legal, cfg.act_temperature)  # [B, A]
        u = torch.rand(q.shape, generator=generator, device=q.device).clamp_(1e-12, 1.0 - 1e-7)
        # Gumbel-max: argmax(logp + Gumbel noise) is a sample from softmax(logp); illegal
        # logits (-1e9) can never win against noise bounded by ~28.
        action = (logp - torch.log(-torch.log(u))).argmax(-1)
        return action, logp.gather(-1, action[:, None]).squeeze(-1)
    if eps is None:
        raise ValueError("eps: required in epsilon mode, got None")
    eps_t = torch.as_tensor(eps, dtype=torch.float32, device=q.device)
    _check_shape("eps", eps_t, [B])
    if check and bool(((eps_t < 0) | (eps_t > 1)).any()):
        raise ValueError(f"eps: must be in [0, 1], got min {eps_t.min().item()}, max {eps_t.max().item()}")
    explore = torch.rand(B, generator=generator, device=q.device) < eps_t
    # Uniform among legal moves: argmax of uniform noise with illegal entries below 0.
    noise = torch.rand(q.shape, generator=generator, device=q.device).masked_fill(~legal, -1.0)
    action = torch.where(explore, noise.argmax(-1), greedy)
    prob = eps_t / n_legal.float() + (1.0 - eps_t) * (action == greedy).float()
    return action, torch.log(prob)
