"""What an artist takes away from the body stage: the motion as BVH, the animated body as a
skinned glTF, the camera as JSON; plus the numbers and pictures evaluation shows.

Axes: reclothe's world is Z up, metres. BVH and glTF are Y up by convention, so both files
use (x, z, -y) and BVH uses centimetres.
"""

from __future__ import annotations

import json
import struct

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from schemas.errors import InputError
from tasks.body.joints import MAJOR_JOINTS, PARENTS, J
from tasks.body.rig import Poser, Rig
from tasks.camera import Camera

#: world (Z up) -> Y-up file axes
_C = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])


def _check(trans: np.ndarray, rotvecs: np.ndarray) -> int:
    t, r = np.asarray(trans), np.asarray(rotvecs)
    if t.ndim != 2 or t.shape[1] != 3 or r.shape != (len(t), J, 3):
        raise InputError(f"motion: expected translations (N, 3) and rotvecs (N, {J}, 3), got {t.shape} and {r.shape}")
    if not len(t):
        raise InputError("motion: no frames to export")
    return len(t)


def _end_offset(rig: Rig, j: int) -> np.ndarray:
    """A terminal joint's end: its capsule's far end."""
    k = np.flatnonzero(rig.cap_joint == j)
    return (rig.cap_p1[k[0]] - rig.heads[j]) if len(k) else np.array([0.0, 0.0, 0.05])


def motion_bvh(rig: Rig, trans: np.ndarray, rotvecs: np.ndarray, fps: float) -> str:
    """A BVH of the 22 major joints: rest offsets from the fitted shape [cm], ZXY Euler
    channels [deg] equal to the local-ref rotations (rest axes are world-aligned)."""
    n = _check(trans, rotvecs)
    children = {j: [c for c in range(J) if PARENTS[c] == j] for j in range(J)}
    heads = rig.heads.astype(np.float64)
    lines = ["HIERARCHY"]

    def off(v: np.ndarray) -> str:
        w = _C @ v * 100.0
        return f"{w[0]:.4f} {w[1]:.4f} {w[2]:.4f}"

    def emit(j: int, depth: int) -> None:
        pad = "  " * depth
        p = PARENTS[j]
        if p < 0:
            lines.append(f"ROOT {MAJOR_JOINTS[j]}")
        else:
            lines.append(f"{pad}JOINT {MAJOR_JOINTS[j]}")
        lines.append(pad + "{")
        lines.append(f"{pad}  OFFSET {off(heads[j] - heads[p]) if p >= 0 else '0.0000 0.0000 0.0000'}")
        ch = "6 Xposition Yposition Zposition Zrotation Xrotation Yrotation" if p < 0 else "3 Zrotation Xrotation Yrotation"
        lines.append(f"{pad}  CHANNELS {ch}")
        for c in children[j]:
            emit(c, depth + 1)
        if not children[j]:
            lines.extend([f"{pad}  End Site", f"{pad}  {{", f"{pad}    OFFSET {off(_end_offset(rig, j))}", f"{pad}  }}"])
        lines.append(pad + "}")

    emit(0, 0)
    lines += ["MOTION", f"Frames: {n}", f"Frame Time: {1.0 / fps:.6f}"]
    order = []

    def walk(j: int) -> None:
        order.append(j)
        for c in children[j]:
            walk(c)

    walk(0)
    for i in range(n):
        R = Rotation.from_rotvec(np.asarray(rotvecs[i], np.float64)).as_matrix()
        R = _C @ R @ _C.T
        eul = Rotation.from_matrix(R).as_euler("ZXY", degrees=True)
        root_pos = _C @ (Rotation.from_rotvec(rotvecs[i][0]).as_matrix() @ heads[0] + trans[i]) * 100.0
        vals = list(root_pos)
        for j in order:
            vals += list(eul[j])
        lines.append(" ".join(f"{v:.4f}" for v in vals))
    return "\n".join(lines) + "\n"


def animated_gltf(rig: Rig, trans: np.ndarray, rotvecs: np.ndarray, fps: float) -> bytes:
    """A binary glTF 2.0 (.glb): the fitted body skinned to the 22 major joints (4 weights
    per vertex) with one animation of the fitted motion (joint rotations, root translation)."""
    n = _check(trans, rotvecs)
    heads = rig.heads.astype(np.float64)
    V = (rig.vertices.astype(np.float64) @ _C.T).astype(np.float32)
    F = rig.faces.astype(np.uint32)
    w = rig.weights.astype(np.float64)
    top = np.argsort(-w, axis=1)[:, :4]
    tw = np.take_along_axis(w, top, 1)
    tw /= np.maximum(tw.sum(1, keepdims=True), 1e-12)
    joints4 = top.astype(np.uint16)
    weights4 = tw.astype(np.float32)
    # node j's local transform: translation = rest offset from the parent, rotation = the
    # local-ref rotation (rest axes world-aligned); inverse bind = translate(-rest head)
    ibm = np.tile(np.eye(4, dtype=np.float32), (J, 1, 1))
    hc = heads @ _C.T
    ibm[:, :3, 3] = -hc
    times = (np.arange(n) / fps).astype(np.float32)
    quats = np.zeros((J, n, 4), np.float32)
    for j in range(J):
        R = Rotation.from_rotvec(np.asarray(rotvecs[:, j], np.float64)).as_matrix()
        quats[j] = Rotation.from_matrix(_C @ R @ _C.T).as_quat().astype(np.float32)  # x, y, z, w as glTF wants
    root_t = np.stack([_C @ (Rotation.from_rotvec(rotvecs[i][0]).as_matrix() @ heads[0] + trans[i]) for i in range(n)]).astype(np.float32)
    blobs: list[bytes] = []
    views, accessors = [], []

    def add(arr: np.ndarray, ctype: int, typ: str, target: int | None = None, minmax: bool = False) -> int:
        data = np.ascontiguousarray(arr).tobytes()
        offset = sum(len(b) for b in blobs)
        blobs.append(data + b"\0" * (-len(data) % 4))
        view = {"buffer": 0, "byteOffset": offset, "byteLength": len(data)}
        if target:
            view["target"] = target
        views.append(view)
        acc = {"bufferView": len(views) - 1, "componentType": ctype, "count": int(arr.shape[0]), "type": typ}
        if minmax:
            acc["min"] = np.asarray(arr).min(0).reshape(-1).tolist()
            acc["max"] = np.asarray(arr).max(0).reshape(-1).tolist()
        accessors.append(acc)
        return len(accessors) - 1

    pos = add(V, 5126, "VEC3", 34962, minmax=True)
    jnt = add(joints4, 5123, "VEC4", 34962)
    wgt = add(weights4, 5126, "VEC4", 34962)
    idx = add(F.reshape(-1), 5125, "SCALAR", 34963)
    inv = add(ibm.transpose(0, 2, 1).reshape(J, 16), 5126, "MAT4")  # column-major
    t_in = add(times, 5126, "SCALAR", minmax=True)
    nodes = []
    for j in range(J):
        p = PARENTS[j]
        node = {"name": MAJOR_JOINTS[j], "translation": (hc[j] - (hc[p] if p >= 0 else 0)).tolist()}
        kids = [c for c in range(J) if PARENTS[c] == j]
        if kids:
            node["children"] = kids
        nodes.append(node)
    nodes.append({"name": "body", "mesh": 0, "skin": 0})
    channels, samplers = [], []
    for j in range(J):
        samplers.append({"input": t_in, "output": add(quats[j], 5126, "VEC4"), "interpolation": "LINEAR"})
        channels.append({"sampler": len(samplers) - 1, "target": {"node": j, "path": "rotation"}})
    samplers.append({"input": t_in, "output": add(root_t, 5126, "VEC3"), "interpolation": "LINEAR"})
    channels.append({"sampler": len(samplers) - 1, "target": {"node": 0, "path": "translation"}})
    binary = b"".join(blobs)
    doc = {
        "asset": {"version": "2.0", "generator": "reclothe"},
        "scene": 0, "scenes": [{"nodes": [0, J]}], "nodes": nodes,
        "meshes": [{"name": "body", "primitives": [{"attributes": {"POSITION": pos, "JOINTS_0": jnt, "WEIGHTS_0": wgt}, "indices": idx}]}],
        "skins": [{"joints": list(range(J)), "inverseBindMatrices": inv, "skeleton": 0}],
        "animations": [{"name": "fitted motion", "channels": channels, "samplers": samplers}],
        "buffers": [{"byteLength": len(binary)}], "bufferViews": views, "accessors": accessors,
    }
    js = json.dumps(doc, separators=(",", ":")).encode()
    js += b" " * (-len(js) % 4)
    body = struct.pack("<II", len(js), 0x4E4F534A) + js + struct.pack("<II", len(binary), 0x004E4942) + binary
    return struct.pack("<III", 0x46546C67, 2, 12 + len(body)) + body


def camera_json(camera: Camera, frames: list[int]) -> dict:
    """Per frame K, R, t (world -> camera, OpenCV axes, world Z up, metres) and the image size."""
    return {"width": camera.width, "height": camera.height, "convention": "x_cam = R x_world + t; pixel ~ K x_cam; pixel (0, 0) centre at (0.5, 0.5)",
            "frames": {str(f): {"K": camera.K[f].tolist(), "R": camera.R[f].tolist(), "t": camera.t[f].tolist()} for f in frames}}


def overlay(frame: np.ndarray, model: np.ndarray, actor: np.ndarray | None = None) -> np.ndarray:
    """(H, W, 3) uint8: the frame with the fitted silhouette tinted and outlined (green), the
    actor's mask outlined (red)."""
    out = frame.copy()
    m = model.astype(bool)
    out[m] = (0.6 * out[m] + 0.4 * np.array([60, 220, 90])).astype(np.uint8)
    for mask, colour in ((model, (40, 255, 60)), (actor, (255, 40, 40))):
        if mask is None:
            continue
        cs, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(out, cs, -1, colour, max(1, frame.shape[0] // 360))
    return out


def contact_sheet_overlay(frames: list[np.ndarray], models: list[np.ndarray], labels: list[int],
                          actors: list[np.ndarray] | None = None) -> np.ndarray:
    from tasks.ingest.contact import ContactSheetParams, contact_sheet

    tiles = [overlay(f, m, actors[i] if actors else None) for i, (f, m) in enumerate(zip(frames, models))]
    return contact_sheet(tiles, ContactSheetParams(labels=tuple(labels)))


def shape_errors(rig: Rig, truth_vertices: np.ndarray, truth_heads: np.ndarray) -> dict[str, float]:
    """Shape error of a fitted rig against the true rest body (same topology): the mean vertex
    distance [mm] with both bodies in the T-pose, feet on the floor, and the stature error
    [cm]. truth_vertices (V, 3), truth_heads (J, 3) [m] at rest."""
    import dataclasses

    from tasks.synth.poses import preset

    tv = np.asarray(truth_vertices, np.float32)
    if tv.shape != rig.vertices.shape:
        raise InputError(f"shape_errors: true vertices {tv.shape} do not match the rig's {rig.vertices.shape}")
    truth = dataclasses.replace(rig, vertices=tv, heads=np.asarray(truth_heads, np.float32))
    r = preset("t_pose")
    a = Poser(rig).full(np.zeros(3), r)
    b = Poser(truth).full(np.zeros(3), r)
    a[:, 2] -= a[:, 2].min()
    b[:, 2] -= b[:, 2].min()
    return {"tpose_vertex_mm": round(float(np.linalg.norm(a - b, axis=1).mean() * 1000), 2),
            "stature_cm": round(rig.stature * 100, 2), "stature_true_cm": round(truth.stature * 100, 2),
            "stature_error_cm": round((rig.stature - truth.stature) * 100, 2)}


__all__ = ["animated_gltf", "camera_json", "contact_sheet_overlay", "motion_bvh", "overlay", "shape_errors"]
