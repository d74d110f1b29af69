"""Soft-tissue dynamics of the synthetic subject: damped oscillators driven by bone motion.

Belly, chest, buttocks, thighs and upper arms each carry a 3D damped oscillator living in
their bone's frame. It is driven by the bone's acceleration at the region's centre (the
tissue lags behind when the bone accelerates), so its displacement depends on the motion's
history, not only on the current pose; a pose-dependent part (bulges under flexion) is added
on top. All displacements are rest-space offsets of the template: the subject's surface at a
frame is lbs(model, pose, template + offsets).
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
    frequency (Hz), damping ratio, the skinning joints it may spread over, and its stiffness
    anisotropy (per bone axis multipliers of the frequency)."""

    name: str
    centre: tuple
    radius: float
    bone: str
    frequency: float
    damping: float
    joints: tuple
    anisotropy: tuple = (1.0, 1.0, 1.0)


def default_regions(pelvis=(0.0, 0.0, 0.0)) -> tuple[Region, ...]:
    """The synthetic subject's regions for a body whose rest pelvis joint is at `pelvis` (3,):
    each centre is an offset from it, so the regions follow a body wherever its origin is."""
    x0, y0, z0 = (float(c) for c in pelvis)

    def at(x, y, z):
        return (x0 + x, y0 + y, z0 + z)

    regions = [
        Region("belly", at(0.0, 0.10, 0.09), 0.13, "spine1", 3.0, 0.15, ("spine1", "spine2", "pelvis")),
    ]
    for side, s in (("left", 1.0), ("right", -1.0)):
        regions += [
            Region(f"{side}_chest", at(s * 0.08, 0.36, 0.08), 0.09, "spine3", 3.6, 0.2, ("spine3", "spine2")),
            Region(f"{side}_buttock", at(s * 0.075, -0.08, -0.13), 0.10, "pelvis", 3.2, 0.2,
                   ("pelvis", f"{side}_hip")),
            Region(f"{side}_thigh", at(s * 0.10, -0.26, -0.02), 0.13, f"{side}_hip", 4.5, 0.25, (f"{side}_hip",),
                   (1.0, 1.6, 1.0)),
            Region(f"{side}_upper_arm", at(s * 0.31, 0.44, -0.05), 0.12, f"{side}_shoulder", 5.0, 0.3,
                   (f"{side}_shoulder",), (1.6, 1.0, 1.0)),
        ]
    return tuple(regions)


def region_weights(model: BodyModel, regions) -> np.ndarray:
    """(R,N) smooth per-vertex weights in [0,1]: a Gaussian falloff from each region's centre,
    restricted to vertices skinned to the region's joints."""
    v = np.asarray(model.v_template)
    skin = np.asarray(model.lbs_weights)
    weights = []
    for region in regions:
        d = np.linalg.norm(v - np.asarray(region.centre), axis=1) / region.radius
        on_part = skin[:, [J[j] for j in region.joints]].sum(axis=1)
        weights.append(np.exp(-2.0 * d**2) * np.clip(on_part * 1.5, 0, 1))
    return np.stack(weights).astype(np.float32)


def _discrete_oscillator(omega, zeta, dt):
    """Exact zero-order-hold update of x'' + 2 zeta omega x' + omega^2 x = u over dt."""
    a = np.array([[0.0, 1.0], [-(omega**2), -2 * zeta * omega]])
    b = np.array([[0.0], [1.0]])
    block = np.zeros((3, 3))
    block[:2, :2], block[:2, 2:] = a, b
    e = scipy.linalg.expm(block * dt)
    return e[:2, :2], e[:2, 2]


def simulate(
    model: BodyModel, poses, regions=None, fps: float = 60.0, gain: float = 0.7, limit: float = 0.025
) -> dict:
    """Runs the oscillators along poses (T,75).

    Returns dict with 'offsets' (T,N,3) rest-space template offsets (dynamic + static),
    'dynamic' (T,N,3) the history-dependent part alone, 'region_displacement' (T,R,3) each
    oscillator's state in its bone frame. `gain` scales the inertial forcing (1 would be a
    point mass on a spring); displacements saturate smoothly at `limit` metres.
    """
    rest_joints = np.asarray(model.rest_joints(), np.float64)
    regions = default_regions(rest_joints[J["pelvis"]]) if regions is None else regions
    poses = np.asarray(poses, np.float64)
    t_count = len(poses)
    dt = 1.0 / fps
    frames = np.asarray(joint_frames(model, poses), np.float64)
    bones = [J[r.bone] for r in regions]
    # The region centre rides rigidly on its bone; its world acceleration, seen from the bone,
    # drives the tissue (which, by inertia, moves the opposite way).
    local_centre = np.stack([np.asarray(r.centre) - rest_joints[b] for r, b in zip(regions, bones)])
    rotation = frames[:, bones, :3, :3]
    world = np.einsum("trab,rb->tra", rotation, local_centre) + frames[:, bones][..., :3, 3]
    acceleration = np.gradient(np.gradient(world, dt, axis=0), dt, axis=0)
    forcing = -gain * np.einsum("trba,trb->tra", rotation, acceleration)

    state = np.zeros((len(regions), 3, 2))
    displacement = np.zeros((t_count, len(regions), 3))
    updates = [
        [_discrete_oscillator(2 * np.pi * r.frequency * k, r.damping, dt) for k in r.anisotropy]
        for r in regions
    ]
    for step in range(t_count):
        for i, region_updates in enumerate(updates):
            for axis, (a, b) in enumerate(region_updates):
                state[i, axis] = a @ state[i, axis] + b * forcing[step, i, axis]
        displacement[step] = state[..., 0]
    norm = np.linalg.norm(displacement, axis=-1, keepdims=True)
    displacement *= limit * np.tanh(norm / limit) / np.maximum(norm, 1e-12)

    weights = region_weights(model, regions)
    dynamic = np.einsum("rn,tra->tna", weights, displacement)
    offsets = dynamic + static_offsets(model, poses, regions, weights)
    return {
        "offsets": offsets.astype(np.float32),
        "dynamic": dynamic.astype(np.float32),
        "region_displacement": displacement.astype(np.float32),
    }


def static_offsets(model: BodyModel, poses, regions, weights) -> np.ndarray:
    """(T,N,3) pose-dependent bulges along the rest normals: the belly under forward bending,
    the thighs under hip flexion and the upper arms (biceps) under elbow flexion."""
    poses = np.asarray(poses)
    rotation = poses[:, 3:].reshape(len(poses), 24, 3)
    normals = np.asarray(vertex_normals(model.v_template, model.faces))
    names = [r.name for r in regions]
    bulge = np.zeros((len(poses), len(regions)))
    bulge[:, names.index("belly")] = 0.012 * np.clip(rotation[:, J["spine1"], 0] + rotation[:, J["spine2"], 0], 0, None)
    for side in ("left", "right"):
        bulge[:, names.index(f"{side}_thigh")] = 0.006 * np.clip(-rotation[:, J[f"{side}_hip"], 0], 0, None)
        elbow = np.linalg.norm(rotation[:, J[f"{side}_elbow"]], axis=-1)
        bulge[:, names.index(f"{side}_upper_arm")] = 0.005 * elbow
    return np.einsum("tr,rn,na->tna", bulge, weights, normals)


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
