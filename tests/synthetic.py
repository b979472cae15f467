"""Tiny inputs for the fast tier (``make test-fast``): a recording of a few short drives by
the shipped ``dqn_paper.zip`` and a small analysis of it, made in seconds rather than the
minutes of the session analyses of the 40-drive sample (``analysis_dir`` in
``tests/conftest.py``, whose tests are marked ``slow``).

The drives are car-following-v0's (:mod:`recorder.envs`) cut to :data:`TINY_STEPS` steps:
shorter than the sample's 40, of the same schema (vehicle ids, scene rows). Seed
:data:`TINY_SEED` makes drive 1 a crash, so the outcome stages have a crash to explain.
The analysis keeps every stage, each made small: exact SHAP on a 10-row background, the
forest, faithfulness, the figures, the crash's outcomes, one closed-loop episode with a
one-iteration VIPER, one timeline.

Both are deterministic (seeded): the same recording bytes and the same analysis id each
time, so the one copy that :func:`shared` builds for every pytest-xdist worker is the copy
each would have built."""

from __future__ import annotations

import fcntl
import json
import os
from collections.abc import Callable
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAPER_MODEL = ROOT / "data" / "models" / "dqn_paper.zip"

TINY_DRIVES = 3
"""Drives in the tiny recording."""
TINY_STEPS = 10
"""Steps per drive at most (car-following-v0's ``duration`` at 1 policy step a second)."""
TINY_SEED = 2
"""Root seed: drives 0 and 2 run their ten steps, drive 1 crashes at its third."""


def tiny_recording(out: Path, drives: int = TINY_DRIVES, seed: int = TINY_SEED) -> Path:
    """Record ``drives`` drives of at most :data:`TINY_STEPS` steps into ``out``; the MCAP
    file's path."""
    from recorder.record import RecordConfig, record  # lazy: see tiny_analysis

    (session,) = record(
        RecordConfig(
            model=PAPER_MODEL,
            out=out,
            drives=drives,
            seed=seed,
            env_config={"duration": TINY_STEPS},
        )
    )
    return Path(session.path)


def tiny_analysis(recording: Path, out: Path) -> Path:
    """A small analysis of ``recording`` into ``out``: the analysis folder."""
    # imported here, not at the top: conftest imports this module, and numba's kernels and
    # the recorder's policies would slow the start of every run, even one that needs neither
    from analyzer.pipeline import AnalyzeConfig, analyze
    from analyzer.viper import ViperConfig

    made = analyze(
        AnalyzeConfig(
            inputs=(recording,),
            out=out,
            background="10",
            closed_loop_episodes=1,
            viper=ViperConfig(iterations=1, rollouts=1, eval_episodes=1),
            timelines=1,
            workers=1,
        )
    )
    return Path(made)


def shared(factory: pytest.TempPathFactory, name: str, make: Callable[[Path], Path]) -> Path:
    """``make(folder)`` once for the whole run, under a lock in the temporary directory that
    pytest-xdist's workers share: the first worker builds it, the others wait and reuse it.
    ``make`` returns the path it built, which must lie inside ``folder``."""
    base = factory.getbasetemp()
    root = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base
    folder = root / f"synthetic-{name}"
    done = folder / "built.json"
    with (root / f"synthetic-{name}.lock").open("w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        if not done.is_file():
            folder.mkdir(exist_ok=True)
            path = make(folder)
            done.write_text(json.dumps({"path": str(path.relative_to(folder))}))
    built: str = json.loads(done.read_text())["path"]
    return folder / built
