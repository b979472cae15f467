"""The rows of a bench's report table, and the reader that builds them from its JSON.

Each ``bench/<name>.py`` owns its rows: a function ``rows(f: Figures) -> list[Row]`` (and
optionally ``notes(data) -> list[str]``) beside the code that prints the JSON, so that
what a key means is written in one file. ``bench/report.py`` only renders the rows. The
rows must come from the JSON alone: the report re-renders stored JSON (BENCHMARKS.md's
"Full JSON" blocks), so a row cannot need a key that older runs did not print.

A goal comes from the JSON too (the script's ``GOALS``, emitted as ``"goals"``), as

    {"<key>": {"op": ">=" | "<=", "value": <number>, "on": "ratio" | "measured",
               "what": "<one line>"}}

so that a goal cannot differ between a script and its report.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Goal:
    op: str  # ">=" or "<="
    value: float
    on: str  # which column of its row the goal is on: "ratio" or "measured"

    @classmethod
    def parse(cls, g: Any) -> Goal | None:
        """A goal as the scripts emit it (see the module docstring), or None if it is not."""
        if not isinstance(g, dict):
            return None
        op, value, on = g.get("op"), g.get("value"), g.get("on")
        if op in (">=", "<=") and on in ("ratio", "measured") and type(value) in (int, float):
            return cls(op, value, on)
        return None

    @classmethod
    def of(cls, g: Any) -> Goal:
        """A goal a script sets itself (its ``GOALS``): malformed is a bug there, so it raises."""
        if (goal := cls.parse(g)) is None:
            raise ValueError(f"not a goal of the documented shape: {g!r}")
        return goal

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


_ABSENT = object()


def _walk(d: Any, keys: tuple[str, ...]) -> Any:
    for k in keys:
        if not isinstance(d, dict) or k not in d:
            return _ABSENT
        d = d[k]
    return d


def dig(d: Any, *keys: str) -> Any:
    """``d[k0][k1]...``, or None where a key is absent or a level is not a dict."""
    value = _walk(d, keys)
    return None if value is _ABSENT else value


class Figures:
    """Reads a script's JSON, noting the keys it lacks rather than failing on them."""

    def __init__(self, data: dict[str, Any]) -> None:
        self.data = data
        self.missing: list[str] = []
        self.goals_asked: list[str] = []  # every goal a row asked for
        self.missing_goals: list[str] = []  # those of them absent from the JSON, or malformed

    def get(self, *keys: str) -> Any:
        value = _walk(self.data, keys)
        if value is _ABSENT:
            self.missing.append(".".join(keys))
            return None
        return value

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
