"""The faithfulness stage: does the explanation say what the network does? Deletion and
insertion AOPC for SHAP's order, random orders and the forest's importance order, and AIM,
AUM, PGI, PGU (:mod:`analyzer.faithfulness`), per step, into ``faithfulness.parquet`` and
``faithfulness.json``."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import pyarrow as pa

from analyzer import artefacts as art
from analyzer import faithfulness as fm
from analyzer.manifest_schema import Faithfulness as FaithfulnessModel
from analyzer.manifest_schema import FaithfulnessSection
from analyzer.pipeline.distill import Distilled
from analyzer.pipeline.ingest import Ingested
from analyzer.pipeline.shap import Shap
from analyzer.pipeline.stage import Run, stage
from infra.jsontypes import JsonObject


@dataclass(frozen=True)
class Faithfulness:
    curves: dict[str, dict[str, list[float]]]
    """The mean deletion and insertion curves of each order (Fig. 7)."""
    steps: int
    """Steps evaluated."""
    of: int
    """Steps in the analysis."""
    section: JsonObject


FAITH_BLOCK = 32
"""Steps whose coalitions go through the network in one call (about 275k rows for the
paper's network)."""

METRICS = (
    *(f"{kind}_aopc_{o}" for kind in ("deletion", "insertion") for o in fm.ORDERS),
    "aim",
    "aum",
    "pgi",
    "pgu",
)
"""The columns of ``faithfulness.parquet`` after drive, step and action."""


@stage("faithfulness")
def run(run: Run, data: Ingested, shap: Shap, forest: Distilled) -> Faithfulness:
    """Deletion and insertion AOPC for SHAP's order, random orders and the forest's
    importance order, and AIM, AUM, PGI, PGU (:mod:`analyzer.faithfulness`), on every
    step up to ``max_steps`` (a seeded sample beyond); ``faithfulness.parquet`` and
    ``.json`` (Fig. 7 is drawn by the figures stage from the curves)."""
    cfg = run.cfg
    fc = cfg.faithfulness
    m = len(data.features)
    bg = shap.background
    rng = np.random.default_rng([cfg.seed, 29])
    cap = _step_cap(fc, m, len(bg.states))
    pick = np.arange(len(shap.sample))  # the steps whose phi the SHAP stage kept
    if len(shap.sample) > cap:
        pick = np.sort(rng.choice(len(shap.sample), cap, replace=False))
    forest_order = fm.order_by(forest.importance_all)
    rows, sums = _evaluate(run, data, shap, pick, forest_order, rng)
    n, n_all = len(pick), len(data.x)
    art.write_parquet(pa.table(rows), run.folder / art.FAITHFULNESS)
    curves = {
        o: {kind: (sums[o][kind] / max(n, 1)).tolist() for kind in ("deletion", "insertion")}
        for o in fm.ORDERS
    }
    summary = {
        "steps_evaluated": n,
        "steps_total": n_all,
        "sampled": n < n_all,
        "selection": "every step"
        if n == n_all
        else f"a seeded sample of {n} steps (seed {cfg.seed}) of the {n_all}",
        "settings": asdict(fc) | {"k": max(0, min(fc.top_k, m // 2)), "step_cap": cap},
        "value_function": "v_a(S) = sum_b w_b Q_a(x_S, z_b) over the SHAP background "
        f"({len(bg.states)} rows), as for the SHAP values",
        "action": "the DQN's argmax action at each step",
        "forest_order": [data.features[j] for j in forest_order],
        "means": {
            k: fm.mean_se(np.asarray(v, dtype=np.float64))
            for k, v in rows.items()
            if k not in ("drive", "step", "action")
        },
        "curves": curves,
        "how_to_read": fm.HOW_TO_READ,
    }
    art.write_json(summary, run.folder / art.FAITHFULNESS_SUMMARY)
    record = FaithfulnessModel.model_validate({k: v for k, v in summary.items() if k != "curves"})
    return Faithfulness(curves, n, n_all, FaithfulnessSection(faithfulness=record).dump())


def _step_cap(fc: fm.FaithfulnessConfig, m: int, rows: int) -> int:
    """Steps evaluated at most: ``max_steps``, and fewer where a step's coalitions (2 (M + 1)
    per order, all distinct for a wide network) times the background rows would pass
    ``max_rows``."""
    per_step = int(min(2**m, 2 * (m + 1) * (2 + int(fc.random_orders)) + 2)) * rows
    return max(1, min(int(fc.max_steps), int(fc.max_rows) // per_step))


Sums = dict[str, dict[str, np.ndarray]]
"""Per order and kind (deletion, insertion): the summed ``(M + 1,)`` curve over the steps."""


def _evaluate(
    run: Run,
    data: Ingested,
    shap: Shap,
    pick: np.ndarray,
    forest_order: np.ndarray,
    rng: np.random.Generator,
) -> tuple[dict[str, list[object]], Sums]:
    """Every metric of the steps ``shap.sample[pick]``, in blocks of :data:`FAITH_BLOCK`:
    the table's columns, and the summed curves of each order."""
    fc, m = run.cfg.faithfulness, len(data.features)
    steps = shap.sample[pick]
    bg = shap.background
    weights = np.asarray(bg.weights if bg.weights is not None else np.ones(len(bg.states)))
    std = data.x.std(axis=0)
    q = fm.mlp(data.qnet.linears(), data.qnet.activation)
    rows: dict[str, list[object]] = {k: [] for k in ("drive", "step", "action", *METRICS)}
    sums: Sums = {o: {"deletion": np.zeros(m + 1), "insertion": np.zeros(m + 1)} for o in fm.ORDERS}
    drives, step_ids = data.ds.steps.column("drive"), data.ds.steps.column("step")
    for start in range(0, len(steps), FAITH_BLOCK):
        idx = steps[start : start + FAITH_BLOCK]
        acts = [int(np.argmax(data.q[s])) for s in idx]
        phis = np.stack([shap.values[r, a] for r, a in zip(pick[start:], acts, strict=False)])
        orders: list[dict[str, np.ndarray | list[np.ndarray]]] = [
            {
                "shap": fm.order_by(np.abs(phi)),
                "random": [rng.permutation(m) for _ in range(fc.random_orders)],
                "forest": forest_order,
            }
            for phi in phis
        ]
        results = fm.block_faithfulness(
            q, data.x[idx], phis, acts, orders, bg.states, weights, std, fc, rng
        )
        for step, a, r in zip(idx, acts, results, strict=True):
            rows["drive"].append(drives[int(step)].as_py())
            rows["step"].append(int(step_ids[int(step)].as_py()))
            rows["action"].append(data.actions[a])
            for o in fm.ORDERS:
                for kind in ("deletion", "insertion"):
                    rows[f"{kind}_aopc_{o}"].append(r.aopc(kind, o))
                sums[o]["deletion"] += r.deletion[o][0] - r.deletion[o]
                sums[o]["insertion"] += r.insertion[o] - r.insertion[o][0]
            for k, v in (("aim", r.aim), ("aum", r.aum), ("pgi", r.pgi), ("pgu", r.pgu)):
                rows[k].append(v)
        run.report("faithfulness", min(start + FAITH_BLOCK, len(steps)), len(steps))
    return rows, sums
