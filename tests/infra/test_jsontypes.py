"""The JSON narrowing checks: each accepts its kind and refuses the others by name."""

from __future__ import annotations

import json
from collections.abc import Callable

import pytest

from infra.jsontypes import as_float, as_int, as_list, as_object, as_str, as_str_list, at


def test_each_accepts_its_kind() -> None:
    doc = json.loads('{"a": {"b": [1, 2.5, "x"]}, "n": 3, "s": "t", "names": ["u", "v"]}')
    inner = as_object(as_object(doc, "doc")["a"], "doc.a")
    assert as_list(inner["b"], "doc.a.b") == [1, 2.5, "x"]
    assert as_int(doc["n"], "n") == 3 and as_float(doc["n"], "n") == 3.0
    assert isinstance(as_float(doc["n"], "n"), float)
    assert as_str(doc["s"], "s") == "t" and as_str_list(doc["names"], "names") == ["u", "v"]


@pytest.mark.parametrize(
    ("check", "value", "said"),
    [
        (as_object, [1], "expected a JSON object, found list"),
        (as_object, {1: 2}, "expected a JSON object, found dict"),
        (as_list, {"a": 1}, "expected a JSON array, found dict"),
        (as_str, None, "expected a string, found null"),
        (as_int, True, "expected an integer, found bool"),
        (as_int, 1.5, "expected an integer, found float"),
        (as_float, False, "expected a number, found bool"),
        (as_float, "1", "expected a number, found str"),
        (as_str_list, ["a", 2], "where[1]: expected a string, found int"),
    ],
)
def test_each_refuses_the_others_by_name(
    check: Callable[[object, str], object], value: object, said: str
) -> None:
    with pytest.raises(ValueError, match=r"^where") as err:
        check(value, "where")
    assert said in str(err.value)


def test_at_walks_objects_and_names_the_path() -> None:
    doc = {"a": {"b": {"c": 1}, "n": 2}}
    assert at(doc, "a", "b", "c") == 1 and at(doc, "a") == {"b": {"c": 1}, "n": 2}
    with pytest.raises(ValueError, match=r"^a\.n: expected a JSON object, found int"):
        at(doc, "a", "n", "x")
    with pytest.raises(ValueError, match=r"^the document: expected a JSON object"):
        at([1], "a")
