"""The shaped body as a fast rig: numpy forward kinematics and linear blend skinning of the
22 major joints, a decimated proxy mesh for silhouettes, and capsules for self-contact.

Once the shape is fixed (thesis §4.2: "the estimated body shape parameters can be kept
constant"), posing needs no anny call: every anny bone that a pose leaves at identity
moves with its nearest driven ancestor, so the skinning collapses onto the MAJOR_JOINTS.
anny's "local-ref" deltas rotate a bone about its rest head in world-aligned axes carried
by its parent, so the rigid motion of joint c is G_c(x) = G_p(h_c + R_c (x - h_c)), and
the root's is G_0(x) = R_0 x + t. Matches anny's own forward pass to 0.1 mm on average, a few mm at worst (tested).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import Field
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from schemas.errors import InputError
from schemas.params import TaskParams
from tasks.body.joints import INDEX, MAJOR_JOINTS, PARENTS, J
from tasks.body.model import BodyModel, Pose, Shape

#: Body parts that touch at rest (joints and the torso's own segments): their capsules do not
#: count each other's vertices as interpenetration.
_TORSO = ("root", "spine05", "spine04", "spine03", "spine02", "spine01", "neck01", "clavicle.L", "clavicle.R")
_TOUCHING = [
    *[(a, b) for a in _TORSO for b in _TORSO],
    ("head", "neck01"), ("head", "spine01"), ("head", "clavicle.L"), ("head", "clavicle.R"),
    *[(f"upperarm01.{s}", t) for s in "LR" for t in (f"clavicle.{s}", "spine01", "spine02", "neck01")],
    *[(f"upperleg01.{s}", t) for s in "LR" for t in ("root", "spine05", "spine04", "upperleg01.L", "upperleg01.R")],
]


class RigParams(TaskParams):
    """How the fitting rig is built from the shaped body."""

    proxy_faces: int = Field(default=3000, ge=200, description="triangles of the decimated silhouette proxy (anny: 27,420)")
    capsule_quantile: float = Field(default=0.25, gt=0, lt=1, description="capsule radius: this quantile of a part's vertex distances to its bone, so capsules stay inside the skin")
    inflate: bool = Field(default=True, description=(
        "move the proxy's vertices out along their normals by how far it lies inside the full surface "
        "(`proxy_inflation`, ~1-2 mm): its silhouette then covers what the full body's does"))


@dataclass(frozen=True)
class Rig:
    """A shaped body ready to pose.

    vertices (V, 3) float32 [m] rest-pose surface; faces (F, 3) int32; heads (J, 3) float32
    [m] rest joint heads; weights (V, J) float32 skinning weights onto MAJOR_JOINTS (rows sum
    to 1); body_part (V,) int8 dominant major joint; proxy_index (P,) int32 the vertices the
    silhouette proxy uses; proxy_faces (Q, 3) int32 its triangles (indices into proxy_index);
    proxy_rest (P, 3) float32 [m] its rest vertices, moved `proxy_inflate` [m] out along their
    normals: a decimated surface cuts inside the curved one it approximates, and a silhouette
    a percent or two too small makes the fit stand the body nearer the camera;
    capsules: cap_joint (C,) int8 the joint that carries each, cap_p0, cap_p1 (C, 3) float32
    rest end points [m], cap_radius (C,) float32 [m]; cap_ignore (J, J) bool: pairs of parts
    that touch at rest and do not count as interpenetrating. shape: the body shape."""

    shape: Shape
    vertices: np.ndarray
    faces: np.ndarray
    heads: np.ndarray
    weights: np.ndarray
    body_part: np.ndarray
    proxy_index: np.ndarray
    proxy_faces: np.ndarray
    proxy_rest: np.ndarray
    proxy_inflate: float
    cap_joint: np.ndarray
    cap_p0: np.ndarray
    cap_p1: np.ndarray
    cap_radius: np.ndarray
    cap_ignore: np.ndarray

    @property
    def stature(self) -> float:
        """Rest-pose height [m] (top of the head to the soles)."""
        return float(self.vertices[:, 2].max() - self.vertices[:, 2].min())


def major_weights(body: BodyModel) -> np.ndarray:
    """(V, J) float32: anny's skinning weights summed onto the major joint each bone follows."""
    w = body.model.vertex_bone_weights.cpu().numpy().astype(np.float64)
    idx = body.model.vertex_bone_indices.cpu().numpy()
    parents = list(body.model.bone_parents)
    major = {body.bone_labels.index(n): i for i, n in enumerate(MAJOR_JOINTS)}

    def to_major(b: int) -> int:
        while b not in major and b >= 0:
            b = parents[b] if parents[b] is not None else -1
        return major.get(b, 0)

    table = np.asarray([to_major(b) for b in range(len(body.bone_labels))])
    out = np.zeros((w.shape[0], J))
    np.add.at(out, (np.repeat(np.arange(w.shape[0])[:, None], w.shape[1], 1), table[idx]), w)
    out /= np.maximum(out.sum(1, keepdims=True), 1e-12)
    return out.astype(np.float32)


def decimate(vertices: np.ndarray, faces: np.ndarray, target_faces: int) -> tuple[np.ndarray, np.ndarray]:
    """A quadric-decimated copy of the mesh whose vertices are a subset of the original ones:
    (P,) int32 original vertex index per proxy vertex, (Q, 3) int32 proxy triangles."""
    import fast_simplification

    reduction = float(np.clip(1.0 - target_faces / len(faces), 0.0, 0.99))
    pts, tri = fast_simplification.simplify(vertices.astype(np.float32), faces.astype(np.int32), target_reduction=reduction)
    _, index = cKDTree(vertices).query(pts)
    index = index.astype(np.int32)
    # snapping can merge two proxy vertices onto one original: drop the triangles that collapse
    uniq, inverse = np.unique(index, return_inverse=True)
    tri = inverse[tri]
    keep = (tri[:, 0] != tri[:, 1]) & (tri[:, 1] != tri[:, 2]) & (tri[:, 0] != tri[:, 2])
    return uniq.astype(np.int32), tri[keep].astype(np.int32)


def _point_segment_distance(x: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distances (P, C) of points x (P, 3) to segments a-b (C, 3)."""
    ab = b - a
    t = np.einsum("pcj,cj->pc", x[:, None, :] - a[None], ab) / np.maximum((ab * ab).sum(1), 1e-12)
    t = np.clip(t, 0.0, 1.0)
    closest = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(x[:, None, :] - closest, axis=-1)


def _capsules(vertices: np.ndarray, heads: np.ndarray, part: np.ndarray, quantile: float):
    children = {j: [c for c in range(J) if PARENTS[c] == j] for j in range(J)}
    joint, p0, p1, radius = [], [], [], []
    for j, name in enumerate(MAJOR_JOINTS):
        verts = vertices[part == j]
        if len(verts) < 8:
            continue
        kids = children[j]
        if name == "root":  # the pelvis: between the hips
            a = heads[INDEX["upperleg01.L"]]
            b = heads[INDEX["upperleg01.R"]]
        elif kids:
            a, b = heads[j], heads[kids[0]] if len(kids) == 1 else heads[INDEX["neck01"]] if name == "spine01" else heads[kids[0]]
        else:  # a terminal part (head, hands, feet): from the head of the bone to its farthest vertex
            a = heads[j]
            b = verts[np.argmax(np.linalg.norm(verts - a, axis=1))]
            b = a + 0.8 * (b - a)
        d = _point_segment_distance(verts, a[None], b[None])[:, 0]
        joint.append(j)
        p0.append(a)
        p1.append(b)
        radius.append(float(np.quantile(d, quantile)))
    return (np.asarray(joint, np.int8), np.asarray(p0, np.float32), np.asarray(p1, np.float32),
            np.asarray(radius, np.float32))


def cap_ignore_table() -> np.ndarray:
    """(J, J) bool: pairs of body parts exempt from the interpenetration term."""
    out = np.eye(J, dtype=bool)
    for j in range(J):
        if PARENTS[j] >= 0:
            out[j, PARENTS[j]] = out[PARENTS[j], j] = True
    for a, b in _TOUCHING:
        out[INDEX[a], INDEX[b]] = out[INDEX[b], INDEX[a]] = True
    return out


def build_rig(body: BodyModel, shape: Shape, params: RigParams) -> Rig:
    """The rig of `shape`: one anny forward pass at rest, decimation, capsules."""
    rest = body.forward(shape, [Pose.rest()])
    verts = rest.vertices[0]
    heads = rest.joints[0]
    part = body.body_part
    index, tri = decimate(verts, body.faces, params.proxy_faces)
    delta = proxy_inflation(verts, body.faces, index, tri) if params.inflate else 0.0
    proxy = verts[index].astype(np.float64) + delta * surface_normals(verts[index], tri)
    cj, c0, c1, cr = _capsules(verts, heads, part, params.capsule_quantile)
    return Rig(shape=shape, vertices=verts, faces=body.faces, heads=heads, weights=major_weights(body), body_part=part,
               proxy_index=index, proxy_faces=tri, proxy_rest=proxy.astype(np.float32), proxy_inflate=round(float(delta), 6),
               cap_joint=cj, cap_p0=c0, cap_p1=c1, cap_radius=cr, cap_ignore=cap_ignore_table())


def surface_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) float64 area-weighted unit vertex normals of a mesh (outward for anny's winding;
    0 for a vertex no face uses)."""
    v = np.asarray(vertices, np.float64)
    fn = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        n += np.stack([np.bincount(faces[:, k], fn[:, a], minlength=len(v)) for a in range(3)], axis=1)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def proxy_inflation(vertices: np.ndarray, faces: np.ndarray, index: np.ndarray, tri: np.ndarray, mm: float = 1.0) -> float:
    """How far [m] the proxy (vertices[index], triangles `tri`) lies inside the full surface
    (vertices (V, 3) [m], faces), on average: the silhouette area it misses seen from four
    sides 45 degrees apart (orthographic, `mm` millimetres per pixel) over the length of its
    outline."""
    import cv2

    from tasks.body.silhouette import rasterise

    v = np.asarray(vertices, np.float64)
    missed = outline = 0.0
    for yaw in np.radians([0.0, 45.0, 90.0, 135.0]):
        c, s = np.cos(yaw), np.sin(yaw)
        p = np.stack([c * v[:, 0] + s * v[:, 1], v[:, 2]], axis=1)
        uv = (p - p.min(axis=0) + 0.01) / (mm / 1000.0)
        w, h = (int(np.ceil(e)) + 1 for e in uv.max(axis=0) + 0.01 / (mm / 1000.0))
        full = rasterise(uv, faces, w, h).copy()
        prox = rasterise(uv[index], tri, w, h)
        missed += float(full.sum()) - float(prox.sum())
        contours, _ = cv2.findContours(prox, cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
        outline += sum(cv2.arcLength(c, True) for c in contours)
    return max(missed / max(outline, 1.0), 0.0) * mm / 1000.0


def _levels() -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The major joints by depth in the kinematic tree, with their parents."""
    depth = []
    for j in range(J):  # MAJOR_JOINTS lists every parent before its children
        depth.append(0 if PARENTS[j] < 0 else depth[PARENTS[j]] + 1)
    d = np.asarray(depth)
    levels = [np.flatnonzero(d == k) for k in range(d.max() + 1)]
    return levels, [np.asarray([PARENTS[j] for j in js]) for js in levels]


_LEVELS, _LEVEL_PARENTS = _levels()


def joint_transforms(heads: np.ndarray, root_translation: np.ndarray, rotvecs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rigid motions rest -> posed of the J major joints: rotations (J, 3, 3) and translations
    (J, 3) [m], so that a rest point x of joint j goes to R[j] x + t[j]."""
    r = np.asarray(rotvecs, np.float64)
    if r.shape != (J, 3):
        raise InputError(f"rotvecs must have shape ({J}, 3), got {r.shape}")
    local = Rotation.from_rotvec(r).as_matrix()
    h = np.asarray(heads, np.float64)
    # homogeneous 4x4 motions, each joint rotating about its own head: one product per depth
    # of the tree (the same sums, in the same order, as the rotation and translation apart)
    L = np.zeros((J, 4, 4))
    L[:, :3, :3] = local
    L[:, :3, 3] = h - np.einsum("jab,jb->ja", local, h)
    L[:, 3, 3] = 1.0
    G = np.empty((J, 4, 4))
    root = _LEVELS[0]
    G[root] = L[root]
    G[root, :3, 3] += np.asarray(root_translation, np.float64)
    for js, ps in zip(_LEVELS[1:], _LEVEL_PARENTS[1:]):  # a whole depth of the tree at once
        G[js] = G[ps] @ L[js]
    return np.ascontiguousarray(G[:, :3, :3]), np.ascontiguousarray(G[:, :3, 3])


def skin(points: np.ndarray, weights: np.ndarray, GR: np.ndarray, Gt: np.ndarray) -> np.ndarray:
    """Linear blend skinning of rest `points` (P, 3) with `weights` (P, J): (P, 3) float64."""
    M = (weights @ GR.reshape(len(GR), 9)).reshape(-1, 3, 3)  # blended rotations, P x 3 x 3
    return np.einsum("pab,pb->pa", M, points) + weights @ Gt


@dataclass(frozen=True)
class Posed:
    """The rig in one pose: joints (J, 3), proxy vertices (P, 3), capsule ends (C, 3) x 2, [m];
    rot (J, 3, 3), the joints' world rotations (None where not kept)."""

    joints: np.ndarray
    proxy: np.ndarray
    cap_p0: np.ndarray
    cap_p1: np.ndarray
    rot: np.ndarray | None = None


class Poser:
    """Poses one rig fast (the float64 rest data of the proxy cached)."""

    def __init__(self, rig: Rig) -> None:
        self.rig = rig
        self.heads = rig.heads.astype(np.float64)
        self.proxy_rest = rig.proxy_rest.astype(np.float64)
        self.proxy_w = rig.weights[rig.proxy_index].astype(np.float64)
        self.proxy_part = rig.body_part[rig.proxy_index].astype(np.int64)
        self.cap_joint = rig.cap_joint.astype(np.int64)
        self.c0 = rig.cap_p0.astype(np.float64)
        self.c1 = rig.cap_p1.astype(np.float64)
        # per proxy vertex, the capsules it may penetrate (not its own part nor touching ones)
        self.cap_mask = ~rig.cap_ignore[self.proxy_part][:, self.cap_joint]  # P x C
        self.cap_radius = rig.cap_radius.astype(np.float64)
        # a vertex farther than this from a capsule's midpoint cannot be inside it
        self.cap_reach = np.linalg.norm(self.c1 - self.c0, axis=1) / 2 + self.cap_radius
        # P x C: the reach where a vertex may penetrate the capsule, -1 (never) where it may not
        self._reach_or_never = np.where(self.cap_mask, self.cap_reach[None], -1.0)

    def pose(self, root_translation: np.ndarray, rotvecs: np.ndarray) -> Posed:
        GR, Gt = joint_transforms(self.heads, root_translation, rotvecs)
        joints = np.einsum("jab,jb->ja", GR, self.heads) + Gt
        proxy = skin(self.proxy_rest, self.proxy_w, GR, Gt)
        cj = self.cap_joint
        p0 = np.einsum("cab,cb->ca", GR[cj], self.c0) + Gt[cj]
        p1 = np.einsum("cab,cb->ca", GR[cj], self.c1) + Gt[cj]
        return Posed(joints=joints, proxy=proxy, cap_p0=p0, cap_p1=p1, rot=GR)

    def full(self, root_translation: np.ndarray, rotvecs: np.ndarray) -> np.ndarray:
        """(V, 3) float32: every vertex of the body in this pose."""
        GR, Gt = joint_transforms(self.heads, root_translation, rotvecs)
        return skin(self.rig.vertices.astype(np.float64), self.rig.weights.astype(np.float64), GR, Gt).astype(np.float32)

    def penetration(self, posed: Posed) -> np.ndarray:
        """(P,) float64 [m]: how deep each proxy vertex lies inside a capsule of another,
        non-touching body part (0 outside), the thesis' d_p of Eq. 4.6."""
        from scipy.spatial.distance import cdist

        out = np.zeros(len(posed.proxy))
        mid = (posed.cap_p0 + posed.cap_p1) / 2
        # flat indices: np.nonzero of the 2D mask costs ~30x more, and gives the same pairs in the same order
        vi, ci = np.divmod(np.flatnonzero(cdist(posed.proxy, mid) < self._reach_or_never), len(mid))
        if not len(vi):
            return out
        a, b = posed.cap_p0[ci], posed.cap_p1[ci]
        x = posed.proxy[vi]
        ab = b - a
        t = np.clip(np.einsum("ij,ij->i", x - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12), 0.0, 1.0)
        depth = self.cap_radius[ci] - np.linalg.norm(x - (a + t[:, None] * ab), axis=1)
        np.maximum.at(out, vi, np.maximum(depth, 0.0))
        return out


__all__ = ["Posed", "Poser", "Rig", "RigParams", "build_rig", "cap_ignore_table", "decimate", "joint_transforms", "major_weights",
           "proxy_inflation", "skin", "surface_normals"]
