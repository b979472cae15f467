"""A file cannot make shapdrive import code (issue 35, defect 5). highway-env imports the
class paths of an env config when it makes the env (``other_vehicles_type``, a lane's
``class_path``), and gymnasium the module of an env id ``pkg.mod:id``; the config and the
id come from files: a model zip's ``shapdrive.json``, a recording's metadata. Each is
refused through the public entry point, before the module it names is imported (the
sentinel leaves no marker) and before anything is written; ``--allow-class`` lets a class
the user names through, and only that one."""

from __future__ import annotations

import json
import os
import re
import zipfile
from pathlib import Path
from typing import Any

import pytest

from tests.security.harness import (
    MEMORY_LIMIT,
    SENTINEL_MODULE,
    Run,
    assert_nothing_written,
    assert_refused,
    run,
    sentinel,
)

ROOT = Path(__file__).resolve().parents[2]
MODEL = ROOT / "data" / "models" / "dqn_paper.zip"
CLASS = f"{SENTINEL_MODULE}.Vehicle"
CONFIG = json.dumps({"other_vehicles_type": CLASS})
ENV_ID = f"{SENTINEL_MODULE}:car-following-v0"
REFUSED_CLASS = (
    r"env_config\.other_vehicles_type names the class",
    re.escape(repr(CLASS)),
    re.escape(f"--allow-class {CLASS}"),
)
"""What the allow-list's refusal says: which key, which class, and how to allow it."""
REFUSED_ID = (re.escape(f"names a module to import ({SENTINEL_MODULE!r})"),)


def crafted_zip(tmp: Path, **meta: Any) -> Path:
    """The shipped model with its ``shapdrive.json`` changed: ``env_config`` keys merged,
    other keys replaced."""
    out = tmp / "crafted.zip"
    with zipfile.ZipFile(MODEL) as src, zipfile.ZipFile(out, "w") as dst:
        for info in src.infolist():
            data = src.read(info)
            if info.filename == "shapdrive.json":
                doc = json.loads(data)
                doc["env_config"] = {**doc["env_config"], **meta.pop("env_config", {})}
                data = json.dumps({**doc, **meta}).encode()
            dst.writestr(info, data)
    return out


def crafted_mcap(src: Path, out: Path, **changes: str) -> Path:
    """``src`` rewritten record by record with the mcap library, its ``shapdrive``
    metadata's values replaced by ``changes``."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    from recorder.schema import METADATA_NAME

    with src.open("rb") as f:
        reader = make_reader(f)
        metadata = list(reader.iter_metadata())
        attachments = list(reader.iter_attachments())
        messages = [(s, c, m) for s, c, m in reader.iter_messages(log_time_order=False)]
    with out.open("wb") as f:
        w = Writer(f)
        w.start()
        first = next(m for m in metadata if m.name == METADATA_NAME)
        w.add_metadata(METADATA_NAME, {**first.metadata, **changes})
        for a in attachments:
            w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        for schema, channel, message in messages:
            if schema is not None and schema.id not in schemas:
                schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                sid = schemas[schema.id] if schema is not None else 0
                channels[channel.id] = w.register_channel(
                    channel.topic, channel.message_encoding, sid, channel.metadata
                )
            w.add_message(
                channels[channel.id], message.log_time, message.data, message.publish_time
            )
        for m in metadata:
            if m is not first:
                w.add_metadata(m.name, m.metadata)
        w.finish()
    return out


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two drives of the shipped model (an analysis needs two), recorded by the public
    entry point."""
    out = tmp_path_factory.mktemp("recording")
    r = run("record", "--model", MODEL, "--out", out, "--drives", "2", "--name", "rec")
    assert r.returncode == 0, str(r)
    return out / "rec.mcap"


def _metadata(path: Path) -> dict[str, str]:
    from mcap.reader import make_reader

    from recorder.schema import METADATA_NAME

    with path.open("rb") as f:
        return next(
            dict(m.metadata) for m in make_reader(f).iter_metadata() if m.name == METADATA_NAME
        )


ANALYZE_QUICK = ("--episodes", "0", "--timelines", "none", "--background", "10", "--outcomes", "1")
"""An analysis whose first env is made right after SHAP, to replay the one drive that
``--outcomes 1`` branches."""
ANALYZE_MEMORY = 6 << 30
"""Address space for an analysis that gets past ingest: with sklearn and scipy loaded it
maps about 4 GiB (a refusal at ingest stays within the harness's 1.5 GiB)."""

SOURCES = (
    "zip",
    "record --env-config",
    "record --set",
    "evaluate --env-config",
    "evaluate --workers 2",
    "train --env-config",
    "recording",
)
"""Each way a config reaches an env: a file, or a flag of each command that makes envs."""


def naming_class(source: str, tmp: Path, recording: Path | None) -> tuple[str | Path, ...]:
    """The command line that makes an env whose config names the sentinel's class, by
    ``source`` (one of :data:`SOURCES`); its outputs go under ``tmp / "out"``."""
    out = tmp / "out"
    record = ("record", "--model", MODEL, "--drives", "1", "--out", out)
    evaluate = ("evaluate", "--policy", "idle", "--json", out / "e.json", "--env-config", CONFIG)
    if source == "zip":
        model = crafted_zip(tmp, env_config={"other_vehicles_type": CLASS})
        return ("record", "--model", model, "--drives", "1", "--out", out)
    if source == "record --env-config":
        return (*record, "--env-config", CONFIG)
    if source == "record --set":
        return (*record, "--set", f'other_vehicles_type="{CLASS}"')
    if source == "evaluate --env-config":
        return (*evaluate, "--episodes", "1")
    if source == "evaluate --workers 2":
        return (*evaluate, "--episodes", "4", "--workers", "2")
    if source == "train --env-config":
        return (
            "train",
            "--timesteps",
            "10",
            "--envs",
            "1",
            "--out",
            out / "m.zip",
            "--env-config",
            CONFIG,
        )
    assert source == "recording" and recording is not None
    meta = json.loads(_metadata(recording)["env_config"])
    assert meta["other_vehicles_type"] == "highway_env.vehicle.behavior.IDMVehicle"
    env_config = json.dumps({**meta, "other_vehicles_type": CLASS}, sort_keys=True)
    rec = crafted_mcap(recording, tmp / "crafted.mcap", env_config=env_config)
    return ("analyze", rec, "--out", out, *ANALYZE_QUICK)


def refused_unimported(r: Run, marker: Path, out: Path, *patterns: str) -> None:
    assert_refused(r, *patterns)
    assert not marker.exists(), f"the sentinel was imported\n{r}"
    assert_nothing_written(out)


def past_the_allow_list(r: Run, marker: Path) -> None:
    """The class was allowed: whatever failed later (the sentinel's ``Vehicle`` is no
    highway-env vehicle), it was not the allow-list, and highway-env imported it."""
    assert "does not allow" not in r.stderr, str(r)
    assert marker.exists(), f"the allowed class was never imported\n{r}"


def _recording(source: str, request: pytest.FixtureRequest) -> Path | None:
    return request.getfixturevalue("recording") if source == "recording" else None


@pytest.mark.parametrize("source", SOURCES)
def test_a_config_naming_a_class_is_refused(
    tmp_path: Path, source: str, request: pytest.FixtureRequest
) -> None:
    env, marker = sentinel(tmp_path)
    argv = naming_class(source, tmp_path, _recording(source, request))
    refused_unimported(run(*argv, env=env), marker, tmp_path / "out", *REFUSED_CLASS)


@pytest.mark.parametrize(
    "source", ["zip", "record --env-config", "evaluate --workers 2", "recording"]
)
def test_allow_class_lets_the_named_class_through(
    tmp_path: Path, source: str, request: pytest.FixtureRequest
) -> None:
    env, marker = sentinel(tmp_path)
    argv = naming_class(source, tmp_path, _recording(source, request))
    memory = ANALYZE_MEMORY if source == "recording" else MEMORY_LIMIT
    past_the_allow_list(run(*argv, "--allow-class", CLASS, env=env, memory=memory), marker)


def test_allowing_another_class_allows_not_this_one(tmp_path: Path) -> None:
    env, marker = sentinel(tmp_path)
    argv = naming_class("record --env-config", tmp_path, None)
    r = run(*argv, "--allow-class", f"{SENTINEL_MODULE}.Other", env=env)
    refused_unimported(r, marker, tmp_path / "out", *REFUSED_CLASS)


@pytest.mark.parametrize(
    "argv",
    [
        ("record", "--model", str(MODEL), "--drives", "1", "--env", ENV_ID),
        ("evaluate", "--policy", "idle", "--episodes", "1", "--env", ENV_ID),
        ("train", "--timesteps", "10", "--envs", "1", "--env", ENV_ID),
    ],
    ids=["record", "evaluate", "train"],
)
def test_an_env_id_naming_a_module_is_refused(tmp_path: Path, argv: tuple) -> None:
    env, marker = sentinel(tmp_path)
    out = tmp_path / "out"
    where = {"train": ("--out", out / "m.zip"), "evaluate": ("--json", out / "e.json")}
    r = run(*argv, *where.get(argv[0], ("--out", out)), env=env)
    refused_unimported(r, marker, out, *REFUSED_ID)


def test_a_model_zip_naming_a_module_by_its_env_id_is_refused(tmp_path: Path) -> None:
    env, marker = sentinel(tmp_path)
    model = crafted_zip(tmp_path, env_id=ENV_ID)
    out = tmp_path / "out"
    r = run("record", "--model", model, "--out", out, "--drives", "1", env=env)
    refused_unimported(r, marker, out, *REFUSED_ID)


def test_a_recording_naming_a_module_by_its_env_id_is_refused(
    tmp_path: Path, recording: Path
) -> None:
    rec = crafted_mcap(recording, tmp_path / "crafted.mcap", env_id=ENV_ID)
    env, marker = sentinel(tmp_path)
    out = tmp_path / "out"
    r = run("analyze", rec, "--out", out, *ANALYZE_QUICK, env=env, memory=ANALYZE_MEMORY)
    refused_unimported(r, marker, out, *REFUSED_ID)


@pytest.mark.slow  # analyses a recording, in a subprocess
def test_the_crafting_keeps_a_readable_recording(tmp_path: Path, recording: Path) -> None:
    """The check of the checks: a rewrite that changes nothing analyzes like the original."""
    rec = crafted_mcap(recording, tmp_path / "same.mcap")
    assert _metadata(rec) == _metadata(recording)
    out = tmp_path / "analysis"
    r = run("analyze", rec, "--out", out, *ANALYZE_QUICK, memory=ANALYZE_MEMORY)
    assert r.returncode == 0, str(r)
    from analyzer import artefacts as art

    replayed = json.loads((out / art.MANIFEST).read_text())["outcomes"]
    assert replayed["exact"] == replayed["replayed"] == 1, replayed  # the replay is exact


TRUSTED = "shapdrive_trusted_vehicles"
"""A module the user trusts, with a real vehicle class: ``Calm``, an IDMVehicle."""


@pytest.mark.slow  # records, then analyses with every env-making stage, in subprocesses
def test_a_trusted_class_is_allowed_again_on_every_command(tmp_path: Path) -> None:
    """A recording made with ``--allow-class`` does not allow its class itself: analyzing it
    needs the flag again, and with it every stage that makes an env (replay, closed loop,
    VIPER, outcome importance) gets it; no file the commands write records it."""
    pkg = tmp_path / "trusted"
    pkg.mkdir()
    (pkg / f"{TRUSTED}.py").write_text(
        "from highway_env.vehicle.behavior import IDMVehicle\n\n\n"
        "class Calm(IDMVehicle):\n    COMFORT_ACC_MAX = 2.0\n"
    )
    env = {"PYTHONPATH": os.pathsep.join(p for p in (str(pkg), os.environ.get("PYTHONPATH")) if p)}
    calm = f"{TRUSTED}.Calm"
    allow = ("--allow-class", calm)
    config = json.dumps({"other_vehicles_type": calm})
    drives = tmp_path / "drives"
    argv = ("--model", MODEL, "--drives", "2", "--name", "calm", "--env-config", config)
    r = run("record", *argv, "--out", drives, *allow, env=env)
    assert r.returncode == 0, str(r)
    rec = drives / "calm.mcap"
    meta = _metadata(rec)
    assert json.loads(meta["env_config"])["other_vehicles_type"] == calm
    assert not re.search("allow.class", json.dumps(meta)), "a recording allows no class"

    out = tmp_path / "analysis"
    quick = ("--background", "10", "--timelines", "none", "--outcomes", "1")
    stages = ("--episodes", "2", "--viper-iterations", "1", "--viper-rollouts", "1")
    stages += ("--outcome-importance", "1")
    r = run("analyze", rec, "--out", out, *quick, *stages, env=env, memory=ANALYZE_MEMORY)
    assert_refused(r, re.escape(f"--allow-class {calm}"), "needs it again to be analyzed")
    assert_nothing_written(out)

    r = run("analyze", rec, "--out", out, *quick, *stages, *allow, env=env, memory=ANALYZE_MEMORY)
    assert r.returncode == 0, str(r)
    from analyzer import artefacts as art

    manifest = json.loads((out / art.MANIFEST).read_text())
    assert manifest["outcomes"]["exact"] == manifest["outcomes"]["replayed"] == 1
    assert manifest["outcome_importance"]["episodes"] == 1
    written = list(out.rglob("*.json"))
    assert written and not [p for p in written if re.search("allow.class", p.read_text())]
