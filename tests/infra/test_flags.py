"""infra.flags on toy configs: what each field's flag is derived from, the config built
back from the namespace, the flags that remake a config, and the lazy parser."""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import pytest

from infra.flags import (
    NO_FLAG,
    CommandParser,
    attribute_docs,
    changed_flags,
    flag,
    from_args,
    help_text,
    leaves,
)


def _even(text: str) -> int:
    n = int(text)
    if n % 2:
        raise ValueError(f"expected an even number, got {n}")
    return n


@dataclass(frozen=True)
class Inner:
    """A nested config."""

    depth: int = field(default=4, metadata=flag("--inner-depth"))
    """Depth at most."""
    on: bool = field(default=True, metadata=flag("--inner"))
    """Use the inner thing."""
    hidden: int = field(default=7, metadata=NO_FLAG)


@dataclass(frozen=True)
class Toy:
    """A config with one field of each kind."""

    inputs: tuple[Path, ...] = field(metadata=flag(positional=True, metavar="IN"))
    """Input files."""
    out: Path = field(metadata=flag(result=False))
    """Where to write."""
    rate: float = 0.5
    """Rate of things [1/s]; 50% by default.

    A second paragraph, for readers of the code only."""
    mode: Literal["fast", "slow"] = "fast"
    """``fast`` or ``slow``; see :func:`~infra.flags.changed_flags`."""
    tag: str | None = None
    """A label."""
    even: int = field(default=2, metadata=flag(parse=_even))
    """An even number."""
    keep: tuple[str, ...] | None = field(default=None, metadata=flag(repeat=True))
    """Keep this (repeatable)."""
    verbose: bool = field(default=False, metadata=flag(result=False))
    """Say more."""
    inner: Inner = field(default_factory=lambda: Inner(depth=5, hidden=9))
    cli_decides: int = field(default=1, metadata=flag(default=None))
    """Decided by the command when not given."""
    secret: int = field(default=0, metadata=NO_FLAG)


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="toy", exit_on_error=False)
    from infra.flags import add_flags

    add_flags(p, Toy)
    return p


def test_each_flag_is_derived_from_its_field() -> None:
    actions = {a.dest: a for a in parser()._actions}
    assert set(actions) == {
        "help",
        "inputs",
        "out",
        "rate",
        "mode",
        "tag",
        "even",
        "keep",
        "verbose",
        "inner_depth",
        "inner",
        "cli_decides",
    }
    assert actions["inputs"].option_strings == [] and actions["inputs"].nargs == "+"
    assert actions["inputs"].type is Path and actions["inputs"].metavar == "IN"
    assert actions["out"].required and actions["out"].option_strings == ["--out"]
    assert actions["rate"].type is float and actions["rate"].default == 0.5
    assert actions["mode"].choices == ("fast", "slow") and actions["mode"].type is None
    assert isinstance(actions["keep"], argparse._AppendAction)
    assert isinstance(actions["verbose"], argparse._StoreTrueAction)
    assert actions["inner"].option_strings == ["--inner", "--no-inner"]
    assert actions["inner_depth"].default == 5, "a nested default comes from the parent's"
    assert actions["cli_decides"].default is None


def test_help_is_the_first_paragraph_with_the_default() -> None:
    helps = {a.dest: a.help for a in parser()._actions}
    assert helps["rate"] == "Rate of things [1/s]; 50%% by default. (default: 0.5)"
    assert helps["mode"] == "fast or slow; see changed_flags. (default: fast)"
    assert helps["tag"] == "A label."
    assert helps["inner"].endswith("(default: on; --no-inner turns it off)")
    assert "50% by default. (default: 0.5)" in parser().format_help().replace("\n", " ")


def test_markup_is_made_plain() -> None:
    assert help_text("See :mod:`analyzer.background` and ``N``.\n\nNot this.") == (
        "See analyzer.background and N."
    )
    assert help_text(":class:`~a.b.C`, :attr:`x <a.b.x>`") == "C, x"


def test_docstrings_are_read_from_the_source() -> None:
    docs = attribute_docs(Toy)
    assert docs["tag"] == "A label."
    assert "secret" not in docs and "inner" not in docs


def test_a_flag_without_a_docstring_is_refused() -> None:
    @dataclass(frozen=True)
    class Bad:
        n: int = 1

    with pytest.raises(TypeError, match=r"Bad\.n has no docstring"):
        list(leaves(Bad))


def test_the_config_is_built_back() -> None:
    ns = parser().parse_args(
        ["a", "b", "--out", "o", "--rate", "2", "--keep", "x", "--keep", "y", "--no-inner"]
    )
    toy = from_args(Toy, ns, cli_decides=3)
    assert toy == Toy(
        inputs=(Path("a"), Path("b")),
        out=Path("o"),
        rate=2.0,
        keep=("x", "y"),
        inner=Inner(depth=5, on=False, hidden=9),  # the parent's default, NO_FLAG kept
        cli_decides=3,
    )
    with pytest.raises(TypeError, match="no field"):
        from_args(Toy, ns, nonsense=1)


def test_a_parser_error_is_a_usage_error(capsys: pytest.CaptureFixture[str]) -> None:
    p = argparse.ArgumentParser(prog="toy")
    from infra.flags import add_flags

    add_flags(p, Toy)
    with pytest.raises(SystemExit):
        p.parse_args(["a", "--out", "o", "--even", "3"])
    assert "argument --even: expected an even number, got 3" in capsys.readouterr().err


def test_changed_flags_remake_the_config() -> None:
    toy = Toy(
        inputs=(Path("a"),),
        out=Path("o"),
        rate=0.25,
        keep=("x", "y"),
        verbose=True,
        inner=Inner(depth=5, on=False),
        cli_decides=1,
        secret=3,
    )
    flags = changed_flags(toy)
    # inner depth 5 is the parent's default; verbose is result=False; secret has no flag;
    # cli_decides differs from its flag's default (None); switches come last
    assert flags == [
        "--rate",
        "0.25",
        "--keep",
        "x",
        "--keep",
        "y",
        "--cli-decides",
        "1",
        "--no-inner",
    ]
    again = from_args(Toy, parser().parse_args(["a", "--out", "o", *flags]))
    assert again == Toy(
        inputs=(Path("a"),),
        out=Path("o"),
        rate=0.25,
        keep=("x", "y"),
        inner=Inner(depth=5, on=False, hidden=9),
        cli_decides=1,
    )
    assert changed_flags(Toy(inputs=(), out=Path("o"), cli_decides=None)) == []  # type: ignore[arg-type]


def test_the_command_parser_adds_its_flags_on_first_use() -> None:
    calls = []

    def classes() -> tuple[type, ...]:
        calls.append(1)
        return (Toy,)

    top = argparse.ArgumentParser(prog="top")
    sub = top.add_subparsers(dest="command", parser_class=CommandParser)
    sub.add_parser("toy", flags=classes)
    assert calls == [], "building the parser must not import the configs"
    ns = top.parse_args(["toy", "a", "--out", "o", "--tag", "t"])
    assert ns.tag == "t" and ns.inputs == [Path("a")]
    top.parse_args(["toy", "b", "--out", "o"])
    assert calls == [1]
