"""Stage 6, VIPER: one decision tree that is the policy (:mod:`analyzer.viper`), saved
beside the forest, with its open-loop accuracy and its closed loop next to the DQN's, the
forest's and a plain tree's of the same depth."""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from analyzer import artefacts as art
from analyzer import viper as vp
from analyzer.distill import DRIVING_KEYS, ForestPolicy, open_loop
from analyzer.forest import save_tree_skops
from analyzer.pipeline.closed_loop import ClosedLoop
from analyzer.pipeline.distill import Distilled
from analyzer.pipeline.ingest import Ingested
from analyzer.pipeline.selection import Selected
from analyzer.pipeline.stage import Run, stage
from recorder.evaluate import EvalConfig, evaluate_policy, summarise


@dataclass(frozen=True)
class Viper:
    summary: dict[str, Any]
    """``fidelity.json``'s ``viper`` (written by the fidelity stage)."""
    section: dict[str, Any] = field(default_factory=dict)


@stage("viper")
def run(
    run: Run, data: Ingested, sel: Selected, forest: Distilled, closed: ClosedLoop | None
) -> Viper | None:
    """The VIPER tree (:mod:`analyzer.viper`), saved as ``surrogate_viper.skops`` and
    flattened, with its open-loop accuracy on the held-out drives and its closed loop
    beside the DQN's, the forest's and a plain tree's of the same depth (fitted on the
    recorded steps without DAgger), on the analysis' seeded episodes. None where the
    closed loop did not run, or with ``--no-viper``."""
    cfg = run.cfg
    tmp = run.folder
    vc = cfg.viper
    if not vc.enabled or closed is None:
        return None
    features, actions = sel.features, data.actions
    steps = data.ds.steps
    y = steps.column("action").to_numpy().astype(np.int64)
    test = forest.test

    def on_iteration(done: int, total: int) -> None:
        run.report("viper", done, total)

    tree, info = vp.extract(
        data.qnet,
        data.ds.spec.env_id,
        data.ds.env_config,
        sel.idx,
        features,
        actions,
        vc,
        cfg.seed,
        on_iteration,
        recorded=data.x[~test] if vc.start_from_recorded else None,
    )
    flat = vp.flatten(tree, features, actions)
    save_tree_skops(tree, tmp / art.SURROGATE_VIPER)
    flat.save_npz(tmp / art.SURROGATE_VIPER_TREE)
    xs = data.x[:, sel.idx]
    pred = np.asarray(flat.classes)[flat.predict(xs)]
    plain = vp.fit_tree(xs[~test], y[~test], None, features, vc.max_depth, cfg.seed)
    plain_flat = vp.flatten(plain, features, actions)
    plain_npz = tmp / ".plain_tree.npz"
    plain_flat.save_npz(plain_npz)
    ev = EvalConfig(
        episodes=cfg.closed_loop_episodes,
        seed=cfg.seed,
        workers=cfg.workers,
        env_config=dict(data.ds.env_config),
        env_id=data.ds.spec.env_id,
    )
    chunk_map = run.ray.chunk_map if run.ray else None

    def drive(npz: Path) -> dict[str, Any]:
        factory = partial(ForestPolicy, str(npz), str(data.model_path), tuple(sel.idx))
        s = summarise(evaluate_policy(factory, ev, chunk_map=chunk_map))
        return {k: s[k] for k in DRIVING_KEYS}

    viper_drive = drive(tmp / art.SURROGATE_VIPER_TREE)
    plain_drive = drive(plain_npz)
    plain_npz.unlink()
    plain_pred = np.asarray(plain_flat.classes)[plain_flat.predict(xs)]
    dqn, rf = closed.summary["dqn"], closed.summary["surrogate"]

    def within(a: float | None, b: float | None, rel: float) -> bool:
        return a is not None and b is not None and abs(a - b) <= rel * max(abs(b), 1e-12)

    goal = {
        "depth_at_most_6": int(tree.get_depth()) <= 6,
        "collision_rate_within_1_point": abs(viper_drive["collision_rate"] - dqn["collision_rate"])
        <= 0.01 + 1e-12,
        "mean_return_within_2_percent": within(
            viper_drive["mean_return"], dqn["mean_return"], 0.02
        ),
        "agreement_at_least_95_percent": (viper_drive["agreement"] or 0.0) >= 0.95,
    }
    goal["met"] = all(goal.values())
    summary = {
        "depth": int(tree.get_depth()),
        "leaves": int(tree.get_n_leaves()),
        "features": list(features),
        "files": [art.SURROGATE_VIPER, art.SURROGATE_VIPER_TREE],
        **info,
        "open_loop": open_loop(y[test], pred[test], actions),
        "closed_loop": {
            "episodes": cfg.closed_loop_episodes,
            "seed": cfg.seed,
            "viper": viper_drive,
            "plain_tree": plain_drive,
            "dqn": dqn,
            "forest": rf,
        },
        "plain_tree": {
            "description": f"a DecisionTreeClassifier of depth {vc.max_depth} fitted on the "
            "recorded training drives, unweighted, without DAgger",
            "depth": int(plain.get_depth()),
            "leaves": int(plain.get_n_leaves()),
            "open_loop": open_loop(y[test], plain_pred[test], actions),
        },
        "forest_open_loop_accuracy": forest.open_loop["accuracy"],
        "goal": goal,
    }
    return Viper(summary)
