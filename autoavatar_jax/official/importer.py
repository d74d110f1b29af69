"""The authors' checkpoint as a run directory that `load_run`, `experiments.animate` and the
evaluation open like a trained run (`import_checkpoint`).

A `dyn_net_*.pth` carries, besides the network, the subject's SMPL model (`smpl_model.*`:
its own template, posedirs, regressor, skinning weights, faces) and the UV raster it was
trained with (`geo_fn.*`: pix_to_v, bary_w, verts_uv, faces_uv, v2uv). The run is made of
those, with `model.official_conventions` on, so nothing about the body is re-derived:

    RUN/config.json      the `paper` preset's configuration at the checkpoint's UV size
    RUN/checkpoints/     the parameters (`official.to_params`), at the last training step
    RUN/original.npz     the raster buffers and, when given, the original's observer indices
    RUN/body/            a body-only cache (no sequences): the body model and UV layout, or
                         the --cache given, whose body must be the checkpoint's
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from autoavatar_jax import files
from autoavatar_jax.body.io import load_body_model, save_body_model
from autoavatar_jax.body.model import BodyModel, make_body_model
from autoavatar_jax.body.uv import UVLayout, load_obj_uv, make_uv_layout, save_uv_layout
from autoavatar_jax.configs import get_config
from autoavatar_jax.data import formats
from autoavatar_jax.data.cache import BODY_MODEL, MANIFEST, UV_LAYOUT, Cache, body_digest
from autoavatar_jax.model.original import ASSETS
from autoavatar_jax.official.network import history_of_unet_inputs, to_params
from autoavatar_jax.official.pth import load_state_dict
from autoavatar_jax.runs import RunDir, TrainState, init_optimizer_state, run_record

SMPL_BUFFERS = ("v_template", "shapedirs", "posedirs", "J_regressor", "lbs_weights", "faces_tensor", "parents")
RASTER_BUFFERS = ("pix_to_v", "bary_w", "verts_uv", "faces_uv", "v2uv")
# A --cache's body may differ from the checkpoint's by float rounding of the same template.
TEMPLATE_TOLERANCE_M = 1e-5


def checkpoint_body(state: dict, source: str, smpl_dir=None, gender: str | None = None) -> BodyModel:
    """The subject's body: the checkpoint's `smpl_model.*` buffers (smplx's layouts: posedirs
    (9(J-1), 3N), parents (J,) with -1 at the root), or where it lacks them the SMPL model found
    in smpl_dir (`formats.smpl_folder_paths`, gender picking among several) with the
    checkpoint's template when it has one."""
    present = {name: state[f"smpl_model.{name}"] for name in SMPL_BUFFERS if f"smpl_model.{name}" in state}
    if len(present) == len(SMPL_BUFFERS):
        n = present["v_template"].shape[0]
        posedirs = np.asarray(present["posedirs"]).T.reshape(n, 3, -1)
        return make_body_model(present["v_template"], present["shapedirs"], posedirs, present["J_regressor"],
                               present["lbs_weights"], present["faces_tensor"], present["parents"], source=source)
    if smpl_dir is None:
        raise ValueError(f"{source} carries no complete SMPL model (smpl_model.{', smpl_model.'.join(SMPL_BUFFERS)}); "
                         "pass --smpl-dir, the folder of the subject's SMPL model file and UV template OBJ")
    return load_body_model(formats.smpl_folder_paths(smpl_dir, gender).model, v_template=present.get("v_template"))


def checkpoint_layout(state: dict, source: str, num_vertices: int, smpl_dir=None, gender=None) -> UVLayout:
    """The UV layout the checkpoint was trained on (`geo_fn.verts_uv` in [-1,1], `faces_uv`,
    `v2uv`), or smpl_dir's UV template OBJ where it lacks them."""
    if all(f"geo_fn.{name}" in state for name in ("verts_uv", "faces_uv", "v2uv")):
        return make_uv_layout(state["geo_fn.verts_uv"], state["geo_fn.faces_uv"], state["geo_fn.v2uv"],
                              uv_range="-1,1", source=f"{source} (geo_fn)")
    if smpl_dir is None:
        raise ValueError(f"{source} carries no UV layout (geo_fn.verts_uv, geo_fn.faces_uv, geo_fn.v2uv); pass "
                         "--smpl-dir, the folder of the SMPL model file and UV template OBJ")
    _, _, layout = load_obj_uv(formats.smpl_folder_paths(smpl_dir, gender).uv_template)
    if layout.num_vertices != num_vertices:
        raise ValueError(f"the UV template in {smpl_dir} covers {layout.num_vertices} vertices, the body "
                         f"{num_vertices}")
    return layout


def _write_body_cache(path: Path, body: BodyModel, layout: UVLayout, config, gender: str) -> Cache:
    """A cache of the body alone (no sequences): enough for `load_run` and animation."""
    path.mkdir(parents=True, exist_ok=True)
    save_body_model(body, path / BODY_MODEL)
    save_uv_layout(path / UV_LAYOUT, layout)
    files.write_json(path / MANIFEST, {
        "subject": "checkpoint", "data_root": "", "gender": gender, "sequences": {}, "split": {},
        "settings": {"h_min": config.model.h_min, "h_max": config.model.h_max, "points": config.data.points},
        "body_model": {"num_vertices": body.num_vertices, "num_faces": int(body.faces.shape[0]),
                       "sha256": body_digest(body)},
    })
    return Cache(path)


def _check_same_body(cache: Cache, body: BodyModel, source: str) -> None:
    theirs = cache.body()
    if theirs.num_vertices != body.num_vertices or not np.array_equal(np.asarray(theirs.faces), np.asarray(body.faces)):
        raise ValueError(f"{cache.path}'s body has another mesh than {source}'s SMPL model")
    gap = float(np.abs(np.asarray(theirs.v_template) - np.asarray(body.v_template)).max())
    if gap > TEMPLATE_TOLERANCE_M:
        raise ValueError(f"{cache.path}'s body template differs from {source}'s by up to {gap * 1000:.3f} mm: the "
                         "checkpoint was trained on another subject or shape; prepare the cache of its subject")


def import_checkpoint(checkpoint, out, smpl_dir=None, cache=None, observers=None, gender: str | None = None) -> Path:
    """Writes the run directory `out` of the checkpoint (layout in the module docstring) and
    returns it. cache: a prepared cache of the same subject to record the run against (for
    evaluation on its scans); observers: the original's `smpl_resample_idxs.npz` (key
    'idxs'), else the observers are this project's farthest points. Refuses an existing run."""
    checkpoint, out = Path(checkpoint), Path(out)
    source = str(checkpoint)
    state = load_state_dict(checkpoint)
    missing = [f"geo_fn.{name}" for name in ("pix_to_v", "bary_w") if f"geo_fn.{name}" not in state]
    if missing:
        raise ValueError(f"{source} lacks the UV raster buffers {', '.join(missing)} the network was trained with")
    size = int(state["geo_fn.pix_to_v"].shape[0])
    unet_inputs = state.get("dynamics_net.unet.conv_in.conv1.weight")
    history = 3 if unet_inputs is None else history_of_unet_inputs(int(unet_inputs.shape[1]))
    config = get_config("paper", model=dict(uv_resolution=size, history=history, official_conventions=True))
    params = to_params(state, config.model)
    body = checkpoint_body(state, source, smpl_dir, gender)
    layout = checkpoint_layout(state, source, body.num_vertices, smpl_dir, gender)
    assets = {name: np.asarray(state[f"geo_fn.{name}"]) for name in RASTER_BUFFERS}
    if observers is not None:
        indices = files.load_npz(observers, ["idxs"])
        if "idxs" not in indices:
            raise ValueError(f"{observers} has no array 'idxs' (the original's smpl_resample_idxs.npz holds one)")
        assets["observers"] = np.asarray(indices["idxs"], np.int64).reshape(-1)
    run = RunDir(out)
    if run.exists():
        raise ValueError(f"{out} already holds a run; import into another --out")
    with files.owned_directory(out):
        if cache is None:
            cache = _write_body_cache(out / "body", body, layout, config, gender or "neutral")
        else:
            cache = Cache(cache)
            _check_same_body(cache, body, source)
        files.write_npz(out / ASSETS, assets)
        run.start(run_record(config, cache), resume=False)
        key = jax.random.split(jax.random.key(config.train.seed))[1]
        trained = TrainState(params=params, opt_state=init_optimizer_state(params, config.train),
                             step=jnp.asarray(config.train.total_steps, jnp.int32),
                             key=jax.random.key_data(key), nonfinite=jnp.zeros((), jnp.int32))
        with run.checkpoints() as checkpoints:
            checkpoints.save(trained)
    return out
