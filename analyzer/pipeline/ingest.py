"""Stage 1, ingest: the recorded drives, their names, and the attached model, checked to
reproduce the recorded Q-values. Its section names the inputs and the scenario (features,
units, ranges, groups, actions) that every later stage and the service read as data."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from analyzer import artefacts as art
from analyzer.ingest import Dataset, load
from analyzer.manifest_schema import FeatureSpecModel, IngestSection, InputFile, Network, Output
from analyzer.pipeline.stage import Run, stage
from infra.jsontypes import JsonObject
from recorder.qnet import MLP, load_qnet
from recorder.scenario import ScenarioSpec, check_classes
from recorder.schema import output_fields

MAX_Q_DRIFT = 1e-4
"""The attached model must reproduce every recorded Q-value to this (float32 rounding)."""


@dataclass(frozen=True)
class Ingested:
    """The recorded steps, their scenario, and the attached model that explains them."""

    ds: Dataset
    model_path: Path
    """The model, copied into the analysis folder."""
    qnet: MLP
    """The action scores' network: Q-values, or the actor's logits."""
    value_net: MLP | None
    """The critic's ``V(s)`` (PPO, A2C), else None."""
    x: np.ndarray
    """``(n, M)`` float64: the recorded states."""
    q: np.ndarray
    """``(n, A)`` float64: the model's Q-values of them."""
    q_drift: float
    """The largest ``|Q - recorded Q|``."""
    example_state: dict[str, float]
    """The state Fig. 6 follows and the service's examples show (:func:`example_state`)."""
    section: JsonObject

    @property
    def spec(self) -> ScenarioSpec:
        """The recording's scenario: names, units, ranges, groups, env id and config."""
        return scenario_of(self.ds)

    @property
    def features(self) -> tuple[str, ...]:
        return self.ds.features

    @property
    def actions(self) -> tuple[str, ...]:
        return self.ds.actions


@stage("ingest")
def run(run: Run) -> Ingested:
    """Load the drives (:func:`analyzer.ingest.load`) and check that the attached model,
    loaded with the recording's sizes, reproduces the recorded Q-values."""
    cfg = run.cfg
    ds = load(cfg.inputs, workers=cfg.workers, file_map=run.ray.file_map if run.ray else None)
    check_classes(ds.env_config, cfg.allow_class)  # now, not after SHAP: later stages make envs
    run.warnings.extend(ds.warnings)
    model_path = run.folder / art.MODEL
    model_path.write_bytes(ds.model)
    model = load_qnet(
        model_path,
        inputs=len(ds.features),
        outputs=len(ds.actions),
        against=f"the recording ({scenario_of(ds).env_id})",
    )
    if model.sha256 != ds.model_sha256:
        raise ValueError("the attached model's sha256 does not match the recording")
    x = ds.states()
    # every recorded output (the scores first, then V(s), probabilities, quantile spreads)
    ours = model.policy.recorded(x.astype(np.float32)).astype(np.float64)
    recorded = np.column_stack(
        [ds.steps.column(name).to_numpy().astype(np.float64) for name in output_fields(ds.outputs)]
    )
    q = ours[:, : len(ds.actions)]
    drift = float(np.max(np.abs(ours - recorded), initial=0.0))
    if drift > MAX_Q_DRIFT:
        raise ValueError(
            f"the attached model does not reproduce the recorded outputs (max "
            f"difference {drift:.2e}); the recording or the model is damaged"
        )
    example = example_state(ds, x, cfg.instance)
    network = Network(
        algo=model.policy.algo, sizes=list(model.qnet.sizes), activation=model.qnet.activation
    )
    section = _section(ds, x, example, network)
    return Ingested(ds, model_path, model.qnet, model.policy.value, x, q, drift, example, section)


def _section(ds: Dataset, x: np.ndarray, example: dict[str, float], network: Network) -> JsonObject:
    spec = scenario_of(ds)
    return IngestSection(
        inputs=[
            InputFile(
                path=str(s.path),
                sha256=s.sha256,
                steps=s.steps,
                drives=s.drives,
                status=s.status,
                recovered=s.recovered,
            )
            for s in ds.sources
        ],
        model_sha256=ds.model_sha256,
        network=network,
        outputs=[Output.model_validate(o) for o in ds.outputs],
        env_id=spec.env_id,
        env_config=ds.env_config,
        observation=spec.observation,
        step_seconds=spec.dt,
        features=list(ds.features),
        feature_specs=[FeatureSpecModel.model_validate(f.to_dict()) for f in spec.features],
        groups=spec.groups,
        vehicle_rows=list(spec.vehicle_rows),
        actions=list(ds.actions),
        reward_terms=list(spec.reward_terms),
        steps=len(x),
        drives=len(np.unique(ds.steps.column("drive").to_numpy(zero_copy_only=False))),
        example_drive=str(ds.steps.column("drive")[0].as_py()) if len(x) else None,
        example_state=example,
        recorded_ranges=art.recorded_ranges(ds.features, x),
    ).dump()


def scenario_of(ds: Dataset) -> ScenarioSpec:
    """The dataset's scenario; every recording :func:`analyzer.ingest.load` reads names one."""
    if ds.spec is None:
        raise ValueError("the recording names no scenario (its metadata has no spec)")
    return ds.spec


def example_state(ds: Dataset, x: np.ndarray, instance: Mapping[str, float]) -> dict[str, float]:
    """The state Fig. 6 follows and the service's examples show: ``instance`` (the
    paper's, :data:`analyzer.pipeline.config.PAPER_INSTANCE`) if the analysis has every
    feature it names, each within its range, with the other features at their median
    recorded value; else the median recorded state."""
    median = {f: float(v) for f, v in zip(ds.features, np.median(x, axis=0), strict=True)}
    ranges = {f.name: (f.low, f.high) for f in scenario_of(ds).features}

    def fits(f: str, v: float) -> bool:
        lo, hi = ranges.get(f, (None, None))
        return f in median and (lo is None or lo <= v) and (hi is None or v <= hi)

    if instance and all(fits(f, float(v)) for f, v in instance.items()):
        return {**median, **{f: float(v) for f, v in instance.items()}}
    return median
