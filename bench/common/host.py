"""The machine the benches run on: what it is, and how busy other work keeps it.

This is a noisy, shared VM: the report states its CPU, cores, memory, OS and package
versions, and samples the cores that other work keeps busy around each script (from
``/proc/stat``), so that a reader can tell a slow figure from a busy machine.
"""

from __future__ import annotations

import json
import os
import platform
import re
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

PACKAGES = ("torch", "numpy", "rerun-sdk", "shap", "fastapi", "uvicorn")
IDLE_SAMPLE = 2.0  # seconds over which other work on the machine is sampled, around a script


def cpu_times() -> tuple[int, int, int] | None:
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


def steal_between(a: tuple[int, int, int] | None, b: tuple[int, int, int] | None) -> float | None:
    """Share of CPU time stolen by the hypervisor between two :func:`cpu_times`."""
    if a is None or b is None or b[0] <= a[0]:
        return None
    return (b[1] - a[1]) / (b[0] - a[0])


def busy_cores(seconds: float = IDLE_SAMPLE) -> float | None:
    """How many cores were busy (not idle, not stolen) over the next ``seconds``."""
    a = cpu_times()
    time.sleep(seconds)
    b = cpu_times()
    if a is None or b is None or b[0] <= a[0]:
        return None
    return (b[2] - a[2]) / (b[0] - a[0]) * (os.cpu_count() or 1)


def load1() -> float | None:
    try:
        return round(os.getloadavg()[0], 2)
    except OSError:
        return None


def venv_versions(python: Path) -> dict[str, str]:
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
            [str(python), "-c", code], capture_output=True, text=True, timeout=120, check=True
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


def _read(path: str) -> str:
    try:
        return Path(path).read_text()
    except OSError:
        return ""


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
