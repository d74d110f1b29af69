"""Reading and writing SMPL-format body models.

Reads the official SMPL `.pkl` files (Python 2 pickles holding chumpy objects and a scipy
sparse J_regressor) without chumpy, pickles of plain arrays, and smplx-style `.npz` files.
Writes `.npz` files with the same keys as smplx's `.npz` model files.
"""

from __future__ import annotations

import dataclasses
import os
import pickle

import jax.numpy as jnp
import numpy as np
import scipy.sparse
import trimesh

from autoavatar_jax import files
from autoavatar_jax.body.model import BodyModel, make_body_model, shaped_template

SUFFIXES = (".pkl", ".npz")
_REQUIRED_KEYS = ("v_template", "posedirs", "J_regressor", "weights", "kintree_table", "f")
_OPTIONAL_KEYS = ("shapedirs",)


class _ChumpyStub:
    """Stands in for a chumpy object so that chumpy need not be installed.

    Unpickling calls `__setstate__` with the object's attribute dict; for a chumpy `Ch` the
    array it wraps is under 'x'.
    """

    state = None

    def __setstate__(self, state):
        self.state = state


class _SMPLUnpickler(pickle.Unpickler):
    def find_class(self, module, name):
        if module == "chumpy" or module.startswith("chumpy."):
            return type(f"{module}.{name}", (_ChumpyStub,), {})
        # Old pickles name private modules (scipy.sparse.csc, scipy.sparse.compressed, ...) that
        # newer SciPy deprecates or removes; the public namespace keeps the classes.
        if module.startswith("scipy.sparse") and hasattr(scipy.sparse, name):
            return getattr(scipy.sparse, name)
        return super().find_class(module, name)


def _read_pickle(path: str) -> dict:
    with open(path, "rb") as f:
        try:
            # latin1 maps Python 2 byte strings one-to-one, as numpy needs for array buffers.
            data = _SMPLUnpickler(f, encoding="latin1").load()
        except (pickle.UnpicklingError, EOFError, ImportError, AttributeError) as e:
            raise ValueError(f"{path}: cannot unpickle the body model: {e}") from e
    if not isinstance(data, dict):
        raise ValueError(
            f"{path}: expected a pickled dict of SMPL arrays, got {type(data).__name__}"
        )
    return data


def _read_npz(path: str) -> dict:
    try:
        return files.load_npz(path, _REQUIRED_KEYS + _OPTIONAL_KEYS)
    except ValueError as e:
        raise ValueError(f"cannot read the body model: {e}") from e


def _to_numpy(value, key: str, path: str) -> np.ndarray:
    if isinstance(value, _ChumpyStub):
        state = value.state
        if not isinstance(state, dict) or "x" not in state:
            raise ValueError(
                f"{path}: '{key}' is a chumpy {type(value).__name__} object without a stored "
                "array ('x'); only plain chumpy Ch arrays can be read without chumpy"
            )
        value = state["x"]
    if scipy.sparse.issparse(value):
        return value.toarray()
    return np.asarray(value)


def _parents_from_kintree(kintree: np.ndarray, path: str) -> tuple[int, ...]:
    """kintree_table (2,J): row 0 holds parent ids, row 1 joint ids. Column 0 is the root; its
    parent slot holds a sentinel (-1, or 4294967295 when written as uint32) and is ignored."""
    kintree = np.asarray(kintree).astype(np.int64)
    if kintree.ndim != 2 or kintree.shape[0] != 2 or kintree.shape[1] == 0:
        raise ValueError(f"{path}: kintree_table must have shape (2,J), got {kintree.shape}")
    # Joint ids need not equal column indices; the official SMPL code maps them the same way.
    column_of = {int(joint_id): col for col, joint_id in enumerate(kintree[1])}
    parents = [-1]
    for col in range(1, kintree.shape[1]):
        parent_id = int(kintree[0, col])
        if parent_id not in column_of:
            raise ValueError(
                f"{path}: kintree_table column {col} names parent id {parent_id}, "
                "which is not a joint id in row 1"
            )
        parents.append(column_of[parent_id])
    return tuple(parents)


def _template_override(v_template, num_vertices: int, path: str) -> np.ndarray:
    if isinstance(v_template, (str, os.PathLike)):
        mesh_path = os.fspath(v_template)
        if not os.path.isfile(mesh_path):
            raise FileNotFoundError(f"template mesh not found: {mesh_path}")
        # process=False keeps trimesh from merging or reordering vertices.
        vertices = trimesh.load(mesh_path, process=False, force="mesh").vertices
        origin = mesh_path
    else:
        vertices = v_template
        origin = "v_template override"
    vertices = np.asarray(vertices, dtype=np.float32)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ValueError(f"{origin}: template vertices must have shape (N,3), got {vertices.shape}")
    if vertices.shape[0] != num_vertices:
        raise ValueError(
            f"{origin}: template has {vertices.shape[0]} vertices but the body model {path} "
            f"has {num_vertices}"
        )
    return vertices


def load_body_model(path, v_template=None) -> BodyModel:
    """Loads an SMPL-format body model from an SMPL `.pkl` or smplx-style `.npz` file.

    The file holds v_template (N,3), shapedirs (N,3,B) (optional, B=0 when absent), posedirs
    (N,3,9(J-1)), J_regressor (J,N) (dense or scipy sparse), weights (N,J), kintree_table (2,J)
    and f (F,3). `v_template`, if given, replaces the file's template with the subject's own:
    an (N,3) array or the path of a mesh file (anything trimesh reads) with the same N.
    Arrays become float32 and faces int32, as make_body_model makes them.
    Pickles can run arbitrary code when loaded: only load files from a trusted source.
    """
    path = os.fspath(path)
    suffix = os.path.splitext(path)[1].lower()
    if suffix not in SUFFIXES:
        raise ValueError(
            f"{path}: unknown body model format '{suffix}', expected one of {', '.join(SUFFIXES)}"
        )
    if not os.path.isfile(path):
        raise FileNotFoundError(f"body model file not found: {path}")

    data = _read_pickle(path) if suffix == ".pkl" else _read_npz(path)
    missing = [key for key in _REQUIRED_KEYS if key not in data]
    if missing:
        raise ValueError(
            f"{path}: missing required field(s) {', '.join(missing)}; an SMPL-format model needs "
            f"{', '.join(_REQUIRED_KEYS)} (and optionally shapedirs)"
        )
    arrays = {key: _to_numpy(data[key], key, path) for key in _REQUIRED_KEYS}
    shapedirs = _to_numpy(data["shapedirs"], "shapedirs", path) if "shapedirs" in data else None

    template = arrays["v_template"]
    if v_template is not None:
        template = _template_override(v_template, template.shape[0], path)
    return make_body_model(
        template,
        shapedirs,
        arrays["posedirs"],
        arrays["J_regressor"],
        arrays["weights"],
        arrays["f"],
        _parents_from_kintree(arrays["kintree_table"], path),
        source=path,
    )


def save_body_model(model: BodyModel, path) -> None:
    """Writes `model` to an `.npz` file with the SMPL keys (v_template (N,3), shapedirs (N,3,B),
    posedirs (N,3,9(J-1)), J_regressor (J,N), weights (N,J), kintree_table (2,J) int64 with -1
    as the root's parent, f (F,3)); `load_body_model` reads it back bit for bit."""
    path = os.fspath(path)
    if os.path.splitext(path)[1].lower() != ".npz":
        raise ValueError(f"{path}: body models are saved as .npz, give a path ending in .npz")
    kintree = np.stack(
        [np.asarray(model.parents, np.int64), np.arange(model.num_joints, dtype=np.int64)]
    )
    files.write_npz(path, dict(
        v_template=np.asarray(model.v_template),
        shapedirs=np.asarray(model.shapedirs),
        posedirs=np.asarray(model.posedirs),
        J_regressor=np.asarray(model.J_regressor),
        weights=np.asarray(model.lbs_weights),
        kintree_table=kintree,
        f=np.asarray(model.faces),
    ))


def bake_betas(model: BodyModel, betas) -> BodyModel:
    """Returns the model whose template is the shaped body for betas (B',), B' <= B.

    The new v_template (N,3) is v_template + shapedirs[..., :B'] @ betas, so posing it with
    betas=None gives the same body as posing `model` with `betas`. shapedirs is kept, so betas
    given to the baked model act as offsets from the baked shape.
    """
    if jnp.ndim(betas) != 1:
        raise ValueError(f"bake_betas needs a single shape vector (B',), got {jnp.shape(betas)}")
    template = shaped_template(model, betas).astype(model.v_template.dtype)
    return dataclasses.replace(model, v_template=template)
