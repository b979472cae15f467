"""Command-line flags generated from config dataclasses, so that each flag is written once.

A field is a flag: its name gives the flag's (``n_envs`` -> ``--n-envs``), its type the
parser (``int``, ``float``, ``str``, ``Path``, a ``Literal`` for choices, ``bool`` for a
switch: ``--x`` if it defaults to False, ``--x/--no-x`` if to True, ``tuple[X, ...]`` for
one or more values), its default the flag's, and the docstring under it the help (up to
its first blank line, with the default appended). A field's ``metadata`` (:func:`flag`)
says only what cannot be derived: another name, choices kept elsewhere, a parser, a
metavar, a positional argument, a repeatable flag, a command-line default unlike the
library's, or that the flag changes how a run goes, not what it computes.
``metadata=NO_FLAG`` keeps a field off the command line. A field whose type is a
dataclass is walked: its fields are flags of the same command.

:func:`from_args` builds the config back from the parsed namespace; :func:`changed_flags`
lists the flags that remake a config (what a manifest records). :class:`CommandParser`
adds a subcommand's flags when it is first used, so that ``shapdrive --help`` imports no
stage's config.
"""

from __future__ import annotations

import argparse
import ast
import inspect
import re
import textwrap
import types
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import MISSING, Field, dataclass, fields, is_dataclass, replace
from functools import cache
from itertools import pairwise
from pathlib import Path
from typing import (
    TYPE_CHECKING,
    Any,
    Literal,
    TypedDict,
    TypeVar,
    Union,
    Unpack,
    cast,
    get_args,
    get_origin,
    get_type_hints,
    overload,
)

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

D = TypeVar("D", bound="DataclassInstance")
N = TypeVar("N")


class _FieldDefault:
    def __repr__(self) -> str:
        return "FIELD_DEFAULT"


FIELD_DEFAULT: object = _FieldDefault()
"""A flag's default when it is its field's (MISSING would read as "no default")."""

KEY = "infra.flags"
"""The key of a field's ``metadata`` that holds its :class:`Flag` (or None: no flag)."""


@dataclass(frozen=True)
class Flag:
    """What a field's flag needs beyond the field itself."""

    name: str | None = None
    """``--name`` (or, with ``positional``, the argument's name); None: the field's name
    with dashes for underscores."""
    help: str | None = None
    """The help of a flag that several configs share, written once with its definition;
    None: the docstring under the field."""
    metavar: str | None = None
    choices: tuple[object, ...] | None = None
    """The allowed values, where they are kept beside the type rather than in a
    ``Literal``."""
    parse: Callable[[str], object] | None = None
    """Turns one word of the command line into the value; its ValueError becomes the usage
    error ``argument --x: <message>``."""
    nargs: str | None = None
    """Words a flag with ``parse`` takes (one unless set); without ``parse`` a tuple
    field takes ``+``."""
    positional: bool = False
    repeat: bool = False
    """``--x A --x B``: the values in the order given; None when absent."""
    default: object = FIELD_DEFAULT
    """The flag's default where the command's differs from the library's (e.g. None: the
    command decides at run time, and says so in the docstring)."""
    result: bool = True
    """False for a flag that changes how a run goes (workers, where to, overwrite) but not
    what it computes: :func:`changed_flags` leaves it out."""


class _FlagOptions(TypedDict, total=False):
    """The fields of :class:`Flag` but its name, as :func:`flag`'s keywords."""

    help: str | None
    metavar: str | None
    choices: tuple[object, ...] | None
    parse: Callable[[str], object] | None
    nargs: str | None
    positional: bool
    repeat: bool
    default: object
    result: bool


def flag(name: str | None = None, **kwargs: Unpack[_FlagOptions]) -> dict[str, Flag]:
    """A field's ``metadata``: ``field(default=64, metadata=flag("--shap-rounds"))``."""
    return {KEY: Flag(name, **kwargs)}


NO_FLAG: Mapping[str, None] = types.MappingProxyType({KEY: None})
"""``metadata=NO_FLAG``: a setting the command line does not reach."""


@dataclass(frozen=True)
class Leaf:
    """One flag: the field it comes from, reached by ``path`` from the top config."""

    path: tuple[str, ...]
    spec: Flag
    kind: object
    """The field's type without ``None``."""
    default: object
    """The flag's default; MISSING for a required one."""
    factory: bool
    """The default is made by a factory (a fresh ``{}``): the parser's default is None."""
    doc: str

    @property
    def dest(self) -> str:
        """The namespace attribute, as argparse derives it from the option."""
        if self.spec.positional:
            return self.spec.name or self.path[-1]
        return self.option[2:].replace("-", "_")

    @property
    def option(self) -> str:
        return self.spec.name or "--" + self.path[-1].replace("_", "-")

    @property
    def switch(self) -> bool:
        return self.kind is bool and self.spec.parse is None


def leaves(cls: type) -> Iterator[Leaf]:
    """Every flag of ``cls``, nested configs walked, in field order."""
    yield from _leaves(cls, None, ())


def add_flags(parser: argparse.ArgumentParser, *classes: type) -> None:
    """Add the flags of each config class to ``parser``."""
    for cls in classes:
        for leaf in leaves(cls):
            _add(parser, leaf)


def from_args(cls: type[D], namespace: argparse.Namespace, **overrides: object) -> D:
    """``cls`` from the parsed flags; ``overrides`` set top-level fields (any, flag or
    not) to values the command computed."""
    unknown = set(overrides) - {f.name for f in fields(cls)}
    if unknown:
        raise TypeError(f"{cls.__name__} has no field {sorted(unknown)}")
    return _build(cls, namespace, None, overrides)


def changed_flags(config: object) -> list[str]:
    """The flags, with their values, of the settings of ``config`` that differ from the
    flags' defaults: the command line that makes the same config from the same inputs.
    Required and positional arguments (the inputs), flags marked ``result=False`` and
    settings without a flag are left out; switches come after the flags with values."""
    valued: list[str] = []
    switches: list[str] = []
    for leaf in leaves(type(config)):
        if not leaf.spec.result or leaf.spec.positional or leaf.default is MISSING:
            continue
        value: object = config
        for name in leaf.path:
            value = getattr(value, name)
        if value == leaf.default:
            continue
        if leaf.switch:
            switches.append(leaf.option if value else "--no-" + leaf.option[2:])
        elif leaf.spec.repeat:
            valued += [w for v in cast(Iterable[object], value) for w in (leaf.option, str(v))]
        else:
            valued += [leaf.option, str(value)]
    return valued + switches


class CommandParser(argparse.ArgumentParser):
    """A subcommand's parser whose flags are added on first use (parsing, help, usage):
    ``flags`` returns the config classes, importing them only then."""

    def __init__(
        self,
        *args: Any,  # Any: argparse.ArgumentParser's parameters, passed on
        flags: Callable[[], Sequence[type]] | None = None,
        **kwargs: Any,
    ) -> None:
        super().__init__(*args, **kwargs)
        self._flags = flags

    def populate(self) -> None:
        """Add the flags now, once."""
        make, self._flags = self._flags, None
        if make is not None:
            add_flags(self, *make())

    @overload
    def parse_known_args(
        self, args: Sequence[str] | None = None, namespace: None = None
    ) -> tuple[argparse.Namespace, list[str]]: ...
    @overload
    def parse_known_args(self, args: Sequence[str] | None, namespace: N) -> tuple[N, list[str]]: ...
    @overload
    def parse_known_args(self, *, namespace: N) -> tuple[N, list[str]]: ...
    def parse_known_args(
        self, args: Sequence[str] | None = None, namespace: object = None
    ) -> tuple[object, list[str]]:
        self.populate()
        return super().parse_known_args(args, namespace)

    def format_usage(self) -> str:
        self.populate()
        return super().format_usage()

    def format_help(self) -> str:
        self.populate()
        return super().format_help()


@cache
def attribute_docs(cls: type) -> dict[str, str]:
    """The docstring under each annotated attribute of ``cls`` and its bases, read from
    the source (Python keeps no attribute docstrings at run time)."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if klass is object or not is_dataclass(klass):
            continue
        tree = ast.parse(textwrap.dedent(inspect.getsource(klass)))
        body = tree.body[0].body  # type: ignore[attr-defined]
        for stmt, nxt in pairwise(body):
            if (
                isinstance(stmt, ast.AnnAssign)
                and isinstance(stmt.target, ast.Name)
                and isinstance(nxt, ast.Expr)
                and isinstance(nxt.value, ast.Constant)
                and isinstance(nxt.value.value, str)
            ):
                docs[stmt.target.id] = inspect.cleandoc(nxt.value.value)
    return docs


_ROLE = re.compile(r":[\w:]+:`([^`]*)`")


def help_text(doc: str) -> str:
    """A docstring as ``--help`` text: its first paragraph, Sphinx markup made plain
    (``x`` -> x, :mod:`~a.b` -> b), on one line."""
    text = doc.split("\n\n")[0]

    def role(m: re.Match[str]) -> str:
        target = m.group(1).split("<")[0].strip()
        return target.rsplit(".", 1)[-1] if target.startswith("~") else target

    text = _ROLE.sub(role, text).replace("``", "")
    return " ".join(text.split())


def _leaves(cls: type, defaults: object, path: tuple[str, ...]) -> Iterator[Leaf]:
    hints = get_type_hints(cls)
    docs = attribute_docs(cls)
    for f in fields(cls):
        spec = _spec(f)
        if spec is None:
            continue
        kind = _without_none(hints[f.name])
        default = _default(f) if defaults is None else getattr(defaults, f.name)
        if isinstance(kind, type) and is_dataclass(kind):
            yield from _leaves(kind, None if default is MISSING else default, (*path, f.name))
            continue
        factory = defaults is None and f.default_factory is not MISSING
        if spec.default is not FIELD_DEFAULT:
            default, factory = spec.default, False
        doc = spec.help or docs.get(f.name, "")
        if not doc:
            raise TypeError(f"{cls.__name__}.{f.name} has no docstring: it is the flag's help")
        yield Leaf((*path, f.name), spec, kind, default, factory, doc)


def _spec(f: Field[object]) -> Flag | None:
    spec: Flag | None = f.metadata.get(KEY, Flag())
    return spec


def _default(f: Field[object]) -> object:
    if f.default is not MISSING:
        return f.default
    if f.default_factory is not MISSING:
        return f.default_factory()
    return MISSING


def _without_none(hint: object) -> object:
    if get_origin(hint) in (Union, types.UnionType):
        rest = [a for a in get_args(hint) if a is not type(None)]
        if len(rest) == 1:
            return rest[0]
    return hint


def _sequence(kind: object) -> object:
    """The element type of ``tuple[X, ...]`` or ``list[X]``, else None."""
    args = get_args(kind)
    if get_origin(kind) is tuple and len(args) == 2 and args[1] is Ellipsis:
        return args[0]
    if get_origin(kind) is list and len(args) == 1:
        return args[0]
    return None


def _parser(parse: Callable[[str], object]) -> Callable[[str], object]:
    def convert(text: str) -> object:
        try:
            return parse(text)
        except ValueError as e:
            raise argparse.ArgumentTypeError(str(e)) from None

    convert.__name__ = getattr(parse, "__name__", "value")
    return convert


def _add(parser: argparse.ArgumentParser, leaf: Leaf) -> None:
    spec, kind, default = leaf.spec, leaf.kind, leaf.default
    help_ = help_text(leaf.doc).replace("%", "%%")
    kw: dict[str, Any] = {}  # Any: add_argument's keywords each have their own type
    if leaf.switch:
        negatable = default is True
        kw["action"] = argparse.BooleanOptionalAction if negatable else "store_true"
        kw["default"] = negatable
        if negatable:
            help_ += f" (default: on; --no-{leaf.option[2:]} turns it off)"
        parser.add_argument(leaf.option, help=help_, **kw)
        return
    element = _sequence(kind)
    one = element if element is not None and spec.parse is None else kind
    choices = spec.choices
    if get_origin(one) is Literal:
        choices = get_args(one)
        one = type(choices[0])
    if spec.parse is not None:
        kw["type"] = _parser(spec.parse)
    elif one in (int, float, Path):
        kw["type"] = one
    elif one is not str:
        raise TypeError(f"the flag {leaf.option} of type {kind} needs a parse=")
    if choices is not None:
        kw["choices"] = choices
    if spec.metavar is not None:
        kw["metavar"] = spec.metavar
    if spec.repeat:
        kw["action"] = "append"
    elif spec.nargs is not None:
        kw["nargs"] = spec.nargs
    elif element is not None and spec.parse is None:
        kw["nargs"] = "+"
    if spec.positional:
        parser.add_argument(leaf.dest, help=help_, **kw)
        return
    if default is MISSING:
        kw["required"] = True
    else:
        kw["default"] = None if leaf.factory else default
        if default is not None and not leaf.factory and default != ():
            help_ += f" (default: {str(default).replace('%', '%%')})"
    parser.add_argument(leaf.option, help=help_, **kw)


def _build(
    cls: type[D], ns: argparse.Namespace, defaults: D | None, overrides: Mapping[str, object]
) -> D:
    hints = get_type_hints(cls)
    kwargs: dict[str, object] = {}
    for f in fields(cls):
        if f.name in overrides:
            kwargs[f.name] = overrides[f.name]
            continue
        spec = _spec(f)
        if spec is None:
            continue
        kind = _without_none(hints[f.name])
        if isinstance(kind, type) and is_dataclass(kind):
            base = _default(f) if defaults is None else getattr(defaults, f.name)
            kwargs[f.name] = _build(kind, ns, None if base is MISSING else base, {})
            continue
        leaf = Leaf((f.name,), spec, kind, None, False, "")
        value = getattr(ns, leaf.dest)
        if value is None and f.default_factory is not MISSING and defaults is None:
            continue  # not given: the factory's fresh default
        if isinstance(value, list) and get_origin(kind) is tuple:
            value = tuple(value)
        kwargs[f.name] = value
    if defaults is not None:
        built: D = replace(defaults, **kwargs)
        return built
    return cls(**kwargs)
