"""The analysis folder and the files it serves from: the verified folder, the policy
network (checked against the manifest's sha256), the surrogate forest and the VIPER tree,
and the names (features, actions, groups), units and ranges of the manifest.

Everything here is read once, when the service starts, and never changes after.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from analyzer.artefacts import MODEL, REQUIRED, AnalysisFileError, AnalysisFolder, Manifest
from analyzer.forest import FlatForest, warm_up
from analyzer.rules import PhysicalScale, threshold_units
from infra.jsontypes import JsonValue, as_str
from recorder.qnet import MLP, PolicyNet, load_qnet


class AnalysisError(ValueError):
    """The analysis folder cannot be served; the message says what is wrong."""


def raw(manifest: Manifest, key: str, default: JsonValue = None) -> JsonValue:
    """A manifest section as ``manifest.json`` holds it (``default`` where it is absent),
    for ``GET /model``, which gives the nested sections with their keys in the file's
    order: the one place the service reads the manifest by string."""
    return manifest.raw.get(key, default)


@dataclass(frozen=True)
class Artefacts:
    """One analysis folder's files and names, checked before anything is served."""

    store: AnalysisFolder
    qnet: MLP
    """The network whose argmax the policy acts by (the scores SHAP explains)."""
    policy: PolicyNet
    forest: FlatForest
    """The surrogate forest, on the selected features."""
    viper: FlatForest | None
    """The VIPER tree (a one-tree forest), or None where the analysis has none."""
    base: np.ndarray
    """(A,) the SHAP base values of the analysis' baseline, per action [score]."""
    features: tuple[str, ...]
    feature_set: frozenset[str]
    actions: tuple[str, ...]
    selected: tuple[str, ...]
    """The features the forest and the VIPER tree read, in their column order."""
    sel_idx: list[int]
    """Each selected feature's index among :attr:`features`."""
    ranges: dict[str, tuple[float | None, float | None]]
    """The values a what-if state may take, per feature (None: unbounded) [unit]."""
    score_kind: str
    """``logit`` (PPO, A2C) or ``q`` (DQN, QR-DQN): what the action scores are."""
    groups: dict[str, list[str]]
    """The groups of features the SHAP stage explained as players (empty: none)."""
    extra_outputs: list[str]
    """The policy's recorded outputs besides the action scores, in recorded order."""

    @property
    def folder(self) -> Path:
        return self.store.folder

    @property
    def manifest(self) -> Manifest:
        return self.store.manifest

    @property
    def analysis_id(self) -> str:
        return self.manifest.analysis_id

    @property
    def model_sha256(self) -> str:
        return self.manifest.model_sha256

    @property
    def baseline_spec(self) -> str:
        """``--background`` as the analysis was given it (``sample:40``, ``kmeans:5``)."""
        return self.manifest.baseline.spec

    @property
    def input_paths(self) -> list[str]:
        """The MCAP files the analysis read, as given to ``shapdrive analyze``."""
        return [i.path for i in self.manifest.model.inputs]

    @property
    def vehicles_table(self) -> bool:
        """Whether the vehicles stage wrote its table (the recording names each row's car)."""
        v = self.manifest.model.vehicles
        return v is not None and v.table is not None

    def thresholds(self) -> tuple[dict[str, str], dict[str, PhysicalScale | None]]:
        """Each feature's threshold unit and the normalised features' physical scales
        (:func:`analyzer.rules.threshold_units`)."""
        return threshold_units(self.manifest.feature_specs)


def load_artefacts(folder: str | Path, *, verify: bool = True) -> Artefacts:
    """Open ``folder`` (its hashes checked unless ``verify`` is False: a compute process
    whose parent checked them), load the network and check its sha256, load the forests
    and compile their kernels. :class:`AnalysisError` names what is wrong."""
    try:
        store = AnalysisFolder(folder, require=REQUIRED)
        if verify:
            store.verify()
    except AnalysisFileError as e:
        raise AnalysisError(str(e)) from None
    m = store.manifest
    model = load_qnet(
        store.path(MODEL),
        inputs=len(m.features),
        outputs=len(m.actions),
        against=f"analysis {m.analysis_id}",
    )
    if model.sha256 != m.model_sha256:
        raise AnalysisError(
            f"{store.path(MODEL)} has sha256 {model.sha256[:12]}, "
            f"the manifest says {m.model_sha256[:12]}"
        )
    forest = store.read_forest()
    viper = store.read_viper()
    warm_up(forest)  # the kernels compiled, the forest's sweep index built
    features = m.features
    return Artefacts(
        store,
        model.qnet,
        model.policy,
        forest,
        viper,
        store.base_values(),
        features=features,
        feature_set=frozenset(features),
        actions=m.actions,
        selected=m.selected,
        sel_idx=[features.index(f) for f in m.selected],
        ranges=m.ranges,
        score_kind="logit" if m.score_label == "logit" else "q",
        groups=dict(m.shap.groups or {}),
        extra_outputs=[
            as_str(o["name"], "an output's name")
            for o in m.outputs
            if o["kind"] not in ("q", "logit")
        ],
    )


def class_positions(forest: FlatForest) -> Mapping[int, int]:
    """Action index -> its position among the forest's classes."""
    return {int(c): k for k, c in enumerate(np.asarray(forest.classes))}
