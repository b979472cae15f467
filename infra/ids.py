"""Ids that become file names: drives, sessions, analyses.

An id is 1 to 128 characters of ``[A-Za-z0-9._-]``, not starting with a dot, so that it
can never name a parent folder, a hidden file or a path outside its folder.
"""

from __future__ import annotations

import re

ID_PATTERN = r"^[A-Za-z0-9_-][A-Za-z0-9._-]{0,127}$"
"""The id as a pattern for pydantic and FastAPI, whose Rust regex engine reads ``$`` as the
end of the text (Python's ``re`` would also let a final newline through: :func:`validate_id`
uses ``fullmatch``)."""
_ID = re.compile(ID_PATTERN.removeprefix("^").removesuffix("$"))


def validate_id(value: str, what: str = "id") -> str:
    """Return ``value`` if it is a safe id, else raise ``ValueError`` saying why."""
    if not isinstance(value, str) or not _ID.fullmatch(value):
        raise ValueError(
            f"{what} {value!r} is not a valid id: use 1-128 letters, digits, '.', '_' or '-', "
            "not starting with '.'"
        )
    return value
