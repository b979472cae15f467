"""Write a file or a folder so that it appears whole or not at all, with the permissions
the user's umask gives.

Every artefact shapdrive writes goes through here: a temporary name beside the target
(same file system, so ``os.replace`` is atomic), renamed into place only once complete.
A crash, a full disk or a kill leaves the old artefact or none, never half of one.
``tempfile`` creates files 0600 and folders 0700 whatever the umask; the helpers give
them the modes ``open`` and ``mkdir`` would (0666 and 0777 less the umask).
"""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
import socket
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import BinaryIO

PART_SUFFIX = ".part"
"""The suffix of a file still being written (a recording's ``.mcap.part``): renamed away
only once the file is complete."""

FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EFBIG, errno.EDQUOT})
"""A write failed for want of room: the disk, a quota or a file-size limit."""


def current_umask() -> int:
    """The process's umask, read without changing it where Linux shows it (``os.umask``
    alone sets it, and a thread creating a file in between would get the wrong mode)."""
    with contextlib.suppress(OSError, ValueError):
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _owner_tag() -> str:
    """Host and pid, so a later run can tell a dead writer's leftovers from a live one's."""
    return f"{socket.gethostname()}-{os.getpid()}"


def _temp_prefix(path: Path) -> str:
    return f".{path.name}.{_owner_tag()}."


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(path: str | Path, *, suffix: str = ".part") -> Iterator[Path]:
    """Yield a fresh temporary path beside ``path`` for the caller to write; on a clean
    exit it gets the umask's mode, is synced and renamed over ``path``; on an error it is
    removed and the error propagates."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(dir=path.parent, prefix=_temp_prefix(path), suffix=suffix)
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        os.chmod(tmp, 0o666 & ~current_umask())
        _fsync(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write(path: str | Path, write: Callable[[BinaryIO], object]) -> Path:
    """Call ``write`` with a binary file open on a temporary path, then rename it over
    ``path`` (:func:`atomic_path`)."""
    path = Path(path)
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        write(fh)
    return path


def write_bytes(path: str | Path, data: bytes) -> Path:
    """``path.write_bytes(data)``, atomically (:func:`atomic_path`)."""
    return atomic_write(path, lambda fh: fh.write(data))


def write_text(path: str | Path, text: str) -> Path:
    """``path.write_text(text)`` in UTF-8, atomically (:func:`atomic_path`)."""
    return write_bytes(path, text.encode("utf-8"))


def _dead_leftover(entry: Path, base: str) -> bool:
    """A temporary folder of ``base`` whose writer, on this host, is no longer alive."""
    host = socket.gethostname()
    rest = entry.name.removeprefix(f".{base}.")
    owner, _, _ = rest.partition(".")
    h, _, pid = owner.rpartition("-")
    if h != host or not pid.isdigit():
        return False
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return True
    except PermissionError:
        return False
    return False


def sweep_leftovers(path: str | Path, *, suffix: str = ".tmp") -> list[Path]:
    """Remove the temporary folders that killed writers of ``path`` left beside it (a
    SIGKILL runs no clean-up); a live writer's are kept. Returns what was removed."""
    path = Path(path)
    removed: list[Path] = []
    if not path.parent.is_dir():
        return removed
    for entry in path.parent.glob(f".{path.name}.*{suffix}"):
        if entry.is_dir() and _dead_leftover(entry, path.name):
            shutil.rmtree(entry, ignore_errors=True)
            removed.append(entry)
    return removed


@contextlib.contextmanager
def atomic_dir(path: str | Path, *, overwrite: bool = False) -> Iterator[Path]:
    """Yield a fresh temporary folder beside ``path`` for the caller to fill; on a clean
    exit it gets the umask's mode and takes ``path``'s place (an old ``path`` is replaced
    only if ``overwrite``); on an error it is removed. Leftovers of killed writers are
    swept first."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; choose another --out or pass --overwrite")
    path.parent.mkdir(parents=True, exist_ok=True)
    sweep_leftovers(path)
    tmp = Path(tempfile.mkdtemp(prefix=_temp_prefix(path), suffix=".tmp", dir=path.parent))
    try:
        yield tmp
        os.chmod(tmp, 0o777 & ~current_umask())
        if path.exists():
            trash = path.with_name(f".{path.name}.{_owner_tag()}.old.tmp")
            path.rename(trash)
            tmp.rename(path)
            shutil.rmtree(trash)
        else:
            tmp.rename(path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


class DiskFullError(OSError):
    """A write failed for want of room; the message says where and what to do."""

    def __init__(self, message: str, errno_: int | None = errno.ENOSPC) -> None:
        super().__init__(message)
        self.errno = errno_

    def __str__(self) -> str:
        return str(self.args[0])


def is_full(error: BaseException) -> bool:
    """Whether ``error`` is a write that failed for want of room."""
    if isinstance(error, OSError) and error.errno in FULL_ERRNOS:
        return True
    text = str(error)
    return any(s in text for s in ("No space left", "File too large", "Disk quota exceeded"))
