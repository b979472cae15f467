"""Eq. 4-5 at hand-worked states."""

from __future__ import annotations

import pytest

from recorder.reward import (
    RewardConfig,
    collision_term,
    distance_term,
    reward_terms,
    speed_term,
    total_reward,
)

PAPER = RewardConfig()
SAFE = RewardConfig(variant="safe-gap")


def test_collision_term() -> None:
    assert collision_term(True) == -1.0
    assert collision_term(False) == 0.0


@pytest.mark.parametrize(
    ("d", "paper", "safe"),
    [
        (7.0, -1 / 8, -1 / 8),  # inside 5 < d < 10: -1/(7+1)
        (9.0, -0.1, -0.1),
        (5.0, 0.0, -1 / 6),  # the paper's open interval excludes 5 m
        (3.0, 0.0, -0.25),  # tailgating: free in the paper, penalised by safe-gap
        (0.0, 0.0, -1.0),
        (10.0, 0.0, 0.0),  # open at 10 in both
        (25.0, 0.0, 0.0),
        (-1.5, 0.0, 0.0),  # overlap: collision, not Eq. 5b
    ],
)
def test_distance_term(d: float, paper: float, safe: float) -> None:
    assert distance_term(d, PAPER) == pytest.approx(paper, abs=1e-15)
    assert distance_term(d, SAFE) == pytest.approx(safe, abs=1e-15)


@pytest.mark.parametrize(
    ("v", "expected"),
    [
        (20.0, 1 / 3),
        (22.5, 0.5),
        (29.0, 14 / 15),
        (15.0, 0.0),
        (30.0, 0.0),
        (31.0, 0.0),
        (0.0, 0.0),
    ],
)
def test_speed_term(v: float, expected: float) -> None:
    assert speed_term(v, PAPER) == pytest.approx(expected, abs=1e-15)


def test_total_reward_weights_eq4() -> None:
    terms = reward_terms(7.0, 20.0, True, PAPER)
    assert terms == pytest.approx({"r_c": -1.0, "r_d": -0.125, "r_v": 1 / 3})
    # 0.42 * -1 + 0.42 * -1/8 + 0.16 * 1/3
    assert total_reward(terms, PAPER) == pytest.approx(-0.42 - 0.0525 + 0.16 / 3, abs=1e-12)


def test_custom_weights_and_ranges() -> None:
    cfg = RewardConfig(w_collision=1.0, w_distance=0.0, w_speed=2.0, speed_range=(10.0, 20.0))
    terms = reward_terms(7.0, 15.0, False, cfg)
    assert total_reward(terms, cfg) == pytest.approx(2.0 * 0.5)


@pytest.mark.parametrize(
    "kwargs",
    [{"variant": "papr"}, {"gap_range": (10.0, 5.0)}, {"speed_range": (30.0, 15.0)}],
)
def test_bad_reward_config(kwargs: dict) -> None:
    with pytest.raises(ValueError):
        RewardConfig(**kwargs)
