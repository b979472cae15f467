"""One explainer for an analysis: exact or sampled per-feature Shapley values, and the
groups' exact values where the features form groups. The analyzer's SHAP stage and the
service both use it, with the settings the manifest records, so a what-if state gets the
same numbers as a recorded step of the same state.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from analyzer.sampling import PermutationSampler
from analyzer.shapley import MLPShapley


@dataclass(frozen=True)
class Explained:
    """``values`` and ``se`` ``(n, A, M)`` (se None when exact); ``group_values``
    ``(n, A, G)`` or None; ``interactions`` between the features (exact) and
    ``group_interactions`` between the groups, when asked for."""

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


class Explainer:
    """``method`` is ``exact`` (enumeration), ``sampled`` or ``groups`` (sampled values
    plus the groups' exact values; the groups are explained in every method that has
    them). ``groups`` are lists of feature indexes partitioning the features."""

    def __init__(
        self,
        layers: Sequence[Any],
        background: np.ndarray,
        weights: np.ndarray | None,
        *,
        method: str,
        groups: Sequence[Sequence[int]] = (),
        tolerance: float = 0.0,
        max_rounds: int = 64,
        seed: int = 0,
    ) -> None:
        if method not in ("exact", "sampled", "groups"):
            raise ValueError(f"unknown SHAP method {method!r}")
        self.method = method
        self.groups = [list(g) for g in groups] if len(groups) >= 2 else []
        needs_enumeration = method == "exact" or bool(self.groups)
        self.exact = MLPShapley(layers, background, weights) if needs_enumeration else None
        self.sampler = (
            None
            if method == "exact"
            else PermutationSampler(
                layers, background, weights, tolerance=tolerance, max_rounds=max_rounds, seed=seed
            )
        )

    @classmethod
    def from_manifest(
        cls,
        layers: Sequence[Any],
        background: np.ndarray,
        weights: np.ndarray | None,
        manifest: Mapping[str, Any],
    ) -> Explainer:
        """The analysis' own explainer, from its ``manifest.json`` (a dict)."""
        shap = manifest["shap"]
        features = list(manifest["features"])
        groups = [[features.index(f) for f in fs] for fs in (shap.get("groups") or {}).values()]
        sampling = shap.get("sampling") or {}
        return cls(
            layers,
            background,
            weights,
            method=shap["method"],
            groups=groups,
            tolerance=float(sampling.get("tolerance_abs", 0.0)),
            max_rounds=int(sampling.get("max_rounds", 64)),
            seed=int(sampling.get("seed", manifest.get("seed", 0))),
        )

    @property
    def base(self) -> np.ndarray:
        return self.sampler.base if self.sampler is not None else self.exact.base  # type: ignore[union-attr]

    def warm_up(self) -> None:
        """Compile the kernels and plan the coalitions before a first request needs them."""
        x = self.exact.background[:1] if self.exact is not None else None
        if self.method == "exact" and self.exact is not None:
            self.exact.warm_up()
        elif self.groups and x is not None:
            self.exact.explain_groups(x + 1.0, self.groups)  # type: ignore[union-attr]

    def explain(
        self,
        x: np.ndarray,
        *,
        interactions: bool = False,
        progress: Any = None,
        workers: int = 1,
    ) -> Explained:
        se = rounds = inter = dummies = group_values = group_inter = None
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
        else:
            assert self.sampler is not None
            s = self.sampler.explain(x, progress=progress, workers=workers)
            output, values, base, se, evals, rounds = (
                s.output,
                s.values,
                s.base,
                s.se,
                s.evaluations,
                s.rounds,
            )
        if self.groups:
            assert self.exact is not None
            g = self.exact.explain_groups(
                x, self.groups, interactions=interactions, progress=progress, workers=workers
            )
            group_values, group_inter, evals = g.values, g.interactions, evals + g.evaluations
        return Explained(
            output, values, base, se, group_values, inter, group_inter, int(evals), rounds, dummies
        )
