"""Distil the DQN into a random forest on the selected features D* (Sec. IV-C), and say
how faithful the forest is.

- **Open loop**: train on some drives, test on the others (split by drive, not by step,
  so that a test state never has its neighbour in training). Accuracy, per-class
  precision and recall, and the confusion matrix, for the forest on D* and for a forest
  on all features, which shows what the selection cost.
- **Closed loop**: the forest drives seeded episodes in the recorded env config, beside
  the DQN on the same seeds. Agreement is measured along the forest's own trajectory:
  at each state the forest visits, would the DQN have chosen the same action?
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from infra.executors import Executor
from infra.flags import NO_FLAG, flag
from infra.jsontypes import JsonMapping, JsonObject, JsonValue

if TYPE_CHECKING:
    from sklearn.ensemble import RandomForestClassifier


@dataclass(frozen=True)
class ForestConfig:
    """The surrogate forest. Not in the paper, which gives no hyperparameters."""

    n_estimators: int = field(default=100, metadata=flag("--trees"))
    """Trees in the forest; 100 is scikit-learn's default."""
    max_depth: int = 8
    """The trees' depth at most: deep enough to imitate the DQN (see fidelity.json),
    shallow enough that a path is a readable rule of at most 8 tests."""
    min_samples_leaf: int = field(default=3, metadata=NO_FLAG)
    """No leaf rests on one or two steps."""
    max_features: float | None = field(default=None, metadata=NO_FLAG)
    """All D* features at every split: with 3 features, sqrt would leave one, at random."""
    test_size: float = field(default=0.25, metadata=NO_FLAG)
    """Share of drives held out for the open-loop test."""
    max_samples: int | None = field(default=100_000, metadata=NO_FLAG)
    """Rows in each tree's bootstrap sample at most (scikit-learn's default draws as many
    as there are training rows): below it nothing changes, above it the fit stops growing
    with the steps (a million steps would take minutes, for no measurable accuracy)."""

    def sklearn_params(self, seed: int, rows: int | None = None) -> JsonObject:
        """The forest's parameters for ``rows`` training rows."""
        cap = self.max_samples
        return {
            "n_estimators": self.n_estimators,
            "max_depth": self.max_depth,
            "min_samples_leaf": self.min_samples_leaf,
            "max_features": self.max_features,
            "bootstrap": True,
            "criterion": "gini",
            "random_state": seed,
            "max_samples": cap if cap is not None and rows is not None and rows > cap else None,
            "n_jobs": 1,
        }


def split_by_drive(drives: np.ndarray, test_size: float, seed: int) -> np.ndarray:
    """Boolean mask of test rows: whole drives, chosen with ``seed``."""
    unique = np.unique(drives)
    if len(unique) < 2:
        raise ValueError(
            f"the open-loop test needs at least 2 drives, got {len(unique)}; record more"
        )
    rng = np.random.default_rng([seed, 11])
    n_test = min(len(unique) - 1, max(1, round(test_size * len(unique))))
    test = set(rng.choice(unique, size=n_test, replace=False).tolist())
    return np.array([d in test for d in drives])


def fit_forest(
    x: np.ndarray, y: np.ndarray, cfg: ForestConfig, seed: int, threads: int = 1
) -> RandomForestClassifier:
    """Fit on ``threads`` threads: each tree draws its own seed first, so the trees are
    the same whatever the threads; the saved forest says ``n_jobs=1``."""
    from sklearn.ensemble import RandomForestClassifier  # slow to import: only to fit

    params = cfg.sklearn_params(seed, len(x)) | {"n_jobs": max(1, threads)}
    return RandomForestClassifier(**params).fit(x, y).set_params(n_jobs=1)


def open_loop(y_true: np.ndarray, y_pred: np.ndarray, actions: Sequence[str]) -> JsonObject:
    """Accuracy, per-class precision and recall, confusion matrix (rows: the DQN)."""
    from sklearn.metrics import (  # slow to import: only where the forest is scored
        confusion_matrix,
        precision_recall_fscore_support,
    )

    labels = list(range(len(actions)))
    p, r, _, support = precision_recall_fscore_support(
        y_true, y_pred, labels=labels, zero_division=0
    )
    return {
        "accuracy": float(np.mean(y_true == y_pred)) if len(y_true) else None,
        "n": len(y_true),
        "precision": {a: float(v) for a, v in zip(actions, p, strict=True)},
        "recall": {a: float(v) for a, v in zip(actions, r, strict=True)},
        "support": {a: int(v) for a, v in zip(actions, support, strict=True)},
        "confusion": confusion_matrix(y_true, y_pred, labels=labels).tolist(),
        "confusion_axes": "rows: the DQN's action; columns: the forest's",
    }


class ForestPolicy:
    """The forest drives; it also reports the DQN's Q-values at each state it visits, so
    that :mod:`recorder.evaluate` can measure agreement along the forest's trajectory."""

    name = "surrogate"

    def __init__(self, forest_npz: str, model_zip: str, columns: Sequence[int]) -> None:
        from analyzer.forest import FlatForest  # its numba kernels are slow to import
        from recorder.qnet import load_qnet  # slow to import, likewise

        self.forest = FlatForest.load_npz(forest_npz)
        self.qnet = load_qnet(model_zip).qnet
        self.columns = list(columns)
        self.classes = np.asarray(self.forest.classes)

    def reset(self, env: object, seed: int) -> None:
        pass

    def act(self, obs: np.ndarray) -> tuple[int, np.ndarray]:
        flat = np.asarray(obs, dtype=np.float32).reshape(-1)
        x = flat.astype(np.float64)[self.columns]
        action = int(self.classes[int(self.forest.predict(x[None, :])[0])])
        return action, self.qnet.outputs(flat)


DRIVING_KEYS = (
    "episodes",
    "collision_rate",
    "collisions",
    "mean_return",
    "mean_return_by_reward",
    "mean_speed",
    "gap_p5",
    "gap_median",
    "thw_p5",
    "thw_median",
    "action_share",
    "agreement",
)
"""The evaluation figures kept for each closed-loop driver (see :mod:`recorder.evaluate`)."""


def driving_figures(summary: Mapping[str, object]) -> JsonObject:
    """The :data:`DRIVING_KEYS` of one driver's evaluation summary
    (:func:`recorder.evaluate.summarise`), as JSON."""
    return {k: _figure(summary[k], k) for k in DRIVING_KEYS}


def _figure(value: object, key: str) -> JsonValue:
    """One figure of a summary: a number, null, or numbers by name (``action_share``)."""
    if isinstance(value, dict):
        return {**value}
    if value is None or isinstance(value, bool | int | float | str):
        return value
    if isinstance(value, np.generic):  # a numpy scalar, as JSON writes it
        return value.item()
    raise TypeError(f"{key}: a {type(value).__name__} is not a driving figure")


def closed_loop(
    forest_npz: Path,
    model_zip: Path,
    columns: Sequence[int],
    env_id: str,
    env_config: JsonMapping,
    episodes: int,
    seed: int,
    workers: int,
    progress: Callable[[int], None] | None = None,
    executor: Executor | None = None,
    allow_classes: tuple[str, ...] = (),
) -> JsonObject:
    """The forest and the DQN on the same seeded episodes (:func:`recorder.evaluate`), on
    ``executor`` (default: ``workers`` local processes); ``progress(1)`` each episode;
    ``allow_classes``: see :func:`recorder.scenario.make_env`."""
    # the env stack is slow to import: only where the forest drives
    from recorder.evaluate import EvalConfig, config_record, evaluate_policy, summarise

    cfg = EvalConfig(
        episodes=episodes,
        seed=seed,
        workers=workers,
        env_config=dict(env_config),
        env_id=env_id,
        allow_class=tuple(allow_classes),
    )
    factory = partial(ForestPolicy, str(forest_npz), str(model_zip), tuple(columns))
    forest = summarise(evaluate_policy(factory, cfg, progress=progress, executor=executor))
    dqn = summarise(evaluate_policy(str(model_zip), cfg, progress=progress, executor=executor))
    return {
        "episodes": episodes,
        "seed": seed,
        "surrogate": driving_figures(forest),
        "dqn": driving_figures(dqn),
        "agreement": forest["agreement"],
        "config": config_record(cfg) | {"env_config": dict(env_config)},
    }
