"""Read a torch ``state_dict`` file (``policy.pth`` in an SB3 zip) into numpy arrays,
without torch and without running anything the file names.

torch writes such a file as a zip: ``<name>/data.pkl``, a pickle of the dict whose tensors
point at raw storages ``<name>/data/<key>``. ``torch.load(weights_only=True)`` reads it
with an unpickler that only rebuilds tensors; this module does the same with a stricter
list, three callables, and ours stand in for each (no ``torch`` is imported, no object of
the file's choosing is built). Written by hand rather than with ``torch.load`` because
importing torch costs a process about 195 MB resident, which the service's compute
processes must not pay (see :mod:`recorder.affine`).
"""

from __future__ import annotations

import collections
import io
import pickle
import zipfile
from typing import IO, Any

import numpy as np

STORAGES = {
    "FloatStorage": np.float32,
    "DoubleStorage": np.float64,
    "HalfStorage": np.float16,
    "LongStorage": np.int64,
    "IntStorage": np.int32,
    "ShortStorage": np.int16,
    "CharStorage": np.int8,
    "ByteStorage": np.uint8,
    "BoolStorage": np.bool_,
}
"""torch's storage classes whose elements numpy holds, and their dtypes."""


class WeightsError(ValueError):
    """The file is not a torch state dict of plain tensors; the message says why."""


class _StorageType:
    """Stands in for ``torch.FloatStorage`` and the like: just its dtype."""

    def __init__(self, name: str) -> None:
        self.dtype = np.dtype(STORAGES[name]).newbyteorder("<")


def _rebuild_tensor(
    storage: np.ndarray,
    offset: int,
    size: tuple[int, ...],
    stride: tuple[int, ...],
    requires_grad: bool = False,
    hooks: Any = None,
    metadata: Any = None,
) -> np.ndarray:
    """``torch._utils._rebuild_tensor_v2``: a strided view of a storage, copied."""
    size, stride = tuple(int(s) for s in size), tuple(int(s) for s in stride)
    empty = not all(size)
    last = offset + sum((s - 1) * st for s, st in zip(size, stride, strict=True))
    if offset < 0 or any(st < 0 for st in stride) or (not empty and last >= len(storage)):
        raise WeightsError(f"a tensor of shape {size} reaches past its storage of {len(storage)}")
    view = np.lib.stride_tricks.as_strided(
        storage[offset:], shape=size, strides=[st * storage.itemsize for st in stride]
    )
    return np.array(view, dtype=storage.dtype.newbyteorder("="), order="C")


class _Unpickler(pickle.Unpickler):
    """Resolves three names only, each to a stand-in of ours; anything else is refused
    before it is looked up."""

    def __init__(self, data: IO[bytes], archive: zipfile.ZipFile, prefix: str) -> None:
        super().__init__(data)
        self._archive, self._prefix = archive, prefix

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) == ("collections", "OrderedDict"):
            return collections.OrderedDict
        if (module, name) == ("torch._utils", "_rebuild_tensor_v2"):
            return _rebuild_tensor
        if module == "torch" and name in STORAGES:
            return _StorageType(name)
        raise WeightsError(
            f"it names {module}.{name}, which a file of plain tensors does not; it was not "
            "loaded (shapdrive reads tensors only, never runs what a file names)"
        )

    def persistent_load(self, pid: Any) -> np.ndarray:
        if not (isinstance(pid, tuple) and len(pid) == 5 and pid[0] == "storage"):
            raise WeightsError(f"unexpected storage reference {pid!r:.80}")
        _, kind, key, _location, numel = pid
        if not isinstance(kind, _StorageType) or not str(key).isdigit():
            raise WeightsError(f"unexpected storage reference {pid!r:.80}")
        raw = self._archive.read(f"{self._prefix}/data/{key}")
        if len(raw) < int(numel) * kind.dtype.itemsize:
            raise WeightsError(f"storage {key} holds {len(raw)} bytes, short of {numel} elements")
        return np.frombuffer(raw, dtype=kind.dtype, count=int(numel))


def read_state_dict(data: bytes) -> dict[str, np.ndarray]:
    """The tensors of a torch zip-format ``state_dict`` file's bytes, by name, as numpy
    arrays (native byte order, C-contiguous). Raises :class:`WeightsError`."""
    try:
        archive = zipfile.ZipFile(io.BytesIO(data))
    except zipfile.BadZipFile:
        raise WeightsError(
            "it is not in torch's zip format (torch before 1.6 wrote another); re-save the "
            "model with stable-baselines3 2.x"
        ) from None
    with archive:
        pickles = [n for n in archive.namelist() if n.endswith("/data.pkl") and n.count("/") == 1]
        if len(pickles) != 1:
            raise WeightsError("it holds no single data.pkl; it is not a torch state dict")
        prefix = pickles[0].rsplit("/", 1)[0]
        order = f"{prefix}/byteorder"
        if order in archive.namelist() and archive.read(order).strip() != b"little":
            raise WeightsError("its tensors are big-endian; re-save it on a little-endian machine")
        try:
            state = _Unpickler(io.BytesIO(archive.read(pickles[0])), archive, prefix).load()
        except WeightsError:
            raise
        except (pickle.UnpicklingError, EOFError, KeyError, TypeError, ValueError) as e:
            raise WeightsError(f"its data.pkl is damaged ({type(e).__name__}: {e})") from None
    if not isinstance(state, dict) or not all(
        isinstance(k, str) and isinstance(v, np.ndarray) for k, v in state.items()
    ):
        raise WeightsError("it holds something other than a dict of named tensors")
    return dict(state)
