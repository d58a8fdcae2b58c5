"""Aggregation of what the components report into TensorBoard tags and a progress line.

Both runtimes feed the same `RunMetrics` (rollout stats, learner extras,
replay counts, snapshot versions), so the tags of a serial run and of a Ray
run are identical. Tag scheme (``<p>`` is ``member0``.. or ``br``)::

    score/sp/<p>, score/xp/<member> (with the BR), score/xp/mean
    episode/length/<p>
    loss/td/<p>, loss/aux/<p>, aux/acc/<p>, learner/<extra>/<p>
    trajedi/jsd/<member>, trajedi/jsd_tangent/<member>, trajedi/jsd_mean,
    trajedi/is_mean|is_max|is_ess|is_ess_unclipped|is_clipped_frac|log_ratio_mean|log_ratio_max/<member>
    trajedi/alpha_eff|guard_slack|guard_lambda|guard_reference|guard_estimate/<member> (reward guard on)
    replay/sp_size/<p>, replay/xp_size/<p>
    snapshot/version/<p>, snapshot/worker_staleness/<p>, br/member_staleness/<member>
    perf/env_steps_per_s, perf/learner_updates_per_s, progress/env_steps, progress/updates/<p>
    eval/sp/<p>, eval/xp/<member>, eval/xp_mean, eval/bomb_rate/<p>, eval/perfect_rate/<p>

perf/* are rates since the previous TensorBoard tick of this session (after a resume, from the
restored counters); a tick that cannot measure one (an interval of ~0, or the forced tick at
the end with no progress since the last) leaves it out instead of logging 0.
"""

from __future__ import annotations

import collections
import time
from typing import Any, Mapping

import numpy as np

from pbt.base.core import RolloutStats, policy_name
from pbt.schedule import Coordinator

# learner extras with a dedicated tag; every other scalar goes to learner/<key>/<p>
_NAMED = {"td_loss": "loss/td", "aux_loss": "loss/aux", "aux_acc": "aux/acc",
          "jsd": "trajedi/jsd", "jsd_tangent": "trajedi/jsd_tangent", "is_mean": "trajedi/is_mean",
          "is_max": "trajedi/is_max", "is_ess": "trajedi/is_ess",
          "is_ess_unclipped": "trajedi/is_ess_unclipped", "is_clipped_frac": "trajedi/is_clipped_frac",
          "log_ratio_mean": "trajedi/log_ratio_mean", "log_ratio_max": "trajedi/log_ratio_max",
          "alpha_eff": "trajedi/alpha_eff", "guard_slack": "trajedi/guard_slack",
          "guard_lambda": "trajedi/guard_lambda", "guard_reference": "trajedi/guard_reference",
          "guard_estimate": "trajedi/guard_estimate"}


def _fmt_time(seconds: float) -> str:
    seconds = int(max(seconds, 0))
    return f"{seconds // 3600:d}:{seconds // 60 % 60:02d}:{seconds % 60:02d}"


MIN_RATE_INTERVAL_S = 1e-3
"""A rate over a shorter interval is not measured (skipped, never logged as 0 or infinity)."""


def _counts(coord: Coordinator) -> dict[str, int]:
    return {"env_steps": coord.env_steps, "learner_updates": sum(coord.updates.values())}


class RateMeter:
    """Per-second rates of counters from their deltas between consecutive ticks.

    `mark` sets the reference (a session's start: after a resume the restored counters, so a
    rate never divides the whole run's count by this session's time); `tick` returns the rates
    since the previous tick (or mark) and moves the reference there. An interval shorter than
    MIN_RATE_INTERVAL_S returns {} and keeps the reference, so the next tick spans both.
    """

    def __init__(self) -> None:
        self._t: float | None = None
        self._counts: dict[str, int] = {}

    def mark(self, now: float, counts: Mapping[str, int]) -> None:
        self._t, self._counts = now, dict(counts)

    def tick(self, now: float, counts: Mapping[str, int], skip_unchanged: bool = False) -> dict[str, float]:
        """`skip_unchanged`: leave out counters that did not move (an off-schedule tick)."""
        if self._t is None:
            self.mark(now, counts)
            return {}
        dt = now - self._t
        if dt < MIN_RATE_INTERVAL_S:
            return {}
        out = {k: (v - self._counts.get(k, 0)) / dt for k, v in counts.items()
               if not (skip_unchanged and v == self._counts.get(k, 0))}
        self.mark(now, counts)
        return out


class RunMetrics:
    """Rolling aggregates over the last `window` games per pairing and the last learner extras."""

    def __init__(self, n_members: int, policy_ids: list[int], br: int | None, window: int = 200):
        self.n = n_members
        self.policy_ids = policy_ids
        self.br = br
        # the last `window` games' scores and lengths (moves), per policy / member
        self.sp_scores: dict[int, collections.deque[int]] = {
            p: collections.deque(maxlen=window) for p in policy_ids}
        self.xp_scores: dict[int, collections.deque[int]] = {
            i: collections.deque(maxlen=window) for i in range(n_members)}
        self.lengths: dict[int, collections.deque[int]] = {
            p: collections.deque(maxlen=window) for p in policy_ids}
        self.extras: dict[int, dict[str, float]] = {p: {} for p in policy_ids}
        self.replay: dict[int, dict[str, int]] = {p: {} for p in policy_ids}
        self.worker_versions: dict[int, dict[int, int]] = {}  # worker -> policy -> version
        self.eval: dict[str, float] = {}
        # rates from deltas since the previous tick: one clock for TensorBoard, one for the
        # progress line (the two tick at their own intervals)
        self._tb_rates = RateMeter()
        self._line_rates = RateMeter()
        self.perf: dict[str, float] = {}
        """perf/* rates of the latest TensorBoard tick; {} when it could not measure one."""

    def name(self, policy_id: int) -> str:
        return policy_name(policy_id, self.n)

    def on_rollout(self, stats: RolloutStats) -> None:
        ids, xp = stats.policy_ids, stats.is_xp
        for policy_id in self.policy_ids:
            sp = ~xp & (ids[:, 0] == policy_id)
            self.sp_scores[policy_id].extend(stats.score[sp].tolist())
            self.lengths[policy_id].extend(stats.length[sp].tolist())
        if self.br is not None and xp.any():
            member = np.where(ids[:, 0] == self.br, ids[:, 1], ids[:, 0])
            for i in range(self.n):
                self.xp_scores[i].extend(stats.score[xp & (member == i)].tolist())
        self.worker_versions[stats.worker] = dict(stats.snapshot_versions)

    def on_update(self, policy_id: int, extras: Mapping[str, Any]) -> None:
        for k, v in extras.items():
            if isinstance(v, (int, float, np.floating, np.integer)) and not isinstance(v, bool):
                self.extras[policy_id][k] = float(v)

    def on_replay(self, policy_id: int, counts: Mapping[str, int]) -> None:
        self.replay[policy_id] = dict(counts)

    def start_session(self, coord: Coordinator, now: float | None = None) -> None:
        """Measure rates from here: `coord`'s counters now (restored ones after a resume)."""
        now = time.monotonic() if now is None else now
        counts = _counts(coord)
        self._tb_rates.mark(now, counts)
        self._line_rates.mark(now, counts)

    def rates(self, coord: Coordinator, now: float | None = None, force: bool = False) -> None:
        """The TensorBoard tick's rates into `perf`.

        `force`: an off-schedule tick (the end of the run): a counter that has not moved since
        the previous tick gets no rate rather than a 0 for the time spent evaluating."""
        now = time.monotonic() if now is None else now
        rates = self._tb_rates.tick(now, _counts(coord), skip_unchanged=force)
        self.perf = {f"perf/{k}_per_s": v for k, v in rates.items()}

    def mean_sp(self) -> float:
        vals = [np.mean(d) for d in self.sp_scores.values() if d]
        return float(np.mean(vals)) if vals else float("nan")

    def mean_xp(self) -> float:
        vals = [np.mean(d) for d in self.xp_scores.values() if d]
        return float(np.mean(vals)) if vals else float("nan")

    def scalars(self, coord: Coordinator) -> dict[str, float]:
        out: dict[str, float] = {}
        for policy_id in self.policy_ids:
            p = self.name(policy_id)
            if self.sp_scores[policy_id]:
                out[f"score/sp/{p}"] = float(np.mean(self.sp_scores[policy_id]))
                out[f"episode/length/{p}"] = float(np.mean(self.lengths[policy_id]))
            for k, v in self.extras[policy_id].items():
                out[f"{_NAMED[k]}/{p}" if k in _NAMED else f"learner/{k}/{p}"] = v
            for k in ("sp_size", "xp_size"):
                if k in self.replay[policy_id]:
                    out[f"replay/{k}/{p}"] = float(self.replay[policy_id][k])
            out[f"snapshot/version/{p}"] = float(max(coord.published.get(policy_id, -1), 0))
            held = [v[policy_id] for v in self.worker_versions.values() if policy_id in v]
            if held:  # the stalest worker's lag behind the latest published snapshot
                out[f"snapshot/worker_staleness/{p}"] = float(
                    max(coord.published.get(policy_id, 0), 0) - min(held))
            out[f"progress/updates/{p}"] = float(coord.updates.get(policy_id, 0))
        for i in range(self.n):
            if self.xp_scores[i]:
                out[f"score/xp/{self.name(i)}"] = float(np.mean(self.xp_scores[i]))
        if any(self.xp_scores.values()):
            out["score/xp/mean"] = self.mean_xp()
        jsd = [self.extras[i]["jsd"] for i in range(self.n) if "jsd" in self.extras[i]]
        if jsd:
            out["trajedi/jsd_mean"] = float(np.mean(jsd))
        if self.br is not None:
            for i, s in coord.member_staleness().items():
                if s >= 0:
                    out[f"br/member_staleness/{self.name(i)}"] = float(s)
        out.update(self.perf)
        out["progress/env_steps"] = float(coord.env_steps)
        out.update(self.eval)
        return out

    def progress_line(self, coord: Coordinator, total_steps: int, elapsed: float,
                      steps_this_session: int, wall_left: float | None = None,
                      now: float | None = None, force: bool = False) -> str:
        """`elapsed`: seconds of this session; `wall_left`: seconds left of a wall-clock budget.

        The steps/s shown are those since the previous progress line (the session's average
        when that interval measures nothing, e.g. at the end of the run)."""
        now = time.monotonic() if now is None else now
        frac = min(coord.env_steps / max(total_steps, 1), 1.0)
        rate = steps_this_session / elapsed if elapsed > 0 else 0.0
        recent = self._line_rates.tick(now, _counts(coord), skip_unchanged=force)
        shown = recent.get("env_steps", rate)
        eta = (total_steps - coord.env_steps) / rate if rate > 0 else float("inf")
        if wall_left is not None:
            eta = min(eta, max(wall_left, 0.0))
        ups = " ".join(f"{self.name(p)} {coord.updates.get(p, 0)}" for p in self.policy_ids)
        blocked = {self.name(p): r for p, r in coord.blocked.items()}
        line = (f"[{_fmt_time(elapsed)}] steps {coord.env_steps:,}/{total_steps:,} ({100 * frac:.1f}%) "
                f"| updates {ups} | SP {self.mean_sp():.2f}")
        if self.br is not None:
            line += f" XP {self.mean_xp():.2f}"
        line += f" | {shown:,.0f} steps/s | ETA {_fmt_time(eta) if np.isfinite(eta) else '?'}"
        if blocked:
            line += " | waiting: " + ", ".join(f"{k}={v}" for k, v in sorted(blocked.items()))
        return line
