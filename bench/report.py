"""Run every benchmark under ``bench/`` and write their figures to ``BENCHMARKS.md``.

``make bench`` runs this file. It discovers every ``bench/*.py`` except itself (sorted),
runs each as ``.venv/bin/python bench/<name>.py`` from the repository root with a
per-script timeout, streams its output to the terminal while capturing it, and parses
the last JSON object line of its stdout (every benchmark script ends with one).

The report has a header (date, machine, package versions, git commit), one section per
script (the command that reproduces it, a table of its headline figures, each against
the baseline measured in the same run, with its goal, and the full JSON in a collapsed
block) and a final summary table. Every figure in it comes from this run's JSON, and so
does every goal: each script sets its goals once (a module-level ``GOALS``, which
``tests/test_bench_report.py`` also reads) and emits all of them in its JSON, as

    "goals": {"<key>": {"op": ">=" | "<=", "value": <number>, "on": "ratio" | "measured",
                        "what": "<one line: what it is a goal for>"}}

``on`` names the column of the figure's row that the goal is on; ``what`` is for readers
of the JSON. This file keeps no goal values of its own, so that a goal cannot differ
between a script and its report: a row whose goal is missing from the JSON (or not of
that shape) shows "—" for it and is listed as missing, in its section and the summary.

A script that fails, times out or prints no JSON is recorded as failed with the reason;
the report is still written, and this script then exits with status 1. Ctrl-C (or
SIGTERM) stops the running script and exits with status 130 without writing a report.

    .venv/bin/python bench/report.py                      # all, into BENCHMARKS.md
    .venv/bin/python bench/report.py --only env_speed --out /tmp/b.md --timeout 300
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as dt
import hashlib
import json
import math
import os
import platform
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from infra.files import write_text

ROOT = Path(__file__).resolve().parents[1]
BENCH = Path(__file__).resolve().parent
PYTHON = ROOT / ".venv" / "bin" / "python"
PYTHON_REL = ".venv/bin/python"
SELF = Path(__file__).resolve().stem
DEFAULT_TIMEOUT = 900.0
KILL_GRACE = 15.0  # seconds between SIGTERM and SIGKILL of a script's process group
TAIL_LINES = 40  # output lines kept in the report of a failed script
IDLE_SAMPLE = 2.0  # seconds over which other work on the machine is sampled, around a script
BUSY_WARNING = 0.5  # cores busy with other work at which a script's figures are flagged
MAX_PATHS = 12  # uncommitted paths named in the header
DOC_SUFFIXES = (".md", ".rst", ".txt", ".png", ".svg", ".jpg")  # cannot change a figure
PACKAGES = ("torch", "numpy", "rerun-sdk", "shap", "fastapi", "uvicorn")

NONE = "—"  # shown where a row has no baseline, ratio or goal


class Interrupted(Exception):
    """Raised by the SIGTERM/SIGHUP handler, so that the running script is stopped."""


# -- running the scripts ----------------------------------------------------------------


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


NOT_BENCHES = frozenset({"quickstart_model"})
"""Scripts in bench/ that make inputs for the benches rather than measure anything."""


def discover(bench: Path = BENCH) -> list[str]:
    """Every ``bench/*.py`` but this file and :data:`NOT_BENCHES`, by name, sorted."""
    return sorted(
        p.stem for p in bench.glob("*.py") if p.stem != SELF and p.stem not in NOT_BENCHES
    )


def _pump(src: IO[bytes], sink: IO[bytes], buf: bytearray) -> None:
    """Copy ``src`` to ``sink`` as it arrives (so progress shows) and into ``buf``."""
    read = getattr(src, "read1", src.read)
    while chunk := read(65536):
        buf += chunk
        with contextlib.suppress(OSError, ValueError):  # a closed terminal must not stop us
            sink.write(chunk)
            sink.flush()


def _kill_group(pgid: int, sig: int) -> bool:
    """Send ``sig`` to the process group we created; whether it still had a member."""
    try:
        os.killpg(pgid, sig)
    except ProcessLookupError:
        return False
    except PermissionError:  # only processes we started are in the group; be safe anyway
        return False
    return True


def _stop_group(proc: subprocess.Popen[bytes], grace: float = KILL_GRACE) -> None:
    """SIGTERM the script's process group, then SIGKILL whatever is left after ``grace``."""
    pgid = proc.pid
    if _kill_group(pgid, signal.SIGTERM):
        deadline = time.monotonic() + grace
        while time.monotonic() < deadline:
            if proc.poll() is not None and not _kill_group(pgid, 0):
                break
            time.sleep(0.1)
        _kill_group(pgid, signal.SIGKILL)
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(timeout=grace)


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


def _cpu_times() -> tuple[int, int, int] | None:
    """(total, steal, busy) jiffies of all CPUs from /proc/stat, or None where unavailable."""
    try:
        fields = Path("/proc/stat").read_text().splitlines()[0].split()
    except (OSError, IndexError):
        return None
    if fields[0] != "cpu" or len(fields) < 9:
        return None
    values = [int(v) for v in fields[1:9]]  # user nice system idle iowait irq softirq steal
    busy = values[0] + values[1] + values[2] + values[5] + values[6]
    return sum(values), values[7], busy


def busy_cores(seconds: float = IDLE_SAMPLE) -> float | None:
    """How many cores were busy (not idle, not stolen) over the next ``seconds``."""
    a = _cpu_times()
    time.sleep(seconds)
    b = _cpu_times()
    if a is None or b is None or b[0] <= a[0]:
        return None
    return (b[2] - a[2]) / (b[0] - a[0]) * (os.cpu_count() or 1)


def _load1() -> float | None:
    try:
        return round(os.getloadavg()[0], 2)
    except OSError:
        return None


def run_script(name: str, timeout: float) -> RunResult:
    """Run ``bench/<name>.py``, streaming and capturing its output, within ``timeout``."""
    cmd = [str(PYTHON), str(Path("bench") / f"{name}.py")]
    print(f"\n== bench/{name}.py (timeout {timeout:g} s)", flush=True)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}  # so that progress shows through the pipe
    busy_before = busy_cores()  # nothing of ours runs now: this is other work
    load_before, cpu0 = _load1(), _cpu_times()
    t0 = time.perf_counter()
    proc = subprocess.Popen(
        cmd,
        cwd=ROOT,
        env=env,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        start_new_session=True,  # its own process group, so that a timeout stops it all
    )
    out, err = bytearray(), bytearray()
    assert proc.stdout is not None and proc.stderr is not None
    pumps = [
        threading.Thread(target=_pump, args=(proc.stdout, sys.stdout.buffer, out), daemon=True),
        threading.Thread(target=_pump, args=(proc.stderr, sys.stderr.buffer, err), daemon=True),
    ]
    for t in pumps:
        t.start()
    failure: str | None = None
    try:
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        failure = f"timed out after {timeout:g} s"
        _stop_group(proc)
    except BaseException:  # Ctrl-C or SIGTERM: stop the script and everything it started
        _stop_group(proc)
        raise
    if _kill_group(proc.pid, 0):  # something it started outlived it
        _stop_group(proc, grace=5.0)
    for t in pumps:
        t.join(timeout=10)
    seconds = time.perf_counter() - t0
    cpu1 = _cpu_times()
    steal = None
    if cpu0 is not None and cpu1 is not None and cpu1[0] > cpu0[0]:
        steal = (cpu1[1] - cpu0[1]) / (cpu1[0] - cpu0[0])
    busy_after = busy_cores()
    stdout, stderr = out.decode(errors="replace"), err.decode(errors="replace")
    data = last_json_object(stdout)
    if failure is None and proc.returncode != 0:
        failure = f"exited with status {proc.returncode}"
        if proc.returncode < 0:
            failure = f"killed by signal {-proc.returncode}"
    if failure is None and data is None:
        failure = "printed no JSON object line on stdout"
    state = f"FAILED ({failure})" if failure else "ok"
    print(f"-- bench/{name}.py: {state} in {seconds:.1f} s", flush=True)
    return RunResult(
        name=name,
        command=[PYTHON_REL, f"bench/{name}.py"],
        returncode=proc.returncode,
        seconds=seconds,
        stdout=stdout,
        stderr=stderr,
        data=data,
        failure=failure,
        load_before=load_before,
        steal=steal,
        busy_before=busy_before,
        busy_after=busy_after,
    )


# -- machine and repository -------------------------------------------------------------


def _read(path: str) -> str:
    try:
        return Path(path).read_text()
    except OSError:
        return ""


def _git(*args: str) -> str | None:
    try:
        r = subprocess.run(
            ["git", *args], cwd=ROOT, capture_output=True, text=True, timeout=30, check=True
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return r.stdout


def _porcelain_paths(porcelain: str) -> list[str]:
    paths = []
    for line in porcelain.splitlines():
        if len(line) > 3:
            path = line[3:].split(" -> ")[-1].strip('"')
            paths.append(path)
    return paths


def _digest(path: Path) -> str:
    """The content of a file (or of every file under a folder), as a hash; "absent" if none."""
    h = hashlib.sha1()
    try:
        if path.is_file():
            h.update(path.read_bytes())
        elif path.is_dir():
            for p in sorted(path.rglob("*")):
                if p.is_file():
                    h.update(str(p.relative_to(path)).encode() + b"\0" + p.read_bytes())
        else:
            return "absent"
    except OSError:
        return "unreadable"
    return h.hexdigest()


class TreeWatch:
    """Snapshots of the working tree, to tell which files changed while a script ran.

    Other people may edit (or commit) in this tree during a run. A snapshot hashes every
    path that ``git status`` lists, and every path it listed before, so that a file
    committed unchanged does not count as changed. The report itself does not count.
    """

    def __init__(self, out: Path) -> None:
        with contextlib.suppress(ValueError):
            out = out.resolve().relative_to(ROOT)
        self.out = str(out)
        self.seen: set[str] = set()
        self.failed = False

    def head(self) -> str | None:
        head = _git("rev-parse", "--short", "HEAD")
        return head.strip() if head else None

    def snapshot(self) -> dict[str, str]:
        """Path -> content hash of every path that is, or was, uncommitted; and HEAD."""
        porcelain = _git("status", "--porcelain", "--untracked-files=all")
        if porcelain is None:
            self.failed = True
            return {}
        dirty = [p for p in _porcelain_paths(porcelain) if p != self.out]
        self.seen.update(dirty)
        snap = {p: _digest(ROOT / p) for p in sorted(self.seen)}
        snap[":dirty"] = "\n".join(sorted(dirty))
        snap[":HEAD"] = self.head() or "unknown"
        return snap

    @staticmethod
    def changed(a: dict[str, str], b: dict[str, str]) -> list[str]:
        """Paths whose content differs between two snapshots (HEAD not counted)."""
        keys = {k for k in a.keys() | b.keys() if not k.startswith(":")}
        return sorted(k for k in keys if a.get(k) != b.get(k) and k in a and k in b) + sorted(
            k for k in keys if (k in a) != (k in b)
        )


def git_state(snap: dict[str, str], watch: TreeWatch) -> str:
    """Short commit, plus "+ uncommitted changes" if the tree differs (the report aside)."""
    head = snap.get(":HEAD", "unknown")
    if head == "unknown":
        return "unknown (git rev-parse failed)"
    state = f"`{head}`"
    if watch.failed:
        return f"{state} (git status failed)"
    dirty = [p for p in snap.get(":dirty", "").split("\n") if p]
    if dirty:
        shown = ", ".join(f"`{p}`" for p in dirty[:MAX_PATHS])
        more = f" and {len(dirty) - MAX_PATHS} more" if len(dirty) > MAX_PATHS else ""
        state += f" + uncommitted changes ({len(dirty)} paths: {shown}{more})"
    return state


def venv_versions() -> dict[str, str]:
    """Python and package versions as the benchmarks' own interpreter sees them."""
    code = (
        "import importlib.metadata as m, json, platform\n"
        f"names = {list(PACKAGES)!r}\n"
        "def v(n):\n"
        "    try:\n"
        "        return m.version(n)\n"
        "    except m.PackageNotFoundError:\n"
        "        return 'not installed'\n"
        "print(json.dumps({'python': platform.python_version(), **{n: v(n) for n in names}}))\n"
    )
    try:
        r = subprocess.run(
            [str(PYTHON), "-c", code], capture_output=True, text=True, timeout=120, check=True
        )
        return json.loads(r.stdout.strip().splitlines()[-1])
    except (OSError, subprocess.SubprocessError, ValueError, IndexError):
        return {"python": "unknown", **dict.fromkeys(PACKAGES, "unknown")}


@dataclass(frozen=True)
class Machine:
    cpu: str
    cores: int
    usable: int
    memory: str
    os: str
    vm: bool


def machine() -> Machine:
    cpuinfo = _read("/proc/cpuinfo")
    m = re.search(r"^model name\s*:\s*(.+)$", cpuinfo, re.MULTILINE)
    flags = re.search(r"^flags\s*:\s*(.+)$", cpuinfo, re.MULTILINE)
    vm = bool(flags and "hypervisor" in flags.group(1).split())
    mem = re.search(r"^MemTotal:\s*(\d+)\s*kB", _read("/proc/meminfo"), re.MULTILINE)
    memory = f"{int(mem.group(1)) / 2**20:.1f} GiB" if mem else "unknown"
    pretty = re.search(r'^PRETTY_NAME="?([^"\n]*)"?$', _read("/etc/os-release"), re.MULTILINE)
    osname = f"{pretty.group(1) if pretty else platform.system()}, kernel {platform.release()}"
    try:
        usable = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        usable = os.cpu_count() or 0
    return Machine(
        cpu=m.group(1).strip() if m else platform.processor() or "unknown",
        cores=os.cpu_count() or 0,
        usable=usable,
        memory=memory,
        os=osname,
        vm=vm,
    )


# -- headline figures -------------------------------------------------------------------


@dataclass(frozen=True)
class Goal:
    op: str  # ">=" or "<="
    value: float
    on: str  # which column the goal applies to: "ratio" or "measured"

    @classmethod
    def parse(cls, g: Any) -> Goal | None:
        """A goal as the scripts emit it (see the module docstring), or None if it is not."""
        if not isinstance(g, dict):
            return None
        op, value, on = g.get("op"), g.get("value"), g.get("on")
        if op in (">=", "<=") and on in ("ratio", "measured") and type(value) in (int, float):
            return cls(op, value, on)
        return None

    def met(self, v: float | None) -> bool | None:
        if v is None or not isinstance(v, int | float) or math.isnan(v):
            return None
        return v >= self.value if self.op == ">=" else v <= self.value


@dataclass
class Row:
    """One headline figure: measured, its same-run baseline, their ratio, and a goal."""

    figure: str
    measured: float | None
    baseline: float | None = None
    ratio: float | None = None
    goal: Goal | None = None
    unit: str = ""
    baseline_label: str = ""  # where the baseline is not a number of the same unit
    measured_text: str | None = None  # a preformatted measured value (e.g. a percentage)

    def met(self) -> bool | None:
        """Whether the goal is met on the column it names; None without a goal."""
        if self.goal is None:
            return None
        return self.goal.met(self.ratio if self.goal.on == "ratio" else self.measured)


def num(v: float | None) -> str:
    """A figure at a sensible precision."""
    if v is None:
        return "n/a"
    if isinstance(v, bool) or not isinstance(v, int | float):
        return str(v)
    if isinstance(v, int):
        return f"{v:,}"
    a = abs(v)
    if a == 0:
        return "0"
    if a < 0.01:
        return f"{v:.2g}"
    if a >= 1000:
        return f"{v:,.0f}"
    if a >= 100:
        return f"{v:.1f}"
    return f"{v:.3g}"


def times(v: float | None) -> str:
    if v is None:
        return "n/a"
    return f"{v:.0f}x" if abs(v) >= 100 else f"{v:.3g}x"


def with_unit(v: float | None, unit: str) -> str:
    text = num(v)
    return f"{text} {unit}" if unit and v is not None else text


def goal_text(g: Goal | None, unit: str) -> str:
    if g is None:
        return NONE
    if g.on == "ratio":
        return f"{g.op} {num(g.value)}x"
    return f"{g.op} {with_unit(g.value, unit)}"


def met_text(m: bool | None, row: Row) -> str:
    if row.goal is None:
        return NONE
    return {True: "yes", False: "**NO**", None: "not measured"}[m]


class Figures:
    """Reads a script's JSON, noting the keys it lacks rather than failing on them."""

    def __init__(self, data: dict[str, Any]) -> None:
        self.data = data
        self.missing: list[str] = []
        self.goals_asked: list[str] = []  # every goal a row asked for
        self.missing_goals: list[str] = []  # those of them absent from the JSON, or malformed

    def get(self, *keys: str) -> Any:
        d: Any = self.data
        for k in keys:
            if not isinstance(d, dict) or k not in d:
                self.missing.append(".".join(keys))
                return None
            d = d[k]
        return d

    def goals(self) -> dict[str, Any]:
        goals = self.data.get("goals")
        return goals if isinstance(goals, dict) else {}

    def goal(self, key: str) -> Goal | None:
        """The script's goal ``key``; None, noted as missing, if absent or malformed."""
        self.goals_asked.append(key)
        if (g := Goal.parse(self.goals().get(key))) is None:
            self.missing.append(f"goals.{key}")
            self.missing_goals.append(key)
        return g


def div(a: float | None, b: float | None) -> float | None:
    return a / b if a is not None and b else None


def env_speed(f: Figures) -> list[Row]:
    one, two = f.get("steps_per_s_1"), f.get("steps_per_s_2")
    ratio = f.get("ratio_2_vs_1")
    return [
        Row(
            "env steps/s, 2 workers vs 1",
            two,
            one,
            ratio if ratio is not None else div(two, one),
            unit="steps/s",
        )
    ]


def record_speed(f: Figures) -> list[Row]:
    bare, r1, r2 = (
        f.get("bare_steps_per_s"),
        f.get("recorded_steps_per_s_1"),
        f.get("recorded_steps_per_s_2"),
    )
    return [
        Row(
            "recorded vs bare stepping, same policy (wall time)",
            r1,
            bare,
            f.get("ratio_recorded_vs_bare"),
            f.goal("ratio_recorded_vs_bare"),
            unit="steps/s",
        ),
        Row(
            "recorded vs bare stepping (CPU time of the process; steal does not touch it)",
            None,
            baseline_label="bare stepping, CPU time",
            ratio=f.get("ratio_recorded_vs_bare_cpu"),
            measured_text="recorded, CPU time",
        ),
        Row(
            "recording, 2 workers vs 1",
            r2,
            r1,
            f.get("ratio_2_workers_vs_1"),
            f.goal("ratio_2_workers_vs_1"),
            unit="steps/s",
        ),
    ]


def shap_speed(f: Figures) -> list[Row]:
    ours, one = f.get("ours_us_per_state"), f.get("ours_1_thread_us_per_state")
    multi_n, multi = f.data.get("threads"), ours  # older scripts: ours ran on `threads`
    for key, value in f.data.items():  # newer: ours_<n>_threads_us_per_state, and ours the best
        m = re.fullmatch(r"ours_(\d+)_threads_us_per_state", key)
        if m and int(m.group(1)) > 1:
            multi_n, multi = int(m.group(1)), value
    kern, exact = f.get("kernel_us_per_state"), f.get("exact_us_per_state")
    rec = f.get("recorded_us_per_state")
    states, bg, threads = f.get("states"), f.get("background"), f.get("threads")
    saved = f.get("recorded_evaluations_saved")
    ingest, ingest1 = f.get("ingest_steps_per_s"), f.get("ingest_steps_per_s_1_thread")
    truth = "float64 enumeration (same run)"
    setup = f"{num(states)} states, background {num(bg)}, ours on {num(threads)} threads"
    return (
        [
            Row(
                f"ours vs shap.KernelExplainer, all features varying ({setup}; "
                "ratio = their time / ours)",
                ours,
                kern,
                f.get("ratio_vs_kernel"),
                f.goal("ratio_vs_kernel"),
                unit="µs/state",
            ),
            Row(
                "ours vs shap.explainers.Exact (ratio = their time / ours)",
                ours,
                exact,
                f.get("ratio_vs_exact"),
                f.goal("ratio_vs_exact"),
                unit="µs/state",
            ),
            Row(
                f"ours, {num(multi_n)} threads vs 1 thread "
                f"(ratio = 1-thread time / {num(multi_n)}-thread time)",
                multi,
                one,
                div(one, multi),
                unit="µs/state",
            ),
            Row(
                "max abs error, ours",
                f.get("max_err_ours"),
                baseline_label=truth,
                goal=f.goal("max_err"),
            ),
            Row(
                "max abs error, shap.KernelExplainer", f.get("max_err_kernel"), baseline_label=truth
            ),
            Row(
                "max abs error, shap.explainers.Exact", f.get("max_err_exact"), baseline_label=truth
            ),
            Row(
                "ours on recorded states (dummy features) vs all varying (ratio = speed-up)",
                rec,
                ours,
                f.get("recorded_dummy_speedup"),
                unit="µs/state",
            ),
            Row(
                "network evaluations saved on recorded states",
                saved,
                baseline_label="every coalition evaluated",
                measured_text=None if saved is None else f"{saved:.1%}",
            ),
            Row(
                f"MCAP ingest of {num(f.get('ingest_steps'))} steps, parallel vs 1 thread",
                ingest,
                ingest1,
                div(ingest, ingest1),
                f.goal("ingest_steps_per_s"),
                unit="steps/s",
            ),
        ]
        + (
            [
                Row(
                    "MCAP ingest with the scene (ratio = vs without it)",
                    scene,
                    ingest,
                    div(scene, ingest),
                    unit="steps/s",
                )
            ]
            if (scene := f.data.get("ingest_with_scene_steps_per_s")) is not None
            else []
        )
        + [
            Row(
                "25 features (quickstart network): ours vs shap.PermutationExplainer to the same "
                f"largest error ({num(f.get('target_max_err'))}; ratio = their time / ours)",
                f.get("sampled_ms_per_state"),
                f.get("permutation_ms_per_state"),
                f.get("sampled_ratio_vs_permutation"),
                f.goal("sampled_ratio_vs_permutation"),
                unit="ms/state",
            ),
            Row(
                "25 features: exact values of the 5 Kinematics rows as groups",
                f.get("groups_ms_per_state"),
                baseline_label="2^5 coalitions x background",
                goal=f.goal("groups_ms_per_state"),
                unit="ms/state",
            ),
        ]
    )


def explain_latency(f: Figures) -> list[Row]:
    return [
        Row(
            "/explain p99 at 1 connection, 25-feature quickstart network vs the paper's "
            "exact 5-feature network (ratio = theirs / paper's)",
            f.get("quickstart_p99_ms"),
            f.get("paper_p99_ms"),
            f.get("quickstart_vs_paper_p99"),
            f.goal("quickstart_p99_ms"),
            unit="ms",
        ),
        Row(
            "/explain p50 at 1 connection, quickstart vs paper",
            f.get("quickstart_p50_ms"),
            f.get("paper_p50_ms"),
            div(f.get("quickstart_p50_ms"), f.get("paper_p50_ms")),
            unit="ms",
        ),
    ]


def service_load(f: Figures) -> list[Row]:
    svc, naive, echo = f.get("service_req_per_s"), f.get("naive_req_per_s"), f.get("echo_req_per_s")
    p50, p99 = f.get("service_p50_ms"), f.get("service_p99_ms")
    e50, e99 = f.get("echo_p50_ms"), f.get("echo_p99_ms")
    conns = f.get("connections")
    batch = f.get("apps", "service", "batch") or {}
    return [
        Row(
            f"POST /explain throughput at {num(conns)} connections vs naive "
            "(shap.KernelExplainer per request)",
            svc,
            naive,
            f.get("ratio_vs_naive"),
            f.goal("ratio_vs_naive"),
            unit="req/s",
        ),
        Row(
            f"POST /explain throughput at {num(conns)} connections vs echo "
            "(FastAPI parse and return)",
            svc,
            echo,
            f.get("ratio_vs_echo"),
            f.goal("ratio_vs_echo"),
            unit="req/s",
        ),
        Row(
            "p50 latency at 1 connection (baseline: echo; ratio = ours / echo)",
            p50,
            e50,
            div(p50, e50),
            f.goal("p50_ms"),
            unit="ms",
        ),
        Row(
            "p99 latency at 1 connection (baseline: echo; ratio = ours / echo)",
            p99,
            e99,
            div(p99, e99),
            f.goal("p99_ms"),
            unit="ms",
        ),
        Row(
            f"POST /explain/batch of {num(batch.get('states'))} states, best of "
            f"{num(len(batch.get('all_s') or []))}",
            f.get("service_batch_1000_s"),
            goal=f.goal("batch_1000_s"),
            unit="s",
        ),
    ]


def timeline_speed(f: Figures) -> list[Row]:
    return [
        Row(
            f"Rerun timeline of {num(f.get('steps'))} steps with send_columns vs per-step "
            "rec.log (scaled; ratio = speed-up)",
            f.get("seconds"),
            f.get("per_step_seconds_scaled"),
            f.get("ratio_vs_per_step"),
            f.goal("seconds"),
            unit="s",
        )
    ]


def scale(f: Figures) -> list[Row]:
    local_10k = f.get("runs", "local_10000") or {}
    local_100k = f.get("runs", "local_100000") or {}
    ray_100k = f.get("runs", "ray_100000") or {}
    return [
        Row(
            "analyze 1M recorded steps (replicated drives), local executor, 2 cores; "
            "baseline: 10k steps",
            f.get("analyze_1m_s"),
            local_10k.get("seconds"),
            goal=f.goal("analyze_1m_s"),
            unit="s",
        ),
        Row(
            "seconds a step at 1M vs at 10k",
            f.get("per_step_1m_vs_10k"),
            goal=f.goal("per_step_1m_vs_10k"),
            baseline_label="10k steps, same run",
        ),
        Row(
            "peak RSS of analyze and its children, largest of the local runs",
            f.get("peak_rss_gb"),
            goal=f.goal("peak_rss_gb"),
            unit="GB",
        ),
        Row(
            "Ray executor on this one node vs the local executor, 100k steps "
            "(ratio = local s / Ray s: throughput)",
            ray_100k.get("seconds"),
            local_100k.get("seconds"),
            f.get("ray_vs_local"),
            f.goal("ray_vs_local"),
            unit="s",
        ),
    ]


HEADLINES: dict[str, Callable[[Figures], list[Row]]] = {
    "scale": scale,
    "env_speed": env_speed,
    "record_speed": record_speed,
    "shap_speed": shap_speed,
    "service_load": service_load,
    "timeline_speed": timeline_speed,
    "explain_latency": explain_latency,
}


def notes(name: str, d: dict[str, Any]) -> list[str]:
    """Context lines under a script's table, from its JSON."""
    out: list[str] = []
    if name == "service_load":
        out.append(f"Load generator: {d.get('load_generator', 'n/a')}.")
        out.append(f"Errors counted by the benchmark (non-2xx, socket): {d.get('errors_total')}.")
        for app, r in (d.get("apps") or {}).items():
            if isinstance(r, dict) and r.get("error"):
                out.append(f"App `{app}` failed: {str(r['error']).splitlines()[0]}")
    if name == "record_speed":
        out.append(
            f"Best of {num(d.get('rounds'))} alternating rounds of {num(d.get('steps'))} steps; "
            f"pool start-up {num(d.get('pool_startup_s'))} s (not timed); "
            f"{num(d.get('bytes_per_step'))} bytes/step on disk."
        )
    if name == "timeline_speed" and "bytes" in d:
        out.append(f"File size: {d['bytes'] / 1e6:.1f} MB.")
    if name == "shap_speed" and "file_mb" in d:
        out.append(f"Ingested file: {d['file_mb']} MB.")
    if name == "scale":
        out.append(f"Inputs: {d.get('inputs')}.")
        proj = d.get("projection") or {}
        if proj:
            by = ", ".join(f"{k} nodes {v} s" for k, v in proj["seconds_by_nodes"].items())
            out.append(f"{proj['label'].capitalize()}, for {num(proj['steps'])} steps: {by}.")
    return out


def flatten(d: dict[str, Any], prefix: str = "") -> Iterator[tuple[str, Any]]:
    for k, v in d.items():
        if isinstance(v, dict) and v:
            yield from flatten(v, f"{prefix}{k}.")
        else:
            yield f"{prefix}{k}", v


# -- Markdown ---------------------------------------------------------------------------


def cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(" --- " for _ in header) + "|"]
    lines += ["| " + " | ".join(cell(c) for c in r) + " |" for r in rows]
    return lines


def row_cells(r: Row) -> list[str]:
    measured = r.measured_text or with_unit(r.measured, r.unit)
    baseline = r.baseline_label or (NONE if r.baseline is None else with_unit(r.baseline, r.unit))
    ratio = times(r.ratio) if r.ratio is not None else NONE
    return [r.figure, measured, baseline, ratio, goal_text(r.goal, r.unit), met_text(r.met(), r)]


def summary_measured(r: Row) -> str:
    """What the goal is compared with, and where it is a ratio, what it is a ratio of."""
    if (r.goal is not None and r.goal.on == "measured") or r.ratio is None:
        text = r.measured_text or with_unit(r.measured, r.unit)
        if r.ratio is not None:
            text += f" (ratio {times(r.ratio)} vs {with_unit(r.baseline, r.unit)})"
        return text
    if r.measured is not None and r.baseline is not None:
        return f"{times(r.ratio)} ({num(r.measured)} vs {with_unit(r.baseline, r.unit)})"
    return times(r.ratio)


def details(summary: str, body: str, lang: str = "") -> list[str]:
    fence = "```"
    while fence in body:
        fence += "`"
    return [
        "<details>",
        f"<summary>{summary}</summary>",
        "",
        f"{fence}{lang}",
        body.rstrip("\n"),
        fence,
        "",
        "</details>",
    ]


def tail(text: str, n: int = TAIL_LINES) -> str:
    return "\n".join(text.rstrip("\n").splitlines()[-n:])


@dataclass
class Section:
    lines: list[str]
    summary: list[list[str]]  # rows of the summary table
    missing_goals: list[str] = field(default_factory=list)  # goals a row asked the JSON for


def section(res: RunResult) -> Section:
    name = res.name
    cmd = " ".join(res.command)
    lines = [f"## `{name}.py`", ""]
    doc = script_summary(name)
    if doc:
        lines += [doc, ""]
    again = f"{PYTHON_REL} bench/report.py --only {name}"
    lines += [
        f"Reproduce: `{cmd}` (from the repository root), or `{again}` for this section alone.",
        "",
    ]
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
    lines += [context + ".", ""]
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
    summary: list[list[str]] = []
    missing_goals: list[str] = []
    if res.failure:
        lines += [f"**FAILED: {res.failure}.**", ""]
        summary.append([f"`{name}`", "(the run)", f"FAILED: {res.failure}", NONE, "**NO**"])
        output = res.stdout + ("\n--- stderr ---\n" + res.stderr if res.stderr.strip() else "")
        lines += details(f"Last {TAIL_LINES} lines of its output", tail(output), "text")
        lines.append("")
    if res.data is not None:
        if name in HEADLINES:
            f = Figures(res.data)
            rows = HEADLINES[name](f)
            header = ["figure", "measured", "baseline in the same run", "ratio", "goal", "met?"]
            lines += table(header, [row_cells(r) for r in rows])
            lines.append("")
            if f.missing:
                keys = ", ".join(f"`{k}`" for k in sorted(set(f.missing)))
                lines += [f"Keys missing from its JSON: {keys}.", ""]
            if unshown := sorted(set(f.goals()) - set(f.goals_asked)):  # no row for them here
                keys = ", ".join(f"`goals.{k}`" for k in unshown)
                lines += [f"Goals in its JSON that no row of this table shows: {keys}.", ""]
            missing_goals = f.missing_goals
            for note in notes(name, res.data):
                lines += [note, ""]
            for r in rows:
                goal = goal_text(r.goal, r.unit)
                summary.append(
                    [f"`{name}`", r.figure, summary_measured(r), goal, met_text(r.met(), r)]
                )
        else:
            pairs = [
                (k, json.dumps(v) if isinstance(v, list | dict) else str(v))
                for k, v in flatten(res.data)
            ]
            lines += table(["key", "value"], [[f"`{k}`", v] for k, v in pairs])
            lines.append("")
            summary.append(
                [f"`{name}`", "(no headline figures known)", "see its table", NONE, NONE]
            )
        lines += details("Full JSON", json.dumps(res.data, indent=2), "json")
        lines.append("")
    return Section(lines, summary, [f"`{name}` `{k}`" for k in missing_goals])


def script_summary(name: str) -> str:
    """The first paragraph of the script's module docstring, on one line."""
    import ast

    try:
        doc = ast.get_docstring(ast.parse((BENCH / f"{name}.py").read_text()))
    except (OSError, SyntaxError, ValueError):
        return ""
    return " ".join((doc or "").split("\n\n")[0].split())


def render(
    results: Sequence[RunResult],
    started: dt.datetime,
    seconds: float,
    host: Machine,
    versions: dict[str, str],
    commit: str,
    during: str,
    subset: bool,
    load: tuple[float | None, float | None],
) -> str:
    kind = "VM" if host.vm else "machine"
    cores = f"{host.cores}" + (f" ({host.usable} usable)" if host.usable != host.cores else "")
    pkgs = ", ".join(f"{p} {versions.get(p, 'unknown')}" for p in PACKAGES)
    scripts = ", ".join(f"`{r.name}`" for r in results)
    lines = [
        "# Benchmarks",
        "",
        f"Written by `bench/report.py` (`make bench`) in {seconds / 60:.1f} min. "
        "Do not edit by hand: re-run it.",
        "",
        f"- **Date**: {started.isoformat(timespec='seconds')}",
        f"- **Machine**: {host.cpu}, {cores} cores, {host.memory} memory"
        + (" (a virtual machine: the CPU flags show a hypervisor)" if host.vm else ""),
        f"- **OS**: {host.os}",
        f"- **Python**: {versions.get('python', 'unknown')} (`{PYTHON_REL}`)",
        f"- **Packages**: {pkgs}",
        f"- **Commit**: {commit}",
        *([f"- **Changed during the run**: {during}"] if during else []),
        f"- **Load**: 1-minute load average {num(load[0])} at the start, {num(load[1])} at the end",
        f"- **Scripts**: {scripts}" + (" (a subset, chosen with `--only`)" if subset else ""),
        "",
        f"> This is a noisy {host.cores}-core {kind}: other guests of its host and other work "
        "on it (see each run's CPU steal and load average) make absolute figures move from run "
        "to run. Every figure is therefore given as a ratio against a baseline measured in the "
        "same run, and the goals are on those ratios where they can be.",
        "",
    ]
    summary: list[list[str]] = []
    missing_goals: list[str] = []
    for res in results:
        s = section(res)
        lines += s.lines
        summary += s.summary
        missing_goals += s.missing_goals
    lines += ["## Summary", ""]
    lines += table(["script", "figure", "measured", "goal", "met"], summary)
    failed = [r.name for r in results if r.failure]
    met = [row[4] for row in summary if row[3] != NONE]  # the rows with a goal
    lines += [
        "",
        f"Goals met: {met.count('yes')}, not met: {met.count('**NO**')}"
        + (f"; missing from the scripts' JSON: {', '.join(missing_goals)}" if missing_goals else "")
        + (f"; failed scripts: {', '.join(failed)}" if failed else "; every script ran")
        + ".",
        "",
    ]
    contended = [r.name for r in results if r.contended()]
    if contended:
        lines += [
            f"Other work was running around {', '.join(f'`{n}`' for n in contended)} "
            f"(at least {BUSY_WARNING:g} cores busy just before or after): their figures are "
            "likely depressed; re-run them on a quiet machine.",
            "",
        ]
    return "\n".join(lines)


# -- main -------------------------------------------------------------------------------


def _raise_interrupted(signum: int, _frame: object) -> None:
    raise Interrupted(signal.Signals(signum).name)


def parse_args(argv: Sequence[str] | None, available: Sequence[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter
    )
    ap.add_argument(
        "--only",
        action="append",
        metavar="NAME",
        help=f"run only this script (repeatable); one of: {', '.join(available)}",
    )
    ap.add_argument(
        "--timeout",
        type=float,
        default=DEFAULT_TIMEOUT,
        help=f"seconds per script (default {DEFAULT_TIMEOUT:g})",
    )
    ap.add_argument(
        "--out", type=Path, default=ROOT / "BENCHMARKS.md", help="report (default BENCHMARKS.md)"
    )
    args = ap.parse_args(argv)
    if args.timeout <= 0:
        ap.error("--timeout must be positive")
    if args.only:
        args.only = [n.removeprefix("bench/").removesuffix(".py") for n in args.only]
        unknown = sorted(set(args.only) - set(available))
        if unknown:
            ap.error(f"unknown script(s) {', '.join(unknown)}; choose from {', '.join(available)}")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    available = discover()
    args = parse_args(argv, available)
    names = [n for n in available if not args.only or n in args.only]
    out = args.out if args.out.is_absolute() else Path.cwd() / args.out
    if not PYTHON.exists():
        print(f"report: {PYTHON} is missing; run `make install` first", file=sys.stderr)
        return 2
    started = dt.datetime.now().astimezone()
    t0 = time.perf_counter()
    load0 = _load1()
    watch = TreeWatch(out)
    snap = watch.snapshot()
    commit = git_state(snap, watch)  # before the run, so that it describes what was measured
    first = snap
    host, versions = machine(), venv_versions()
    print(f"report: running {', '.join(names)} (timeout {args.timeout:g} s each) -> {out}")
    old = {s: signal.signal(s, _raise_interrupted) for s in (signal.SIGTERM, signal.SIGHUP)}
    results: list[RunResult] = []
    try:
        for name in names:
            res = run_script(name, args.timeout)
            after = watch.snapshot()
            res.tree_changed = TreeWatch.changed(snap, after)
            if res.tree_changed:
                print(f"report: changed while {name} ran: {', '.join(res.tree_changed)}")
            results.append(res)
            snap = after
    except (KeyboardInterrupt, Interrupted) as e:
        print(f"\nreport: interrupted ({e or 'SIGINT'}); no report written", file=sys.stderr)
        return 130
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    during = []
    if snap.get(":HEAD") != first.get(":HEAD"):
        during.append(f"HEAD moved to `{snap.get(':HEAD')}`")
    if changed := TreeWatch.changed(first, snap):
        files = "file" if len(changed) == 1 else "files"
        during.append(f"{len(changed)} {files} edited ({', '.join(f'`{p}`' for p in changed)})")
    text = render(
        results,
        started,
        time.perf_counter() - t0,
        host,
        versions,
        commit,
        "; ".join(during),
        bool(args.only),
        (load0, _load1()),
    )
    write_text(out, text)
    failed = [r for r in results if r.failure]
    print(f"\nreport: wrote {out}")
    for r in results:
        print(f"  {r.name:16} {'FAILED: ' + r.failure if r.failure else 'ok'} ({r.seconds:.0f} s)")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
