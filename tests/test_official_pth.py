"""PyTorch .pth state_dicts without torch: reading files assembled opcode by opcode as torch
writes them, writing files torch would read, and refusing what a state_dict never holds."""

import collections
import io
import os
import pickle
import pickletools
import struct
import zipfile
import zlib

import numpy as np
import pytest

from autoavatar_jax.official.pth import load_state_dict, save_state_dict

# The fixtures below are built from pickle opcodes and zip headers by hand, so that they do not
# share a code path with save_state_dict (torch cannot be installed here).


def _global(module, name):
    return pickle.GLOBAL + f"{module}\n{name}\n".encode()


def _str(text):
    data = text.encode()
    return pickle.BINUNICODE + struct.pack("<I", len(data)) + data


def _int(value):
    return pickle.BININT + struct.pack("<i", value)


def _tuple(*items):
    return pickle.MARK + b"".join(items) + pickle.TUPLE if items else pickle.EMPTY_TUPLE


def _call(function, *args):
    return function + _tuple(*args) + pickle.REDUCE


def _dict(items, empty=pickle.EMPTY_DICT):
    return empty + (pickle.MARK + b"".join(key + value for key, value in items) + pickle.SETITEMS if items else b"")


def _ordered_dict(items):
    return _dict(items, empty=_call(_global("collections", "OrderedDict")))


def _storage(type_name, key, numel, type_op=None):
    return _tuple(_str("storage"), type_op or _global("torch", type_name), _str(key), _str("cuda:0"),
                  _int(numel)) + pickle.BINPERSID


def _tensor(storage, offset, size, stride, *metadata):
    return _call(_global("torch._utils", "_rebuild_tensor_v2"), storage, _int(offset), _tuple(*map(_int, size)),
                 _tuple(*map(_int, stride)), pickle.NEWFALSE, _ordered_dict([]), *metadata)


def _pickle(body):
    return pickle.PROTO + b"\x02" + body + pickle.STOP


def _zip(path, records):
    """A zip of stored {name: bytes} as torch's writer lays it out: each record's bytes at a
    multiple of 64, padded by an "FB" extra field in the local header only."""
    out, central = bytearray(), bytearray()
    for name, data in records.items():
        name, crc = name.encode(), zlib.crc32(data)
        padding = -(len(out) + 30 + len(name) + 4) % 64
        extra = b"FB" + struct.pack("<H", padding) + b"Z" * padding
        central += struct.pack("<IHHHHHHIIIHHHHHII", 0x02014B50, 20, 20, 0, 0, 0, 0x21, crc, len(data), len(data),
                               len(name), 0, 0, 0, 0, 0, len(out)) + name
        out += struct.pack("<IHHHHHIIIHH", 0x04034B50, 20, 0, 0, 0, 0x21, crc, len(data), len(data), len(name),
                           len(extra)) + name + extra + data
    count = len(records)
    out += central + struct.pack("<IHHHHIIH", 0x06054B50, 0, 0, count, count, len(central), len(out), 0)
    path.write_bytes(bytes(out))
    return path


def _torch_file(path, pkl, blobs, byteorder="little"):
    """A torch.save file: the archive folder named after the file's stem, as torch names it."""
    folder = path.name.split(".")[0]
    records = {f"{folder}/data.pkl": pkl}
    if byteorder is not None:
        records[f"{folder}/byteorder"] = byteorder.encode()
    records.update({f"{folder}/data/{key}": blob for key, blob in blobs.items()})
    records.update({f"{folder}/version": b"3\n", f"{folder}/.data/serialization_id": b"0123456789"})
    return _zip(path, records)


def _bfloat16_bits(values):
    return (np.asarray(values, np.float32).view(np.uint32) >> 16).astype(np.uint16)


INTEGERS = {"IntStorage": np.int32, "ShortStorage": np.int16, "CharStorage": np.int8, "ByteStorage": np.uint8}


def _state_dict_fixture(path, byteorder="little"):
    """A state_dict file with views, shared storages, a Parameter, every storage type, a 0-d
    tensor and the _metadata state; returns (path, the expected arrays)."""
    order = "<" if byteorder in ("little", None) else ">"
    weights = np.arange(6, dtype=np.float32)
    half = np.array([0.5, -1, 2, 65504], np.float16)
    bfloat16 = np.array([1.0, -2.5, 3.140625], np.float32)
    blobs = {"0": weights, "1": np.array([7], np.int64), "2": np.array([-1, 0, 2**40], np.int64),
             "3": np.array([True, False, True]), "4": half, "5": _bfloat16_bits(bfloat16),
             "6": np.array([1e-300, 2.0], np.float64)}
    blobs.update({str(7 + i): np.array([3, 1, 100], dtype) for i, dtype in enumerate(INTEGERS.values())})
    # torch memoizes a global it writes twice: the second storage of "0" fetches FloatStorage back.
    first_float = _global("torch", "FloatStorage") + pickle.BINPUT + b"\x01"
    parameter = _call(_global("torch._utils", "_rebuild_parameter"),
                      _tensor(_storage("FloatStorage", "0", 6, first_float), 0, (3, 2), (1, 3)), pickle.NEWTRUE,
                      _ordered_dict([]))
    with_state = _call(_global("torch._utils", "_rebuild_parameter_with_state"),
                       _tensor(_storage("DoubleStorage", "6", 2), 0, (2,), (1,)), pickle.NEWFALSE,
                       _ordered_dict([]), pickle.EMPTY_DICT)
    items = [
        (_str("layer.weight"), parameter),
        (_str("layer.bias"), _tensor(_storage("", "0", 6, pickle.BINGET + b"\x01"), 4, (2,), (1,))),
        (_str("steps"), _tensor(_storage("LongStorage", "1", 1), 0, (), ())),
        (_str("index"), _tensor(_storage("LongStorage", "2", 3), 0, (3,), (1,), pickle.EMPTY_DICT)),
        (_str("mask"), _tensor(_storage("BoolStorage", "3", 3), 0, (3,), (1,))),
        (_str("half"), _tensor(_storage("HalfStorage", "4", 4), 0, (2, 2), (2, 1))),
        (_str("bfloat16"), _tensor(_storage("BFloat16Storage", "5", 3), 0, (3,), (1,))),
        (_str("scale"), with_state),
        *((_str(name), _tensor(_storage(name, str(7 + i), 3), 0, (3,), (1,))) for i, name in enumerate(INTEGERS)),
    ]
    metadata = _dict([(_str("_metadata"), _ordered_dict([(_str(""), _dict([(_str("version"), _int(1))])),
                                                          (_str("layer"), _dict([(_str("version"), _int(1))]))]))])
    pkl = _pickle(_ordered_dict(items) + metadata + pickle.BUILD)
    blobs = {key: array.astype(array.dtype.newbyteorder(order)).tobytes() for key, array in blobs.items()}
    expected = {"layer.weight": weights.reshape(2, 3).T, "layer.bias": weights[4:], "steps": np.array(7, np.int64),
                "index": np.array([-1, 0, 2**40], np.int64), "mask": np.array([True, False, True]),
                "half": half.reshape(2, 2), "bfloat16": bfloat16, "scale": np.array([1e-300, 2.0]),
                **{name: np.array([3, 1, 100], dtype) for name, dtype in INTEGERS.items()}}
    return _torch_file(path, pkl, blobs, byteorder), expected


def _assert_same(state, expected):
    assert list(state) == list(expected)
    for key, array in expected.items():
        assert state[key].dtype == array.dtype, key
        assert state[key].shape == array.shape, key
        assert np.array_equal(state[key], array), key
        assert state[key].flags.c_contiguous and state[key].flags.writeable, key


@pytest.mark.parametrize("byteorder", [None, "little", "big"])
def test_reads_what_torch_writes(tmp_path, byteorder):
    """None: torch 1.x, which wrote no byteorder record; big: a big-endian machine's file."""
    path, expected = _state_dict_fixture(tmp_path / "dyn_net.pth", byteorder)
    state = load_state_dict(path)
    _assert_same(state, expected)
    assert not np.shares_memory(state["layer.weight"], state["layer.bias"])


def test_round_trip(tmp_path):
    arrays = {"a.weight": np.random.default_rng(0).normal(size=(2, 3)).astype(np.float32),
              "big_endian": np.arange(4, dtype=">f8"), "half": np.array([[0.5, -1], [2, 3]], np.float16),
              "step": np.array(5, np.int64), "mask": np.array([True, False]), "empty": np.zeros((0, 3), np.float32),
              "transposed": np.arange(6, dtype=np.float32).reshape(2, 3).T, "listed": [1.5, 2.5],
              **{name: np.array([3, 1, 100], dtype) for name, dtype in INTEGERS.items()}}
    path = tmp_path / "out.pth"
    save_state_dict(arrays, path)
    save_state_dict(arrays, path)  # over an existing file
    assert os.listdir(tmp_path) == ["out.pth"]
    native = [np.asarray(value) for value in arrays.values()]
    expected = {key: array.astype(array.dtype.newbyteorder("=")) for key, array in zip(arrays, native)}
    _assert_same(load_state_dict(path), expected)


ALLOWED = {"collections OrderedDict", "torch._utils _rebuild_tensor_v2", "torch FloatStorage", "torch LongStorage",
           "torch BoolStorage", "torch HalfStorage"}


class _Recorder(pickle.Unpickler):
    """Reads a data.pkl into plain records of its calls and persistent ids, resolving nothing."""

    def find_class(self, module, name):
        if (module, name) == ("collections", "OrderedDict"):
            return collections.OrderedDict
        return (lambda *args: (f"{module}.{name}", args)) if name.startswith("_rebuild") else f"{module}.{name}"

    def persistent_load(self, pid):
        return "pid", pid


def test_writes_what_torch_reads(tmp_path):
    path = tmp_path / "out.pth"
    save_state_dict({"w": np.arange(6, dtype=np.float32).reshape(2, 3), "b": np.zeros(3, np.float32),
                     "n": np.array(2, np.int64), "m": np.zeros((2, 0, 2), bool), "h": np.ones(1, np.float16)}, path)
    with zipfile.ZipFile(path) as archive:
        names = archive.namelist()
        assert names == ["archive/data.pkl", "archive/byteorder", *(f"archive/data/{i}" for i in range(5)),
                         "archive/version"]
        assert all(info.compress_type == zipfile.ZIP_STORED for info in archive.infolist())
        assert archive.read("archive/version") == b"3\n" and archive.read("archive/byteorder") == b"little"
        assert archive.read("archive/data/0") == np.arange(6, dtype="<f4").tobytes()
        pkl = archive.read("archive/data.pkl")
        offsets = [info.header_offset for info in archive.infolist()]
    raw = path.read_bytes()
    for offset in offsets:  # each record's bytes start at a multiple of 64, as torch writes them
        name_length, extra_length = struct.unpack("<HH", raw[offset + 26:offset + 30])
        assert (offset + 30 + name_length + extra_length) % 64 == 0
    ops = list(pickletools.genops(pkl))
    assert ops[0][0].name == "PROTO" and ops[0][1] == 2
    assert {arg for op, arg, _ in ops if op.name in ("GLOBAL", "STACK_GLOBAL")} == ALLOWED
    hooks = collections.OrderedDict()
    assert _Recorder(io.BytesIO(pkl)).load() == collections.OrderedDict([
        ("w", ("torch._utils._rebuild_tensor_v2",
               (("pid", ("storage", "torch.FloatStorage", "0", "cpu", 6)), 0, (2, 3), (3, 1), False, hooks))),
        ("b", ("torch._utils._rebuild_tensor_v2",
               (("pid", ("storage", "torch.FloatStorage", "1", "cpu", 3)), 0, (3,), (1,), False, hooks))),
        ("n", ("torch._utils._rebuild_tensor_v2",
               (("pid", ("storage", "torch.LongStorage", "2", "cpu", 1)), 0, (), (), False, hooks))),
        ("m", ("torch._utils._rebuild_tensor_v2",
               (("pid", ("storage", "torch.BoolStorage", "3", "cpu", 0)), 0, (2, 0, 2), (2, 2, 1), False, hooks))),
        ("h", ("torch._utils._rebuild_tensor_v2",
               (("pid", ("storage", "torch.HalfStorage", "4", "cpu", 1)), 0, (1,), (1,), False, hooks))),
    ])


@pytest.mark.parametrize("value, message", [
    (np.zeros(2, np.complex64), "'bad' has dtype complex64"),
    (np.zeros(2, np.uint16), "'bad' has dtype uint16"),
    (np.array([None]), "'bad' has dtype object"),
])
def test_writer_refuses_other_dtypes(tmp_path, value, message):
    with pytest.raises(ValueError, match=message):
        save_state_dict({"good": np.zeros(2, np.float32), "bad": value}, tmp_path / "out.pth")
    with pytest.raises(ValueError, match="names must be strings"):
        save_state_dict({1: np.zeros(2, np.float32)}, tmp_path / "out.pth")
    assert os.listdir(tmp_path) == []


def _one_tensor(storage_type="FloatStorage", size=(3,), stride=(1,), offset=0, numel=3):
    return _pickle(_ordered_dict([(_str("w"), _tensor(_storage(storage_type, "0", numel), offset, size, stride))]))


@pytest.mark.parametrize("module, name, argument", [
    ("posix", "system", "touch {marker}"), ("os", "system", "touch {marker}"),
    ("builtins", "eval", "open({marker!r}, 'w')"), ("builtins", "exec", "open({marker!r}, 'w')"),
    ("numpy.core.multiarray", "_reconstruct", "{marker}"), ("torch.optim.adam", "Adam", "{marker}"),
    ("torch._utils", "_rebuild_tensor_v3", "{marker}"),
])
def test_refuses_other_globals(tmp_path, module, name, argument):
    marker = str(tmp_path / "executed")
    pkl = _pickle(_ordered_dict([(_str("w"), _call(_global(module, name), _str(argument.format(marker=marker))))]))
    path = _torch_file(tmp_path / "evil.pth", pkl, {})
    with pytest.raises(ValueError, match=f"evil.pth: refusing to load {module}.{name}: a state_dict holds tensors"):
        load_state_dict(path)
    assert not os.path.exists(marker)


@pytest.mark.parametrize("storage_type", ["UntypedStorage", "ComplexFloatStorage"])
def test_refuses_other_storages(tmp_path, storage_type):
    path = _torch_file(tmp_path / "x.pth", _one_tensor(storage_type), {"0": bytes(24)})
    with pytest.raises(ValueError, match=f"x.pth: unsupported storage type torch.{storage_type}: only torch.Float"):
        load_state_dict(path)


TENSOR = _tensor(_storage("FloatStorage", "0", 3), 0, (3,), (1,))


@pytest.mark.parametrize("body, held", [
    (_dict([(_str("state_dict"), _ordered_dict([(_str("w"), TENSOR)])), (_str("epoch"), _int(1))]),
     "a dict of 'state_dict' \\(OrderedDict\\), 'epoch' \\(int\\),"),
    (_ordered_dict([(_str("w"), TENSOR), (_str("step"), _int(3))]), "a dict of 'w' \\(tensor\\), 'step' \\(int\\),"),
    (TENSOR, "a tensor,"),
], ids=["checkpoint", "number", "tensor"])
def test_refuses_what_is_not_a_state_dict(tmp_path, body, held):
    path = _torch_file(tmp_path / "checkpoint.pth", _pickle(body), {"0": bytes(12)})
    expected = f"checkpoint.pth holds {held} not a state_dict: a state_dict \\(a flat mapping of names to tensors\\)"
    with pytest.raises(ValueError, match=expected):
        load_state_dict(path)


@pytest.mark.parametrize("pkl, blobs, message", [
    (_one_tensor(), {"0": bytes(11)}, "the storage x/data/0 holds 11 bytes, fewer than its 3 elements of 4 bytes"),
    (_one_tensor(), {}, "the storage x/data/0 is missing"),
    (_one_tensor(size=(4,)), {"0": bytes(12)},
     "a tensor of size \\(4,\\), stride \\(1,\\), offset 0 reaches element 3 of a storage of 3 elements"),
    (_one_tensor(size=(2,), offset=2), {"0": bytes(12)}, "a tensor .* offset 2 reaches element 3 of a storage of 3"),
    (_one_tensor(size=(2, 2), stride=(3, 1), numel=4), {"0": bytes(16)},
     "a tensor .* reaches element 4 of a storage of 4"),
    (_one_tensor(size=(2,), stride=(1, 1)), {"0": bytes(12)},
     "a tensor has the malformed size \\(2,\\), stride \\(1, 1\\)"),
    (_pickle(_ordered_dict([(_str("w"), _tensor(_int(5), 0, (1,), (1,)))])), {},
     "a tensor's storage must be a persistent storage id, got a int"),
], ids=["cut-short", "missing", "too-long", "offset", "stride", "rank", "not-a-storage"])
def test_refuses_damaged_storages(tmp_path, pkl, blobs, message):
    path = _torch_file(tmp_path / "x.pth", pkl, blobs)
    with pytest.raises(ValueError, match=f"x.pth: {message}"):
        load_state_dict(path)


def test_refuses_what_is_not_a_torch_zip(tmp_path):
    legacy = tmp_path / "legacy.pth"
    legacy.write_bytes(pickle.PROTO + b"\x02\x8a\x0al\xfc\x9cF\xf9 j\xa8P\x19." + bytes(64))
    with pytest.raises(ValueError, match="legacy.pth is not a zip archive.*legacy format of torch < 1.6"):
        load_state_dict(legacy)
    no_pickle = _zip(tmp_path / "other.pth", {"other/version": b"3\n"})
    with pytest.raises(ValueError, match="other.pth is a zip archive without a <folder>/data.pkl"):
        load_state_dict(no_pickle)
    with pytest.raises(FileNotFoundError, match="missing.pth"):
        load_state_dict(tmp_path / "missing.pth")
