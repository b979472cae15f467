"""A feature's description, and the features of observations that do not describe themselves.

A :class:`FeatureSpec` names one entry of the state the network reads, with its unit and
range; :func:`recorder.scenario.describe` makes them for a recording. Here are those of
highway-env's ``Kinematics`` observation (one per row and column, in stable-baselines3's
row-major flattening; a normalised column carries the physical range it maps onto) and of
any other flat ``Box`` (``obs_0, obs_1, ...``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, TypedDict

import numpy as np

from infra.jsontypes import JsonMapping, JsonObject

if TYPE_CHECKING:  # highway-env's classes are untyped; gymnasium's spaces only for types
    import gymnasium as gym
    from highway_env.envs.common.observation import KinematicObservation

KINEMATICS_UNITS: dict[str, tuple[str, str]] = {
    "presence": ("1", "1 if a vehicle fills this row, else 0"),
    "x": ("m", "longitudinal position"),
    "y": ("m", "lateral position"),
    "vx": ("m/s", "longitudinal velocity"),
    "vy": ("m/s", "lateral velocity"),
    "heading": ("rad", "heading"),
    "cos_h": ("1", "cosine of the heading"),
    "sin_h": ("1", "sine of the heading"),
    "cos_d": ("1", "cosine of the direction to the destination"),
    "sin_d": ("1", "sine of the direction to the destination"),
    "long_off": ("m", "longitudinal offset on its lane"),
    "lat_off": ("m", "lateral offset from its lane centre"),
    "ang_off": ("rad", "heading offset from its lane"),
}
"""highway-env's ``Vehicle.to_dict`` columns: their unit and meaning."""


class Bounds(TypedDict):
    """A feature's ``unit`` and the range ``[low, high]`` its values take, in that unit
    (None: unbounded): the keyword arguments several :class:`FeatureSpec` share."""

    unit: str
    low: float | None
    high: float | None


@dataclass(frozen=True)
class FeatureSpec:
    """One feature of the state the network reads.

    ``low``/``high`` bound the values a state may take [``unit``] (None: unbounded); a
    what-if state outside them is refused. ``physical`` is set for a normalised feature:
    the value ``low`` stands for ``physical["low"]`` and ``high`` for ``physical["high"]``,
    in ``physical["unit"]``, linearly. ``group`` is the row (vehicle) it belongs to.
    """

    name: str
    unit: str = "1"
    low: float | None = None
    high: float | None = None
    description: str = ""
    group: str | None = None
    physical: dict[str, str | float] | None = None

    def label(self) -> str:
        """``name [unit]``, or ``name [normalised: -1..1 = -200..200 m]``."""
        if self.physical:
            p = self.physical
            return (
                f"{self.name} [normalised: {_g(self.low)}..{_g(self.high)} = "
                f"{_g(p['low'])}..{_g(p['high'])} {p['unit']}]"
            )
        return f"{self.name} [{self.unit}]"

    def to_dict(self) -> JsonObject:
        return {k: v for k, v in asdict(self).items() if v is not None}

    @classmethod
    def from_dict(cls, d: JsonMapping) -> FeatureSpec:
        known = {f for f in cls.__dataclass_fields__}
        return cls(**{k: v for k, v in d.items() if k in known})  # type: ignore[arg-type]


def _g(v: str | float | None) -> str:
    return "-inf" if v is None else f"{v:g}"


def kinematics_features(obs_type: KinematicObservation) -> tuple[FeatureSpec, ...]:
    """One feature per (row, column) of a Kinematics observation, row-major.

    Row 0 is the ego (absolute coordinates); rows ``v1..`` are the nearest vehicles,
    relative to the ego unless ``absolute``, and all zeros where no vehicle fills the
    row. Normalised columns (``normalize``, within ``features_range``) are in [-1, 1],
    and carry the physical range they map onto; with ``clip`` they stay inside it.
    """
    ranges = _kinematics_ranges(obs_type)
    rows = ["ego", *(f"v{i}" for i in range(1, int(obs_type.vehicles_count)))]
    out = []
    for r, row in enumerate(rows):
        for col in obs_type.features:
            unit, meaning = KINEMATICS_UNITS.get(col, ("1", col))
            rel = "" if r == 0 or obs_type.absolute else ", relative to the ego"
            who = "the ego" if r == 0 else f"the {_ordinal(r)} nearest vehicle"
            desc = f"{meaning} of {who}{rel}"
            low = high = None
            physical = None
            if col == "presence":
                low, high = 0.0, 1.0
            elif col in ("cos_h", "sin_h", "cos_d", "sin_d"):
                low, high = -1.0, 1.0
            if obs_type.normalize and col in ranges:
                lo, hi = (float(v) for v in ranges[col])
                physical = {"unit": unit, "low": lo, "high": hi}
                unit = "1"
                low, high = (-1.0, 1.0) if obs_type.clip else (None, None)
            out.append(
                FeatureSpec(
                    name=f"{row}_{col}",
                    unit=unit,
                    low=low,
                    high=high,
                    description=desc,
                    group=row,
                    physical=physical,
                )
            )
    return tuple(out)


def _kinematics_ranges(obs_type: KinematicObservation) -> dict[str, list[float]]:
    """The ranges its normalisation uses: ``features_range``, or highway-env's defaults,
    which it computes from the road on the first observation."""
    if obs_type.features_range:
        return {k: list(v) for k, v in obs_type.features_range.items()}
    if obs_type.normalize and getattr(obs_type.env, "road", None) is not None:
        import pandas as pd  # lazy: loaded with highway-env by now, a second otherwise

        obs_type.normalize_obs(pd.DataFrame({c: [0.0] for c in obs_type.features}))
        return {k: list(v) for k, v in obs_type.features_range.items()}
    return {}


def _ordinal(n: int) -> str:
    return {1: "1st", 2: "2nd", 3: "3rd"}.get(n, f"{n}th")


def box_features(space: gym.spaces.Box) -> tuple[FeatureSpec, ...]:
    """``obs_0, obs_1, ...`` over the flattened Box, with its bounds where finite."""
    low = np.asarray(space.low, dtype=np.float64).reshape(-1)
    high = np.asarray(space.high, dtype=np.float64).reshape(-1)
    return tuple(
        FeatureSpec(
            name=f"obs_{i}",
            low=float(lo) if np.isfinite(lo) else None,
            high=float(hi) if np.isfinite(hi) else None,
            description=f"observation entry {i} (flattened)",
        )
        for i, (lo, hi) in enumerate(zip(low, high, strict=True))
    )
