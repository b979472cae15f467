"""The torch-free reader of policy.pth against torch.load, and what it refuses."""

from __future__ import annotations

import io
import pickle
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from recorder.pth import WeightsError, read_state_dict

ROOT = Path(__file__).resolve().parents[2]


def _pth(obj) -> bytes:  # type: ignore[no-untyped-def]
    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


@pytest.mark.parametrize("model", sorted((ROOT / "data" / "models").glob("*.zip")), ids=str)
def test_shipped_models_read_as_torch_reads_them(model: Path) -> None:
    raw = zipfile.ZipFile(model).read("policy.pth")
    ours = read_state_dict(raw)
    ref = torch.load(io.BytesIO(raw), weights_only=True)
    assert list(ours) == list(ref)
    for k, t in ref.items():
        assert ours[k].dtype == t.numpy().dtype and np.array_equal(ours[k], t.numpy()), k


def test_views_offsets_and_dtypes() -> None:
    """Tensors sharing a storage at an offset, transposed (non-contiguous), and of other
    dtypes come back as torch has them, each a contiguous copy."""
    base = torch.arange(24, dtype=torch.float64).reshape(4, 6)
    state = {
        "t": base.T,
        "slice": base[1:3, 2:],
        "half": torch.tensor([1.5, -2.0], dtype=torch.float16),
        "int": torch.tensor([3, -4], dtype=torch.int64),
        "flag": torch.tensor([True, False]),
        "empty": torch.zeros(0, 3),
    }
    ours = read_state_dict(_pth(state))
    for k, t in state.items():
        assert np.array_equal(ours[k], t.numpy()) and ours[k].dtype == t.numpy().dtype, k
        assert ours[k].flags.c_contiguous


RAN: list[str] = []


def mark() -> None:
    RAN.append("ran")


class _Boom:
    def __reduce__(self):  # type: ignore[no-untyped-def]
        return (mark, ())


def test_a_file_naming_anything_else_is_refused_before_it_runs() -> None:
    raw = _pth({"w": torch.zeros(2), "x": _Boom()})
    with pytest.raises(
        WeightsError, match=r"names tests\.recorder\.test_pth\.mark.*imports nothing"
    ):
        read_state_dict(raw)
    assert RAN == []


@pytest.mark.parametrize(
    ("raw", "message"),
    [
        (pickle.dumps({"w": 1}), "not in torch's zip format"),
        (b"PK\x05\x06" + b"\0" * 18, "no single data.pkl"),
    ],
)
def test_damaged_files_say_why(raw: bytes, message: str) -> None:
    with pytest.raises(WeightsError, match=message):
        read_state_dict(raw)


def test_a_truncated_storage_is_refused() -> None:
    src = zipfile.ZipFile(io.BytesIO(_pth({"w": torch.ones(64)})))
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w") as z:
        for name in src.namelist():
            data = src.read(name)
            z.writestr(name, data[:16] if name.endswith("/data/0") else data)
    with pytest.raises(WeightsError, match="short of 64 elements"):
        read_state_dict(out.getvalue())
