"""The learner's one-layer LSTM on one CPU thread: torch.nn.LSTM (oneDNN) against hand-written
alternatives, on the shapes the real updates use (issue 19).

Candidates (each computes the same function from the same nn.LSTM parameters):

- torch:    ``nn.LSTM`` as `agents.r2d2.RecurrentQNet` calls it (oneDNN's fused RNN kernel on CPU);
- autograd: the input projection of all steps as one GEMM, then per step one ``addmm`` with
            W_hh and the gate nonlinearities, differentiated by autograd;
- manual:   the same forward in a ``torch.autograd.Function`` with a hand-written backward:
            the per-step factors computed for all steps at once, per step only the recurrent
            GEMM and four elementwise ops, and the weight gradients as ONE GEMM each over the
            stacked steps (dW_ih = dG^T X, dW_hh = dG^T H_prev);
- jit:      `autograd` compiled with ``torch.jit.script`` (``--jit``);
- compiled: `autograd`'s cell nonlinearities under ``torch.compile`` (``--compile``; its compile
            time, wall and process CPU, is printed).

Shapes ([T steps, B sequences, hidden], input width = hidden): zsc member update's online /
target pass (4, 192, 64) and snapshot pass (4, 128, 64); configs/local.yaml's (15, 64, 128) as
the shortest early-training Hanabi batches and (80, 64, 128) as full-length games.

For each shape and candidate it first prints the max abs and max relative difference against
torch.nn.LSTM of the outputs and of every gradient (inputs and the four parameters), then the
median process-CPU ms of forward + backward and of a no-grad forward, candidates interleaved
round-robin (`--reps` rounds of 5 calls each) so that load on a shared machine hits all alike.

    OMP_NUM_THREADS=1 python benchmarks/bench_lstm.py [--reps 10] [--jit] [--compile] [--zsc-only]

The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any, Callable

import numpy as np
import torch
from torch import nn

SHAPES = [(4, 192, 64), (4, 128, 64), (15, 64, 128), (80, 64, 128)]


def lstm_autograd(x: torch.Tensor, h0: torch.Tensor, c0: torch.Tensor, w_ih: torch.Tensor,
                  w_hh: torch.Tensor, b_ih: torch.Tensor, b_hh: torch.Tensor
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """x [T, B, I], h0 / c0 [B, H] -> (outputs [T, B, H], h_T, c_T); PyTorch gate order i, f, g, o."""
    T, B = x.shape[0], x.shape[1]
    H = w_hh.shape[1]
    gx = torch.addmm(b_ih + b_hh, x.reshape(T * B, -1), w_ih.t()).view(T, B, 4 * H)
    h, c = h0, c0
    w_hh_t = w_hh.t()
    outs = []
    for t in range(T):
        g = torch.addmm(gx[t], h, w_hh_t)  # [B, 4H]
        i, f, gg, o = g.chunk(4, 1)
        c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(gg)
        h = torch.sigmoid(o) * torch.tanh(c)
        outs.append(h)
    return torch.stack(outs), h, c


class ManualLSTM(torch.autograd.Function):
    """One LSTM layer with a hand-written backward (same maths as nn.LSTM up to float order)."""

    @staticmethod
    def forward(ctx: Any, x: torch.Tensor, h0: torch.Tensor, c0: torch.Tensor, w_ih: torch.Tensor,
                w_hh: torch.Tensor, b_ih: torch.Tensor, b_hh: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        T, B, n_in = x.shape
        H = w_hh.shape[1]
        x2 = x.reshape(T * B, n_in)
        # gates [T, B, 4H]: pre-activations, overwritten in place by the activations
        gates = torch.addmm(b_ih + b_hh, x2, w_ih.t()).view(T, B, 4 * H)
        w_hh_t = w_hh.t()
        hs = x.new_empty(T + 1, B, H)  # h_0 .. h_T
        cs = x.new_empty(T + 1, B, H)  # c_0 .. c_T
        tc = x.new_empty(T, B, H)      # tanh(c_1) .. tanh(c_T)
        hs[0] = h0
        cs[0] = c0
        for t in range(T):
            g = gates[t]
            g.addmm_(hs[t], w_hh_t)
            g[:, :2 * H].sigmoid_()
            g[:, 2 * H:3 * H].tanh_()
            g[:, 3 * H:].sigmoid_()
            c = cs[t + 1]
            torch.mul(g[:, :H], g[:, 2 * H:3 * H], out=c)
            c.addcmul_(g[:, H:2 * H], cs[t])
            torch.tanh(c, out=tc[t])
            torch.mul(g[:, 3 * H:], tc[t], out=hs[t + 1])
        ctx.save_for_backward(x2, w_ih, w_hh, gates, hs, cs, tc)
        return hs[1:], hs[T].clone(), cs[T].clone()

    @staticmethod
    def backward(ctx: Any, d_out: torch.Tensor | None, d_hT: torch.Tensor | None,
                 d_cT: torch.Tensor | None) -> tuple[torch.Tensor | None, ...]:
        x2, w_ih, w_hh, gates, hs, cs, tc = ctx.saved_tensors
        T, B, H4 = gates.shape
        H = H4 // 4
        i, f, gg, o = gates.view(T, B, 4, H).unbind(2)  # each [T, B, H]
        # Factors of all steps at once: K[..., k, :] = d pre-activation of gate k per unit of
        # dc (k = i, f, g) or of dh (k = o); A = d c per unit of dh through h = o tanh(c).
        K = gates.new_empty(T, B, 4, H)
        torch.mul(gg, i * (1 - i), out=K[:, :, 0])
        torch.mul(cs[:T], f * (1 - f), out=K[:, :, 1])
        torch.mul(i, 1 - gg * gg, out=K[:, :, 2])
        torch.mul(tc, o * (1 - o), out=K[:, :, 3])
        A = o * (1 - tc * tc)
        dG = gates.new_empty(T, B, 4, H)  # d pre-activations
        dh = hs.new_zeros(B, H) if d_hT is None else d_hT.clone()
        if d_out is not None:
            dh += d_out[T - 1]
        dc = cs.new_zeros(B, H) if d_cT is None else d_cT.clone()
        for t in range(T - 1, -1, -1):
            dc.addcmul_(dh, A[t])
            torch.mul(dh, K[t, :, 3], out=dG[t, :, 3])
            torch.mul(dc.unsqueeze(1), K[t, :, :3], out=dG[t, :, :3])
            dc.mul_(f[t])
            dg = dG[t].view(B, H4)
            dh = torch.addmm(d_out[t - 1], dg, w_hh) if t > 0 and d_out is not None else dg @ w_hh
        dG2 = dG.view(T * B, H4)
        dx = (dG2 @ w_ih).view(T, B, -1) if ctx.needs_input_grad[0] else None
        dw_ih = dG2.t() @ x2                               # one GEMM over all steps
        dw_hh = dG2.t() @ hs[:T].reshape(T * B, H)         # one GEMM over all steps
        db = dG2.sum(0)
        return dx, dh, dc, dw_ih, dw_hh, db, db.clone()


def _cell(g: torch.Tensor, c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    i, f, gg, o = g.chunk(4, 1)
    c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(gg)
    return torch.sigmoid(o) * torch.tanh(c), c


def make_compiled() -> Callable[..., tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
    cell = torch.compile(_cell, dynamic=True)

    def run(x: torch.Tensor, h0: torch.Tensor, c0: torch.Tensor, w_ih: torch.Tensor,
            w_hh: torch.Tensor, b_ih: torch.Tensor, b_hh: torch.Tensor
            ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        T, B = x.shape[0], x.shape[1]
        H = w_hh.shape[1]
        gx = torch.addmm(b_ih + b_hh, x.reshape(T * B, -1), w_ih.t()).view(T, B, 4 * H)
        h, c = h0, c0
        outs = []
        for t in range(T):
            h, c = cell(torch.addmm(gx[t], h, w_hh.t()), c)
            outs.append(h)
        return torch.stack(outs), h, c
    return run


def kernel_rates(B: int, H: int, n: int = 200) -> dict[str, float]:
    """The mechanism: process-CPU rate of a plain GEMM of one step's shape ([B, H] x [H, 4H])
    and ns per element of sigmoid / tanh on a [B, 4H] tensor (aten's vectorised kernels)."""
    a, w, b = torch.randn(B, H), torch.randn(4 * H, H), torch.randn(4 * H)
    g, out = torch.randn(B, 4 * H), torch.empty(B, 4 * H)

    def per_call(fn: Callable[[], Any]) -> float:
        fn()
        p0 = time.process_time()
        for _ in range(n):
            fn()
        return (time.process_time() - p0) / n

    t_mm = per_call(lambda: torch.addmm(b, a, w.t()))
    return {"gemm_gflops": 2 * B * H * 4 * H / t_mm / 1e9,
            "sigmoid_ns_per_elem": 1e9 * per_call(lambda: torch.sigmoid(g, out=out)) / g.numel(),
            "tanh_ns_per_elem": 1e9 * per_call(lambda: torch.tanh(g, out=out)) / g.numel(),
            "mul_ns_per_elem": 1e9 * per_call(lambda: torch.mul(g, g, out=out)) / g.numel()}


def rel_err(a: torch.Tensor, ref: torch.Tensor) -> tuple[float, float]:
    """(max |a - ref|, max |a - ref| / max |ref|)."""
    d = (a - ref).abs().max().item()
    return d, d / max(ref.abs().max().item(), 1e-30)


def bench_shape(T: int, B: int, H: int, args: argparse.Namespace,
                compiled: Callable[..., tuple[torch.Tensor, torch.Tensor, torch.Tensor]] | None,
                res: dict[str, Any]) -> None:
    """Check and time every candidate on [T, B, H]; adds its figures to `res`."""
    torch.manual_seed(0)
    lstm = nn.LSTM(H, H, 1)
    w = [lstm.weight_ih_l0, lstm.weight_hh_l0, lstm.bias_ih_l0, lstm.bias_hh_l0]
    x = torch.randn(T, B, H, requires_grad=True)
    h0, c0 = 0.5 * torch.randn(B, H), 0.5 * torch.randn(B, H)
    R, Rh, Rc = torch.randn(T, B, H), torch.randn(B, H), torch.randn(B, H)
    fns: dict[str, Callable[[], tuple[torch.Tensor, torch.Tensor, torch.Tensor]]] = {
        "torch": lambda: (lambda o, s: (o, s[0][0], s[1][0]))(*lstm(x, (h0[None], c0[None]))),
        "autograd": lambda: lstm_autograd(x, h0, c0, *w),
        "manual": lambda: ManualLSTM.apply(x, h0, c0, *w),
    }
    if args.jit:
        js = torch.jit.script(lstm_autograd)
        fns["jit"] = lambda: js(x, h0, c0, *w)
    if compiled is not None:
        comp = compiled
        t0, p0 = time.perf_counter(), time.process_time()
        out = comp(x, h0, c0, *w)
        (out[0] * R).sum().backward()
        key = f"T{T}_B{B}_H{H}"
        res[f"{key}_compile_wall_s"] = round(time.perf_counter() - t0, 2)
        res[f"{key}_compile_cpu_s"] = round(time.process_time() - p0, 2)
        print(f"torch.compile of the cell, first call: {res[f'{key}_compile_wall_s']} s wall, "
              f"{res[f'{key}_compile_cpu_s']} s process CPU", flush=True)
        fns["compiled"] = lambda: comp(x, h0, c0, *w)

    def loss(out: tuple[torch.Tensor, torch.Tensor, torch.Tensor]) -> torch.Tensor:
        return (out[0] * R).sum() + (out[1] * Rh).sum() + (out[2] * Rc).sum()

    key = f"T{T}_B{B}_H{H}"
    ref = fns["torch"]()
    ref_g = torch.autograd.grad(loss(ref), [x, *w])
    for name, fn in fns.items():
        out = fn()
        g = torch.autograd.grad(loss(out), [x, *w])
        errs = [rel_err(a, b) for a, b in zip(out, ref, strict=True)]
        errs += [rel_err(a, b) for a, b in zip(g, ref_g, strict=True)]
        res[f"{key}_{name}_max_abs"] = max(e[0] for e in errs)
        res[f"{key}_{name}_max_rel"] = max(e[1] for e in errs)
    fb: dict[str, list[float]] = {k: [] for k in fns}
    nf: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(args.reps):
        for name, fn in fns.items():
            p0 = time.process_time()
            for _ in range(5):
                loss(fn()).backward()
            fb[name].append((time.process_time() - p0) / 5)
            with torch.no_grad():
                p0 = time.process_time()
                for _ in range(5):
                    fn()
                nf[name].append((time.process_time() - p0) / 5)
    flop = 2 * T * B * (2 * H) * 4 * H  # forward GEMM FLOP (input + recurrent)
    rates = kernel_rates(B, H)
    res.update({f"{key}_{k}": round(v, 3) for k, v in rates.items()})
    print(f"[T {T}, B {B}, H {H}] forward GEMM {flop / 1e6:.1f} MFLOP; one step's addmm "
          f"{rates['gemm_gflops']:.1f} GFLOP/s, sigmoid {rates['sigmoid_ns_per_elem']:.2f} / "
          f"tanh {rates['tanh_ns_per_elem']:.2f} / mul {rates['mul_ns_per_elem']:.2f} ns per element",
          flush=True)
    base_fb, base_nf = np.median(fb["torch"]), np.median(nf["torch"])
    for name in fns:
        mfb, mnf = float(np.median(fb[name])), float(np.median(nf[name]))
        res[f"{key}_{name}_fwd_bwd_ms"] = round(1e3 * mfb, 3)
        res[f"{key}_{name}_nograd_fwd_ms"] = round(1e3 * mnf, 3)
        print(f"  {name:9s} fwd+bwd {1e3 * mfb:8.3f} ms (torch / this {base_fb / mfb:.2f}x)   "
              f"no-grad fwd {1e3 * mnf:8.3f} ms ({base_nf / mnf:.2f}x, {flop / mnf / 1e9:.1f} GFLOP/s)"
              f"   max abs / rel diff vs torch {res[f'{key}_{name}_max_abs']:.1e} / "
              f"{res[f'{key}_{name}_max_rel']:.1e}", flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--reps", type=int, default=10, help="interleaved rounds of 5 calls each")
    ap.add_argument("--jit", action="store_true", help="also time torch.jit.script of `autograd`")
    ap.add_argument("--compile", action="store_true",
                    help="also time torch.compile of the cell (slow to compile)")
    ap.add_argument("--zsc-only", action="store_true", help="only the two zsc shapes (T 4)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    res: dict[str, Any] = {"threads": torch.get_num_threads(), "torch": torch.__version__}
    compiled = make_compiled() if args.compile else None
    for T, B, H in SHAPES[:2] if args.zsc_only else SHAPES:
        bench_shape(T, B, H, args, compiled, res)
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
