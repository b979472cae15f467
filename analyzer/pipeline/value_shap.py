"""The value stage: Shapley values of the critic's ``V(s)`` at every step, for a PPO or A2C
policy (a DQN's has no critic: the stage writes nothing).

The actor's logits are explained by the SHAP stage, as a DQN's Q-values; the critic is a
second network from the same state, so it is explained the same way (the same method,
background, groups, seed and stopping rule, its tolerance a share of V's range) by its own
explainer. ``V(s)`` says what the policy expects of the state, so its values answer "what
made this state look dangerous", beside the logits' "what made it brake".

Writes ``value_shap.parquet`` (drive, step, value, value_base, ``value_shap_<feature>``,
``value_shap_se_<feature>`` where sampled, ``value_group_shap_<group>`` where the features
form groups) and the manifest's ``value_shap``. Runs on this machine's threads, also under
``--executor ray`` (it is one output, against the SHAP stage's A).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from analyzer import artefacts as art
from analyzer import columns
from analyzer.explainer import Explainer, ExplainerSettings
from analyzer.manifest_schema import ValueShap as ValueShapModel
from analyzer.manifest_schema import ValueShapSection
from analyzer.pipeline.ingest import Ingested
from analyzer.pipeline.shap import BATCH_STEPS, Shap, target_se
from analyzer.pipeline.stage import Run, stage
from infra.jsontypes import JsonObject


@dataclass(frozen=True)
class ValueShap:
    importance: dict[str, float]
    """Mean |phi| of V(s) per feature, over every step."""
    section: JsonObject


@stage("value_shap")
def run(run: Run, data: Ingested, values: Shap) -> ValueShap | None:
    if data.value_net is None:
        return None
    cfg, net = run.cfg, data.value_net
    n, features = len(data.x), list(data.features)
    value = net.outputs(data.x.astype(np.float32)).astype(np.float64)[:, 0]
    v_range = float(value.max() - value.min()) if n else 0.0
    settings: ExplainerSettings = {
        **values.settings,
        "tolerance": target_se(cfg, v_range),
        "activation": net.activation,
    }
    bg = values.background
    explainer = Explainer(net.linears(), bg.states, bg.weights, **settings)
    groups = list(values.groups)
    sink = art.TableSink(run.folder, art.VALUE_SHAP, n)
    steps = data.ds.steps
    total = np.zeros(len(features))
    residual = 0.0
    for a in range(0, n, BATCH_STEPS):
        b = min(a + BATCH_STEPS, n)
        e = explainer.explain(data.x[a:b], workers=cfg.workers)
        phi = e.values[:, 0, :]
        residual = max(residual, float(np.max(np.abs(e.base[0] + phi.sum(1) - e.output[:, 0]))))
        total += np.abs(phi).sum(0)
        cols: JsonObject = {
            "drive": steps.column("drive").slice(a, b - a),
            "step": steps.column("step").slice(a, b - a),
            "value": pa.array(e.output[:, 0].astype(np.float64)),
            "value_base": pa.array(np.full(b - a, float(e.base[0]))),
        }
        for j, f in enumerate(features):
            cols[columns.value_shap_column(f)] = pa.array(phi[:, j])
        if e.se is not None:
            for j, f in enumerate(features):
                cols[columns.value_shap_se_column(f)] = pa.array(e.se[:, 0, j])
        if e.group_values is not None:
            for g, name in enumerate(groups):
                cols[columns.value_group_shap_column(name)] = pa.array(e.group_values[:, 0, g])
        sink.write(pa.table(cols))
        run.report("value shap", b, n)
    sink.close()
    importance = dict(zip(features, (total / max(n, 1)).tolist(), strict=True))
    return ValueShap(
        importance,
        ValueShapSection(
            value_shap=ValueShapModel(
                description="Shapley values of the critic's V(s) at every step, with the "
                "SHAP stage's method, background, groups and seed",
                table=sink.relative,
                method=values.method,
                tolerance_abs=settings["tolerance"],
                value_range=v_range,
                max_efficiency_residual=residual,
                mean_abs_shap=importance,
            )
        ).dump(),
    )
