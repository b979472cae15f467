"""One run of a bench script: its output, its JSON, why it failed, and the machine around it.

The script runs in a process group of its own (:func:`common.procs.run_group`), so that a
timeout or Ctrl-C stops everything it started. Other work on this shared VM depresses the
figures, so the cores it kept busy are sampled just before the script starts and just after
its processes are gone, and the CPU time the hypervisor stole in between is kept.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from common import ROOT
from common.host import IDLE_SAMPLE, busy_cores, cpu_times, load1, steal_between
from common.procs import run_group

PYTHON = ROOT / ".venv" / "bin" / "python"
PYTHON_REL = ".venv/bin/python"
BUSY_WARNING = 0.5  # cores busy with other work at which a script's figures are flagged
DOC_SUFFIXES = (".md", ".rst", ".txt", ".png", ".svg", ".jpg")  # cannot change a figure


@dataclass
class RunResult:
    """One script's run: its captured output, parsed JSON (if any) and failure (if any)."""

    name: str
    command: list[str]
    returncode: int | None
    seconds: float
    stdout: str
    stderr: str
    data: dict[str, Any] | None
    failure: str | None
    load_before: float | None
    steal: float | None  # share of CPU time stolen by the hypervisor during the run
    busy_before: float | None  # cores busy with other work just before the script started
    busy_after: float | None  # and just after it ended (its processes all gone)
    tree_changed: list[str] = field(default_factory=list)  # files edited while it ran

    def contended(self) -> bool:
        """Whether other work was using a noticeable share of the machine around the run."""
        return any(b is not None and b >= BUSY_WARNING for b in (self.busy_before, self.busy_after))


def last_json_object(stdout: str) -> dict[str, Any] | None:
    """The last line of ``stdout`` that is a JSON object, or None."""
    for line in reversed(stdout.splitlines()):
        line = line.strip()
        if not line.startswith("{"):
            continue
        try:
            obj = json.loads(line)
        except ValueError:
            continue
        if isinstance(obj, dict):
            return obj
    return None


def run_script(name: str, timeout: float) -> RunResult:
    """Run ``bench/<name>.py``, streaming and capturing its output, within ``timeout``."""
    cmd = [str(PYTHON), str(Path("bench") / f"{name}.py")]
    print(f"\n== bench/{name}.py (timeout {timeout:g} s)", flush=True)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}  # so that progress shows through the pipe
    busy_before = busy_cores()  # nothing of ours runs now: this is other work
    load_before, cpu0 = load1(), cpu_times()
    t0 = time.perf_counter()
    run = run_group(cmd, cwd=ROOT, env=env, timeout=timeout)  # the script's own group
    seconds = time.perf_counter() - t0
    steal = steal_between(cpu0, cpu_times())
    busy_after = busy_cores()
    data = last_json_object(run.stdout)
    failure: str | None = None
    if run.timed_out:
        failure = f"timed out after {timeout:g} s"
    elif run.returncode is not None and run.returncode < 0:
        failure = f"killed by signal {-run.returncode}"
    elif run.returncode != 0:
        failure = f"exited with status {run.returncode}"
    elif data is None:
        failure = "printed no JSON object line on stdout"
    state = f"FAILED ({failure})" if failure else "ok"
    print(f"-- bench/{name}.py: {state} in {seconds:.1f} s", flush=True)
    return RunResult(
        name=name,
        command=[PYTHON_REL, f"bench/{name}.py"],
        returncode=run.returncode,
        seconds=seconds,
        stdout=run.stdout,
        stderr=run.stderr,
        data=data,
        failure=failure,
        load_before=load_before,
        steal=steal,
        busy_before=busy_before,
        busy_after=busy_after,
    )


def circumstances(res: RunResult) -> list[str]:
    """The report's paragraphs on how the run went: its time, the load and steal, other
    work around it, and files edited while it ran (each a reason to doubt a figure)."""
    context = f"Ran for {res.seconds:.0f} s"
    if res.load_before is not None:
        context += f"; 1-minute load average {res.load_before} before it started"
    if res.steal is not None:
        context += f"; CPU steal {res.steal:.1%} during the run"
    if res.busy_before is not None and res.busy_after is not None:
        context += (
            f"; other work kept {res.busy_before:.2f} cores busy just before it and "
            f"{res.busy_after:.2f} just after (each sampled over {IDLE_SAMPLE:g} s)"
        )
    lines = [context + ".", ""]
    code = [p for p in res.tree_changed if not p.endswith(DOC_SUFFIXES)]
    docs = [p for p in res.tree_changed if p.endswith(DOC_SUFFIXES)]
    if code:
        lines += [
            "**Warning**: these files changed in the working tree while it ran: "
            f"{', '.join(f'`{p}`' for p in code)}; its figures may come from a mix of their "
            "versions.",
            "",
        ]
    if docs:
        lines += [
            f"Documentation changed in the working tree while it ran (no effect on its "
            f"figures): {', '.join(f'`{p}`' for p in docs)}.",
            "",
        ]
    if res.contended():
        lines += [
            f"**Warning**: other work was running on this {os.cpu_count()}-core machine "
            "around this benchmark, so its figures (those of multi-core variants above all) "
            "are likely depressed.",
            "",
        ]
    return lines
