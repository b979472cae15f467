"""Run every benchmark under ``bench/`` and write their figures to ``BENCHMARKS.md``.

``make bench`` runs this file. It discovers the benchmark scripts (:func:`discover`), runs
each as ``.venv/bin/python bench/<name>.py`` from the repository root with a per-script
timeout, streams its output to the terminal while capturing it, and parses the last JSON
object line of its stdout (every benchmark script ends with one).

The report has a header (date, machine, package versions, git commit), one section per
script (the command that reproduces it, a table of its headline figures, each against
the baseline measured in the same run, with its goal, and the full JSON in a collapsed
block) and a final summary table. Every figure in it comes from this run's JSON, and so
does every goal. Each script owns its rows: its ``rows(figures)`` (and ``notes(data)``)
turn its JSON into its table, beside the ``GOALS`` it emits (the shapes are in
``bench/common/figures.py``, and ``tests/test_bench_report.py`` reads ``GOALS`` too), so
that this file knows no script's keys and keeps no goal values of its own: a goal cannot
differ between a script and its report. A row whose goal is missing from the JSON (or
not of that shape) shows "—" for it and is listed as missing, in its section and the
summary. A script without ``rows`` gets a table of every key of its JSON.

A script that fails, times out or prints no JSON is recorded as failed with the reason;
the report is still written, and this script then exits with status 1. Ctrl-C (or
SIGTERM) stops the running script and exits with status 130 without writing a report.

    .venv/bin/python bench/report.py                      # all, into BENCHMARKS.md
    .venv/bin/python bench/report.py --only env_speed --out /tmp/b.md --timeout 300
"""

from __future__ import annotations

import argparse
import ast
import datetime as dt
import importlib.util
import json
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any

from common import BENCH, ROOT
from common.figures import Figures, Row, num
from common.host import PACKAGES, Machine, load1, machine, venv_versions
from common.markdown import (
    NONE,
    TAIL_LINES,
    details,
    goal_text,
    met_text,
    row_cells,
    summary_measured,
    table,
    tail,
)
from common.procs import Interrupted, signals_unwind
from common.runs import BUSY_WARNING, PYTHON, PYTHON_REL, RunResult, circumstances, run_script
from common.worktree import TreeWatch

from infra.files import write_text

SELF = Path(__file__).resolve().stem
DEFAULT_TIMEOUT = 900.0


# -- the scripts ------------------------------------------------------------------------

NOT_BENCHES = frozenset({"quickstart_model"})
"""Scripts in bench/ that make inputs for the benches rather than measure anything."""


def discover(bench: Path = BENCH) -> list[str]:
    """Every script directly in ``bench/`` (``*.py``) but this file and :data:`NOT_BENCHES`,
    by name, sorted. Helper modules are never scripts: they live in the package
    ``bench/common/``, and a folder is neither matched nor entered here."""
    return sorted(
        p.stem
        for p in bench.glob("*.py")
        if p.is_file() and p.stem != SELF and p.stem not in NOT_BENCHES
    )


# -- each script's rows, from its own module --------------------------------------------


def bench_module(name: str) -> ModuleType:
    """``bench/<name>.py`` as a module, for its ``rows`` and ``notes``. It is loaded by path
    under a name of its own (bench/ is a folder of scripts, not a package), and only to
    render, after every script has run, so that its imports cost no run anything."""
    key = f"_bench_{name}"
    if key in sys.modules:
        return sys.modules[key]
    spec = importlib.util.spec_from_file_location(key, BENCH / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[key] = module  # dataclasses look their module up while it loads
    try:
        spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[key]
        raise
    return module


@dataclass
class Headline:
    """A script's rows and the notes under them, made by its own module from its JSON."""

    figures: Figures
    rows: list[Row]
    notes: list[str]


def headline(name: str, data: dict[str, Any]) -> Headline | None:
    """None for a script without ``rows``."""
    module = bench_module(name)
    if not hasattr(module, "rows"):
        return None
    f = Figures(data)
    rows = module.rows(f)
    notes = module.notes(data) if hasattr(module, "notes") else []
    return Headline(f, rows, notes)


def flatten(d: dict[str, Any], prefix: str = "") -> Iterator[tuple[str, Any]]:
    for k, v in d.items():
        if isinstance(v, dict) and v:
            yield from flatten(v, f"{prefix}{k}.")
        else:
            yield f"{prefix}{k}", v


# -- Markdown ---------------------------------------------------------------------------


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
    lines += circumstances(res)
    summary: list[list[str]] = []
    missing_goals: list[str] = []
    if res.failure:
        lines += [f"**FAILED: {res.failure}.**", ""]
        summary.append([f"`{name}`", "(the run)", f"FAILED: {res.failure}", NONE, "**NO**"])
        output = res.stdout + ("\n--- stderr ---\n" + res.stderr if res.stderr.strip() else "")
        lines += details(f"Last {TAIL_LINES} lines of its output", tail(output), "text")
        lines.append("")
    if res.data is not None:
        try:
            head = headline(name, res.data)
        except Exception as e:  # a broken script must not cost the report of all the others
            head = None
            lines += [f"**Its rows could not be made**: {type(e).__name__}: {e}.", ""]
        if head is not None:
            f = head.figures
            header = ["figure", "measured", "baseline in the same run", "ratio", "goal", "met?"]
            lines += table(header, [row_cells(r) for r in head.rows])
            lines.append("")
            if f.missing:
                keys = ", ".join(f"`{k}`" for k in sorted(set(f.missing)))
                lines += [f"Keys missing from its JSON: {keys}.", ""]
            if unshown := sorted(set(f.goals()) - set(f.goals_asked)):  # no row for them here
                keys = ", ".join(f"`goals.{k}`" for k in unshown)
                lines += [f"Goals in its JSON that no row of this table shows: {keys}.", ""]
            missing_goals = f.missing_goals
            for note in head.notes:
                lines += [note, ""]
            for r in head.rows:
                goal = goal_text(r.goal, r.unit)
                summary.append([f"`{name}`", r.figure, summary_measured(r), goal, met_text(r)])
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
    # the markers let docs/benchmarks.md include this table (pymdownx.snippets' sections)
    lines += ["## Summary", "", "<!-- --8<-- [start:summary] -->"]
    lines += table(["script", "figure", "measured", "goal", "met"], summary)
    failed = [r.name for r in results if r.failure]
    met = [row[4] for row in summary if row[3] != NONE]  # the rows with a goal
    lines += [
        "",
        f"Goals met: {met.count('yes')}, not met: {met.count('**NO**')}"
        + (f"; missing from the scripts' JSON: {', '.join(missing_goals)}" if missing_goals else "")
        + (f"; failed scripts: {', '.join(failed)}" if failed else "; every script ran")
        + ".",
        "<!-- --8<-- [end:summary] -->",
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
    load0 = load1()
    watch = TreeWatch(ROOT, out)
    first = snap = watch.snapshot()
    commit = watch.state(snap)  # before the run, so that it describes what was measured
    host, versions = machine(), venv_versions(PYTHON)
    print(f"report: running {', '.join(names)} (timeout {args.timeout:g} s each) -> {out}")
    results: list[RunResult] = []
    try:
        with signals_unwind():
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
    text = render(
        results,
        started,
        time.perf_counter() - t0,
        host,
        versions,
        commit,
        TreeWatch.during(first, snap),
        bool(args.only),
        (load0, load1()),
    )
    write_text(out, text)
    failed = [r for r in results if r.failure]
    print(f"\nreport: wrote {out}")
    for r in results:
        print(f"  {r.name:16} {'FAILED: ' + r.failure if r.failure else 'ok'} ({r.seconds:.0f} s)")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
