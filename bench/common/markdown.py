"""BENCHMARKS.md's pieces: tables, collapsed blocks, and the cells of a bench's rows.

Other tools read BENCHMARKS.md (``tests/test_bench_report.py`` re-renders it from its own
JSON and compares), so the cell texts here are a format: change them with the file.
"""

from __future__ import annotations

from collections.abc import Sequence

from common.figures import Goal, Row, num

NONE = "—"  # shown where a row has no baseline, ratio or goal
TAIL_LINES = 40  # output lines kept in the report of a failed script


def cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(" --- " for _ in header) + "|"]
    lines += ["| " + " | ".join(cell(c) for c in r) + " |" for r in rows]
    return lines


def details(summary: str, body: str, lang: str = "") -> list[str]:
    """A collapsed block holding ``body`` as code (its fence longer than any in it)."""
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


def met_text(r: Row) -> str:
    if r.goal is None:
        return NONE
    return {True: "yes", False: "**NO**", None: "not measured"}[r.met()]


def row_cells(r: Row) -> list[str]:
    """figure, measured, baseline, ratio, goal, met?: a row of a section's table."""
    measured = r.measured_text or with_unit(r.measured, r.unit)
    baseline = r.baseline_label or (NONE if r.baseline is None else with_unit(r.baseline, r.unit))
    ratio = times(r.ratio) if r.ratio is not None else NONE
    return [r.figure, measured, baseline, ratio, goal_text(r.goal, r.unit), met_text(r)]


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
