"""Run a public entry point on a hostile input the way a user would: the ``shapdrive``
console script in a subprocess, under an address-space limit and a timeout, and check that
it refused cleanly (exit 2, its own message, no traceback, no signal, nothing written).

The limit is ``RLIMIT_AS`` (what ``prlimit --as`` sets): an allocation past it fails in
the child alone, so a file that would make shapdrive allocate gigabytes shows up as a
``MemoryError`` or a signal here instead of taking the machine with it.
"""

from __future__ import annotations

import os
import re
import resource
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

SHAPDRIVE = Path(sys.executable).with_name("shapdrive")
MEMORY_LIMIT = 3 << 29
"""1.5 GiB of address space: `shapdrive record` on the shipped model needs about 1 GiB."""
TIMEOUT = 300.0
"""Seconds a command may run [s]; a refusal takes a few."""


@dataclass(frozen=True)
class Run:
    args: tuple[str, ...]
    returncode: int
    stdout: str
    stderr: str

    def __str__(self) -> str:
        return (
            f"shapdrive {' '.join(self.args)} -> {self.returncode}\n"
            f"stdout: {self.stdout[-2000:]}\nstderr: {self.stderr[-4000:]}"
        )


def _limit(memory: int) -> None:
    resource.setrlimit(resource.RLIMIT_AS, (memory, memory))


def run(
    *args: str | os.PathLike[str],
    cwd: Path | None = None,
    env: dict[str, str] | None = None,
    memory: int = MEMORY_LIMIT,
    timeout: float = TIMEOUT,
) -> Run:
    """``shapdrive ARGS`` in a subprocess under ``memory`` bytes of address space."""
    words = tuple(str(a) for a in args)
    full_env = {**os.environ, "SDL_VIDEODRIVER": "dummy", "MPLBACKEND": "Agg", **(env or {})}
    p = subprocess.run(
        [str(SHAPDRIVE), *words],
        cwd=cwd,
        env=full_env,
        capture_output=True,
        text=True,
        timeout=timeout,
        preexec_fn=lambda: _limit(memory),
    )
    return Run(words, p.returncode, p.stdout, p.stderr)


def assert_refused(r: Run, *patterns: str) -> None:
    """Exit 2 with a one-line ``shapdrive CMD: error: ...`` that matches each pattern
    (regular expressions, searched in stderr), no traceback, no signal, no MemoryError."""
    assert r.returncode == 2, str(r)
    assert "Traceback" not in r.stderr and "MemoryError" not in r.stderr, str(r)
    assert re.search(r"shapdrive \S+: error: ", r.stderr), str(r)
    for p in patterns:
        assert re.search(p, r.stderr), f"{p!r} not in the message\n{r}"


def assert_nothing_written(folder: Path) -> None:
    """``folder`` does not exist, or holds no file (a refusal writes nothing)."""
    if folder.exists():
        files = [p for p in folder.rglob("*") if p.is_file()]
        assert not files, f"a refused command wrote {files}"


SENTINEL_MODULE = "shapdrive_sentinel_module"


def sentinel(tmp: Path) -> tuple[dict[str, str], Path]:
    """A module on ``PYTHONPATH`` that leaves a marker file when it is imported: the env to
    run with and the marker, which must not exist afterwards (nothing imported it)."""
    pkg = tmp / "sentinel_path"
    pkg.mkdir(exist_ok=True)
    marker = tmp / "sentinel_imported"
    (pkg / f"{SENTINEL_MODULE}.py").write_text(
        f"open({str(marker)!r}, 'w').write('imported')\nclass Vehicle:\n    pass\n"
    )
    path = os.pathsep.join(p for p in (str(pkg), os.environ.get("PYTHONPATH", "")) if p)
    return {"PYTHONPATH": path}, marker


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])
