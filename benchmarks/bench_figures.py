"""Cost of a run's end-of-run evaluation, split into playing the games and drawing the figures.

Builds fresh networks of a config (members + BR), plays the evaluation pairings the runner
plays at the end of a run (`pbt.evaluation.play_pairs`, `eval.games` games each), then draws
the TensorBoard figures (`pbt.analysis.eval_figures`: the XP heatmap and one action matrix
per policy) in a fresh process state, so matplotlib's import is counted as a run pays it.
Process CPU and wall seconds of each part, one JSON line:

    python benchmarks/bench_figures.py --config configs/zsc/trajedi.yaml
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", required=True)
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    args = ap.parse_args(argv)
    import torch

    from agents.r2d2 import RecurrentQNet
    from envs.factory import make_vec_env
    from pbt.base.config import load_config
    from pbt.base.core import policy_name
    from pbt.evaluation import play_pairs, population_pairs
    from pbt.pool_config import PoolConfig

    torch.set_num_threads(1)
    cfg = load_config(PoolConfig, args.config, overrides=args.overrides)
    env = make_vec_env(cfg.game_config, 1, seed=0)
    n = cfg.population.n_members
    br = n if cfg.population.train_br else None
    ids = list(range(n)) + ([br] if br is not None else [])
    weights = {p: RecurrentQNet(env.obs_dim, env.num_actions, env.hand_size, cfg.network).state_dict()
               for p in ids}
    c0, t0 = time.process_time(), time.perf_counter()
    results = play_pairs(cfg.game_config, cfg.network, weights, population_pairs(n, br),
                         cfg.eval.games, cfg.eval.seed)
    c1, t1 = time.process_time(), time.perf_counter()
    from pbt.analysis import eval_figures

    images = eval_figures(results, {p: policy_name(p, n) for p in ids}, env.move_names())
    c2, t2 = time.process_time(), time.perf_counter()
    print(json.dumps({"config": args.config, "games_cpu_s": c1 - c0, "games_wall_s": t1 - t0,
                      "figures_cpu_s": c2 - c1, "figures_wall_s": t2 - t1,
                      "figures": len(images)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
