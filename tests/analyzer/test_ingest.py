"""Loading drive files: two decoders agree, and bad inputs are refused with a clear error."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from analyzer.ingest import _read_python, _rows_as_null, load
from recorder.envs.car_following import ACTIONS, FEATURES
from recorder.reader import DriveFileError
from recorder.reward import REWARD_TERMS
from recorder.schema import STEP_TOPIC


@pytest.fixture(scope="module")
def sample() -> Path:
    return Path(__file__).resolve().parents[2] / "data" / "drives" / "sample.mcap"


@pytest.fixture(scope="module")
def sample_v1() -> Path:
    """The sample as first shipped: schema version 1, no vehicle ids (kept to read old files)."""
    return Path(__file__).resolve().parents[1] / "data" / "drives" / "sample_v1.mcap"


@pytest.mark.parametrize(("name", "version"), [("sample", "4"), ("sample_v1", "1")])
def test_rerun_reader_equals_protobuf_decoder(
    name: str, version: str, request: pytest.FixtureRequest
) -> None:
    """rerun's Rust reader and the protobuf classes decoded from the file's own embedded
    schema give the same table, on the shipped sample and on its version-1 recording."""
    from recorder.reader import read_raw

    sample: Path = request.getfixturevalue(name)
    ds = load([sample])
    raw = read_raw(sample, topics=(STEP_TOPIC,))
    ours = _read_python(sample, STEP_TOPIC, raw, ds.spec)
    ours = _rows_as_null(ours.sort_by([("drive", "ascending"), ("step", "ascending")]), ds.spec)
    assert ds.steps.equals(ours)
    assert ds.sources[0].metadata["schema_version"] == version
    assert [f.unit for f in ds.spec.features] == ["m", "m/s", "m/s", "m/s", "m/s"]
    assert ds.features == ("d", "ego_vx", "ego_vy", "front_vx", "front_vy")
    assert ds.actions == ("Slower", "Idle", "Faster")
    assert ds.steps.num_rows >= 1000
    assert ds.env_config["reward"] == "paper"
    assert ds.sources[0].status == "complete" and not ds.sources[0].recovered


def test_sliced_reading_equals_whole(sample: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import analyzer.ingest as ingest

    whole = load([sample]).steps
    monkeypatch.setattr(ingest, "SLICE_STEPS", 10)
    sliced = load([sample], workers=3).steps
    assert sliced.equals(whole)


def test_folder_input_and_sorted_rows(sample: Path, tmp_path: Path) -> None:
    shutil.copy(sample, tmp_path / "a.mcap")
    ds = load([tmp_path])
    drive = np.asarray(ds.steps.column("drive").to_pylist())
    step = ds.steps.column("step").to_numpy()
    order = np.lexsort((step, drive))
    assert np.array_equal(order, np.arange(len(order)))


def test_recovers_a_part_file_with_a_warning(sample: Path, tmp_path: Path) -> None:
    part = tmp_path / "cut.mcap.part"
    data = sample.read_bytes()
    part.write_bytes(data[: len(data) // 2])
    ds = load([part])
    assert 0 < ds.steps.num_rows < load([sample]).steps.num_rows
    assert ds.sources[0].recovered and "recovered" in ds.warnings[0]
    assert str(ds.steps.num_rows) in ds.warnings[0]


def test_same_file_twice_is_refused(sample: Path, tmp_path: Path) -> None:
    shutil.copy(sample, tmp_path / "copy.mcap")
    with pytest.raises(DriveFileError, match="appears twice"):
        load([sample, tmp_path / "copy.mcap"])


def test_different_models_are_refused(tmp_path: Path, sample: Path, safe_gap_model: Path) -> None:
    from recorder.record import RecordConfig, record

    (other,) = record(RecordConfig(model=safe_gap_model, out=tmp_path, drives=1))
    with pytest.raises(DriveFileError, match="one model at a time"):
        load([sample, other.path])


def test_foreign_and_corrupt_files(tmp_path: Path, sample: Path) -> None:
    from mcap.writer import Writer

    foreign = tmp_path / "foreign.mcap"
    with open(foreign, "wb") as f:
        w = Writer(f)
        w.start()
        w.finish()
    with pytest.raises(DriveFileError, match="not one written by `shapdrive record`"):
        load([foreign])
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 50)
    with pytest.raises(DriveFileError):
        load([junk])
    cut = tmp_path / "cut.mcap"  # named complete, but its summary is gone
    cut.write_bytes(sample.read_bytes()[:-5000])
    with pytest.raises(
        DriveFileError, match=r"rename it to cut\.mcap\.part and run `shapdrive recover"
    ):
        load([cut])


def test_unknown_schema_version(tmp_path: Path, sample: Path) -> None:
    from mcap.writer import Writer

    p = tmp_path / "future.mcap"
    with open(p, "wb") as f:
        w = Writer(f)
        w.start()
        w.add_metadata("shapdrive", {"schema_version": "99"})
        w.finish()
    with pytest.raises(DriveFileError, match="schema version '99'"):
        load([p])


def test_non_finite_state_names_drive_and_step(tmp_path: Path, paper_model: Path) -> None:
    from recorder.schema import message_classes
    from recorder.writer import DriveFileWriter

    step_cls, _ = message_classes(FEATURES, ACTIONS, REWARD_TERMS, None, ROWS)
    meta = _meta_of(paper_model)
    p = tmp_path / "nan.mcap"
    with DriveFileWriter(p, meta, paper_model.read_bytes()) as w:
        for i, d in enumerate([10.0, float("nan")]):
            w.step(step_cls(drive="x-0", step=i, t=float(i), d=d, ego_vx=20.0), None, i * 10**9)
        w.finish({"status": "complete"})
    with pytest.raises(DriveFileError, match="non-finite d = nan at drive x-0 step 1"):
        load([p])


def test_tampered_model_attachment(tmp_path: Path, paper_model: Path, safe_gap_model: Path) -> None:
    p = _one_step_file(tmp_path / "swap.mcap", paper_model, safe_gap_model.read_bytes(), ROWS)
    with pytest.raises(DriveFileError, match="does not match the recorded sha256"):
        load([p])


def test_messages_without_the_fields_the_header_names(tmp_path: Path, paper_model: Path) -> None:
    """A file whose header (schema version 4) names the rows' vehicles but whose messages
    were made without those fields: a clear error naming them, not a KeyError."""
    p = _one_step_file(tmp_path / "mixed.mcap", paper_model, paper_model.read_bytes(), ())
    with pytest.raises(DriveFileError, match="lack vehicle_leader, vehicle_ego, which its"):
        load([p])


ROWS = ("leader", "ego")
"""car-following's observation rows, whose vehicle each step names (schema version 4)."""


def _one_step_file(p: Path, model: Path, attached: bytes, rows: tuple[str, ...]) -> Path:
    """A complete file of one step, with ``model``'s header, ``attached`` as its model and
    steps that name the vehicles of ``rows`` (none: messages without those fields)."""
    from recorder.schema import message_classes
    from recorder.writer import DriveFileWriter

    step_cls, _ = message_classes(FEATURES, ACTIONS, REWARD_TERMS, None, rows)
    with DriveFileWriter(p, _meta_of(model), attached) as w:
        w.step(step_cls(drive="x-0", step=0, d=10.0, ego_vx=20.0), None, 0)
        w.finish({"status": "complete"})
    return p


def _meta_of(model: Path) -> dict[str, str]:
    from recorder.qnet import load_qnet
    from recorder.record import RecordConfig, describe_env, policy_record, session_metadata

    m = load_qnet(model)
    cfg = RecordConfig(model=model, out=Path("unused"))
    spec = describe_env(m.meta["env_id"], m.meta["env_config"])
    return session_metadata(cfg, spec, m.sha256, "test", policy_record(m))


def test_arrow_table_types(sample: Path) -> None:
    s = load([sample]).steps
    assert s.schema.field("d").type == pa.float32()
    assert s.schema.field("action").type == pa.int32()
    assert s.schema.field("drive").type == pa.string()


def test_version_1_and_3_files_hold_the_same_drives(
    tmp_path: Path, sample_v1: Path, paper_model: Path
) -> None:
    """The sample as first shipped is a version-1 file; the same drives recorded today (version 4)
    read back as the same table, with the same names, units and ranges and outputs, and
    beside them the vehicle in each observation row."""
    import pyarrow.compute as pc

    from recorder.record import RecordConfig, record

    (r,) = record(RecordConfig(model=paper_model, out=tmp_path, drives=2, seed=0))
    v1, v2 = load([sample_v1]), load([r.path])
    assert v1.sources[0].metadata["schema_version"] == "1"
    assert v2.sources[0].metadata["schema_version"] == "4"
    assert v1.outputs == v2.outputs and v1.score_fields == [f"q_{a}" for a in v1.actions]
    ids = pa.array(sorted(set(v2.steps.column("drive").to_pylist())))
    same = v1.steps.filter(pc.is_in(v1.steps.column("drive"), value_set=ids))
    assert v2.steps.column_names == [*same.column_names, *(f"vehicle_{r}" for r in ROWS)]
    assert same.equals(v2.steps.select(same.column_names))
    assert v1.spec.vehicle_rows == () and v2.spec.vehicle_rows == ROWS
    drop_groups = [type(f)(**{**f.to_dict(), "group": None}) for f in v2.spec.features]
    assert v1.spec.features == tuple(drop_groups) and v1.spec.actions == v2.spec.actions


def test_shipped_sample_is_its_version_1_drives_recorded_now(sample: Path, sample_v1: Path) -> None:
    """``make sample`` re-recorded the version-1 sample: the same 40 drives, step for step,
    with the vehicle in each observation row beside them."""
    v1, now = load([sample_v1]), load([sample])
    assert now.sources[0].metadata["schema_version"] == "4" and now.spec.vehicle_rows == ROWS
    assert now.steps.num_rows == v1.steps.num_rows == 1564
    assert v1.steps.equals(now.steps.select(v1.steps.column_names))
    assert now.steps.column("vehicle_leader").null_count < now.steps.num_rows
