"""``--executor ray`` on a local Ray (2 CPUs): the same files as the local executor, and
a SHAP actor killed mid-analysis is restarted without changing a byte."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.cluster.common import (
    analyze,
    analyze_cfg,
    assert_same_analysis,
    kill_one_actor,
    record,
    record_cfg,
    recorded_bytes,
    reference,
)

pytestmark = [pytest.mark.xdist_group("ray"), pytest.mark.slow]  # Ray and sample analyses


@pytest.fixture(scope="module")
def local_ray():
    import ray

    ray.shutdown()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def local_analysis(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return reference(tmp_path_factory.mktemp("local"))


def test_record_on_ray_writes_the_local_bytes(tmp_path: Path, local_ray: None) -> None:
    local = recorded_bytes(record(record_cfg(tmp_path / "local")))
    seen: list[int] = []
    on_ray = record(
        record_cfg(tmp_path / "ray", executor="ray"), progress=lambda d, n: seen.append(n)
    )
    assert len(local) == 2 and recorded_bytes(on_ray) == local
    assert len(seen) == 6 and sum(seen) == sum(r.steps for r in on_ray)  # a tick per drive


def test_analyze_on_ray_writes_the_local_bytes(
    tmp_path: Path, local_ray: None, local_analysis: Path
) -> None:
    import json

    out = analyze(analyze_cfg(tmp_path / "ray", executor="ray"))
    assert_same_analysis(local_analysis, out)
    executor = json.loads((out / "manifest.json").read_text())["executor"]
    assert executor["kind"] == "ray" and executor["cpus"] == 2 and executor["shap_actors"] == 2


def test_a_killed_shap_actor_is_retried_and_nothing_changes(
    tmp_path: Path, local_ray: None, local_analysis: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from analyzer.pipeline import shap

    monkeypatch.setattr(shap, "BATCH_STEPS", 128)  # 13 batches: a kill lands mid-stage
    killed: list[int | None] = []

    def progress(stage: str, done: int, total: int) -> None:
        if stage == "shap" and not killed:
            killed.append(kill_one_actor())

    out = analyze(analyze_cfg(tmp_path / "ray", executor="ray"), progress=progress)
    assert killed and killed[0] is not None, "no SHAP actor process was found to kill"
    assert_same_analysis(local_analysis, out)
