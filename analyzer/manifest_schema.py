"""``manifest.json`` as typed models: the contract between the stages that write it and the
readers (the service, ``compare``, ``why``, the timelines, the page).

One model per section (``<Stage>Section``, holding the stages' records of
:mod:`analyzer.manifest_sections`), filled by the stage that owns it and dumped
(:meth:`Section.dump`); :class:`Manifest` is the whole file, validated when the sections
are merged (:func:`analyzer.pipeline.manifest.build`), with no key outside it
(``extra="forbid"``). Field descriptions give each number's meaning and unit; they are the
manual's reference page and the published JSON Schema (:mod:`analyzer.manifest_reference`).

:func:`load_manifest` opens a manifest of any version shipped, migrated first
(:mod:`analyzer.manifest_migrations`); keys added within version 2 (``network``,
``outputs``, ``recorded_ranges``, later stages' sections) are optional, read with the
defaults the readers always assumed (a DQN's ``q_*`` outputs, ...).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Literal

from analyzer.manifest_migrations import (
    MIGRATIONS as MIGRATIONS,
)
from analyzer.manifest_migrations import SCHEMA_VERSION as CURRENT
from analyzer.manifest_migrations import (
    UnknownVersion as UnknownVersion,
)
from analyzer.manifest_migrations import (
    migrate as migrate,
)
from analyzer.manifest_migrations import (
    migrate_v1 as migrate_v1,
)
from analyzer.manifest_sections import SHAP_METHODS as SHAP_METHODS
from analyzer.manifest_sections import Baseline as Baseline
from analyzer.manifest_sections import Calibration as Calibration
from analyzer.manifest_sections import Executor as Executor
from analyzer.manifest_sections import Faithfulness as Faithfulness
from analyzer.manifest_sections import FeatureSpecModel as FeatureSpecModel
from analyzer.manifest_sections import Fidelity as Fidelity
from analyzer.manifest_sections import FigureSample as FigureSample
from analyzer.manifest_sections import Forest as Forest
from analyzer.manifest_sections import InputFile as InputFile
from analyzer.manifest_sections import JsonDict as JsonDict
from analyzer.manifest_sections import Network as Network
from analyzer.manifest_sections import Num as Num
from analyzer.manifest_sections import OpenSection as OpenSection
from analyzer.manifest_sections import OutcomeImportance as OutcomeImportance
from analyzer.manifest_sections import Outcomes as Outcomes
from analyzer.manifest_sections import Output as Output
from analyzer.manifest_sections import Sampling as Sampling
from analyzer.manifest_sections import SceneShap as SceneShap
from analyzer.manifest_sections import Section as Section
from analyzer.manifest_sections import Selection as Selection
from analyzer.manifest_sections import Shap as Shap
from analyzer.manifest_sections import ShapMethod as ShapMethod
from analyzer.manifest_sections import Tables as Tables
from analyzer.manifest_sections import Timelines as Timelines
from analyzer.manifest_sections import ValueShap as ValueShap
from analyzer.manifest_sections import Vehicles as Vehicles
from analyzer.manifest_sections import _f as _f
from infra.jsontypes import JsonMapping, JsonObject

SCHEMA_VERSION = CURRENT
"""The manifest version these models describe: ``analysis_version`` of a current analysis
(:data:`analyzer.artefacts.ANALYSIS_VERSION`, which also enters the analysis id)."""


# -- the whole manifest --------------------------------------------------------------------


class AnalysisKeys(Section):
    """What belongs to the whole analysis (:func:`analyzer.pipeline.manifest.build`)."""

    analysis_version: Literal["2"] = _f("The manifest's version (enters the analysis id).")
    analysis_id: str = _f("A content id: sha256 of the model, inputs and settings, 16 hex.")
    seed: int = _f("--seed: seeds every random choice of the analysis.")
    flags: list[str] = _f("The analyze flags that remake it (for error messages).", default=[])
    warnings: list[str] = _f("Warnings the stages gave.", default=[])
    timings: dict[str, Num] = _f("Seconds each stage took, by <stage>_s [s].", default={})
    package_versions: dict[str, str] = _f("Versions of the packages that computed it.")
    artefacts: dict[str, str] = _f("sha256 of every hashed file, by relative path.")


class IngestSection(Section):
    """The ingest stage's keys (:mod:`analyzer.pipeline.ingest`): the inputs, the model and
    the scenario."""

    inputs: list[InputFile] = _f("The MCAP files read.")
    model_sha256: str = _f("sha256 of model.zip, the recording's attached model.")
    network: Network | None = _f("The policy's network (absent: a DQN's).", default=None)
    outputs: list[Output] | None = _f(
        "The policy's recorded outputs (absent: a DQN's q_<Action>).", default=None
    )
    env_id: str = _f("The gymnasium env id the drives were recorded on.")
    env_config: JsonDict = _f("The env's config as recorded.")
    observation: JsonDict | None = _f("The observation's layout as recorded.", default=None)
    step_seconds: Num | None = _f("Seconds between two steps [s].", default=None)
    features: list[str] = _f("The features, in observation order.")
    feature_specs: list[FeatureSpecModel] = _f("Each feature's unit, range and meaning.")
    groups: dict[str, list[str]] | None = _f("The recording's groups of features.", default=None)
    vehicle_rows: list[str] | None = _f(
        "Observation rows whose vehicle each step names (schema 4 on).", default=None
    )
    actions: list[str] = _f("The actions, in the network's output order.")
    reward_terms: list[str] | None = _f("The reward's named terms.", default=None)
    steps: int = _f("Steps analysed.")
    drives: int = _f("Drives analysed.")
    example_drive: str | None = _f("The first drive (examples), null without steps.", default=None)
    example_state: dict[str, Num] = _f("The state Fig. 6 follows and examples show [unit].")
    recorded_ranges: dict[str, tuple[Num, Num]] | None = _f(
        "Each feature's (min, max) over the recorded steps [unit].", default=None
    )


class ShapSection(Section):
    """The SHAP stage's keys (:mod:`analyzer.pipeline.shap`)."""

    baseline: Baseline = _f("The SHAP background.")
    shap: Shap = _f("The Shapley values of the action scores.")
    figure_sample: FigureSample | None = _f("The steps the figures draw.", default=None)
    executor: Executor | None = _f("Where the SHAP values were computed.", default=None)


class ValueShapSection(Section):
    """The value stage's key (:mod:`analyzer.pipeline.value_shap`)."""

    value_shap: ValueShap | None = _f("PPO, A2C: SHAP of the critic's V(s).", default=None)


class OutcomesSection(Section):
    """The outcomes stage's key (:mod:`analyzer.pipeline.outcomes`)."""

    outcomes: Outcomes | None = _f("Replays and branches (absent: --outcomes none).", default=None)


class OutcomeImportanceSection(Section):
    """The outcome importance stage's key (:mod:`analyzer.pipeline.outcome_importance`)."""

    outcome_importance: OutcomeImportance | None = _f(
        "Global outcome Shapley values (absent: --outcome-importance 0).", default=None
    )


class SelectionSection(Section):
    """The selection stage's keys (:mod:`analyzer.pipeline.selection`)."""

    importance: dict[str, dict[str, Num]] = _f("Mean |phi| per action and feature [Q].")
    selection: Selection = _f("The features selected for the forest.")


class DistillSection(Section):
    """The distillation stage's key (:mod:`analyzer.pipeline.distill`)."""

    forest: Forest = _f("The surrogate random forest.")


class FaithfulnessSection(Section):
    """The faithfulness stage's key (:mod:`analyzer.pipeline.faithfulness`)."""

    faithfulness: Faithfulness | None = _f(
        "Does the explanation say what the net does?", default=None
    )


class FidelitySection(Section):
    """The fidelity stage's key (:mod:`analyzer.pipeline.fidelity`)."""

    fidelity: Fidelity = _f("How well the surrogates imitate the DQN (also fidelity.json).")


class TablesSection(Section):
    """The tables stage's key (:mod:`analyzer.pipeline.tables`)."""

    tables: Tables | None = _f("What each table is called in the folder.", default=None)


class VehiclesSection(Section):
    """The vehicles stage's key (:mod:`analyzer.pipeline.vehicles`)."""

    vehicles: Vehicles | None = _f("SHAP per vehicle (recordings that name them).", default=None)


class SceneShapSection(Section):
    """The scene game stage's key (:mod:`analyzer.pipeline.scene_shap`)."""

    scene_shap: SceneShap | None = _f("Cars' values by removal (absent: none).", default=None)


class TimelinesSection(Section):
    """The timelines stage's key (:mod:`analyzer.pipeline.timelines`)."""

    timelines: Timelines | None = _f("The Rerun timelines.", default=None)


class Manifest(
    TimelinesSection,
    SceneShapSection,
    VehiclesSection,
    TablesSection,
    FidelitySection,
    FaithfulnessSection,
    DistillSection,
    SelectionSection,
    OutcomeImportanceSection,
    OutcomesSection,
    ValueShapSection,
    ShapSection,
    IngestSection,
    AnalysisKeys,
):
    """``manifest.json``: the analysis' own keys, then each stage's section (a model a
    stage, named ``<Stage>Section``, which the stage writes through :meth:`Section.dump`)."""


SECTIONS: tuple[type[Section], ...] = (
    AnalysisKeys,
    IngestSection,
    ShapSection,
    ValueShapSection,
    OutcomesSection,
    OutcomeImportanceSection,
    SelectionSection,
    DistillSection,
    FaithfulnessSection,
    FidelitySection,
    TablesSection,
    VehiclesSection,
    SceneShapSection,
    TimelinesSection,
)
"""The manifest's sections in the order the stages write them (:class:`Manifest`'s bases)."""


def load_manifest(source: Path | str | JsonMapping) -> Manifest:
    """A manifest (its file, or its parsed JSON) as a :class:`Manifest`, migrated from the
    version it was written in; ``pydantic.ValidationError`` names a key that is wrong,
    :class:`UnknownVersion` a version that is. An analysis folder's is read through
    :class:`analyzer.artefacts.AnalysisFolder`, the folder's one reader."""
    raw = source if isinstance(source, Mapping) else json.loads(Path(source).read_text())
    return Manifest.model_validate(migrate(raw))


def json_schema() -> JsonObject:
    """The published JSON Schema of ``manifest.json`` (docs/reference/manifest.schema.json)."""
    schema = Manifest.model_json_schema()
    schema["$id"] = "https://shapdrive.example/reference/manifest.schema.json"
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    return schema
