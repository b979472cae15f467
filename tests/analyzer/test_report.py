"""The summary ``analyze`` and ``demo`` print: what it says for each kind of manifest,
and that a real analysis' manifest has everything it reads."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest

from analyzer.report import print_summary, summary

EXACT = {
    "analysis_id": "abc123",
    "actions": ["Slower", "Idle", "Faster"],
    "steps": 120,
    "drives": 3,
    "baseline": {"spec": "100", "rows": 100},
    "shap": {"method": "exact", "max_efficiency_residual": 3e-7},
    "selection": {"selected": ["d", "ego_vx"], "dropped": ["ego_vy"]},
    "fidelity": {"open_loop": {"accuracy": 0.9512, "accuracy_all_features": 0.96}},
}


def closed_loop(
    episodes: int, forest: tuple[float, float], policy: tuple[float, float], agreement: float
) -> dict:
    """A manifest's closed-loop fidelity: (collision rate, mean return) of each side."""
    return {
        "episodes": episodes,
        "surrogate": {"collision_rate": forest[0], "mean_return": forest[1]},
        "dqn": {"collision_rate": policy[0], "mean_return": policy[1]},
        "agreement": agreement,
    }


def test_an_exact_open_loop_analysis() -> None:
    lines = summary("out/a", EXACT)
    assert lines[0] == "analysis abc123 -> out/a"
    assert "120 steps, 3 drives; baseline 100 (100 rows); SHAP exact" in lines[1]
    assert "max |base + sum(phi) - Q| = 3.0e-07" in lines[1]
    assert lines[2] == "  selected ['d', 'ego_vx'] (dropped ['ego_vy'])"
    assert "accuracy 0.951 on held-out drives (all features: 0.960)" in lines[3]
    assert len(lines) == 4, "no sampling, groups or closed-loop lines"


def test_a_sampled_grouped_closed_loop_analysis() -> None:
    m = copy.deepcopy(EXACT)
    m["shap"].update(
        method="groups",
        groups=["ego", "v1"],
        sampling={
            "largest_se": 1e-3,
            "tolerance_abs": 2e-3,
            "tolerance": 0.01,
            "rounds_mean": 20.5,
            "share_at_cap": 0.25,
            "calibration": {
                "checked": True,
                "players": "5 features",
                "steps": 8,
                "cells": 120,
                "within_se": {"1": 0.7, "2": 0.95, "3": 0.998},
            },
        },
    )
    m["fidelity"]["closed_loop"] = closed_loop(10, (0.1, 30.0), (0.0, 31.5), 0.9)
    text = "\n".join(summary("a", m))
    assert "rounds a state, 25% at the cap" in text
    assert "70.0% / 95.0% / 99.8% within 1 / 2 / 3 SE" in text
    assert "groups: ego, v1" in text
    assert "closed loop, 10 episodes: forest collisions 10%, return 30.00" in text
    assert "agreement 0.900" in text
    assert "DQN collisions 0%, return 31.50" in text


def test_a_ppo_analysis_names_its_logits_and_its_algorithm() -> None:
    """What is explained is a PPO's logits: the summary does not call them Q or it a DQN."""
    from recorder.schema import policy_outputs

    m = copy.deepcopy(EXACT)
    m["network"] = {"algo": "ppo", "sizes": [5, 64, 64, 3], "activation": "tanh"}
    m["outputs"] = policy_outputs("ppo", m["actions"])
    m["fidelity"]["closed_loop"] = closed_loop(4, (0.5, 1.0), (0.25, 2.0), 0.5)
    text = "\n".join(summary("a", m))
    assert "max |base + sum(phi) - logit| = 3.0e-07" in text
    assert "PPO collisions 25%, return 2.00" in text
    assert "DQN" not in text and " Q" not in text


def test_the_summary_of_a_real_analysis(
    analysis_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    print_summary(analysis_dir)
    out = capsys.readouterr().out
    assert out.startswith("analysis ") and f"-> {analysis_dir}\n" in out
    assert "selected [" in out and "closed loop, 2 episodes" in out


def test_the_most_influential_car_line() -> None:
    m = copy.deepcopy(EXACT)
    counts = {"leader": 3, "adjacent": 1, "behind": 0, "ahead": 0}
    m["vehicles"] = {
        "table": "vehicles.parquet",
        "most_influential": {
            "Idle": {
                "steps": 4,
                "counts": counts,
                "leader": 0.75,
                "adjacent": 0.25,
                "behind": 0.0,
                "ahead": 0.0,
            },
            "Faster": {
                "steps": 0,
                "counts": dict.fromkeys(counts, 0),
                "leader": 0.0,
                "adjacent": 0.0,
                "behind": 0.0,
                "ahead": 0.0,
            },
        },
    }
    (line,) = [x for x in summary("out/a", m) if "most influential" in x]
    assert line == (
        "  most influential other car: Idle: leader 75%, adjacent 25% "
        "(of steps with one; vehicles.parquet)"
    )


def test_the_summary_of_an_analysis_with_vehicles(
    vehicles_analysis_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    print_summary(vehicles_analysis_dir)
    out = capsys.readouterr().out  # in the manifest's action order
    assert "most influential other car: Slower: leader 100%; Idle: leader 100%; Faster" in out
