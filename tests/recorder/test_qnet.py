"""The safe model loader refuses what it cannot load, with a message that says why."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from recorder.qnet import ModelFileError, load_qnet, sha256_file


def test_loads_shipped_model(paper_model: Path) -> None:
    m = load_qnet(paper_model)
    assert m.qnet.sizes == (5, 64, 64, 3)
    assert m.sha256 == sha256_file(paper_model) and len(m.sha256) == 64
    q = m.qnet.outputs(np.zeros((4, 5), dtype=np.float32))
    assert q.shape == (4, 3) and q.dtype == np.float32


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ModelFileError, match="does not exist"):
        load_qnet(tmp_path / "nope.zip")


def test_not_a_zip(tmp_path: Path) -> None:
    p = tmp_path / "m.zip"
    p.write_bytes(b"not a zip at all")
    with pytest.raises(ModelFileError, match="not a zip"):
        load_qnet(p)


def test_zip_without_policy(tmp_path: Path) -> None:
    p = tmp_path / "m.zip"
    with zipfile.ZipFile(p, "w") as z:
        z.writestr("hello.txt", "hi")
    with pytest.raises(ModelFileError, match="lacks"):
        load_qnet(p)


def test_pickle_payload_is_never_executed(tmp_path: Path, paper_model: Path) -> None:
    """A policy.pth holding a pickled callable is refused by weights_only loading."""
    import pickle

    class Evil:
        def __reduce__(self):
            return (Path.touch, (tmp_path / "pwned",))

    p = tmp_path / "evil.zip"
    with zipfile.ZipFile(paper_model) as src, zipfile.ZipFile(p, "w") as dst:
        dst.writestr("data", src.read("data"))
        dst.writestr("policy.pth", pickle.dumps(Evil()))
    with pytest.raises(ModelFileError):
        load_qnet(p)
    assert not (tmp_path / "pwned").exists()


def test_unknown_policy_class(tmp_path: Path, paper_model: Path) -> None:
    """A DQN policy class under another module is no policy shapdrive knows."""
    p = tmp_path / "odd.zip"
    with zipfile.ZipFile(paper_model) as src, zipfile.ZipFile(p, "w") as dst:
        data = json.loads(src.read("data"))
        data["policy_class"]["__module__"] = "stable_baselines3.common.policies"
        dst.writestr("data", json.dumps(data))
        dst.writestr("policy.pth", src.read("policy.pth"))
    with pytest.raises(ModelFileError, match=r"does not know.*DQNPolicy.*Supported: stable-b"):
        load_qnet(p)


def test_q_values_are_batch_invariant(paper_model: Path) -> None:
    qnet = load_qnet(paper_model).qnet
    x = np.random.default_rng(0).uniform(0, 30, (5000, 5)).astype(np.float32)
    batch = qnet.outputs(x)
    alone = np.stack([qnet.outputs(row) for row in x[:50]])
    assert np.array_equal(batch[:50], alone)
    assert np.array_equal(qnet.outputs(x[:4097])[4000:], batch[4000:4097])  # across chunks
    h = torch.as_tensor(x)
    for i, lin in enumerate(qnet.linears()):  # torch's GEMMs: another summation order
        h = h @ torch.from_numpy(lin.weight).T + torch.from_numpy(lin.bias)
        h = torch.relu(h) if i < 2 else h
    np.testing.assert_allclose(batch, h.numpy(), atol=1e-6, rtol=0)
