"""Reading ``torch.save`` files without executing any code stored in them: the legacy (pre-1.6) format, and, for
the conversion command, the zip format too.

Official checkpoints of older papers (VNL's, saved with dill under PyTorch 1.x) use the legacy format, which
recent PyTorch refuses to read with ``weights_only=True`` at all. The format, as ``torch.serialization`` writes it:
four consecutive pickles — the magic number ``0x1950a86a20f9469cfc6c``, the protocol version 1001, a small
``sys_info`` dict, then the object whose storages are *persistent ids* ``("storage", StorageType, key, location,
numel, view_metadata)`` — then a pickled list of storage keys, then for each key its element count (int64,
little endian) and its raw little-endian bytes.

:func:`read_legacy_torch` reads that with a ``pickle.Unpickler`` whose ``find_class`` allows only the globals that
describe tensor data (``collections.OrderedDict``, ``torch._utils._rebuild_tensor_v2`` / ``_rebuild_parameter``,
the ``torch.*Storage`` types, ``_codecs.encode`` for latin-1 only: how protocol 2 stores bytes), rebuilding tensors itself from numpy buffers; any other global (``io.open``, a
function pickled by dill, ...) is refused by name *before* anything from the file runs: :class:`UnsafeGlobal`.

With ``placeholders=True`` (:func:`read_torch_data`, what ``python -m dex_edge.export.convert_checkpoint`` uses)
such a global is not refused but replaced by an inert :class:`Placeholder` class: calling it, or building an
object of it, only records the name and returns another placeholder, so a training state's pickled scheduler
lambdas or any ``__reduce__`` payload come back as placeholders while the tensors come back whole. No global the
file names is imported and no code from the file runs.
"""
from __future__ import annotations

import collections
import pickle
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

MAGIC_NUMBER = 0x1950A86A20F9469CFC6C
PROTOCOL_VERSION = 1001
_STORAGE_DTYPES = {"FloatStorage": np.float32, "DoubleStorage": np.float64, "HalfStorage": np.float16,
                   "LongStorage": np.int64, "IntStorage": np.int32, "ShortStorage": np.int16,
                   "CharStorage": np.int8, "ByteStorage": np.uint8, "BoolStorage": np.bool_,
                   "BFloat16Storage": "bfloat16"}


class UnsafeGlobal(pickle.UnpicklingError):
    """The file references a global that is not tensor data; ``names`` lists what was found."""

    def __init__(self, names: list[str]) -> None:
        super().__init__(", ".join(names))
        self.names = names


class LegacyFormatError(ValueError):
    """Not a legacy torch file, or a truncated / inconsistent one (the message says which part)."""


@dataclass(frozen=True)
class _StorageType:
    name: str


@dataclass
class _Storage:
    key: str
    dtype: Any
    numel: int
    data: np.ndarray | None = None


@dataclass(frozen=True)
class _Pending:
    """A tensor whose storage bytes come after the object pickle."""

    storage: _Storage
    offset: int
    size: tuple[int, ...]
    stride: tuple[int, ...]
    requires_grad: bool = False


def _rebuild_tensor_v2(storage, storage_offset, size, stride, requires_grad=False, backward_hooks=None,
                       metadata=None):
    return _Pending(storage, int(storage_offset), tuple(size), tuple(stride), bool(requires_grad))


def _rebuild_parameter(data, requires_grad=False, backward_hooks=None):
    return data


def _latin1_bytes(text: str, encoding: str = "latin1") -> bytes:
    """Protocol-2 pickles store ``bytes`` as ``_codecs.encode(text, "latin1")``; only that codec is honoured."""
    if encoding not in ("latin1", "latin-1") or not isinstance(text, str):
        raise UnsafeGlobal([f"_codecs.encode(..., {encoding!r})"])
    return text.encode("latin1")


_ALLOWED = {("collections", "OrderedDict"): collections.OrderedDict,
            ("_codecs", "encode"): _latin1_bytes,
            ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor_v2,
            ("torch._utils", "_rebuild_parameter"): _rebuild_parameter}


class Placeholder:
    """Stands in for a global the file names but that is not tensor data (placeholder mode only): constructing
    or calling it accepts any arguments, keeps none of them and runs nothing."""

    pickled_name = "?"

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        pass

    def __call__(self, *args: Any, **kwargs: Any) -> "Placeholder":
        return Placeholder()

    def __setstate__(self, state: Any) -> None:
        pass

    def __repr__(self) -> str:
        return f"<placeholder for {self.pickled_name}>"


class _Unpickler(pickle.Unpickler):
    def __init__(self, f: Any, storages: dict[str, _Storage], extra: dict[str, Any],
                 replaced: set[str] | None = None) -> None:
        super().__init__(f)
        self._storages = storages
        self._extra = extra
        self._replaced = replaced  # placeholder mode when not None: the names replaced so far

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _ALLOWED:
            return _ALLOWED[(module, name)]
        if f"{module}.{name}" in self._extra:
            return self._extra[f"{module}.{name}"]
        if module == "torch" and name in _STORAGE_DTYPES:
            return _StorageType(name)
        if self._replaced is not None:
            self._replaced.add(f"{module}.{name}")
            return type(name, (Placeholder,), {"pickled_name": f"{module}.{name}"})
        raise UnsafeGlobal([f"{module}.{name}"])

    def persistent_load(self, pid: Any) -> Any:
        if not (isinstance(pid, tuple) and len(pid) >= 5 and pid[0] == "storage"
                and isinstance(pid[1], _StorageType)):
            raise LegacyFormatError(f"unexpected persistent id {type(pid).__name__} (only tensor storages are read)")
        _, stype, key, _location, numel = pid[:5]
        st = self._storages.get(str(key))
        if st is None:
            st = self._storages[str(key)] = _Storage(str(key), _STORAGE_DTYPES[stype.name], int(numel))
        return st


def _element_size(dtype: Any) -> int:
    return 2 if dtype == "bfloat16" else np.dtype(dtype).itemsize


def _to_tensor(p: _Pending) -> Any:
    import torch

    st = p.storage
    if st.data is None:
        raise LegacyFormatError(f"storage {st.key} is referenced but its bytes are missing")
    if st.dtype == "bfloat16":
        base = torch.from_numpy(st.data.view(np.int16).copy()).view(torch.bfloat16)
    else:
        base = torch.from_numpy(st.data.copy())
    if p.size and p.offset + sum((s - 1) * d for s, d in zip(p.size, p.stride)) >= st.numel:
        raise LegacyFormatError(f"a tensor of size {list(p.size)} reaches past storage {st.key} ({st.numel} elements)")
    t = torch.as_strided(base, p.size, p.stride, p.offset).clone()
    return t.requires_grad_(p.requires_grad) if t.is_floating_point() else t


def _resolve(obj: Any) -> Any:
    if isinstance(obj, _Pending):
        return _to_tensor(obj)
    if isinstance(obj, collections.OrderedDict):
        return collections.OrderedDict((k, _resolve(v)) for k, v in obj.items())
    if isinstance(obj, dict):
        return {k: _resolve(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_resolve(v) for v in obj]
    if isinstance(obj, tuple):
        return tuple(_resolve(v) for v in obj)
    return obj


def is_legacy_torch_file(path: str | Path) -> bool:
    """True when ``path`` starts with the legacy format's pickled magic number (not a zip archive)."""
    with open(path, "rb") as f:
        head = f.read(64)
    return head[:2] == b"\x80\x02" and MAGIC_NUMBER.to_bytes(10, "little") in head


def read_legacy_torch(path: str | Path, allowed: dict[str, Any] | None = None,
                      replaced: set[str] | None = None) -> Any:
    """The object stored in a legacy torch file, tensors rebuilt as CPU ``torch.Tensor``; no code from the file runs.

    ``allowed`` adds globals by pickled name (``"numpy.dtype"`` -> object), for data-only reconstructors a format
    needs (numpy scalars in an optimizer state).

    Raises :class:`UnsafeGlobal` (names the global) for anything but tensor data (with ``replaced``, a set: such
    globals become placeholders instead and their names are added to it), :class:`LegacyFormatError` for a
    file that is not in this format or is truncated."""
    storages: dict[str, _Storage] = {}
    extra = dict(allowed or {})
    with open(path, "rb") as f:
        def load() -> Any:
            return _Unpickler(f, storages, extra, replaced).load()

        try:
            if load() != MAGIC_NUMBER:
                raise LegacyFormatError("no legacy torch magic number at the start")
            version = load()
            if version != PROTOCOL_VERSION:
                raise LegacyFormatError(f"protocol version {version!r}, expected {PROTOCOL_VERSION}")
            load()                                                      # sys_info: endianness, type sizes
            obj = load()
            keys = load()
        except (EOFError, pickle.UnpicklingError, ValueError, TypeError) as e:
            if isinstance(e, (UnsafeGlobal, LegacyFormatError)):
                raise
            raise LegacyFormatError(f"cannot be parsed as a legacy torch file ({type(e).__name__}: {e})") from None
        for key in keys:
            st = storages.get(str(key))
            if st is None:
                raise LegacyFormatError(f"storage key {key!r} is listed but no tensor uses it")
            head = f.read(8)
            if len(head) != 8:
                raise LegacyFormatError(f"truncated before storage {key}")
            numel = int.from_bytes(head, "little", signed=True)
            if numel != st.numel:
                raise LegacyFormatError(f"storage {key}: {numel} elements recorded, {st.numel} used")
            _fill_storage(st, f.read(numel * _element_size(st.dtype)), key)
    return _resolve(obj)


def _fill_storage(st: _Storage, raw: bytes, key: Any) -> None:
    """Give ``st`` its data from ``raw``, the storage's little-endian bytes (both file formats store them so)."""
    if len(raw) != st.numel * _element_size(st.dtype):
        raise LegacyFormatError(f"storage {key}: {len(raw)} of {st.numel * _element_size(st.dtype)} bytes")
    dt = np.dtype(np.int16) if st.dtype == "bfloat16" else np.dtype(st.dtype).newbyteorder("<")
    st.data = np.frombuffer(raw, dtype=dt).astype(dt.newbyteorder("="), copy=False)


def _read_zip_torch(path: Path, allowed: dict[str, Any], replaced: set[str]) -> Any:
    """The zip format (``torch.save`` since 1.6): ``<root>/data.pkl`` is the object pickle, each storage's raw
    little-endian bytes are the record ``<root>/data/<key>``."""
    with zipfile.ZipFile(path) as z:
        pkl = [n for n in z.namelist() if n.endswith("/data.pkl") and n.count("/") == 1]
        if len(pkl) != 1:
            raise LegacyFormatError("a zip archive without exactly one <root>/data.pkl: not a torch.save file")
        root = pkl[0].rsplit("/", 1)[0]
        order = z.read(f"{root}/byteorder").decode().strip() if f"{root}/byteorder" in z.namelist() else "little"
        if order != "little":
            raise LegacyFormatError(f"byte order {order!r}: only little-endian files are read")
        storages: dict[str, _Storage] = {}
        with z.open(pkl[0]) as f:
            try:
                obj = _Unpickler(f, storages, dict(allowed), replaced).load()
            except (EOFError, pickle.UnpicklingError, ValueError, TypeError) as e:
                if isinstance(e, LegacyFormatError):
                    raise
                raise LegacyFormatError(f"cannot be parsed ({type(e).__name__}: {e})") from None
        for key, st in storages.items():
            try:
                raw = z.read(f"{root}/data/{key}")
            except KeyError:
                raise LegacyFormatError(f"storage {key} is referenced but its record is missing") from None
            _fill_storage(st, raw, key)
    return _resolve(obj)


def read_torch_data(path: str | Path, allowed: dict[str, Any] | None = None) -> tuple[Any, list[str]]:
    """Any ``torch.save`` file (zip or legacy) → (the object with its tensors, the globals replaced by
    placeholders), in placeholder mode: nothing from the file is imported or run. Raises
    :class:`LegacyFormatError` for a file in neither format or a truncated one."""
    path = Path(path)
    replaced: set[str] = set()
    if zipfile.is_zipfile(path):
        obj = _read_zip_torch(path, dict(allowed or {}), replaced)
    elif is_legacy_torch_file(path):
        obj = read_legacy_torch(path, allowed, replaced)
    else:
        raise LegacyFormatError("neither a zip-format nor a legacy torch.save file")
    return obj, sorted(replaced)
