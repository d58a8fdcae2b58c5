"""Versioned weights of every policy, owned by one long-lived process.

Learners `put` a `Snapshot` every few updates; rollout workers and the
other members' learners ask for whatever is newer than what they hold. In the
Ray runtime this object lives inside a dedicated actor: an object put into
the object store by an actor dies with that actor, so weights must not be
owned by the learners that produce them.
"""

from __future__ import annotations

from typing import Any, Iterable

from pbt.base.core import Snapshot


class SnapshotStore:
    """Latest snapshot per policy id, plus a small history for staleness stats."""

    def __init__(self) -> None:
        self._latest: dict[int, Snapshot] = {}

    def put(self, snapshot: Snapshot) -> int:
        """Store `snapshot` unless an equal-or-newer version is held; return the version held."""
        held = self._latest.get(snapshot.policy_id)
        if held is None or snapshot.version > held.version:
            self._latest[snapshot.policy_id] = snapshot
        return self._latest[snapshot.policy_id].version

    def versions(self) -> dict[int, int]:
        return {pid: s.version for pid, s in self._latest.items()}

    def get(self, policy_ids: Iterable[int] | None = None) -> dict[int, Snapshot]:
        ids = self._latest.keys() if policy_ids is None else policy_ids
        return {pid: self._latest[pid] for pid in ids if pid in self._latest}

    def newer_than(self, held: dict[int, int], policy_ids: Iterable[int] | None = None
                   ) -> dict[int, Snapshot]:
        """Snapshots whose version exceeds `held[pid]` (missing ids count as -1)."""
        ids = self._latest.keys() if policy_ids is None else policy_ids
        return {pid: self._latest[pid] for pid in ids
                if pid in self._latest and self._latest[pid].version > held.get(pid, -1)}

    def state_dict(self) -> dict[str, Any]:
        return {str(pid): {"version": s.version, "weights": s.weights, "meta": s.meta}
                for pid, s in self._latest.items()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self._latest = {int(pid): Snapshot(int(pid), int(v["version"]), v["weights"], v.get("meta", {}))
                        for pid, v in state.items()}
