"""Read a torch ``state_dict`` file (``policy.pth`` in an SB3 zip) into numpy arrays,
without torch and without running anything the file names.

torch writes such a file as a zip: ``<name>/data.pkl``, a pickle of the dict whose tensors
point at raw storages ``<name>/data/<key>``. ``torch.load(weights_only=True)`` reads it
with an unpickler that only rebuilds tensors; this module does the same with a stricter
list, three callables, and ours stand in for each (no ``torch`` is imported, no object of
the file's choosing is built). Written by hand rather than with ``torch.load`` because
importing torch costs a process hundreds of MB resident, which the service's compute
processes must not pay (see :mod:`recorder.affine`).

The file is hostile until checked. Before the pickle runs, every opcode is read with
``pickletools.genops`` and checked against the list torch's pickler emits, so that no
memo index or length can make the unpickler allocate more than the file could hold. Each
storage is read once, only after its declared size passes the cap (:mod:`infra.limits`);
a tensor is a view of a storage that ``persistent_load`` made (never of another object
the pickle passes), inside it, with no more elements than it; and what the tensors hold
together is capped too.
"""

from __future__ import annotations

import collections
import io
import math
import pickle
import pickletools
import re
import zipfile
from collections.abc import Callable

import numpy as np

from infra.limits import Limits, limits, over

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

OPCODES = frozenset(
    {
        # what torch.save's pickler (protocol 2) writes for a state dict
        "PROTO", "STOP", "MARK", "EMPTY_DICT", "EMPTY_TUPLE", "TUPLE", "TUPLE1", "TUPLE2",
        "TUPLE3", "SETITEM", "SETITEMS", "BUILD", "GLOBAL", "REDUCE", "BINPERSID", "BINPUT",
        "LONG_BINPUT", "BINGET", "LONG_BINGET", "NEWTRUE", "NEWFALSE", "NONE", "BININT",
        "BININT1", "BININT2", "LONG1", "BINFLOAT", "BINUNICODE",
        # plain data of protocols 2 to 4, for a file saved with another pickle_protocol
        "EMPTY_LIST", "LIST", "DICT", "APPEND", "APPENDS", "POP", "POP_MARK", "DUP",
        "SHORT_BINUNICODE", "BINUNICODE8", "SHORT_BINBYTES", "BINBYTES", "BINBYTES8",
        "MEMOIZE", "FRAME",
    }
)  # fmt: skip
"""The pickle opcodes a state dict needs. Refused, among others: INST, OBJ, NEWOBJ,
STACK_GLOBAL and EXT1-4 (ways to name or build an object), and the text opcodes whose
decimal memo indices and lengths have no bound."""

_PUT = frozenset({"BINPUT", "LONG_BINPUT", "MEMOIZE"})
_GET = frozenset({"BINGET", "LONG_BINGET"})
_KEY = re.compile(r"[0-9]{1,12}")
MAX_DIMS = 32
"""A tensor's dimensions at most (numpy's limit is 64; torch's weights have 1 to 4)."""
MAX_DIM_SIZE = (1 << 31) - 1


class WeightsError(ValueError):
    """The file is not a torch state dict of plain tensors; the message says why."""


class _Frozen:
    """A stand-in the pickle may pass around but not change: ``BUILD`` on it (which would
    set its attributes) is refused."""

    __slots__ = ()

    def __setstate__(self, state: object) -> None:
        what = type(self).__name__.strip("_")
        raise WeightsError(f"its pickle changes a {what} (BUILD), as no state dict does")


class _StorageType(_Frozen):
    """Stands in for ``torch.FloatStorage`` and the like: just its dtype."""

    __slots__ = ("dtype", "name")

    def __init__(self, name: str) -> None:
        self.name = name
        self.dtype = np.dtype(STORAGES[name]).newbyteorder("<")


class _Storage(_Frozen):
    """One storage as ``persistent_load`` read it: a 1-D little-endian array."""

    __slots__ = ("array", "key")

    def __init__(self, key: str, array: np.ndarray) -> None:
        self.key, self.array = key, array

    @property
    def size(self) -> int:
        return int(self.array.size)


class _Tensor(_Frozen):
    """A rebuilt tensor, held until the dict is checked (so that the pickle cannot reach
    numpy's own ``__setstate__`` through it)."""

    __slots__ = ("array",)

    def __init__(self, array: np.ndarray) -> None:
        self.array = array


class _Callable(_Frozen):
    """What ``GLOBAL`` resolves to: a fresh object that calls ``fn``, so that ``BUILD``
    cannot reach the function or class itself."""

    __slots__ = ("fn",)

    def __init__(self, fn: Callable[..., object]) -> None:
        self.fn = fn

    def __call__(self, *args: object) -> object:
        return self.fn(*args)


def _ints(value: object, what: str) -> tuple[int, ...]:
    if not isinstance(value, tuple) or len(value) > MAX_DIMS:
        raise WeightsError(f"a tensor's {what} is not a tuple of at most {MAX_DIMS} integers")
    if not all(type(v) is int for v in value):
        raise WeightsError(f"a tensor's {what} holds something other than integers")
    return value


def check_view(
    storage_size: int, offset: int, size: tuple[int, ...], stride: tuple[int, ...]
) -> int:
    """The number of elements of the strided view, or :class:`WeightsError` unless it lies
    inside a storage of ``storage_size`` elements and holds no more elements than it.

    An empty tensor reads nothing; a non-empty one reads elements ``offset`` to ``offset +
    sum((size_i - 1) * stride_i)``, which must be below ``storage_size``. Stride 0 (one
    element seen many times) is refused where a dimension has more than one element: no
    state dict has it, and it would make a small storage a large array.
    """
    if len(size) != len(stride):
        raise WeightsError(f"a tensor has {len(size)} sizes but {len(stride)} strides")
    if any(s < 0 or s > MAX_DIM_SIZE for s in size) or any(st < 0 for st in stride):
        raise WeightsError(f"a tensor has a negative or huge size or stride ({size}, {stride})")
    if not 0 <= offset <= storage_size:
        raise WeightsError(f"a tensor starts at {offset}, outside its storage of {storage_size}")
    numel = math.prod(size)
    if numel == 0:
        return 0
    if any(st == 0 for s, st in zip(size, stride, strict=True) if s > 1):
        raise WeightsError(f"a tensor of shape {size} repeats elements (stride 0)")
    last = offset + sum((s - 1) * st for s, st in zip(size, stride, strict=True))
    if last >= storage_size:
        raise WeightsError(f"a tensor of shape {size} reaches past its storage of {storage_size}")
    if numel > storage_size:
        raise WeightsError(f"a tensor of shape {size} has more elements than its storage")
    return numel


class _Unpickler(pickle.Unpickler):
    """Resolves three names only, each to a stand-in of ours; anything else is refused
    before it is looked up. Storages are read once each, tensors counted against the cap."""

    def __init__(self, data: bytes, archive: zipfile.ZipFile, prefix: str, cap: Limits) -> None:
        super().__init__(io.BytesIO(data))
        self._archive, self._prefix, self._cap = archive, prefix, cap
        self._storages: dict[str, _Storage] = {}
        self._stored = 0  # bytes read from storages
        self._built = 0  # bytes of the tensors built

    def find_class(self, module: str, name: str) -> _Callable | _StorageType:
        if (module, name) == ("collections", "OrderedDict"):
            return _Callable(collections.OrderedDict)
        if (module, name) == ("torch._utils", "_rebuild_tensor_v2"):
            return _Callable(self._rebuild_tensor)
        if module == "torch" and name in STORAGES:
            return _StorageType(name)
        raise WeightsError(
            f"it names {module}.{name}, which a file of plain tensors does not (shapdrive "
            "reads tensors only, and imports nothing a file names)"
        )

    def persistent_load(self, pid: object) -> _Storage:
        if not (isinstance(pid, tuple) and len(pid) == 5 and pid[0] == "storage"):
            raise WeightsError("it holds a storage reference of an unknown form")
        _, kind, key, location, numel = pid
        if (
            not isinstance(kind, _StorageType)
            or not isinstance(key, str)
            or not _KEY.fullmatch(key)
            or not isinstance(location, str)
            or type(numel) is not int
            or numel < 0
        ):
            raise WeightsError("it holds a storage reference of an unknown form")
        seen = self._storages.get(key)
        if seen is not None:
            if seen.array.dtype != kind.dtype or seen.size != numel:
                raise WeightsError(f"storage {key} is named twice with other types or sizes")
            return seen
        nbytes = numel * kind.dtype.itemsize
        if self._stored + nbytes > self._cap.weights_bytes:
            total = self._stored + nbytes
            raise WeightsError(
                over("its storages", total, self._cap.weights_bytes, "weights_bytes")
            )
        try:
            info = self._archive.getinfo(f"{self._prefix}/data/{key}")
        except KeyError:
            raise WeightsError(f"storage {key} is missing from the file") from None
        if info.file_size < nbytes:
            raise WeightsError(
                f"storage {key} holds {info.file_size} bytes, short of {numel} elements"
            )
        with self._archive.open(info) as f:
            raw = f.read(nbytes)  # only what the storage holds: a longer member is not read
        if len(raw) != nbytes:
            raise WeightsError(f"storage {key} ends after {len(raw)} of {nbytes} bytes")
        self._stored += nbytes
        storage = _Storage(key, np.frombuffer(raw, dtype=kind.dtype))
        self._storages[key] = storage
        return storage

    def _rebuild_tensor(
        self,
        storage: object,
        offset: object,
        size: object,
        stride: object,
        requires_grad: object = False,
        hooks: object = None,
        metadata: object = None,
    ) -> _Tensor:
        """``torch._utils._rebuild_tensor_v2``: a strided view of a storage, copied."""
        if not isinstance(storage, _Storage):
            raise WeightsError(
                "a tensor's storage is not one the file's storage records hold (a pickle "
                "passing another object as storage is how a file reads memory it does not own)"
            )
        if type(offset) is not int:
            raise WeightsError("a tensor's storage offset is not an integer")
        size, stride = _ints(size, "size"), _ints(stride, "stride")
        numel = check_view(storage.size, offset, size, stride)
        array = storage.array
        self._built += numel * array.itemsize
        if self._built > self._cap.weights_bytes:
            cap = self._cap.weights_bytes
            raise WeightsError(over("its tensors together", self._built, cap, "weights_bytes"))
        dtype = array.dtype.newbyteorder("=")
        if numel == 0:
            return _Tensor(np.zeros(size, dtype=dtype))
        view = np.lib.stride_tricks.as_strided(
            array[offset:], shape=size, strides=[st * array.itemsize for st in stride]
        )
        return _Tensor(np.array(view, dtype=dtype, order="C"))


def prescan(data: bytes) -> None:
    """Raise :class:`WeightsError` unless every opcode of the pickle ``data`` is one a
    state dict needs (:data:`OPCODES`), each memo index one the file could have stored
    (the unpickler grows its memo to the largest index it is given: 4 bytes of
    ``LONG_BINPUT`` would make it 512 MiB), and each length within the file
    (``pickletools.genops`` reads every argument and fails on one cut short)."""
    puts: set[int] = set()
    memo_ops = 0
    try:
        ops = list(pickletools.genops(data))
    except (ValueError, EOFError, KeyError, OverflowError) as e:
        raise WeightsError(f"its data.pkl is damaged ({e})") from None
    for op, _arg, _pos in ops:
        memo_ops += op.name in _PUT
    for op, arg, pos in ops:
        n = arg if isinstance(arg, int) else -1  # FRAME's and the memo opcodes' argument
        if op.name not in OPCODES:
            raise WeightsError(
                f"its data.pkl uses the pickle opcode {op.name} (at byte {pos}), which a "
                "file of plain tensors does not"
            )
        if op.name == "FRAME" and not 0 <= n <= len(data) - (pos or 0):
            raise WeightsError(f"its data.pkl declares a frame of {arg} bytes past its end")
        if op.name in ("BINPUT", "LONG_BINPUT"):
            if not 0 <= n < memo_ops:
                raise WeightsError(f"its data.pkl stores memo entry {arg} of {memo_ops}")
            puts.add(n)
        elif op.name == "MEMOIZE":
            puts.add(len(puts))
        elif op.name in _GET and n not in puts:
            raise WeightsError(f"its data.pkl reads memo entry {arg}, never stored")


def read_state_dict(data: bytes, cap: Limits | None = None) -> dict[str, np.ndarray]:
    """The tensors of a torch zip-format ``state_dict`` file's bytes, by name, as numpy
    arrays (native byte order, C-contiguous). Raises :class:`WeightsError`."""
    cap = cap or limits()
    try:
        archive = zipfile.ZipFile(io.BytesIO(data))
    except (zipfile.BadZipFile, ValueError, OSError):
        raise WeightsError(
            "it is not in torch's zip format (torch before 1.6 wrote another); re-save the "
            "model with stable-baselines3 2.x"
        ) from None
    with archive:
        pickles = [n for n in archive.namelist() if n.endswith("/data.pkl") and n.count("/") == 1]
        if len(pickles) != 1:
            raise WeightsError("it holds no single data.pkl; it is not a torch state dict")
        prefix = pickles[0].rsplit("/", 1)[0]
        try:
            order = archive.getinfo(f"{prefix}/byteorder")
        except KeyError:
            order = None
        if order is not None and (order.file_size > 16 or archive.read(order).strip() != b"little"):
            raise WeightsError("its tensors are big-endian; re-save it on a little-endian machine")
        info = archive.getinfo(pickles[0])
        if info.file_size > cap.pickle_bytes:
            raise WeightsError(
                over("its data.pkl", info.file_size, cap.pickle_bytes, "pickle_bytes")
            )
        try:
            raw = archive.read(info)
            prescan(raw)
            state = _Unpickler(raw, archive, prefix, cap).load()
        except WeightsError:
            raise
        except (
            pickle.UnpicklingError,
            EOFError,
            KeyError,
            TypeError,
            ValueError,
            AttributeError,
            IndexError,
            RecursionError,
            OverflowError,
            zipfile.BadZipFile,
            OSError,
        ) as e:
            raise WeightsError(f"its data.pkl is damaged ({type(e).__name__})") from None
    if not isinstance(state, dict) or not all(
        isinstance(k, str) and isinstance(v, _Tensor) for k, v in state.items()
    ):
        raise WeightsError("it holds something other than a dict of named tensors")
    return {k: v.array for k, v in state.items()}
