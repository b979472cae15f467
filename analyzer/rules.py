"""A tree path read the way a driver would say it: one interval per feature.

A path (:meth:`analyzer.forest.FlatForest.path`) lists its tests in the order the tree
makes them, and a deep path tests a feature several times: ``ego_vx = 20.00 <= 22.50, d =
0.87 <= 2.57, front_vx = 19.74 > 19.08, ego_vx = 20.00 > 19.93, ...``. A row passes every
test of a feature exactly when its value lies in one interval: above the largest of the
``>`` thresholds, at or below the smallest of the ``<=`` thresholds. :func:`merge_path`
gives those intervals, one per feature in the order of the feature's first test, and
:func:`intervals_text` reads them: ``19.93 < ego_vx <= 22.50 m/s, 0.37 < d <= 2.03 m and
front_vx > 19.41 m/s``. The raw path stays what the tree does; the intervals are the same
box, said shorter (tested against scikit-learn's own ``apply``).

The bounds keep the trees' semantics: a lower bound is exclusive (``value > low``), an
upper bound inclusive (``value <= high``), both in the scale the tree saw (float32): the
feature's own unit, or for a normalised feature its normalised value. A normalised
feature whose physical range is known (:class:`PhysicalScale`, from its spec) is printed
in physical units: highway-env maps ``[physical low, physical high]`` linearly onto
``[-1, 1]``, and the texts invert that map, which keeps the order of the bounds.
"""

from __future__ import annotations

import itertools
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from analyzer.forest.flat import RuleStep

if TYPE_CHECKING:
    from sklearn.tree import DecisionTreeClassifier

    from recorder.features import FeatureSpec

LOW_INCLUSIVE = False
"""A merged lower bound is a ``>`` test: the row's value is strictly above it."""
HIGH_INCLUSIVE = True
"""A merged upper bound is a ``<=`` test: the row's value may equal it."""

DIGITS = 2
"""Decimals of the bounds in texts; more where two bounds would print alike."""
MAX_DIGITS = 6

NORMALISED_RANGE = (-1.0, 1.0)
"""The normalised scale highway-env's Kinematics observation maps ``features_range``
onto, where the spec bounds no value (``clip`` off)."""


@dataclass(frozen=True)
class PhysicalScale:
    """A normalised feature's map back to physical units: the normalised value ``low``
    stands for ``physical_low`` [``unit``] and ``high`` for ``physical_high``, linearly
    (:attr:`recorder.features.FeatureSpec.physical`)."""

    unit: str
    low: float
    high: float
    physical_low: float
    physical_high: float

    def to_physical(self, v: float) -> float:
        """The physical value [``unit``] of the normalised value ``v``."""
        slope = (self.physical_high - self.physical_low) / (self.high - self.low)
        return self.physical_low + (v - self.low) * slope

    @classmethod
    def of(cls, spec: FeatureSpec) -> PhysicalScale | None:
        """The spec's scale; None for a feature in its own unit, or a range that is empty
        or reversed (its bounds would swap sides, so its texts stay normalised)."""
        p = spec.physical
        if not p:
            return None
        low = NORMALISED_RANGE[0] if spec.low is None else float(spec.low)
        high = NORMALISED_RANGE[1] if spec.high is None else float(spec.high)
        p_low, p_high = float(p["low"]), float(p["high"])
        if not (high > low and p_high > p_low):
            return None
        return cls(str(p["unit"]), low, high, p_low, p_high)


@dataclass(frozen=True)
class Interval:
    """``low < feature <= high`` (either side may be open: None), the merged tests of one
    feature on a path. ``value`` is the row's value as the tree saw it; ``unit`` the
    threshold's unit as the manifest names it (``m``, ``m/s``; ``1`` or empty for none),
    ``normalised`` set for a feature whose thresholds are in its normalised scale, and
    ``scale`` its map back to physical units where known: the texts use it."""

    feature: str
    low: float | None
    high: float | None
    value: float
    unit: str = ""
    normalised: bool = False
    scale: PhysicalScale | None = None

    def contains(self, v: float) -> bool:
        """Whether ``v`` passes every test this interval merges."""
        return (self.low is None or v > self.low) and (self.high is None or v <= self.high)

    def shown(self) -> tuple[float | None, float | None, str]:
        """The bounds and unit a reader sees: physical where the scale is known."""
        if self.scale is None:
            return self.low, self.high, unit_suffix(self.unit, self.normalised)
        s = self.scale
        low = None if self.low is None else s.to_physical(self.low)
        high = None if self.high is None else s.to_physical(self.high)
        return low, high, unit_suffix(s.unit)

    def text(self, digits: int = DIGITS) -> str:
        """``19.93 < ego_vx <= 22.50 m/s``, ``front_vx > 19.41 m/s``, ``d <= 2.03 m``."""
        low, high, suffix = self.shown()
        while (
            low is not None
            and high is not None
            and digits < MAX_DIGITS
            and f"{low:.{digits}f}" == f"{high:.{digits}f}"
        ):
            digits += 1
        if low is not None and high is not None:
            core = f"{low:.{digits}f} < {self.feature} <= {high:.{digits}f}"
        elif low is not None:
            core = f"{self.feature} > {low:.{digits}f}"
        elif high is not None:
            core = f"{self.feature} <= {high:.{digits}f}"
        else:  # no test: not made by merge_path, but still readable
            core = f"any {self.feature}"
        return core + suffix


def unit_suffix(unit: str, normalised: bool = False) -> str:
    """What follows a number in a text: `` m/s``; nothing for a pure number (``1``)."""
    if normalised:
        return " (normalised)"
    return "" if unit in ("", "1") else f" {unit}"


def threshold_units(
    specs: Sequence[FeatureSpec],
) -> tuple[dict[str, str], dict[str, PhysicalScale | None]]:
    """The unit of each feature's thresholds, and the normalised features (their
    thresholds are in the normalised scale) with their map to physical units (None where
    it is unknown), from the manifest's feature specs: what :func:`merge_path` takes."""
    units = {s.name: s.unit for s in specs}
    return units, {s.name: PhysicalScale.of(s) for s in specs if s.physical}


def merge_path(
    steps: Sequence[RuleStep],
    units: Mapping[str, str] | None = None,
    normalised: Collection[str] = (),
) -> list[Interval]:
    """The tightest interval of each feature a path tests, in the order of its first test.

    The lower bound is the largest ``>`` threshold, the upper the smallest ``<=`` one; a
    row satisfies the intervals exactly when it passes every step. ``units`` maps a
    feature to its unit (missing: none); ``normalised`` names the features whose values
    are normalised, and where it maps them to a :class:`PhysicalScale` (as
    :func:`threshold_units` does), their texts are in physical units. Raises ValueError on
    an operator other than ``<=`` and ``>``.
    """
    units = units or {}
    lows: dict[str, float | None] = {}
    highs: dict[str, float | None] = {}
    values: dict[str, float] = {}
    for s in steps:
        if s.op not in ("<=", ">"):
            raise ValueError(f"a path step's op is '<=' or '>', got {s.op!r} on {s.feature}")
        if s.feature not in values:
            lows[s.feature], highs[s.feature], values[s.feature] = None, None, s.value
        if s.op == ">":
            lo = lows[s.feature]
            lows[s.feature] = s.threshold if lo is None else max(lo, s.threshold)
        else:
            hi = highs[s.feature]
            highs[s.feature] = s.threshold if hi is None else min(hi, s.threshold)
    scales = normalised if isinstance(normalised, Mapping) else {}
    return [
        Interval(f, lows[f], highs[f], values[f], units.get(f, ""), f in normalised, scales.get(f))
        for f in values
    ]


def tree_path(
    tree: DecisionTreeClassifier, feature_names: Sequence[str], x: npt.ArrayLike
) -> list[RuleStep]:
    """A fitted scikit-learn tree's path for one row ``x``, root first, as scikit-learn's
    own ``decision_path`` walks it (the row as float32), in the shape of
    :meth:`analyzer.forest.FlatForest.path`; for a tree that is not flattened (Fig. 6)."""
    t = tree.tree_
    row = np.asarray(x, dtype=np.float32).reshape(1, -1)
    nodes = t.decision_path(row).indices  # ascending ids: a child's id exceeds its parent's
    return [
        RuleStep(
            feature_names[t.feature[node]],
            "<=" if child == t.children_left[node] else ">",
            float(t.threshold[node]),
            float(row[0, t.feature[node]]),
        )
        for node, child in itertools.pairwise(nodes.tolist())
    ]


def intervals_text(action: str, intervals: Sequence[Interval]) -> str:
    """``Faster because 19.93 < ego_vx <= 22.50 m/s, 0.37 < d <= 2.03 m and front_vx >
    19.41 m/s``; the single-leaf tree said so, as :func:`analyzer.forest.rule_text` does."""
    if not intervals:
        return f"{action} (the tree is a single leaf)"
    parts = [i.text() for i in intervals]
    joined = parts[0] if len(parts) == 1 else ", ".join(parts[:-1]) + " and " + parts[-1]
    return f"{action} because {joined}"
