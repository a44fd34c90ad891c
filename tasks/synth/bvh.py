"""BVH motion capture: a reader, forward kinematics and retargeting onto the major joints.

A BVH file is a joint hierarchy (OFFSETs in the file's units, CHANNELS per joint) and a
MOTION block of one line of channel values per frame, rotations in degrees, applied in the
order the channels are listed. Files are Y-up with the actor facing +Z (CMU, MakeHuman
exports); reclothe's world is Z-up with the body facing -Y, so a BVH vector (x, y, z)
becomes (x, -z, y).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from schemas.errors import InputError
from tasks.body.joints import INDEX, MAJOR_JOINTS, J

#: BVH -> world axes (Y-up, facing +Z) -> (Z-up, facing -Y)
AXES = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])


class BVHError(InputError):
    def __init__(self, path: str, line: int, message: str):
        super().__init__(f"{path}:{line}: {message}")
        self.path, self.line = path, line


@dataclass(frozen=True)
class BVH:
    """names (K,) joint names; parents (K,) int (-1 root); offsets (K, 3) float64 [file units];
    channels: per joint the channel names; motion (F, C) float64 channel values; frame_time [s]."""

    names: tuple[str, ...]
    parents: tuple[int, ...]
    offsets: np.ndarray
    channels: tuple[tuple[str, ...], ...]
    motion: np.ndarray
    frame_time: float
    end_offsets: np.ndarray | None = None  # (K, 3): each joint's End Site offset, NaN if it has none

    @property
    def frames(self) -> int:
        return int(self.motion.shape[0])


_CHANNELS = {"Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation"}


def parse_bvh(text: str, path: str = "<bvh>") -> BVH:
    """Parse BVH text; BVHError names the line of the first problem."""
    lines = text.splitlines()
    names: list[str] = []
    parents: list[int] = []
    offsets: list[list[float]] = []
    channels: list[tuple[str, ...]] = []
    stack: list[int] = []
    ends: dict[int, list[float]] = {}
    i = 0

    def tokens(k: int) -> list[str]:
        return lines[k].split()

    while i < len(lines) and not lines[i].strip():
        i += 1
    if i >= len(lines) or tokens(i)[:1] != ["HIERARCHY"]:
        raise BVHError(path, i + 1, "expected HIERARCHY")
    i += 1
    pending_end = False
    while i < len(lines):
        t = tokens(i)
        if not t:
            i += 1
            continue
        head = t[0]
        if head in ("ROOT", "JOINT"):
            if len(t) < 2:
                raise BVHError(path, i + 1, f"{head} needs a name")
            names.append(" ".join(t[1:]))
            parents.append(stack[-1] if stack else -1)
            offsets.append([0.0, 0.0, 0.0])
            channels.append(())
        elif head == "End":
            pending_end = True
        elif head == "{":
            if pending_end:
                stack.append(-2 - stack[-1])  # an end site: remembers its joint as -2 - index
                pending_end = False
            else:
                if not names:
                    raise BVHError(path, i + 1, "'{' before any ROOT")
                stack.append(len(names) - 1)
        elif head == "}":
            if not stack:
                raise BVHError(path, i + 1, "unbalanced '}'")
            stack.pop()
        elif head == "OFFSET":
            try:
                vals = [float(x) for x in t[1:4]]
            except ValueError:
                raise BVHError(path, i + 1, f"OFFSET needs 3 numbers, got {' '.join(t[1:])!r}") from None
            if len(vals) != 3:
                raise BVHError(path, i + 1, f"OFFSET needs 3 numbers, got {len(vals)}")
            if stack and stack[-1] >= 0:
                offsets[stack[-1]] = vals
            elif stack:
                ends[-2 - stack[-1]] = vals
        elif head == "CHANNELS":
            try:
                n = int(t[1])
            except (IndexError, ValueError):
                raise BVHError(path, i + 1, "CHANNELS needs a count") from None
            ch = tuple(t[2:])
            if len(ch) != n or not set(ch) <= _CHANNELS:
                raise BVHError(path, i + 1, f"CHANNELS {n}: expected {n} of {sorted(_CHANNELS)}, got {list(ch)}")
            if not stack or stack[-1] < 0:
                raise BVHError(path, i + 1, "CHANNELS outside a joint")
            channels[stack[-1]] = ch
        elif head == "MOTION":
            if stack:
                raise BVHError(path, i + 1, "MOTION inside an open '{'")
            break
        else:
            raise BVHError(path, i + 1, f"unexpected {head!r} in HIERARCHY")
        i += 1
    if i >= len(lines) or not names:
        raise BVHError(path, i, "no MOTION section (or no joints)")
    i += 1
    try:
        frames = int(lines[i].split(":")[1]) if lines[i].strip().startswith("Frames:") else None
        frame_time = float(lines[i + 1].split(":")[1]) if lines[i + 1].strip().startswith("Frame Time:") else None
    except (IndexError, ValueError):
        frames = frame_time = None
    if frames is None or frame_time is None or frame_time <= 0:
        raise BVHError(path, i + 1, "expected 'Frames: N' and 'Frame Time: seconds' after MOTION")
    width = sum(len(c) for c in channels)
    rows = []
    for k in range(i + 2, len(lines)):
        if not lines[k].strip():
            continue
        try:
            row = [float(x) for x in lines[k].split()]
        except ValueError:
            raise BVHError(path, k + 1, "motion values must be numbers") from None
        if len(row) != width:
            raise BVHError(path, k + 1, f"expected {width} channel values, got {len(row)}")
        rows.append(row)
    if len(rows) != frames:
        raise BVHError(path, len(lines), f"header says {frames} frames, the file has {len(rows)}")
    end = np.full((len(names), 3), np.nan)
    for k, v in ends.items():
        end[k] = v
    return BVH(tuple(names), tuple(parents), np.asarray(offsets, float), tuple(channels),
               np.asarray(rows, float).reshape(len(rows), width), frame_time, end)


def read_bvh(path: str | Path) -> BVH:
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise InputError(f"{p}: cannot read BVH: {exc.strerror or exc}") from None
    return parse_bvh(text, str(p))


def forward_kinematics(bvh: BVH, frames: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Global joint rotations (F, K, 3, 3) and positions (F, K, 3) [file units], BVH axes."""
    idx = np.arange(bvh.frames) if frames is None else np.asarray(frames)
    K = len(bvh.names)
    F = len(idx)
    rot = np.zeros((F, K, 3, 3))
    pos = np.zeros((F, K, 3))
    col = 0
    for k in range(K):
        ch = bvh.channels[k]
        vals = bvh.motion[idx, col:col + len(ch)]
        col += len(ch)
        local_t = np.broadcast_to(bvh.offsets[k], (F, 3)).copy()
        rot_axes = "".join(c[0] for c in ch if c.endswith("rotation"))
        rot_vals = np.stack([vals[:, j] for j, c in enumerate(ch) if c.endswith("rotation")], axis=1) if rot_axes else None
        for j, c in enumerate(ch):
            if c.endswith("position"):
                local_t[:, "XYZ".index(c[0])] += vals[:, j]
        local_r = Rotation.from_euler(rot_axes.upper(), rot_vals, degrees=True).as_matrix() if rot_axes else np.broadcast_to(np.eye(3), (F, 3, 3))
        p = bvh.parents[k]
        if p < 0:
            rot[:, k] = local_r
            pos[:, k] = local_t
        else:
            rot[:, k] = rot[:, p] @ local_r
            pos[:, k] = pos[:, p] + np.einsum("fij,fj->fi", rot[:, p], local_t)
    return rot, pos


#: BVH joint names -> major joint, for the CMU (LeftUpLeg, LeftArm...), MotionBuilder-style
#: (LeftHip, LeftShoulder, LeftElbow...) and MakeHuman/MocapNET (lhip, lshoulder, lelbow...)
#: skeletons. Names are compared lower-case without '_', ' ' or a 'namespace:' prefix.
NAME_MAP: dict[str, str] = {
    "hips": "root", "hip": "root", "pelvis": "root",
    "lowerback": "spine04", "abdomen": "spine04", "spine": "spine03", "chest": "spine03",
    "spine1": "spine01", "chest2": "spine01", "upperchest": "spine01",
    "neck": "neck01", "neck1": "neck01", "head": "head",
}
for _side, _s in (("left", "L"), ("right", "R")):
    for _names, _joint in (
        (("collar", "clavicle"), "clavicle"),
        (("arm", "upperarm", "shldr"), "upperarm01"),
        (("forearm", "elbow", "lowerarm"), "lowerarm01"),
        (("hand", "wrist"), "wrist"),
        (("upleg", "thigh", "upperleg"), "upperleg01"),
        (("leg", "knee", "shin", "lowerleg"), "lowerleg01"),
        (("foot", "ankle"), "foot"),
    ):
        for _n in _names:
            NAME_MAP[f"{_side}{_n}"] = f"{_joint}.{_s}"
            NAME_MAP[f"{_side[0]}{_n}"] = f"{_joint}.{_s}"


def _key(name: str) -> str:
    return name.split(":")[-1].lower().replace("_", "").replace(" ", "")


def joint_map(bvh: BVH) -> dict[str, int]:
    """major joint -> BVH joint index (first match in the file's order).

    "Shoulder" is a clavicle in CMU files but an upper arm where the file also has a collar
    joint; "hip" is the thigh where the file has a separate buttock joint or hips root."""
    keys = [_key(n) for n in bvh.names]
    collar = any(k.endswith("collar") for k in keys)
    out: dict[str, int] = {}
    for k, key in enumerate(keys):
        if bvh.parents[k] < 0:
            target = "root"
        elif key in ("leftshoulder", "lshoulder", "rightshoulder", "rshoulder"):
            side = "L" if key.startswith("l") else "R"
            target = f"upperarm01.{side}" if collar else f"clavicle.{side}"
        elif key in ("lefthip", "lhip", "righthip", "rhip"):
            target = f"upperleg01.{'L' if key.startswith('l') else 'R'}"
        else:
            target = NAME_MAP.get(key)
        if target and target not in out:
            out[target] = k
    return out


def _bone_direction(bvh: BVH, k: int, child: int | None) -> np.ndarray | None:
    """Unit rest direction of BVH joint k's bone (file axes): towards `child` if given, else
    its only child or its End Site."""
    if child is not None:
        d = np.zeros(3)
        c = child
        while c != k and c >= 0:  # the child may sit several file joints below
            d += bvh.offsets[c]
            c = bvh.parents[c]
        if c == k and np.linalg.norm(d) > 1e-9:
            return d / np.linalg.norm(d)
    kids = [c for c, p in enumerate(bvh.parents) if p == k and np.linalg.norm(bvh.offsets[c]) > 1e-9]
    if len(kids) == 1:
        return bvh.offsets[kids[0]] / np.linalg.norm(bvh.offsets[kids[0]])
    if not kids and bvh.end_offsets is not None and np.isfinite(bvh.end_offsets[k]).all():
        e = bvh.end_offsets[k]
        return e / np.linalg.norm(e) if np.linalg.norm(e) > 1e-9 else None
    return None


#: Limb bones whose rest direction is matched to the capture's (the body's A-pose arms meet a
#: T-posed file), each with the joint its bone points at.
_LIMBS = {
    "upperarm01.L": "lowerarm01.L", "lowerarm01.L": "wrist.L", "upperarm01.R": "lowerarm01.R", "lowerarm01.R": "wrist.R",
    "upperleg01.L": "lowerleg01.L", "lowerleg01.L": "foot.L", "upperleg01.R": "lowerleg01.R", "lowerleg01.R": "foot.R",
}


def _align(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The shortest-arc rotation matrix taking unit vector a onto b."""
    r, _ = Rotation.align_vectors(b[None], a[None])
    return r.as_matrix()


@dataclass(frozen=True)
class Motion:
    """Retargeted motion: rotvecs (F, J, 3) float32 [rad] in local-ref form; root (F, 3)
    float32 [m] pelvis positions (Z up); fps."""

    rotvecs: np.ndarray
    root: np.ndarray
    fps: float


def retarget(bvh: BVH, rest_joints: np.ndarray, frames: np.ndarray | None = None) -> Motion:
    """Carry the BVH's motion onto the body whose rest-pose major-joint heads are `rest_joints` (J, 3).

    Each mapped bone's world rotation relative to the BVH's zero pose is re-applied after a
    fixed correction that turns the body's rest bone onto the BVH rest bone (so an A-posed
    body follows a T-posed capture), then expressed as local-ref rotations: each joint's
    rotation relative to its parent's world rotation, in world-aligned axes. Joints the
    file lacks stay at rest relative to their parent. Translations scale by leg length.
    """
    m = joint_map(bvh)
    if "root" not in m:
        raise InputError(f"BVH has no hips/root joint among {list(bvh.names)[:10]}...")
    rot, pos = forward_kinematics(bvh, frames)
    F = rot.shape[0]
    # zero pose of the file: all channels 0 -> offsets only; rest rotations are identity then
    zero = BVH(bvh.names, bvh.parents, bvh.offsets, bvh.channels, np.zeros((1, bvh.motion.shape[1])), bvh.frame_time, bvh.end_offsets)
    zrot, zpos = forward_kinematics(zero)
    W = np.repeat(np.eye(3)[None, None], F, axis=1).repeat(J, axis=0).transpose(1, 0, 2, 3).copy()  # F x J x 3 x 3
    from tasks.body.joints import PARENTS

    for name, k in m.items():
        j = INDEX[name]
        D = AXES @ (rot[:, k] @ np.linalg.inv(zrot[0, k])) @ AXES.T  # world delta, our axes
        C = np.eye(3)
        if name in _LIMBS:
            d_bvh = _bone_direction(bvh, k, m.get(_LIMBS[name]))
            d_body = rest_joints[INDEX[_LIMBS[name]]] - rest_joints[j]
            if d_bvh is not None and np.linalg.norm(d_body) > 1e-6:
                d_bvh_world = AXES @ (zrot[0, k] @ d_bvh)
                C = _align(d_body / np.linalg.norm(d_body), d_bvh_world / np.linalg.norm(d_bvh_world))
        W[:, j] = D @ C
    # joints the file does not drive follow their parent rigidly
    for j in range(J):
        if MAJOR_JOINTS[j] not in m and PARENTS[j] >= 0:
            W[:, j] = W[:, PARENTS[j]]
    local = np.empty_like(W)
    for j in range(J):
        p = PARENTS[j]
        local[:, j] = W[:, j] if p < 0 else np.linalg.inv(W[:, p]) @ W[:, j]
    rotvecs = Rotation.from_matrix(local.reshape(-1, 3, 3)).as_rotvec().reshape(F, J, 3)
    # scale: the file's hip-to-foot length against the body's
    leg_file = None
    if "upperleg01.L" in m and "foot.L" in m:
        leg_file = np.linalg.norm(zpos[0, m["foot.L"]] - zpos[0, m["upperleg01.L"]])
    leg_body = np.linalg.norm(rest_joints[INDEX["foot.L"]] - rest_joints[INDEX["upperleg01.L"]])
    scale = leg_body / leg_file if leg_file else 0.01
    root = (pos[:, m["root"]] - pos[:1, m["root"]] * np.array([1, 0, 1])) @ AXES.T * scale
    return Motion(rotvecs=rotvecs.astype(np.float32), root=root.astype(np.float32), fps=1.0 / bvh.frame_time)


def resample(motion_len: int, file_fps: float, fps: float, start: int = 0, stop: int | None = None) -> np.ndarray:
    """Frame indices of the file for a clip at `fps` from `start` to `stop` (file frames)."""
    stop = motion_len if stop is None else min(stop, motion_len)
    if stop <= start:
        raise InputError(f"BVH clip [{start}, {stop}) is empty (the file has {motion_len} frames)")
    step = file_fps / fps
    return np.arange(start, stop - 1e-9, step).round().astype(int).clip(0, motion_len - 1)
