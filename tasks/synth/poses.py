"""A small library of named poses and smooth interpolation between keyframed poses.

Rotation vectors [rad] per major joint in anny's local-ref axes (see tasks/body/joints.py):
-Y on upperarm01.L raises the left arm sideways (+Y on .R); -X on upperleg swings a leg
forward; +X on lowerleg bends the knee; +X on a spine bone bends forward; Z twists.
Anny's rest pose is an A-pose with the arms ~45 degrees down.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from schemas.errors import InputError
from tasks.body.joints import MAJOR_JOINTS, J, joint_index


def _pose(**joints: tuple[float, float, float]) -> dict[str, tuple[float, float, float]]:
    return {k.replace("_L", ".L").replace("_R", ".R"): v for k, v in joints.items()}


#: name -> {joint: rotation vector}. Joints not named stay at rest.
POSES: dict[str, dict[str, tuple[float, float, float]]] = {
    "a_pose": {},
    "t_pose": _pose(upperarm01_L=(0, -0.75, 0), upperarm01_R=(0, 0.75, 0)),
    "mountain": _pose(upperarm01_L=(0, 0.55, 0), upperarm01_R=(0, -0.55, 0), lowerarm01_L=(0, 0, 0.15), lowerarm01_R=(0, 0, -0.15)),
    "arms_up": _pose(
        upperarm01_L=(0, -2.2, 0), upperarm01_R=(0, 2.2, 0), clavicle_L=(0, -0.2, 0), clavicle_R=(0, 0.2, 0),
        spine01=(-0.08, 0, 0), head=(-0.15, 0, 0),
    ),
    # the whole body tips forward at the root, the legs rotate back to vertical
    "forward_fold": _pose(
        root=(1.05, 0, 0), upperleg01_L=(-1.05, 0, 0), upperleg01_R=(-1.05, 0, 0),
        spine05=(0.12, 0, 0), spine04=(0.12, 0, 0), spine03=(0.12, 0, 0), spine02=(0.12, 0, 0), spine01=(0.1, 0, 0),
        neck01=(0.25, 0, 0), upperarm01_L=(-1.35, 0.45, 0), upperarm01_R=(-1.35, -0.45, 0),
    ),
    # both soles flat on the floor (solved with the body: the bent front shin near vertical, the
    # straight back leg abducted until its foot is as low as the front one, each foot turned
    # flat from its leg's rotation), a stance of ~1.2 m, inside the joint limits
    "warrior2": _pose(
        root=(0, 0, 0.25),
        upperleg01_L=(-0.735, -0.403, 1.0), lowerleg01_L=(0.736, 0, 0), foot_L=(0.068, -0.009, -0.351),
        upperleg01_R=(0.317, 0.438, 0), foot_R=(-0.317, -0.438, 0),
        upperarm01_L=(0, -0.8, 0), upperarm01_R=(0, 0.8, 0), spine01=(0, 0, -0.1), neck01=(0, 0, 0.55),
    ),
    "tree": _pose(
        upperleg01_R=(-0.55, 0.9, -0.5), lowerleg01_R=(2.3, 0, 0), foot_R=(0.5, 0, 0),
        upperarm01_L=(0, -2.35, 0), upperarm01_R=(0, 2.35, 0), lowerarm01_L=(0, 0, -0.35), lowerarm01_R=(0, 0, 0.35),
    ),
    # a walking cycle: left-contact, passing, right-contact, passing (mirrored)
    "walk_contact_l": _pose(
        upperleg01_L=(-0.45, 0, 0), lowerleg01_L=(0.1, 0, 0), upperleg01_R=(0.35, 0, 0), lowerleg01_R=(0.35, 0, 0),
        upperarm01_L=(0.35, 0.5, 0), upperarm01_R=(-0.35, -0.5, 0), spine03=(0, 0, 0.08),
    ),
    "walk_pass_l": _pose(
        upperleg01_L=(0.05, 0, 0), upperleg01_R=(-0.35, 0, 0), lowerleg01_R=(1.0, 0, 0),
        upperarm01_L=(0, 0.55, 0), upperarm01_R=(0, -0.55, 0),
    ),
    "walk_contact_r": _pose(
        upperleg01_R=(-0.45, 0, 0), lowerleg01_R=(0.1, 0, 0), upperleg01_L=(0.35, 0, 0), lowerleg01_L=(0.35, 0, 0),
        upperarm01_R=(0.35, -0.5, 0), upperarm01_L=(-0.35, 0.5, 0), spine03=(0, 0, -0.08),
    ),
    "walk_pass_r": _pose(
        upperleg01_R=(0.05, 0, 0), upperleg01_L=(-0.35, 0, 0), lowerleg01_L=(1.0, 0, 0),
        upperarm01_R=(0, -0.55, 0), upperarm01_L=(0, 0.55, 0),
    ),
    "reach_left": _pose(
        upperarm01_L=(0, -1.5, -0.4), upperarm01_R=(0, 0.3, 0), spine02=(0, 0.2, 0.3), spine01=(0, 0.15, 0.25),
    ),
}


def preset(name: str) -> np.ndarray:
    """`(J, 3) float32` rotation vectors of a named pose; unknown names list the library."""
    if name not in POSES:
        raise InputError(f"unknown pose preset {name!r}; the library has {', '.join(sorted(POSES))}")
    r = np.zeros((J, 3), np.float32)
    for joint, vec in POSES[name].items():
        r[joint_index(joint)] = vec
    return r


def smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def interpolate(times: np.ndarray, keys: list[tuple[float, np.ndarray]]) -> np.ndarray:
    """Poses `(N, J, 3)` at `times` (N,) from keyframes [(time, (J, 3) rotvecs)], eased
    (smoothstep) and slerped per joint; held constant before the first and after the last key."""
    if not keys:
        raise InputError("interpolate needs at least one keyframe")
    kt = np.asarray([k[0] for k in keys], float)
    if np.any(np.diff(kt) <= 0):
        raise InputError(f"keyframe times must increase, got {kt.tolist()}")
    kr = np.stack([np.asarray(k[1], float) for k in keys])  # K x J x 3
    t = np.asarray(times, float)
    out = np.empty((len(t), J, 3), np.float64)
    seg = np.clip(np.searchsorted(kt, t, side="right") - 1, 0, len(kt) - 1)
    for i, ti in enumerate(t):
        s = seg[i]
        if s >= len(kt) - 1 or ti <= kt[0]:
            out[i] = kr[0] if ti <= kt[0] else kr[-1]
            continue
        a = smoothstep((ti - kt[s]) / (kt[s + 1] - kt[s]))
        for j in range(J):
            r = Rotation.from_rotvec(kr[s:s + 2, j])
            out[i, j] = Slerp([0.0, 1.0], r)([a]).as_rotvec()[0]
    return out.astype(np.float32)


__all__ = ["MAJOR_JOINTS", "POSES", "interpolate", "preset", "smoothstep"]
