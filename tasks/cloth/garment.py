"""Garments in the body's rest pose: procedural ones cut from the body, newton's shirt, user meshes.

Procedural garments (T-shirt, long-sleeved shirt, dress) are cut from the shaped body at rest
by anny's skinning groups (the major joint each vertex moves with) and a few planes: a collar
that dips at the front, sleeve cuts perpendicular to the arm bones, a hem. The kept surface's
open boundaries are snapped onto the cut planes (straight hems and cuffs instead of the mesh's
staircase), offset from the skin by the garment's ease, extended by a flared skirt of rings
below the hips for the dress (stitched to the bodice's hem loop, widened wherever the legs
reach out), subdivided once (anny's torso quads are ~2 cm; cloth wants ~1 cm) and pushed out
of the body wherever the offset surfaces of arm and torso cross in the armpits.

Frame: the body's rest frame (Z up, metres, front -Y, the body's left +X).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydantic import Field

from schemas.errors import InputError
from schemas.garment import BUILTIN_GARMENTS, GarmentSpec, Material
from schemas.params import TaskParams
from schemas.task import task
from tasks.body.joints import INDEX
from tasks.body.model import BodyModel, Shape
from tasks.body.rig import Rig, RigParams, build_rig, surface_normals

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Garment:
    """A garment at rest on the body.

    vertices (N, 3) float32 [m] in the body's rest frame; faces (M, 3) int32 (outward winding);
    uv (T, 2) float32 and uv_faces (M, 3) int32: texture coordinates per face corner
    (cylindrical about the body's axis, 1 unit = 1 m of height; seams split); name: the
    built-in name or the file's; material: what it is made of."""

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    uv_faces: np.ndarray
    material: Material


class GarmentParams(TaskParams):
    """How a garment is placed on the body."""

    spec: GarmentSpec = GarmentSpec()
    subdivide: int = Field(default=1, ge=0, le=2, description="midpoint subdivisions of procedural garments (each x4 triangles)")
    push_gap: float = Field(default=0.006, ge=0, le=0.05, description="garment vertices nearer the skin than this (or inside) are pushed out to it [m]")
    relax: int = Field(default=6, ge=0, le=50, description="rounds of smoothing and push-out after the first push-out (evens the armpits' triangles)")
    smooth: int = Field(default=4, ge=0, le=50, description="Taubin smoothing iterations of procedural garments (removes the body's small bumps)")


# --------------------------------------------------------------------------------------
# procedural garments
_TORSO = ("root", "spine05", "spine04", "spine03", "spine02", "spine01", "neck01", "clavicle.L", "clavicle.R",
          "upperleg01.L", "upperleg01.R")

#: per kind: sleeve end as a fraction along the upper arm (< 1) or the forearm (1 + fraction),
#: hem height as a fraction of the way from the pelvis to the knees, skirt (dress)
_KINDS: dict[str, dict[str, float]] = {
    "tshirt": {"sleeve": 0.45, "hem": 0.12, "skirt": 0.0},
    "longsleeve": {"sleeve": 1.9, "hem": 0.12, "skirt": 0.0},
    "dress": {"sleeve": 0.06, "hem": 0.0, "skirt": 1.0},
}


def vertex_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """(V, 3) float64 unit area-weighted vertex normals of the mesh (v (V, 3), f (F, 3)); 0 for an unused vertex."""
    return surface_normals(v, f)


def _cut_field(rig: Rig, kind: str) -> np.ndarray:
    """(V,) float64: < 0 where the garment covers the body, +inf for parts it never covers;
    finite values are signed distances to the nearest cut plane [m]."""
    spec = _KINDS[kind]
    v = rig.vertices.astype(np.float64)
    h = rig.heads.astype(np.float64)
    part = rig.body_part
    f = np.full(len(v), np.inf)
    torso = np.isin(part, [INDEX[n] for n in _TORSO])
    pelvis, knee = h[INDEX["root"], 2], 0.5 * (h[INDEX["lowerleg01.L"], 2] + h[INDEX["lowerleg01.R"], 2])
    neck = h[INDEX["neck01"]]
    z_hem = pelvis - spec["hem"] * (pelvis - knee)
    n_collar = np.array([0.0, -0.55, 1.0]) / np.hypot(0.55, 1.0)  # dips at the front (-Y)
    collar = (v - (neck + [0.0, 0.0, -0.015])) @ n_collar
    f[torso] = np.maximum(collar[torso], z_hem - v[torso, 2])
    for side in ("L", "R"):
        sh, el, wr = h[INDEX[f"upperarm01.{side}"]], h[INDEX[f"lowerarm01.{side}"]], h[INDEX[f"wrist.{side}"]]
        upper = part == INDEX[f"upperarm01.{side}"]
        lower = part == INDEX[f"lowerarm01.{side}"]
        s = spec["sleeve"]
        if s < 1.0:
            d = (el - sh) / np.linalg.norm(el - sh)
            f[upper] = (v[upper] - sh) @ d - s * np.linalg.norm(el - sh)
        else:
            d = (wr - el) / np.linalg.norm(wr - el)
            f[upper] = -1.0
            f[lower] = (v[lower] - el) @ d - (s - 1.0) * np.linalg.norm(wr - el)
    return f


def _largest_component(faces: np.ndarray) -> np.ndarray:
    import trimesh

    comps = trimesh.graph.connected_components(trimesh.geometry.faces_to_edges(faces), min_len=1)
    if not len(comps):
        return faces
    keep = max(comps, key=len)
    mask = np.isin(faces, keep).all(axis=1)
    return faces[mask]


def boundary_loops(faces: np.ndarray) -> list[np.ndarray]:
    """The open boundary loops of a triangle mesh, each (k,) int vertex indices in the order
    of the faces' winding (a boundary edge a->b belongs to a face that runs a->b)."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    key = {(int(a), int(b)) for a, b in e}
    nxt: dict[int, int] = {}
    for a, b in e:
        if (int(b), int(a)) not in key:
            nxt[int(a)] = int(b)
    loops, seen = [], set()
    for start in list(nxt):
        if start in seen:
            continue
        loop, cur = [], start
        while cur not in seen and cur in nxt:
            seen.add(cur)
            loop.append(cur)
            cur = nxt[cur]
        if len(loop) >= 3:
            loops.append(np.asarray(loop))
    return loops


def _snap_boundary(v: np.ndarray, faces_all: np.ndarray, kept: np.ndarray, field: np.ndarray) -> np.ndarray:
    """Move the kept surface's boundary vertices onto the cut planes: each goes to the mean of
    the zero crossings along its edges to removed vertices (finite field values only)."""
    out = v.copy()
    e = np.concatenate([faces_all[:, [0, 1]], faces_all[:, [1, 2]], faces_all[:, [2, 0]]])
    e = np.unique(np.sort(e, axis=1), axis=0)
    e = np.concatenate([e, e[:, ::-1]])
    a, b = e[:, 0], e[:, 1]
    sel = kept[a] & ~kept[b] & np.isfinite(field[b]) & np.isfinite(field[a])
    a, b = a[sel], b[sel]
    t = field[a] / (field[a] - field[b])
    target = v[a] + t[:, None] * (v[b] - v[a])
    acc = np.zeros_like(v)
    cnt = np.zeros(len(v))
    np.add.at(acc, a, target)
    np.add.at(cnt, a, 1.0)
    moved = cnt > 0
    out[moved] = acc[moved] / cnt[moved, None]
    return out


def _skirt(v: np.ndarray, f: np.ndarray, rig: Rig, ease: float) -> tuple[np.ndarray, np.ndarray]:
    """Rings extruded down from the bodice's lowest boundary loop to just above the knees,
    flaring out and never closer than `ease` to the legs."""
    loops = boundary_loops(f)
    hem = min(loops, key=lambda lp: v[lp, 2].mean())
    h = rig.heads.astype(np.float64)
    knee = 0.5 * (h[INDEX["lowerleg01.L"], 2] + h[INDEX["lowerleg01.R"], 2])
    ring0 = v[hem]
    centre = ring0.mean(axis=0)
    spacing = float(np.median(np.linalg.norm(np.diff(ring0, axis=0), axis=1)))
    z0 = float(ring0[:, 2].mean())
    z_end = knee + 0.06
    n_rings = max(2, int(np.ceil((z0 - z_end) / spacing)))
    radial = ring0[:, :2] - centre[:2]
    rho0 = np.linalg.norm(radial, axis=1)
    u = radial / np.maximum(rho0[:, None], 1e-9)
    legs = np.isin(rig.body_part, [INDEX[n] for n in ("upperleg01.L", "upperleg01.R", "lowerleg01.L", "lowerleg01.R")])
    lv = rig.vertices[legs].astype(np.float64)
    verts = [v]
    prev = hem
    faces = [f]
    base = len(v)
    for k in range(1, n_rings + 1):
        s = k / n_rings
        z = z0 + (z_end - z0) * s
        band = lv[np.abs(lv[:, 2] - z) < spacing]
        reach = (band[:, :2] - centre[:2]) @ u.T if len(band) else np.zeros((1, len(u)))
        need = reach.max(axis=0) + ease
        rho = np.maximum(rho0 * (1.0 + 0.35 * s), need)
        rho = np.convolve(np.concatenate([rho[-2:], rho, rho[:2]]), np.ones(5) / 5, mode="valid")  # smooth along the ring
        ring = np.column_stack([centre[0] + u[:, 0] * rho, centre[1] + u[:, 1] * rho, np.full(len(u), z)])
        idx = np.arange(base, base + len(ring))
        nxt_prev, nxt_idx = np.roll(prev, -1), np.roll(idx, -1)
        # the boundary runs a->b along the existing faces: new faces run b->a
        faces.append(np.column_stack([nxt_prev, prev, idx]))
        faces.append(np.column_stack([nxt_prev, idx, nxt_idx]))
        verts.append(ring)
        prev, base = idx, base + len(ring)
    return np.concatenate(verts), np.concatenate(faces).astype(np.int64)


def collapse_short_edges(v: np.ndarray, f: np.ndarray, ratio: float = 0.6) -> tuple[np.ndarray, np.ndarray]:
    """Merge the ends of edges shorter than `ratio` x the median edge (anny is denser at the
    face, nipples, navel and crotch; cloth wants even triangles): each cluster of short-edge-
    connected vertices becomes one vertex (on the boundary if any member is), faces that
    collapse are dropped, unused vertices removed."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    e = np.unique(np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1), axis=0)
    L = np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)
    short = e[L < ratio * np.median(L)]
    if not len(short):
        return v, f
    n = len(v)
    g = coo_matrix((np.ones(len(short)), (short[:, 0], short[:, 1])), shape=(n, n))
    _k, label = connected_components(g, directed=False)
    boundary = np.zeros(n, bool)
    for loop in boundary_loops(f):
        boundary[loop] = True
    w = np.where(boundary, 1e6, 1.0)  # a boundary member keeps the cluster on the boundary
    acc = np.zeros((label.max() + 1, 3))
    cnt = np.zeros(label.max() + 1)
    np.add.at(acc, label, v * w[:, None])
    np.add.at(cnt, label, w)
    nv = acc / cnt[:, None]
    nf = label[f]
    nf = nf[(nf[:, 0] != nf[:, 1]) & (nf[:, 1] != nf[:, 2]) & (nf[:, 2] != nf[:, 0])]
    nf = np.unique(nf, axis=0)
    used = np.unique(nf)
    remap = np.full(len(nv), -1)
    remap[used] = np.arange(len(used))
    return nv[used], remap[nf]


def procedural_garment(rig: Rig, kind: str, ease: float, subdivide: int = 1, smooth: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (N, 3) float64 [m], faces (M, 3) int64) of a built-in garment on `rig`'s rest body."""
    import trimesh

    if kind not in _KINDS:
        raise InputError(f"procedural garment must be one of {sorted(_KINDS)}, got {kind!r}")
    v = rig.vertices.astype(np.float64)
    faces_all = rig.faces.astype(np.int64)
    field = _cut_field(rig, kind)
    kept = field < 0
    faces = faces_all[kept[faces_all].all(axis=1)]
    faces = _largest_component(faces)
    kept = np.zeros(len(v), bool)
    kept[faces.ravel()] = True
    normals = vertex_normals(v, faces_all)
    v = _snap_boundary(v, faces_all, kept, field) + ease * normals
    used = np.unique(faces)
    remap = np.full(len(v), -1)
    remap[used] = np.arange(len(used))
    v, faces = v[used], remap[faces]
    if _KINDS[kind]["skirt"]:
        v, faces = _skirt(v, faces, rig, ease)
    mesh = trimesh.Trimesh(v, faces, process=False)
    for _ in range(subdivide):
        mesh = mesh.subdivide()
    cv, cf = collapse_short_edges(np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64))
    mesh = trimesh.Trimesh(cv, cf, process=False)
    if smooth:
        trimesh.smoothing.filter_taubin(mesh, lamb=0.5, nu=-0.53, iterations=smooth)
    return np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)


# --------------------------------------------------------------------------------------
# newton's shirt and user meshes
def newton_shirt_mesh() -> tuple[np.ndarray, np.ndarray]:
    """newton's bundled unisex_shirt.usd in the body's frame: (x, -z, y) / 100 (it is Y up,
    centimetres, front +Z); (N, 3) float64 [m], (M, 3) int64."""
    try:
        from pxr import Usd
    except ImportError as e:  # pragma: no cover - usd-core is a dependency
        raise InputError("the newton-shirt garment needs usd-core (`pip install usd-core`)") from e
    import newton.examples
    import newton.usd

    stage = Usd.Stage.Open(newton.examples.get_asset("unisex_shirt.usd"))
    mesh = newton.usd.get_mesh(stage.GetPrimAtPath("/root/shirt"))
    p = np.asarray(mesh.vertices, np.float64)
    return np.column_stack([p[:, 0], -p[:, 2], p[:, 1]]) * 0.01, np.asarray(mesh.indices, np.int64).reshape(-1, 3)


def place_shirt(v: np.ndarray, rig: Rig, scale: float = 1.05) -> np.ndarray:
    """Scale a shirt about its collar and put the collar on the body's neck joint (the
    shirt's collar: the centre of its highest 2 % of vertices)."""
    top = v[v[:, 2] >= np.quantile(v[:, 2], 0.98)]
    collar = np.array([top[:, 0].mean(), top[:, 1].mean(), v[:, 2].max()])
    neck = rig.heads[INDEX["neck01"]].astype(np.float64)
    # the collar's top sits a little above the neck joint's head
    return (v - collar) * scale * (rig.stature / 1.75) + neck + [0.0, 0.0, 0.03]


def load_user_mesh(path: str) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """A mesh file as (vertices (N, 3) float64, faces (M, 3) int64, per-vertex uv (N, 2) or None)."""
    import trimesh

    p = Path(path)
    if not p.is_file():
        raise InputError(f"garment source {path!r}: no such file (and not a built-in: {', '.join(BUILTIN_GARMENTS)})")
    try:
        loaded = trimesh.load(p, force="mesh", process=False)
    except Exception as e:  # trimesh raises many types for unreadable files
        raise InputError(f"garment source {path!r}: trimesh could not read it as a mesh ({e})") from e
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise InputError(f"garment source {path!r}: expected a triangle mesh, got {type(loaded).__name__} without faces")
    uv = getattr(loaded.visual, "uv", None)
    uv = np.asarray(uv, np.float64) if uv is not None and len(uv) == len(loaded.vertices) else None
    return np.asarray(loaded.vertices, np.float64), np.asarray(loaded.faces, np.int64), uv


def check_garment(v: np.ndarray, f: np.ndarray, rig: Rig, name: str) -> None:
    """Reject, before any simulation, a garment with degenerate triangles, in the wrong units
    or orientation, or far from the body's rest pose; the error says which."""
    if v.ndim != 2 or v.shape[1] != 3 or not np.isfinite(v).all():
        raise InputError(f"garment {name!r}: vertices must be finite (N, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or f.min() < 0 or f.max() >= len(v):
        raise InputError(f"garment {name!r}: faces must be (M, 3) indices into {len(v)} vertices")
    e = np.linalg.norm(v[f] - v[np.roll(f, 1, axis=1)], axis=2)
    area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    scale = max(float(np.median(e)), 1e-12)
    bad = (area <= 1e-4 * scale**2) | (e.min(axis=1) <= 1e-3 * scale)
    if bad.any():
        raise InputError(f"garment {name!r}: {int(bad.sum())} of {len(f)} triangles are degenerate (zero area or "
                         f"a collapsed edge), e.g. face {int(np.flatnonzero(bad)[0])}; clean the mesh before using it")
    body = rig.vertices.astype(np.float64)
    ext, bext = v.max(0) - v.min(0), body.max(0) - body.min(0)
    size, bsize = float(np.linalg.norm(ext)), float(np.linalg.norm(bext))
    if size > 5 * bsize or size < 0.05 * bsize:
        r = size / bsize
        guess = " (centimetres? scale by 0.01)" if 10 < r < 300 else " (millimetres? scale by 0.001)" if r >= 300 else ""
        raise InputError(f"garment {name!r}: its extent is {size:.3g} units against the body's {bsize:.2f} m: "
                         f"wrong units{guess}; garments are in metres")
    if ext[1] > 1.5 * max(ext[2], 1e-9) and ext[1] > 0.5 * bext[2]:
        raise InputError(f"garment {name!r}: it is {ext[1]:.2f} m deep along Y but {ext[2]:.2f} m tall along Z: it looks "
                         "Y-up; the body is Z-up (rotate it +90 degrees about X)")
    lo, hi = np.maximum(v.min(0), body.min(0)), np.minimum(v.max(0), body.max(0))
    if (hi <= lo).any():
        raise InputError(f"garment {name!r}: its bounding box {v.min(0).round(2).tolist()}..{v.max(0).round(2).tolist()} does "
                         f"not overlap the body's rest pose {body.min(0).round(2).tolist()}..{body.max(0).round(2).tolist()}: "
                         "place it on the body in its rest pose")


def push_out(v: np.ndarray, rig: Rig, gap: float) -> tuple[np.ndarray, int]:
    """Garment vertices inside the body or nearer its skin than `gap` moved out along the
    skin's normal to `gap` (a cloth vertex that starts inside is never recovered by the
    simulator); returns (vertices, how many moved)."""
    from tasks.cloth.query import closest_points

    q = closest_points(rig.vertices, rig.faces, v, radius=0.2)
    move = (q.face >= 0) & (q.signed < gap)
    out = v.copy()
    out[move] = q.point[move] + gap * q.normal[move]
    return out, int(move.sum())


def cylindrical_uv(v: np.ndarray, f: np.ndarray, axis_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-corner UVs: u = arc length around the axis at 0.15 m radius (1 unit = 1 m), v = height;
    the seam at the back split so no triangle spans it."""
    ang = np.arctan2(v[:, 0] - axis_xy[0], -(v[:, 1] - axis_xy[1]))  # 0 at the front
    u = ang / (2 * np.pi)
    cu = u[f]
    wrap = (cu.max(axis=1) - cu.min(axis=1)) > 0.5
    cu[wrap] = np.where(cu[wrap] < 0, cu[wrap] + 1.0, cu[wrap])
    cz = v[f, 2]
    uv = np.stack([cu * 2 * np.pi * 0.15, cz], axis=-1).reshape(-1, 2).astype(np.float32)
    return uv, np.arange(len(uv), dtype=np.int32).reshape(-1, 3)


class TruthRigParams(TaskParams):
    """The rig of a known shape (a synthetic sequence's true body)."""

    shape: Shape = Shape()
    rig: RigParams = RigParams()


@task(version=1)
def truth_rig(body: BodyModel, params: TruthRigParams) -> Rig:
    """The rig of `params.shape` (the cloth on a synthetic sequence's true body)."""
    return build_rig(body, params.shape, params.rig)


@task(version=1, libraries=("trimesh", "newton", "usd-core"))
def make_garment(rig: Rig, params: GarmentParams, source: str | None = None) -> Garment:
    """The garment of `params.spec` on `rig`'s rest body, validated and pushed out of the skin.

    `source` is the path of a user mesh file (the flow passes it as a hashed file input);
    built-ins need none."""
    spec = params.spec
    uv_vertex = None
    if spec.source in ("tshirt", "longsleeve", "dress"):
        v, f = procedural_garment(rig, spec.source, spec.ease, params.subdivide, params.smooth)
        name = spec.source
    elif spec.source == "newton-shirt":
        v, f = newton_shirt_mesh()
        v = place_shirt(v, rig)
        name = spec.source
    else:
        if source is None:
            raise InputError(f"garment {spec.source!r}: a user garment needs its file")
        v, f, uv_vertex = load_user_mesh(source)
        name = Path(source).name
    check_garment(v, f, rig, name)
    v, moved = push_out(v, rig, params.push_gap)
    if spec.builtin and moved:
        # where arm and torso offsets cross (the armpits) push-out squeezes vertices together:
        # relax and push out again until the triangles are even
        import trimesh

        for _ in range(params.relax):
            mesh = trimesh.Trimesh(v, f, process=False)
            trimesh.smoothing.filter_taubin(mesh, lamb=0.5, nu=-0.53, iterations=2)
            v, f = collapse_short_edges(np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64))
            v, _n = push_out(v, rig, params.push_gap)
    if moved:
        log.info("garment %s: %d of %d vertices pushed out of the skin", name, moved, len(v))
    if uv_vertex is not None:
        uv, uvf = uv_vertex.astype(np.float32), f.astype(np.int32)
    else:
        uv, uvf = cylindrical_uv(v, f, rig.heads[INDEX["spine03"], :2].astype(np.float64))
    return Garment(name=name, vertices=v.astype(np.float32), faces=f.astype(np.int32), uv=uv, uv_faces=uvf, material=spec.material)


__all__ = ["Garment", "GarmentParams", "boundary_loops", "vertex_normals", "check_garment", "cylindrical_uv", "load_user_mesh", "make_garment",
           "newton_shirt_mesh", "place_shirt", "procedural_garment", "push_out", "truth_rig", "TruthRigParams"]
