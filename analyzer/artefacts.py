"""The analysis folder's contract: its file names, column names, version and id, and one
typed reader. The analyzer writes through these names; the service, ``compare``, the
CLI and the timelines read through :class:`AnalysisFolder`, and nothing else opens the
folder's files by name. How the tables are written (row groups, parts, small files) is
:mod:`analyzer.table_io`'s; its names are re-exported here.

Feature and action names are data: the manifest's ``features``, ``actions`` and
``feature_specs`` (names, units, ranges, groups), copied from the recording's metadata.
"""

from __future__ import annotations

import hashlib
import json
import shlex
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from pydantic import ValidationError

from analyzer import manifest_schema as ms
from analyzer import table_io
from analyzer.columns import shap_column

# Re-exported, so that the stages keep writing through ``art.TableSink``, ``art.write_json``
# and the rest. ROW_GROUP_ROWS and PART_ROWS here are only copies of table_io's, which
# owns them and reads its own when a table is written: setting them here changes nothing,
# so a test that makes them small sets table_io's.
from analyzer.table_io import PART_ROWS as PART_ROWS
from analyzer.table_io import ROW_GROUP_ROWS as ROW_GROUP_ROWS
from analyzer.table_io import TableSink as TableSink
from analyzer.table_io import dataset_dir as dataset_dir
from analyzer.table_io import part_name as part_name
from analyzer.table_io import write_json as write_json
from analyzer.table_io import write_parquet as write_parquet
from infra.ids import validate_id
from infra.jsontypes import JsonMapping, JsonObject, as_object, as_str
from recorder.features import FeatureSpec
from recorder.schema import policy_outputs, score_label

if TYPE_CHECKING:
    import pyarrow as pa  # slow to import; untyped (no py.typed)

    from analyzer.forest import FlatForest

ANALYSIS_VERSION = ms.SCHEMA_VERSION
"""The manifest's version, which enters the analysis id. Version 2 names the scenario
(``env_id``, ``feature_specs``: names, units, ranges) for any env; a folder of version 1
(car-following only) opens migrated (:func:`analyzer.manifest_schema.migrate`). A version-2
manifest without ``network`` and ``outputs`` is a DQN's, read and served as one."""

MANIFEST = "manifest.json"
STEPS = "steps.parquet"
BACKGROUND = "background.parquet"
IMPORTANCE = "importance.parquet"
INTERACTIONS = "interactions.parquet"
FIDELITY = "fidelity.json"
FAITHFULNESS = "faithfulness.parquet"
FAITHFULNESS_SUMMARY = "faithfulness.json"
SURROGATE = "surrogate.skops"
SURROGATE_TREES = "surrogate_trees.npz"
SURROGATE_VIPER = "surrogate_viper.skops"
"""The VIPER tree (:mod:`analyzer.viper`), where the analysis ran the closed loop."""
SURROGATE_VIPER_TREE = "surrogate_viper_tree.npz"
"""The same tree, flattened like the forest (served, and read for its rules)."""
MODEL = "model.zip"
SCENE = "scene.parquet"
OUTCOMES = "outcomes.parquet"
"""One row per branched (drive, step, action): what that action would have led to."""
VEHICLES = "vehicles.parquet"
"""One row per (step, action, observation row): the row's exact group value, put on the
vehicle that filled it (:mod:`analyzer.vehicles`); only for recordings that name them."""
VALUE_SHAP = "value_shap.parquet"
"""Shapley values of the critic's V(s) at every step (PPO, A2C; :mod:`.pipeline.value_shap`)."""
OUTCOME_SHAP = "outcome_shap.parquet"
"""One row per branched (drive, step): the local outcome Shapley values."""
SCENE_SHAP = "scene_shap.parquet"
"""One row per (drive, step, player vehicle, output): the world-level vehicle game's exact
Shapley value (:mod:`analyzer.scene_game`), ``--scene-shap``'s steps."""
CRASHES = "crashes.parquet"
"""One row per crashed drive: its crash, its critical decision and its replay status."""
OUTCOME_IMPORTANCE = "outcome_importance.parquet"
"""One row per (player, kind): the global outcome Shapley values (SVERL's performance game,
``--outcome-importance``), for the mean return and the collision rate."""
OUTCOME_COALITIONS = "outcome_coalitions.parquet"
"""One row per coalition driven: who it sees and its v(C), per episode and on average."""
BRANCH_FIELDS = (
    ("recorded", "bool"),
    ("return_to_go", "float64"),
    ("discounted_return", "float64"),
    ("crashed", "bool"),
    ("crash_step", "int64"),
    ("min_gap", "float64"),
    ("min_thw", "float64"),
    ("length", "int64"),
)
"""What ``B(t, a)`` led to, per action: ``outcomes.parquet``'s columns after drive, step and
action (:mod:`analyzer.replay`), with their Arrow types."""

CRASH_FIELDS = (
    ("drive", "string"),
    ("crash_step", "int64"),
    ("critical_step", "int64"),
    ("chosen_action", "string"),
    ("avoiding_actions", "list<string>"),
    ("replay_status", "string"),
)
"""``crashes.parquet``'s columns, with their Arrow types."""
TIMELINES = "timelines"
FIGURES = "figures"

REQUIRED = (MANIFEST, MODEL, STEPS, BACKGROUND, SURROGATE_TREES, SURROGATE, FIDELITY)
"""What every complete analysis holds (the scene, timelines and figures are optional)."""

UNHASHED = (f"{TIMELINES}/", "cache/")
"""Prefixes of derived caches outside the manifest's hashes: timelines and the step store
(:mod:`analyzer.step_store`) are made from the Parquet on demand, so they may be added or
rewritten without altering the analysis."""

EXPLAINED_ACTION = "explained_action"
"""The action whose Q-value a row of ``interactions.parquet`` explains; ``steps.parquet``'s
``action`` is the one the DQN chose. Distinct names let the two join on (drive, step)."""

POLICY_LABELS = {"qrdqn": "QR-DQN"}
"""How texts name an algorithm whose name is not its upper case (``dqn``: ``DQN``)."""

REMAKE = "shapdrive analyze {inputs} --out {folder}{flags} --overwrite"


def remake_command(folder: Path) -> str:
    """The command that remakes ``folder``: with the recorded inputs and flags where its
    manifest still reads, else with ``DRIVES`` for the user to fill in."""
    inputs, flags = "DRIVES", ""
    try:
        raw = json.loads((folder / MANIFEST).read_text())
        paths = [str(i["path"]) for i in raw["inputs"]]
        if paths:
            inputs = " ".join(shlex.quote(p) for p in paths)
        flags = "".join(f" {shlex.quote(str(f))}" for f in raw.get("flags", []))
    except (OSError, ValueError, KeyError, TypeError):
        pass
    return REMAKE.format(inputs=inputs, folder=shlex.quote(str(folder)), flags=flags)


def recorded_ranges(features: Sequence[str], x: np.ndarray) -> dict[str, tuple[float, float]]:
    """Each feature's smallest and largest recorded value over the states ``x (n, M)``:
    equal for a feature that never varies (car-following's ``ego_vy``). Ingest stores them
    in the manifest (``recorded_ranges``); a reader of an older analysis computes them."""
    if not len(x):
        return {}
    lo, hi = x.min(axis=0), x.max(axis=0)
    return {f: (float(a), float(b)) for f, a, b in zip(features, lo, hi, strict=True)}


def timeline_name(drive: str) -> str:
    return f"{TIMELINES}/{validate_id(drive, 'drive')}.rrd"


def analysis_id(model_sha256: str, input_sha256s: Sequence[str], settings: JsonMapping) -> str:
    """A content id: the same model, inputs and settings give the same id."""
    key = json.dumps(
        {
            "model": model_sha256,
            "inputs": sorted(input_sha256s),
            **dict(settings),
            "version": ANALYSIS_VERSION,
        },
        sort_keys=True,
    )
    return hashlib.sha256(key.encode()).hexdigest()[:16]


def hashed(name: str) -> bool:
    """Whether the manifest's ``artefacts`` hashes cover this relative path."""
    return not name.startswith(UNHASHED)


class AnalysisFileError(FileNotFoundError):
    """A file of the analysis is missing or altered; the message names it and the
    command that remakes the folder."""


class UnknownDrive(LookupError, ValueError):
    """A drive id the analysis does not hold; the message gives examples."""


@dataclass(frozen=True)
class Manifest:
    """``manifest.json`` read through its typed model: :attr:`model` is the
    :class:`analyzer.manifest_schema.Manifest` (validated when this is made, so a key that
    is missing or of the wrong type raises ``pydantic.ValidationError`` here, not in a
    reader), :attr:`raw` the same data as JSON. The properties are what the readers share
    (names, units, ranges, the policy's outputs), with the defaults of older analyses."""

    raw: JsonObject
    model: ms.Manifest = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "model", ms.load_manifest(self.raw))

    @property
    def analysis_id(self) -> str:
        return self.model.analysis_id

    @property
    def model_sha256(self) -> str:
        return self.model.model_sha256

    @property
    def env_id(self) -> str:
        return self.model.env_id

    @property
    def env_config(self) -> JsonObject:
        return dict(self.model.env_config)

    @property
    def features(self) -> tuple[str, ...]:
        return tuple(self.model.features)

    @property
    def actions(self) -> tuple[str, ...]:
        return tuple(self.model.actions)

    @property
    def seed(self) -> int:
        return self.model.seed

    @property
    def steps(self) -> int:
        return self.model.steps

    @property
    def shap(self) -> ms.Shap:
        """The SHAP stage's record: its method, groups, residuals, sampling."""
        return self.model.shap

    @property
    def baseline(self) -> ms.Baseline:
        return self.model.baseline

    @property
    def outputs(self) -> list[JsonObject]:
        """The policy's recorded outputs as the recording named them; an analysis made
        before they were named is a DQN's ``q_<Action>``."""
        if self.model.outputs is not None:
            return [o.dump() for o in self.model.outputs]
        return policy_outputs("dqn", self.actions)

    @property
    def score_columns(self) -> list[str]:
        """The action scores' columns (``q_*`` or ``logit_*``), in action order."""
        return [
            as_str(o["name"], "outputs.name") for o in self.outputs if o["kind"] in ("q", "logit")
        ]

    @property
    def score_label(self) -> str:
        """How texts name an action's score: ``Q`` (DQN, QR-DQN) or ``logit`` (PPO, A2C)."""
        return score_label(self.outputs)

    @property
    def algo(self) -> str:
        """The policy's algorithm (``dqn``, ``qrdqn``, ``ppo``, ``a2c``)."""
        return self.model.network.algo if self.model.network is not None else "dqn"

    @property
    def policy_label(self) -> str:
        """The algorithm as texts name it: ``DQN``, ``QR-DQN``, ``PPO``, ``A2C``."""
        return POLICY_LABELS.get(self.algo, self.algo.upper())

    @property
    def vehicle_rows(self) -> tuple[str, ...]:
        """The observation rows whose vehicle each step names (``vehicle_<row>`` columns of
        ``steps.parquet``); empty for recordings before schema version 4."""
        return tuple(self.model.vehicle_rows or ())

    @cached_property
    def feature_specs(self) -> tuple[FeatureSpec, ...]:
        return tuple(FeatureSpec.from_dict(f.dump()) for f in self.model.feature_specs)

    @property
    def selected(self) -> tuple[str, ...]:
        return tuple(self.model.selection.selected)

    @property
    def groups(self) -> dict[str, list[str]]:
        return dict(self.model.groups or {})

    @property
    def ranges(self) -> dict[str, tuple[float | None, float | None]]:
        """The values a what-if state may take, per feature (None: unbounded)."""
        return {f.name: (f.low, f.high) for f in self.feature_specs}

    @property
    def recorded_ranges(self) -> dict[str, tuple[float, float]] | None:
        """Each feature's ``(min, max)`` over the recorded steps, as ingest measured them;
        None for an analysis made before ingest did (compute them from the steps)."""
        section = self.model.recorded_ranges
        if section is None:
            return None
        return {f: (float(lo), float(hi)) for f, (lo, hi) in section.items()}

    @property
    def units(self) -> dict[str, str]:
        return {f.name: f.unit for f in self.feature_specs}

    @property
    def example(self) -> dict[str, float]:
        """A state to show in examples: the paper's instance where the features are
        car-following's, else the median recorded state; in feature order (the manifest's
        keys are sorted)."""
        state = self.model.example_state
        return {f: float(state[f]) for f in self.features}

    @property
    def label(self) -> str:
        """A short human name: the env and its reward, e.g. ``car-following-v0, paper``."""
        reward = self.env_config.get("reward")
        return self.env_id + (f", {reward} reward" if reward else "")

    # -- outcomes ------------------------------------------------------------------------

    @property
    def outcomes(self) -> JsonObject | None:
        """The outcomes stage's section; None where the analysis has none (made before
        the stage, or with ``--outcomes none``)."""
        section = self.model.outcomes
        return section.dump() if section is not None else None

    @property
    def outcome_players(self) -> tuple[str, ...]:
        """The players of the outcome game, in the order of its columns: the groups where
        the stage used groups, else the features; none without outcomes."""
        section = self.model.outcomes
        if section is None:
            return ()
        if section.players == "groups":
            return tuple(self.model.shap.groups or self.groups)
        return self.features


def read_manifest(folder: Path) -> Manifest:
    """``folder``'s manifest, migrated from the version it was written in
    (:func:`analyzer.manifest_schema.migrate`) and validated; an unknown version or a key
    that does not validate is an :class:`AnalysisFileError` naming the key and the
    command that remakes the folder."""
    raw = json.loads((folder / MANIFEST).read_text())
    try:
        return Manifest(ms.migrate(raw))
    except ms.UnknownVersion as e:
        raise AnalysisFileError(f"{folder}: {e}. Re-run `{remake_command(folder)}`") from e
    except ValidationError as e:
        where = ".".join(str(p) for p in e.errors()[0]["loc"])
        raise AnalysisFileError(
            f"{folder}/{MANIFEST} does not read as a version-{ANALYSIS_VERSION} manifest "
            f"({e.error_count()} errors, the first at {where}: {e.errors()[0]['msg']}); "
            f"remake it with `{remake_command(folder)}`"
        ) from e


class AnalysisFolder:
    """An analysis folder, checked on opening: its manifest has this version, and each
    file of ``require`` is there. Errors name the file and how to remake it."""

    def __init__(self, folder: str | Path, *, require: Sequence[str] = (MANIFEST,)) -> None:
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise AnalysisFileError(
                f"analysis folder {self.folder} does not exist; make one with "
                f"`{remake_command(self.folder)}`"
            )
        for name in require:
            self.require(name)
        self.manifest = read_manifest(self.folder)

    def path(self, name: str) -> Path:
        return self.folder / name

    def require(self, name: str) -> Path:
        """The file ``name``, or for a table written as a dataset, its folder of parts."""
        path = self.folder / name
        parts = self.folder / dataset_dir(name)
        if name.endswith(".parquet") and not path.exists() and (parts / part_name(0)).is_file():
            return parts
        if not path.is_file():
            raise AnalysisFileError(
                f"{self.folder} is not a complete analysis: it lacks {name}; remake it with "
                f"`{remake_command(self.folder)}`"
            )
        return path

    def has(self, name: str) -> bool:
        return (self.folder / name).is_file() or (
            name.endswith(".parquet") and (self.folder / dataset_dir(name) / part_name(0)).is_file()
        )

    def verify(self) -> None:
        """Every artefact the manifest lists has the sha256 it lists. Timelines are a cache
        (:data:`UNHASHED`): entries for them, which older manifests list, are ignored, and
        so are extra or rewritten ``.rrd`` files."""
        from recorder.qnet import sha256_file  # lazy: torch-free, but only to verify

        expected = self.manifest.model.artefacts
        if not expected:
            raise AnalysisFileError(
                f"{self.folder}/{MANIFEST} lists no artefact hashes; re-run "
                f"`{remake_command(self.folder)}`"
            )
        for name, sha in expected.items():
            if not hashed(name):
                continue
            path = self.require(name)
            got = sha256_file(path)
            if got != sha:
                raise AnalysisFileError(
                    f"{path} has sha256 {got[:12]}, the manifest says {sha[:12]}: the "
                    f"analysis was altered; remake it with `{remake_command(self.folder)}`"
                )

    # -- tables --------------------------------------------------------------------------

    def read_steps(
        self,
        columns: Sequence[str] | None = None,
        filters: Sequence[tuple[object, ...]] | None = None,
    ) -> pa.Table:
        """The steps table, or the rows that pass ``filters`` (pyarrow's DNF, e.g.
        ``[("drive", "=", ID)]``, applied while reading)."""
        import pyarrow.parquet as pq  # slow to import: only where a table is read

        return pq.read_table(
            self.require(STEPS),
            columns=list(columns) if columns else None,
            filters=list(filters) if filters else None,
        )

    def read_scene(self, filters: Sequence[tuple[object, ...]] | None = None) -> pa.Table | None:
        import pyarrow.parquet as pq  # as in read_steps

        if not self.has(SCENE):
            return None
        return pq.read_table(self.require(SCENE), filters=list(filters) if filters else None)

    def read_vehicles(self, filters: Sequence[tuple[object, ...]] | None = None) -> pa.Table | None:
        """``vehicles.parquet`` (or the rows that pass ``filters``), or None where the
        recording named no vehicle per observation row."""
        import pyarrow.parquet as pq  # as in read_steps

        if not self.has(VEHICLES):
            return None
        return pq.read_table(self.require(VEHICLES), filters=list(filters) if filters else None)

    def drives(self) -> list[str]:
        """The drive ids, in the steps table's order."""
        import pyarrow.compute as pc  # slow to import, likewise

        ids = pc.unique(self.read_steps(columns=["drive"]).column("drive")).to_pylist()
        return [str(d) for d in ids]

    def read_drive(self, drive: str) -> tuple[pa.Table, pa.Table | None]:
        """One drive's ``(steps, scene or None)``, read with a filter so that the rest of
        a large analysis stays on disk; :class:`UnknownDrive` if it has no steps."""
        validate_id(drive, "drive")
        where = [("drive", "=", drive)]
        steps = self.read_steps(filters=where)
        if steps.num_rows == 0:
            known = self.drives()
            raise UnknownDrive(
                f"unknown drive {drive!r}; the analysis has {len(known)} drives, e.g. {known[:3]}"
            )
        return steps, self.read_scene(filters=where)

    def read_background(self) -> tuple[np.ndarray, np.ndarray]:
        """The SHAP baseline ``(states (B, M), weights (B,))`` in feature order."""
        import pyarrow.parquet as pq  # as in read_steps

        # ParquetFile, not read_table: one small file needs no pyarrow.dataset to import
        bg = pq.ParquetFile(self.require(BACKGROUND)).read()
        states = np.column_stack(
            [bg.column(f).to_numpy().astype(np.float64) for f in self.manifest.features]
        )
        return states, bg.column("weight").to_numpy().astype(np.float64)

    def read_fidelity(self) -> JsonObject:
        return as_object(json.loads(self.require(FIDELITY).read_text()), FIDELITY)

    def iter_table(self, name: str, columns: Sequence[str]) -> Iterator[pa.RecordBatch]:
        """Table ``name``'s record batches in row order (a file or a folder of parts)."""
        import pyarrow.parquet as pq  # as in read_steps

        path = self.require(name)
        for file in sorted(path.glob("part-*.parquet")) if path.is_dir() else [path]:
            yield from pq.ParquetFile(file).iter_batches(
                table_io.ROW_GROUP_ROWS, columns=list(columns)
            )

    def read_forest(self) -> FlatForest:
        from analyzer.forest import FlatForest  # its numba kernels are slow to import

        return FlatForest.load_npz(self.require(SURROGATE_TREES))

    def read_viper(self) -> FlatForest | None:
        """The VIPER tree, flattened (a one-tree :class:`FlatForest`), or None."""
        from analyzer.forest import FlatForest  # as in read_forest

        if not self.has(SURROGATE_VIPER_TREE):
            return None
        return FlatForest.load_npz(self.path(SURROGATE_VIPER_TREE))

    # -- outcomes: absent from older analyses, so None, not an error -------------------

    def read_outcomes(self, drive: str | None = None) -> pa.Table | None:
        """``outcomes.parquet`` (one row per branched drive, step and action), or one
        drive's rows; None if the analysis has no outcomes."""
        return self._read_outcome_table(OUTCOMES, drive)

    def read_outcome_shap(self, drive: str | None = None) -> pa.Table | None:
        """``outcome_shap.parquet`` (one row per branched drive and step), or one drive's
        rows; None if the analysis has no outcomes."""
        return self._read_outcome_table(OUTCOME_SHAP, drive)

    def read_crashes(self, drive: str | None = None) -> pa.Table | None:
        """``crashes.parquet`` (one row per crashed drive), or that drive's row (none if it
        did not crash); None if the analysis has no outcomes."""
        return self._read_outcome_table(CRASHES, drive)

    def _read_outcome_table(self, name: str, drive: str | None) -> pa.Table | None:
        import pyarrow.parquet as pq  # as in read_steps

        if not self.has(name):
            return None
        where = None if drive is None else [("drive", "=", validate_id(drive, "drive"))]
        return pq.read_table(self.require(name), filters=where)

    def has_outcomes(self) -> bool:
        """Whether the analysis branched its crashes (``--outcomes`` other than ``none``,
        in an analysis made since the outcomes stage)."""
        return self.manifest.model.outcomes is not None and self.has(CRASHES)

    def read_outcome_importance(self) -> pa.Table | None:
        """``outcome_importance.parquet`` (global outcome Shapley values), or None where the
        analysis was made without ``--outcome-importance``."""
        return self._read_outcome_table(OUTCOME_IMPORTANCE, None)

    # -- arrays of a steps table ---------------------------------------------------------

    def states(self, steps: pa.Table) -> np.ndarray:
        """``(n, M)`` float64, in feature order."""
        return np.column_stack(
            [steps.column(f).to_numpy().astype(np.float64) for f in self.manifest.features]
        )

    def scores(self, steps: pa.Table) -> np.ndarray:
        """``(n, A)`` float64 action scores (Q-values or logits), in action order."""
        return np.column_stack(
            [steps.column(c).to_numpy().astype(np.float64) for c in self.manifest.score_columns]
        )

    def shap_values(self, steps: pa.Table) -> np.ndarray:
        """``(n, A, M)`` float64."""
        m = self.manifest
        return np.stack(
            [
                np.column_stack([steps.column(shap_column(a, f)).to_numpy() for f in m.features])
                for a in m.actions
            ],
            axis=1,
        )

    def base_values(self) -> np.ndarray:
        """``(A,)``: v(empty) of each action, from the manifest."""
        base = self.manifest.model.baseline.base_values
        return np.array([float(base[a]) for a in self.manifest.actions])

    def timeline(self, drive: str) -> Path:
        """The path of a drive's timeline inside this folder (the id checked first)."""
        folder = (self.folder / TIMELINES).resolve()
        path = (self.folder / timeline_name(drive)).resolve()
        if path.parent != folder:
            raise ValueError(f"drive id {drive!r} does not name a file inside {folder}")
        return path
