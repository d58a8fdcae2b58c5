"""What a run reserves on a Ray cluster, and whether a cluster can ever hold it. No Ray here.

Only the learners, the rollout workers and the evaluation task reserve resources; the replay,
snapshot-store and logger actors reserve none (`pbt.ray_runtime`). The evaluation (one task
at a time) reserves no CPU and, when the workers act on a GPU (`rollout.device` not 'cpu'),
one worker's GPU share, so it plays on the workers' device. So a run needs

    CPUs = learners x ray.learner_num_cpus + workers x ray.worker_num_cpus
    GPUs = learners x ray.learner_num_gpus + (workers + eval) x ray.worker_num_gpus

with learners = population.n_members (+ 1 with population.train_br) and workers =
rollout.num_workers, and every single actor's share must fit on one node.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

from pbt.pool_config import PoolConfig

_EPS = 1e-9  # Ray counts resources in units of 1e-4; sums of fractions are compared with slack


class PlacementError(RuntimeError):
    """The cluster cannot hold the run, or did not place its actors in time. The message is
    one line and names what the run asks and what the cluster has."""


def _n(x: float) -> str:
    return f"{x:g}"


@dataclass(frozen=True)
class Demand:
    """The resources a run reserves (see the module docstring)."""

    learners: int
    workers: int
    learner_cpus: float
    learner_gpus: float
    worker_cpus: float
    worker_gpus: float = 0.0
    eval_gpus: float = 0.0
    """The evaluation task's GPU share: a worker's when the workers act on a GPU, else 0."""

    @classmethod
    def of(cls, cfg: PoolConfig) -> Demand:
        r = cfg.ray
        eval_gpus = r.worker_num_gpus if cfg.rollout.device != "cpu" else 0.0
        return cls(len(cfg.population.policy_ids), cfg.rollout.num_workers,
                   r.learner_num_cpus, r.learner_num_gpus, r.worker_num_cpus, r.worker_num_gpus,
                   eval_gpus)

    def learner_resources(self) -> dict[str, float]:
        """What one learner actor reserves (its `ray.remote` options)."""
        return {"num_cpus": self.learner_cpus, "num_gpus": self.learner_gpus}

    def worker_resources(self) -> dict[str, float]:
        """What one rollout worker actor reserves (its `ray.remote` options)."""
        return {"num_cpus": self.worker_cpus, "num_gpus": self.worker_gpus}

    @property
    def cpus(self) -> float:
        return self.learners * self.learner_cpus + self.workers * self.worker_cpus

    @property
    def gpus(self) -> float:
        return self.learners * self.learner_gpus + self.workers * self.worker_gpus + self.eval_gpus

    def describe(self) -> str:
        """e.g. '3.5 CPUs (3 learners x 0.5 + 2 workers x 1) and 0 GPUs'."""
        cpus = (f"{_n(self.cpus)} CPUs ({self.learners} learners x {_n(self.learner_cpus)} + "
                f"{self.workers} workers x {_n(self.worker_cpus)})")
        worker_gpus = f" + {self.workers} workers x {_n(self.worker_gpus)}" if self.worker_gpus > 0 else ""
        worker_gpus += f" + evaluation {_n(self.eval_gpus)}" if self.eval_gpus > 0 else ""
        gpus = (f"{_n(self.gpus)} GPUs ({self.learners} learners x {_n(self.learner_gpus)}{worker_gpus})"
                if self.gpus > 0 else "0 GPUs")
        return f"{cpus} and {gpus}"

    def shortfall(self, total: Mapping[str, float], nodes: Sequence[Mapping[str, float]]) -> str | None:
        """Why a cluster with these total resources and these nodes' resources can never hold
        the run (it has fewer CPUs or GPUs in all, or no node is big enough for one actor);
        None when it may (whether the actors also pack onto the nodes is Ray's to find out)."""
        have_cpu, have_gpu = float(total.get("CPU", 0.0)), float(total.get("GPU", 0.0))
        if self.cpus > have_cpu + _EPS or self.gpus > have_gpu + _EPS:
            return (f"the run needs {self.describe()}, but the cluster has {_n(have_cpu)} CPUs and "
                    f"{_n(have_gpu)} GPUs in all")
        biggest = (f"the largest node has {_n(max((float(n.get('CPU', 0.0)) for n in nodes), default=0.0))} "
                   f"CPUs and {_n(max((float(n.get('GPU', 0.0)) for n in nodes), default=0.0))} GPUs")

        def fits(cpus: float, gpus: float) -> bool:
            return any(float(n.get("CPU", 0.0)) + _EPS >= cpus and float(n.get("GPU", 0.0)) + _EPS >= gpus
                       for n in nodes)

        if self.learners and not fits(self.learner_cpus, self.learner_gpus):
            return (f"one learner needs {_n(self.learner_cpus)} CPUs and {_n(self.learner_gpus)} GPUs "
                    f"on one node (ray.learner_num_cpus, ray.learner_num_gpus), but {biggest}")
        if self.workers and not fits(self.worker_cpus, self.worker_gpus):
            if self.worker_gpus > 0:
                return (f"one rollout worker needs {_n(self.worker_cpus)} CPUs and {_n(self.worker_gpus)} "
                        f"GPUs on one node (ray.worker_num_cpus, ray.worker_num_gpus), but {biggest}")
            return (f"one rollout worker needs {_n(self.worker_cpus)} CPUs on one node "
                    f"(ray.worker_num_cpus), but {biggest}")
        return None


FIX = ("lower ray.learner_num_cpus / ray.worker_num_cpus / ray.learner_num_gpus / "
       "ray.worker_num_gpus (fractions are fine), add nodes, or set ray.wait_for_autoscaler=true where an autoscaler adds them")
"""The advice every placement error ends with."""
