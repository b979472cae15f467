"""``infra.files``: whole or nothing, with the umask's modes."""

from __future__ import annotations

import os
import socket
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from infra.files import (
    DiskFullError,
    atomic_dir,
    atomic_path,
    current_umask,
    is_full,
    sweep_leftovers,
    write_text,
)


def _mode(p: Path) -> int:
    return stat.S_IMODE(p.stat().st_mode)


def test_a_failed_write_keeps_the_old_file_and_no_temporary(tmp_path: Path) -> None:
    target = write_text(tmp_path / "a.json", "old")
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_text("half")
        raise RuntimeError("crash")
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json"]


def test_a_failed_folder_leaves_nothing(tmp_path: Path) -> None:
    with pytest.raises(RuntimeError), atomic_dir(tmp_path / "out") as tmp:
        (tmp / "x").write_text("1")
        raise RuntimeError("crash")
    assert list(tmp_path.iterdir()) == []


def test_overwrite_replaces_and_refuses_without_it(tmp_path: Path) -> None:
    out = tmp_path / "out"
    with atomic_dir(out) as tmp:
        (tmp / "x").write_text("1")
    with pytest.raises(FileExistsError, match="pass --overwrite"), atomic_dir(out):
        pass
    with atomic_dir(out, overwrite=True) as tmp:
        (tmp / "y").write_text("2")
    assert sorted(p.name for p in out.iterdir()) == ["y"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


@pytest.mark.parametrize("umask", [0o022, 0o077, 0o002])
def test_modes_follow_the_umask(tmp_path: Path, umask: int) -> None:
    """In a child process, since the umask is the whole process's."""
    code = (
        "import os, sys; from pathlib import Path; "
        f"os.umask({umask}); "
        "from infra.files import atomic_dir, write_text, current_umask; "
        "out = Path(sys.argv[1]); "
        "assert current_umask() == os.umask(current_umask()); "
        "cm = atomic_dir(out / 'dir'); tmp = cm.__enter__(); "
        "write_text(tmp / 'f.txt', 'x'); cm.__exit__(None, None, None)"
    )
    subprocess.run([sys.executable, "-c", code, str(tmp_path)], check=True)
    assert _mode(tmp_path / "dir") == 0o777 & ~umask
    assert _mode(tmp_path / "dir" / "f.txt") == 0o666 & ~umask


def test_current_umask_does_not_change_it() -> None:
    before = os.umask(0o022)
    try:
        assert current_umask() == 0o022
        assert current_umask() == 0o022
    finally:
        os.umask(before)


def test_sweep_removes_a_dead_writers_leftovers_only(tmp_path: Path) -> None:
    host = socket.gethostname()
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = tmp_path / f".out.{host}-{dead.pid}.abc.tmp"
    live = tmp_path / f".out.{host}-{os.getpid()}.def.tmp"
    other_host = tmp_path / f".out.elsewhere-{dead.pid}.ghi.tmp"
    for d in (stale, live, other_host):
        d.mkdir()
        (d / "steps.parquet").write_bytes(b"x")
    assert sweep_leftovers(tmp_path / "out") == [stale]
    assert not stale.exists() and live.exists() and other_host.exists()


def test_full_disk_errors() -> None:
    import errno

    assert is_full(OSError(errno.ENOSPC, "No space left on device"))
    assert is_full(OSError(errno.EFBIG, "File too large"))
    assert is_full(OSError("IOError: File too large. Detail: [errno 27]"))  # pyarrow's
    assert not is_full(OSError(errno.EACCES, "Permission denied"))
    e = DiskFullError("the analysis could not be written", errno.EFBIG)
    assert str(e) == "the analysis could not be written" and e.errno == errno.EFBIG
