"""The size caps on what shapdrive reads from a file someone else made (a model zip, a
drive recording), checked before anything is allocated.

Each cap is far above what a real file needs and far below what hurts a machine; a user
with a larger real file raises it with its environment variable (a size in bytes, or with
a ``K``, ``M`` or ``G`` suffix: ``SHAPDRIVE_MAX_WEIGHTS_BYTES=512M``). Variables, not
flags, because the same reader runs under ``record``, ``analyze``, ``serve`` and their
worker processes, which inherit the environment.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, fields

MiB = 1 << 20


@dataclass(frozen=True)
class Limits:
    """The caps, in bytes. Defaults in the field docstrings are what the Security page of
    the manual quotes."""

    weights_bytes: int = 64 * MiB
    """A model's ``policy.pth``: the member, its tensors' storages together, and the tensors
    built from them together. highway-env's largest example policy (the CNN DQN on 4 x 128
    x 64 frames) holds 13 MB; the shipped ones 43 KB to 0.9 MB."""
    metadata_bytes: int = 16 * MiB
    """Each of a model zip's JSON members (SB3's ``data``, ``shapdrive.json``): about 14 KB
    in the shipped models, 186 KB for that CNN DQN (its observation bounds)."""
    pickle_bytes: int = 1 * MiB
    """``policy.pth``'s ``data.pkl``, the pickle that names the tensors: about 1.7 KB for
    the shipped models, some 20 bytes a tensor."""
    chunk_bytes: int = 64 * MiB
    """A chunk of a drive file (MCAP), uncompressed, as its record declares it (zstd
    allocates what is declared): the recorder writes 256 KiB chunks."""
    record_bytes: int = 256 * MiB
    """Any one record of a drive file as stored, the attached model zip among them (the
    shipped models' zips are 0.1 to 1.8 MB)."""

    @classmethod
    def from_env(cls) -> Limits:
        """The defaults, overridden by ``SHAPDRIVE_MAX_<FIELD>`` (e.g.
        ``SHAPDRIVE_MAX_WEIGHTS_BYTES``); raises ValueError naming a bad value."""
        given = {}
        for f in fields(cls):
            name = variable(f.name)
            text = os.environ.get(name)
            if text is not None:
                given[f.name] = parse_size(text, name)
        return cls(**given)


def variable(name: str) -> str:
    """The environment variable of the cap ``name`` (a field of :class:`Limits`)."""
    return f"SHAPDRIVE_MAX_{name.upper()}"


_SIZE = re.compile(r"([0-9]+)\s*([KMG]?)i?B?", re.IGNORECASE)


def parse_size(text: str, what: str) -> int:
    """``"64M"`` -> 67108864: a positive byte count, with an optional binary suffix."""
    m = _SIZE.fullmatch(text.strip())
    if m is None or int(m.group(1)) <= 0:
        raise ValueError(
            f"{what}={text!r} is not a size: give a positive number of bytes, e.g. 512M or 2G"
        )
    return int(m.group(1)) << {"": 0, "K": 10, "M": 20, "G": 30}[m.group(2).upper()]


def limits() -> Limits:
    """The caps in force now (read from the environment on each call: cheap, and a test or a
    worker sees what its environment says)."""
    return Limits.from_env()


def over(what: str, size: int, cap: int, field: str) -> str:
    """The refusal's words: what is too large, by how much, and how to raise the cap."""
    return (
        f"{what}: {size:,} bytes, over the cap of {cap:,}; if the file is genuine, raise "
        f"the cap with {variable(field)}=<bytes> (the manual's Security page)"
    )
