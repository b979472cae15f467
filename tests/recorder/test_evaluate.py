"""Evaluation: same seeds for every policy, independent of the worker count."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from infra.seeding import episode_seeds
from recorder.evaluate import EvalConfig, evaluate_policy, markdown_table, summarise, to_json


def test_episode_seeds_are_stable() -> None:
    assert episode_seeds(0, 5) == episode_seeds(0, 5)
    assert episode_seeds(0, 3) == episode_seeds(0, 5)[:3]
    assert episode_seeds(0, 5) != episode_seeds(1, 5)
    with pytest.raises(ValueError):
        episode_seeds(-1, 2)


@pytest.mark.slow  # evaluates twice, once with a process pool
def test_workers_do_not_change_results(paper_model: Path) -> None:
    one = evaluate_policy(str(paper_model), EvalConfig(episodes=4, workers=1))
    two = evaluate_policy(str(paper_model), EvalConfig(episodes=4, workers=2))
    assert [e.seed for e in one] == episode_seeds(0, 4)
    assert summarise(one) == summarise(two)


def test_summary_fields_and_table(paper_model: Path) -> None:
    results = {
        "idle": summarise(evaluate_policy("idle", EvalConfig(episodes=3, workers=1))),
        "idm": summarise(evaluate_policy("idm", EvalConfig(episodes=3, workers=1))),
    }
    idle, idm = results["idle"], results["idm"]
    # constant Idle holds 25 m/s into a slower leader; IDM brakes
    assert idle["action_share"] == {"Slower": 0.0, "Idle": 1.0, "Faster": 0.0}
    assert idm["action_share"] is None
    assert idle["collision_rate"] > idm["collision_rate"]
    assert idm["gap_p5"] <= idm["gap_median"] and idm["thw_p5"] <= idm["thw_median"]
    assert 0 < idm["mean_speed"] < 30
    table = markdown_table(results)
    assert table.count("\n") == 3 and "| idm |" in table
    doc = json.loads(to_json(EvalConfig(episodes=3), results))
    assert set(doc["policies"]) == {"idle", "idm"}


def test_speed_floor_crashes_are_counted() -> None:
    slow = {"other_speed_range": [12, 16]}
    legacy = {**slow, "action": {"target_speeds": [20.0, 25.0, 30.0]}}
    r = summarise(evaluate_policy("slower", EvalConfig(episodes=3, workers=1, env_config=legacy)))
    assert r["collisions"] == 3 and r["crashes_at_speed_floor"] == 3
    ours = summarise(evaluate_policy("slower", EvalConfig(episodes=3, workers=1, env_config=slow)))
    assert ours["crashes_at_speed_floor"] == 0
