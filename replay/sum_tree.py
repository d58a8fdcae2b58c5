"""Array-based binary sum tree over non-negative priorities, vectorised over batches.

Layout: ``tree`` has ``2 * L`` float64 entries, where ``L`` is ``capacity``
rounded up to a power of two. Node 1 is the root, node ``n`` has children
``2n`` and ``2n + 1``, and leaf ``i`` is node ``L + i``. Leaves past
``capacity`` stay 0 forever. Entry 0 is unused.

Every internal node is always *recomputed* as ``left + right`` from its two
children (never updated by adding a delta), so the tree is a pure function of
its leaves: no round-off drift accumulates over millions of updates, and a
node is positive exactly when one of its children is. `find` relies on that
to never return a zero-priority leaf.
"""

from __future__ import annotations

from typing import Any

import numpy as np


def _as_index_array(indices: Any, capacity: int, name: str = "indices") -> np.ndarray:
    idx = np.asarray(indices)
    if idx.ndim != 1:
        raise ValueError(f"{name}: expected a 1-d array of slot indices, got shape {idx.shape}")
    if idx.size and not np.issubdtype(idx.dtype, np.integer):
        raise ValueError(f"{name}: expected integer slot indices, got dtype {idx.dtype}")
    idx = idx.astype(np.int64, copy=False)
    if idx.size and (idx.min() < 0 or idx.max() >= capacity):
        bad = idx[(idx < 0) | (idx >= capacity)][0]
        raise ValueError(f"{name}: slot {int(bad)} out of range [0, {capacity})")
    return idx


class SumTree:
    """Binary sum tree: batch `set`/`get` of leaves, `total`, and prefix-sum `find`.

    Usage::

        tree = SumTree(5)
        tree.set([0, 1, 2], [1.0, 0.0, 3.0])
        tree.total                      # 4.0
        tree.find(np.array([0.5, 1.0, 3.99]))   # [0, 2, 2]: leaf 1 (zero) never returned
    """

    def __init__(self, capacity: int):
        if isinstance(capacity, bool) or not isinstance(capacity, (int, np.integer)) or capacity < 1:
            raise ValueError(f"SumTree: capacity must be an int >= 1, got {capacity!r}")
        self.capacity = int(capacity)
        self._leaf0 = 1 << max(0, (self.capacity - 1).bit_length())  # L: a power of two >= capacity
        self._depth = self._leaf0.bit_length() - 1                     # log2(L) levels below the root
        self.tree = np.zeros(2 * self._leaf0, dtype=np.float64)       # [2L]

    @property
    def total(self) -> float:
        """Sum of all leaves."""
        return float(self.tree[1])  # the root (equal to leaf 0 when L == 1)

    def get(self, indices: Any) -> np.ndarray:
        """Leaf values at `indices` ([B] int) -> [B] float64."""
        idx = _as_index_array(indices, self.capacity)
        return self.tree[self._leaf0 + idx]

    def set(self, indices: Any, values: Any) -> None:
        """Set leaves `indices` ([B] int) to `values` ([B] float, finite, >= 0).

        A slot repeated in `indices` takes its last value. Costs
        O(B log L) numpy work in log2(L) vectorised passes.
        """
        idx = _as_index_array(indices, self.capacity)
        vals = np.asarray(values, dtype=np.float64)
        if vals.shape != idx.shape:
            raise ValueError(f"SumTree.set: values shape {vals.shape} != indices shape {idx.shape}")
        if idx.size == 0:
            return
        if not np.all(np.isfinite(vals)):
            raise ValueError(f"SumTree.set: values must be finite, got {vals[~np.isfinite(vals)][:3]}")
        if np.any(vals < 0):
            raise ValueError(f"SumTree.set: values must be >= 0, got {vals[vals < 0][:3]}")
        tree = self.tree
        if idx.size == 1:  # add() path: a scalar walk beats numpy's per-call overhead
            node = self._leaf0 + int(idx[0])
            tree[node] = float(vals[0])
            for _ in range(self._depth):
                node >>= 1
                tree[node] = tree[2 * node] + tree[2 * node + 1]
            return
        # Keep the last occurrence of each slot: fancy assignment with repeats
        # is not guaranteed to keep any particular one.
        nodes, first = np.unique(idx[::-1], return_index=True)
        nodes = nodes + self._leaf0
        tree[nodes] = vals[::-1][first]
        for _ in range(self._depth):
            # Parents repeat once two updated nodes share one; every copy is
            # assigned the same left + right (computed before the assignment),
            # so repeats are harmless and cheaper than another unique().
            nodes >>= 1
            tree[nodes] = tree[2 * nodes] + tree[2 * nodes + 1]

    def find(self, prefix_sums: np.ndarray) -> np.ndarray:
        """Leaf whose interval holds each prefix sum: [B] float -> [B] int64.

        Leaf ``i`` owns ``[c_{i-1}, c_i)`` with ``c_i`` the cumulative sum of
        leaves ``0..i``; a prefix of exactly `total` (or a hair above it by
        round-off) maps to the last positive leaf, and zero leaves own empty
        intervals so they are never returned. Prefixes must lie in
        ``[0, total]`` up to a relative 1e-9, and `total` must be > 0.
        """
        p = np.array(prefix_sums, dtype=np.float64)  # copy: descended in place
        if p.ndim != 1:
            raise ValueError(f"SumTree.find: prefix_sums must be 1-d, got shape {p.shape}")
        total = self.total
        if not total > 0:
            raise ValueError(f"SumTree.find: total is {total}; nothing with positive priority to find")
        if not np.all(np.isfinite(p)):
            raise ValueError("SumTree.find: prefix_sums contain NaN or inf")
        slack = 1e-9 * total
        if p.size and (p.min() < -slack or p.max() > total + slack):
            raise ValueError(f"SumTree.find: prefix sums must lie in [0, total={total}], "
                             f"got range [{p.min()}, {p.max()}]")
        np.clip(p, 0.0, total, out=p)
        node = np.ones(p.shape, dtype=np.int64)
        tree = self.tree
        for _ in range(self._depth):
            left = 2 * node
            lsum = tree[left]
            # Going right needs a positive right subtree: at the right edge a
            # round-off surplus in p must not lead into an all-zero subtree.
            # If we go left instead then lsum == node > 0, so every step
            # stays inside a positive subtree and ends on a positive leaf.
            go_right = (p >= lsum) & (tree[left + 1] > 0)
            p = np.where(go_right, p - lsum, p)
            node = left + go_right
        return node - self._leaf0

    def min_positive(self, n: int | None = None) -> float:
        """Smallest leaf value > 0 among leaves ``0..n-1`` (all leaves if None); inf if none.

        O(n) numpy work; used for buffer-wide importance-weight normalisation.
        """
        n = self.capacity if n is None else n
        leaves = self.tree[self._leaf0:self._leaf0 + n]
        pos = leaves[leaves > 0]
        return float(pos.min()) if pos.size else float("inf")

    def state_dict(self) -> dict[str, Any]:
        """{'capacity': int, 'tree': [2L] float64 copy}."""
        return {"capacity": self.capacity, "tree": self.tree.copy()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore from `state_dict`; the capacity must match."""
        if int(state["capacity"]) != self.capacity:
            raise ValueError(f"SumTree.load_state_dict: capacity {state['capacity']} != {self.capacity}")
        tree = np.asarray(state["tree"], dtype=np.float64)
        if tree.shape != self.tree.shape:
            raise ValueError(f"SumTree.load_state_dict: tree shape {tree.shape} != {self.tree.shape}")
        leaves = tree[self._leaf0:]
        if not (np.all(np.isfinite(leaves)) and np.all(leaves >= 0)
                and np.all(leaves[self.capacity:] == 0)):
            raise ValueError("SumTree.load_state_dict: leaves must be finite and >= 0, and 0 past capacity")
        # The tree is a pure function of its leaves (module docstring), so a valid state's
        # internal nodes are reproduced bit for bit; anything else would bias `find`.
        rebuilt = np.zeros_like(tree)
        rebuilt[self._leaf0:] = leaves
        lo = self._leaf0
        while lo > 1:
            lo >>= 1
            rebuilt[lo:2 * lo] = rebuilt[2 * lo:4 * lo:2] + rebuilt[2 * lo + 1:4 * lo:2]
        if not np.array_equal(rebuilt[1:], tree[1:]):
            bad = int(np.flatnonzero(rebuilt[1:] != tree[1:])[0]) + 1
            raise ValueError(f"SumTree.load_state_dict: node {bad} is {tree[bad]!r}, not the sum "
                             f"{rebuilt[bad]!r} of its children (corrupted state)")
        self.tree = rebuilt
