"""The library's explicit ``Any``: each one says, in a comment beside it, which third-party
type (or signature) leaves it untyped, so that a new one is a decision a reviewer sees.
mypy (``make typecheck``) checks everything else."""

from __future__ import annotations

import io
import tokenize
from pathlib import Path

from tests.test_layering import project_files

ROOT = Path(__file__).resolve().parents[1]
REACH = 3
"""A reason may stand on the ``Any``'s line or on one of the lines just above it."""


def explicit_any(path: Path) -> list[int]:
    """The lines where ``Any`` is code (not a string or a comment), imports aside."""
    tokens = tokenize.generate_tokens(io.StringIO(path.read_text()).readline)
    lines = path.read_text().splitlines()
    found = []
    for tok in tokens:
        if tok.type == tokenize.NAME and tok.string == "Any":
            line = lines[tok.start[0] - 1].strip()
            if not line.startswith(("from typing import", "import typing")) and line != "Any,":
                found.append(tok.start[0])
    return found


def has_reason(lines: list[str], number: int) -> bool:
    window = lines[max(0, number - 1 - REACH) : number]
    return any("#" in line and "Any" in line.split("#", 1)[1] for line in window)


def test_every_explicit_any_gives_its_reason() -> None:
    bare = []
    for path in project_files():
        lines = path.read_text().splitlines()
        rel = path.relative_to(ROOT)
        bare += [
            f"{rel}:{n}: {lines[n - 1].strip()}"
            for n in explicit_any(path)
            if not has_reason(lines, n)
        ]
    assert not bare, (
        "an explicit Any without a reason: use the precise type (infra/jsontypes.py for "
        "JSON, the real class of an untyped library, object for anything), or say in a "
        "comment beside it which third-party type leaves it untyped:\n" + "\n".join(bare)
    )


def test_the_check_sees_an_unexplained_any(tmp_path: Path) -> None:
    f = tmp_path / "m.py"
    f.write_text(
        "from typing import Any\n"
        "x: Any = 1  # Any: a reason\n"
        "s = 'Any in a string'  # no\n"
        "\n\n\n"
        "def f(y: Any) -> None: ...\n"
    )
    lines = f.read_text().splitlines()
    assert explicit_any(f) == [2, 7]
    assert has_reason(lines, 2) and not has_reason(lines, 7)
