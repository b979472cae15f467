"""bench/report.py renders the goals that the bench scripts emit, and no goals of its own.

The benches take about 40 minutes, so these tests do not run them: they take each
script's JSON as BENCHMARKS.md holds it (its collapsed "Full JSON" block), put in the
goals the script now emits (its module-level ``GOALS``), render it with report.py and
compare the goal and met columns with what BENCHMARKS.md shows. Then they take goals
away, or give them in a shape report.py does not read, and check that the report says
so instead of supplying a goal.
"""

from __future__ import annotations

import ast
import copy
import datetime as dt
import importlib.util
import json
import re
import sys
from functools import cache
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "bench"
PUBLISHED = ROOT / "BENCHMARKS.md"
NONE = "—"
HEADER = ("figure", "measured", "baseline in the same run", "ratio", "goal", "met?")


def load(name: str) -> ModuleType:
    """``bench/<name>.py`` as a module: bench/ is a folder of scripts, not a package."""
    key = f"_bench_{name}"
    if key in sys.modules:
        return sys.modules[key]
    spec = importlib.util.spec_from_file_location(key, BENCH / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[key] = module  # dataclasses look their module up while it loads
    spec.loader.exec_module(module)
    return module


if str(BENCH) not in sys.path:  # as for a script run from bench/: its helpers are `common`
    sys.path.append(str(BENCH))

from common.figures import Goal  # noqa: E402

report = load("report")
SCRIPTS = report.discover()


def goals_of(name: str) -> dict[str, Any]:
    return copy.deepcopy(load(name).GOALS)


def cells(line: str) -> list[str]:
    """The cells of a Markdown table row (report.py escapes "|" inside cells)."""
    return [c.strip() for c in re.split(r"(?<!\\)\|", line.strip())[1:-1]]


def headline_rows(lines: list[str]) -> list[list[str]]:
    """The cells of each row of a section's headline table (header and rule left out)."""
    start = lines.index("| " + " | ".join(HEADER) + " |")
    rows = []
    for line in lines[start + 2 :]:
        if not line.startswith("|"):
            break
        rows.append(cells(line))
    return rows


@cache
def published() -> dict[str, tuple[dict[str, Any], list[list[str]]]]:
    """Per script in BENCHMARKS.md: its full JSON and the rows of its headline table."""
    text = PUBLISHED.read_text()
    out = {}
    for name, body in re.findall(r"^## `(\w+)\.py`\n(.*?)(?=^## )", text, re.M | re.S):
        block = re.search(r"<summary>Full JSON</summary>\n\n```json\n(.*?)\n```", body, re.S)
        assert block, f"no Full JSON block for {name} in {PUBLISHED}"
        out[name] = (json.loads(block.group(1)), headline_rows(body.splitlines()))
    return out


def published_goals_line() -> str:
    return next(x for x in PUBLISHED.read_text().splitlines() if x.startswith("Goals met:"))


def result(name: str, data: dict[str, Any]) -> Any:
    """A successful run of ``name`` that printed ``data``."""
    return report.RunResult(
        name=name,
        command=[report.PYTHON_REL, f"bench/{name}.py"],
        returncode=0,
        seconds=1.0,
        stdout="",
        stderr="",
        data=data,
        failure=None,
        load_before=None,
        steal=None,
        busy_before=None,
        busy_after=None,
    )


def with_goals(name: str, goals: dict[str, Any] | None) -> dict[str, Any]:
    """The published JSON of ``name`` with ``goals`` in place of what it had (None: none)."""
    data = copy.deepcopy(published()[name][0])
    data.pop("goals", None)
    if goals is not None:
        data["goals"] = goals
    return data


def table_rows(section: Any) -> list[list[str]]:
    return headline_rows(section.lines)


def render(results: list[Any]) -> str:
    host = report.Machine("cpu", 2, 2, "1 GiB", "os", vm=True)
    return report.render(
        results, dt.datetime(2026, 1, 1), 60.0, host, {}, "`abc`", "", False, (None, None)
    )


def test_benchmarks_md_has_every_script() -> None:
    assert sorted(published()) == SCRIPTS


@pytest.mark.parametrize("name", SCRIPTS)
def test_goals_have_the_documented_shape(name: str) -> None:
    for key, g in goals_of(name).items():
        assert Goal.parse(g) is not None, (name, key, g)
        assert set(g) == {"op", "value", "on", "what"}, (name, key)
        assert isinstance(g["what"], str) and g["what"].strip(), (name, key)
        assert "\n" not in g["what"], (name, key)


@pytest.mark.parametrize("name", SCRIPTS)
def test_scripts_emit_their_goals_constant(name: str) -> None:
    """The JSON line's ``goals`` is ``GOALS`` itself, not a second copy of the values."""
    tree = ast.parse((BENCH / f"{name}.py").read_text())
    emits = [
        v
        for node in ast.walk(tree)
        if isinstance(node, ast.Dict)
        for k, v in zip(node.keys, node.values, strict=True)
        if isinstance(k, ast.Constant) and k.value == "goals"
    ]
    assert len(emits) == 1, name
    assert isinstance(emits[0], ast.Name) and emits[0].id == "GOALS", name


@pytest.mark.parametrize("name", SCRIPTS)
def test_goal_and_met_columns_match_benchmarks_md(name: str) -> None:
    section = report.section(result(name, with_goals(name, goals_of(name))))
    want = published()[name][1]
    got = table_rows(section)
    assert len(got) == len(want)
    assert [r[4:] for r in got] == [r[4:] for r in want]  # goal, met?
    assert [r[0] for r in got] == [r[0] for r in want]  # the same figures, in order
    assert not any(x.startswith("Keys missing") for x in section.lines)
    assert not any(x.startswith("Goals in its JSON") for x in section.lines)
    assert section.missing_goals == []


def test_summary_matches_benchmarks_md() -> None:
    text = render([result(n, with_goals(n, goals_of(n))) for n in SCRIPTS])
    line = next(x for x in text.splitlines() if x.startswith("Goals met:"))
    assert line == published_goals_line()
    goals = sum(len(goals_of(n)) for n in SCRIPTS)
    met, missed = map(int, re.findall(r"\d+", line)[:2])
    assert met + missed == goals  # every goal a script sets has its row

    def summary(markdown: str) -> list[list[str]]:
        part = markdown.split("## Summary")[1]
        return [cells(x) for x in part.splitlines() if x.startswith("| `")]

    # the summary table, row for row, as published (the misses included)
    assert summary(text) == summary(PUBLISHED.read_text())


@pytest.mark.parametrize("name", SCRIPTS)
def test_no_goals_in_the_json_gives_no_goals(name: str) -> None:
    """Without ``goals`` (a legacy ``goal_seconds`` aside), every goal and met cell is "—"."""
    section = report.section(result(name, with_goals(name, None)))
    rows = table_rows(section)
    assert all(r[4] == NONE and r[5] == NONE for r in rows), rows
    assert all(r[3] == NONE for r in section.summary)
    assert sorted(k.split("`")[3] for k in section.missing_goals) == sorted(goals_of(name))
    if goals_of(name):
        note = next(x for x in section.lines if x.startswith("Keys missing from its JSON:"))
        for key in goals_of(name):
            assert f"`goals.{key}`" in note


def test_one_missing_goal_is_shown_and_listed() -> None:
    goals = goals_of("shap_speed")
    del goals["max_err"]
    res = result("shap_speed", with_goals("shap_speed", goals))
    section = report.section(res)
    rows = {r[0]: r for r in table_rows(section)}
    assert rows["max abs error, ours"][4:] == [NONE, NONE]
    exact = "ours vs shap.explainers.Exact (ratio = their time / ours)"
    as_published = {r[0]: r for r in published()["shap_speed"][1]}[exact]
    assert rows[exact][4:] == as_published[4:]  # the other goals as published, met or not
    assert rows[exact][4] == ">= 5x"
    assert "Keys missing from its JSON: `goals.max_err`." in section.lines
    assert section.missing_goals == ["`shap_speed` `max_err`"]
    others = [result(n, with_goals(n, goals_of(n))) for n in SCRIPTS if n != "shap_speed"]
    line = next(x for x in render([*others, res]).splitlines() if x.startswith("Goals met:"))
    met, missed = map(int, re.findall(r"\d+", published_goals_line())[:2])
    assert line.startswith(f"Goals met: {met - 1}, not met: {missed}; ")
    assert "missing from the scripts' JSON: `shap_speed` `max_err`" in line


@pytest.mark.parametrize(
    "goal",
    [
        0.95,  # the old shapes: a bare number, or text
        ">= 0.95",
        {"op": ">=", "value": 0.95},  # no "on"
        {"op": "=>", "value": 0.95, "on": "ratio"},
        {"op": ">=", "value": "0.95", "on": "ratio"},
        {"op": ">=", "value": True, "on": "ratio"},
        {"op": ">=", "value": 0.95, "on": "baseline"},
    ],
)
def test_a_goal_of_another_shape_is_missing(goal: Any) -> None:
    goals = goals_of("record_speed")
    goals["ratio_recorded_vs_bare"] = goal
    section = report.section(result("record_speed", with_goals("record_speed", goals)))
    first, _, third = table_rows(section)
    assert first[4:] == [NONE, NONE]
    assert third[4:] == published()["record_speed"][1][2][4:]  # the other goal, untouched
    assert third[4] == ">= 1.7x"
    assert "Keys missing from its JSON: `goals.ratio_recorded_vs_bare`." in section.lines


def test_the_json_decides_op_value_and_column() -> None:
    """A changed goal in the JSON changes the report: nothing is pinned in report.py."""
    goals = goals_of("record_speed")
    goals["ratio_2_workers_vs_1"] = {"op": "<=", "value": 1.5, "on": "ratio", "what": "x"}
    goals["ratio_recorded_vs_bare"] = {"op": ">=", "value": 300, "on": "measured", "what": "x"}
    data = with_goals("record_speed", goals)
    rows = table_rows(report.section(result("record_speed", data)))
    recorded = float(rows[0][1].split()[0])  # steps/s, as measured in the published run
    two = float(rows[2][3].removesuffix("x"))  # the 2-workers ratio
    assert rows[0][4] == ">= 300 steps/s" and rows[0][5] == ("yes" if recorded >= 300 else "**NO**")
    assert rows[2][4] == "<= 1.5x" and rows[2][5] == ("yes" if two <= 1.5 else "**NO**")


def test_a_goal_without_a_row_is_named() -> None:
    goals = goals_of("env_speed")
    goals["ratio_3_vs_1"] = {"op": ">=", "value": 2.5, "on": "ratio", "what": "3 workers"}
    section = report.section(result("env_speed", with_goals("env_speed", goals)))
    assert "Goals in its JSON that no row of this table shows: `goals.ratio_3_vs_1`." in (
        section.lines
    )


FRONT_PAGE = {
    "exact SHAP vs `shap.KernelExplainer` / `shap.explainers.Exact`": [
        ("shap_speed", "ours vs shap.KernelExplainer"),
        ("shap_speed", "ours vs shap.explainers.Exact"),
    ],
    "`/explain` at 16 connections; p50 / p99 at 1": [
        ("service_load", "POST /explain throughput at 16 connections vs echo"),
        ("service_load", "p50 latency at 1 connection"),
        ("service_load", "p99 latency at 1 connection"),
    ],
    "`analyze` of 1M recorded steps, 2 cores": [
        ("scale", "analyze 1M recorded steps"),
        ("scale", "peak RSS of analyze"),
    ],
    "the service on 10M recorded steps: a compute process' memory, its load": [
        ("scale", "service: compute process resident MB at 10,000,000 steps; baseline"),
        ("scale", "service: load of 10,000,000 steps"),
    ],
}
"""The README's headline rows that quote BENCHMARKS.md, and the summary rows they quote."""


def _numbers(text: str) -> set[str]:
    return set(re.findall(r"\d[\d,]*(?:\.\d+)?", text))


def test_the_front_page_quotes_the_published_benchmarks() -> None:
    """Each of the README's benchmark figures is a figure of BENCHMARKS.md's summary, and
    its count of goals met is the summary's: the front page cannot go stale unnoticed."""
    readme = (ROOT / "README.md").read_text()
    rows = {cells(x)[0]: cells(x)[1] for x in readme.splitlines() if x.startswith("| ")}
    summary = [cells(x) for x in PUBLISHED.read_text().split("## Summary")[1].splitlines()]
    summary = [c for c in summary if len(c) == 5 and c[0].startswith("`")]
    for label, sources in FRONT_PAGE.items():
        quoted = set()
        for script, prefix in sources:
            found = [c[2] for c in summary if c[0] == f"`{script}`" and c[1].startswith(prefix)]
            assert len(found) == 1, f"{script}: no single summary row starting {prefix!r}"
            quoted |= _numbers(found[0])
        got = _numbers(rows[label]) - {"1", "10", "16", "100"}  # the row's own sizes
        assert got and got <= quoted, f"README's {label!r}: {got - quoted} not in BENCHMARKS.md"
    met, missed = map(int, re.findall(r"\d+", published_goals_line())[:2])
    assert rows["benchmark goals met"] == f"{met} of {met + missed}"
