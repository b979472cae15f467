"""The analysis on Ray (``shapdrive analyze --executor ray``): the same stages, with the
parallel parts spread over a cluster, and the same bytes as the local executor.

- **ingest**: one Ray task per input file (:func:`analyzer.ingest.read_file`);
- **SHAP**: batches of states on a pool of Ray actors, one a CPU, each holding the model
  and the background; results come back in batch order, and the kernels are
  batch-invariant, so the values are those of a local run;
- **closed loop, outcomes, outcome importance, VIPER**: their jobs as Ray tasks, through
  :meth:`analyzer.pipeline.stage.Run.map`;
- **forest**: fitted on the driver (shipping the rows costs more than the fit).

Ray itself (connecting, tasks, actor pools, retries) is :mod:`infra.ray_cluster`; this
module holds what is the analysis' own: the SHAP actor and what the manifest says of the
cluster. Paths (inputs, the analysis being written) must be on storage every node sees.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterator, Sequence
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import scipy.linalg  # noqa: F401  (loads the BLAS in an actor, so that the limit reaches it)
from threadpoolctl import threadpool_limits

from analyzer.explainer import Explained, Explainer, ExplainerSettings
from infra.executors import plain
from infra.jsontypes import JsonObject
from infra.ray_cluster import RayCluster, alive_nodes, cluster_cpus, connect

if TYPE_CHECKING:
    import torch

    from analyzer.ingest import FilePart
    from recorder.qnet import Linear


class _ShapWorker:
    """A Ray actor: one :class:`analyzer.explainer.Explainer` on one CPU."""

    def __init__(
        self,
        layers: Sequence[Linear | torch.nn.Linear],
        background: np.ndarray,
        weights: np.ndarray | None,
        settings: ExplainerSettings,
    ) -> None:
        threadpool_limits(1, user_api="blas")  # one CPU an actor
        self.explainer = Explainer(layers, background, weights, **settings)

    def explain(self, x: np.ndarray) -> Explained:
        return self.explainer.explain(x, interactions=True, workers=1)

    def pid(self) -> int:
        return os.getpid()


class RayRunner(RayCluster):
    """Ray, started or joined at once, and the analysis' parallel parts there."""

    def __init__(self, address: str | None = None, actors: int | None = None) -> None:
        super().__init__(address)
        self.resources = connect(address)
        self.cpus = cluster_cpus()
        self.actors = actors or self.cpus
        self.nodes = alive_nodes()

    def describe(self) -> JsonObject:
        """The manifest's ``executor``."""
        return {
            "kind": "ray",
            "address": self.address or "local",
            "nodes": self.nodes,
            "cpus": self.cpus,
            "shap_actors": self.actors,
        }

    def file_map(
        self, read: Callable[[Path], FilePart], paths: Sequence[Path]
    ) -> Iterator[FilePart]:
        """One task a file, results in path order (each task reads on one thread)."""
        base = read.func if isinstance(read, partial) else read
        kw = dict(read.keywords) if isinstance(read, partial) else {}
        kw["slices"] = 1
        return iter(self.map(plain(partial(base, **kw)), list(paths)))

    def explain(
        self,
        layers: Sequence[Linear | torch.nn.Linear],
        background: np.ndarray,
        weights: np.ndarray | None,
        settings: ExplainerSettings,
        batches: Sequence[np.ndarray],
        on_batch: Callable[[int], None] | None = None,
    ) -> Iterator[Explained]:
        """The batches' :class:`~analyzer.explainer.Explained`, in order, from a pool of
        :class:`_ShapWorker` actors (numpy layers: :class:`recorder.qnet.Linear`)."""
        actors = min(self.actors, max(1, len(batches)))
        args = (list(layers), background, weights, settings)
        stream = self.actor_map(_ShapWorker, args, batches, "explain", actors)
        with contextlib.closing(stream):
            for x, e in zip(batches, stream, strict=True):
                if on_batch:
                    on_batch(len(x))
                yield e


__all__ = ["RayRunner"]
