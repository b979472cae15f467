"""Stage 4, distillation: a random forest on D* fitted to the DQN's recorded actions, its
flattened trees for fast serving, and its open-loop fidelity on held-out drives
(Sec. IV-C)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING

import numpy as np

from analyzer import artefacts as art
from analyzer.distill import fit_forest, open_loop, split_by_drive
from analyzer.forest import FlatForest, save_skops
from analyzer.manifest_schema import DistillSection, Forest
from analyzer.pipeline.ingest import Ingested
from analyzer.pipeline.selection import Selected
from analyzer.pipeline.stage import Run, stage
from infra.jsontypes import JsonObject

if TYPE_CHECKING:
    from sklearn.ensemble import RandomForestClassifier

MIN_TEST_DRIVES = 5
"""Fewer held-out drives than this and the open-loop accuracy gets a warning: one drive's
accuracy says little about the policy."""


@dataclass(frozen=True)
class Distilled:
    """The forest on D*, its flattened trees, and its open-loop fidelity."""

    rf: RandomForestClassifier
    """The fitted ``sklearn.ensemble.RandomForestClassifier``."""
    flat: FlatForest
    pred: np.ndarray
    """``(n,)``: the forest's action index for every step."""
    test: np.ndarray
    """``(n,)`` bool: the held-out drives' steps."""
    open_loop: JsonObject
    importance_all: np.ndarray
    """``(M,)``: the all-feature forest's impurity importance (a faithfulness order)."""
    section: JsonObject


@stage("distill")
def run(run: Run, data: Ingested, sel: Selected) -> Distilled:
    cfg = run.cfg
    x, actions = data.x, data.actions
    steps = data.ds.steps
    drives = np.asarray(steps.column("drive").to_pylist())
    y = steps.column("action").to_numpy().astype(np.int64)
    test = split_by_drive(drives, cfg.forest.test_size, cfg.seed)
    n_test = len(np.unique(drives[test]))
    if n_test < MIN_TEST_DRIVES:
        run.warn(
            f"the held-out accuracy rests on {n_test} drive(s), {int(test.sum())} steps, of "
            f"{len(np.unique(drives))}: record at least "
            f"{math.ceil(MIN_TEST_DRIVES / cfg.forest.test_size)} drives for a figure to trust"
        )
    rf = fit_forest(x[~test][:, sel.idx], y[~test], cfg.forest, cfg.seed, cfg.workers)
    rf_all = fit_forest(x[~test], y[~test], cfg.forest, cfg.seed, cfg.workers)
    flat = FlatForest.from_sklearn(rf, sel.features, [actions[c] for c in rf.classes_])
    pred = np.asarray(rf.classes_)[flat.predict(x[:, sel.idx])]
    ol_sel = open_loop(y[test], pred[test], actions)
    ol_all = open_loop(y[test], rf_all.predict(x)[test], actions)
    fidelity = {
        "accuracy": ol_sel["accuracy"],
        "accuracy_all_features": ol_all["accuracy"],
        "selected": ol_sel,
        "all_features": ol_all,
        "train_accuracy": float(np.mean(pred[~test] == y[~test])),
        "test_drives": len(np.unique(drives[test])),
        "train_drives": len(np.unique(drives[~test])),
    }
    save_skops(rf, run.folder / art.SURROGATE)
    flat.save_npz(run.folder / art.SURROGATE_TREES)
    section = DistillSection(
        forest=Forest(
            type="sklearn.ensemble.RandomForestClassifier",
            params=cfg.forest.sklearn_params(cfg.seed, int(np.sum(~test))),
            config=asdict(cfg.forest),
            features=sel.features,
            classes=[data.actions[c] for c in rf.classes_],
        )
    ).dump()
    importance_all = np.asarray(rf_all.feature_importances_)
    return Distilled(rf, flat, pred, test, fidelity, importance_all, section)
