"""Closest points and signed distances of points to a triangle mesh (warp's BVH queries, on the CPU).

The sign comes from the angle-weighted pseudo-normal of the closest feature (warp's
`mesh_query_point_sign_normal`): exact for a closed surface such as the body, and local, so the
body's open helper shells do not spoil it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from schemas.errors import InputError


@dataclass(frozen=True)
class Closest:
    """point (P, 3) float64 [m] the closest point on the mesh; signed (P,) float64 [m] distance,
    < 0 inside; normal (P, 3) float64 the unit normal of the closest face; face (P,) int64
    (-1 when nothing lies within the query radius: then signed is +radius)."""

    point: np.ndarray
    signed: np.ndarray
    normal: np.ndarray
    face: np.ndarray


_KERNEL = None


def quiet_warp() -> None:
    """Keep warp's per-module load timings (INFO) out of the pipeline's output."""
    import warp as wp

    wp.config.quiet = True
    wp.config.log_level = max(int(wp.config.log_level), int(wp.LOG_WARNING))


def _kernel():
    global _KERNEL
    if _KERNEL is None:
        import warp as wp

        quiet_warp()

        @wp.kernel
        def closest(mesh: wp.uint64, pts: wp.array(dtype=wp.vec3), radius: float, idx: wp.array(dtype=wp.int32),
                    vtx: wp.array(dtype=wp.vec3), out_p: wp.array(dtype=wp.vec3), out_s: wp.array(dtype=float),
                    out_n: wp.array(dtype=wp.vec3), out_f: wp.array(dtype=wp.int32)):
            i = wp.tid()
            x = pts[i]
            inside = float(0.0)
            face = int(0)
            u = float(0.0)
            v = float(0.0)
            if wp.mesh_query_point_sign_normal(mesh, x, radius, inside, face, u, v):
                p = wp.mesh_eval_position(mesh, face, u, v)
                a = vtx[idx[face * 3]]
                b = vtx[idx[face * 3 + 1]]
                c = vtx[idx[face * 3 + 2]]
                out_p[i] = p
                out_s[i] = wp.length(x - p) * wp.sign(inside)
                out_n[i] = wp.normalize(wp.cross(b - a, c - a))
                out_f[i] = face
            else:
                out_p[i] = x
                out_s[i] = radius
                out_n[i] = wp.vec3(0.0, 0.0, 1.0)
                out_f[i] = -1

        _KERNEL = closest
    return _KERNEL


def closest_points(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray, radius: float = 1.0) -> Closest:
    """The closest point of the mesh (vertices (V, 3), faces (F, 3)) to each of `points` (P, 3)
    within `radius` [m]."""
    import warp as wp

    v = np.ascontiguousarray(vertices, np.float32)
    f = np.ascontiguousarray(faces, np.int32)
    p = np.ascontiguousarray(points, np.float32)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or p.ndim != 2 or p.shape[1] != 3:
        raise InputError(f"closest_points needs (V, 3) vertices, (F, 3) faces and (P, 3) points, got {v.shape}, {f.shape}, {p.shape}")
    if len(p) == 0:
        z = np.zeros((0, 3))
        return Closest(z, np.zeros(0), z, np.zeros(0, np.int64))
    return query_mesh(warp_mesh(v, f), p, radius)


def warp_mesh(vertices: np.ndarray, faces: np.ndarray):
    """A warp Mesh (its BVH built once) of vertices (V, 3) [m] and faces (F, 3), for repeated
    `query_mesh` calls against the same surface."""
    import warp as wp

    v = np.ascontiguousarray(vertices, np.float32)
    f = np.ascontiguousarray(faces, np.int32)
    return wp.Mesh(points=wp.array(v, dtype=wp.vec3, device="cpu"), indices=wp.array(f.ravel(), dtype=wp.int32, device="cpu"))


def query_mesh(mesh, points: np.ndarray, radius: float = 1.0) -> Closest:
    """`closest_points` against an existing warp Mesh (e.g. the simulator's body, refitted
    every substep): points (P, 3)."""
    import warp as wp

    kern = _kernel()
    dev = "cpu"
    p = np.ascontiguousarray(points, np.float32)
    wv, wi = mesh.points, mesh.indices
    n = len(p)
    out_p = wp.zeros(n, dtype=wp.vec3, device=dev)
    out_s = wp.zeros(n, dtype=float, device=dev)
    out_n = wp.zeros(n, dtype=wp.vec3, device=dev)
    out_f = wp.zeros(n, dtype=wp.int32, device=dev)
    wp.launch(kern, dim=n, inputs=[mesh.id, wp.array(p, dtype=wp.vec3, device=dev), float(radius), wi, wv],
              outputs=[out_p, out_s, out_n, out_f], device=dev)
    return Closest(out_p.numpy().astype(np.float64), out_s.numpy().astype(np.float64),
                   out_n.numpy().astype(np.float64), out_f.numpy().astype(np.int64))


__all__ = ["Closest", "closest_points", "query_mesh", "quiet_warp", "warp_mesh"]
