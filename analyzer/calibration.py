"""How well a sampled analysis' standard errors cover the truth, checked by the analysis
itself: on a seeded subset of its steps, the sampled values against exact enumeration.

A standard error is a promise: ``phi +- 2 SE`` should hold the exact value about 95% of
the time, ``+- 3 SE`` about 99.7% (:mod:`analyzer.sampling`). Where exact enumeration is
affordable the promise can be measured instead of assumed:

- with at most :data:`analyzer.shapley.MAX_FEATURES` features, the sampled per-feature
  values of the subset against their exact values;
- beyond, where the features form groups, the sampler run on the groups' game (the same
  network, background, seed and stopping rule, with the groups as players) against the
  groups' exact values. This checks the estimator on a game of the same network; the
  per-feature values themselves stay unchecked;
- otherwise nothing is checked, and the section says so.

The exact side is enumerated in float64 (:class:`analyzer.shapley.MLPShapley`) at the
float32 inputs the network sees, so its own rounding (1e-16) is far below any SE.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from analyzer.sampling import PermutationSampler
from analyzer.shapley import MAX_FEATURES, MLPShapley
from infra.jsontypes import JsonMapping, JsonObject, as_float, as_object

if TYPE_CHECKING:
    import torch

    from recorder.qnet import Linear

STEPS = 200
"""At most this many steps are checked (a seeded subset beyond)."""

MIN_STEPS = 8
"""At least this many, whatever the budget (fewer only if the analysis has fewer)."""

BUDGET = 4_000_000
"""Network evaluations the exact side may take: ``steps x 2^players x background rows``."""

WARN_BELOW = 0.90
"""The share within 2 SE under which the analysis warns (95% if calibrated)."""

EXPECTED = {"1": 0.6827, "2": 0.9545, "3": 0.9973}
"""The shares a calibrated normal error would put within 1, 2 and 3 SE."""


def calibrate(
    sampler: PermutationSampler,
    layers: Sequence[Linear | torch.nn.Linear],
    x: np.ndarray,
    groups: Sequence[Sequence[int]],
    seed: int,
    *,
    workers: int = 1,
) -> JsonObject:
    """The ``calibration`` part of the manifest's ``shap.sampling`` section, for the
    analysis' states ``x (n, M)`` and its groups (feature indexes; may be empty)."""
    n, m = x.shape
    if m <= MAX_FEATURES:
        kind, players = "features", [[j] for j in range(m)]
    elif len(groups) >= 2 and len(groups) <= MAX_FEATURES:
        kind, players = "groups", [list(g) for g in groups]
    else:
        return {
            "checked": False,
            "why": f"{m} features are too many to enumerate and the analysis has no groups",
        }
    per_state = 2 ** len(players) * len(sampler.background)
    k = min(n, STEPS, max(MIN_STEPS, BUDGET // per_state))
    rng = np.random.default_rng([seed, 29])
    steps = np.sort(rng.choice(n, k, replace=False)) if k < n else np.arange(n)
    sub = x[steps]
    # the network sees float32 inputs: the exact side enumerates at the same points
    bg32 = sampler.background.astype(np.float32).astype(np.float64)
    exact = MLPShapley(
        list(layers), bg32, sampler.weights, dtype=np.float64, activation=sampler.activation
    )
    sub32 = sub.astype(np.float32).astype(np.float64)
    if kind == "features":
        truth = exact.explain(sub32, workers=workers).values
        sampled = sampler.explain(sub, workers=workers)
    else:
        truth = exact.explain_groups(sub32, players, workers=workers).values
        sampled = sampler.explain(sub, players=players, workers=workers)
    shares, cells = coverage(sampled.values, sampled.se, truth)
    return {
        "checked": True,
        "players": kind,
        "steps": int(k),
        "seed": "the analysis seed",
        "cells": cells,
        "within_se": {**shares},
        "expected_if_calibrated": {**EXPECTED},
        "max_abs_error": float(np.max(np.abs(sampled.values - truth))) if cells else 0.0,
        "reference": "exact enumeration in float64",
        "description": (
            "the share of sampled values (of the features, or of the groups' game run by "
            "the same sampler) within 1, 2 and 3 standard errors of the exact ones, over "
            "a seeded subset of the steps; values with a standard error of 0 (dummies) "
            "are left out"
        ),
    }


def coverage(values: np.ndarray, se: np.ndarray, truth: np.ndarray) -> tuple[dict[str, float], int]:
    """The shares of ``|values - truth| <= k se`` for k = 1, 2, 3 over the cells with
    ``se > 0``, and their count."""
    ok = se > 0
    z = np.abs(values - truth)[ok] / se[ok]
    if not z.size:
        return {k: 1.0 for k in EXPECTED}, 0
    return {k: float(np.mean(z <= int(k))) for k in EXPECTED}, int(z.size)


def warning(calibration: JsonMapping) -> str | None:
    """The warning the analysis gives when the check found the errors too short."""
    if not calibration.get("checked") or not calibration.get("cells"):
        return None
    within = as_float(as_object(calibration["within_se"], "within_se")["2"], "within_se.2")
    if within >= WARN_BELOW:
        return None
    return (
        f"the sampled values' standard errors look too small: only {within:.1%} of "
        f"{calibration['cells']} checked values lie within 2 SE of the exact ones "
        f"({EXPECTED['2']:.1%} if calibrated); treat the error bars as optimistic, or run "
        "with --shap-rounds higher and --shap-tolerance lower"
    )
