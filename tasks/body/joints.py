"""The named major joints a pose drives, and their limits.

A pose rotates these bones of anny's 104; every other bone (fingers, toes, face, twist
bones) stays at rest. Rotations are rotation vectors [rad] in anny's "local-ref"
parameterisation: each rotates its bone about the bone's head, in world-aligned axes
carried by the parent (so at rest, X points to the body's left, Y to its back, Z up).
"""

from __future__ import annotations

import numpy as np

from schemas.errors import InputError

#: The driven joints, in the order of a pose's `(J, 3)` rotation array. Index 0, the root,
#: is the global orientation; the root translation is separate.
MAJOR_JOINTS: tuple[str, ...] = (
    "root",
    "spine05", "spine04", "spine03", "spine02", "spine01",
    "neck01", "head",
    "clavicle.L", "upperarm01.L", "lowerarm01.L", "wrist.L",
    "clavicle.R", "upperarm01.R", "lowerarm01.R", "wrist.R",
    "upperleg01.L", "lowerleg01.L", "foot.L",
    "upperleg01.R", "lowerleg01.R", "foot.R",
)
J = len(MAJOR_JOINTS)
INDEX = {name: i for i, name in enumerate(MAJOR_JOINTS)}

_PI = float(np.pi)
#: Loose anatomical boxes per joint and axis, [min, max] rad, in the local-ref axes above.
#: Wide enough for yoga and dance, narrow enough to exclude broken-limb poses; pose fitting
#: clamps to them. Left and right mirror each other (the Y and Z ranges swap sign).
#: Measured directions (left side): +X on lowerleg bends the knee (heel back); -X on upperleg
#: swings the leg forward; -Y on upperarm raises the arm sideways; +X on a spine bone bends forward.
_LIMITS_LEFT: dict[str, tuple[tuple[float, float], tuple[float, float], tuple[float, float]]] = {
    "clavicle": ((-0.35, 0.35), (-0.35, 0.35), (-0.5, 0.5)),
    "upperarm": ((-2.2, 2.2), (-2.6, 1.2), (-1.6, 1.6)),
    "lowerarm": ((-2.7, 2.7), (-2.7, 2.7), (-2.7, 2.7)),
    "wrist": ((-1.4, 1.4), (-1.0, 1.0), (-1.4, 1.4)),
    "upperleg": ((-2.5, 1.2), (-0.8, 1.6), (-1.0, 1.0)),
    "lowerleg": ((-0.1, 2.7), (-0.3, 0.3), (-0.5, 0.5)),
    "foot": ((-0.9, 0.9), (-0.5, 0.5), (-0.6, 0.6)),
}
_LIMITS_MID: dict[str, tuple[tuple[float, float], tuple[float, float], tuple[float, float]]] = {
    "root": ((-_PI, _PI), (-_PI, _PI), (-_PI, _PI)),
    "spine": ((-0.5, 0.8), (-0.35, 0.35), (-0.45, 0.45)),  # +X bends forward
    "neck01": ((-0.8, 0.8), (-0.6, 0.6), (-0.9, 0.9)),
    "head": ((-0.6, 0.6), (-0.5, 0.5), (-0.7, 0.7)),
}


def _limit(name: str) -> np.ndarray:
    if name in _LIMITS_MID:
        box = _LIMITS_MID[name]
    elif name.startswith("spine"):
        box = _LIMITS_MID["spine"]
    else:
        base, side = name.split(".")
        left = _LIMITS_LEFT[base.rstrip("0123456789")]
        box = left if side == "L" else (left[0], (-left[1][1], -left[1][0]), (-left[2][1], -left[2][0]))
    return np.asarray(box, dtype=np.float32)


#: `(J, 3, 2) float32` [rad]: per joint and axis, the allowed [min, max].
JOINT_LIMITS: np.ndarray = np.stack([_limit(n) for n in MAJOR_JOINTS])


def joint_index(name: str) -> int:
    """The row of `name` in a pose's rotation array; InputError listing valid names if unknown."""
    try:
        return INDEX[name]
    except KeyError:
        raise InputError(f"unknown joint {name!r}; valid joints are {', '.join(MAJOR_JOINTS)}") from None


def clamp_to_limits(rotvecs: np.ndarray) -> np.ndarray:
    """`(..., J, 3)` rotation vectors clipped into JOINT_LIMITS, component-wise."""
    r = np.asarray(rotvecs, dtype=np.float32)
    if r.shape[-2:] != (J, 3):
        raise InputError(f"rotvecs must have shape (..., {J}, 3), got {r.shape}")
    return np.clip(r, JOINT_LIMITS[:, :, 0], JOINT_LIMITS[:, :, 1])


def within_limits(rotvecs: np.ndarray, tol: float = 1e-6) -> np.ndarray:
    """`(..., J) bool`: whether each joint's rotation lies inside its box."""
    r = np.asarray(rotvecs, dtype=np.float32)
    lo, hi = JOINT_LIMITS[:, :, 0], JOINT_LIMITS[:, :, 1]
    return np.all((r >= lo - tol) & (r <= hi + tol), axis=-1)


#: Parent of each major joint (index into MAJOR_JOINTS; -1 for the root), for drawing skeletons.
PARENTS: tuple[int, ...] = tuple(
    -1 if n == "root" else INDEX[p]
    for n, p in zip(MAJOR_JOINTS, (
        None, "root", "spine05", "spine04", "spine03", "spine02", "spine01", "neck01",
        "spine01", "clavicle.L", "upperarm01.L", "lowerarm01.L",
        "spine01", "clavicle.R", "upperarm01.R", "lowerarm01.R",
        "root", "upperleg01.L", "lowerleg01.L",
        "root", "upperleg01.R", "lowerleg01.R",
    ))
)
