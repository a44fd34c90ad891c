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

Two more savings (0.73 -> 0.44 ms per evaluation over four yoga fits): `KernelPoser.hold`
keeps still the part of the body a block of the kinematic tree does not move, so that the
block's evaluations skin, project, fill and test only the part it moves, to the same bits
as a whole evaluation; and `PoseTerms` computes the energy's terms over the joints and feet
(E_reach, the keypoint terms, the feet's state, E_balance's support polygon) in one launch.

And three more (four yoga fits, 4,910 evaluations: 3.23 -> 1.94 s, the best of twelve runs
of each on one machine; the fits the same to the bit): every recorded launch is packed into
its ctypes arguments once instead of at every call (`replay` in tasks/body/silhouette.py);
the penetration tests a vertex only against the capsules near its part of the body
(`near_caps`: ~1,000 of ~33,000 vertex-capsule pairs), the others provably out of reach; and
a held pose's silhouette is counted against the mask only inside the moving part's box,
without composing the union (`_Union.mismatch_with`). The silhouette's spans are written as
8-byte words (tasks/body/silhouette.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from schemas.errors import InputError
from tasks.body.joints import PARENTS, J

_KERNELS = None


def _kernels():
    """(fk, skin, lift_project, penetrate) and the held part's (skin_some, lift_project_some,
    deepest_of, penetrate_held) and the terms' (extras), compiled on first use (cached under ~/.cache/warp)."""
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

        @wp.func
        def skin_vertex(i: int, rest: wp.array(dtype=wp.vec3d), start: wp.array(dtype=wp.int32),
                        joint: wp.array(dtype=wp.int32), weight: wp.array(dtype=wp.float64), GR: wp.array(dtype=wp.mat33d),
                        Gt: wp.array(dtype=wp.vec3d), out: wp.array(dtype=wp.vec3d), zmin: wp.array(dtype=wp.float64)):
            # linear blend skinning of proxy vertex i over its non-zero weights
            x = rest[i]
            y = wp.vec3d(wp.float64(0.0), wp.float64(0.0), wp.float64(0.0))
            for k in range(start[i], start[i + 1]):
                j = joint[k]
                y = y + weight[k] * (GR[j] * x + Gt[j])
            out[i] = y
            wp.atomic_min(zmin, 0, y[2])

        @wp.kernel
        def skin(rest: wp.array(dtype=wp.vec3d), start: wp.array(dtype=wp.int32), joint: wp.array(dtype=wp.int32),
                 weight: wp.array(dtype=wp.float64), GR: wp.array(dtype=wp.mat33d), Gt: wp.array(dtype=wp.vec3d),
                 out: wp.array(dtype=wp.vec3d), zmin: wp.array(dtype=wp.float64)):
            skin_vertex(wp.tid(), rest, start, joint, weight, GR, Gt, out, zmin)

        @wp.func
        def lift_project_vertex(i: int, points: wp.array(dtype=wp.vec3d), zmin: wp.array(dtype=wp.float64), floor: int,
                                R: wp.mat33d, t: wp.vec3d, K: wp.mat33d, clamp_lo: float, clamp_hi: float,
                                uv: wp.array(dtype=wp.vec2)):
            # stand vertex i on z = 0 (with `floor`) and project it into the rasteriser's buffer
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
        def lift_project(points: wp.array(dtype=wp.vec3d), zmin: wp.array(dtype=wp.float64), floor: int,
                         R: wp.mat33d, t: wp.vec3d, K: wp.mat33d, clamp_lo: float, clamp_hi: float,
                         uv: wp.array(dtype=wp.vec2)):
            lift_project_vertex(wp.tid(), points, zmin, floor, R, t, K, clamp_lo, clamp_hi, uv)

        @wp.func
        def depth_in(x: wp.vec3d, a: wp.vec3d, b: wp.vec3d, r: wp.float64, r2: wp.float64, deepest: wp.float64) -> wp.float64:
            # the penetration of x into one capsule (a, b, radius r, squared reach r2: negative where the
            # pair never counts), if deeper than `deepest`
            if r2 < wp.float64(0.0):
                return deepest
            m = x - (a + b) * wp.float64(0.5)
            if wp.dot(m, m) >= r2:
                return deepest
            ab = b - a
            s = wp.clamp(wp.dot(x - a, ab) / wp.max(wp.dot(ab, ab), wp.float64(1.0e-12)), wp.float64(0.0), wp.float64(1.0))
            d = r - wp.length(x - (a + s * ab))
            return wp.max(deepest, d)

        @wp.kernel
        def near_caps(points: wp.array(dtype=wp.vec3d), gstart: wp.array(dtype=wp.int32), gverts: wp.array(dtype=wp.int32),
                      p0: wp.array(dtype=wp.vec3d), p1: wp.array(dtype=wp.vec3d), greach: wp.array(dtype=wp.float64, ndim=2),
                      count: wp.array(dtype=wp.int32), caps: wp.array(dtype=wp.int32, ndim=2)):
            # the capsules that may hold a vertex of group g: those whose reach (the sphere about
            # their middle that depth_in tests first) meets the sphere about the group's mean that
            # holds all of its vertices, with 1 µm to spare; the rest fail depth_in's first test
            # for every vertex of the group (triangle inequality), so skipping them changes nothing
            g = wp.tid()
            lo = gstart[g]
            hi = gstart[g + 1]
            centre = wp.vec3d(wp.float64(0.0), wp.float64(0.0), wp.float64(0.0))
            for k in range(lo, hi):
                centre = centre + points[gverts[k]]
            centre = centre / wp.float64(hi - lo)
            r = wp.float64(0.0)
            for k in range(lo, hi):
                r = wp.max(r, wp.length(points[gverts[k]] - centre))
            m = int(0)
            for c in range(p0.shape[0]):
                e = greach[g, c]
                if e >= wp.float64(0.0):
                    if wp.length(centre - (p0[c] + p1[c]) * wp.float64(0.5)) < r + e + wp.float64(1.0e-6):
                        caps[g, m] = c
                        m += 1
            count[g] = m

        @wp.kernel
        def penetrate(points: wp.array(dtype=wp.vec3d), p0: wp.array(dtype=wp.vec3d), p1: wp.array(dtype=wp.vec3d),
                      radius: wp.array(dtype=wp.float64), reach2: wp.array(dtype=wp.float64, ndim=2),
                      group: wp.array(dtype=wp.int32), count: wp.array(dtype=wp.int32), caps: wp.array(dtype=wp.int32, ndim=2),
                      pen: wp.array(dtype=wp.float64)):
            # the deepest a proxy vertex lies inside a capsule of another, non-touching part (of
            # the capsules near its group, near_caps: the others cannot hold it)
            i = wp.tid()
            x = points[i]
            g = group[i]
            deepest = wp.float64(0.0)
            for k in range(count[g]):
                c = caps[g, k]
                deepest = depth_in(x, p0[c], p1[c], radius[c], reach2[i, c], deepest)
            if deepest > wp.float64(0.0):
                wp.atomic_add(pen, 0, deepest)

        # the held part's kernels (KernelPoser.hold): the same arithmetic over a subset of the
        # vertices or capsules, so that a held evaluation gives the whole one's numbers to the bit

        @wp.kernel
        def skin_some(rest: wp.array(dtype=wp.vec3d), start: wp.array(dtype=wp.int32), joint: wp.array(dtype=wp.int32),
                      weight: wp.array(dtype=wp.float64), GR: wp.array(dtype=wp.mat33d), Gt: wp.array(dtype=wp.vec3d),
                      which: wp.array(dtype=wp.int32), out: wp.array(dtype=wp.vec3d), zmin: wp.array(dtype=wp.float64)):
            skin_vertex(which[wp.tid()], rest, start, joint, weight, GR, Gt, out, zmin)

        @wp.kernel
        def lift_project_some(points: wp.array(dtype=wp.vec3d), zmin: wp.array(dtype=wp.float64), floor: int,
                              R: wp.mat33d, t: wp.vec3d, K: wp.mat33d, clamp_lo: float, clamp_hi: float,
                              which: wp.array(dtype=wp.int32), uv: wp.array(dtype=wp.vec2)):
            lift_project_vertex(which[wp.tid()], points, zmin, floor, R, t, K, clamp_lo, clamp_hi, uv)

        @wp.kernel
        def deepest_of(points: wp.array(dtype=wp.vec3d), p0: wp.array(dtype=wp.vec3d), p1: wp.array(dtype=wp.vec3d),
                       radius: wp.array(dtype=wp.float64), reach2: wp.array(dtype=wp.float64, ndim=2),
                       caps: wp.array(dtype=wp.int32), out: wp.array(dtype=wp.float64)):
            # each vertex's deepest over the capsules `caps` (0 outside them all)
            i = wp.tid()
            x = points[i]
            deepest = wp.float64(0.0)
            for k in range(caps.shape[0]):
                c = caps[k]
                deepest = depth_in(x, p0[c], p1[c], radius[c], reach2[i, c], deepest)
            out[i] = deepest

        @wp.kernel
        def penetrate_held(points: wp.array(dtype=wp.vec3d), p0: wp.array(dtype=wp.vec3d), p1: wp.array(dtype=wp.vec3d),
                           radius: wp.array(dtype=wp.float64), reach2: wp.array(dtype=wp.float64, ndim=2),
                           moving: wp.array(dtype=wp.int32), held: wp.array(dtype=wp.float64),
                           cap_moves: wp.array(dtype=wp.int32), group: wp.array(dtype=wp.int32),
                           count: wp.array(dtype=wp.int32), caps: wp.array(dtype=wp.int32, ndim=2),
                           pen: wp.array(dtype=wp.float64)):
            # `penetrate` with a held vertex's deepest over the held capsules already known (the
            # capsules near its group, near_caps, as there)
            i = wp.tid()
            x = points[i]
            g = group[i]
            deepest = wp.float64(0.0)
            if moving[i] != 0:
                for k in range(count[g]):
                    c = caps[g, k]
                    deepest = depth_in(x, p0[c], p1[c], radius[c], reach2[i, c], deepest)
            else:
                deepest = held[i]
                for k in range(count[g]):
                    c = caps[g, k]
                    if cap_moves[c] != 0:
                        deepest = depth_in(x, p0[c], p1[c], radius[c], reach2[i, c], deepest)
            if deepest > wp.float64(0.0):
                wp.atomic_add(pen, 0, deepest)

        @wp.func
        def pixel(p: wp.vec3d, R: wp.mat33d, t: wp.vec3d, K: wp.mat33d) -> wp.vec2d:
            # FitView.project of one point
            q = K * (R * p + t)
            z = wp.max((R * p + t)[2], wp.float64(1.0e-6))
            return wp.vec2d(q[0] / z, q[1] / z)

        @wp.func
        def robust(uv: wp.vec2d, want: wp.vec2d, conf: wp.float64, s2: wp.float64) -> wp.float64:
            # one landmark of E_kp / E_hand: conf s² d² / (d² + s²)
            d = uv - want
            d2 = wp.dot(d, d)
            return conf * s2 * d2 / (d2 + s2)

        @wp.func
        def cosine(d: wp.vec2d, want: wp.vec2d) -> wp.float64:
            n = wp.sqrt(d[0] * d[0] + d[1] * d[1])
            if n > wp.float64(1.0e-9):
                return wp.dot(d, want) / n
            return wp.float64(0.0)

        @wp.func
        def cross(o: wp.vec2d, a: wp.vec2d, b: wp.vec2d) -> wp.float64:
            u = a - o
            v = b - o
            return wp.float64(u[0] * v[1] - u[1] * v[0])

        @wp.func
        def support(proxy: wp.array(dtype=wp.vec3d), contact_m: wp.float64, margin: wp.float64,
                    pts: wp.array(dtype=wp.vec2d), hull: wp.array(dtype=wp.vec2d)) -> wp.float64:
            # tasks/body/support.py balance_excess: the centre of mass (the proxy's mean) seen from
            # above against the convex hull of the vertices within contact_m of the floor, their
            # floor-plane positions rounded to float32 as cv2.convexHull takes them there
            sx = wp.float64(0.0)
            sy = wp.float64(0.0)
            n = int(0)
            for i in range(proxy.shape[0]):
                p = proxy[i]
                sx += p[0]
                sy += p[1]
                if p[2] < contact_m:
                    q = wp.vec2d(wp.float64(wp.float32(p[0])), wp.float64(wp.float32(p[1])))
                    # insertion by (x, y): the monotone chain's order
                    k = n
                    while k > 0 and (pts[k - 1][0] > q[0] or (pts[k - 1][0] == q[0] and pts[k - 1][1] > q[1])):
                        pts[k] = pts[k - 1]
                        k -= 1
                    pts[k] = q
                    n += 1
            if n == 0:
                return wp.float64(0.0)
            count = wp.float64(proxy.shape[0])
            com = wp.vec2d(sx / count, sy / count)
            # Andrew's monotone chain, collinear points dropped (as cv2.convexHull drops them)
            m = int(0)
            for i in range(n):
                while m >= 2 and cross(hull[m - 2], hull[m - 1], pts[i]) <= wp.float64(0.0):
                    m -= 1
                hull[m] = pts[i]
                m += 1
            lower = m + 1
            for r in range(n - 1):
                i = n - 2 - r
                while m >= lower and cross(hull[m - 2], hull[m - 1], pts[i]) <= wp.float64(0.0):
                    m -= 1
                hull[m] = pts[i]
                m += 1
            if n > 1:
                m -= 1  # the chain closed on its first point
            if m < 3:  # a support of one or two points: the distance to that point or segment
                a = hull[0]
                b = hull[m - 1]
                ab = b - a
                t = wp.clamp(wp.dot(com - a, ab) / wp.max(wp.dot(ab, ab), wp.float64(1.0e-12)), wp.float64(0.0), wp.float64(1.0))
                return wp.length(com - (a + t * ab)) + margin
            cx = wp.float64(0.0)
            cy = wp.float64(0.0)
            for i in range(m):
                cx += hull[i][0]
                cy += hull[i][1]
            centre = wp.vec2d(cx / wp.float64(m), cy / wp.float64(m))
            # the largest edge-line distance, with the normals' sign that puts the hull's centre inside
            worst = wp.float64(-1.0e300)
            worst_centre = wp.float64(-1.0e300)
            for i in range(m):
                a = hull[i]
                e = hull[(i + 1) % m] - a
                length = wp.sqrt(e[0] * e[0] + e[1] * e[1])
                if length > wp.float64(1.0e-9):
                    nrm = wp.vec2d(e[1] / length, -e[0] / length)
                    off = wp.dot(nrm, a)
                    worst = wp.max(worst, wp.dot(nrm, com) - off)
                    worst_centre = wp.max(worst_centre, wp.dot(nrm, centre) - off)
                    # the flipped normals' values, for a hull in the other winding
            if worst_centre > wp.float64(0.0):
                worst = wp.float64(-1.0e300)
                for i in range(m):
                    a = hull[i]
                    e = hull[(i + 1) % m] - a
                    length = wp.sqrt(e[0] * e[0] + e[1] * e[1])
                    if length > wp.float64(1.0e-9):
                        nrm = wp.vec2d(e[1] / length, -e[0] / length)
                        worst = wp.max(worst, wp.dot(-nrm, com) + wp.dot(nrm, a))
            return wp.max(worst + margin, wp.float64(0.0))

        @wp.kernel
        def extras(joints: wp.array(dtype=wp.vec3d), rot: wp.array(dtype=wp.mat33d), proxy: wp.array(dtype=wp.vec3d),
                   R: wp.mat33d, t: wp.vec3d, K: wp.mat33d, chest: int, arms: wp.array(dtype=wp.int32, ndim=2),
                   behind: wp.float64, kpj: wp.array(dtype=wp.int32), kpuv: wp.array(dtype=wp.vec2d),
                   kpconf: wp.array(dtype=wp.float64), s2: wp.float64, didx: wp.array(dtype=wp.int32),
                   dneed: wp.array(dtype=wp.float64), dsign: wp.array(dtype=wp.float64), pairs: wp.array(dtype=wp.int32, ndim=2),
                   hoff: wp.array(dtype=wp.vec3d), huv: wp.array(dtype=wp.vec2d), hconf: wp.array(dtype=wp.float64),
                   fj: int, foff: wp.array(dtype=wp.vec3d), fuv: wp.array(dtype=wp.vec2d), fconf: wp.array(dtype=wp.float64),
                   tlines: wp.array(dtype=wp.int32, ndim=2), twant: wp.array(dtype=wp.vec2d), tconf: wp.array(dtype=wp.float64),
                   lean: wp.vec3d, fstart: wp.array(dtype=wp.int32), fverts: wp.array(dtype=wp.int32),
                   contact_m: wp.float64, margin: wp.float64, pts: wp.array(dtype=wp.vec2d), hull: wp.array(dtype=wp.vec2d),
                   out: wp.array(dtype=wp.float64)):
            # one thread: the pose energy's terms over the joints and feet (PoseTerms)
            back = wp.vec3d(rot[chest][0, 1], rot[chest][1, 1], rot[chest][2, 1])
            reach = wp.float64(0.0)
            for a in range(arms.shape[0]):
                for e in range(1, 3):
                    d = joints[arms[a, e]] - joints[arms[a, 0]]
                    b = wp.dot(d, back) / wp.max(wp.length(d), wp.float64(1.0e-9))
                    reach += wp.max(b - behind, wp.float64(0.0))
            out[0] = reach
            kp = wp.float64(0.0)
            for k in range(kpj.shape[0]):
                kp += robust(pixel(joints[kpj[k]], R, t, K), kpuv[k], kpconf[k], s2)
            out[1] = kp
            # pairs: rows (hips), (shoulders), (wrists) - the hands' joints
            hz = ((R * joints[pairs[0, 0]] + t)[2] + (R * joints[pairs[0, 1]] + t)[2]) / wp.float64(2.0)
            depth = wp.float64(0.0)
            for k in range(didx.shape[0]):
                rel = (R * joints[kpj[didx[k]]] + t)[2] - hz
                depth += wp.max(wp.float64(0.0), dneed[k] - dsign[k] * rel)
            out[2] = depth
            hands = wp.float64(0.0)
            for h in range(2):
                j = pairs[2, h]
                hands += robust(pixel(joints[j] + rot[j] * hoff[h], R, t, K), huv[h], hconf[h], s2)
            out[3] = hands
            face = wp.float64(0.0)
            for k in range(foff.shape[0]):
                face += robust(pixel(joints[fj] + rot[fj] * foff[k], R, t, K), fuv[k], fconf[k], s2)
            out[13] = face
            turn = wp.float64(0.0)
            for k in range(tlines.shape[0]):
                ca = R * joints[tlines[k, 0]] + t
                cb = R * joints[tlines[k, 1]] + t
                turn += tconf[k] * (wp.float64(1.0) - cosine(wp.vec2d(cb[0] - ca[0], cb[2] - ca[2]), twant[k]))
            out[4] = turn
            out[5] = wp.float64(0.0)
            if lean[2] > wp.float64(0.0):  # (want y, want z, confidence); 0: no trunk line
                s0 = R * joints[pairs[1, 0]] + t
                s1 = R * joints[pairs[1, 1]] + t
                h0 = R * joints[pairs[0, 0]] + t
                h1 = R * joints[pairs[0, 1]] + t
                two = wp.float64(2.0)
                trunk = wp.vec2d((s0[1] + s1[1]) / two - (h0[1] + h1[1]) / two, (s0[2] + s1[2]) / two - (h0[2] + h1[2]) / two)
                out[5] = lean[2] * (wp.float64(1.0) - cosine(trunk, wp.vec2d(lean[0], lean[1])))
            for f in range(2):
                lo = wp.float64(1.0e300)
                sx = wp.float64(0.0)
                sy = wp.float64(0.0)
                for k in range(fstart[f], fstart[f + 1]):
                    p = proxy[fverts[k]]
                    lo = wp.min(lo, p[2])
                    sx += p[0]
                    sy += p[1]
                n = wp.float64(wp.max(fstart[f + 1] - fstart[f], 1))
                out[6 + f] = lo
                out[8 + 2 * f] = sx / n
                out[9 + 2 * f] = sy / n
            out[12] = support(proxy, contact_m, margin, pts, hull)


        _KERNELS = (fk, skin, lift_project, penetrate, skin_some, lift_project_some, deepest_of, penetrate_held, extras,
                    near_caps)
    return _KERNELS


def _record(kernel, dim: int, inputs: list):
    """The CPU launch of `kernel` over `dim` threads with `inputs`, recorded and packed once
    (tasks/body/silhouette.py `replay`): calling it runs the kernel."""
    import warp as wp

    from tasks.body.silhouette import replay

    return replay(wp.launch(kernel, dim=dim, device="cpu", record_cmd=True, inputs=inputs))


class PoseTerms:
    """The pose energy's terms over the joints and feet of the pose a `KernelPoser` last posed,
    in one kernel launch instead of some twenty numpy calls (tasks/body/fit.py `PoseEnergy.terms`):
    `__call__` returns (14,) float64 - E_reach, E_kp, E_depth, E_hand, E_turn, E_lean before
    their weights (as `reach_excess` and the `KeypointTerms` methods give them; 0 without
    keypoints), each foot's lowest height [m] (2) and floor-plane centre [m] (2 x 2), as
    `foot_state` gives them, E_balance before its weight [m] (`balance_excess` with
    `contact_m` and `margin`; the pose must stand on the floor for it to mean anything), and
    E_face (`KeypointTerms.face` of the points `face_offset` (3, 3) [m] carried by joint
    `face_joint`).
    Agrees with the numpy terms to ~1e-12 (tested)."""

    def __init__(self, kernel: "KernelPoser", view, chest: int, arms, behind: float, keypoints, hand_offset: np.ndarray,
                 hand_joints, hips, shoulders, feet: tuple[np.ndarray, np.ndarray], contact_m: float, margin: float,
                 face_joint: int, face_offset: np.ndarray) -> None:
        import warp as wp

        from tasks.body.keypoints import _KP_JOINTS

        extras = _kernels()[8]
        kt = keypoints
        i32 = np.int32
        n = len(_KP_JOINTS)
        if kt is None:  # no keypoints: those terms are 0
            kpconf, kpuv, s2 = np.zeros(n), np.zeros((n, 2)), 1.0
            didx, dneed, dsign = np.zeros(0, i32), np.zeros(0), np.zeros(0)
            huv, hconf = np.zeros((2, 2)), np.zeros(2)
            fuv, fconf = np.zeros((len(face_offset), 2)), np.zeros(len(face_offset))
            tlines, twant, tconf = np.zeros((0, 2), i32), np.zeros((0, 2)), np.zeros(0)
            lean = (0.0, 0.0, 0.0)
        else:
            kpconf, kpuv, s2 = np.asarray(kt.conf, np.float64), np.asarray(kt.uv, np.float64), float(kt.s2)
            didx = np.asarray(kt.depth_idx, i32)
            dneed, dsign = np.asarray(kt.depth_need, np.float64), np.asarray(kt.depth_sign, np.float64)
            huv, hconf = np.asarray(kt.hand_uv, np.float64), np.asarray(kt.hand_conf, np.float64)
            fuv, fconf = np.asarray(kt.face_uv, np.float64), np.asarray(kt.face_conf, np.float64)
            tlines = np.asarray([ab for ab, _, _ in kt.turn_lines], i32).reshape(-1, 2)
            twant = np.asarray([w for _, w, _ in kt.turn_lines], np.float64).reshape(-1, 2)
            tconf = np.asarray([c for _, _, c in kt.turn_lines], np.float64)
            lean = (0.0, 0.0, 0.0) if kt.lean is None else (float(kt.lean[0][0]), float(kt.lean[0][1]), float(kt.lean[1]))
            if lean[2] <= 0:
                lean = (0.0, 0.0, 0.0)
        fstart = np.array([0, len(feet[0]), len(feet[0]) + len(feet[1])], i32)
        self.out = np.zeros(14)
        P = len(kernel.proxy)
        self._pts, self._hull = np.zeros((P, 2)), np.zeros((2 * P + 2, 2))  # the support polygon's scratch
        self._keep = keep = [np.ascontiguousarray(a) for a in (
            np.asarray(arms, i32).reshape(-1, 3), np.asarray(_KP_JOINTS, i32), kpuv, kpconf, didx, dneed, dsign,
            np.asarray([list(hips), list(shoulders), list(hand_joints)], i32), np.asarray(hand_offset, np.float64),
            huv, hconf, tlines, twant, tconf, fstart, np.concatenate(feet).astype(i32),
            np.asarray(face_offset, np.float64).reshape(-1, 3), fuv, fconf)]
        arms_, kpj, kpuv_, kpconf_, didx_, dneed_, dsign_, pairs, hoff, huv_, hconf_, tl, tw, tc, fs, fv, foff, fuv_, fconf_ = keep

        def arr(a, dtype):
            return wp.array(a, dtype=dtype, device="cpu", copy=False)

        a_GR, a_Gt, a_joints, a_p0, a_p1, a_proxy, a_zmin, a_pen = kernel._arrays
        v2, v3 = wp.vec2d, wp.vec3d
        self._cmd = _record(extras, 1, [
            a_joints, a_GR, a_proxy, wp.mat33d(*view.R.ravel()), v3(*view.t), wp.mat33d(*view.K.ravel()), int(chest),
            arr(arms_, wp.int32), float(behind), arr(kpj, wp.int32), arr(kpuv_, v2), arr(kpconf_, wp.float64), float(s2),
            arr(didx_, wp.int32), arr(dneed_, wp.float64), arr(dsign_, wp.float64), arr(pairs, wp.int32), arr(hoff, v3),
            arr(huv_, v2), arr(hconf_, wp.float64), int(face_joint), arr(foff, v3), arr(fuv_, v2), arr(fconf_, wp.float64),
            arr(tl, wp.int32), arr(tw, v2), arr(tc, wp.float64), v3(*lean),
            arr(fs, wp.int32), arr(fv, wp.int32), float(contact_m), float(margin), arr(self._pts, v2), arr(self._hull, v2),
            arr(self.out, wp.float64)])

    def __call__(self) -> np.ndarray:
        """The terms of the pose the kernel poser last posed (the buffer, overwritten by the next call)."""
        self._cmd()
        return self.out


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

        fk, skin, lift_project, penetrate = _kernels()[:4]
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
        self._fk = _record(fk, 1, [
            arr(self.rotvecs, v3), arr(heads, v3), arr(parents, wp.int32), arr(self.root, v3), arr(cap_joint, wp.int32),
            arr(c0, v3), arr(c1, v3), a_GR, a_Gt, a_joints, a_p0, a_p1, a_zmin, a_pen])
        self._skin = _record(skin, P, [
            arr(rest, v3), arr(start, wp.int32), arr(joint, wp.int32), arr(weight, wp.float64), a_GR, a_Gt, a_proxy, a_zmin])
        # the proxy's vertices grouped by the joint that weighs most in their skinning, and the
        # reach of each capsule over each group (-1 where no vertex of the group counts it):
        # near_caps lists per evaluation the capsules near each group, which alone the
        # penetration tests (on two yoga frames 700-1,800 of the 32,890 vertex-capsule pairs)
        vgroup = np.unique(np.argmax(w, axis=1), return_inverse=True)[1].astype(np.int32)
        G = int(vgroup.max()) + 1
        gverts = np.argsort(vgroup, kind="stable").astype(np.int32)
        gstart = np.zeros(G + 1, np.int32)
        gstart[1:] = np.cumsum(np.bincount(vgroup, minlength=G))
        counts_any = np.zeros((G, C), bool)
        np.logical_or.at(counts_any, vgroup, np.asarray(poser._reach_or_never) >= 0)
        greach = np.where(counts_any, np.asarray(poser.cap_reach, np.float64)[None], -1.0)
        self._near = [vgroup, gverts, gstart, np.ascontiguousarray(greach, np.float64), np.zeros(G, np.int32),
                      np.zeros((G, C), np.int32)]
        a_group, a_count, a_caps = arr(vgroup, wp.int32), arr(self._near[4], wp.int32), arr(self._near[5], wp.int32)
        self._near_arrays = (a_group, a_count, a_caps)
        self._near_cmd = _record(_kernels()[9], G, [
            a_proxy, arr(gstart, wp.int32), arr(gverts, wp.int32), a_p0, a_p1, arr(self._near[3], wp.float64), a_count, a_caps])
        self._pen_cmd = _record(penetrate, P, [
            a_proxy, a_p0, a_p1, arr(radius, wp.float64), arr(reach, wp.float64), a_group, a_count, a_caps, a_pen])
        # far-off points (behind the camera) clamped a few images away, as Rasteriser does
        self._project = None
        self._view = view
        if raster is not None:
            self._project = _record(lift_project, P, [
                a_proxy, a_zmin, int(self.floor), wp.mat33d(*view.R.ravel()), v3(*view.t), wp.mat33d(*view.K.ravel()),
                -4.0 * raster.width, 5.0 * raster.width, raster._w[0]])

        self._poser = poser
        self._held: _Held | None = None
        self._last_held = False
        self.filled = raster  # what the last `fill` filled: .image, .box, .mismatch_with (a Rasteriser or the held union)

    def pose(self, root_translation: np.ndarray, rotvecs: np.ndarray) -> float:
        """Pose (and, with a rasteriser, project) the proxy; returns the floor's lift [m] (0
        without `floor`). The joints and capsule ends are lifted too. While a part is held
        (`hold`) and this pose moves only the rest, only the rest is skinned and projected."""
        self.rotvecs[:] = rotvecs
        self.root[0] = root_translation
        self._fk()
        h = self._held
        self._last_held = False
        if h is not None and np.array_equal(self.root[0], h.root) and np.array_equal(self.rotvecs[h.still], h.rotvecs):
            h.skin()  # the moving vertices' minimum into the zmin that fk cleared
            zmin = min(float(self._zmin[0]), h.zmin_still)
            if not self.floor or zmin == h.zmin:
                if h.dirty:  # a whole evaluation since moved the held vertices with another lift
                    self.proxy[h.still_v] = h.proxy[h.still_v]
                    h.dirty = False
                self.raster._uv[h.edge] = h.uv[h.edge]  # the points the moving faces share with the held ones
                self._zmin[0] = zmin
                h.project()
                self._last_held = True
                return self._lift()
        if h is not None:
            h.dirty = True  # posed whole (another part moved, or the floor): the held vertices move too
        self._skin()
        if self._project is not None:
            self._project()  # lifts the proxy in place
            return self._lift()
        lift = self._lift()
        if self.floor:
            self.proxy[:, 2] += lift
        return lift

    def _lift(self) -> float:
        """The floor's lift [m] from the proxy's lowest point, applied to the joints and capsules."""
        lift = -float(self._zmin[0]) if self.floor else 0.0
        if self.floor:
            self.joints[:, 2] += lift
            self.cap_p0[:, 2] += lift
            self.cap_p1[:, 2] += lift
        return lift

    def penetration(self) -> float:
        """Σ_p d_p [m] of the pose last posed (`Poser.penetration(...).sum()`)."""
        self._pen[0] = 0.0
        self._near_cmd()
        (self._held.penetrate if self._last_held else self._pen_cmd)()
        return float(self._pen[0])

    def fill(self) -> None:
        """Fill the silhouette of the pose last posed into `filled`: the rasteriser, or while a
        part is held and the pose moved only the rest, the union of the held part's and the
        rest's (its `.image` composed when asked for)."""
        if not self._last_held:
            self.filled = self.raster
            self.raster.fill_projected()
            return
        h = self._held
        h.moving_r.fill_projected()
        h.union.compose(h.still_r, h.moving_r)
        self.filled = h.union

    def hold(self, root_translation: np.ndarray, rotvecs: np.ndarray, moving: np.ndarray) -> bool:
        """Pose (root_translation (3,) [m], rotvecs (J, 3) [rad]) and keep still what the joints
        `moving` ((J,) bool) and their descendants do not move: until `release`, a pose that
        differs from this one only in those joints' rotations (and, standing on the floor,
        leaves its lowest point where it was) skins and projects only the vertices they move,
        fills only the triangles touching those, counts only their penetration and that into
        their capsules, and gives the whole evaluation's numbers to the bit (a pose fit spends
        most of its evaluations on a limb or the torso: tasks/body/fit.py `optimise_pose`).
        Returns False, holding nothing, where the moving part is most of the body (the root
        moves everything), or without a rasteriser."""
        self.release()
        poser = self._poser
        move = np.zeros(J, bool)
        move[np.asarray(moving, bool)] = True
        for j, p in enumerate(PARENTS):  # tree order: every parent before its children
            if p >= 0 and move[p]:
                move[j] = True
        if self._project is None or move[0] or not move.any():
            return False
        start, joint = self._keep[6], self._keep[7]
        counts = np.diff(start)
        vmove = np.zeros(len(counts), bool)
        np.logical_or.at(vmove, np.repeat(np.arange(len(counts)), counts), move[joint])
        if vmove.mean() > 0.6 or not vmove.any():  # most of the body, or none of the proxy, moves
            return False
        faces = self.raster._faces
        fmove = vmove[faces].any(axis=1)
        # the held pose, posed whole, its still vertices' lowest point before the lift
        self.rotvecs[:] = rotvecs
        self.root[0] = root_translation
        self._fk()
        self._skin()
        zmin = float(self._zmin[0])
        zmin_still = float(self.proxy[~vmove, 2].min()) if (~vmove).any() else np.inf
        self._project()
        self._lift()
        import warp as wp

        from tasks.body.silhouette import Rasteriser

        skin_some, lift_project_some, deepest_of, penetrate_held = _kernels()[4:8]
        v3 = wp.vec3d
        a_GR, a_Gt, a_joints, a_p0, a_p1, a_proxy, a_zmin, a_pen = self._arrays
        heads, parents, cap_joint, c0, c1, rest, start, joint, weight, radius, reach = self._keep
        r = self.raster
        still_r = Rasteriser(faces[~fmove], r.width, r.height, r.points, cull=r.cull, share=r)
        still_r.fill_projected()
        moving_r = Rasteriser(faces[fmove], r.width, r.height, r.points, cull=r.cull, share=r)
        which = np.flatnonzero(vmove).astype(np.int32)
        cmove = move[np.asarray(poser.cap_joint)]
        still_caps = np.flatnonzero(~cmove).astype(np.int32)
        deep = np.zeros(len(vmove))
        keep = [which, still_caps, vmove.astype(np.int32), deep, cmove.astype(np.int32)]

        def arr(a, dtype):
            return wp.array(a, dtype=dtype, device="cpu", copy=False)

        wp.launch(deepest_of, dim=len(vmove), device="cpu", inputs=[
            a_proxy, a_p0, a_p1, arr(radius, wp.float64), arr(reach, wp.float64), arr(still_caps, wp.int32),
            arr(deep, wp.float64)])
        edge = np.setdiff1d(np.unique(faces[fmove]), which).astype(np.int64)
        view = self._view
        self._held = _Held(
            root=self.root[0].copy(), rotvecs=self.rotvecs[~move].copy(), still=~move, still_v=~vmove,
            zmin=zmin, zmin_still=zmin_still, proxy=self.proxy.copy(), uv=r._uv.copy(), edge=edge,
            still_r=still_r, moving_r=moving_r, union=_Union(r.height, r.width), keep=keep,
            skin=_record(skin_some, len(which), [
                arr(rest, v3), arr(start, wp.int32), arr(joint, wp.int32), arr(weight, wp.float64), a_GR, a_Gt,
                arr(which, wp.int32), a_proxy, a_zmin]),
            project=_record(lift_project_some, len(which), [
                a_proxy, a_zmin, int(self.floor), wp.mat33d(*view.R.ravel()), v3(*view.t), wp.mat33d(*view.K.ravel()),
                -4.0 * r.width, 5.0 * r.width, arr(which, wp.int32), r._w[0]]),
            penetrate=_record(penetrate_held, len(vmove), [
                a_proxy, a_p0, a_p1, arr(radius, wp.float64), arr(reach, wp.float64), arr(keep[2], wp.int32),
                arr(deep, wp.float64), arr(keep[4], wp.int32), *self._near_arrays, a_pen]))
        return True

    def release(self) -> None:
        """Hold nothing (`hold`): every pose is posed whole again."""
        self._held = None
        self._last_held = False


class _Union:
    """The union of the held part's fill (`still`, filled once per hold) and the moving part's
    (refilled every evaluation), (height, width) uint8 {0, 1}, with its box (x, y, w, h).

    The image is composed only when asked for (`image`): the pose energy needs only its box
    and its mismatch against the target's mask (`mismatch_with`), which is the still part's
    mismatch, counted once per hold, corrected inside the moving part's box - the same count
    as over the composed image, for a fraction of the pixels."""

    def __init__(self, height: int, width: int) -> None:
        self._image = np.zeros((height, width), np.uint8)
        self._drawn = (0, 0, 0, 0)  # the box of what _image holds now
        self._fresh = True
        self._parts = None
        self._still = None  # (mask, still XOR mask, its count) for the last mask asked about
        self.box = (0, 0, 0, 0)

    def compose(self, still, moving) -> None:
        """The union of `still` and `moving` (Rasterisers) as they are now."""
        from tasks.body.silhouette import box_union

        self._parts = (still, moving)
        self.box = box_union(still.box, moving.box)
        self._fresh = False

    @property
    def image(self) -> np.ndarray:
        """The composed union (a buffer, overwritten by a later composition); only the last box
        is cleared before the next one."""
        if not self._fresh:
            from tasks.body.silhouette import box_window

            x, y, w, h = self._drawn
            self._image[y:y + h, x:x + w] = 0
            rows, cols = box_window(self.box)
            a, b = self._parts
            np.bitwise_or(a.image[rows, cols], b.image[rows, cols], out=self._image[rows, cols])
            self._drawn, self._fresh = self.box, True
        return self._image

    def mismatch_with(self, mask: np.ndarray, rect: tuple[int, int, int, int]) -> int:
        """E_s: the pixels where the union and `mask` (height, width) uint8 {0, 1} differ (as
        `Rasteriser.mismatch_with`; the mask's box `rect` is not needed here)."""
        still, moving = self._parts
        if self._still is None or self._still[0] is not mask:
            diff = cv2.bitwise_xor(still.image, mask)
            self._still = (mask, diff, cv2.countNonZero(diff))
        _, diff, total = self._still
        x, y, w, h = moving.box
        if w <= 0 or h <= 0:
            return total
        rows, cols = slice(y, y + h), slice(x, x + w)  # outside it the union is the still part
        now = cv2.bitwise_xor(cv2.bitwise_or(still.image[rows, cols], moving.image[rows, cols]), mask[rows, cols])
        return total - cv2.countNonZero(diff[rows, cols]) + cv2.countNonZero(now)


@dataclass
class _Held:
    """`KernelPoser.hold`'s still part: the held pose (root (3,), the still joints' rotvecs),
    which joints and vertices stay still, the lowest point (before the lift) of all and of the
    still vertices, the proxy and its pixels as posed whole, the still vertices the moving
    faces share (`edge`), the two rasterisers (still: filled once), and the recorded launches."""

    root: np.ndarray
    rotvecs: np.ndarray
    still: np.ndarray
    still_v: np.ndarray
    zmin: float
    zmin_still: float
    proxy: np.ndarray
    uv: np.ndarray
    edge: np.ndarray
    still_r: object
    moving_r: object
    union: _Union
    keep: list
    skin: object
    project: object
    penetrate: object
    dirty: bool = False


__all__ = ["KernelPoser", "PoseTerms"]
