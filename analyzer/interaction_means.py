"""Mean |interaction index| per action over the figure sample (the rows Fig. 5 draws):
what ``GET /summary`` shows of ``interactions.parquet``. Reading that table takes seconds
at millions of steps (one row per step and action), so the step store computes these
means once when it is built (:mod:`analyzer.step_store`), and the service reads them from
there.
"""

from __future__ import annotations

import numpy as np

from analyzer import artefacts as art
from analyzer import manifest_schema as ms
from analyzer.columns import interaction_column
from infra.jsontypes import JsonMapping, JsonObject
from infra.seeding import FIGURE_STREAM, sample_rows


def figure_rows(manifest: ms.Manifest | JsonMapping) -> np.ndarray:
    """The steps-table rows the analysis' figures drew (Fig. 4, 5), as its manifest's
    ``figure_sample`` says: every step, or the SHAP stage's seeded sample of them (the
    typed manifest, or its JSON)."""
    m = manifest if isinstance(manifest, ms.Manifest) else ms.load_manifest(manifest)
    drawn = m.figure_sample
    of, steps = (m.steps, m.steps) if drawn is None else (drawn.of, drawn.steps)
    return sample_rows(of, steps, m.seed, FIGURE_STREAM)


def interaction_means(
    folder: art.AnalysisFolder, rows: np.ndarray, steps: np.ndarray
) -> JsonObject | None:
    """Mean |interaction| per action over ``rows`` (``steps``: the steps table's step
    column, to check the order), from ``interactions.parquet`` read a row group at a time
    (one row per step and action, in the steps' order); None where the analysis has no
    interactions (sampled values without groups)."""
    m = folder.manifest
    kind = m.shap.interaction_players
    if kind is None or not folder.has(art.INTERACTIONS) or not len(rows):
        return None
    actions = list(m.actions)
    names = list(m.features) if kind == "features" else list(m.shap.groups)
    cols = [interaction_column(i, j) for i in names for j in names]
    n_act = len(actions)
    want = (rows[:, None] * n_act + np.arange(n_act)).ravel()  # sorted: rows are
    sums = np.zeros((n_act, len(cols)))
    start = 0
    for batch in folder.iter_table(art.INTERACTIONS, ["step", art.EXPLAINED_ACTION, *cols]):
        end = start + batch.num_rows
        lo, hi = np.searchsorted(want, [start, end])
        take = want[lo:hi]
        if len(take):
            sub = batch.take(take - start)
            acts = np.asarray(actions)[take % n_act]
            if not (
                (sub.column("step").to_numpy() == steps[take // n_act]).all()
                and (np.asarray(sub.column(art.EXPLAINED_ACTION).to_pylist()) == acts).all()
            ):
                raise ValueError(f"{art.INTERACTIONS} is not in the steps' order")
            vals = np.abs(np.column_stack([sub.column(c).to_numpy() for c in cols]))
            for k in range(n_act):
                sums[k] += vals[take % n_act == k].sum(axis=0)
        start = end
    k = len(names)
    means = (sums / len(rows)).reshape(n_act, k, k)
    return {
        "players": kind,
        "names": [*names],
        "means": [[list(row) for row in a] for a in means.tolist()],
    }
