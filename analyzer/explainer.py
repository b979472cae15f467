"""One explainer for an analysis: exact or sampled per-feature Shapley values, and the
groups' exact values where the features form groups. The analyzer's SHAP stage and the
service both use it, with the settings the manifest records, so a what-if state gets the
same numbers as a recorded step of the same state.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from concurrent.futures import Executor, ThreadPoolExecutor
from dataclasses import dataclass
from typing import TYPE_CHECKING, TypedDict

import numpy as np

from analyzer import manifest_schema as ms
from analyzer.row_sampling import RowPermutationSampler
from analyzer.sampling import PermutationSampler
from analyzer.shapley import MLPShapley
from infra.jsontypes import JsonMapping
from infra.threads import one_blas_thread

if TYPE_CHECKING:
    import torch

    from recorder.qnet import Linear


@dataclass(frozen=True)
class Explained:
    """``values`` and ``se`` ``(n, A, M)`` (se None when exact); ``group_values``
    ``(n, A, G)`` or None; ``interactions`` between the features (exact) and
    ``group_interactions`` between the groups, when asked for; sampled: ``rounds`` and
    ``reached (n,)`` (whether a state's largest SE is at most ``target_se``, or it stopped
    at the round limit), else None."""

    output: np.ndarray
    values: np.ndarray
    base: np.ndarray
    se: np.ndarray | None
    group_values: np.ndarray | None
    interactions: np.ndarray | None
    group_interactions: np.ndarray | None
    evaluations: int
    rounds: np.ndarray | None
    dummies: np.ndarray | None
    reached: np.ndarray | None = None
    target_se: float | None = None
    sampled_evaluations: int = 0
    """Network evaluations of the sampled per-feature values alone (groups excluded)."""
    sampled_seconds: float = 0.0
    """Their wall time [s]."""


ESTIMATORS: dict[str, type[PermutationSampler]] = {
    "row-permutation": RowPermutationSampler,
    "permutation": PermutationSampler,
}
"""``--shap-estimator``'s choices: the default (:mod:`analyzer.row_sampling`) and the
baseline every benchmark compares against (:mod:`analyzer.sampling`)."""

DEFAULT_ESTIMATOR = "row-permutation"


def estimator_class(name: str) -> type[PermutationSampler]:
    """The sampler ``--shap-estimator name`` means; an unknown name lists the known ones."""
    try:
        return ESTIMATORS[name]
    except KeyError:
        raise ValueError(
            f"unknown SHAP estimator {name!r}; the estimators are: {', '.join(ESTIMATORS)}"
        ) from None


def estimator_named(recorded: str | None) -> str | None:
    """The ``--shap-estimator`` whose manifest name (``shap.sampling.estimator``) is
    ``recorded``, None for one this shapdrive does not serve."""
    return next((k for k, c in ESTIMATORS.items() if c.estimator == recorded), None)


class ExplainerSettings(TypedDict):
    """:class:`Explainer`'s keywords as the SHAP stage sets them."""

    method: str
    groups: list[list[int]]
    """Each group's feature indexes."""
    tolerance: float
    max_rounds: int
    seed: int
    activation: str
    estimator: str
    """A key of :data:`ESTIMATORS`."""


class Explainer:
    """``method`` is ``exact`` (enumeration), ``sampled`` or ``groups`` (sampled values
    plus the groups' exact values; the groups are explained in every method that has
    them). ``groups`` are lists of feature indexes partitioning the features."""

    def __init__(
        self,
        layers: Sequence[Linear | torch.nn.Linear],
        background: np.ndarray,
        weights: np.ndarray | None,
        *,
        method: str,
        groups: Sequence[Sequence[int]] = (),
        tolerance: float = 0.0,
        max_rounds: int = 64,
        min_rounds: int | None = None,
        seed: int = 0,
        activation: str = "relu",
        estimator: str = DEFAULT_ESTIMATOR,
    ) -> None:
        sampler_class = estimator_class(estimator)
        if method not in ("exact", "sampled", "groups"):
            raise ValueError(f"unknown SHAP method {method!r}")
        self.method = method
        self.groups = [list(g) for g in groups] if len(groups) >= 2 else []
        # the groups of a sampled analysis are enumerated with the sampler's dense GEMMs
        # (wide networks), those of an exact one with the exact kernel (small networks)
        self.exact = (
            MLPShapley(layers, background, weights, activation=activation)
            if method == "exact"
            else None
        )
        self.sampler = (
            None
            if method == "exact"
            else sampler_class(
                layers,
                background,
                weights,
                tolerance=tolerance,
                max_rounds=max_rounds,
                min_rounds=min_rounds,
                seed=seed,
                activation=activation,
            )
        )

    @classmethod
    def from_manifest(
        cls,
        layers: Sequence[Linear | torch.nn.Linear],
        background: np.ndarray,
        weights: np.ndarray | None,
        manifest: ms.Manifest | JsonMapping,
        activation: str = "relu",
    ) -> Explainer:
        """The analysis' own explainer, from its manifest (the typed model, or its JSON,
        validated here). A sampled analysis made by another standard-error estimator is
        refused: its recorded steps and the what-ifs computed now would disagree."""
        m = manifest if isinstance(manifest, ms.Manifest) else ms.load_manifest(manifest)
        shap, features = m.shap, list(m.features)
        groups = [[features.index(f) for f in fs] for fs in shap.groups.values()]
        sampling = shap.sampling
        found = sampling.estimator if sampling is not None else None
        estimator = estimator_named(found)
        if shap.method != "exact" and estimator is None:
            known = ", ".join(repr(c.estimator) for c in ESTIMATORS.values())
            raise ValueError(
                "this sampled analysis was made by an earlier shapdrive, whose standard "
                f"errors were too small (estimator {found or 'pooled rows'!r}; served: {known})"
            )
        return cls(
            layers,
            background,
            weights,
            method=shap.method,
            groups=groups,
            tolerance=float(sampling.tolerance_abs) if sampling else 0.0,
            max_rounds=sampling.max_rounds if sampling else 64,
            min_rounds=sampling.min_rounds if sampling else None,
            seed=sampling.seed if sampling else m.seed,
            activation=activation,
            estimator=estimator or DEFAULT_ESTIMATOR,
        )

    def _pool(self) -> Executor:
        """Two threads for one state's answer: the sampler's pairs of rounds, then the
        groups' coalitions in two halves (all of it in BLAS, without the GIL), so that a
        lone request takes both cores."""
        if getattr(self, "_executor", None) is None:
            self._executor = ThreadPoolExecutor(2, thread_name_prefix="shapdrive-explain")
        return self._executor

    @property
    def base(self) -> np.ndarray:
        if self.sampler is not None:
            return np.asarray(self.sampler.base)
        assert self.exact is not None
        return np.asarray(self.exact.base)

    def warm_up(self) -> None:
        """Compile the kernels and plan the coalitions before a first request needs them."""
        if self.exact is not None:
            self.exact.warm_up()
            if self.groups:
                self.exact.explain_groups(self.exact.background[:1] + 1.0, self.groups)

    def explain(
        self,
        x: np.ndarray,
        *,
        interactions: bool = False,
        progress: Callable[[int], object] | None = None,
        workers: int = 1,
        target_se: float | None = None,
    ) -> Explained:
        """The values of states ``x (n, M)``; ``target_se`` (sampled methods, in output
        units) replaces the analysis' tolerance as the SE at which a state stops."""
        se = rounds = inter = dummies = reached = None
        tol: float | None = None
        sampled: tuple[int, float] = (0, 0.0)
        groups: tuple[np.ndarray | None, np.ndarray | None, int] = (None, None, 0)
        if self.method == "exact":
            assert self.exact is not None
            e = self.exact.explain(x, interactions=interactions, progress=progress, workers=workers)
            output, values, base, inter, evals = (
                e.output,
                e.values,
                e.base,
                e.interactions,
                e.evaluations,
            )
            dummies = self.exact.dummies(x)
            if self.groups:
                g = self.exact.explain_groups(
                    x, self.groups, interactions=interactions, progress=progress, workers=workers
                )
                groups = (g.values, g.interactions, g.evaluations)
        else:
            assert self.sampler is not None
            with one_blas_thread():  # every thread below, the whole time
                pool = self._pool() if workers <= 1 and len(x) == 1 else None
                started = time.perf_counter()
                s = self.sampler.explain(
                    x, progress=progress, workers=workers, round_pool=pool, tolerance=target_se
                )
                seconds = time.perf_counter() - started
                if self.groups:
                    groups = self._dense_groups(x, interactions, progress, workers, pool)
            output, values, base, se, evals, rounds = (
                s.output,
                s.values,
                s.base,
                s.se,
                s.evaluations,
                s.rounds,
            )
            reached, tol, sampled = s.reached, s.tolerance, (s.evaluations, seconds)
        group_values, group_inter, group_evals = groups
        return Explained(
            output,
            values,
            base,
            se,
            group_values,
            inter,
            group_inter,
            int(evals + group_evals),
            rounds,
            dummies,
            reached,
            tol,
            *sampled,
        )

    def _dense_groups(
        self,
        x: np.ndarray,
        interactions: bool,
        progress: Callable[[int], object] | None = None,
        workers: int = 1,
        pool: Executor | None = None,
    ) -> tuple[np.ndarray, np.ndarray | None, int]:
        assert self.sampler is not None
        values, inter = self.sampler.explain_groups(
            x,
            self.groups,
            interactions=interactions,
            progress=progress,
            workers=workers,
            pool=pool,
        )
        evals = len(x) * (2 ** len(self.groups) - 2) * len(self.sampler.background)
        return values, inter, evals
