"""The pose energy's posing in warp kernels: forward kinematics, skinning of the silhouette
proxy, standing it on the floor, its projection into the silhouette rasteriser and the
self-penetration sum, replayed from recorded launches on buffers that stay allocated.

The pose fit evaluates its energy about a thousand times per frame, and in numpy each
evaluation was some thirty small array operations (~1 ms of a 1.3 ms evaluation went to
posing, projecting and the capsule test, mostly per-call overhead at these sizes: 22 joints,
1,500 proxy vertices, 22 capsules). Here they are four kernel launches on the CPU (warp runs
a CPU kernel's threads one after the other, so sums and minima are taken in a fixed order
and the results are deterministic). The arithmetic is float64 like numpy's; the rotation of
a rotation vector is Rodrigues' formula instead of scipy's quaternions, so poses agree with
`Poser.pose` to ~1e-15 m, not bit for bit (tested).
"""

from __future__ import annotations

import numpy as np

from schemas.errors import InputError
from tasks.body.joints import PARENTS, J

_KERNELS = None


def _kernels():
    """(fk, skin, lift_project, penetrate), compiled on first use (cached under ~/.cache/warp)."""
    global _KERNELS
    if _KERNELS is None:
        import warp as wp

        from tasks.body.silhouette import _quiet

        _quiet(wp)

        @wp.func
        def rotation(r: wp.vec3d) -> wp.mat33d:
            # Rodrigues: exp of the skew matrix of r, with the series near zero
            th2 = wp.dot(r, r)
            a = wp.float64(0.0)
            b = wp.float64(0.0)
            if th2 < wp.float64(1.0e-12):
                a = wp.float64(1.0) - th2 / wp.float64(6.0)
                b = wp.float64(0.5) - th2 / wp.float64(24.0)
            else:
                th = wp.sqrt(th2)
                a = wp.sin(th) / th
                b = (wp.float64(1.0) - wp.cos(th)) / th2
            k = wp.mat33d(wp.float64(0.0), -r[2], r[1], r[2], wp.float64(0.0), -r[0], -r[1], r[0], wp.float64(0.0))
            return wp.identity(n=3, dtype=wp.float64) + a * k + b * (k * k)

        @wp.kernel
        def fk(rotvecs: wp.array(dtype=wp.vec3d), heads: wp.array(dtype=wp.vec3d), parents: wp.array(dtype=wp.int32),
               root: wp.array(dtype=wp.vec3d), cap_joint: wp.array(dtype=wp.int32), c0: wp.array(dtype=wp.vec3d),
               c1: wp.array(dtype=wp.vec3d), GR: wp.array(dtype=wp.mat33d), Gt: wp.array(dtype=wp.vec3d),
               joints: wp.array(dtype=wp.vec3d), p0: wp.array(dtype=wp.vec3d), p1: wp.array(dtype=wp.vec3d),
               zmin: wp.array(dtype=wp.float64), pen: wp.array(dtype=wp.float64)):
            # one thread: the joints in tree order (every parent before its children)
            for j in range(heads.shape[0]):
                local = rotation(rotvecs[j])
                h = heads[j]
                off = h - local * h
                p = parents[j]
                if p < 0:
                    GR[j] = local
                    Gt[j] = root[0] + off
                else:
                    GR[j] = GR[p] * local
                    Gt[j] = GR[p] * off + Gt[p]
                joints[j] = GR[j] * h + Gt[j]
            for c in range(cap_joint.shape[0]):
                q = cap_joint[c]
                p0[c] = GR[q] * c0[c] + Gt[q]
                p1[c] = GR[q] * c1[c] + Gt[q]
            zmin[0] = wp.float64(1.0e300)
            pen[0] = wp.float64(0.0)

        @wp.kernel
        def skin(rest: wp.array(dtype=wp.vec3d), start: wp.array(dtype=wp.int32), joint: wp.array(dtype=wp.int32),
                 weight: wp.array(dtype=wp.float64), GR: wp.array(dtype=wp.mat33d), Gt: wp.array(dtype=wp.vec3d),
                 out: wp.array(dtype=wp.vec3d), zmin: wp.array(dtype=wp.float64)):
            # linear blend skinning of one proxy vertex over its non-zero weights
            i = wp.tid()
            x = rest[i]
            y = wp.vec3d(wp.float64(0.0), wp.float64(0.0), wp.float64(0.0))
            for k in range(start[i], start[i + 1]):
                j = joint[k]
                y = y + weight[k] * (GR[j] * x + Gt[j])
            out[i] = y
            wp.atomic_min(zmin, 0, y[2])

        @wp.kernel
        def lift_project(points: wp.array(dtype=wp.vec3d), zmin: wp.array(dtype=wp.float64), floor: int,
                         R: wp.mat33d, t: wp.vec3d, K: wp.mat33d, clamp_lo: float, clamp_hi: float,
                         uv: wp.array(dtype=wp.vec2)):
            # stand the proxy on z = 0 (with `floor`) and project it into the rasteriser's buffer
            i = wp.tid()
            p = points[i]
            if floor != 0:
                p = wp.vec3d(p[0], p[1], p[2] - zmin[0])
                points[i] = p
            cam = R * p + t
            z = wp.max(cam[2], wp.float64(1.0e-6))
            q = K * cam
            u = wp.float32(q[0] / z)
            v = wp.float32(q[1] / z)
            uv[i] = wp.vec2(wp.clamp(u, clamp_lo, clamp_hi), wp.clamp(v, clamp_lo, clamp_hi))

        @wp.kernel
        def penetrate(points: wp.array(dtype=wp.vec3d), p0: wp.array(dtype=wp.vec3d), p1: wp.array(dtype=wp.vec3d),
                      radius: wp.array(dtype=wp.float64), reach2: wp.array(dtype=wp.float64, ndim=2),
                      pen: wp.array(dtype=wp.float64)):
            # the deepest a proxy vertex lies inside a capsule of another, non-touching part
            i = wp.tid()
            x = points[i]
            deepest = wp.float64(0.0)
            for c in range(p0.shape[0]):
                r2 = reach2[i, c]  # the squared reach; negative where the pair never counts
                if r2 < wp.float64(0.0):
                    continue
                a = p0[c]
                b = p1[c]
                m = x - (a + b) * wp.float64(0.5)
                if wp.dot(m, m) >= r2:
                    continue
                ab = b - a
                s = wp.clamp(wp.dot(x - a, ab) / wp.max(wp.dot(ab, ab), wp.float64(1.0e-12)), wp.float64(0.0), wp.float64(1.0))
                d = radius[c] - wp.length(x - (a + s * ab))
                deepest = wp.max(deepest, d)
            if deepest > wp.float64(0.0):
                wp.atomic_add(pen, 0, deepest)

        _KERNELS = (fk, skin, lift_project, penetrate)
    return _KERNELS


class KernelPoser:
    """Poses one rig's proxy and fills its silhouette through recorded warp launches.

    poser: the rig's numpy `Poser` (its rest data, weights and capsule tables); floor: stand
    the lowest proxy vertex on z = 0 (the energy's floor); raster: the target's `Rasteriser`
    (its point buffer is filled here); view: the `FitView` it rasterises for. `pose` returns
    the floor's lift [m] and fills `joints` (J, 3), `proxy` (P, 3), `cap_p0`, `cap_p1` (C, 3),
    `rot` (J, 3, 3) [m], all float64, lifted; `penetration` is the sum over proxy vertices of
    `Poser.penetration` [m]; `fill` rasterises the pose last posed."""

    def __init__(self, poser, floor: bool, raster, view) -> None:
        import warp as wp

        fk, skin, lift_project, penetrate = _kernels()
        self.floor = bool(floor)
        self.raster = raster
        P, C = len(poser.proxy_rest), len(poser.c0)
        if raster is not None and raster.points != P:  # the projection writes P points into its buffer
            raise InputError(f"KernelPoser: the rasteriser takes {raster.points} points, the proxy has {P}")
        w = poser.proxy_w
        nz = [np.flatnonzero(row) for row in w]
        start = np.zeros(P + 1, np.int32)
        start[1:] = np.cumsum([len(n) for n in nz])
        joint = np.concatenate(nz).astype(np.int32)
        weight = np.concatenate([w[i, n] for i, n in enumerate(nz)]).astype(np.float64)
        self.rotvecs = np.zeros((J, 3))
        self.root = np.zeros((1, 3))
        self.rot = np.zeros((J, 3, 3))
        self.Gt = np.zeros((J, 3))
        self.joints = np.zeros((J, 3))
        self.proxy = np.zeros((P, 3))
        self.cap_p0 = np.zeros((C, 3))
        self.cap_p1 = np.zeros((C, 3))
        self._zmin = np.zeros(1)
        self._pen = np.zeros(1)
        self._keep = [np.ascontiguousarray(poser.heads, np.float64), np.asarray(PARENTS, np.int32),
                      np.ascontiguousarray(poser.cap_joint, np.int32), np.ascontiguousarray(poser.c0, np.float64),
                      np.ascontiguousarray(poser.c1, np.float64), np.ascontiguousarray(poser.proxy_rest, np.float64),
                      start, joint, weight, np.ascontiguousarray(poser.cap_radius, np.float64),
                      np.ascontiguousarray(np.where(poser._reach_or_never >= 0, poser._reach_or_never ** 2, -1.0), np.float64)]
        heads, parents, cap_joint, c0, c1, rest, start, joint, weight, radius, reach = self._keep

        def arr(a: np.ndarray, dtype) -> "wp.array":
            return wp.array(a, dtype=dtype, device="cpu", copy=False)

        v3 = wp.vec3d
        a_GR, a_Gt, a_joints = arr(self.rot, wp.mat33d), arr(self.Gt, v3), arr(self.joints, v3)
        a_p0, a_p1, a_proxy = arr(self.cap_p0, v3), arr(self.cap_p1, v3), arr(self.proxy, v3)
        a_zmin, a_pen = arr(self._zmin, wp.float64), arr(self._pen, wp.float64)
        self._arrays = (a_GR, a_Gt, a_joints, a_p0, a_p1, a_proxy, a_zmin, a_pen)  # they wrap the numpy buffers
        self._fk = wp.launch(fk, dim=1, device="cpu", record_cmd=True, inputs=[
            arr(self.rotvecs, v3), arr(heads, v3), arr(parents, wp.int32), arr(self.root, v3), arr(cap_joint, wp.int32),
            arr(c0, v3), arr(c1, v3), a_GR, a_Gt, a_joints, a_p0, a_p1, a_zmin, a_pen])
        self._skin = wp.launch(skin, dim=P, device="cpu", record_cmd=True, inputs=[
            arr(rest, v3), arr(start, wp.int32), arr(joint, wp.int32), arr(weight, wp.float64), a_GR, a_Gt, a_proxy, a_zmin])
        self._pen_cmd = wp.launch(penetrate, dim=P, device="cpu", record_cmd=True, inputs=[
            a_proxy, a_p0, a_p1, arr(radius, wp.float64), arr(reach, wp.float64), a_pen])
        # far-off points (behind the camera) clamped a few images away, as Rasteriser does
        self._project = None
        if raster is not None:
            self._project = wp.launch(lift_project, dim=P, device="cpu", record_cmd=True, inputs=[
                a_proxy, a_zmin, int(self.floor), wp.mat33d(*view.R.ravel()), v3(*view.t), wp.mat33d(*view.K.ravel()),
                -4.0 * raster.width, 5.0 * raster.width, raster._w[0]])

    def pose(self, root_translation: np.ndarray, rotvecs: np.ndarray) -> float:
        """Pose (and, with a rasteriser, project) the proxy; returns the floor's lift [m] (0
        without `floor`). The joints and capsule ends are lifted too."""
        self.rotvecs[:] = rotvecs
        self.root[0] = root_translation
        self._fk.launch()
        self._skin.launch()
        lift = -float(self._zmin[0]) if self.floor else 0.0
        if self._project is not None:
            self._project.launch()  # lifts the proxy in place
        elif self.floor:
            self.proxy[:, 2] += lift
        if self.floor:
            self.joints[:, 2] += lift
            self.cap_p0[:, 2] += lift
            self.cap_p1[:, 2] += lift
        return lift

    def penetration(self) -> float:
        """Σ_p d_p [m] of the pose last posed (`Poser.penetration(...).sum()`)."""
        self._pen[0] = 0.0
        self._pen_cmd.launch()
        return float(self._pen[0])

    def fill(self) -> np.ndarray:
        """The silhouette of the pose last posed (the rasteriser's buffer)."""
        return self.raster.fill_projected()


__all__ = ["KernelPoser"]
