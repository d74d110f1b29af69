"""Procedural motions for the synthetic subject: DFaust's 14 sequences and an unseen dance.

Each motion is a pure function of time giving the synthetic body's true y-up SMPL poses
(T,75) at 60 fps. Hops are ballistic: during flight the root follows a parabola under gravity,
so landings give the acceleration spikes that set soft tissue moving, as in DFaust.
"""

from __future__ import annotations

import numpy as np

from autoavatar_jax.body.model import SMPL_JOINT_NAMES

FPS = 60.0
GRAVITY = 9.81
JOINT = {name: i for i, name in enumerate(SMPL_JOINT_NAMES)}

DEFAULT_LENGTHS = {
    "chicken_wings": 240, "hips": 200, "jiggle_on_toes": 180, "jumping_jacks": 240, "knees": 200,
    "light_hopping_loose": 180, "light_hopping_stiff": 180, "one_leg_jump": 240,
    "one_leg_loose": 200, "punching": 200, "running_on_spot": 240, "shake_arms": 160,
    "shake_hips": 160, "shake_shoulders": 160, "dance": 300,
}  # fmt: skip
UNSEEN_MOTIONS = ("dance",)


class _Pose:
    """Accumulates per-joint axis-angle tracks (T,3) and the root translation (T,3)."""

    def __init__(self, t):
        self.t = t
        self.rotations = np.zeros((len(t), 24, 3))
        self.translation = np.zeros((len(t), 3))

    def rotate(self, joint, x=0.0, y=0.0, z=0.0):
        self.rotations[:, JOINT[joint]] += np.stack(np.broadcast_arrays(x, y, z, self.t)[:3], axis=-1)
        return self

    def mirror(self, side_joint, x=0.0, y=0.0, z=0.0):
        """Rotates a left joint by (x, y, z) and its right twin by the mirror image (x, -y, -z)."""
        self.rotate("left_" + side_joint, x, y, z)
        self.rotate("right_" + side_joint, x, -np.asarray(y), -np.asarray(z))
        return self

    def poses(self):
        return np.concatenate([self.translation, self.rotations.reshape(len(self.t), 72)], axis=1)


def _hop_height(t, period, flight_fraction, crouch):
    """Root height (T,) of periodic hops and the (T,) crouch depth during contact (>= 0)."""
    flight = period * flight_fraction
    contact = period - flight
    phase = np.mod(t, period)
    in_flight = phase >= contact
    tau = phase - contact
    v0 = 0.5 * GRAVITY * flight
    airborne = np.where(in_flight, v0 * tau - 0.5 * GRAVITY * tau**2, 0.0)
    dip = np.where(in_flight, 0.0, crouch * np.sin(np.pi * phase / contact))
    return airborne - dip, dip


def _bend_legs(pose, dip, crouch_to_knee=9.0, sides=("left", "right")):
    """Flexes hips, knees and ankles so that the feet stay under the crouching root."""
    for side in sides:
        knee = crouch_to_knee * dip
        pose.rotate(f"{side}_hip", x=-0.5 * knee)
        pose.rotate(f"{side}_knee", x=knee)
        pose.rotate(f"{side}_ankle", x=-0.5 * knee)


def _arms_down(pose, angle=1.2):
    pose.mirror("shoulder", z=-angle)


def motion(name: str, num_frames: int | None = None, fps: float = FPS) -> np.ndarray:
    """True poses (T,75) of the named motion; T defaults to DEFAULT_LENGTHS[name]."""
    if name not in DEFAULT_LENGTHS:
        raise ValueError(f"unknown motion {name!r}; known motions: {', '.join(DEFAULT_LENGTHS)}")
    t = np.arange(DEFAULT_LENGTHS[name] if num_frames is None else num_frames) / fps
    # A short ramp from the rest pose, as a capture starts from standing.
    ramp = np.clip(t / 0.4, 0.0, 1.0)
    ramp = ramp * ramp * (3 - 2 * ramp)
    p = _Pose(t)
    w = 2 * np.pi
    if name == "chicken_wings":
        p.mirror("shoulder", z=ramp * (-0.9 + 0.55 * np.sin(w * 1.8 * t)))
        p.mirror("elbow", y=-2.1 * ramp)
        _, dip = _hop_height(t, 1 / 1.8, 0.0, 0.02)
        _bend_legs(p, dip * ramp)
        p.translation[:, 1] = -dip * ramp
    elif name == "hips":
        p.translation[:, 0] = 0.06 * ramp * np.sin(w * 0.9 * t)
        p.translation[:, 2] = 0.05 * ramp * np.cos(w * 0.9 * t)
        p.rotate("pelvis", x=0.12 * ramp * np.sin(w * 0.9 * t), z=0.12 * ramp * np.cos(w * 0.9 * t))
        p.rotate("spine1", x=-0.1 * ramp * np.sin(w * 0.9 * t), z=-0.1 * ramp * np.cos(w * 0.9 * t))
        p.mirror("hip", z=-0.06 * ramp * np.cos(w * 0.9 * t))
        _arms_down(p, 1.1 * ramp)
        p.mirror("elbow", y=-0.3 * ramp)
    elif name == "jiggle_on_toes":
        lift = 0.025 * ramp * (0.5 - 0.5 * np.cos(w * 3.2 * t))
        p.translation[:, 1] = lift
        p.mirror("ankle", x=ramp * 0.1 + 4.0 * lift)
        _arms_down(p, 1.25 * ramp)
    elif name == "jumping_jacks":
        height, dip = _hop_height(t, 1 / 1.4, 0.35, 0.05)
        p.translation[:, 1] = height * ramp
        phase = 0.5 - 0.5 * np.cos(w * 0.7 * t)
        p.mirror("shoulder", z=ramp * (-1.2 + 2.5 * phase))
        p.mirror("hip", z=ramp * 0.35 * phase)
        p.mirror("ankle", z=-ramp * 0.2 * phase)
        _bend_legs(p, dip * ramp)
    elif name == "knees":
        left = np.clip(np.sin(w * 0.9 * t), 0, None) * ramp
        right = np.clip(-np.sin(w * 0.9 * t), 0, None) * ramp
        for side, lift in (("left", left), ("right", right)):
            p.rotate(f"{side}_hip", x=-1.5 * lift)
            p.rotate(f"{side}_knee", x=1.7 * lift)
        p.translation[:, 1] = -0.02 * (left + right)
        _arms_down(p, 1.0 * ramp)
        p.mirror("elbow", y=-1.0 * ramp)
    elif name in ("light_hopping_loose", "light_hopping_stiff"):
        loose = name.endswith("loose")
        height, dip = _hop_height(t, 1 / (2.2 if loose else 2.6), 0.3, 0.045 if loose else 0.025)
        p.translation[:, 1] = height * ramp
        _bend_legs(p, dip * ramp)
        swing = 0.25 * np.sin(w * 1.1 * t) if loose else 0.0
        _arms_down(p, (1.25 + swing) * ramp)
        p.mirror("elbow", y=-(0.2 if loose else 0.5) * ramp)
    elif name in ("one_leg_jump", "one_leg_loose"):
        stance, free = ("left", "right") if name == "one_leg_jump" else ("right", "left")
        height, dip = _hop_height(t, 1 / (1.9 if name == "one_leg_jump" else 2.1), 0.3, 0.05)
        p.translation[:, 1] = height * ramp
        p.translation[:, 0] = (0.03 if stance == "left" else -0.03) * ramp
        _bend_legs(p, dip * ramp, sides=(stance,))
        shake = 0.15 * np.sin(w * 3.0 * t) if name == "one_leg_loose" else 0.0
        p.rotate(f"{free}_hip", x=(-0.5 + shake) * ramp)
        p.rotate(f"{free}_knee", x=(1.2 + shake) * ramp)
        _arms_down(p, 0.9 * ramp)
        p.mirror("elbow", y=-0.6 * ramp)
    elif name == "punching":
        left = np.clip(np.sin(w * 1.4 * t), 0, None) ** 2
        right = np.clip(-np.sin(w * 1.4 * t), 0, None) ** 2
        for side, s, punch in (("left", 1, left), ("right", -1, right)):
            p.rotate(f"{side}_shoulder", y=s * ramp * (-1.1 - 0.4 * punch), z=s * ramp * (-0.9 + 0.6 * punch))
            p.rotate(f"{side}_elbow", y=-s * ramp * 2.0 * (1 - punch))
        p.rotate("spine2", y=0.3 * ramp * (left - right))
        p.rotate("spine3", y=0.2 * ramp * (left - right))
        p.mirror("hip", z=0.1 * ramp)
    elif name == "running_on_spot":
        period = 1 / 1.4
        for side, offset in (("left", 0.0), ("right", 0.5)):
            phase = np.mod(t / period + offset, 1.0)
            lift = np.clip(np.sin(2 * np.pi * phase), 0, None) * ramp
            p.rotate(f"{side}_hip", x=-1.0 * lift)
            p.rotate(f"{side}_knee", x=1.6 * lift)
            swing = np.sin(2 * np.pi * (phase + 0.5)) * ramp
            s = 1 if side == "left" else -1
            p.rotate(f"{side}_shoulder", y=s * 0.5 * swing, z=-s * 1.2 * ramp)
            p.rotate(f"{side}_elbow", y=-s * 1.4 * ramp)
        height, _ = _hop_height(t, period / 2, 0.25, 0.0)
        p.translation[:, 1] = height * ramp
    elif name == "shake_arms":
        _arms_down(p, (1.15 + 0.25 * np.sin(w * 4.0 * t)) * ramp)
        p.mirror("elbow", y=-(0.3 + 0.25 * np.sin(w * 4.0 * t + 1.0)) * ramp)
        p.mirror("shoulder", y=0.2 * ramp * np.sin(w * 4.0 * t + 0.5))
    elif name == "shake_hips":
        p.translation[:, 0] = 0.035 * ramp * np.sin(w * 3.0 * t)
        p.rotate("pelvis", z=0.12 * ramp * np.sin(w * 3.0 * t))
        p.rotate("spine1", z=-0.1 * ramp * np.sin(w * 3.0 * t))
        p.mirror("hip", z=-0.08 * ramp * np.sin(w * 3.0 * t))
        _arms_down(p, 1.0 * ramp)
        p.mirror("elbow", y=-1.2 * ramp)
    elif name == "shake_shoulders":
        shimmy = np.sin(w * 3.5 * t)
        p.rotate("spine3", y=0.15 * ramp * shimmy)
        p.rotate("spine2", y=0.08 * ramp * shimmy)
        p.mirror("collar", z=0.12 * ramp * np.sin(w * 3.5 * t + 0.8))
        _arms_down(p, 1.15 * ramp)
        p.mirror("elbow", y=-0.5 * ramp)
        _, dip = _hop_height(t, 1 / 3.5, 0.0, 0.012)
        _bend_legs(p, dip * ramp)
        p.translation[:, 1] = -dip * ramp
    elif name == "dance":
        beat = w * 1.05 * t
        p.translation[:, 0] = 0.12 * ramp * np.sin(0.5 * beat)
        height, dip = _hop_height(t, 1 / 2.1, 0.15, 0.04)
        p.translation[:, 1] = height * ramp
        _bend_legs(p, dip * ramp)
        p.rotate("pelvis", y=0.35 * ramp * np.sin(0.5 * beat))
        p.rotate("spine2", z=0.12 * ramp * np.sin(beat))
        p.rotate("left_shoulder", z=ramp * (0.3 + 0.9 * np.sin(beat)), y=-0.4 * ramp)
        p.rotate("right_shoulder", z=ramp * (-0.3 + 0.9 * np.sin(beat + 1.5)), y=0.4 * ramp)
        p.mirror("elbow", y=-ramp * (0.8 + 0.6 * np.sin(2 * beat)))
        p.mirror("hip", z=0.12 * ramp * (0.5 + 0.5 * np.sin(0.5 * beat)))
    return p.poses().astype(np.float32)
