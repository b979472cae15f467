"""Subprocesses in process groups of their own, stopped whole, also on Ctrl-C or SIGTERM.

A bench starts servers, load generators and other scripts, and these start children of
their own (uvicorn's workers, a pool). Each is started in a new session, so that Ctrl-C
at the terminal reaches the bench only and the bench decides how its children end: the
whole group gets SIGTERM, then SIGKILL for whatever is left after a grace period. SIGTERM
and SIGHUP to the bench raise :class:`Interrupted`, which unwinds like Ctrl-C through the
``finally`` blocks that stop the groups.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

KILL_GRACE = 15.0  # seconds between SIGTERM and SIGKILL of a process group
LEFTOVER_GRACE = 5.0  # the same, for what outlived a finished leader


class Interrupted(Exception):
    """SIGTERM or SIGHUP arrived; unwinds like Ctrl-C so that every child is stopped."""


def _raise_interrupted(signum: int, _frame: object) -> None:
    raise Interrupted(signal.Signals(signum).name)


@contextlib.contextmanager
def signals_unwind() -> Iterator[None]:
    """Within: SIGTERM and SIGHUP raise :class:`Interrupted`, SIGINT raises
    KeyboardInterrupt even if this process was started with SIGINT ignored (a background
    job of a script); the old handlers come back on exit."""
    old = {s: signal.signal(s, _raise_interrupted) for s in (signal.SIGTERM, signal.SIGHUP)}
    old[signal.SIGINT] = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def kill_group(pgid: int, sig: int) -> bool:
    """Send ``sig`` to the process group we created; whether it still had a member."""
    try:
        os.killpg(pgid, sig)
    except ProcessLookupError:
        return False
    except PermissionError:  # only processes we started are in the group; be safe anyway
        return False
    return True


def stop_group(proc: subprocess.Popen[bytes], grace: float = KILL_GRACE) -> None:
    """SIGTERM the process group ``proc`` leads, then SIGKILL whatever is left after
    ``grace`` seconds (the leader and every other member: a child that ignores SIGTERM,
    or one that outlived its parent)."""
    pgid = proc.pid
    if kill_group(pgid, signal.SIGTERM):
        deadline = time.monotonic() + grace
        while time.monotonic() < deadline:
            if proc.poll() is not None and not kill_group(pgid, 0):
                break
            time.sleep(0.1)
        kill_group(pgid, signal.SIGKILL)
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(timeout=grace)


def pump(src: IO[bytes], sink: IO[bytes], buf: bytearray) -> None:
    """Copy ``src`` to ``sink`` as it arrives (so progress shows) and into ``buf``."""
    read = getattr(src, "read1", src.read)
    while chunk := read(65536):
        buf += chunk
        with contextlib.suppress(OSError, ValueError):  # a closed terminal must not stop us
            sink.write(chunk)
            sink.flush()


@dataclass(frozen=True)
class Finished:
    """What :func:`run_group` saw of a command."""

    returncode: int | None
    stdout: str
    stderr: str
    timed_out: bool


def run_group(
    cmd: Sequence[str],
    *,
    cwd: Path,
    timeout: float,
    env: dict[str, str] | None = None,
    grace: float = KILL_GRACE,
) -> Finished:
    """Run ``cmd`` in a process group of its own, its output shown as it comes and
    captured; the group is stopped on ``timeout``, on any exception here (Ctrl-C,
    :class:`Interrupted`, re-raised), and if members outlive the leader."""
    proc = subprocess.Popen(
        list(cmd),
        cwd=cwd,
        env=env,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        start_new_session=True,
    )
    out, err = bytearray(), bytearray()
    assert proc.stdout is not None and proc.stderr is not None
    pumps = [
        threading.Thread(target=pump, args=(proc.stdout, sys.stdout.buffer, out), daemon=True),
        threading.Thread(target=pump, args=(proc.stderr, sys.stderr.buffer, err), daemon=True),
    ]
    for t in pumps:
        t.start()
    timed_out = False
    try:
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        timed_out = True
        stop_group(proc, grace)
    except BaseException:
        stop_group(proc, grace)
        raise
    if kill_group(proc.pid, 0):  # something it started outlived it
        stop_group(proc, LEFTOVER_GRACE)
    for t in pumps:
        t.join(timeout=10)
    return Finished(
        proc.returncode, out.decode(errors="replace"), err.decode(errors="replace"), timed_out
    )


@dataclass
class Children:
    """Every long-lived subprocess a bench started; each is stopped by its own group."""

    cwd: Path
    grace: float = 5.0  # uvicorn and wrk end well within it of SIGTERM
    procs: list[subprocess.Popen[bytes]] = field(default_factory=list)

    def start(self, cmd: Sequence[str], log: Path | None = None) -> subprocess.Popen[bytes]:
        """Start ``cmd``, its output (stderr too) into ``log``, or a pipe without one."""
        out = open(log, "wb") if log is not None else subprocess.PIPE  # noqa: SIM115
        try:
            proc = subprocess.Popen(
                list(cmd),
                cwd=self.cwd,
                stdin=subprocess.DEVNULL,
                stdout=out,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
        finally:
            if log is not None:
                out.close()  # type: ignore[union-attr]
        self.procs.append(proc)
        return proc

    def stop(self, proc: subprocess.Popen[bytes]) -> None:
        """Stop ``proc``'s group and forget it."""
        stop_group(proc, self.grace)
        if proc.stdout is not None:
            proc.stdout.close()
        if proc in self.procs:
            self.procs.remove(proc)

    def stop_all(self) -> None:
        while self.procs:
            self.stop(self.procs[-1])


def shapdrive_exe() -> str:
    """The ``shapdrive`` console script of this interpreter's environment."""
    exe = Path(sys.executable).with_name("shapdrive")
    return str(exe) if exe.exists() else (shutil.which("shapdrive") or "shapdrive")
