"""bench/common: the helpers are never run as benches, every bench owns its rows, and a
stopped process group is really gone, even a member that ignores SIGTERM.

No bench runs here; the subprocesses are small Python programs that sleep.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.test_bench_report import BENCH, SCRIPTS, load, report, result  # bench/ on sys.path

# isort: split
from common import procs
from common.figures import Figures

IGNORE_TERM = "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); "
"""A Python program's prefix: from here on it ignores SIGTERM."""


def running(pid: int) -> bool:
    """Whether ``pid`` is a live process (a zombie is not: it only waits to be reaped)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state not in ("Z", "X")


def wait_gone(pid: int, seconds: float = 30.0) -> bool:
    """Whether ``pid`` stops running within ``seconds`` (SIGKILL lands asynchronously)."""
    deadline = time.monotonic() + seconds
    while running(pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    return not running(pid)


def start_group(code: str) -> tuple[subprocess.Popen[bytes], int]:
    """``python -c code`` leading a new process group; it prints a pid once it is set up."""
    proc = subprocess.Popen(
        [sys.executable, "-c", code], stdout=subprocess.PIPE, start_new_session=True
    )
    assert proc.stdout is not None
    pid = int(proc.stdout.readline())
    return proc, pid


def test_discover_skips_helpers_and_non_benches(tmp_path: Path) -> None:
    for name in ("report.py", "quickstart_model.py", "b.py", "a.py", "notes.txt"):
        (tmp_path / name).write_text("")
    (tmp_path / "common").mkdir()
    (tmp_path / "common" / "__init__.py").write_text("")
    (tmp_path / "common" / "procs.py").write_text("")
    (tmp_path / "folder.py").mkdir()  # a folder is no script, whatever its name
    assert report.discover(tmp_path) == ["a", "b"]


def test_no_helper_module_is_discovered() -> None:
    helpers = {p.stem for p in (BENCH / "common").glob("*.py")}
    assert helpers >= {"procs", "figures", "apps", "loadgen", "servers"}
    assert not helpers & set(SCRIPTS)
    assert "report" not in SCRIPTS and "quickstart_model" not in SCRIPTS


@pytest.mark.parametrize("name", SCRIPTS)
def test_every_bench_owns_its_rows(name: str) -> None:
    module = load(name)
    assert callable(module.rows), name
    assert isinstance(module.GOALS, dict), name


def test_a_bench_whose_module_fails_still_gets_its_json_shown() -> None:
    section = report.section(result("no_such_bench", {"answer": 42}))
    assert any(x.startswith("**Its rows could not be made**") for x in section.lines)
    assert "| `answer` | 42 |" in section.lines
    assert section.summary[0][1] == "(no headline figures known)"


def test_figures_tell_a_missing_key_from_a_null_one() -> None:
    f = Figures({"a": None, "b": {"c": 1}, "d": 2})
    assert f.get("a") is None and f.get("b", "c") == 1
    assert f.missing == []
    assert f.get("x") is None and f.get("b", "x") is None and f.get("d", "x") is None
    assert f.missing == ["x", "b.x", "d.x"]


def test_stop_group_kills_a_leader_that_ignores_sigterm() -> None:
    proc, pid = start_group(
        IGNORE_TERM + "import os; print(os.getpid(), flush=True); time.sleep(600)"
    )
    assert pid == proc.pid
    procs.stop_group(proc, grace=0.5)
    assert proc.returncode == -signal.SIGKILL
    assert not procs.kill_group(proc.pid, 0)


def test_stop_group_kills_a_member_that_outlives_its_leader() -> None:
    """The leader ends on SIGTERM; its child ignores it, and must not be left behind."""
    child = IGNORE_TERM + "time.sleep(600)"
    code = (
        "import subprocess, sys, time\n"
        f"c = subprocess.Popen([sys.executable, '-c', {child!r}])\n"
        "time.sleep(0.5)\n"  # so that the child has its handler before it is signalled
        "print(c.pid, flush=True)\n"
        "time.sleep(600)\n"
    )
    proc, grandchild = start_group(code)
    assert running(grandchild)
    procs.stop_group(proc, grace=0.5)
    assert proc.returncode == -signal.SIGTERM
    assert wait_gone(grandchild)


def test_run_group_stops_what_outlives_the_script(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(procs, "LEFTOVER_GRACE", 0.5)
    child = IGNORE_TERM + "import os; print(os.getpid(), flush=True); time.sleep(600)"
    code = (
        "import subprocess, sys\n"
        f"c = subprocess.Popen([sys.executable, '-c', {child!r}], stdout=subprocess.PIPE)\n"
        "print('child', c.stdout.readline().decode().strip(), flush=True)\n"
        "print('{\"done\": true}')\n"
    )
    run = procs.run_group([sys.executable, "-c", code], cwd=BENCH, timeout=60)
    assert run.returncode == 0 and not run.timed_out
    assert run.stdout.splitlines()[-1] == '{"done": true}'
    grandchild = int(run.stdout.splitlines()[0].split()[1])
    assert wait_gone(grandchild)


def test_run_group_times_out_and_stops_the_script() -> None:
    code = IGNORE_TERM + "time.sleep(600)"
    run = procs.run_group([sys.executable, "-c", code], cwd=BENCH, timeout=1.0, grace=0.5)
    assert run.timed_out
    assert run.returncode is not None and run.returncode < 0  # SIGKILL, or SIGTERM if early


def test_children_stop_all_stops_every_group(tmp_path: Path) -> None:
    children = procs.Children(cwd=tmp_path, grace=0.5)
    code = IGNORE_TERM + "import os; print(os.getpid(), flush=True); time.sleep(600)"
    started = [children.start([sys.executable, "-c", code]) for _ in range(2)]
    pids = [int(p.stdout.readline()) for p in started]  # type: ignore[union-attr]
    children.stop_all()
    assert children.procs == []
    assert [p.returncode for p in started] == [-signal.SIGKILL] * 2
    assert not any(running(pid) for pid in pids)


def test_signals_unwind_turns_sigterm_into_interrupted() -> None:
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(procs.Interrupted, match="SIGTERM"), procs.signals_unwind():
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(30)  # the handler raises at once; this is never reached in full
    assert signal.getsignal(signal.SIGTERM) is before
