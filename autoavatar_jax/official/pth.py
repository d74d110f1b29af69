"""PyTorch `.pth` state_dicts without torch: what `torch.save(module.state_dict(), path)` writes.

torch >= 1.6 writes a zip archive whose entries all sit under one folder (the file's stem when
torch was given a path, `archive` when it was given a buffer; torch.load takes the first entry's):
`data.pkl`, a protocol-2 pickle of the state_dict; `data/<key>`, the raw bytes of each storage;
`version` ("3\\n"); from newer torch on also `byteorder` ("little" or "big"; torch.load reads
older files as little-endian) and `.data/serialization_id`, which nothing here needs. In the
pickle a tensor is `torch._utils._rebuild_tensor_v2(storage, offset, size, stride, requires_grad,
hooks[, metadata])`, offset and strides in elements, and its storage is the persistent id
`('storage', torch.FloatStorage, key, location, numel)`; the location ('cpu', 'cuda:0') is
ignored. torch writes each record's bytes at a multiple of 64 (padding in a zip extra field
"FB") so that `torch.load(mmap=True)` can map them; `save_state_dict` does the same.

A pickle may run any code, so the reader resolves only `collections.OrderedDict`, the
rebuild calls of tensors and parameters and the typed storages below. Refused: everything else,
including torch's untyped storages and `_rebuild_tensor_v3` (the dtypes without a typed storage,
such as uint16 or float8).
"""

from __future__ import annotations

import collections
import io
import math
import operator
import os
import pickle
import struct
import zipfile

import numpy as np

from autoavatar_jax.files import atomic_path

_ALIGNMENT = 64


class _StorageType:
    """Stands for torch.<name> (torch.FloatStorage, ...): the element type of a storage's bytes."""

    def __init__(self, name: str, dtype):
        self.name, self.dtype = name, np.dtype(dtype)


# bfloat16 is read as its 16 bits and widened to float32 (numpy has no bfloat16).
_STORAGE_TYPES = {name: _StorageType(name, dtype) for name, dtype in [
    ("FloatStorage", np.float32), ("DoubleStorage", np.float64), ("HalfStorage", np.float16),
    ("BFloat16Storage", np.uint16), ("LongStorage", np.int64), ("IntStorage", np.int32),
    ("ShortStorage", np.int16), ("CharStorage", np.int8), ("ByteStorage", np.uint8), ("BoolStorage", np.bool_)]}
_WRITTEN_TYPES = {t.dtype.newbyteorder("<").str: t for t in _STORAGE_TYPES.values() if t.name != "BFloat16Storage"}


def _rebuild_tensor_v2(storage, storage_offset, size, stride, requires_grad, backward_hooks, metadata=None):
    if not isinstance(storage, np.ndarray):
        raise TypeError(f"a tensor's storage must be a persistent storage id, got a {type(storage).__name__}")
    offset = operator.index(storage_offset)
    size, stride = tuple(map(operator.index, size)), tuple(map(operator.index, stride))
    if len(size) != len(stride) or min((offset, *size, *stride), default=0) < 0:
        raise ValueError(f"a tensor has the malformed size {size}, stride {stride}, offset {offset}")
    if 0 in size:
        return np.zeros(size, storage.dtype)
    last = offset + sum((n - 1) * s for n, s in zip(size, stride))
    if last >= len(storage):
        raise ValueError(f"a tensor of size {size}, stride {stride}, offset {offset} reaches element {last} "
                         f"of a storage of {len(storage)} elements")
    view = np.lib.stride_tricks.as_strided(storage[offset:], size, [s * storage.itemsize for s in stride],
                                           writeable=False)
    return np.array(view, order="C")


def _rebuild_parameter(data, requires_grad, backward_hooks):
    return data


def _rebuild_parameter_with_state(data, requires_grad, backward_hooks, state):
    return data


_GLOBALS = {
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor_v2,
    ("torch._utils", "_rebuild_parameter"): _rebuild_parameter,
    ("torch._utils", "_rebuild_parameter_with_state"): _rebuild_parameter_with_state,
    **{("torch", name): storage_type for name, storage_type in _STORAGE_TYPES.items()},
}
_TORCH_NAMES = {id(value): key for key, value in _GLOBALS.items()}


class _Unpickler(pickle.Unpickler):
    """Reads data.pkl into {name: array}, the storages from the archive's data/<key>."""

    def __init__(self, archive: zipfile.ZipFile, prefix: str, byteorder: str):
        super().__init__(io.BytesIO(archive.read(prefix + "data.pkl")))
        self.archive, self.prefix, self.byteorder, self.storages = archive, prefix, byteorder, {}

    def find_class(self, module, name):
        if (module, name) in _GLOBALS:
            return _GLOBALS[module, name]
        if module.split(".")[0] == "torch" and name.endswith("Storage"):
            raise pickle.UnpicklingError(f"unsupported storage type {module}.{name}: only torch."
                                         f"{', torch.'.join(_STORAGE_TYPES)} are read")
        raise pickle.UnpicklingError(f"refusing to load {module}.{name}: a state_dict holds tensors and plain "
                                     "containers only")

    def persistent_load(self, pid):
        if not (isinstance(pid, tuple) and len(pid) == 5 and pid[0] == "storage"
                and isinstance(pid[1], _StorageType)):
            raise pickle.UnpicklingError(f"unexpected persistent id {pid!r}: torch writes ('storage', a storage "
                                         "type, key, location, numel)")
        _, storage_type, key, _, numel = pid
        if key not in self.storages:
            self.storages[key] = self._read_storage(storage_type, str(key), operator.index(numel))
        return self.storages[key]

    def _read_storage(self, storage_type: _StorageType, key: str, numel: int) -> np.ndarray:
        name = f"{self.prefix}data/{key}"
        try:
            blob = self.archive.read(name)
        except KeyError:
            raise ValueError(f"the storage {name} is missing") from None
        if len(blob) < numel * storage_type.dtype.itemsize:
            raise ValueError(f"the storage {name} holds {len(blob)} bytes, fewer than its {numel} elements of "
                             f"{storage_type.dtype.itemsize} bytes; the file was cut short or damaged")
        array = np.frombuffer(blob, storage_type.dtype.newbyteorder(self.byteorder), numel)
        array = array.astype(storage_type.dtype, copy=False)
        if storage_type.name == "BFloat16Storage":
            array = (array.astype(np.uint32) << 16).view(np.float32)
        return array


def _describe(value) -> str:
    return "tensor" if isinstance(value, np.ndarray) else type(value).__name__


def load_state_dict(path) -> dict[str, np.ndarray]:
    """The state_dict in the torch.save zip file `path`: {name: array}, in the file's order, each a
    C-contiguous copy of the tensor's dtype (float32, float64, float16, int64, int32, int16, int8,
    uint8 or bool; bfloat16 becomes float32), parameters as plain arrays. Raises
    FileNotFoundError for a missing file and ValueError naming the file when it is not a zip
    (torch < 1.6's legacy format included), lacks data.pkl or a storage, holds a storage cut short,
    a tensor outside its storage, a global other than torch's tensor and storage ones, or
    anything but a flat mapping of names to tensors (a checkpoint {"state_dict": ..., "epoch": ...})."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"PyTorch checkpoint not found: {path}")
    try:
        archive = zipfile.ZipFile(path)
    except zipfile.BadZipFile:
        raise ValueError(f"{path} is not a zip archive: not a torch.save file, or one in the legacy format of torch "
                         "< 1.6, which is not supported; re-save it with a newer torch "
                         "(torch.save(torch.load(path), path))") from None
    with archive:
        names = archive.namelist()
        prefix = names[0].split("/")[0] + "/" if names and "/" in names[0] else ""
        if not prefix or prefix + "data.pkl" not in names:
            raise ValueError(f"{path} is a zip archive without a <folder>/data.pkl: not a torch.save file")
        try:
            byteorder = archive.read(prefix + "byteorder").decode() if prefix + "byteorder" in names else "little"
            if byteorder not in ("little", "big"):
                raise ValueError(f"unknown byte order {byteorder!r} in {prefix}byteorder")
            state = _Unpickler(archive, prefix, "<" if byteorder == "little" else ">").load()
        except (pickle.UnpicklingError, zipfile.BadZipFile, EOFError, ValueError, TypeError, IndexError, KeyError,
                AttributeError, UnicodeDecodeError) as error:
            raise ValueError(f"{path}: {error}") from error
    if isinstance(state, dict) and all(isinstance(k, str) and isinstance(v, np.ndarray) for k, v in state.items()):
        return dict(state)
    if isinstance(state, dict):
        held = ", ".join(f"{key!r} ({_describe(value)})" for key, value in list(state.items())[:10])
        held = f"a dict of {held}" + (f" and {len(state) - 10} more" if len(state) > 10 else "")
    else:
        held = f"a {_describe(state)}"
    raise ValueError(f"{path} holds {held}, not a state_dict: a state_dict (a flat mapping of names to tensors) "
                     "is expected; save the weights alone, e.g. torch.save(checkpoint['state_dict'], path)")


class _StorageId(tuple):
    """('storage', storage type, key, location, numel): pickled as a persistent id."""


class _Pickler(pickle._Pickler):
    """Pickles {name: array} as torch.save pickles a state_dict; the collected storage bytes are
    `blobs`. The pure-Python pickler, because the C one cannot write a global without importing it."""

    def __init__(self, file):
        super().__init__(file, protocol=2)
        self.blobs = []

    def persistent_id(self, obj):
        return tuple(obj) if isinstance(obj, _StorageId) else None

    def reducer_override(self, obj):
        if id(obj) in _TORCH_NAMES:
            return _TORCH_NAMES[id(obj)][1]  # a name: the pickler hands the object to save_global
        if not isinstance(obj, np.ndarray):
            return NotImplemented
        storage_type = _WRITTEN_TYPES[obj.dtype.newbyteorder("<").str]
        storage = _StorageId(("storage", storage_type, str(len(self.blobs)), "cpu", obj.size))
        self.blobs.append(np.ascontiguousarray(obj, storage_type.dtype.newbyteorder("<")).tobytes())
        # torch's contiguous strides, which count a dimension of size 0 as 1.
        stride = tuple(math.prod(max(n, 1) for n in obj.shape[i + 1:]) for i in range(obj.ndim))
        return _rebuild_tensor_v2, (storage, 0, obj.shape, stride, False, collections.OrderedDict())

    def save_global(self, obj, name=None):
        # The base class would check the name by importing torch.
        module, name = _TORCH_NAMES[id(obj)]
        self.write(pickle.GLOBAL + f"{module}\n{name}\n".encode())
        self.memoize(obj)


def _write_record(archive: zipfile.ZipFile, file, name: str, data: bytes) -> None:
    # The padding goes in torch's "FB" extra field of the local header (30 bytes, then the name).
    padding = -(file.tell() + 30 + len(name) + 4) % _ALIGNMENT
    info = zipfile.ZipInfo(name)
    info.extra = b"FB" + struct.pack("<H", padding) + b"Z" * padding
    archive.writestr(info, data)


def save_state_dict(state_dict: dict[str, np.ndarray], path) -> None:
    """Writes {name: array} (any array-likes of the dtypes `load_state_dict` returns, bfloat16
    aside) to `path` as torch.save writes a state_dict, which `torch.load` (weights_only too) and
    `load_state_dict` read back; atomically, uncompressed, under the folder `archive/` (the stem
    of the temporary file would be wrong). Raises ValueError, before writing anything, for a
    name that is not a string or a dtype torch has no typed storage for."""
    arrays = {}
    for key, value in state_dict.items():
        array = np.asarray(value)
        if not isinstance(key, str):
            raise ValueError(f"state_dict names must be strings, got {key!r}")
        if array.dtype.newbyteorder("<").str not in _WRITTEN_TYPES:
            raise ValueError(f"{key!r} has dtype {array.dtype}, which has no torch storage here; supported: "
                             f"{', '.join(str(t.dtype) for t in _WRITTEN_TYPES.values())}")
        arrays[key] = array
    buffer = io.BytesIO()
    pickler = _Pickler(buffer)
    pickler.dump(collections.OrderedDict(arrays))
    records = [("data.pkl", buffer.getvalue()), ("byteorder", b"little"),
               *((f"data/{key}", blob) for key, blob in enumerate(pickler.blobs)), ("version", b"3\n")]
    with atomic_path(path) as tmp, open(tmp, "wb") as file, zipfile.ZipFile(file, "w") as archive:
        for name, data in records:
            _write_record(archive, file, f"archive/{name}", data)
