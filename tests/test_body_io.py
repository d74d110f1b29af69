"""Loading and saving SMPL-format body models: official chumpy pickles, plain pickles, npz."""

import importlib.util
import pickle
import pickletools
import re
import struct
import sys
import types
import warnings

import jax
import numpy as np
import pytest
import scipy.sparse
import trimesh

from autoavatar_jax.body.io import bake_betas, load_body_model, save_body_model
from autoavatar_jax.body.model import SMPL_PARENTS, lbs

from helpers import jit_once

NUM_JOINTS = len(SMPL_PARENTS)
NUM_VERTICES = 40
NUM_BETAS = 10
ROOT_SENTINELS = {
    "uint32": np.array(4294967295, np.uint32),
    "int64_4294967295": np.array(4294967295, np.int64),
    "int64_minus_one": np.array(-1, np.int64),
}


def smpl_file_arrays(seed, root_sentinel=ROOT_SENTINELS["int64_4294967295"]):
    """Float64 arrays as the SMPL files store them, J_regressor dense (J,N)."""
    rng = np.random.default_rng(seed)
    regressor = rng.uniform(size=(NUM_JOINTS, NUM_VERTICES)) ** 4
    weights = rng.uniform(size=(NUM_VERTICES, NUM_JOINTS))
    kintree = np.stack([np.array(SMPL_PARENTS), np.arange(NUM_JOINTS)]).astype(root_sentinel.dtype)
    kintree[0, 0] = root_sentinel
    return {
        "v_template": rng.normal(scale=0.5, size=(NUM_VERTICES, 3)),
        "shapedirs": rng.normal(scale=0.02, size=(NUM_VERTICES, 3, NUM_BETAS)),
        "posedirs": rng.normal(scale=0.005, size=(NUM_VERTICES, 3, 9 * (NUM_JOINTS - 1))),
        "J_regressor": regressor / regressor.sum(axis=1, keepdims=True),
        "weights": weights / weights.sum(axis=1, keepdims=True),
        "kintree_table": kintree,
        "f": rng.integers(0, NUM_VERTICES, size=(60, 3)).astype(np.uint32),
    }


def assert_model_holds(model, arrays):
    """The loaded model holds exactly the file's arrays (after the documented float32 cast)."""
    expected = {
        "v_template": arrays["v_template"],
        "shapedirs": arrays["shapedirs"],
        "posedirs": arrays["posedirs"],
        "J_regressor": arrays["J_regressor"],
        "lbs_weights": arrays["weights"],
    }
    for field, array in expected.items():
        got = np.asarray(getattr(model, field))
        assert got.dtype == np.float32, field
        np.testing.assert_array_equal(got, np.asarray(array).astype(np.float32), err_msg=field)
    np.testing.assert_array_equal(np.asarray(model.faces), arrays["f"].astype(np.int32))
    assert model.faces.dtype == np.int32
    assert model.parents == SMPL_PARENTS


def _write_npz(path, arrays):
    np.savez(path, **arrays)
    return path


# --- Python 2 pickles of the official files, written without chumpy ------------------------


class _Python2Pickler(pickle._Pickler):
    """Writes what Python 2 wrote for the SMPL files: str as byte strings (opcodes U and T),
    and numpy's and scipy's module paths of that time. Protocol 2 and fix_imports already
    turn builtins into __builtin__ and copyreg into copy_reg."""

    _OLD_MODULES = {
        "numpy._core.multiarray": "numpy.core.multiarray",
        "scipy.sparse._csc": "scipy.sparse.csc",
    }
    dispatch = dict(pickle._Pickler.dispatch)

    def _save_byte_string(self, obj):
        data = obj.encode("latin1") if isinstance(obj, str) else obj
        if len(data) < 256:
            self.write(pickle.SHORT_BINSTRING + bytes([len(data)]) + data)
        else:
            self.write(pickle.BINSTRING + struct.pack("<i", len(data)) + data)
        self.memoize(obj)

    dispatch[str] = _save_byte_string
    dispatch[bytes] = _save_byte_string

    def save_global(self, obj, name=None):
        module = getattr(obj, "__module__", None)
        if module not in self._OLD_MODULES:
            return super().save_global(obj, name)
        name = name or obj.__qualname__
        self.write(pickle.GLOBAL + f"{self._OLD_MODULES[module]}\n{name}\n".encode())
        self.memoize(obj)


def _fake_chumpy():
    """Modules chumpy and chumpy.ch with a Ch class, enough for pickle to name the class."""
    chumpy = types.ModuleType("chumpy")
    ch = types.ModuleType("chumpy.ch")

    class Ch:
        pass

    Ch.__module__, Ch.__qualname__ = "chumpy.ch", "Ch"
    ch.Ch, chumpy.ch, chumpy.Ch = Ch, ch, Ch
    return {"chumpy": chumpy, "chumpy.ch": ch}, Ch


def _ch(cls, state):
    obj = object.__new__(cls)
    obj.__dict__.update(state)
    return obj


def _ch_state(array):
    """The attribute dict of a pickled chumpy array: the array under 'x' plus bookkeeping."""
    return {"x": array, "_dirty_vars": set(), "_itr": None, "_status": "undefined", "_cache": {}}


def write_official_pickle(
    path, arrays, chumpy_keys=("v_template", "shapedirs", "posedirs"), states=None
):
    """Writes `arrays` as the official SMPL .pkl: chumpy arrays, a sparse J_regressor and the
    ignorable extras, in a Python 2 protocol 2 pickle. `states` overrides the pickled chumpy
    attribute dict of some keys. chumpy is faked only while pickling."""
    modules, ch_class = _fake_chumpy()
    sys.modules.update(modules)
    try:
        content = dict(arrays)
        for key in chumpy_keys:
            content[key] = _ch(ch_class, _ch_state(arrays[key]))
        for key, state in (states or {}).items():
            content[key] = _ch(ch_class, state)
        if "J_regressor" in arrays:
            content["J_regressor"] = scipy.sparse.csc_matrix(arrays["J_regressor"])
        content.update(
            J=_ch(ch_class, _ch_state(arrays["v_template"][:NUM_JOINTS])),
            bs_style="lbs",
            bs_type="lrotmin",
            vert_sym_idxs=np.arange(NUM_VERTICES)[::-1].copy(),
        )
        with open(path, "wb") as f:
            _Python2Pickler(f, protocol=2).dump(content)
    finally:
        for name in modules:
            del sys.modules[name]


@pytest.mark.parametrize("root", ROOT_SENTINELS)
def test_official_smpl_pickle_loads_without_chumpy(tmp_path, root):
    arrays = smpl_file_arrays(0, ROOT_SENTINELS[root])
    path = tmp_path / "basicModel_neutral_lbs_10_207_0_v1.0.0.pkl"
    write_official_pickle(path, arrays)
    raw = path.read_bytes()
    assert b"cchumpy.ch\nCh\n" in raw
    assert b"cscipy.sparse.csc\ncsc_matrix\n" in raw
    assert b"cnumpy.core.multiarray\n_reconstruct\n" in raw and b"numpy._core" not in raw
    opcodes = {opcode.name for opcode, _, _ in pickletools.genops(raw)}
    assert "SHORT_BINSTRING" in opcodes and "BINSTRING" in opcodes
    assert not opcodes & {"SHORT_BINUNICODE", "BINUNICODE", "SHORT_BINBYTES", "BINBYTES"}

    assert "chumpy" not in sys.modules and importlib.util.find_spec("chumpy") is None
    with pytest.raises(ModuleNotFoundError, match="chumpy"):
        pickle.loads(raw, encoding="latin1")
    with warnings.catch_warnings():
        # Resolving csc_matrix through the deprecated scipy.sparse.csc module would warn.
        warnings.simplefilter("error")
        model = load_body_model(path)
    assert "chumpy" not in sys.modules
    assert_model_holds(model, arrays)


def test_chumpy_object_without_an_array_is_reported(tmp_path):
    arrays = smpl_file_arrays(1)
    path = tmp_path / "model.pkl"
    # A chumpy expression (rather than a plain Ch) stores its operands, not an array.
    expression = {"a": _ch_state(arrays["posedirs"]), "_dirty_vars": set()}
    write_official_pickle(path, arrays, chumpy_keys=(), states={"posedirs": expression})
    with pytest.raises(ValueError, match=r"model\.pkl: 'posedirs' is a chumpy chumpy\.ch\.Ch"):
        load_body_model(path)


def test_plain_array_pickle(tmp_path):
    arrays = smpl_file_arrays(2)
    path = tmp_path / "model.pkl"
    with open(path, "wb") as f:
        pickle.dump(arrays, f)
    assert_model_holds(load_body_model(path), arrays)


def test_pickle_without_shapedirs_has_no_shape_space(tmp_path):
    arrays = smpl_file_arrays(3)
    del arrays["shapedirs"]
    path = tmp_path / "model.pkl"
    with open(path, "wb") as f:
        pickle.dump(arrays, f)
    model = load_body_model(path)
    assert model.shapedirs.shape == (NUM_VERTICES, 3, 0)
    np.testing.assert_array_equal(model.v_template, arrays["v_template"].astype(np.float32))


def test_npz(tmp_path):
    arrays = smpl_file_arrays(4, ROOT_SENTINELS["uint32"])
    path = tmp_path / "SMPL_NEUTRAL.npz"
    # smplx's npz files also hold pickled dicts, which must not be needed to read the arrays.
    np.savez(path, **arrays, joint2num=np.array({"pelvis": 0}, dtype=object))
    assert_model_holds(load_body_model(str(path)), arrays)


def test_save_then_load_is_bit_exact(tmp_path):
    source = tmp_path / "model.pkl"
    write_official_pickle(source, smpl_file_arrays(5))
    model = load_body_model(source)
    path = tmp_path / "saved.npz"
    save_body_model(model, path)
    with np.load(path) as saved:
        assert saved["kintree_table"].dtype == np.int64
        np.testing.assert_array_equal(saved["kintree_table"][0], SMPL_PARENTS)
    again = load_body_model(path)
    assert again.parents == model.parents
    for a, b in zip(jax.tree_util.tree_leaves(model), jax.tree_util.tree_leaves(again)):
        assert a.dtype == b.dtype and a.shape == b.shape
        np.testing.assert_array_equal(a, b)


def test_save_needs_an_npz_path(tmp_path):
    model = load_body_model(_write_npz(tmp_path / "model.npz", smpl_file_arrays(6)))
    with pytest.raises(ValueError, match=r"\.npz"):
        save_body_model(model, tmp_path / "model.pkl")


def test_v_template_override_from_array_and_mesh_file(tmp_path):
    arrays = smpl_file_arrays(7)
    path = _write_npz(tmp_path / "model.npz", arrays)
    subject = np.random.default_rng(8).normal(size=(NUM_VERTICES, 3)).astype(np.float32)
    from_array = load_body_model(path, v_template=subject)
    np.testing.assert_array_equal(from_array.v_template, subject)
    np.testing.assert_array_equal(from_array.posedirs, arrays["posedirs"].astype(np.float32))

    mesh_path = tmp_path / "subject.ply"
    trimesh.Trimesh(subject, arrays["f"], process=False).export(mesh_path)
    from_mesh = load_body_model(path, v_template=mesh_path)
    np.testing.assert_array_equal(from_mesh.v_template, subject)


def test_bake_betas_gives_the_shaped_body(tmp_path):
    arrays = smpl_file_arrays(9)
    model = load_body_model(_write_npz(tmp_path / "model.npz", arrays))
    rng = np.random.default_rng(10)
    betas = rng.normal(size=NUM_BETAS).astype(np.float32)
    baked = bake_betas(model, betas)
    expected_template = arrays["v_template"] + arrays["shapedirs"] @ betas.astype(np.float64)
    np.testing.assert_allclose(baked.v_template, expected_template, atol=1e-6)
    np.testing.assert_array_equal(baked.shapedirs, model.shapedirs)
    poses = rng.normal(scale=0.5, size=(2, 75)).astype(np.float32)
    lbs_jit = jit_once(lbs)
    for a, b in zip(lbs_jit(baked, poses, None), lbs_jit(model, poses, betas)):
        np.testing.assert_allclose(a, b, atol=1e-6)
    with pytest.raises(ValueError, match=r"\(B',\)"):
        bake_betas(model, np.zeros((2, NUM_BETAS)))


# --- errors -------------------------------------------------------------------------------


def test_missing_file(tmp_path):
    path = tmp_path / "nowhere" / "SMPL_MALE.pkl"
    with pytest.raises(FileNotFoundError, match=re.escape(str(path))):
        load_body_model(path)


def test_unknown_extension(tmp_path):
    path = tmp_path / "model.obj"
    path.write_text("v 0 0 0\n")
    with pytest.raises(ValueError, match=r"model\.obj.*'\.obj'.*\.pkl, \.npz"):
        load_body_model(path)


@pytest.mark.parametrize("missing", ["weights", "kintree_table", "J_regressor"])
@pytest.mark.parametrize("suffix", [".pkl", ".npz"])
def test_missing_field(tmp_path, missing, suffix):
    arrays = smpl_file_arrays(11)
    del arrays[missing]
    path = tmp_path / f"model{suffix}"
    if suffix == ".pkl":
        write_official_pickle(path, arrays)
    else:
        _write_npz(path, arrays)
    with pytest.raises(ValueError, match=rf"{re.escape(str(path))}: missing .*\b{missing}\b"):
        load_body_model(path)


def test_wrong_weights_shape(tmp_path):
    arrays = smpl_file_arrays(12)
    arrays["weights"] = arrays["weights"][:, :-1]
    path = _write_npz(tmp_path / "model.npz", arrays)
    with pytest.raises(
        ValueError, match=rf"{re.escape(str(path))}: lbs_weights must have shape \(40,24\)"
    ):
        load_body_model(path)


def test_wrong_override_vertex_count(tmp_path):
    arrays = smpl_file_arrays(13)
    path = _write_npz(tmp_path / "model.npz", arrays)
    with pytest.raises(ValueError, match=r"39 vertices .*model\.npz has 40"):
        load_body_model(path, v_template=np.zeros((39, 3)))
    mesh_path = tmp_path / "small.ply"
    trimesh.creation.icosphere(subdivisions=1).export(mesh_path)
    with pytest.raises(ValueError, match=r"small\.ply: template has 42 vertices .* has 40"):
        load_body_model(path, v_template=mesh_path)
    with pytest.raises(FileNotFoundError, match=r"absent\.ply"):
        load_body_model(path, v_template=tmp_path / "absent.ply")


def test_corrupt_files_name_the_file(tmp_path):
    for name in ("broken.pkl", "broken.npz"):
        path = tmp_path / name
        path.write_bytes(b"not a model")
        with pytest.raises(ValueError, match=re.escape(str(path))):
            load_body_model(path)
