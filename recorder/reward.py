"""The paper's reward, Eq. 4-5, as pure functions.

``r = w_c r_c + w_d r_d + w_v r_v`` with, by default, ``w = (0.42, 0.42, 0.16)``:

- Eq. 5a, collision: ``r_c = -1`` on collision, else 0;
- Eq. 5b, distance: ``r_d = -1 / (d + 1)`` if ``5 < d < 10`` m, else 0;
- Eq. 5c, speed: ``r_v = (V - 15) / (30 - 15)`` if ``15 < V < 30`` m/s, else 0, with ``V = ego_vx``.

The ``safe-gap`` variant applies Eq. 5b to every gap ``0 <= d < 10`` m: as published,
gaps under 5 m go unpenalised and a DQN trained on it learns to tailgate there.

``cut-in-v0`` adds a fourth term in the same spirit, ``r_l = -1`` for a lane-change
action (else 0), weighted by ``w_lane``: a lane change is a manoeuvre with a cost, so the
policy changes lanes only when the other terms gain from it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

REWARD_TERMS: tuple[str, ...] = ("r_c", "r_d", "r_v")
"""The terms of Eq. 5: collision, distance and speed."""

REWARD_VARIANTS: tuple[str, ...] = ("paper", "safe-gap")
"""``paper`` is Eq. 5b as published (gaps under 5 m go unpenalised); ``safe-gap``
penalises every gap ``0 <= d < 10``."""


@dataclass(frozen=True)
class RewardConfig:
    """Weights and ranges of Eq. 4-5. Defaults are the paper's."""

    variant: str = "paper"
    """``paper`` (Eq. 5b as published) or ``safe-gap`` (Eq. 5b on ``0 <= d < 10``)."""
    w_collision: float = 0.42
    """Weight of r_c in Eq. 4."""
    w_distance: float = 0.42
    """Weight of r_d in Eq. 4."""
    w_speed: float = 0.16
    """Weight of r_v in Eq. 4."""
    w_lane: float = 0.0
    """Weight of the lane-change term r_l; not in the paper (0), cut-in-v0's default 0.05."""
    gap_range: tuple[float, float] = (5.0, 10.0)
    """Eq. 5b's open gap interval [m]; ``safe-gap`` replaces its lower end by a closed 0."""
    speed_range: tuple[float, float] = (15.0, 30.0)
    """Eq. 5c's open speed interval [m/s]."""

    def __post_init__(self) -> None:
        if self.variant not in REWARD_VARIANTS:
            raise ValueError(
                f"unknown reward variant {self.variant!r}; choose one of {list(REWARD_VARIANTS)}"
            )
        lo, hi = self.gap_range
        if not 0 <= lo < hi:
            raise ValueError(f"gap_range must satisfy 0 <= low < high, got {self.gap_range}")
        vlo, vhi = self.speed_range
        if not vlo < vhi:
            raise ValueError(f"speed_range must satisfy low < high, got {self.speed_range}")

    @classmethod
    def from_env_config(cls, config: Mapping[str, object]) -> RewardConfig:
        """From an env's config (highway-env's dict, its weights checked by the env)."""
        w, gap, speed = config["reward_weights"], config["gap_range"], config["speed_range"]
        pair = Sequence | np.ndarray
        if not (isinstance(w, Mapping) and isinstance(gap, pair) and isinstance(speed, pair)):
            raise TypeError("reward_weights must be a mapping, gap_range and speed_range pairs")
        return cls(
            variant=str(config["reward"]),
            w_collision=float(w["collision"]),
            w_distance=float(w["distance"]),
            w_speed=float(w["speed"]),
            w_lane=float(w.get("lane_change", 0.0)),
            gap_range=(float(gap[0]), float(gap[1])),
            speed_range=(float(speed[0]), float(speed[1])),
        )


def collision_term(crashed: bool) -> float:
    """Eq. 5a: -1 on collision, else 0."""
    return -1.0 if crashed else 0.0


def distance_term(d: float, cfg: RewardConfig) -> float:
    """Eq. 5b: ``-1 / (d + 1)`` inside the penalised gap interval [m], else 0."""
    lo, hi = cfg.gap_range
    inside = (0.0 <= d < hi) if cfg.variant == "safe-gap" else (lo < d < hi)
    return -1.0 / (d + 1.0) if inside else 0.0


def speed_term(v: float, cfg: RewardConfig) -> float:
    """Eq. 5c: the speed ``v`` [m/s] mapped linearly onto (0, 1) inside its range, else 0."""
    lo, hi = cfg.speed_range
    return (v - lo) / (hi - lo) if lo < v < hi else 0.0


def lane_term(lane_change: bool) -> float:
    """cut-in-v0's r_l: -1 for a lane-change action, else 0."""
    return -1.0 if lane_change else 0.0


def reward_terms(d: float, v: float, crashed: bool, cfg: RewardConfig) -> dict[str, float]:
    """The three terms of Eq. 5, keyed by :data:`REWARD_TERMS`."""
    values = (collision_term(crashed), distance_term(d, cfg), speed_term(v, cfg))
    return dict(zip(REWARD_TERMS, values, strict=True))


def total_reward(terms: Mapping[str, float], cfg: RewardConfig) -> float:
    """Eq. 4: the weighted sum of the terms (with ``w_lane r_l`` where there is an r_l)."""
    return (
        cfg.w_collision * terms["r_c"]
        + cfg.w_distance * terms["r_d"]
        + cfg.w_speed * terms["r_v"]
        + cfg.w_lane * terms.get("r_l", 0.0)
    )
