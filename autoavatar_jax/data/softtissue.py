"""Soft-tissue dynamics of the synthetic subject: damped oscillators driven by bone motion,
displacing the surface along its normals.

Belly, chest, buttocks, thighs and upper arms each carry a damped oscillator whose state is
the region's bulge along the surface normal. It is driven by the acceleration of the region's
centre, which rides rigidly on its bone, along a bone-frame direction: tissue lags behind an
accelerating bone (a landing pulls the belly down and out), so the bulge depends on the
motion's history, not only on the current pose. On DFaust's hops and jumps it reaches about
2 cm, as the jiggle of real flesh does. A smaller pose-dependent part (bulges under flexion)
is added on top. Both are offsets of the template along its rest normals: the subject's
surface at a frame is lbs(model, pose, template + offsets).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg

from autoavatar_jax.body.model import SMPL_JOINT_NAMES, BodyModel, lbs, vertex_normals

J = {name: i for i, name in enumerate(SMPL_JOINT_NAMES)}


@dataclasses.dataclass(frozen=True)
class Region:
    """A jiggling region: centre (rest pose, m), radius (m), bone it hangs on, natural
    frequency (Hz), damping ratio, the skinning joints it may spread over, and the direction
    (in the bone's frame, rest pose axes) of the tissue's lag that shows as an outward bulge."""

    name: str
    centre: tuple
    radius: float
    bone: str
    frequency: float
    damping: float
    joints: tuple
    bulge_direction: tuple


def default_regions(pelvis=(0.0, 0.0, 0.0)) -> tuple[Region, ...]:
    """The synthetic subject's regions for a body whose rest pelvis joint is at `pelvis` (3,):
    each centre is an offset from it, so the regions follow a body wherever its origin is.
    SMPL axes: x to the body's left, y up, z forward."""
    x0, y0, z0 = (float(c) for c in pelvis)

    def at(x, y, z):
        return (x0 + x, y0 + y, z0 + z)

    # Flesh sags under a landing: down and forward on the belly and chest, down and back on
    # the buttocks; thighs and upper arms wobble sideways.
    regions = [
        Region("belly", at(0.0, 0.10, 0.09), 0.16, "spine1", 3.0, 0.15, ("spine1", "spine2", "pelvis"),
               (0.0, -1.0, 0.5)),
    ]
    for side, s in (("left", 1.0), ("right", -1.0)):
        regions += [
            Region(f"{side}_chest", at(s * 0.08, 0.36, 0.08), 0.11, "spine3", 3.6, 0.2, ("spine3", "spine2"),
                   (s * 0.3, -1.0, 0.5)),
            Region(f"{side}_buttock", at(s * 0.075, -0.08, -0.13), 0.12, "pelvis", 3.2, 0.2,
                   ("pelvis", f"{side}_hip"), (s * 0.5, -1.0, -0.5)),
            Region(f"{side}_thigh", at(s * 0.10, -0.26, -0.02), 0.16, f"{side}_hip", 4.5, 0.25, (f"{side}_hip",),
                   (s * 1.0, -0.5, 0.0)),
            Region(f"{side}_upper_arm", at(s * 0.31, 0.44, -0.05), 0.14, f"{side}_shoulder", 5.0, 0.3,
                   (f"{side}_shoulder",), (0.0, -1.0, -0.3)),
        ]
    return tuple(regions)


def region_weights(model: BodyModel, regions) -> np.ndarray:
    """(R,N) smooth per-vertex weights in [0,1]: exp(-(d / radius)^4) of the distance d from
    each region's centre (a plateau over the region, then a quick falloff), restricted to
    vertices skinned to the region's joints."""
    v = np.asarray(model.v_template)
    skin = np.asarray(model.lbs_weights)
    weights = []
    for region in regions:
        d = np.linalg.norm(v - np.asarray(region.centre), axis=1) / region.radius
        on_part = skin[:, [J[j] for j in region.joints]].sum(axis=1)
        weights.append(np.exp(-(d**4)) * np.clip(on_part * 1.5, 0, 1))
    return np.stack(weights).astype(np.float32)


def soft_vertices(model: BodyModel, regions=None) -> np.ndarray:
    """(N,) bool: the vertices that lie in a soft region (weight at least 0.5): 15 % of the
    built-in body's vertices, a quarter of its surface. There the error budget
    (`benchmarks/data_report.py`) compares the tissue with the fit error."""
    regions = default_regions(np.asarray(model.rest_joints())[J["pelvis"]]) if regions is None else regions
    return region_weights(model, regions).max(axis=0) >= 0.5


def _discrete_oscillator(omega, zeta, dt):
    """Exact zero-order-hold update of x'' + 2 zeta omega x' + omega^2 x = u over dt."""
    a = np.array([[0.0, 1.0], [-(omega**2), -2 * zeta * omega]])
    b = np.array([[0.0], [1.0]])
    block = np.zeros((3, 3))
    block[:2, :2], block[:2, 2:] = a, b
    e = scipy.linalg.expm(block * dt)
    return e[:2, :2], e[:2, 2]


def simulate(
    model: BodyModel, poses, regions=None, fps: float = 60.0, gain: float = 0.8, limit: float = 0.03
) -> dict:
    """Runs the oscillators along poses (T,75).

    Returns dict with 'offsets' (T,N,3) rest-space template offsets (dynamic + static, along
    the rest normals), 'dynamic' and 'static' (T,N) the two parts as signed distances along
    the rest normals (outwards positive), 'region_displacement' (T,R) each oscillator's bulge
    (m). `gain` scales the inertial forcing (1 is a point mass on a spring); bulges saturate
    smoothly at `limit` metres.
    """
    rest_joints = np.asarray(model.rest_joints(), np.float64)
    regions = default_regions(rest_joints[J["pelvis"]]) if regions is None else regions
    poses = np.asarray(poses, np.float64)
    dt = 1.0 / fps
    frames = np.asarray(joint_frames(model, poses), np.float64)
    bones = [J[r.bone] for r in regions]
    local_centre = np.stack([np.asarray(r.centre) - rest_joints[b] for r, b in zip(regions, bones)])
    rotation = frames[:, bones, :3, :3]
    world = np.einsum("trab,rb->tra", rotation, local_centre) + frames[:, bones][..., :3, 3]
    acceleration = np.gradient(np.gradient(world, dt, axis=0), dt, axis=0)
    directions = np.stack([np.asarray(r.bulge_direction) / np.linalg.norm(r.bulge_direction) for r in regions])
    # By inertia the tissue moves against the bone's acceleration, seen from the bone.
    forcing = -gain * np.einsum("trba,trb,ra->tr", rotation, acceleration, directions)

    updates = [_discrete_oscillator(2 * np.pi * r.frequency, r.damping, dt) for r in regions]
    state = np.zeros((len(regions), 2))
    bulge = np.zeros((len(poses), len(regions)))
    for step in range(len(poses)):
        for i, (a, b) in enumerate(updates):
            state[i] = a @ state[i] + b * forcing[step, i]
        bulge[step] = state[:, 0]
    bulge = limit * np.tanh(bulge / limit)

    weights = region_weights(model, regions)
    normals = np.asarray(vertex_normals(model.v_template, model.faces), np.float64)
    dynamic = bulge @ weights
    static = static_bulges(poses, regions) @ weights
    offsets = (dynamic + static)[..., None] * normals
    return {
        "offsets": offsets.astype(np.float32),
        "dynamic": dynamic.astype(np.float32),
        "static": static.astype(np.float32),
        "region_displacement": bulge.astype(np.float32),
    }


def static_bulges(poses, regions) -> np.ndarray:
    """(T,R) pose-dependent bulges (m) of the regions: the belly under forward bending, the
    thighs under hip flexion and the upper arms (biceps) under elbow flexion; a few mm."""
    poses = np.asarray(poses)
    rotation = poses[:, 3:].reshape(len(poses), 24, 3)
    names = [r.name for r in regions]
    bulge = np.zeros((len(poses), len(regions)))
    bulge[:, names.index("belly")] = 0.008 * np.clip(rotation[:, J["spine1"], 0] + rotation[:, J["spine2"], 0], 0, None)
    for side in ("left", "right"):
        bulge[:, names.index(f"{side}_thigh")] = 0.004 * np.clip(-rotation[:, J[f"{side}_hip"], 0], 0, None)
        elbow = np.linalg.norm(rotation[:, J[f"{side}_elbow"]], axis=-1)
        bulge[:, names.index(f"{side}_upper_arm")] = 0.003 * elbow
    return bulge


CHUNK = 64


def _in_chunks(fn, *arrays):
    """Applies a jitted fn to fixed-size chunks of the leading axis, so that sequences of any
    length reuse one compilation; returns numpy arrays."""
    count = len(arrays[0])
    outputs = []
    for start in range(0, count, CHUNK):
        chunk = [np.asarray(a[start : start + CHUNK]) for a in arrays]
        pad = CHUNK - len(chunk[0])
        chunk = [np.concatenate([c, np.repeat(c[-1:], pad, axis=0)]) for c in chunk]
        outputs.append(np.asarray(fn(*chunk))[: CHUNK - pad])
    return np.concatenate(outputs)


@jax.jit
def _frames(model, poses):
    return lbs(model, poses).joint_frames


@jax.jit
def _deformed(model, poses, offsets):
    shaped = jax.vmap(
        lambda pose, offset: lbs(dataclasses.replace(model, v_template=model.v_template + offset), pose).vertices
    )
    return shaped(poses, offsets)


def joint_frames(model: BodyModel, poses) -> np.ndarray:
    """World frames (T,J,4,4) of the joints along poses (T,75)."""
    return _in_chunks(lambda p: _frames(model, jnp.asarray(p, jnp.float32)), poses)


def deform(model: BodyModel, poses, offsets) -> np.ndarray:
    """Surfaces (T,N,3) of the subject: poses (T,75) applied to template + offsets (T,N,3)."""
    return _in_chunks(
        lambda p, o: _deformed(model, jnp.asarray(p, jnp.float32), jnp.asarray(o, jnp.float32)),
        poses, offsets,
    )
