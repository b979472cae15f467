"""Inputs and outputs on URIs that pyarrow's filesystems understand (``s3://``, ``gs://``,
``hdfs://``, ``file://``...), beside plain paths.

MCAP readers need a local file, and the analysis folder is built in place and renamed,
which object stores cannot do. So a URI input is copied to a local temporary file by
whoever reads it (the driver, or the Ray task that ingests it: the bytes never pass
through the driver), and a URI output is built locally and uploaded, ``manifest.json``
last: until that lands, the folder lacks the file every reader requires first, so an
interrupted upload never looks complete.

Credentials are pyarrow's: for S3, the usual ``AWS_*`` variables or profile.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

from infra.files import PART_SUFFIX

if TYPE_CHECKING:
    from pyarrow.fs import FileSystem

COPY_BLOCK = 1 << 22


def is_uri(text: str | os.PathLike[str]) -> bool:
    """``scheme://...`` (a Windows drive letter or a plain path is not)."""
    s = str(text)
    scheme, sep, _ = s.partition("://")
    return bool(sep) and len(scheme) > 1 and scheme.replace("+", "").isalnum()


def path_or_uri(text: str) -> Path | str:
    """A command line's place: a URI kept as text (a Path would fold ``s3://`` to
    ``s3:/``), anything else a Path."""
    return text if is_uri(text) else Path(text)


def filesystem(uri: str) -> tuple[FileSystem, str]:
    """``(pyarrow FileSystem, path inside it)``; a clear error for a scheme pyarrow lacks."""
    from pyarrow import fs  # lazy: pyarrow takes half a second, and only URIs need it

    try:
        found: tuple[FileSystem, str] = fs.FileSystem.from_uri(uri)
        return found
    except (ValueError, OSError) as e:
        raise ValueError(
            f"cannot open {uri}: {e}. Give a local path, or a URI pyarrow's filesystems "
            "understand (s3://, gs://, hdfs://, file://)"
        ) from None


def _is_drive_file(name: str) -> bool:
    return name.endswith(".mcap") or name.endswith(".mcap" + PART_SUFFIX)


def list_drive_files(uri: str) -> list[str]:
    """The ``.mcap`` (and ``.mcap.part``) files a URI names: itself, or those directly
    inside it, sorted; as URIs."""
    from pyarrow import fs as pafs  # lazy: pyarrow takes half a second, and only URIs need it

    fs, path = filesystem(uri)
    info = fs.get_file_info(path)
    scheme = uri.split("://", 1)[0]
    if info.type == pafs.FileType.File:
        return [uri]
    if info.type == pafs.FileType.NotFound:
        raise FileNotFoundError(f"{uri} does not exist")
    found = sorted(
        i.path for i in fs.get_file_info(pafs.FileSelector(path)) if _is_drive_file(i.base_name)
    )
    if not found:
        raise FileNotFoundError(f"{uri} holds no .mcap files")
    return [f"{scheme}://{p}" if scheme != "file" else f"file://{p}" for p in found]


@contextmanager
def local_copy(uri: str) -> Iterator[Path]:
    """A local temporary copy of the file at ``uri``, with its name (so ``.part`` stays
    ``.part``), removed afterwards."""
    fs, path = filesystem(uri)
    d = Path(tempfile.mkdtemp(prefix="shapdrive-in-"))
    local = d / Path(path).name
    try:
        with fs.open_input_stream(path) as src, open(local, "wb") as dst:
            while block := src.read(COPY_BLOCK):
                dst.write(block)
        yield local
    finally:
        shutil.rmtree(d, ignore_errors=True)


def exists(uri: str) -> bool:
    """Whether anything is at ``uri``."""
    from pyarrow import fs as pafs  # lazy: pyarrow takes half a second, and only URIs need it

    fs, path = filesystem(uri)
    return bool(fs.get_file_info(path).type != pafs.FileType.NotFound)


def upload_folder(local: Path, uri: str, *, last: str | None = None, replace: bool = False) -> None:
    """Copy the folder ``local`` to ``uri``, file by file, ``last`` at the end. With
    ``replace``, what was at ``uri`` is deleted first."""
    fs, root = filesystem(uri)
    if replace:
        from pyarrow import fs as pafs  # lazy: pyarrow takes half a second; URIs only

        if fs.get_file_info(root).type != pafs.FileType.NotFound:
            fs.delete_dir(root)
    fs.create_dir(root, recursive=True)
    files = sorted(p for p in local.rglob("*") if p.is_file())
    files.sort(key=lambda p: p.relative_to(local).as_posix() == last)
    for p in files:
        rel = p.relative_to(local).as_posix()
        target = f"{root.rstrip('/')}/{rel}"
        if "/" in rel:
            fs.create_dir(target.rsplit("/", 1)[0], recursive=True)
        with open(p, "rb") as src, fs.open_output_stream(target) as dst:
            while block := src.read(COPY_BLOCK):
                dst.write(block)


def upload_file(local: Path, uri: str) -> None:
    fs, path = filesystem(uri)
    if "/" in path.rstrip("/"):
        fs.create_dir(path.rsplit("/", 1)[0], recursive=True)
    with open(local, "rb") as src, fs.open_output_stream(path) as dst:
        while block := src.read(COPY_BLOCK):
            dst.write(block)


__all__ = [
    "exists",
    "filesystem",
    "is_uri",
    "list_drive_files",
    "local_copy",
    "upload_file",
    "upload_folder",
]
