"""Hostile model files (issue 35, defects 1-4 and 7): each crafted here, then handed to
the public entry points as a user would (``shapdrive record``, ``analyze``, ``serve``) in a
subprocess under a 1.5 GiB address-space limit. Each must be refused with exit 2 and a
message naming the file and what is wrong: no segfault, no MemoryError, no traceback,
nothing written, nothing imported."""

from __future__ import annotations

import json
import pickle
import shutil
import struct
import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from recorder.pth import WeightsError, read_state_dict
from recorder.sb3_zip import ModelFileError, read_zip
from tests.security import harness
from tests.security.craft import (
    PAPER_MODEL,
    ROOT,
    Pickle,
    edit_data,
    model_zip,
    pth,
    with_model,
)

SAMPLE = ROOT / "data" / "drives" / "sample.mcap"
N = 10**8


def _overread() -> bytes:
    """Defect 1: a tensor of shape (N, 0) (len N, no bytes) memo-stored, then passed as
    the storage of the next tensor, whose view would read N floats of the heap."""
    p = Pickle()
    p.op(pickle.EMPTY_DICT).mark().str("a")
    p.tensor("0", 0, (N, 0), (1, 1)).put(0)
    p.str("b").global_("torch._utils", "_rebuild_tensor_v2").mark().get(0)
    p.rebuild_args(0, (N,), (1,))
    return pth(bytes(p.op(pickle.SETITEMS).op(pickle.STOP).out), {"0": b""})


def _one(size: tuple[int, ...], stride: tuple[int, ...], numel: int = 1, offset: int = 0) -> bytes:
    """A state dict of one tensor over a storage of ``numel`` floats."""
    data = Pickle().state_dict({"w": lambda p: p.tensor("0", numel, size, stride, offset)})
    return pth(data, {"0": np.zeros(numel, np.float32).tobytes()})


def _many_views(times: int, numel: int) -> bytes:
    """Defect 3: one storage key referenced ``times`` times, each a full view of it."""
    entries: dict[str, Callable[[Pickle], object]] = {
        f"w{i}": (lambda p: p.tensor("0", numel, (numel,), (1,))) for i in range(times)
    }
    raw = np.zeros(numel, np.float32).tobytes()
    return pth(Pickle().state_dict(entries), {"0": raw}, zipfile.ZIP_DEFLATED)


def _pickle_only(body: bytes) -> bytes:
    return pth(pickle.PROTO + b"\x02" + body + pickle.STOP)


def _build_storage_type() -> bytes:
    """Defect 7: BUILD sets the dtype of the storage stand-in."""
    p = Pickle().global_("torch", "FloatStorage").op(pickle.EMPTY_DICT)
    p.str("dtype").str("object").op(pickle.SETITEM).op(pickle.BUILD)
    return pth(p.done())


def _str_storage() -> bytes:
    """Defect 7: a str where the storage goes."""
    p = Pickle()
    p.global_("torch._utils", "_rebuild_tensor_v2").mark().str("x" * 64)
    data = p.rebuild_args(0, (64,), (1,)).done()
    return pth(data)


def _sentinel_global() -> bytes:
    """A foreign global: the module must not even be imported."""
    p = Pickle().global_(harness.SENTINEL_MODULE, "Vehicle").op(pickle.EMPTY_TUPLE)
    return pth(p.op(pickle.REDUCE).done())


def _traversal_key() -> bytes:
    data = Pickle().state_dict({"w": lambda p: p.tensor("../../../etc/passwd", 1, (1,), (1,))})
    return pth(data)


def _deep_nesting() -> bytes:
    depth = 100_000
    body = pickle.EMPTY_DICT + pickle.MARK + b"X\x01\x00\x00\x00w" + pickle.EMPTY_LIST * depth
    body += pickle.APPEND * (depth - 1) + pickle.SETITEMS
    return _pickle_only(body)


def _bomb_policy() -> bytes:
    """Defect 3: a policy.pth member inflating to 100 MB (deflated zeros)."""
    return np.zeros(100 << 20, np.uint8).tobytes()


PTH_CASES: dict[str, tuple[Callable[[], bytes], str]] = {
    "overread-memo-tensor-as-storage": (_overread, "not one the file's storage records hold"),
    "stride-0": (lambda: _one((50_000_000,), (0,)), r"repeats elements \(stride 0\)"),
    "stride-0-square": (lambda: _one((10**6, 10**6), (0, 0)), r"repeats elements"),
    "overlapping-view": (lambda: _one((1000, 1000), (1, 1), numel=2000), "more elements than"),
    "past-the-end": (lambda: _one((4,), (1,), offset=1, numel=4), "reaches past its storage"),
    "huge-empty-dim": (lambda: _one((0, 2**63), (1, 1)), "negative or huge size"),
    "huge-stride": (lambda: _one((2,), (2**62,), numel=4), "reaches past its storage"),
    "negative-offset": (lambda: _one((1,), (1,), offset=-1), "outside its storage"),
    "huge-storage-declared": (
        lambda: pth(Pickle().state_dict({"w": lambda p: p.tensor("0", 64 << 20, (1,), (1,))})),
        r"storages: 268,435,456 bytes, over the cap .*SHAPDRIVE_MAX_WEIGHTS_BYTES",
    ),
    "one-key-32-times": (
        lambda: _many_views(32, 4 << 20),
        r"tensors together: .* over the cap .*SHAPDRIVE_MAX_WEIGHTS_BYTES",
    ),
    "long-binput": (
        lambda: _pickle_only(pickle.NONE + pickle.LONG_BINPUT + struct.pack("<I", 0x02000000)),
        "stores memo entry 33554432",
    ),
    "binbytes8": (
        lambda: _pickle_only(b"\x8e" + struct.pack("<Q", 2**40)),
        r"data\.pkl is damaged",
    ),
    "memo-get-unset": (
        lambda: _pickle_only(pickle.LONG_BINGET + struct.pack("<I", 7)),
        "never stored",
    ),
    "inst": (
        lambda: _pickle_only(b"ios\nsystem\n" + pickle.MARK + b"X\x02\x00\x00\x00id" + b"o"),
        "opcode INST",
    ),
    "obj": (lambda: _pickle_only(pickle.MARK + b"cos\nsystem\nX\x02\x00\x00\x00ido"), "opcode OBJ"),
    "ext1": (lambda: _pickle_only(pickle.EXT1 + b"\x01"), "opcode EXT1"),
    "os-system": (lambda: pth(Pickle().global_("os", "system").done()), r"names os\.system"),
    "builtins-eval": (
        lambda: pth(Pickle().global_("builtins", "eval").done()),
        r"names builtins\.eval",
    ),
    "numpy-frombuffer": (
        lambda: pth(Pickle().global_("numpy", "frombuffer").done()),
        r"names numpy\.frombuffer",
    ),
    "torch-load": (lambda: pth(Pickle().global_("torch", "load").done()), r"names torch\.load"),
    "sentinel-global": (_sentinel_global, rf"names {harness.SENTINEL_MODULE}\.Vehicle"),
    "build-on-storage-type": (_build_storage_type, r"BUILD"),
    "storage-is-a-str": (_str_storage, "not one the file's storage records hold"),
    "negative-numel": (
        lambda: pth(Pickle().state_dict({"w": lambda p: p.tensor("0", -1, (1,), (1,))})),
        "storage reference of an unknown form",
    ),
    "traversal-key": (_traversal_key, "storage reference of an unknown form"),
    "deep-nesting": (_deep_nesting, "something other than a dict of named tensors"),
}
"""policy.pth files: each builds the member's bytes, with what the refusal says."""


def _data(edit: Callable[[dict], None]) -> Callable[[Path], Path]:
    return lambda out: model_zip(out, data=edit_data(edit))


def _set(path: tuple[str, ...], value: object) -> Callable[[dict], None]:
    def edit(data: dict) -> None:
        d = data
        for key in path[:-1]:
            d = d[key]
        d[path[-1]] = value

    return edit


ZIP_CASES: dict[str, tuple[Callable[[Path], Path], str]] = {
    **{
        name: ((lambda out, b=build: model_zip(out, policy=b())), message)
        for name, (build, message) in PTH_CASES.items()
    },
    "policy-member-bomb": (
        lambda out: model_zip(out, policy=_bomb_policy(), compression=zipfile.ZIP_DEFLATED),
        r"its policy\.pth: 104,857,600 bytes, over the cap",
    ),
    "data-json-bomb": (
        lambda out: model_zip(
            out, data=b'{"x": "' + b" " * (50 << 20) + b'"}', compression=zipfile.ZIP_DEFLATED
        ),
        r"its data: 52,428,8\d\d bytes, over the cap .*SHAPDRIVE_MAX_METADATA_BYTES",
    ),
    "n-infinity": (_data(_set(("action_space", "n"), float("inf"))), r"action_space\.n is inf"),
    "net-arch-str": (_data(_set(("policy_kwargs", "net_arch"), ["a"])), "net_arch is not a list"),
    "net-arch-dict": (_data(_set(("policy_kwargs", "net_arch"), [{}])), "net_arch is not a list"),
    "net-arch-1e400": (
        _data(_set(("policy_kwargs", "net_arch"), [float("inf")])),
        "net_arch is not a list",
    ),
    "policy-kwargs-list": (_data(_set(("policy_kwargs",), [1, 2])), "policy_kwargs is list"),
    "gamma-nan": (_data(_set(("gamma",), float("nan"))), "gamma is nan"),
    "data-not-an-object": (lambda out: model_zip(out, data=b"[1, 2]"), "data is not a JSON object"),
    "meta-env-config-list": (
        lambda out: model_zip(
            out, meta=json.dumps({"env_id": "car-following-v0", "env_config": []}).encode()
        ),
        "env_config is not a JSON object",
    ),
    "meta-env-id-number": (
        lambda out: model_zip(out, meta=b'{"env_id": 7}'),
        "env_id is not a string",
    ),
}
"""Model zips: each writes the crafted zip to the path given, with what the refusal says."""


@pytest.mark.parametrize("case", sorted(PTH_CASES))
def test_read_state_dict_refuses(case: str) -> None:
    """In process: each hostile policy.pth raises the reader's own error."""
    build, message = PTH_CASES[case]
    with pytest.raises(WeightsError, match=message):
        read_state_dict(build())


@pytest.mark.parametrize("case", sorted(ZIP_CASES))
def test_record_refuses_a_hostile_model(case: str, tmp_path: Path) -> None:
    """``shapdrive record --model crafted.zip`` exits 2 naming the file and the defect."""
    build, message = ZIP_CASES[case]
    model = build(tmp_path / f"{case}.zip")
    env, marker = harness.sentinel(tmp_path)
    out = tmp_path / "out"
    r = harness.run("record", "--model", model, "--out", out, "--drives", "1", env=env)
    harness.assert_refused(r, rf"{case}\.zip", message)
    harness.assert_nothing_written(out)
    assert not marker.exists(), "the file made shapdrive import a module it named"


def test_sentinel_is_imported_when_named_in_code(tmp_path: Path) -> None:
    """The marker check above can fail: the sentinel module leaves its marker on import."""
    import subprocess
    import sys

    env, marker = harness.sentinel(tmp_path)
    subprocess.run([sys.executable, "-c", f"import {harness.SENTINEL_MODULE}"], env=env, check=True)
    assert marker.exists()


@pytest.mark.parametrize("case", ["overread-memo-tensor-as-storage", "one-key-32-times"])
def test_analyze_refuses_a_hostile_model_in_a_recording(case: str, tmp_path: Path) -> None:
    """The same model attached to a drive file (sha256 made to match) is refused by
    ``shapdrive analyze`` before any analysis is written."""
    build, message = ZIP_CASES[case]
    model = build(tmp_path / "model.zip").read_bytes()
    drives = with_model(SAMPLE, tmp_path / "hostile.mcap", model)
    out = tmp_path / "analysis"
    r = harness.run("analyze", drives, "--out", out, "--timelines", "none")
    harness.assert_refused(r, message)
    harness.assert_nothing_written(out)


@pytest.mark.parametrize("case", ["overread-memo-tensor-as-storage", "stride-0"])
def test_serve_refuses_a_hostile_model_in_an_analysis(
    case: str, tmp_path: Path, tiny_analysis_dir: Path
) -> None:
    """An analysis folder whose model.zip (and the manifest's hashes of it) an attacker
    replaced is refused by ``shapdrive serve`` before it serves."""
    from analyzer.artefacts import MANIFEST, MODEL

    folder = tmp_path / "analysis"
    shutil.copytree(tiny_analysis_dir, folder)
    build, message = ZIP_CASES[case]
    build(folder / MODEL)
    from recorder.sb3_zip import sha256_file

    manifest = json.loads((folder / MANIFEST).read_text())
    sha = sha256_file(folder / MODEL)
    manifest["artefacts"][MODEL] = sha
    manifest["model_sha256"] = sha
    (folder / MANIFEST).write_text(json.dumps(manifest))
    r = harness.run("serve", "--analysis", folder, "--port", str(harness.free_port()))
    harness.assert_refused(r, message)


def test_caps_are_raised_by_their_variables(monkeypatch: pytest.MonkeyPatch) -> None:
    """A genuine file over a cap loads once the user raises it: the cap, not the file, was
    what refused it."""
    raw = _many_views(32, 1 << 20)  # 32 views of 4 MiB: 128 MiB of tensors
    with pytest.raises(WeightsError, match="over the cap"):
        read_state_dict(raw)
    monkeypatch.setenv("SHAPDRIVE_MAX_WEIGHTS_BYTES", "256M")
    state = read_state_dict(raw)
    assert len(state) == 32 and all(v.shape == (1 << 20,) for v in state.values())


def test_a_bad_cap_variable_is_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SHAPDRIVE_MAX_WEIGHTS_BYTES", "lots")
    with pytest.raises(ValueError, match="SHAPDRIVE_MAX_WEIGHTS_BYTES='lots' is not a size"):
        read_zip(PAPER_MODEL)


def test_the_shipped_models_still_load() -> None:
    for path in sorted((ROOT / "data" / "models").glob("*.zip")):
        z = read_zip(path)
        assert z.state and z.n_actions in (3, 5), path


def test_a_model_zip_refusal_is_a_model_file_error(tmp_path: Path) -> None:
    """In process, the refusals are :class:`ModelFileError` (a ValueError: exit 2)."""
    build, _ = ZIP_CASES["n-infinity"]
    with pytest.raises(ModelFileError):
        read_zip(build(tmp_path / "m.zip"))
