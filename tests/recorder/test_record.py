"""Recording: round trips through mcap's own reader, the rerun checker, crash safety."""

from __future__ import annotations

import json
import os
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from infra.seeding import episode_seeds
from recorder.envs.car_following import ACTIONS, ENV_ID, FEATURES
from recorder.policies import ModelPolicy
from recorder.qnet import load_qnet, sha256_file
from recorder.reader import DriveFileError, decode, read_raw, read_session
from recorder.record import RecordConfig, record
from recorder.reward import REWARD_TERMS
from recorder.rollout import rollout
from recorder.schema import EVENT_TOPIC, SCENE_TOPIC, STEP_TOPIC, q_field

RERUN = Path(sys.executable).with_name("rerun")


def rerun_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([str(RERUN), *args], capture_output=True, text=True, timeout=120)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory, paper_model: Path) -> list[Path]:
    out = tmp_path_factory.mktemp("rec")
    results = record(RecordConfig(model=paper_model, out=out, drives=3, seed=5, workers=1))
    return [r.path for r in results]


def decoded(path: Path, topic: str) -> list:
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        return [m for _, ch, _, m in reader.iter_decoded_messages(topics=[topic])]


def test_round_trip_every_field(recorded: list[Path], paper_model: Path) -> None:
    """Decoded with mcap's reader and the file's own embedded schema, equal to a fresh rollout."""
    (path,) = recorded
    msgs = decoded(path, STEP_TOPIC)
    env = gym.make(ENV_ID, config=load_qnet(paper_model).meta["env_config"])
    policy = ModelPolicy(paper_model)
    expected = []
    for seed in episode_seeds(5, 3):
        expected.extend(rollout(env, policy, seed))
    assert len(msgs) == len(expected)
    drives = sorted({m.drive for m in msgs})
    assert len(drives) == 3
    for m, s in zip(msgs, expected, strict=True):
        assert m.step == s.index and m.t == s.t
        np.testing.assert_array_equal([getattr(m, f) for f in FEATURES], s.state)
        np.testing.assert_array_equal([getattr(m, q_field(a)) for a in ACTIONS], s.q)
        assert m.action == s.action and m.greedy
        assert m.reward == s.reward
        assert [getattr(m, t) for t in REWARD_TERMS] == [s.terms[t] for t in REWARD_TERMS]
        assert (m.collision, m.terminated, m.truncated) == (s.crashed, s.terminated, s.truncated)


def test_events_scene_metadata_attachment(recorded: list[Path], paper_model: Path) -> None:
    (path,) = recorded
    events = decoded(path, EVENT_TOPIC)
    steps = decoded(path, STEP_TOPIC)
    assert [e.kind for e in events] == [0, 1] * 3
    for start, end in zip(events[::2], events[1::2], strict=True):
        own = [s for s in steps if s.drive == start.drive]
        assert end.drive == start.drive and end.length == len(own)
        assert end.episode_return == pytest.approx(sum(s.reward for s in own))
        assert end.outcome == ("collision" if own[-1].collision else "truncated")
    scenes = decoded(path, SCENE_TOPIC)
    assert len(scenes) == len(steps)
    assert [e.id for e in scenes[0].entities][:2] == ["car_0", "car_1"]  # ids for the drive
    assert [e.metadata[0].value for e in scenes[0].entities][:2] == ["ego", "leader"]
    assert all(len(s.entities) == 3 and len(s.entities[0].cubes) == 1 for s in scenes)
    with open(path, "rb") as f:
        reader = make_reader(f)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        atts = list(reader.iter_attachments())
    md = meta["shapdrive"]
    assert json.loads(md["features"]) == list(FEATURES)
    assert json.loads(md["actions"]) == list(ACTIONS)
    assert md["env_id"] == ENV_ID and md["seed"] == "5" and md["schema_version"] == "4"
    assert json.loads(md["vehicle_rows"]) == ["leader", "ego"]
    assert json.loads(md["env_config"])["reward"] == "paper"
    assert "torch" in json.loads(md["package_versions"])
    assert md["model_sha256"] == sha256_file(paper_model)
    (att,) = atts
    assert att.name == "model.zip" and att.data == paper_model.read_bytes()
    assert json.loads(meta["shapdrive.session_end"]["status"]) == "complete"


def test_log_time_is_simulated_time(recorded: list[Path]) -> None:
    (path,) = recorded
    with open(path, "rb") as f:
        times = [
            (m.log_time, ch.topic) for _, ch, m in make_reader(f).iter_messages(topics=[STEP_TOPIC])
        ]
    ns = np.array([t for t, _ in times])
    assert np.all(np.diff(ns) > 0) and ns[0] == 0
    gaps = set(np.diff(ns).tolist())
    assert gaps <= {1_000_000_000, 2_000_000_000}  # 1 s steps; 1 s + 1 s between drives


def test_rerun_mcap_check(recorded: list[Path]) -> None:
    for path in recorded:
        r = rerun_cli("mcap", "check", str(path))
        assert r.returncode == 0, r.stderr


def test_q_values_are_the_q_network_output(recorded: list[Path], paper_model: Path) -> None:
    from stable_baselines3 import DQN

    sb3 = DQN.load(paper_model, device="cpu")  # our own shipped file
    msgs = list(decode(read_raw(recorded[0]), STEP_TOPIC))
    states = np.array([[getattr(m, f) for f in FEATURES] for m in msgs], dtype=np.float32)
    q = np.array([[getattr(m, q_field(a)) for a in ACTIONS] for m in msgs], dtype=np.float32)
    with torch.no_grad():
        want = sb3.q_net(torch.as_tensor(states)).numpy()
    np.testing.assert_allclose(q, want, rtol=0, atol=1e-6)
    np.testing.assert_array_equal([m.action for m in msgs], np.argmax(want, axis=1))


@pytest.mark.slow  # records twice, then with two worker processes
def test_same_seed_same_messages_whatever_the_workers(
    tmp_path: Path, recorded: list[Path], paper_model: Path
) -> None:
    again = record(RecordConfig(model=paper_model, out=tmp_path / "a", drives=3, seed=5))
    assert again[0].path.read_bytes() == recorded[0].read_bytes()  # byte-identical
    two = record(RecordConfig(model=paper_model, out=tmp_path / "b", drives=3, seed=5, workers=2))
    assert len(two) == 2

    def by_drive(paths: list[Path]) -> dict[str, list[bytes]]:
        out: dict[str, list[bytes]] = {}
        for p in paths:
            for _, data in read_raw(p).messages[STEP_TOPIC]:
                msg = next(decode_one(data))
                out.setdefault(msg.drive, []).append(data)
        return out

    assert by_drive(recorded) == by_drive([r.path for r in two])


def decode_one(data: bytes):
    from recorder.schema import message_classes

    yield message_classes(FEATURES, ACTIONS, REWARD_TERMS)[0].FromString(data)


def test_epsilon_takes_random_actions(tmp_path: Path, paper_model: Path) -> None:
    (r,) = record(RecordConfig(model=paper_model, out=tmp_path, drives=2, seed=1, epsilon=0.5))
    msgs = list(decode(read_raw(r.path), STEP_TOPIC))
    explored = [m for m in msgs if not m.greedy]
    assert 0.25 < len(explored) / len(msgs) < 0.75
    greedy = [m for m in msgs if m.greedy]
    assert all(m.action == np.argmax([getattr(m, q_field(a)) for a in ACTIONS]) for m in greedy)


def _record_cmd(model: Path, out: Path, drives: int) -> list[str]:
    exe = Path(sys.executable).with_name("shapdrive")
    return [
        str(exe),
        "record",
        "--model",
        str(model),
        "--out",
        str(out),
        "--drives",
        str(drives),
        "--name",
        "s",
    ]


def _wait_for_flushed_part(part: Path, proc: subprocess.Popen, min_bytes: int) -> None:
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if part.exists() and part.stat().st_size > min_bytes:
            return
        assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
        time.sleep(0.05)
    raise AssertionError("the recorder never flushed a chunk")


@pytest.mark.slow  # a recording subprocess of 500 drives, killed once it flushed
def test_sigkill_leaves_only_a_recoverable_part(tmp_path: Path, paper_model: Path) -> None:
    proc = subprocess.Popen(
        _record_cmd(paper_model, tmp_path, 500), stdout=subprocess.PIPE, stderr=subprocess.PIPE
    )
    part = tmp_path / "s.mcap.part"
    model_size = paper_model.stat().st_size
    _wait_for_flushed_part(part, proc, model_size + 20_000)
    proc.kill()
    proc.wait()
    assert not (tmp_path / "s.mcap").exists()
    raw = read_raw(part)
    assert raw.recovered and raw.truncated and raw.end is None
    steps = list(decode(raw, STEP_TOPIC))
    assert len(steps) >= 10
    assert raw.model == paper_model.read_bytes()
    summary = read_session(part)
    assert summary.status == "partial (recovered)"
    assert sum(d.steps for d in summary.drives) == len(steps)
    # rerun's own recovery reads it too; rerun picks its importer by extension
    link = tmp_path / "view" / "s.mcap"
    link.parent.mkdir()
    link.symlink_to(part)
    rrd = tmp_path / "recovered.rrd"
    r = rerun_cli(
        "mcap",
        "convert",
        "--recover",
        "--application-id",
        "shapdrive",
        "--timeline-type",
        "duration",
        str(link),
        "-o",
        str(rrd),
    )
    assert r.returncode == 0, r.stderr
    assert rrd.stat().st_size > 0
    assert rerun_cli("rrd", "verify", str(rrd)).returncode == 0


def test_sigterm_finishes_the_file_cleanly(tmp_path: Path, paper_model: Path) -> None:
    proc = subprocess.Popen(
        _record_cmd(paper_model, tmp_path, 500), stdout=subprocess.PIPE, stderr=subprocess.PIPE
    )
    part = tmp_path / "s.mcap.part"
    _wait_for_flushed_part(part, proc, paper_model.stat().st_size + 20_000)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=60) == 130
    path = tmp_path / "s.mcap"
    assert path.exists() and not part.exists()
    assert rerun_cli("mcap", "check", str(path)).returncode == 0
    s = read_session(path)
    assert s.status == "interrupted" and 0 < len(s.drives) < 500
    assert all(d.outcome in {"collision", "truncated", "interrupted"} for d in s.drives)


def test_unwritable_out_is_a_clear_error(tmp_path: Path, paper_model: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(PermissionError, match="cannot write to"):
        record(RecordConfig(model=paper_model, out=blocker / "drives", drives=1))


def test_existing_file_is_not_overwritten(tmp_path: Path, paper_model: Path) -> None:
    record(RecordConfig(model=paper_model, out=tmp_path, drives=1, name="x"))
    with pytest.raises(FileExistsError, match="--overwrite"):
        record(RecordConfig(model=paper_model, out=tmp_path, drives=1, name="x"))


def test_full_disk_is_a_clear_error_and_nothing_looks_complete(
    tmp_path: Path, paper_model: Path
) -> None:
    """A file-size limit makes writes fail as a full disk would (EFBIG instead of ENOSPC)."""
    limit = paper_model.stat().st_size + 30_000

    def cap() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    r = subprocess.run(
        _record_cmd(paper_model, tmp_path, 200),
        capture_output=True,
        text=True,
        preexec_fn=cap,
        timeout=300,
        env={**os.environ},
    )
    assert r.returncode == 2
    assert "failed" in r.stderr and "s.mcap.part" in r.stderr and "free space" in r.stderr
    assert not (tmp_path / "s.mcap").exists()


def test_foreign_mcap_is_refused(tmp_path: Path) -> None:
    from mcap.writer import Writer

    p = tmp_path / "foreign.mcap"
    with open(p, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("x", "jsonschema", b"{}")
        ch = w.register_channel("/x", "json", sid)
        w.add_message(ch, log_time=0, data=b"{}", publish_time=0)
        w.finish()
    with pytest.raises(DriveFileError, match="not one written by `shapdrive record`"):
        read_raw(p)
    q = tmp_path / "junk.mcap"
    q.write_bytes(b"definitely not mcap")
    with pytest.raises(DriveFileError, match="not a readable MCAP"):
        read_raw(q)


def test_drives_listing(recorded: list[Path], capsys: pytest.CaptureFixture[str]) -> None:
    from service.entry import main

    assert main(["drives", str(recorded[0].parent)]) == 0
    out = capsys.readouterr().out
    assert "complete" in out and "3 drives" in out and out.count("-5-000") == 3
