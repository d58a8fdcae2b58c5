"""Where one learner update's CPU time goes: torch.profiler over `--reps` real updates of a
config's learner (benchmarks/learner_serve.py builds it), one torch thread.

Prints the share of self CPU time in the dense-arithmetic kernels (matmuls and the LSTM:
aten::mm / addmm / bmm / baddbmm / linear's kernels / lstm and its oneDNN and backward
kernels), i.e. how close the update runs to the arithmetic limit, then the top operators,
then one JSON line.

    python benchmarks/profile_update.py --config configs/hanabi_op_trajedi.yaml --role member \\
        --set learner.batch_size=32 --set xp_batch_size=32 --reps 3
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import learner_serve  # noqa: E402

ARITH = ("aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm", "aten::matmul",
         "aten::_thnn_fused_lstm_cell", "aten::mkldnn_rnn_layer", "aten::mkldnn_rnn_layer_backward",
         "aten::lstm", "aten::_thnn_fused_lstm_cell_backward_impl", "aten::addmm_")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", required=True)
    ap.add_argument("--role", default="member", choices=["member", "br", "independent"])
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--fill", type=int, default=2)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--top", type=int, default=15)
    args = ap.parse_args(argv)
    import torch
    from torch.profiler import ProfilerActivity, profile

    with tempfile.TemporaryDirectory() as tmp:
        roles = learner_serve.build(Path(__file__).resolve().parent.parent, args.config,
                                    args.overrides, args.fill, tmp)
        fn = roles[args.role]
        fn()
        torch.set_num_threads(1)
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            for _ in range(args.reps):
                fn()
    events = prof.key_averages()
    total = sum(e.self_cpu_time_total for e in events)
    arith = sum(e.self_cpu_time_total for e in events if e.key in ARITH)
    for e in sorted(events, key=lambda e: -e.self_cpu_time_total)[:args.top]:
        print(f"{e.key:50s} {e.self_cpu_time_total / 1e3 / args.reps:9.2f} ms/update  {e.count // args.reps:6d} calls",
              file=sys.stderr)
    print(json.dumps({"config": args.config, "role": args.role,
                      "ms_per_update_profiled": total / 1e3 / args.reps,
                      "arith_share": arith / total if total else 0.0}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
