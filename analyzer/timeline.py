"""Rerun timelines: one ``.rrd`` per drive, to scrub with the scene, the features, the
Q-values, the action and its SHAP explanation on one time axis.

Everything is sent column-wise with ``send_columns``, a call per entity rather than per
step (``bench/timeline_speed.py`` times it: BENCHMARKS.md), on two
timelines: ``step`` (policy steps) and ``sim_time`` (simulated seconds). The blueprint
is saved with the data.

Entity paths come from the analysis' names (its manifest): ``features/<feature>``,
``q/<Action>``, ``shap/<Action>`` (bars over the features), ``shap/chosen`` (the bars of
the action taken). Colours are fixed for the paper's and highway-env's action names and
generated for any others, and for any number of features.

Where the drive was branched (the outcomes stage), what each action would have led to
goes on the same axes: ``outcomes/return_to_go/<Action>``, ``outcomes/crashed/<Action>``
(1 = the branch crashes) and ``outcomes/min_gap/<Action>`` over the branched steps, with
markers at the critical step and the crash (``outcomes/return_to_go/critical``,
``.../crash``) and their text in ``outcomes/critical``.

The scene (the cars' boxes, coloured by value or role, the legend and the gap) is drawn by
:mod:`analyzer.scene_timeline`, the branches by :mod:`analyzer.outcome_timeline`.

Timelines are a cache of the Parquet, outside the manifest's hashes: ``analyze`` writes
the first few, and :func:`ensure_timeline` makes any other when it is first asked for.
"""

from __future__ import annotations

import logging
import os
import tempfile
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from analyzer.artefacts import AnalysisFolder
from analyzer.colors import action_colors, palette
from analyzer.columns import q_column, shap_column
from analyzer.outcome_timeline import of_drive, send_outcomes
from analyzer.scene_timeline import SCENE_X, SCENE_Y, send_scene
from analyzer.vehicles import car_values, has_vehicle_values
from infra.files import atomic_path
from infra.ids import validate_id

if TYPE_CHECKING:
    import rerun as rr  # slow to import: at run time only where a timeline is drawn
    import rerun.blueprint as rrb

    from recorder.features import FeatureSpec

log = logging.getLogger(__name__)

APP_ID = "shapdrive"

Marker = Literal["circle", "cross", "diamond"]
"""The point series' marker shapes (rerun's names)."""


class _ArrowBatch:
    """A prebuilt Arrow array as a component batch (``ComponentBatchLike``)."""

    def __init__(self, array: pa.Array, descriptor: rr.ComponentDescriptor) -> None:
        self.array, self.descriptor = array, descriptor

    def as_arrow_array(self) -> pa.Array:
        return self.array

    def component_descriptor(self) -> rr.ComponentDescriptor:
        return self.descriptor


def _tensor_column(descriptor: rr.ComponentDescriptor, rows: np.ndarray) -> rr.ComponentColumn:
    """One float64 tensor per row, as a column.

    ``BarChart.columns(values=2-D)`` drops the data in rerun 0.41, and building one
    ``TensorData`` per row is slow; the Arrow array is assembled
    directly instead, in the exact layout rerun's own encoder produces (tested by reading
    it back).
    """
    import rerun as rr  # slow to import: only where a timeline is drawn

    rows = np.ascontiguousarray(rows, dtype=np.float64)
    n, m = rows.shape
    template = rr.components.TensorDataBatch(rr.TensorData(array=np.zeros(1))).as_arrow_array()
    struct_type = template.type
    union_type = struct_type.field("buffer").type
    shape = pa.ListArray.from_arrays(
        pa.array(np.arange(n + 1, dtype=np.int32)),
        pa.array(np.full(n, m, dtype=np.uint64)),
        type=struct_type.field("shape").type,
    )
    names = pa.nulls(n, type=struct_type.field("names").type)
    children = []
    for i, fld in enumerate(union_type):
        if fld.name == "F64":
            offsets = pa.array(np.arange(0, n * m + 1, m, dtype=np.int32))
            children.append(
                pa.ListArray.from_arrays(offsets, pa.array(rows.ravel()), type=fld.type)
            )
        elif i == 0:
            children.append(pa.nulls(0, type=fld.type))
        else:
            children.append(pa.array([], type=fld.type))
    f64 = union_type.type_codes[[f.name for f in union_type].index("F64")]
    type_ids = pa.py_buffer(np.full(n, f64, dtype=np.int8).tobytes())
    offsets_buf = pa.py_buffer(np.arange(n, dtype=np.int32).tobytes())
    buffer = pa.Array.from_buffers(union_type, n, [None, type_ids, offsets_buf], children=children)
    array = pa.StructArray.from_arrays([shape, names, buffer], fields=list(struct_type))
    return rr.ComponentColumn(descriptor, _ArrowBatch(array, descriptor))


def _color_column(colors: Sequence[tuple[int, int, int]]) -> rr.ComponentColumn:
    """The bar colour per row (``BarChart.columns`` cannot be called without values)."""
    import rerun as rr  # slow to import: only where a timeline is drawn

    return rr.ComponentColumn(rr.BarChart.descriptor_color(), rr.components.ColorBatch(colors))


def blueprint(
    features: Sequence[str], actions: Sequence[str], outcomes: bool = False, label: str = "Q"
) -> rrb.Blueprint:
    """The layout; with ``outcomes``, a plot of what each action would have led to under
    the policy, and the critical decision among the decisions' text. ``label`` names the
    action scores (``Q`` or ``logit``)."""
    import rerun.blueprint as rrb  # slow to import: only where a timeline is drawn

    bars = ", ".join(features) if len(features) <= 8 else f"{len(features)} features"
    codes = ", ".join(f"{i} {a}" for i, a in enumerate(actions))
    left: list[rrb.View | rrb.Container] = [
        rrb.Spatial2DView(
            name="scene (top-down, m, following the ego)",
            origin="scene",
            visual_bounds=rrb.VisualBounds2D(x_range=SCENE_X, y_range=SCENE_Y),
        ),
        rrb.TimeSeriesView(name="Q-values" if label == "Q" else "logits", origin="q"),
    ]
    if outcomes:
        left.append(
            rrb.Tabs(
                rrb.TimeSeriesView(
                    name="return-to-go if this action here, then the policy",
                    origin="outcomes/return_to_go",
                ),
                rrb.TimeSeriesView(
                    name="crashes (1) if this action here", origin="outcomes/crashed"
                ),
                rrb.TimeSeriesView(
                    name="min gap if this action here [m]", origin="outcomes/min_gap"
                ),
            )
        )
    left.append(rrb.TimeSeriesView(name=f"action ({codes})", origin="action"))
    log = (
        rrb.TextLogView(
            name="decisions", origin="/", contents=["+ /log/**", "+ /outcomes/critical"]
        )
        if outcomes
        else rrb.TextLogView(name="decisions", origin="log")
    )
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(*left, row_shares=[2, 2, 2, 1] if outcomes else [2, 2, 1]),
            rrb.Vertical(
                rrb.BarChartView(
                    name=f"SHAP of the chosen action's Q ({bars})", origin="shap/chosen"
                ),
                rrb.Tabs(
                    *[
                        rrb.TimeSeriesView(
                            name=f"SHAP of {label}({a}) by feature", origin=f"phi/{a}"
                        )
                        for a in actions
                    ],
                    *[
                        rrb.BarChartView(name=f"SHAP of {label}({a}) ({bars})", origin=f"shap/{a}")
                        for a in actions
                    ],
                ),
                rrb.TimeSeriesView(name="features", origin="features"),
                log,
                row_shares=[2, 2, 2, 1],
            ),
            column_shares=[1, 1],
        ),
        rrb.TimePanel(timeline="step"),
        collapse_panels=True,
    )


@dataclass(frozen=True)
class _Drive:
    """One drive's columns, in step order: ``x`` the features ``(n, M)``, ``q`` the action
    scores ``(n, A)``, ``phi`` the SHAP values ``(n, A, M)``, ``act_idx`` the chosen
    action's index, ``surrogate`` the forest's action by name."""

    table: pa.Table
    step: np.ndarray
    t: np.ndarray
    x: np.ndarray
    q: np.ndarray
    action: np.ndarray
    act_idx: np.ndarray
    phi: np.ndarray
    surrogate: np.ndarray

    @property
    def n(self) -> int:
        return int(self.table.num_rows)

    @property
    def disagree(self) -> np.ndarray:
        """Where the forest takes another action than the policy."""
        return np.asarray(self.surrogate != self.action)


def _drive(
    steps: pa.Table,
    drive: str,
    features: Sequence[str],
    actions: Sequence[str],
    score_columns: Sequence[str],
) -> _Drive:
    """``drive``'s rows of ``steps``; ValueError if it has none."""
    validate_id(drive, "drive")
    d = steps.filter(pc.equal(steps.column("drive"), drive))
    if d.num_rows == 0:
        raise ValueError(f"drive {drive!r} has no steps in this analysis")
    d = d.sort_by("step")
    action = np.asarray(d.column("action").to_pylist())
    return _Drive(
        table=d,
        step=d.column("step").to_numpy().astype(np.int64),
        t=d.column("t").to_numpy().astype(np.float64),
        x=np.column_stack([d.column(f).to_numpy().astype(np.float64) for f in features]),
        q=np.column_stack([d.column(c).to_numpy().astype(np.float64) for c in score_columns]),
        action=action,
        act_idx=np.array([list(actions).index(a) for a in action]),
        phi=np.stack(
            [
                np.column_stack([d.column(shap_column(a, f)).to_numpy() for f in features])
                for a in actions
            ],
            axis=1,
        ),
        surrogate=np.asarray(d.column("surrogate_action").to_pylist()),
    )


def _send_features(
    rec: rr.RecordingStream,
    idx: list[rr.TimeColumn],
    d: _Drive,
    features: Sequence[str],
    units: Sequence[str],
) -> None:
    """``features/<feature>``: one series each, named with its unit."""
    import rerun as rr  # slow to import: only where a timeline is drawn

    feature_colors = palette(len(features))
    for j, f in enumerate(features):
        series = f"{f} [{units[j]}]" if units[j] else f
        rec.log(
            f"features/{f}",
            rr.SeriesLines(colors=[feature_colors[j]], names=[series]),
            static=True,
        )
        rec.send_columns(
            f"features/{f}", indexes=idx, columns=rr.Scalars.columns(scalars=d.x[:, j])
        )


def _send_scores(
    rec: rr.RecordingStream,
    idx: list[rr.TimeColumn],
    d: _Drive,
    features: Sequence[str],
    actions: Sequence[str],
    label: str,
) -> None:
    """``q/<Action>``, ``phi/<Action>/<feature>`` (series) and ``shap/<Action>`` (bars)."""
    import rerun as rr  # slow to import: only where a timeline is drawn

    colors = action_colors(actions)
    feature_colors = palette(len(features))
    for k, a in enumerate(actions):
        rec.log(
            f"q/{a}",
            rr.SeriesLines(colors=[colors[a]], names=[f"{label}({a})"]),
            static=True,
        )
        rec.send_columns(f"q/{a}", indexes=idx, columns=rr.Scalars.columns(scalars=d.q[:, k]))
        for j, f in enumerate(features):  # named series: the bars' x axis has no names
            rec.log(
                f"phi/{a}/{f}",
                rr.SeriesLines(colors=[feature_colors[j]], names=[f]),
                static=True,
            )
            rec.send_columns(
                f"phi/{a}/{f}", indexes=idx, columns=rr.Scalars.columns(scalars=d.phi[:, k, j])
            )
        rec.send_columns(
            f"shap/{a}",
            indexes=idx,
            columns=[
                _tensor_column(rr.BarChart.descriptor_values(), d.phi[:, k]),
                _color_column([colors[a]] * d.n),
            ],
        )


def _point_series(
    rec: rr.RecordingStream,
    entity: str,
    name: str,
    color: tuple[int, int, int],
    marker: Marker,
    size: float,
) -> None:
    """The static style of one of ``action/``'s point series."""
    import rerun as rr  # slow to import: only where a timeline is drawn

    rec.log(
        entity,
        rr.SeriesPoints(names=[name], colors=[color], markers=[marker], marker_sizes=[size]),
        static=True,
    )


def _send_actions(
    rec: rr.RecordingStream,
    idx: list[rr.TimeColumn],
    d: _Drive,
    features: Sequence[str],
    actions: Sequence[str],
) -> None:
    """``shap/chosen`` (the chosen action's bars), ``action/dqn`` and ``action/forest``
    (the actions' indices), ``log`` (the decisions as text, the forest's disagreements as
    warnings) and ``action/disagree`` (markers where it disagrees)."""
    import rerun as rr  # slow to import: only where a timeline is drawn

    colors = action_colors(actions)
    chosen = d.phi[np.arange(d.n), d.act_idx]
    rec.send_columns(
        "shap/chosen",
        indexes=idx,
        columns=[
            _tensor_column(rr.BarChart.descriptor_values(), chosen),
            _color_column([colors[a] for a in d.action]),
        ],
    )
    _point_series(rec, "action/dqn", "policy", (20, 20, 20), "circle", 4.0)
    rec.send_columns(
        "action/dqn",
        indexes=idx,
        columns=rr.Scalars.columns(scalars=d.act_idx.astype(np.float64)),
    )
    sur_idx = np.array([list(actions).index(a) for a in d.surrogate], dtype=np.float64)
    _point_series(rec, "action/forest", "forest", (230, 159, 0), "cross", 3.0)
    rec.send_columns("action/forest", indexes=idx, columns=rr.Scalars.columns(scalars=sur_idx))
    disagree = d.disagree
    text = [
        f"{a}: "
        + ", ".join(f"{f} {v:+.3f}" for f, v in zip(features, c, strict=True))
        + (f"  | forest: {s}" if bad else "")
        for a, c, s, bad in zip(d.action, chosen, d.surrogate, disagree, strict=True)
    ]
    levels = ["WARN" if bad else "INFO" for bad in disagree]
    rec.send_columns("log", indexes=idx, columns=rr.TextLog.columns(text=text, level=levels))
    if disagree.any():
        rows = np.flatnonzero(disagree)
        _point_series(rec, "action/disagree", "forest disagrees", (220, 0, 0), "diamond", 7.0)
        rec.send_columns(
            "action/disagree",
            indexes=[
                rr.TimeColumn("step", sequence=d.step[rows]),
                rr.TimeColumn("sim_time", duration=d.t[rows]),
            ],
            columns=rr.Scalars.columns(scalars=d.act_idx[rows].astype(float)),
        )


def write_timeline(
    steps: pa.Table,
    scene: pa.Table | None,
    drive: str,
    features: Sequence[str],
    actions: Sequence[str],
    path: Path,
    recording_id: str,
    units: Sequence[str] | None = None,
    outcomes: pa.Table | None = None,
    crashes: pa.Table | None = None,
    scores: Sequence[str] | None = None,
    label: str = "Q",
    vehicle_rows: Sequence[str] = (),
) -> Path:
    """Write ``drive``'s timeline to ``path`` (atomically) and return it.

    ``scores`` are the action scores' columns (default a DQN's ``q_<Action>``), ``label``
    their name in the views (``Q`` or ``logit``). ``vehicle_rows`` are the observation rows
    whose vehicle each step names (``vehicle_<row>`` columns): the cars are then coloured by
    their value for the chosen action (:func:`analyzer.vehicles.car_values`).

    ``steps`` has the analyzer's ``steps.parquet`` columns; ``scene`` its ``scene.parquet``
    rows (vehicle boxes per step), or None; ``units`` label the feature series;
    ``outcomes`` and ``crashes`` are ``outcomes.parquet``'s and ``crashes.parquet``'s rows
    (any drives'), or None where the analysis has no outcomes.
    """
    import rerun as rr  # slow to import: only where a timeline is drawn

    score_columns = list(scores) if scores is not None else [q_column(a) for a in actions]
    d = _drive(steps, drive, features, actions, score_columns)
    idx = [rr.TimeColumn("step", sequence=d.step), rr.TimeColumn("sim_time", duration=d.t)]
    units = list(units) if units is not None else [""] * len(features)
    branched, crash = of_drive(outcomes, drive), of_drive(crashes, drive)
    rec = rr.RecordingStream(APP_ID, recording_id=recording_id)
    path = Path(path)
    with atomic_path(path) as tmp:
        shown = branched is not None or crash is not None
        rec.save(
            str(tmp), default_blueprint=blueprint(features, actions, outcomes=shown, label=label)
        )
        _send_features(rec, idx, d, features, units)
        _send_scores(rec, idx, d, features, actions, label)
        _send_actions(rec, idx, d, features, actions)
        if scene is not None and scene.num_rows:
            values = (
                car_values(d.table, vehicle_rows)
                if has_vehicle_values(d.table.column_names, actions, vehicle_rows)
                else None
            )
            send_scene(
                rec,
                scene.filter(pc.equal(scene.column("drive"), drive)),
                d.step,
                d.t,
                values,
                label,
            )
        if shown:
            send_outcomes(rec, branched, crash, actions, d.step, d.t)
        rec.flush()
        rec.disconnect()
    return path


def write_all(
    steps: pa.Table,
    scene: pa.Table | None,
    features: Sequence[str],
    actions: Sequence[str],
    folder: Path,
    analysis_id: str,
    specs: Sequence[FeatureSpec] | None = None,
    drives: Sequence[str] | None = None,
    outcomes: pa.Table | None = None,
    crashes: pa.Table | None = None,
    scores: Sequence[str] | None = None,
    label: str = "Q",
    vehicle_rows: Sequence[str] = (),
) -> list[Path]:
    """A timeline for each of ``drives`` (default: every drive), ``folder/<drive>.rrd``;
    ``specs`` (FeatureSpec) give the units; ``outcomes`` and ``crashes`` (the outcomes
    stage's tables, or None) add the branch outcomes of the drives that have them."""
    if drives is None:
        drives = sorted(set(steps.column("drive").to_pylist()))
    units = [f.unit for f in specs] if specs is not None else None
    return [
        write_timeline(
            steps,
            scene,
            d,
            features,
            actions,
            folder / f"{d}.rrd",
            recording_id=f"{analysis_id}-{d}",
            units=units,
            outcomes=outcomes,
            crashes=crashes,
            scores=scores,
            label=label,
            vehicle_rows=vehicle_rows,
        )
        for d in drives
    ]


# -- on demand ---------------------------------------------------------------------------


def make_timeline(folder: AnalysisFolder, drive: str, path: Path) -> Path:
    """Write ``drive``'s timeline to ``path`` from the analysis' Parquet, reading only
    that drive's rows (:class:`~analyzer.artefacts.UnknownDrive` if it has none), its
    branch outcomes included where it has them."""
    steps, scene = folder.read_drive(drive)
    m = folder.manifest
    return write_timeline(
        steps,
        scene,
        drive,
        m.features,
        m.actions,
        path,
        recording_id=f"{m.analysis_id}-{drive}",
        units=[f.unit for f in m.feature_specs],
        outcomes=folder.read_outcomes(drive),
        crashes=folder.read_crashes(drive),
        scores=m.score_columns,
        label=m.score_label,
        vehicle_rows=m.vehicle_rows,
    )


def cache_dir(analysis_id: str, kind: str = "timelines") -> Path:
    """Where timelines (or another ``kind`` of cache, such as the step store) go when the
    analysis folder is not writable: ``$XDG_CACHE_HOME/shapdrive/<kind>/<analysis_id>``
    (default ``~/.cache``)."""
    root = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(root) / "shapdrive" / kind / validate_id(analysis_id, "analysis id")


def writable(directory: Path) -> bool:
    """Whether files can be created in ``directory`` (made if missing)."""
    try:
        directory.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=directory, prefix=".probe.", suffix=".part")
        os.close(fd)
        os.unlink(probe)
    except OSError:
        return False
    return True


_locks: dict[tuple[Path, str], threading.Lock] = {}
_locks_guard = threading.Lock()


def _lock(folder: AnalysisFolder, drive: str) -> threading.Lock:
    key = (folder.folder.resolve(), drive)
    with _locks_guard:
        return _locks.setdefault(key, threading.Lock())


def find_timeline(folder: AnalysisFolder, drive: str) -> Path | None:
    """``drive``'s timeline if one was made: in the analysis, else in :func:`cache_dir`."""
    inside = folder.timeline(drive)  # checks the id and that the path stays inside
    cached = cache_dir(folder.manifest.analysis_id) / inside.name
    return next((p for p in (inside, cached) if p.is_file()), None)


def ensure_timeline(folder: AnalysisFolder, drive: str, *, overwrite: bool = False) -> Path:
    """The path of ``drive``'s timeline, made from the Parquet if it is missing (or
    remade, with ``overwrite``).

    It is written to ``timelines/<drive>.rrd`` in the analysis, or, if that folder is
    not writable, to :func:`cache_dir`. Writes are atomic (a temporary file in the same
    folder, then ``os.replace``), so concurrent processes each leave a complete file;
    within a process, one lock per drive keeps two requests from both computing it.
    Raises :class:`~analyzer.artefacts.UnknownDrive` for a drive the analysis lacks.
    """
    inside = folder.timeline(drive)
    with _lock(folder, drive):
        found = None if overwrite else find_timeline(folder, drive)
        if found is not None:
            return found
        if writable(inside.parent):
            path = inside
        else:
            path = cache_dir(folder.manifest.analysis_id) / inside.name
            log.info(
                "%s is not writable; writing the timeline of drive %s to the cache %s",
                inside.parent,
                drive,
                path,
            )
        return make_timeline(folder, drive, path)
