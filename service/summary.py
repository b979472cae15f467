"""The whole analysis at a glance, as ``GET /summary``, ``GET /dependence/{feature}`` and
``GET /drives`` serve it: made once when the analysis loads, so that every answer is a
lookup whose size does not grow with the steps.

- **importance**: ``importance.parquet`` as it is (mean |SHAP| over every step);
- **interactions**: mean |interaction(i, j)| per action over the figure sample (the rows
  Fig. 5 draws, :meth:`analyzer.artefacts.AnalysisFolder.figure_rows`: every step up to
  20,000, a seeded sample beyond), read from ``interactions.parquet`` a row group at a
  time; the strongest partner of each feature (Fig. 5's colour, as
  :func:`analyzer.figures.strongest_interaction` picks it) comes from these means;
- **dependence**: the figure sample's values and SHAP values, at most
  :data:`MAX_POINTS` of them a request (a seeded order, so that fewer points are the first
  of more);
- **fidelity** (``fidelity.json``) and **faithfulness** (``faithfulness.json``): their
  figures as the files hold them;
- **drives**: one row per drive (steps, collision, return, agreement), sorted by id: the
  step store's mapped drives table (:mod:`analyzer.step_store`), which ``GET /drives``
  pages;
- **model**: ``GET /model``, the manifest's sections as the analyzer wrote them.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import pyarrow as pa

from analyzer import artefacts as art
from analyzer import manifest_schema as ms
from analyzer.interaction_means import figure_rows
from analyzer.step_store import bisect_ids
from infra.ids import validate_id
from infra.jsontypes import JsonMapping, JsonObject, JsonValue, as_list, as_object
from service.artefacts import Artefacts, raw
from service.catalogue import DriveCatalogue

if TYPE_CHECKING:
    from collections.abc import Sequence

DEFAULT_POINTS = 2000
"""Points a dependence answer holds unless asked for fewer or more."""
MAX_POINTS = 5000
"""The most points one dependence answer holds (the figure sample may hold 20,000)."""
DRIVES_PAGE = 1000
"""Drives a ``GET /drives`` page holds unless asked for fewer or more."""
MAX_DRIVES_PAGE = 10_000
"""The most drives one ``GET /drives`` page holds."""
GATHER_ROWS = 500
"""Rows a dependence answer reads between two :meth:`DriveCatalogue.trim` calls: at 10M steps
each random row maps about 1.4 MB of the store, so 5,000 at once would map 1.4 GB."""
CLOSED_LOOP_FIELDS = ("agreement", "collision_rate", "collisions", "mean_return", "mean_speed")


def finite(v: object) -> object:
    """``v`` made JSON-safe: a float that is not a number or infinite becomes None."""
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: finite(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [finite(x) for x in v]
    return v


@dataclass(frozen=True)
class Overview:
    """The whole analysis at a glance, made once as it loads (:func:`load`)."""

    summary: JsonObject
    """``GET /summary``'s answer."""
    rows: np.ndarray
    """The figure sample's rows of the steps table, in the seeded order points are served."""
    strongest: dict[tuple[int, int], int | None]
    """(action, feature) -> the feature that interacts with it most, None if none does."""
    drives: pa.Table
    """``GET /drives``' rows, sorted by id: a pyarrow table of :data:`DRIVE_FIELDS`."""
    collision: np.ndarray
    """Each drive's collision (bool), in the order of :attr:`drives`."""
    model: JsonObject
    """``GET /model``'s answer (:func:`model_summary`)."""

    def position(self, drive: str) -> int:
        """Where ``drive`` is or would be among the sorted ids (a bisection)."""
        return bisect_ids(self.drives.column("id").chunk(0), drive) if self.drives.num_rows else 0

    def page(
        self, offset: int, limit: int, collision: bool | None, cursor: str | None
    ) -> tuple[int, list[JsonObject], str | None]:
        """A page of the drives sorted by id (those with or without a collision, if asked):
        how many there are, ``limit`` of them from the first whose id is ``cursor`` or
        after it (the start without one), skipping ``offset`` first, and the id the next
        page starts at (None on the last). Reads ``limit`` rows of the table, not it all."""
        if cursor is not None:
            validate_id(cursor, "cursor")
        n = self.drives.num_rows
        offset = min(int(offset), n)  # past the end: an empty page, whatever the number
        start = 0 if cursor is None else int(self.position(cursor))
        if collision is None:
            total, first = n, start + offset
            picked = np.arange(first, min(n, first + limit))
            after = first + limit if first + limit < n else None
        else:
            keep = np.flatnonzero(self.collision == collision)
            total = len(keep)
            first = int(np.searchsorted(keep, start)) + offset
            picked = keep[first : first + limit]
            after = int(keep[first + limit]) if first + limit < len(keep) else None
        rows = self.drives.take(pa.array(picked, pa.int64())).to_pylist()
        nxt = None if after is None else self.drives.column("id")[after].as_py()
        return total, rows, nxt


DRIVE_FIELDS = ("id", "steps", "collision", "return", "surrogate_agreement")
"""A ``GET /drives`` row (:class:`service.schemas.DriveSummary`)."""


def _strongest(
    inter: JsonMapping | None, actions: int, features: int
) -> dict[tuple[int, int], int | None]:
    """(action, feature) -> the feature whose mean |interaction| with it is largest (ties:
    the lowest index, as Fig. 5), None where none is above 0 or there are no feature
    interactions."""
    strongest: dict[tuple[int, int], int | None] = {}
    means = _means(inter) if inter is not None and inter["players"] == "features" else None
    for k in range(actions):
        for i in range(features):
            strongest[(k, i)] = None
            if means is not None:
                s = np.asarray(means[k][i], dtype=np.float64).copy()
                s[i] = -np.inf
                j = int(np.argmax(s))
                strongest[(k, i)] = j if s[j] > 0 else None
    return strongest


def _means(inter: JsonMapping) -> list[list[JsonValue]]:
    """The interaction means, per action (then feature, feature)."""
    means = as_list(inter["means"], "interaction means")
    return [as_list(m, f"interaction means[{k}]") for k, m in enumerate(means)]


def load(a: Artefacts, c: DriveCatalogue) -> Overview:
    """The overview of an analysis, made once as it loads."""
    rows = figure_rows(a.manifest.model)
    seed = a.manifest.seed
    order = rows[np.random.default_rng([seed, 31]).permutation(len(rows))]
    strongest = _strongest(c.mapped.interactions, len(a.actions), len(a.features))
    drives = c.mapped.drives.select(list(DRIVE_FIELDS)).combine_chunks()  # one chunk
    collision = drives.column("collision").to_numpy()
    summary = as_object(finite(_summary(a, c, rows, strongest, drives, collision)), "summary")
    return Overview(summary, order, strongest, drives, collision, model_summary(a, c))


def _summary(
    a: Artefacts,
    c: DriveCatalogue,
    rows: np.ndarray,
    strongest: dict[tuple[int, int], int | None],
    drives: pa.Table,
    collision: np.ndarray,
) -> JsonObject:
    """``GET /summary``'s answer, before :func:`finite`."""
    store, features, actions, m = a.store, a.features, a.actions, a.manifest
    n, inter = len(c.x), c.mapped.interactions
    returns = drives.column("return").to_numpy()
    return {
        "analysis_id": a.analysis_id,
        "policy": m.policy_label,
        "score_label": m.score_label,
        "features": list(features),
        "actions": list(actions),
        "units": dict(m.units),
        "selected": list(a.selected),
        "steps": n,
        "importance": _importance(store, features, actions),
        "interactions": None
        if inter is None
        else {
            "players": inter["players"],
            "names": inter["names"],
            "mean_abs": {act: _means(inter)[k] for k, act in enumerate(actions)},
            "steps": len(rows),
            "of": n,
        },
        "dependence": {
            "steps": len(rows),
            "of": n,
            "default_points": min(DEFAULT_POINTS, len(rows)),
            "max_points": MAX_POINTS,
            "default_action": _explained_action(actions, c.mapped.action_counts),
            "strongest": {
                act: {
                    f: None if (j := strongest[(k, i)]) is None else features[j]
                    for i, f in enumerate(features)
                }
                for k, act in enumerate(actions)
            },
        },
        "fidelity": _fidelity(store.read_fidelity(), m.policy_label),
        "faithfulness": _faithfulness(store),
        "vehicles": _vehicles(m.model.vehicles),
        "outcomes": {
            "drives": drives.num_rows,
            "collisions": int(collision.sum()),
            "collision_rate": float(collision.mean()) if drives.num_rows else None,
            "mean_return": float(np.mean(returns)) if drives.num_rows else None,
        },
    }


def model_summary(a: Artefacts, c: DriveCatalogue) -> JsonObject:
    """``GET /model``: the manifest's sections as the analyzer wrote them, the ranges and
    what the policy's scores are."""
    m, typed = a.manifest, a.manifest.model
    # raw: the nested sections' dumps would order keys by field, not as the file has them
    return {
        "analysis_id": a.analysis_id,
        "model_sha256": a.model_sha256,
        "features": list(typed.features),
        "actions": list(typed.actions),
        "selection": raw(m, "selection"),
        "importance": {a: dict(v) for a, v in typed.importance.items()},
        "fidelity": raw(m, "fidelity"),
        "baseline": raw(m, "baseline"),
        "forest": raw(m, "forest"),
        "steps": typed.steps,
        "drives": typed.drives,
        "env_id": typed.env_id,
        "env_config": typed.env_config,
        "feature_specs": raw(m, "feature_specs"),
        "groups": raw(m, "groups", {}),
        "shap": raw(m, "shap"),
        "ranges": {f: list(r) for f, r in a.ranges.items()},
        "recorded_ranges": {f: list(r) for f, r in c.recorded_ranges.items()},
        "constant_features": dict(c.constant),
        "example_state": dict(typed.example_state),
        "policy": m.policy_label,
        "score_kind": a.score_kind,
        "score_label": m.score_label,
        "outputs": list(m.outputs),
    }


def _vehicles(v: ms.Vehicles | None) -> JsonObject | None:
    """Which car mattered most, per action, as the vehicles stage counted it; None where the
    recording names no vehicle per observation row (before schema version 4)."""
    top = None if v is None else v.most_influential
    if v is None or not v.table or not top:
        return None
    classes = list(v.classes or next(iter(top.values()))["counts"])
    return {
        "rows": list(v.rows or []),
        "classes": classes,
        "description": v.most_influential_description or "",
        "most_influential": {
            a: {"steps": t["steps"], "counts": t["counts"], "shares": {c: t[c] for c in classes}}
            for a, t in top.items()
        },
    }


def _explained_action(actions: tuple[str, ...], chosen: Mapping[str, int]) -> str:
    """The action Fig. 5 explains: ``Faster`` where there is one (any case), else the one
    the policy chose most often (:func:`analyzer.pipeline.figures.explained_action`)."""
    for act in actions:
        if act.lower() == "faster":
            return act
    return max(actions, key=lambda act: (chosen.get(act, 0), -actions.index(act)))


def _importance(
    store: art.AnalysisFolder, features: Sequence[str], actions: Sequence[str]
) -> JsonObject:
    cols = ["action", "feature", "mean_abs_shap", "share_of_action"]
    t = pa.Table.from_batches(list(store.iter_table(art.IMPORTANCE, cols))).to_pydict()
    mean_abs: dict[str, JsonObject] = {a: {} for a in actions}
    share: dict[str, JsonObject] = {a: {} for a in actions}
    for a, f, v, s in zip(
        t["action"], t["feature"], t["mean_abs_shap"], t["share_of_action"], strict=True
    ):
        mean_abs[a][f] = v
        share[a][f] = s
    return {"mean_abs_shap": {**mean_abs}, "share_of_action": {**share}}


def _policy_row(name: str, open_loop: JsonValue, closed: JsonValue) -> JsonObject:
    return {
        "policy": name,
        "open_loop_accuracy": open_loop,
        "closed_loop": None
        if not closed
        else {k: as_object(closed, name).get(k) for k in (*CLOSED_LOOP_FIELDS, "episodes")},
    }


def _section(f: JsonMapping, key: str) -> JsonMapping:
    """``f[key]``, a JSON object; an empty one where it is absent or null."""
    return as_object(f.get(key) or {}, f"fidelity {key}")


def _fidelity(f: JsonMapping, policy: str) -> JsonObject:
    """The surrogates' fidelity: open loop (held-out accuracy against the policy's
    actions) and closed loop (driving, the surrogate in the policy's place), a row each."""
    ol, cl = _section(f, "open_loop"), _section(f, "closed_loop")
    viper = _section(f, "viper")
    vcl = _section(viper, "closed_loop")
    rows: list[JsonValue] = [
        _policy_row(policy, None, cl.get("dqn")),
        _policy_row("forest", ol.get("accuracy"), cl.get("surrogate")),
        _policy_row("forest, all features", ol.get("accuracy_all_features"), None),
    ]
    if viper:
        rows.append(
            _policy_row(
                "VIPER tree", _section(viper, "open_loop").get("accuracy"), vcl.get("viper")
            )
        )
        plain = _section(viper, "plain_tree")
        rows.append(
            _policy_row(
                "plain tree", _section(plain, "open_loop").get("accuracy"), vcl.get("plain_tree")
            )
        )
    return {
        "rows": rows,
        "test_drives": ol.get("test_drives"),
        "train_drives": ol.get("train_drives"),
        "closed_loop_episodes": cl.get("episodes"),
    }


def _faithfulness(store: art.AnalysisFolder) -> JsonObject | None:
    """``faithfulness.json``'s curves and means; None where the analysis has none."""
    if not store.has(art.FAITHFULNESS_SUMMARY):
        return None
    f = as_object(json.loads(store.path(art.FAITHFULNESS_SUMMARY).read_text()), "faithfulness.json")
    keys = ("steps_evaluated", "steps_total", "curves", "means", "how_to_read")
    return {k: f.get(k) for k in keys}


def dependence(
    a: Artefacts, c: DriveCatalogue, o: Overview, feature: str, action: str, points: int
) -> JsonObject:
    """The first ``points`` of the figure sample (at most :data:`MAX_POINTS`): feature
    ``feature``'s value and its SHAP value for ``action``'s score, coloured by the value of
    the feature that interacts with it most; rows in the steps table's order."""
    i, k = a.features.index(feature), a.actions.index(action)
    rows = np.sort(o.rows[: max(0, min(points, MAX_POINTS))])
    j = o.strongest[(k, i)]
    col = c.steps.column
    value: list[float] = []
    shap: list[float] = []
    colour: list[float] = []
    for start in range(0, len(rows), GATHER_ROWS):  # the store's pages given back as it goes
        part = rows[start : start + GATHER_ROWS]
        value += c.x[part, i].tolist()
        shap += c.phi[part, k, i].tolist()
        colour += [] if j is None else c.x[part, j].tolist()
        c.trim()
    return {
        "feature": feature,
        "action": action,
        "unit": a.manifest.units.get(feature, ""),
        "colour_feature": None if j is None else a.features[j],
        "points": len(rows),
        "of": len(o.rows),
        "drive": col("drive").take(rows).to_pylist(),
        "step": col("step").take(rows).to_pylist(),
        "value": value,
        "shap": shap,
        "colour_value": None if j is None else colour,
    }
