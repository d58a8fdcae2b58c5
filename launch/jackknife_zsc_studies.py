"""The jackknife's effect on the three signalling-game studies of RESULTS.md (issue 20, item 6).

The studies' runs are not kept, but their BR-vs-BR XP matrices are drawn, with each cell's
mean to 2 decimals, in docs/figures/zsc/{,n3_,long_}xp_{pool_br,trajedi}.png. The matrices
below are those labels, typed in by hand (rows: the first seat's seed 0-4). For each study and
method this prints the XP mean, the old SE over pairs and the delete-one-seed jackknife SE, and
for TrajeDi minus pool BR the old, the unpaired and the seed-paired jackknife SE. Last line: JSON.

    python launch/jackknife_zsc_studies.py
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from pbt import analysis  # noqa: E402

STUDIES: dict[str, dict[str, list[list[float]]]] = {
    "study 1 (240 s, 2 members)": {
        "trajedi": [[5.69, 2.38, 2.38, 1.46, 4.84], [4.32, 7.19, 5.61, 3.67, 4.33],
                    [3.98, 4.40, 7.54, 7.64, 3.72], [3.64, 3.66, 6.32, 8.00, 2.11],
                    [5.25, 2.00, 3.28, 3.59, 5.73]],
        "pool_br": [[7.45, 7.12, 0.00, 0.00, 2.07], [6.03, 7.12, 1.34, 1.34, 0.64],
                    [2.66, 3.34, 7.64, 7.11, 5.39], [1.58, 2.46, 6.55, 8.00, 5.02],
                    [3.00, 2.47, 3.41, 4.86, 7.79]]},
    "study 2 (240 CPU-s, 3 members)": {
        "trajedi": [[6.54, 5.31, 3.49, 3.03, 5.06], [3.24, 5.13, 1.60, 1.47, 2.05],
                    [1.34, 1.34, 6.10, 3.24, 1.58], [4.13, 2.51, 5.33, 6.68, 6.71],
                    [2.76, 4.90, 2.25, 4.67, 6.31]],
        "pool_br": [[6.02, 0.90, 5.47, 3.84, 1.87], [2.68, 6.33, 3.52, 5.42, 3.63],
                    [5.38, 3.67, 7.24, 5.31, 0.93], [5.27, 3.31, 4.94, 7.21, 2.40],
                    [1.99, 3.21, 1.76, 2.91, 8.00]]},
    "study 3 (480 CPU-s, 2 members)": {
        "trajedi": [[6.77, 3.77, 2.76, 2.47, 4.40], [3.59, 7.89, 3.90, 2.58, 2.89],
                    [4.37, 3.67, 7.64, 7.64, 3.72], [3.24, 2.98, 6.55, 8.00, 2.11],
                    [4.11, 1.65, 3.50, 1.81, 7.45]],
        "pool_br": [[8.00, 7.23, 0.00, 0.00, 1.78], [7.03, 7.64, 1.34, 1.34, 0.35],
                    [1.09, 2.55, 7.64, 7.64, 5.39], [0.00, 1.91, 6.55, 8.00, 5.14],
                    [1.42, 1.03, 3.41, 4.86, 7.91]]},
}
SEEDS = ["0", "1", "2", "3", "4"]


def se_over_pairs(matrix: np.ndarray) -> float:
    """The old SE: std of the unordered pairs' means / sqrt(pairs), pairs taken as independent."""
    K = len(matrix)
    pairs = [(matrix[i, j] + matrix[j, i]) / 2 for i in range(K) for j in range(i + 1, K)]
    return float(np.std(pairs, ddof=1) / math.sqrt(len(pairs)))


def main() -> int:
    out: dict[str, dict[str, float]] = {}
    for name, methods in STUDIES.items():
        jk, old = {}, {}
        for method, rows in methods.items():
            m = np.array(rows)
            jk[method], old[method] = analysis.xp_jackknife(m, SEEDS), se_over_pairs(m)
            print(f"{name} {method}: XP {jk[method].estimate:.2f}  se_pairs {old[method]:.2f}  "
                  f"se_jackknife {jk[method].se:.2f}")
        diff, paired = analysis.jackknife_difference(jk["trajedi"], jk["pool_br"])
        old_se = math.hypot(old["trajedi"], old["pool_br"])
        unpaired = math.hypot(jk["trajedi"].se, jk["pool_br"].se)
        print(f"  trajedi - pool_br {diff:+.2f}: old +- {old_se:.2f} ({diff / old_se:.2f} SE), "
              f"unpaired jackknife +- {unpaired:.2f} ({diff / unpaired:.2f} SE), "
              f"paired jackknife +- {paired:.2f} ({diff / paired:.2f} SE)")
        out[name] = {"diff": diff, "se_old": old_se, "se_unpaired": unpaired, "se_paired": paired}
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
