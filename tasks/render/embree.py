"""An Embree ray tracer: pinhole camera, G-buffer, Lambertian point lights with shadows,
ambient occlusion, stratified anti-aliasing, sRGB output, coverage per object.

Radiometry: linear RGB. A point light of intensity I [W/sr] gives a surface at distance d
the irradiance E = I cos(theta) / d^2; a Lambertian surface of albedo rho then has the
radiance rho / pi * E. The ambient term adds rho * ambient * ao, ao in [0, 1] per vertex.
Pixel values are radiance times `exposure`, sRGB-encoded at the very end.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import Field

from schemas.errors import InputError
from schemas.params import TaskParams
from tasks.render.color import linear_to_srgb8

EPS = 1e-4  # shadow-ray offset along the normal [m]


@dataclass(frozen=True)
class Mesh:
    """One object of a scene.

    vertices (V, 3) float32 [m] world; faces (F, 3) int32; normals (V, 3) float32 unit or
    None (flat shading); albedo (V, 3) float32 linear in [0, 1] or None (then `texture` with
    `uv` (T, 2) and `uv_faces` (F, 3)); ao (V,) float32 in [0, 1] or None (no occlusion).
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray | None = None
    albedo: np.ndarray | None = None
    uv: np.ndarray | None = None
    uv_faces: np.ndarray | None = None
    texture: np.ndarray | None = None
    ao: np.ndarray | None = None

    def __post_init__(self) -> None:
        v = np.ascontiguousarray(self.vertices, dtype=np.float32)
        f = np.ascontiguousarray(self.faces, dtype=np.int32)
        if v.ndim != 2 or v.shape[1] != 3:
            raise InputError(f"Mesh.vertices must have shape (V, 3), got {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3 or (f.size and (f.min() < 0 or f.max() >= len(v))):
            raise InputError(f"Mesh.faces must be (F, 3) indices into {len(v)} vertices, got {f.shape}")
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "faces", f)
        for name, width in (("normals", 3), ("albedo", 3)):
            a = getattr(self, name)
            if a is not None:
                a = np.asarray(a, dtype=np.float32)
                if a.shape != (len(v), width):
                    raise InputError(f"Mesh.{name} must have shape ({len(v)}, {width}), got {a.shape}")
                object.__setattr__(self, name, a)
        for name, dtype in (("uv", np.float32), ("uv_faces", np.int32), ("texture", np.float32), ("ao", np.float32)):
            if getattr(self, name) is not None:
                object.__setattr__(self, name, np.asarray(getattr(self, name), dtype=dtype))
        if self.ao is not None and np.shape(self.ao) != (len(v),):
            raise InputError(f"Mesh.ao must have shape ({len(v)},), got {np.shape(self.ao)}")
        if self.albedo is None and self.texture is None:
            raise InputError("Mesh needs per-vertex albedo or a texture")
        if self.texture is not None and (self.uv is None or self.uv_faces is None or np.shape(self.uv_faces) != f.shape):
            raise InputError("a textured Mesh needs uv (T, 2) and uv_faces shaped like faces")


@dataclass(frozen=True)
class PointLight:
    """position (3,) [m] world; intensity (3,) linear RGB [W/sr]."""

    position: np.ndarray
    intensity: np.ndarray


@dataclass(frozen=True)
class View:
    """A pinhole camera: K (3, 3) [px], world->camera R (3, 3), t (3,) [m], image size [px]."""

    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    width: int
    height: int


class RenderParams(TaskParams):
    spp: int = Field(default=4, description="samples per pixel on a stratified grid; a square number")
    jitter: bool = Field(default=True, description="jitter samples inside their strata (False: strata centres)")
    shadows: bool = True
    ambient: tuple[float, float, float] = (0.0, 0.0, 0.0)
    exposure: float = Field(default=1.0, gt=0)
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    shading: Literal["pixel", "sample"] = Field(
        default="pixel",
        description=(
            "pixel: shade once at the pixel centre and reuse it for every sample that sees the "
            "same object, shading only the others (multisample AA: edges stay smooth, 4x cheaper); "
            "sample: shade every sample (supersampling, also smooths shadow edges)"
        ),
    )
    seed: int = 0


@dataclass(frozen=True)
class RenderResult:
    """rgb (H, W, 3) uint8 sRGB; linear (H, W, 3) float32 (exposed, before clipping);
    alpha (H, W) float32 coverage of any object; coverage (N, H, W) float32 per object;
    from one ray through each pixel centre: depth (H, W) float32 camera z [m], +inf on a miss;
    object (H, W) int16 (-1 miss); prim (H, W) int32 (-1 miss); bary (H, W, 2) float32 (u, v:
    the hit is (1-u-v) p0 + u p1 + v p2); normal (H, W, 3) float32 world, facing the camera;
    albedo (H, W, 3) float32 linear, interpolated vertex colours or the texture lookup."""

    rgb: np.ndarray
    linear: np.ndarray
    alpha: np.ndarray
    coverage: np.ndarray
    depth: np.ndarray
    object: np.ndarray
    prim: np.ndarray
    bary: np.ndarray
    normal: np.ndarray
    albedo: np.ndarray


def _threads() -> int:
    """Ray-casting threads: the process's share of the machine, at most 4. A local worker's
    share is its OMP_NUM_THREADS (the runner sets it to cores / workers), so workers casting
    rays side by side do not oversubscribe the cores; elsewhere, the cores it may run on."""
    share = os.environ.get("OMP_NUM_THREADS", "")
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    return max(1, min(4, int(share) if share.isdigit() else cores))


class Scene:
    """An Embree scene over `meshes` (geometry id = position in the list)."""

    def __init__(self, meshes: list[Mesh], threads: int | None = None) -> None:
        from embreex import mesh_construction, rtcore_scene

        if not meshes:
            raise InputError("a scene needs at least one mesh")
        self.meshes = meshes
        self._scene = rtcore_scene.EmbreeScene()
        for m in meshes:
            mesh_construction.TriangleMesh(self._scene, m.vertices, m.faces)
        n = _threads() if threads is None else threads
        self._pool = ThreadPoolExecutor(n) if n > 1 else None

    def _split(self, fn, n: int, *arrays):  # run `fn` over ray chunks in threads (Embree drops the GIL)
        if self._pool is None or n < 65536:
            return [fn(*arrays)]
        k = self._pool._max_workers * 4
        bounds = np.linspace(0, n, k + 1).astype(int)
        futs = [self._pool.submit(fn, *(a[b0:b1] for a in arrays)) for b0, b1 in zip(bounds[:-1], bounds[1:]) if b1 > b0]
        return [f.result() for f in futs]

    def intersect(self, origins: np.ndarray, dirs: np.ndarray) -> dict[str, np.ndarray]:
        """Closest hits: geom (N,) int32, prim (N,) int32 (-1 miss), u, v, t (N,) float32."""
        o = np.ascontiguousarray(origins, np.float32)
        d = np.ascontiguousarray(dirs, np.float32)
        parts = self._split(lambda a, b: self._scene.run(a, b, output=1), len(o), o, d)
        return {
            "geom": np.concatenate([p["geomID"] for p in parts]),
            "prim": np.concatenate([p["primID"] for p in parts]),
            "u": np.concatenate([p["u"] for p in parts]),
            "v": np.concatenate([p["v"] for p in parts]),
            "t": np.concatenate([p["tfar"] for p in parts]),
        }

    def occluded(self, origins: np.ndarray, dirs: np.ndarray, dists: np.ndarray) -> np.ndarray:
        """(N,) bool: something lies along each ray closer than `dists` (dirs need not be unit)."""
        o = np.ascontiguousarray(origins, np.float32)
        d = np.ascontiguousarray(dirs, np.float32)
        t = np.ascontiguousarray(dists, np.float32)
        parts = self._split(lambda a, b, c: self._scene.run(a, b, dists=c, query="OCCLUDED"), len(o), o, d, t)
        return np.concatenate(parts) == 0

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()


def camera_rays(view: View, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World ray origins (N, 3) and directions (N, 3) through pixel positions `xy` (N, 2).

    Directions are K^-1 (x, y, 1) rotated to the world, so a hit at ray parameter t lies at
    camera depth z = t. Pixel (0, 0)'s centre is at xy = (0.5, 0.5).
    """
    Kinv = np.linalg.inv(np.asarray(view.K, np.float64))
    R = np.asarray(view.R, np.float64)
    M = (R.T @ Kinv).astype(np.float32)  # pixel (x, y, 1) -> world direction
    xy = np.asarray(xy, np.float32)
    dirs = xy[:, :1] * M[:, 0] + xy[:, 1:2] * M[:, 1] + M[:, 2]
    origin = (-R.T @ np.asarray(view.t, np.float64)).astype(np.float32)
    return np.broadcast_to(origin, dirs.shape), np.ascontiguousarray(dirs, dtype=np.float32)


def _interp(attr: np.ndarray, faces: np.ndarray, prim: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    f = faces[prim]
    w0 = (1.0 - u - v)[:, None]
    return attr[f[:, 0]] * w0 + attr[f[:, 1]] * u[:, None] + attr[f[:, 2]] * v[:, None]


def _texture(tex: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear lookup, UV origin at the bottom-left (OpenGL/MakeHuman convention), wrapping."""
    h, w = tex.shape[:2]
    x = (uv[:, 0] % 1.0) * w - 0.5
    y = (1.0 - uv[:, 1] % 1.0) * h - 0.5
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    x0m, x1m, y0m, y1m = x0 % w, (x0 + 1) % w, y0 % h, (y0 + 1) % h
    top = tex[y0m, x0m] * (1 - fx) + tex[y0m, x1m] * fx
    bot = tex[y1m, x0m] * (1 - fx) + tex[y1m, x1m] * fx
    return (top * (1 - fy) + bot * fy).astype(np.float32)


def surface(scene: Scene, hits: dict[str, np.ndarray], origins: np.ndarray, dirs: np.ndarray):
    """For the rays that hit: their indices, points (M, 3), unit normals facing the ray (M, 3),
    albedo (M, 3) and ambient occlusion (M,), interpolated with the hits' barycentrics."""
    idx = np.nonzero(hits["prim"] >= 0)[0]
    geom = hits["geom"][idx]
    p = origins[idx] + dirs[idx] * hits["t"][idx, None]
    nrm = np.empty((idx.size, 3), np.float32)
    alb = np.empty((idx.size, 3), np.float32)
    ao = np.ones(idx.size, np.float32)
    for g, m in enumerate(scene.meshes):
        sel = np.nonzero(geom == g)[0]
        if sel.size == 0:
            continue
        prim, u, v = hits["prim"][idx[sel]], hits["u"][idx[sel]], hits["v"][idx[sel]]
        if m.normals is not None:
            nrm[sel] = _interp(m.normals, m.faces, prim, u, v)
        else:
            tri = m.vertices[m.faces[prim]]
            nrm[sel] = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        if m.albedo is not None:
            alb[sel] = _interp(m.albedo, m.faces, prim, u, v)
        else:
            alb[sel] = _texture(m.texture, _interp(m.uv, m.uv_faces, prim, u, v))
        if m.ao is not None:
            ao[sel] = _interp(m.ao[:, None], m.faces, prim, u, v)[:, 0]
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    flip = np.einsum("ij,ij->i", nrm, dirs[idx]) > 0  # two-sided: face the viewer
    nrm[flip] *= -1.0
    return idx, p, nrm, alb, ao


def shade(scene: Scene, hits: dict[str, np.ndarray], origins: np.ndarray, dirs: np.ndarray,
          lights: list[PointLight], params: RenderParams, gbuffer: dict[str, np.ndarray] | None = None) -> np.ndarray:
    """Linear radiance (N, 3) of each ray's hit; `params.background` where it missed.
    If `gbuffer` is given, the hits' facing unit normals and albedo go into its (N, 3)
    arrays "normal" and "albedo"."""
    out = np.empty((len(dirs), 3), np.float32)
    out[:] = np.asarray(params.background, np.float32)
    idx, p, nrm, alb, ao = surface(scene, hits, origins, dirs)
    if gbuffer is not None:
        gbuffer["normal"][idx] = nrm
        gbuffer["albedo"][idx] = alb
    if idx.size == 0:
        return out
    radiance = alb * (np.asarray(params.ambient, np.float32) * ao[:, None])
    for light in lights:
        to_light = np.asarray(light.position, np.float32)[None] - p
        dist = np.linalg.norm(to_light, axis=1)
        ldir = to_light / np.maximum(dist, 1e-12)[:, None]
        cos = np.einsum("ij,ij->i", nrm, ldir)
        lit = cos > 0
        if params.shadows and lit.any():
            li = np.nonzero(lit)[0]
            blocked = scene.occluded(p[li] + nrm[li] * EPS, ldir[li], dist[li] - 2 * EPS)
            lit[li[blocked]] = False
        e = np.where(lit, cos / np.maximum(dist, 1e-12) ** 2, 0.0).astype(np.float32)
        radiance += alb * (np.asarray(light.intensity, np.float32)[None] * e[:, None] / np.pi)
    out[idx] = radiance * np.float32(params.exposure)
    return out


#: Rows per tile: tiles are rendered in parallel threads and seeded by their index, so an
#: image comes out the same whatever the number of threads.
TILE_ROWS = 32


def _render_band(scene: Scene, view: View, y0: int, y1: int, lights: list[PointLight], params: RenderParams,
                 s: int) -> dict[str, np.ndarray]:
    W = int(view.width)
    n = (y1 - y0) * W
    ys, xs = np.mgrid[y0:y1, 0:W]
    xs = xs.ravel().astype(np.float32)
    ys = ys.ravel().astype(np.float32)
    # G-buffer: one ray through each pixel centre
    oc, dc = camera_rays(view, np.stack([xs + 0.5, ys + 0.5], axis=1))
    g = scene.intersect(oc, dc)
    gbuf = {"normal": np.zeros((n, 3), np.float32), "albedo": np.zeros((n, 3), np.float32)}
    centre = shade(scene, g, oc, dc, lights if params.shading == "pixel" else [], params, gbuffer=gbuf)
    # stratified samples
    rng = np.random.default_rng([params.seed, y0])
    acc = np.zeros((n, 3), np.float32)
    cov = np.zeros(len(scene.meshes) * n, np.float32)
    for k in range(s * s):
        sx, sy = k % s, k // s
        jit = rng.random((n, 2), dtype=np.float32) if params.jitter else np.full((n, 2), 0.5, np.float32)
        xy = np.stack([xs + (sx + jit[:, 0]) / s, ys + (sy + jit[:, 1]) / s], axis=1)
        o, d = camera_rays(view, xy)
        hits = scene.intersect(o, d)
        if params.shading == "sample":
            acc += shade(scene, hits, o, d, lights, params)
        else:
            same = hits["geom"] == g["geom"]
            acc += np.where(same[:, None], centre, 0.0)
            other = np.nonzero(~same)[0]
            if other.size:
                sub = {key: val[other] for key, val in hits.items()}
                acc[other] += shade(scene, sub, o[other], d[other], lights, params)
        hit = np.nonzero(hits["prim"] >= 0)[0]
        cov += np.bincount(hits["geom"][hit].astype(np.int64) * n + hit, minlength=len(scene.meshes) * n)
    miss = g["prim"] < 0
    return {
        "linear": acc / (s * s),
        "coverage": (cov / (s * s)).reshape(len(scene.meshes), n),
        "depth": np.where(miss, np.inf, g["t"]).astype(np.float32),
        "object": np.where(miss, -1, g["geom"]).astype(np.int16),
        "prim": np.where(miss, -1, g["prim"]).astype(np.int32),
        "bary": np.where(miss[:, None], 0.0, np.stack([g["u"], g["v"]], axis=1)).astype(np.float32),
        "normal": gbuf["normal"],
        "albedo": gbuf["albedo"],
    }


def render(meshes: list[Mesh], lights: list[PointLight], view: View, params: RenderParams) -> RenderResult:
    """Render `meshes` lit by `lights` through `view` (see the module docstring for units)."""
    s = int(round(np.sqrt(params.spp)))
    if s * s != params.spp or s < 1:
        raise InputError(f"params.spp must be a square number (1, 4, 9, 16, ...), got {params.spp}")
    W, H = int(view.width), int(view.height)
    if W < 1 or H < 1:
        raise InputError(f"view size must be positive, got {W}x{H}")
    scene = Scene(meshes, threads=1)  # tiles, not rays, are spread over threads here
    bands = [(y, min(H, y + TILE_ROWS)) for y in range(0, H, TILE_ROWS)]
    try:
        with ThreadPoolExecutor(_threads()) as pool:
            parts = list(pool.map(lambda b: _render_band(scene, view, b[0], b[1], lights, params, s), bands))
    finally:
        scene.close()
    cat = {k: np.concatenate([p[k] for p in parts], axis=1 if k == "coverage" else 0) for k in parts[0]}
    linear = cat["linear"].reshape(H, W, 3)
    coverage = cat["coverage"].reshape(len(meshes), H, W)
    return RenderResult(
        rgb=linear_to_srgb8(linear),
        linear=linear.astype(np.float32),
        alpha=np.clip(coverage.sum(axis=0), 0.0, 1.0).astype(np.float32),
        coverage=coverage.astype(np.float32),
        depth=cat["depth"].reshape(H, W),
        object=cat["object"].reshape(H, W),
        prim=cat["prim"].reshape(H, W),
        bary=cat["bary"].reshape(H, W, 2),
        normal=cat["normal"].reshape(H, W, 3),
        albedo=cat["albedo"].reshape(H, W, 3),
    )


def hemisphere_directions(normals: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    """(P, count, 3) cosine-weighted unit directions about each unit normal (P, 3)."""
    P = len(normals)
    u1 = (np.arange(count)[None, :] + rng.random((P, count))) / count  # stratified in elevation
    u2 = rng.random((P, count))
    r, phi = np.sqrt(u1), 2 * np.pi * u2
    local = np.stack([r * np.cos(phi), r * np.sin(phi), np.sqrt(np.maximum(0.0, 1 - u1))], axis=-1)
    n = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    a = np.where(np.abs(n[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    t1 = np.cross(n, a)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(n, t1)
    return (local[..., :1] * t1[:, None] + local[..., 1:2] * t2[:, None] + local[..., 2:] * n[:, None]).astype(np.float32)


class AOParams(TaskParams):
    rays: int = Field(default=64, ge=1, description="cosine-weighted hemisphere rays per point")
    max_dist: float = Field(default=0.5, gt=0, description="occluders farther than this [m] do not count")
    seed: int = 0


def ambient_occlusion(points: np.ndarray, normals: np.ndarray, occluders: list[Mesh], params: AOParams) -> np.ndarray:
    """(P,) float32 in [0, 1]: the cosine-weighted fraction of the hemisphere above each point
    (P, 3) with unit normal (P, 3) that `occluders` leave open within `max_dist`."""
    pts = np.asarray(points, np.float32)
    nrm = np.asarray(normals, np.float32)
    if pts.shape != nrm.shape or pts.ndim != 2 or pts.shape[1] != 3:
        raise InputError(f"points and normals must both be (P, 3), got {pts.shape} and {nrm.shape}")
    scene = Scene(occluders)
    try:
        rng = np.random.default_rng(params.seed)
        dirs = hemisphere_directions(nrm, params.rays, rng).reshape(-1, 3)
        origins = np.repeat(pts + nrm * EPS * 10, params.rays, axis=0)
        blocked = scene.occluded(origins, dirs, np.full(len(dirs), params.max_dist, np.float32))
    finally:
        scene.close()
    return (1.0 - blocked.reshape(len(pts), params.rays).mean(axis=1)).astype(np.float32)


def vertex_motion(v0: np.ndarray, v1: np.ndarray, view0: View, view1: View) -> np.ndarray:
    """(V, 2) float32 screen-space motion [px] of each vertex from frame 0 to frame 1."""
    def project(v: np.ndarray, view: View) -> np.ndarray:
        cam = np.asarray(v, np.float64) @ np.asarray(view.R, np.float64).T + np.asarray(view.t, np.float64)
        uvw = cam @ np.asarray(view.K, np.float64).T
        return uvw[:, :2] / uvw[:, 2:3]

    if np.shape(v0) != np.shape(v1):
        raise InputError(f"v0 and v1 must have the same shape, got {np.shape(v0)} and {np.shape(v1)}")
    return (project(v1, view1) - project(v0, view0)).astype(np.float32)
