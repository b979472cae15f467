"""The analysis on Ray (``shapdrive analyze --executor ray``): the same stages, with the
parallel parts spread over a cluster, and the same bytes as the local executor.

- **ingest**: one Ray task per input file (:func:`analyzer.ingest.read_file`);
- **SHAP**: batches of states on a pool of Ray actors, one a CPU, each holding the model
  and the background; results come back in batch order, and the kernels are
  batch-invariant, so the values are those of a local run;
- **closed loop**: the episodes as Ray tasks (:func:`recorder.evaluate.run_episodes`);
- **forest**: fitted on the driver (100 trees on at most
  ``ForestConfig.max_samples`` rows each take seconds; shipping the rows costs more).

Actors and tasks whose worker process dies are restarted and retried by Ray
(:data:`infra.ray_cluster.TASK_RETRIES`); a retried batch gives the same bits.
Paths (inputs, the analysis being written) must be on storage every node sees.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from infra.ray_cluster import TASK_RETRIES, cluster_cpus, connect, task_map


class _ShapWorker:
    """A Ray actor: one :class:`analyzer.explainer.Explainer` on one CPU."""

    def __init__(
        self, layers: Any, background: np.ndarray, weights: Any, settings: dict[str, Any]
    ) -> None:
        import scipy.linalg  # noqa: F401  (loads the BLAS, so that the limit reaches it)
        from threadpoolctl import threadpool_limits

        from analyzer.explainer import Explainer

        threadpool_limits(1, user_api="blas")  # one CPU an actor
        self.explainer = Explainer(layers, background, weights, **settings)

    def explain(self, x: np.ndarray) -> Any:
        return self.explainer.explain(x, interactions=True, workers=1)

    def pid(self) -> int:
        import os

        return os.getpid()


class RayRunner:
    """Starts or joins Ray once, and runs the analysis' parallel parts there."""

    def __init__(self, address: str | None = None, actors: int | None = None) -> None:
        resources = connect(address)
        self.address = address
        self.cpus = cluster_cpus()
        self.actors = actors or self.cpus
        import ray

        self.nodes = sum(1 for n in ray.nodes() if n.get("Alive"))
        self.resources = resources

    def describe(self) -> dict[str, Any]:
        return {
            "kind": "ray",
            "address": self.address or "local",
            "nodes": self.nodes,
            "cpus": self.cpus,
            "shap_actors": self.actors,
        }

    # -- ingest --------------------------------------------------------------------------

    def file_map(self, read: Callable[[Path], Any], paths: Sequence[Path]) -> Iterator[Any]:
        """One task a file, results in path order (each task reads on one thread)."""
        from functools import partial

        base = read.func if isinstance(read, partial) else read
        kw = dict(read.keywords) if isinstance(read, partial) else {}
        kw["slices"] = 1
        return iter(task_map(partial(base, **kw), list(paths)))

    # -- SHAP ----------------------------------------------------------------------------

    def explain(
        self,
        layers: Sequence[Any],
        background: np.ndarray,
        weights: np.ndarray | None,
        settings: dict[str, Any],
        batches: Sequence[np.ndarray],
        on_batch: Callable[[int], None] | None = None,
    ) -> Iterator[Any]:
        """The batches' :class:`~analyzer.explainer.Explained`, in order, from a pool of
        actors; at most one batch per actor is in flight, so results do not pile up."""
        import ray
        from ray.util import ActorPool

        Worker = ray.remote(num_cpus=1, max_restarts=TASK_RETRIES, max_task_retries=TASK_RETRIES)(
            _ShapWorker
        )
        layers_ref = ray.put(list(layers))  # numpy layers (recorder.qnet.Linear)
        bg_ref = ray.put(background)
        actors = [
            Worker.remote(layers_ref, bg_ref, weights, settings)
            for _ in range(min(self.actors, max(1, len(batches))))
        ]
        try:
            pool = ActorPool(actors)
            for x, e in zip(
                batches, pool.map(lambda a, v: a.explain.remote(v), batches), strict=True
            ):
                if on_batch:
                    on_batch(len(x))
                yield e
        finally:
            for a in actors:
                ray.kill(a)

    # -- closed loop ---------------------------------------------------------------------

    def chunk_map(
        self, fn: Callable[[Any], Any], jobs: Sequence[Any], on_result: Callable[[Any], None]
    ) -> list[Any]:
        """Episode chunks as Ray tasks, in order."""
        return task_map(fn, list(jobs), on_result=on_result)


__all__ = ["RayRunner"]
