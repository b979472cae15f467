"""A 2-node Ray cluster on loopback (``ray.cluster_utils.Cluster``, one CPU a node): record
and analyze join it by address and write the local executor's bytes."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.cluster.common import (
    analyze,
    analyze_cfg,
    assert_same_analysis,
    record,
    record_cfg,
    recorded_bytes,
    reference,
)

pytestmark = [pytest.mark.xdist_group("ray"), pytest.mark.slow]  # a 2-node Ray cluster


@pytest.fixture(scope="module")
def cluster():
    import ray
    from ray.cluster_utils import Cluster

    ray.shutdown()
    c = Cluster(initialize_head=True, head_node_args={"num_cpus": 1})
    c.add_node(num_cpus=1)
    c.wait_for_nodes()
    yield c
    ray.shutdown()
    c.shutdown()


def test_record_on_two_nodes(tmp_path: Path, cluster) -> None:
    local = recorded_bytes(record(record_cfg(tmp_path / "local")))
    on_cluster = record(record_cfg(tmp_path / "ray", executor="ray", ray_address=cluster.address))
    assert recorded_bytes(on_cluster) == local


def test_analyze_on_two_nodes(tmp_path: Path, cluster) -> None:
    local = reference(tmp_path)
    out = analyze(analyze_cfg(tmp_path / "ray", executor="ray", ray_address=cluster.address))
    assert_same_analysis(local, out)
    executor = json.loads((out / "manifest.json").read_text())["executor"]
    assert executor["nodes"] == 2 and executor["cpus"] == 2
