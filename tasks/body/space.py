"""The pose parameters the fit optimises (thesis §4.3.2: rotations about a bone's own axis
excluded, ~53 DOF in the thesis), grouped into blocks of the kinematic tree.

A parameter vector x maps to a Pose: the root translation [m] (x, y, z; z left out when
the body stands on the floor) and, per joint group, coefficients [rad] of its free axes.
Axes are in anny's local-ref frame (world-aligned at rest). Forearms, hands, shins and
feet swing about the two axes perpendicular to their rest bone; their twist is left out
(it barely changes a silhouette). Upper arms and thighs keep all three axes: their twist
sets the plane an elbow or knee bends in. The five spine joints form two groups (lumbar:
spine05-03, thoracic: spine02-01) whose rotation is split evenly over the group, as a real
spine bends as a whole. 49 DOF with the floor, 50 without.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from schemas.errors import InputError
from tasks.body.joints import INDEX, MAJOR_JOINTS, J
from tasks.body.model import Pose

_I3 = np.eye(3)


@dataclass(frozen=True)
class Group:
    name: str
    joints: tuple[int, ...]
    axes: np.ndarray  # (k, 3) unit rotation axes

    @property
    def size(self) -> int:
        return len(self.axes)


def _swing_axes(d: np.ndarray) -> np.ndarray:
    d = d / np.linalg.norm(d)
    a = _I3[np.argmin(np.abs(d))]
    e1 = np.cross(d, a)
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(d, e1)])


@dataclass(frozen=True)
class PoseSpace:
    """The free parameters: `groups` of joints with their axes, and whether the root's
    height is free (`floor=False`) or set by standing the lowest vertex on z = 0."""

    groups: tuple[Group, ...]
    floor: bool
    blocks: dict[str, tuple[int, ...]] = field(default_factory=dict)
    #: per limb block, the parameters of its distal joints (forearm and hand, shin and foot)
    distal: dict[str, tuple[int, ...]] = field(default_factory=dict)

    @property
    def n_trans(self) -> int:
        return 2 if self.floor else 3

    @property
    def size(self) -> int:
        return self.n_trans + sum(g.size for g in self.groups)

    def offsets(self) -> list[int]:
        out, o = [], self.n_trans
        for g in self.groups:
            out.append(o)
            o += g.size
        return out

    @property
    def rotation_map(self) -> np.ndarray:
        """(J * 3, size - n_trans) float64: the linear map from the rotation parameters to the
        flattened rotation vectors (each group's axes, split evenly over its joints)."""
        m = self.__dict__.get("_rotation_map")
        if m is None:
            m = np.zeros((J * 3, self.size - self.n_trans))
            o = 0
            for g in self.groups:
                for j in g.joints:
                    m[3 * j:3 * j + 3, o:o + g.size] = g.axes.T / len(g.joints)
                o += g.size
            object.__setattr__(self, "_rotation_map", m)  # frozen: cached once, derived from the groups
        return m

    def to_pose(self, x: np.ndarray, z: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """(root_translation (3,), rotvecs (J, 3)) float64 of parameters `x`; `z` is the root
        height when the floor sets it."""
        x = np.asarray(x, np.float64)
        t = np.array([x[0], x[1], z if self.floor else x[2]])
        r = (self.rotation_map @ x[self.n_trans:]).reshape(J, 3)
        return t, r

    def from_pose(self, root_translation: np.ndarray, rotvecs: np.ndarray) -> np.ndarray:
        """The parameters closest to a pose (least squares per group; excluded axes dropped)."""
        r = np.asarray(rotvecs, np.float64)
        x = [float(root_translation[0]), float(root_translation[1])] + ([] if self.floor else [float(root_translation[2])])
        for g in self.groups:
            total = r[list(g.joints)].sum(axis=0)
            x += list(np.linalg.lstsq(g.axes.T, total, rcond=None)[0])
        return np.asarray(x)

    def indices(self, joint: str) -> list[int]:
        """The parameter indices that move `joint`."""
        j = INDEX[joint]
        for g, o in zip(self.groups, self.offsets()):
            if j in g.joints:
                return list(range(o, o + g.size))
        return []


def make_space(heads: np.ndarray, floor: bool) -> PoseSpace:
    """The pose space of a rig with rest joint heads `heads` (J, 3) [m]."""
    h = np.asarray(heads, np.float64)
    full = _I3
    groups: list[Group] = [
        Group("root", (INDEX["root"],), full),
        Group("lumbar", tuple(INDEX[n] for n in ("spine05", "spine04", "spine03")), full),
        Group("thoracic", tuple(INDEX[n] for n in ("spine02", "spine01")), full),
        Group("neck", (INDEX["neck01"],), full),
        Group("head", (INDEX["head"],), full),
    ]
    for s in "LR":
        groups.append(Group(f"clavicle.{s}", (INDEX[f"clavicle.{s}"],), _I3[1:]))  # Y, Z: raise and push forward
        groups.append(Group(f"upperarm01.{s}", (INDEX[f"upperarm01.{s}"],), full))
        groups.append(Group(f"lowerarm01.{s}", (INDEX[f"lowerarm01.{s}"],),
                            _swing_axes(h[INDEX[f"wrist.{s}"]] - h[INDEX[f"lowerarm01.{s}"]])))
        groups.append(Group(f"wrist.{s}", (INDEX[f"wrist.{s}"],), _swing_axes(h[INDEX[f"wrist.{s}"]] - h[INDEX[f"lowerarm01.{s}"]])))
    for s in "LR":
        groups.append(Group(f"upperleg01.{s}", (INDEX[f"upperleg01.{s}"],), full))
        groups.append(Group(f"lowerleg01.{s}", (INDEX[f"lowerleg01.{s}"],),
                            _swing_axes(h[INDEX[f"foot.{s}"]] - h[INDEX[f"lowerleg01.{s}"]])))
        groups.append(Group(f"foot.{s}", (INDEX[f"foot.{s}"],), _I3[[0, 2]]))  # point/flex and turn in/out
    space = PoseSpace(tuple(groups), floor)
    offs = space.offsets()

    def span(*names: str) -> tuple[int, ...]:
        out: list[int] = []
        for g, o in zip(space.groups, offs):
            if g.name in names:
                out += range(o, o + g.size)
        return tuple(out)

    # first where the body stands (translation only: it cannot tilt), then the limbs (fitted
    # before the root's rotation, which would tilt the whole body to cover a moved limb)
    blocks = {
        "shift": tuple(range(space.n_trans)),
        **{f"arm.{s}": span(f"upperarm01.{s}", f"lowerarm01.{s}", f"wrist.{s}") for s in "LR"},
        **{f"leg.{s}": span(f"upperleg01.{s}", f"lowerleg01.{s}", f"foot.{s}") for s in "LR"},
        # the clavicles with the torso, after the arms: in an arm's block a shrug stood in for
        # raising the arm (similar silhouettes, the shoulder joint 5-10 cm off)
        "torso": span("lumbar", "thoracic", "neck", "head", "clavicle.L", "clavicle.R"),
        "root": tuple(range(space.n_trans)) + span("root"),
    }
    missing = set(range(space.size)) - {i for b in blocks.values() for i in b}
    if missing:
        raise InputError(f"pose space blocks miss parameters {sorted(missing)}")
    distal = {**{f"arm.{s}": span(f"lowerarm01.{s}", f"wrist.{s}") for s in "LR"},
              **{f"leg.{s}": span(f"lowerleg01.{s}", f"foot.{s}") for s in "LR"}}
    return PoseSpace(space.groups, floor, blocks, distal)


def pose_of(space: PoseSpace, x: np.ndarray, z: float) -> Pose:
    t, r = space.to_pose(x, z)
    return Pose(t.astype(np.float32), r.astype(np.float32))


__all__ = ["Group", "MAJOR_JOINTS", "PoseSpace", "make_space", "pose_of"]
