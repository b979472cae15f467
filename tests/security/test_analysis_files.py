"""Hostile analysis files (issue 35, defect 7): a forest ``.npz`` whose array header
declares more than the member holds (numpy would allocate the declared shape), and
scikit-learn trees whose children point outside the tree (``predict`` would read out of
bounds)."""

from __future__ import annotations

import io
import json
import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest
from sklearn.ensemble import RandomForestClassifier
from sklearn.tree import DecisionTreeClassifier

from analyzer.forest.persist import (
    check_npz_sizes,
    load_skops,
    load_tree_skops,
    save_skops,
    save_tree_skops,
)
from tests.security import harness


def _npz_with_a_lying_header(src: Path, dst: Path, member: str, shape: tuple[int, ...]) -> Path:
    """``src`` with ``member``'s header declaring ``shape`` over its own few bytes."""
    with zipfile.ZipFile(src) as a, zipfile.ZipFile(dst, "w") as b:
        for info in a.infolist():
            raw = a.read(info)
            if info.filename == member:
                arr = np.load(io.BytesIO(raw), allow_pickle=False)
                buf = io.BytesIO()
                header = {"descr": arr.dtype.str, "fortran_order": False, "shape": shape}
                np.lib.format.write_array_header_1_0(buf, header)
                raw = buf.getvalue() + arr.tobytes()
            b.writestr(info, raw)
    return dst


def test_an_npz_header_declaring_more_than_it_holds_is_refused(tmp_path: Path) -> None:
    src = tmp_path / "a.npz"
    np.savez(src, x=np.arange(4, dtype=np.int64))
    check_npz_sizes(src)
    bad = _npz_with_a_lying_header(src, tmp_path / "b.npz", "x.npy", (10**12,))
    with pytest.raises(ValueError, match=r"x\.npy declares 8,000,000,000,000 bytes"):
        check_npz_sizes(bad)


def test_serve_refuses_a_forest_file_that_would_allocate_its_header(
    tmp_path: Path, tiny_analysis_dir: Path
) -> None:
    from analyzer.artefacts import MANIFEST, SURROGATE_TREES
    from recorder.sb3_zip import sha256_file

    folder = tmp_path / "analysis"
    shutil.copytree(tiny_analysis_dir, folder)
    forest = folder / SURROGATE_TREES
    _npz_with_a_lying_header(forest, tmp_path / "forest.npz", "threshold.npy", (1 << 40,))
    shutil.move(tmp_path / "forest.npz", forest)
    manifest = json.loads((folder / MANIFEST).read_text())
    manifest["artefacts"][SURROGATE_TREES] = sha256_file(forest)
    (folder / MANIFEST).write_text(json.dumps(manifest))
    r = harness.run("serve", "--analysis", folder, "--port", str(harness.free_port()))
    harness.assert_refused(r, r"threshold\.npy declares .* bytes of data but holds")


def _point_outside(path: Path) -> Path:
    """The skops file with the first tree's root's left child set past the tree."""
    with zipfile.ZipFile(path) as a:
        members = {i.filename: a.read(i) for i in a.infolist()}
    for name, raw in members.items():
        if not name.endswith(".npy"):
            continue
        arr = np.load(io.BytesIO(raw), allow_pickle=False)
        if arr.dtype.names and "left_child" in arr.dtype.names:
            arr["left_child"][0] = 10**6
            buf = io.BytesIO()
            np.save(buf, arr, allow_pickle=False)
            members[name] = buf.getvalue()
            break
    else:
        raise AssertionError("no node array in the skops file")
    out = path.with_name("bad_" + path.name)
    with zipfile.ZipFile(out, "w") as b:
        for name, raw in members.items():
            b.writestr(name, raw)
    return out


@pytest.mark.parametrize("kind", ["forest", "tree"])
def test_a_skops_tree_pointing_outside_itself_is_refused(kind: str, tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    x, y = rng.random((80, 3)), rng.integers(0, 3, 80)
    path = tmp_path / f"{kind}.skops"
    if kind == "forest":
        save_skops(RandomForestClassifier(n_estimators=3, random_state=0).fit(x, y), path)
        load, good = load_skops, load_skops(path)
    else:
        save_tree_skops(DecisionTreeClassifier(random_state=0).fit(x, y), path)
        load, good = load_tree_skops, load_tree_skops(path)
    assert good.predict(x).shape == (80,)
    with pytest.raises(ValueError, match="points outside the tree"):
        load(_point_outside(path))
