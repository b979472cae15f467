"""Drive files into one Arrow table, one row per recorded step, checked before use.

Complete ``.mcap`` files are decoded by rerun's Rust MCAP reader (``rerun.chunk.McapReader``)
straight into Arrow, using the protobuf schema embedded in the file; large files are read
as time slices on several threads. A ``.part`` file left by a killed recorder is decoded
by :mod:`recorder.reader`, which keeps every complete chunk (rerun's recovery also drops
a last chunk whose index was cut off). A ``.mcap`` written by ``shapdrive recover`` reads
like any other, and counts as recovered, as its ``.part`` did. What a file is, and
whether a ``.mcap`` is whole, is checked by :func:`recorder.reader.read_header`, the
check ``shapdrive drives`` makes too.

Feature and action names, units and ranges come from each file's ``shapdrive`` metadata
record (:func:`recorder.reader.scenario_of`), never from a scenario's code: the file says
what it holds, whatever env recorded it.
"""

from __future__ import annotations

import hashlib
import itertools
import logging
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from google.protobuf.descriptor import FieldDescriptor

from infra.jsontypes import JsonMapping, JsonObject, as_int
from infra.storage import is_uri, local_copy
from recorder.reader import (
    RawSession,
    find_drive_files,
    is_part,
    is_recovered,
    message_class,
    outputs_of,
    policy_of,
    read_header,
    read_raw,
    scenario_of,
)
from recorder.scenario import ScenarioSpec
from recorder.schema import (
    EVENT_TOPIC,
    MODEL_ATTACHMENT,
    SCENE_TOPIC,
    STEP_TOPIC,
    message_classes,
    output_fields,
    score_fields,
)
from recorder.walk import DriveFileError

log = logging.getLogger(__name__)

SLICE_STEPS = 20_000
"""Files with more steps than this are read as several time slices in parallel."""


@dataclass(frozen=True)
class Source:
    """One input file: where it is, what it holds, how it ended."""

    path: Path
    sha256: str
    steps: int
    drives: int
    status: str
    recovered: bool
    metadata: dict[str, str]


@dataclass
class Dataset:
    """The recorded steps of one model, sorted by ``(drive, step)``."""

    steps: pa.Table
    features: tuple[str, ...]
    actions: tuple[str, ...]
    model: bytes
    model_sha256: str
    env_config: JsonObject
    sources: list[Source]
    events: pa.Table
    warnings: list[str] = field(default_factory=list)
    scene: pa.Table | None = None
    """Vehicle boxes per step (:data:`SCENE_SCHEMA` plus ``drive``, ``step``)."""
    spec: ScenarioSpec | None = None
    """The recording's scenario: names, units, ranges, groups, env id and config."""
    outputs: list[JsonObject] = field(default_factory=list)
    """The policy's recorded outputs (:func:`recorder.schema.policy_outputs`)."""
    policy: JsonObject = field(default_factory=dict)
    """The recorded policy's ``algo``, ``sizes`` and ``activation``."""

    @property
    def score_fields(self) -> list[str]:
        """The columns of the action scores (``q_*`` or ``logit_*``), in action order."""
        return score_fields(self.outputs) if self.outputs else [f"q_{a}" for a in self.actions]

    def states(self) -> np.ndarray:
        """``(n, M)`` float64 feature matrix, in :attr:`features` order."""
        return np.column_stack(
            [self.steps.column(f).to_numpy().astype(np.float64) for f in self.features]
        )

    def scores(self) -> np.ndarray:
        """``(n, A)`` recorded action scores (Q-values or logits), in :attr:`actions` order."""
        return np.column_stack(
            [self.steps.column(c).to_numpy().astype(np.float64) for c in self.score_fields]
        )


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _struct_table(batches: list[pa.RecordBatch], column: str) -> pa.Table:
    arrays = [b.column(column) for b in batches if b.num_rows]
    if not arrays:
        return pa.table({})
    flat = pc.list_flatten(pa.chunked_array(arrays))
    return pa.Table.from_struct_array(flat.combine_chunks())


def _batches(path: Path, topic: str, slices: int) -> list[pa.RecordBatch]:
    """The topic's record batches from rerun's reader, ``slices`` time ranges in parallel."""
    import rerun.chunk as rc  # slow to import: only where an .mcap is decoded

    def read(bounds: tuple[int, int] | None) -> list[pa.RecordBatch]:
        start, end = bounds if bounds is not None else (None, None)
        reader = rc.McapReader(
            str(path),
            include_topic_regex=[f"^{topic}$"],
            decoders=["protobuf"],
            timeline_type="duration_ns",
            start_time_ns=start,
            end_time_ns=end,
        )
        return [chunk.to_record_batch() for chunk in reader.stream()]

    if slices > 1:
        lo, hi = rc.McapReader(str(path)).time_bounds()
        # half-open [start, end) slices that cover [lo, hi] exactly once
        edges = np.linspace(lo, hi + 1, slices + 1).astype(np.int64)
        ranges = [(int(a), int(b)) for a, b in itertools.pairwise(edges) if b > a]
        with ThreadPoolExecutor(slices) as ex:  # the Rust reader releases the GIL
            parts = [b for batch in ex.map(read, ranges) for b in batch]
    else:
        parts = read(None)
    return parts


def _read_rerun(
    path: Path,
    topic: str,
    schema_name: str,
    slices: int,
    spec: ScenarioSpec,
    outputs: tuple[str, ...] | None = None,
) -> pa.Table:
    parts = _batches(path, topic, slices)
    table = _struct_table(parts, f"{schema_name}:message")
    if table.num_columns:
        times = pa.chunked_array(
            [b.column("message_log_time").cast(pa.int64()) for b in parts if b.num_rows]
        )
        table = table.append_column("log_time", times.combine_chunks())
    for name in ("action", "kind"):  # protobuf enums arrive as {name, value}
        if name in table.column_names:
            idx = table.column_names.index(name)
            values = pc.struct_field(table.column(name), "value").cast(pa.int32())
            table = table.set_column(idx, name, values)
    schema = arrow_schema(topic, spec, outputs)
    if table.num_columns == 0:
        return schema.empty_table()
    missing = [n for n in schema.names if n not in table.column_names]
    if missing:
        raise DriveFileError(
            f"{path}: its {topic} messages lack {', '.join(missing)}, which its metadata "
            "names (the messages were written with another schema than the header's); "
            "record the file again with `shapdrive record`"
        )
    return table.select(schema.names).cast(schema)


def arrow_schema(
    topic: str, spec: ScenarioSpec, outputs: tuple[str, ...] | None = None
) -> pa.Schema:
    """The Arrow schema of a topic's table, from the protobuf descriptor of the
    recording's names (enums as int32); ``outputs`` are the policy's recorded outputs
    (:func:`recorder.reader.outputs_of`; default a DQN's)."""
    classes = message_classes(
        spec.feature_names, spec.actions, spec.reward_terms, outputs, spec.vehicle_rows
    )
    cls = classes[0 if topic == STEP_TOPIC else 1]
    return pa.schema(
        [pa.field("log_time", pa.int64(), nullable=False)]
        + [pa.field(f.name, _arrow_type(f), nullable=False) for f in cls.DESCRIPTOR.fields]
    )


def _read_python(
    path: Path,
    topic: str,
    raw: RawSession,
    spec: ScenarioSpec,
    outputs: tuple[str, ...] | None = None,
) -> pa.Table:
    """Decode with the file's embedded schema; keeps every complete chunk of a truncated
    file."""
    schema = arrow_schema(topic, spec, outputs)
    fields = [n for n in schema.names if n != "log_time"]
    cols: dict[str, list[object]] = {f: [] for f in ("log_time", *fields)}
    if raw.messages.get(topic):
        cls = message_class(raw, topic)
        for log_time, data in raw.messages[topic]:
            msg = cls.FromString(data)
            cols["log_time"].append(log_time)
            for f in fields:
                cols[f].append(getattr(msg, f))
    return pa.table({f: pa.array(cols[f], type=schema.field(f).type) for f in cols}, schema=schema)


SCENE_SCHEMA = pa.schema(
    [
        ("log_time", pa.int64()),
        ("vehicle", pa.string()),
        ("role", pa.string()),
        ("x", pa.float64()),
        ("y", pa.float64()),
        ("heading", pa.float64()),
        ("length", pa.float64()),
        ("width", pa.float64()),
        ("speed", pa.float64()),
    ]
)
"""One row per vehicle per step: the ``foxglove.SceneUpdate`` cubes, flattened [m, rad,
m/s]. ``vehicle`` is the entity id: the vehicle's id for the whole drive from schema
version 4 on (``car_0`` the ego), before that its role at the step (``ego``, ``leader``,
``other_k``); ``role`` is the entity's first metadata entry in every version."""


def _scene_rerun(path: Path, slices: int = 1) -> pa.Table:
    batches = [b for b in _batches(path, SCENE_TOPIC, slices) if b.num_rows]
    if not batches:
        return SCENE_SCHEMA.empty_table()
    updates = pc.list_flatten(
        pa.chunked_array([b.column("foxglove.SceneUpdate:message") for b in batches])
    ).combine_chunks()
    times = pa.chunked_array(
        [b.column("message_log_time").cast(pa.int64()) for b in batches]
    ).combine_chunks()
    entities = pc.struct_field(updates, "entities")
    owner = pc.list_parent_indices(entities)
    ent = pc.list_flatten(entities)
    cube = pc.list_element(pc.struct_field(ent, "cubes"), 0)
    pose = pc.struct_field(cube, "pose")
    pos, quat = pc.struct_field(pose, "position"), pc.struct_field(pose, "orientation")
    size = pc.struct_field(cube, "size")
    speed = pc.list_element(pc.struct_field(ent, "metadata"), 1)
    role = pc.list_element(pc.struct_field(ent, "metadata"), 0)
    ids = pc.struct_field(ent, "id")
    qz, qw = (pc.struct_field(quat, k).to_numpy() for k in ("z", "w"))
    return pa.table(
        {
            "log_time": pc.take(times, owner),
            "vehicle": ids,
            "role": pc.struct_field(role, "value"),
            "x": pc.struct_field(pos, "x"),
            "y": pc.struct_field(pos, "y"),
            "heading": pa.array(2.0 * np.arctan2(qz, qw)),
            "length": pc.struct_field(size, "x"),
            "width": pc.struct_field(size, "y"),
            "speed": pc.cast(pc.struct_field(speed, "value"), pa.float64()),
        },
        schema=SCENE_SCHEMA,
    )


def _scene_python(path: Path, raw: RawSession | None = None) -> pa.Table:
    raw = raw if raw is not None else read_raw(path, topics=(SCENE_TOPIC,))
    rows: dict[str, list[str | int | float]] = {f: [] for f in SCENE_SCHEMA.names}
    for log_time, data in raw.messages[SCENE_TOPIC]:
        for e in SceneUpdate.FromString(data).entities:
            c = e.cubes[0]
            rows["log_time"].append(log_time)
            rows["vehicle"].append(e.id)
            rows["role"].append(e.metadata[0].value)
            rows["x"].append(c.pose.position.x)
            rows["y"].append(c.pose.position.y)
            rows["heading"].append(
                2.0 * float(np.arctan2(c.pose.orientation.z, c.pose.orientation.w))
            )
            rows["length"].append(c.size.x)
            rows["width"].append(c.size.y)
            rows["speed"].append(float(e.metadata[1].value))
    return pa.table(rows, schema=SCENE_SCHEMA)


def _attach_steps(scene: pa.Table, steps: pa.Table) -> pa.Table:
    """Give each scene row its drive and step, by the log_time they share in one file."""
    st = steps.column("log_time").to_numpy()
    order = np.argsort(st, kind="stable")
    sc = scene.column("log_time").to_numpy()
    pos = np.clip(np.searchsorted(st[order], sc), 0, max(len(st) - 1, 0))
    keep = (st[order][pos] == sc) if len(st) else np.zeros(len(sc), dtype=bool)
    take = pa.array(order[pos[keep]], type=pa.int64())
    scene = scene.filter(pa.array(keep))
    return scene.append_column("drive", pc.take(steps.column("drive"), take)).append_column(
        "step", pc.take(steps.column("step"), take)
    )


def _arrow_type(field_desc: FieldDescriptor) -> pa.DataType:
    F = FieldDescriptor
    return {
        F.TYPE_STRING: pa.string(),
        F.TYPE_UINT32: pa.uint32(),
        F.TYPE_DOUBLE: pa.float64(),
        F.TYPE_FLOAT: pa.float32(),
        F.TYPE_BOOL: pa.bool_(),
        F.TYPE_ENUM: pa.int32(),
    }[field_desc.type]


@dataclass
class FilePart:
    """What one input file holds, read and decoded, before the files are checked together."""

    source: Source
    model: bytes | None
    spec: ScenarioSpec
    steps: pa.Table
    events: pa.Table
    scene: pa.Table


def read_file(path: Path | str, slices: int = 1, with_scene: bool = True) -> FilePart:
    """Decode one drive file: a finished ``.mcap`` with rerun's reader (``slices`` time
    ranges on threads when it is large), a ``.part`` with :mod:`recorder.reader`. Runs
    anywhere the file is visible: in this process, or as a Ray task. A URI is copied to
    a local temporary file first, by whoever reads it."""
    if is_uri(path):
        with local_copy(str(path)) as local:
            part = read_file(local, slices, with_scene)
        return replace(part, source=replace(part.source, path=str(path)))  # type: ignore[arg-type]
    path = Path(path)
    meta, model, end = read_header(path)  # the check `drives` makes too
    spec = scenario_of(meta)
    fields = tuple(output_fields(outputs_of(meta)))
    if is_part(path):
        raw = read_raw(path, topics=(STEP_TOPIC, EVENT_TOPIC, SCENE_TOPIC))
        steps, events = (
            _read_python(path, STEP_TOPIC, raw, spec, fields),
            _read_python(path, EVENT_TOPIC, raw, spec, fields),
        )
        scene = _scene_python(path, raw)
    else:
        slices = slices if slices > 1 and _step_count(end) > SLICE_STEPS else 1
        steps = _read_rerun(path, STEP_TOPIC, "shapdrive.DriveStep", slices, spec, fields)
        events = _read_rerun(path, EVENT_TOPIC, "shapdrive.DriveEvent", 1, spec, fields)
        scene = _scene_rerun(path, slices) if with_scene else SCENE_SCHEMA.empty_table()
    status = end.get("status", "complete") if end else "partial (recovered)"
    recovered = is_part(path) or is_recovered(end)
    n_drives = len(set(steps.column("drive").to_pylist())) if steps.num_rows else 0
    source = Source(path, _sha256(path), steps.num_rows, n_drives, str(status), recovered, meta)
    return FilePart(source, model, spec, steps, events, _attach_steps(scene, steps))


FileMap = Callable[[Callable[[Path], FilePart], Sequence[Path]], Iterable[FilePart]]
"""``map(read, paths)``: yields each file's part in path order (here, or as Ray tasks)."""


def load(
    inputs: Sequence[str | Path],
    *,
    workers: int = 1,
    progress: Callable[[int], None] | None = None,
    with_scene: bool = True,
    file_map: FileMap | None = None,
) -> Dataset:
    """Read and check every drive file under ``inputs``; refuse mixed or damaged inputs.

    Files are read one at a time (``file_map`` None) or by ``file_map``, and checked
    against the first as each arrives, so a mixed input fails before the rest is read."""
    paths = find_drive_files(list(inputs))
    if not paths:
        raise FileNotFoundError("no drive files given")
    read = partial(read_file, slices=workers, with_scene=with_scene)
    parts = (file_map or map)(read, paths)
    step_tables, event_tables, scene_tables, sources, warnings = [], [], [], [], []
    first: FilePart | None = None
    for path, part in zip(paths, parts, strict=True):
        if first is None:
            first = part
        else:
            _check_alike(path, part, paths[0], first)
        if part.source.recovered:
            msg = f"{path}: recovered {part.steps.num_rows} steps from an unfinished recording"
            log.warning(msg)
            warnings.append(msg)
        sources.append(part.source)
        step_tables.append(part.steps)
        event_tables.append(part.events)
        scene_tables.append(part.scene)
        if progress:
            progress(part.steps.num_rows)
    assert first is not None
    meta, first_spec = first.source.metadata, first.spec
    outputs = outputs_of(meta)
    model = _checked_model(first, paths[0])
    steps = _checked_steps(step_tables, first_spec, output_fields(outputs))
    del step_tables
    events = (
        pa.concat_tables([t for t in event_tables if t.num_rows])
        if any(t.num_rows for t in event_tables)
        else pa.table({})
    )
    scene = pa.concat_tables(scene_tables).sort_by(
        [("drive", "ascending"), ("step", "ascending"), ("vehicle", "ascending")]
    )
    del scene_tables
    return Dataset(
        steps,
        first_spec.feature_names,
        first_spec.actions,
        model,
        meta["model_sha256"],
        first_spec.env_config,
        sources,
        events,
        warnings,
        scene,
        first_spec,
        outputs,
        policy_of(meta),
    )


def _check_alike(path: Path, part: FilePart, first_path: Path, first: FilePart) -> None:
    """Refuse a file of another model, env, names, env config or vehicle rows than the
    first's: one analysis explains one model on one scenario."""
    meta, spec = part.source.metadata, part.spec
    if meta["model_sha256"] != first.source.metadata["model_sha256"]:
        raise DriveFileError(
            f"{path} was recorded by model {meta['model_sha256'][:12]}, but "
            f"{first_path} by {first.source.metadata['model_sha256'][:12]}: analyze one "
            "model at a time"
        )
    for key, a, b in (
        ("env id", spec.env_id, first.spec.env_id),
        ("features", spec.feature_names, first.spec.feature_names),
        ("actions", spec.actions, first.spec.actions),
        ("env config", spec.env_config, first.spec.env_config),
        (
            "vehicle rows (schema 4 records vehicle ids)",
            spec.vehicle_rows,
            first.spec.vehicle_rows,
        ),
    ):
        if a != b:
            raise DriveFileError(
                f"{path} differs from {first_path} in its {key}: analyze them separately"
            )


def _checked_model(first: FilePart, path: Path) -> bytes:
    """The first file's attached model, refused where it is missing or its sha256 is not
    the one the metadata records."""
    meta, model = first.source.metadata, first.model
    if model is None:
        raise DriveFileError(f"{path} carries no model attachment ({MODEL_ATTACHMENT})")
    if hashlib.sha256(model).hexdigest() != meta["model_sha256"]:
        raise DriveFileError(
            f"{path}: the attached model does not match the recorded "
            f"sha256 {meta['model_sha256'][:12]}; the file was altered"
        )
    return model


def _checked_steps(
    step_tables: list[pa.Table], spec: ScenarioSpec, fields: Sequence[str]
) -> pa.Table:
    """The files' steps as one table sorted by ``(drive, step)``, refused where it is
    empty, lacks a named field, repeats a step or holds a non-finite number."""
    if not any(t.num_rows for t in step_tables):
        raise DriveFileError("the inputs hold no recorded steps")
    steps = pa.concat_tables([t for t in step_tables if t.num_rows], promote_options="none")
    features = spec.feature_names
    missing = [c for c in (*features, *fields) if c not in steps.column_names]
    if missing:
        raise DriveFileError(f"the step messages lack the fields {missing} that the metadata names")
    steps = _rows_as_null(steps.sort_by([("drive", "ascending"), ("step", "ascending")]), spec)
    _check_unique(steps)
    _check_finite(steps, (*features, *fields))
    return steps


def _rows_as_null(steps: pa.Table, spec: ScenarioSpec) -> pa.Table:
    """``vehicle_<row>`` columns with null where no vehicle fills the row (recorded as "")."""
    for row in spec.vehicle_rows:
        name = f"vehicle_{row}"
        col = steps.column(name)
        steps = steps.set_column(
            steps.column_names.index(name), name, pc.if_else(pc.equal(col, ""), None, col)
        )
    return steps


def _step_count(end: JsonMapping | None) -> int:
    return as_int(end.get("steps", 0), "the session end's steps") if end else 0


def _check_unique(steps: pa.Table) -> None:
    drive = steps.column("drive").to_numpy(zero_copy_only=False)
    step = steps.column("step").to_numpy()
    same = (drive[1:] == drive[:-1]) & (step[1:] == step[:-1])
    if same.any():
        i = int(np.flatnonzero(same)[0])
        raise DriveFileError(
            f"drive {drive[i]} step {step[i]} appears twice: the same drive "
            "is in two inputs (is a file given twice?)"
        )


def _check_finite(steps: pa.Table, names: Sequence[str]) -> None:
    for name in names:
        col = steps.column(name).to_numpy()
        bad = ~np.isfinite(col)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise DriveFileError(
                f"non-finite {name} = {col[i]} at drive {steps.column('drive')[i]} step "
                f"{steps.column('step')[i]}; the recording is damaged"
            )
