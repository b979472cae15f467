"""What the Ray tests share: a small recording and analysis, made locally once, and the
comparison of two analysis folders byte for byte."""

from __future__ import annotations

import json
import os
import signal
from pathlib import Path
from typing import Any

from analyzer.pipeline import AnalyzeConfig, analyze
from recorder.record import RecordConfig, record
from tests.conftest import SMALL_VIPER

ROOT = Path(__file__).resolve().parents[2]
SAMPLE = ROOT / "data" / "drives" / "sample.mcap"
MODEL = ROOT / "data" / "models" / "dqn_paper.zip"

VARIES = {"timings", "executor", "artefacts"}
"""Manifest keys that may differ between executors: the wall-clock timings, the executor
itself, and the artefact hashes (compared file by file below)."""


def record_cfg(out: Path, **kw: Any) -> RecordConfig:
    return RecordConfig(model=MODEL, out=out, drives=6, seed=11, workers=2, **kw)


def recorded_bytes(results: list) -> dict[str, bytes]:
    return {r.path.name: r.path.read_bytes() for r in results}


def analyze_cfg(out: Path, **kw: Any) -> AnalyzeConfig:
    return AnalyzeConfig(
        inputs=(SAMPLE,),
        out=out,
        background="40",
        closed_loop_episodes=6,
        timelines=1,
        viper=SMALL_VIPER,
        **kw,
    )


def assert_same_analysis(a: Path, b: Path) -> None:
    """Every file the manifest hashes has the same bytes, except the two ``.skops`` files
    (skops writes Python object ids into its schema, so two local runs differ too): their
    trees are compared through the hashed ``.npz`` files and by loading both."""
    ma, mb = (json.loads((p / "manifest.json").read_text()) for p in (a, b))
    assert {k: v for k, v in ma.items() if k not in VARIES} == {
        k: v for k, v in mb.items() if k not in VARIES
    }
    ha, hb = ma["artefacts"], mb["artefacts"]
    assert set(ha) == set(hb)
    different = sorted(k for k in ha if ha[k] != hb[k])
    assert different == ["surrogate.skops", "surrogate_viper.skops"], different
    from analyzer.forest import load_skops, load_tree_skops

    fa, fb = load_skops(a / "surrogate.skops"), load_skops(b / "surrogate.skops")
    va, vb = (load_tree_skops(p / "surrogate_viper.skops") for p in (a, b))
    for ta, tb in zip([*fa.estimators_, va], [*fb.estimators_, vb], strict=True):
        for attr in ("feature", "threshold", "value", "children_left", "children_right"):
            assert (getattr(ta.tree_, attr) == getattr(tb.tree_, attr)).all()


def reference(tmp: Path) -> Path:
    return analyze(analyze_cfg(tmp / "local"))


def kill_one_actor(name: str = "_ShapWorker") -> int | None:
    """SIGKILL one Ray worker process whose title names the actor class; its pid."""
    for pid in sorted(int(p) for p in os.listdir("/proc") if p.isdigit()):
        try:
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace")
        except OSError:
            continue
        if cmd.startswith(f"ray::{name}"):
            os.kill(pid, signal.SIGKILL)
            return pid
    return None


__all__ = [
    "analyze",
    "analyze_cfg",
    "assert_same_analysis",
    "kill_one_actor",
    "record",
    "record_cfg",
    "recorded_bytes",
    "reference",
]
