"""The analyzer under faults: a SIGKILL, a full disk, an incomplete folder, a tiny input;
and the modes of what it writes follow the umask."""

from __future__ import annotations

import json
import os
import resource
import shutil
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from tests.conftest import DATA

SAMPLE = DATA / "drives" / "sample.mcap"
SHAPDRIVE = [sys.executable, "-m", "service.entry"]
QUICK = ["--episodes", "0", "--background", "20", "--timelines", "none"]


def _analyze(out: Path, *extra: str, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(
        [*SHAPDRIVE, "analyze", str(SAMPLE), "--out", str(out), *QUICK, *extra],
        capture_output=True,
        text=True,
        timeout=300,
        **kw,
    )


def _leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


@pytest.mark.slow  # analyses the 40-drive sample twice, in a subprocess
def test_sigkill_leaves_nothing_complete_and_the_rerun_works(tmp_path: Path) -> None:
    out = tmp_path / "analysis"
    proc = subprocess.Popen(
        [*SHAPDRIVE, "analyze", str(SAMPLE), "--out", str(out), *QUICK],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    # kill it once it is writing: its temporary folder holds the steps table
    deadline = time.monotonic() + 240
    while not list(tmp_path.glob(".analysis.*.tmp/steps.parquet")):
        assert proc.poll() is None, "the analysis ended before it could be killed"
        assert time.monotonic() < deadline, "the analysis never started writing"
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert not out.exists(), "a killed analysis left a folder under its --out name"
    (left,) = _leftovers(tmp_path)
    assert not (tmp_path / left / "manifest.json").exists()

    again = _analyze(out)
    assert again.returncode == 0, again.stderr
    assert _leftovers(tmp_path) == [], "the dead run's temporary folder was not swept"
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["steps"] == pq.read_metadata(out / "steps.parquet").num_rows


def _limit_file_size(limit: int):
    def pre() -> None:
        # a write past the limit fails with EFBIG (rather than killing us with SIGXFSZ)
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    return pre


@pytest.mark.slow  # analyses the 40-drive sample, in a subprocess
def test_full_disk_gives_a_clear_error_and_leaves_nothing(tmp_path: Path) -> None:
    out = tmp_path / "analysis"
    r = _analyze(out, preexec_fn=_limit_file_size(100_000))
    assert r.returncode == 2, r.stderr
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith("shapdrive analyze: error: the analysis could not be written to")
    assert "File too large" in last and "free some space" in last
    assert "Traceback" not in r.stderr
    assert not out.exists() and _leftovers(tmp_path) == []


@pytest.fixture
def broken(analysis_dir: Path, tmp_path: Path) -> Path:
    """A copy of a complete analysis; the tests take a file away."""
    copy = tmp_path / "broken"
    shutil.copytree(analysis_dir, copy, ignore=shutil.ignore_patterns("timelines"))
    return copy


@pytest.mark.parametrize(
    ("command", "missing"),
    [
        (["timeline", "{a}"], "steps.parquet"),
        (["timeline", "{a}"], "manifest.json"),
        (["compare", "{a}", "{b}", "--out", "{out}"], "surrogate_trees.npz"),
        (["compare", "{b}", "{a}", "--out", "{out}"], "manifest.json"),
    ],
)
def test_incomplete_folder_names_the_file_and_the_remake_command(
    broken: Path, analysis_dir: Path, tmp_path: Path, command: list[str], missing: str
) -> None:
    flags = " ".join(json.loads((broken / "manifest.json").read_text())["flags"])
    assert flags.startswith("--background 40 --episodes 2")  # as conftest made it
    (broken / missing).unlink()
    args = [c.format(a=broken, b=analysis_dir, out=tmp_path / "cmp") for c in command]
    r = subprocess.run([*SHAPDRIVE, *args], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    (line,) = r.stderr.strip().splitlines()
    assert f"{broken} is not a complete analysis: it lacks {missing}" in line
    if missing == "manifest.json":  # nothing left to say what it was made from
        assert f"`shapdrive analyze DRIVES --out {broken} --overwrite`" in line
    else:
        assert f"`shapdrive analyze {SAMPLE} --out {broken} {flags} --overwrite`" in line
    assert not (tmp_path / "cmp").exists()


@pytest.mark.slow  # analyses the 40-drive sample twice, in a subprocess
def test_the_remake_command_remakes_the_same_analysis(tmp_path: Path) -> None:
    """The command an incomplete folder's message gives, run as printed, makes the folder
    again with the same id and the same steps table."""
    import shlex

    out = tmp_path / "a"
    assert _analyze(out, "--seed", "3", "--trees", "20").returncode == 0
    steps = (out / "steps.parquet").read_bytes()
    aid = json.loads((out / "manifest.json").read_text())["analysis_id"]
    (out / "steps.parquet").unlink()
    r = subprocess.run([*SHAPDRIVE, "timeline", str(out)], capture_output=True, text=True)
    command = r.stderr.split("remake it with `")[1].split("`")[0]
    assert "--seed 3" in command and "--trees 20" in command and "--episodes 0" in command
    args = shlex.split(command)
    assert args[:2] == ["shapdrive", "analyze"]
    again = subprocess.run([*SHAPDRIVE, *args[1:]], capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr
    assert json.loads((out / "manifest.json").read_text())["analysis_id"] == aid
    assert (out / "steps.parquet").read_bytes() == steps


def _wrong_modes(folder: Path, umask: int) -> dict[str, str]:
    """Every path under ``folder`` (and itself) whose mode is not what ``open`` and
    ``mkdir`` give under ``umask``."""
    wrong = {}
    for p in [folder, *folder.rglob("*")]:
        want = (0o777 if p.is_dir() else 0o666) & ~umask
        if stat.S_IMODE(p.stat().st_mode) != want:
            wrong[str(p)] = oct(stat.S_IMODE(p.stat().st_mode))
    return wrong


@pytest.mark.parametrize("umask", [0o022, 0o027])
def test_modes_follow_the_umask(analysis_dir: Path, tmp_path: Path, umask: int) -> None:
    out, cmp = tmp_path / "analysis", tmp_path / "cmp"

    def pre() -> None:
        os.umask(umask)

    r = _analyze(out, "--timelines", "2", preexec_fn=pre)
    assert r.returncode == 0, r.stderr
    c = subprocess.run(
        [*SHAPDRIVE, "compare", str(out), str(analysis_dir), "--out", str(cmp)],
        capture_output=True,
        text=True,
        timeout=120,
        preexec_fn=pre,
    )
    assert c.returncode == 0, c.stderr
    assert len(list((out / "timelines").glob("*.rrd"))) == 2
    assert len(list(cmp.glob("*.png"))) == 3
    assert _wrong_modes(out, umask) == {} and _wrong_modes(cmp, umask) == {}


def test_tiny_input_names_the_real_baseline_and_warns(tmp_path: Path) -> None:
    """A baseline asked for 100 states of a 14-step input holds 14; one held-out drive
    gets a warning."""
    from analyzer.pipeline import AnalyzeConfig, analyze
    from recorder.record import RecordConfig, record

    record(
        RecordConfig(
            model=DATA / "models" / "dqn_paper.zip",
            out=tmp_path / "drives",
            drives=2,
            seed=0,
            env_config={"duration": 7},
        )
    )
    out = analyze(
        AnalyzeConfig(
            inputs=(tmp_path / "drives",),
            out=tmp_path / "analysis",
            background="100",
            closed_loop_episodes=0,
            timelines="none",
        )
    )
    m = json.loads((out / "manifest.json").read_text())
    n = m["steps"]
    assert n < 100
    assert m["baseline"]["rows"] == n == pq.read_metadata(out / "background.parquet").num_rows
    assert m["baseline"]["spec"] == f"sample:{n}" and m["baseline"]["requested"] == "sample:100"
    text = " ".join(m["warnings"])
    assert f"the baseline holds {n} states, not the sample:100 asked for" in text
    assert "the held-out accuracy rests on 1 drive(s)" in text
