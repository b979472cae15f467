"""The steps as the service reads them: one uncompressed Arrow IPC file, memory-mapped, so
that every compute process shares its pages through the page cache and a lookup is index
arithmetic, not a per-step Python object.

The file is a cache of ``steps.parquet`` (which stays the interchange format), outside
the manifest's hashes like the timelines: ``cache/steps.arrow`` in the analysis, or, where
the folder is not writable, under ``$XDG_CACHE_HOME`` (:func:`analyzer.timeline.cache_dir`).
It holds one record batch in the steps table's order (sorted by drive, then step):

- the scalar columns the service answers with (:data:`SCALARS`), strings dictionary-encoded;
  ``drive``'s dictionary is the sorted drive ids, so its indices are the drive index;
- the arrays of :class:`~analyzer.artefacts.AnalysisFolder` (``states``, ``scores``,
  ``shap_values``, and the standard errors and group values where the steps hold them),
  computed by the same code as from the Parquet and stored row-major as fixed-size lists,
  so each is a read-only numpy view of the mapping.

Beside it, ``drives.arrow`` holds one row per drive (:data:`DRIVE_COLUMNS`), in the same
order, so a drive is found by bisection and ``GET /drives`` pages a mapped table: nothing
the service holds grows with the drives. Its metadata counts each action's steps and holds
the interaction means over the figure sample, which the summary reads.

Each file's schema metadata names the store's format version, the analysis id and the row
count, and the drives file's the SHA-256 of the manifest it was made from. A file that does
not open, or names another version, analysis, count or manifest, is logged and the store
rebuilt (each file written to a temporary name, then renamed), never served.
"""

from __future__ import annotations

import bisect
import hashlib
import itertools
import json
import logging
import mmap
import os
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from analyzer.artefacts import STEPS, AnalysisFolder
from analyzer.columns import group_shap_column, shap_se_column
from analyzer.interaction_means import figure_rows, interaction_means
from analyzer.timeline import cache_dir, writable
from infra.files import atomic_path
from infra.jsontypes import JsonMapping, JsonObject, as_object

log = logging.getLogger(__name__)

CACHE = "cache"
"""The analysis' folder of derived caches (outside the manifest's hashes)."""
STORE = "steps.arrow"
DRIVES = "drives.arrow"
FORMAT_VERSION = "2"
"""Version 1 (2026-12-17): one record batch; :data:`SCALARS` and :data:`MATRICES`.
Version 2 (2026-12-17): and ``drives.arrow`` (:data:`DRIVE_COLUMNS`), the action counts, the
interaction means."""

SCALARS = (
    "drive",
    "step",
    "t",
    "action",
    "greedy",
    "reward",
    "collision",
    "split",
    "surrogate_action",
    "surrogate_agrees",
)
"""The steps' own columns the service reads, where the table has them."""
MATRICES = ("x", "q", "phi", "se", "group_phi")
"""States ``(n, M)``, scores ``(n, A)``, SHAP ``(n, A, M)``, their standard errors
``(n, A, M)`` and the groups' values ``(n, A, G)``; the last two only where sampled or grouped."""
DRIVE_COLUMNS = ("id", "start", "steps", "collision", "return", "surrogate_agreement")
"""``drives.arrow``: each drive's id, first row and steps, whether its last step collided,
the sum of its rewards and the share of its steps where the surrogate agrees."""
_META = {
    "version": b"shapdrive.step_store",
    "id": b"analysis_id",
    "rows": b"rows",
    "actions": b"action_counts",
    "interactions": b"interaction_means",
    "manifest": b"manifest_sha256",
}


class StaleStore(ValueError):
    """A store file that must not be served; the message says why."""


def stack(
    t: pa.Table, column: Callable[[str, str], str], actions: Sequence[str], names: Sequence[str]
) -> np.ndarray | None:
    """``(n, A, len(names))`` from ``column(action, name)`` columns, if ``t`` holds them."""
    cols = [[column(a, f) for f in names] for a in actions]
    if not names or any(c not in t.column_names for row in cols for c in row):
        return None
    return np.stack(
        [np.column_stack([t.column(c).to_numpy() for c in row]) for row in cols], axis=1
    )


def arrays(folder: AnalysisFolder, t: pa.Table) -> dict[str, np.ndarray | None]:
    """The :data:`MATRICES` of steps table ``t``, exactly as the service makes them from it."""
    m = folder.manifest
    groups = list(m.shap.groups)
    return {
        "x": folder.states(t),
        "q": folder.scores(t),
        "phi": folder.shap_values(t),
        "se": stack(t, shap_se_column, m.actions, m.features),
        "group_phi": stack(t, group_shap_column, m.actions, groups),
    }


def bisect_ids(ids: pa.Array, drive: str) -> int:
    """Where ``drive`` is or would be in ``ids``, a sorted Arrow string array (a bisection
    that reads log2(n) of its values, not all of them)."""
    return bisect.bisect_left(ids, drive, key=lambda v: v.as_py())


class DriveIndex(Mapping[str, range]):
    """Each drive's rows, ``range(start, end)``, by id: a bisection in the mapped, sorted
    id column, so that no Python object is held per drive (at 10M steps there are about
    250,000 drives). Iterating yields the ids in order."""

    def __init__(self, ids: pa.Array, start: np.ndarray, steps: np.ndarray) -> None:
        self.ids, self.start, self.steps = ids, start, steps

    def position(self, drive: str) -> int | None:
        """The drive's position in the sorted ids, None if there is no such drive."""
        k = bisect_ids(self.ids, drive)
        return k if k < len(self.ids) and self.ids[k].as_py() == drive else None

    def at(self, k: int) -> range:
        s = int(self.start[k])
        return range(s, s + int(self.steps[k]))

    def __getitem__(self, drive: str) -> range:
        k = self.position(drive) if isinstance(drive, str) else None
        if k is None:
            raise KeyError(drive)
        return self.at(k)

    def __contains__(self, drive: object) -> bool:
        return isinstance(drive, str) and self.position(drive) is not None

    def __iter__(self) -> Iterator[str]:
        return iter(self.ids.to_pylist())

    def __len__(self) -> int:
        return len(self.ids)

    def first(self) -> str | None:
        """The smallest id, None without drives (``min(self)`` without reading them all)."""
        return self.ids[0].as_py() if len(self.ids) else None


@dataclass(frozen=True)
class StepStore:
    """The mapped steps: the scalar columns as an Arrow table, the matrices as numpy views,
    and the drives (:data:`DRIVE_COLUMNS`) as a mapped Arrow table."""

    path: Path
    table: pa.Table  # of :data:`SCALARS`, one chunk each
    x: np.ndarray
    q: np.ndarray
    phi: np.ndarray
    se: np.ndarray | None
    group_phi: np.ndarray | None
    drives: pa.Table  # of :data:`DRIVE_COLUMNS`, sorted by id
    drive_rows: DriveIndex
    steps: np.ndarray  # (n,) the step column, a view
    action_counts: dict[str, int]
    """Steps a chosen action, by action (those chosen at least once)."""
    mapping: mmap.mmap
    """The steps file's mapping, which every array above views."""
    interactions: JsonObject | None
    """:func:`analyzer.interaction_means.interaction_means` over the figure sample, made
    when the store was built (None: the analysis has none)."""

    def release(self) -> None:
        """Unmap this process' pages of the steps file; they stay in the page cache, and
        the next access maps them again (a minor fault, no read).

        A fault maps the page's whole folio, and the file's cached pages may be large
        folios (as written: about 1.4 MB a random row touched, whatever
        ``madvise(MADV_RANDOM)`` says; :func:`build` drops them for that reason), so a
        long-running service that answers random rows would in time count much of the
        file in each process' resident set. Dropping the page
        table entries (``MADV_DONTNEED``, 0.2 to 0.5 ms on a 10M-step file) keeps it at
        what the process itself holds; see :meth:`service.analysis.Analysis.trim`."""
        self.mapping.madvise(mmap.MADV_DONTNEED)

    def find(self, drive: str, step: int) -> int | None:
        """The row of ``(drive, step)``, by binary search in the drive's rows; None if none."""
        k = self.drive_rows.position(drive)
        if k is None or int(step) < 0:
            return None
        rows = self.drive_rows.at(k)
        lo, hi = rows.start, rows.stop
        j = lo + int(np.searchsorted(self.steps[lo:hi], int(step)))
        return j if j < hi and int(self.steps[j]) == int(step) else None


def locations(folder: AnalysisFolder) -> tuple[Path, Path]:
    """Where the store (its steps file; the drives file lies beside it) may be: inside the
    analysis, and the user's cache beside the timelines'
    (``$XDG_CACHE_HOME/shapdrive/steps/<analysis_id>``)."""
    return folder.path(CACHE) / STORE, cache_dir(folder.manifest.analysis_id, "steps") / STORE


def open_store(folder: AnalysisFolder) -> StepStore:
    """The analysis' step store, built first if it is missing, and rebuilt (logged) if the
    file found is truncated, of another analysis or of another format version."""
    inside, outside = locations(folder)
    for path in (inside, outside):
        if path.is_file():
            try:
                return read(folder, path)
            except StaleStore as e:
                log.warning("the step store %s cannot be served (%s); rebuilding it", path, e)
    path = inside
    if not writable(inside.parent):
        path = outside
        log.info("%s is not writable; writing the step store to the cache %s", inside, path)
    build(folder, path)
    return read(folder, path)


def build(folder: AnalysisFolder, path: Path) -> Path:
    """Write the store of ``folder``'s steps to ``path`` (atomically), reading the Parquet a
    row group at a time."""
    src = folder.require(STEPS)
    files = sorted(src.glob("part-*.parquet")) if src.is_dir() else [src]
    n = sum(pq.ParquetFile(f).metadata.num_rows for f in files)
    schema = pq.ParquetFile(files[0]).schema_arrow
    scalars = [c for c in SCALARS if c in schema.names]
    m = folder.manifest
    wanted = list(dict.fromkeys([*scalars, *m.features, *m.score_columns]))
    wanted += [c for c in schema.names if c not in wanted]  # shap, se, group columns
    codes: dict[str, dict[str, int]] = {
        c: {} for c in scalars if pa.types.is_string(schema.field(c).type)
    }
    parts: dict[str, list[np.ndarray | pa.Array]] = {c: [] for c in scalars}
    mats: dict[str, np.ndarray | None] = {}
    start = 0
    for batch in folder.iter_table(STEPS, wanted):
        t = pa.Table.from_batches([batch])
        end = start + t.num_rows
        for name, a in arrays(folder, t).items():
            if name not in mats:
                mats[name] = None if a is None else np.empty((n, *a.shape[1:]), a.dtype)
            if a is not None:
                target = mats[name]
                assert target is not None  # a column is in every batch or in none
                target[start:end] = a
        for c in scalars:
            col = t.column(c).combine_chunks()
            if c in codes:
                enc = col.dictionary_encode()
                known = codes[c]
                local = [known.setdefault(v, len(known)) for v in enc.dictionary.to_pylist()]
                parts[c].append(np.asarray(local, np.int32)[enc.indices.to_numpy()])
            else:
                parts[c].append(col)
        start = end
    if start != n:
        raise RuntimeError(f"{src}: read {start} rows, its metadata says {n}")
    if start == 0:
        empty = pa.Table.from_batches([], schema=schema.select(wanted))
        mats = arrays(folder, empty)
    columns: dict[str, pa.Array] = {}
    for c in scalars:
        if c in codes:
            idx = np.concatenate(parts[c]) if parts[c] else np.zeros(0, np.int32)
            columns[c] = pa.DictionaryArray.from_arrays(idx, pa.array(list(codes[c]), pa.string()))
        else:
            columns[c] = (
                pa.concat_arrays(parts[c]) if parts[c] else pa.array([], schema.field(c).type)
            )
    _check_sorted(src, columns)
    for name, a in mats.items():
        if a is not None:
            width = int(np.prod(a.shape[1:]))
            columns[name] = pa.FixedSizeListArray.from_arrays(pa.array(a.reshape(-1)), width)
    drives = drive_table(columns)
    inter = interaction_means(folder, figure_rows(m.raw), columns["step"].to_numpy())
    extra = {
        _META["actions"]: json.dumps(_counts(columns), sort_keys=True),
        _META["interactions"]: json.dumps(inter),
        _META["manifest"]: manifest_digest(m.raw),
    }
    _write(path.with_name(DRIVES), drives, m.analysis_id, drives.num_rows, extra)
    _write(path, pa.RecordBatch.from_pydict(columns), m.analysis_id, n)
    _uncache(path)
    log.info("wrote the step store %s (%d steps, %d drives)", path, n, drives.num_rows)
    return path


def manifest_digest(manifest: JsonMapping) -> str:
    """SHA-256 of the manifest as canonical JSON: the store's summaries (the interaction
    means over the figure sample) follow from it, so an edited manifest remakes them."""
    text = json.dumps(manifest, sort_keys=True, separators=(",", ":"), allow_nan=True)
    return hashlib.sha256(text.encode()).hexdigest()


def _write(
    path: Path, batch: pa.RecordBatch, analysis_id: str, rows: int, extra: Mapping[bytes, str] = {}
) -> None:
    meta = {
        _META["version"]: FORMAT_VERSION.encode(),
        _META["id"]: analysis_id.encode(),
        _META["rows"]: str(rows).encode(),
        **{k: v.encode() for k, v in extra.items()},
    }
    batch = batch.replace_schema_metadata(meta)
    with (
        atomic_path(path) as tmp,
        pa.OSFile(str(tmp), "wb") as sink,
        pa.ipc.new_file(sink, batch.schema) as w,
    ):
        w.write_batch(batch)


def _uncache(path: Path) -> None:
    """Drop the written (and synced) file's pages from the page cache. Written, they are
    cached in large folios, and a fault maps a whole folio (1.4 MB a row on 10M steps);
    read back under ``MADV_RANDOM`` (:func:`_map`) they come a page at a time."""
    if not hasattr(os, "posix_fadvise"):  # macOS: no such call, nothing dropped
        return
    fd = os.open(path, os.O_RDONLY)
    try:
        os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
    finally:
        os.close(fd)


def _counts(columns: Mapping[str, pa.Array]) -> dict[str, int]:
    """Steps a chosen action, by action, from the dictionary-encoded action column."""
    a = columns["action"]
    counts = np.bincount(a.indices.to_numpy(), minlength=len(a.dictionary))
    return {v: int(c) for v, c in zip(a.dictionary.to_pylist(), counts.tolist(), strict=True) if c}


def drive_table(columns: Mapping[str, pa.Array]) -> pa.Table:
    """One row per drive (:data:`DRIVE_COLUMNS`) from the store's sorted columns: the
    return summed over the drive's own slice (numpy's pairwise sum, as
    ``reward[rows].sum()``: the same bits), the agreement an exact count over the steps."""
    drive = columns["drive"]
    ids = drive.dictionary
    idx = drive.indices.to_numpy()
    bounds = np.searchsorted(idx, np.arange(len(ids) + 1, dtype=idx.dtype)).astype(np.int64)
    start, stop = bounds[:-1], bounds[1:]
    steps = stop - start
    reward = columns["reward"].to_numpy()
    hit = columns["collision"].to_numpy(zero_copy_only=False)
    agrees = columns["surrogate_agrees"].to_numpy(zero_copy_only=False)
    ret = np.fromiter(
        (reward[a:b].sum() for a, b in zip(start.tolist(), stop.tolist(), strict=True)),
        np.float64,
        len(start),
    )
    agreed = np.add.reduceat(agrees, start, dtype=np.int64) if len(start) else steps
    return pa.RecordBatch.from_arrays(
        [
            ids,
            pa.array(start),
            pa.array(steps),
            pa.array(hit[stop - 1] if len(start) else np.zeros(0, bool)),
            pa.array(ret),
            pa.array(agreed / np.maximum(steps, 1)),
        ],
        names=list(DRIVE_COLUMNS),
    )


def _check_sorted(src: Path, columns: Mapping[str, pa.Array]) -> None:
    """The rows are sorted by drive, then step, as ingest writes them: the drive index relies
    on it."""
    drive = columns["drive"]
    ids = drive.dictionary.to_pylist()
    idx = drive.indices.to_numpy()
    step = columns["step"].to_numpy().astype(np.int64)
    same = idx[1:] == idx[:-1]
    if (
        any(a >= b for a, b in itertools.pairwise(ids))
        or (np.diff(idx) < 0).any()
        or (np.diff(step)[same] <= 0).any()
    ):
        raise ValueError(f"{src} is not sorted by (drive, step); remake the analysis")


def _map(path: Path) -> mmap.mmap:
    """``path`` mapped read-only with Python's mmap, whose ``madvise`` pyarrow's own
    memory map does not offer (:meth:`StepStore.release`), for reading a page at a time."""
    with open(path, "rb") as f:
        mapped = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
    # no readahead: the service reads scattered rows (docs/scale.md, "Measured behind the code")
    mapped.madvise(mmap.MADV_RANDOM)
    return mapped


def _open(path: Path, analysis_id: str) -> tuple[pa.RecordBatch, dict[bytes, bytes], mmap.mmap]:
    """The one record batch of store file ``path`` (and its mapping), validated;
    :class:`StaleStore` if it does not open, or names another format version, analysis or
    row count than it has."""
    try:
        mapped = _map(path)
        reader = pa.ipc.open_file(pa.BufferReader(pa.py_buffer(mapped)))
        meta = reader.schema.metadata or {}
        version = meta.get(_META["version"], b"").decode()
        if version != FORMAT_VERSION:
            raise StaleStore(
                f"format version {version or 'none'}, this shapdrive writes {FORMAT_VERSION}"
            )
        got = meta.get(_META["id"], b"").decode()
        if got != analysis_id:
            raise StaleStore(f"made for analysis {got or 'none'}, not {analysis_id}")
        if reader.num_record_batches != 1:
            raise StaleStore(f"{reader.num_record_batches} record batches, not 1")
        batch = reader.get_batch(0)
        batch.validate()
        rows = int(meta.get(_META["rows"], b"-1"))
    except (pa.ArrowException, OSError, ValueError, KeyError) as e:
        if isinstance(e, StaleStore):
            raise
        raise StaleStore(f"{path.name} unreadable: {e}") from None
    if rows != batch.num_rows:
        raise StaleStore(f"{path.name} has {batch.num_rows} rows, its metadata says {rows}")
    return batch, meta, mapped


def read(folder: AnalysisFolder, path: Path) -> StepStore:
    """Map the store at ``path`` (and the drives file beside it); :class:`StaleStore` if
    either does not open, names another format version, analysis or row count than it
    has, or the two do not describe the same rows."""
    m = folder.manifest
    batch, _, mapped = _open(path, m.analysis_id)
    drives, dmeta, _ = _open(path.with_name(DRIVES), m.analysis_id)
    if tuple(drives.schema.names) != DRIVE_COLUMNS:
        raise StaleStore(f"{DRIVES} has the columns {drives.schema.names}")
    try:
        counts = json.loads(dmeta.get(_META["actions"], b"").decode())
        found = json.loads(dmeta.get(_META["interactions"], b"").decode())
        inter = None if found is None else as_object(found, "the interaction means")
    except ValueError:
        raise StaleStore(f"{DRIVES} lacks the action counts or the interaction means") from None
    if dmeta.get(_META["manifest"], b"").decode() != manifest_digest(m.raw):
        raise StaleStore(f"{DRIVES} was made from another manifest.json")
    start = drives.column("start").to_numpy()
    steps = drives.column("steps").to_numpy()
    if int(steps.sum()) != batch.num_rows or (len(start) and int(start[0]) != 0):
        raise StaleStore(f"{DRIVES} does not describe the {batch.num_rows} steps")
    names = batch.schema.names
    a, f = len(m.actions), len(m.features)
    g = len(m.shap.groups)
    shapes = {"x": (f,), "q": (a,), "phi": (a, f), "se": (a, f), "group_phi": (a, g)}
    views: dict[str, np.ndarray | None] = {}
    for name, shape in shapes.items():
        views[name] = None
        if name in names:
            col = batch.column(name)
            if col.type.list_size != int(np.prod(shape)):
                raise StaleStore(
                    f"{name} has {col.type.list_size} values a row, not {np.prod(shape)}"
                )
            views[name] = col.flatten().to_numpy().reshape(len(col), *shape)
    if views["x"] is None or views["q"] is None or views["phi"] is None:
        raise StaleStore("it lacks the states, scores or SHAP values")
    table = pa.Table.from_batches([batch.select([c for c in SCALARS if c in names])])
    return StepStore(
        path,
        table,
        views["x"],
        views["q"],
        views["phi"],
        views["se"],
        views["group_phi"],
        pa.Table.from_batches([drives]),
        DriveIndex(drives.column("id"), start, steps),
        batch.column("step").to_numpy(),
        {str(k): int(v) for k, v in counts.items()},
        mapped,
        inter,
    )
