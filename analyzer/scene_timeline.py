"""The scene of a drive's Rerun timeline (:mod:`analyzer.timeline`): the vehicles'
boxes top-down, relative to the ego, coloured by their SHAP values where the recording
names the car in each observation row (else by role), a legend, and the gap to the leader.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import pyarrow as pa

from analyzer.colors import ROLE_COLORS, UNSEEN, diverging

if TYPE_CHECKING:
    import rerun as rr  # slow to import: at run time only where a timeline is drawn

SCENE_X = (-35.0, 85.0)
SCENE_Y = (-10.0, 10.0)
"""The scene view's window around the ego [m]: 35 m behind to 85 m ahead, 10 m either
side. The boxes are logged relative to the ego, so the view follows it."""


def _relative_rows(scene: pa.Table, step: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The scene's rows at the drive's recorded steps (``step``), by step then vehicle: their
    steps and columns, ``x`` and ``y`` relative to the ego at each step [m]."""
    scene = scene.sort_by([("step", "ascending"), ("vehicle", "ascending")])
    s_step = scene.column("step").to_numpy().astype(np.int64)
    keep = np.isin(s_step, step)
    cols = {
        c: scene.column(c).to_numpy(zero_copy_only=False)[keep]
        for c in ("x", "y", "length", "width", "role", "vehicle", "speed")
    }
    s_step = s_step[keep]
    is_ego = cols["role"] == "ego"
    ego_x = dict(zip(s_step[is_ego].tolist(), cols["x"][is_ego].tolist(), strict=True))
    ego_y = dict(zip(s_step[is_ego].tolist(), cols["y"][is_ego].tolist(), strict=True))
    cols["x"] = cols["x"] - np.array([ego_x.get(int(k), 0.0) for k in s_step])
    cols["y"] = cols["y"] - np.array([ego_y.get(int(k), 0.0) for k in s_step])
    return s_step, cols


def _car_styles(
    rec: rr.RecordingStream,
    s_step: np.ndarray,
    cols: dict[str, np.ndarray],
    values: dict[tuple[int, str], float] | None,
    label: str,
) -> tuple[np.ndarray, list[str]]:
    """Each box's colour and label: by its value on one diverging scale (and the legend
    drawn), or by its role with its speed [m/s] where there are no values."""
    if not values:
        colors = np.array([ROLE_COLORS.get(r, (0, 0, 0)) for r in cols["role"]], dtype=np.uint8)
        labels = [f"{v} {sp:.1f} m/s" for v, sp in zip(cols["vehicle"], cols["speed"], strict=True)]
        return colors, labels
    val = [values.get((int(s), str(v))) for s, v in zip(s_step, cols["vehicle"], strict=True)]
    scale = max(abs(v) for v in values.values()) or 1.0
    colors = np.array(
        [UNSEEN if v is None else diverging([v], scale)[0] for v in val], dtype=np.uint8
    )
    labels = [
        f"{vid}{' (ego)' if r == 'ego' else ''} " + ("unseen" if v is None else f"{v:+.3f}")
        for vid, r, v in zip(cols["vehicle"], cols["role"], val, strict=True)
    ]
    send_legend(rec, scale, label)
    return colors, labels


def _send_gap(
    rec: rr.RecordingStream,
    s_step: np.ndarray,
    cols: dict[str, np.ndarray],
    steps_with: np.ndarray,
    t_of: dict[int, float],
) -> None:
    """``scene/gap``: from the ego's front bumper to the leader's rear bumper [m], at the
    steps that have both."""
    import rerun as rr  # slow to import: only where a timeline is drawn

    by_step: dict[int, dict[str, tuple[float, float, float]]] = {}
    for s, r, x, y, ln in zip(
        s_step, cols["role"], cols["x"], cols["y"], cols["length"], strict=True
    ):
        by_step.setdefault(int(s), {})[r] = (float(x), float(y), float(ln))
    g_steps, strips, labels = [], [], []
    for s in steps_with.tolist():
        cars = by_step.get(s, {})
        if "ego" in cars and "leader" in cars:
            ex, ey, el = cars["ego"]
            lx, ly, ll = cars["leader"]
            g_steps.append(s)
            strips.append([[ex + el / 2, ey], [lx - ll / 2, ly]])
            labels.append(f"gap {lx - ll / 2 - ex - el / 2:.1f} m")
    if g_steps:
        rec.send_columns(
            "scene/gap",
            indexes=[
                rr.TimeColumn("step", sequence=g_steps),
                rr.TimeColumn("sim_time", duration=[t_of[s] for s in g_steps]),
            ],
            columns=rr.LineStrips2D.columns(
                strips=strips, labels=labels, colors=[(220, 0, 0)] * len(strips)
            ),
        )


def send_scene(
    rec: rr.RecordingStream,
    scene: pa.Table,
    step: np.ndarray,
    t: np.ndarray,
    values: dict[tuple[int, str], float] | None = None,
    label: str = "Q",
) -> None:
    """Vehicle boxes per step, relative to the ego (the view follows it), and the
    ego-to-leader gap (bumper to bumper along the road) as a labelled line. With
    ``values`` (``{(step, vehicle): value}`` for the chosen action) each car is coloured
    on one diverging scale for the whole drive and labelled with its value, and a legend
    is drawn; else by its role."""
    import rerun as rr  # slow to import: only where a timeline is drawn

    s_step, cols = _relative_rows(scene, step)
    if not len(s_step):
        return
    steps_with, counts = np.unique(s_step, return_counts=True)
    t_of = dict(zip(step.tolist(), t.tolist(), strict=True))
    idx = [
        rr.TimeColumn("step", sequence=steps_with),
        rr.TimeColumn("sim_time", duration=[t_of[s] for s in steps_with.tolist()]),
    ]
    centers = np.column_stack([cols["x"], cols["y"]])
    half = np.column_stack([cols["length"], cols["width"]]) / 2.0
    colors, labels = _car_styles(rec, s_step, cols, values, label)
    rec.send_columns(
        "scene/vehicles",
        indexes=idx,
        columns=rr.Boxes2D.columns(
            centers=centers, half_sizes=half, colors=colors, labels=labels
        ).partition(counts),
    )
    _send_gap(rec, s_step, cols, steps_with, t_of)


def send_legend(rec: rr.RecordingStream, scale: float, label: str) -> None:
    """The cars' colour scale, static in the scene's top-left corner: five swatches from
    ``-scale`` to ``+scale``, and what the colour means."""
    import rerun as rr  # slow to import: only where a timeline is drawn

    ticks = np.linspace(-scale, scale, 5)
    x0, y = SCENE_X[0] + 3.0, SCENE_Y[1] - 1.5
    centers = [[x0 + 5.0 * i, y] for i in range(len(ticks))]
    rec.log(
        "scene/legend",
        rr.Boxes2D(
            centers=centers,
            half_sizes=[[2.2, 0.8]] * len(ticks),
            colors=diverging(ticks.tolist(), scale),
            labels=[f"{v:+.2g}" for v in ticks],
        ),
        static=True,
    )
    rec.log(
        "scene/legend/title",
        rr.TextDocument(
            f"Cars coloured by their SHAP value for the chosen action's {label} (the exact "
            f"value of the observation row each fills): red pushed it up, blue down, grey: "
            f"the car fills no row. One scale for the drive: +-{scale:.3g}."
        ),
        static=True,
    )
