"""Silhouette warping (thesis §6.2.3): contour correspondences between the garment's outline
and the actor's, diffused by radial basis functions into a smooth warp of the contour's
neighbourhood.

Correspondences come from two sources:

* user segments (`contour_pairs` edits): start and end points on the garment and on the
  actor silhouette at keyframes, interpolated linearly between keyframes (the i-th pair of a
  keyframe continues the i-th of the keyframe before), snapped to the nearest contour pixel of the frame, traced along the contour (the
  shorter way round) and matched by arc length;
* automatically, where the user gave none (`source="garment"`, the thesis' choice): points
  of the garment's outline that lie on the rendered actor's outline (no body or garment beyond
  them) and hug the body model (its outline within `tight` px: a skirt's flare is not pulled
  onto the legs), each matched to the nearest actor contour point whose outward normal agrees
  and that lies along that normal, the displacements median-filtered along the contour. The
  garment then sits on the actor's outline (`stand_off` px outside it keeps some ease).
  `source="body"` moves the body model's outline near the garment onto the actor's instead
  and carries that correction over to the garment: the body's misfit is removed and the
  garment keeps all its ease. Measured on yoga (T-shirt, fitted body, 30 frames): garment
  pixels outside the actor 16.4 % -> 6.5 % with "garment", 14.2 % with a 1.6 cm stand-off,
  15.1 % with "body" (most of what stays is the shirt's ease over the skin).

Fields use the backward convention of DESIGN.md §4: the value at an output pixel is the
offset to where the layer is sampled. A correspondence garment p -> actor q is therefore a
centre at q with value p − q.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import Field

from schemas.edits import ContourPair
from schemas.errors import InputError
from schemas.params import TaskParams

__all__ = ["Segment", "SilhouetteParams", "auto_matches", "contours", "interpolate_segments", "rbf_field", "segment_matches"]


class Segment(TaskParams):
    """A user contour segment at one frame: garment start/end and actor start/end [px]."""

    name: str
    garment: tuple[tuple[float, float], tuple[float, float]]
    actor: tuple[tuple[float, float], tuple[float, float]]
    #: the keyframe(s) it was interpolated from, for error messages
    source: str = ""


class SilhouetteParams(TaskParams):
    source: str = Field(default="garment", pattern="^(body|garment)$",
                        description="automatic matches move the body's outline (body) or the garment's (garment) onto the actor's")
    near: float = Field(default=15.0, gt=0, description="source body: outline points this close [px] to the garment")
    tight: float = Field(default=12.0, gt=0, description="source garment: only where the body's outline is this close [px] to the garment's")
    stand_off: float = Field(default=0.0, ge=0, description="source garment: the garment's outline is matched this far [px] outside "
                             "the actor's (the cloth's ease over the skin; warp_field sets it from WarpParams.stand_off in metres)")
    max_dist: float = Field(default=40.0, gt=0, description="an automatic match moves a contour point at most this far [px]")
    min_normal_dot: float = Field(default=0.5, ge=-1, le=1, description="outward normals of matched points agree at least this much")
    median: int = Field(default=31, ge=1, description="median window along the contour [points]")
    step: int = Field(default=4, ge=1, description="one RBF centre per this many contour points")
    snap: float = Field(default=30.0, gt=0, description="a user point farther than this [px] from every contour is an error")
    sigma: float = Field(default=20.0, gt=0, description="the warp fades out this far [px] from the matched contour")
    smoothing: float = Field(default=200.0, ge=0, description="RBF smoothing (scipy's RBFInterpolator): a smooth field, "
                             "not one through every match (their noise is the garment edge's flicker)")
    grid: int = Field(default=4, ge=1, description="the RBF is evaluated every this many pixels and interpolated")


def interpolate_segments(pairs: list[ContourPair], frame: int) -> list[Segment]:
    """The user segments at `frame`. Segment i is the i-th contour pair (in file order) of
    each keyframe that has one; its points are interpolated linearly between the keyframes
    bracketing `frame` (a segment exists from its first keyframe to its last)."""
    by_frame: dict[int, list[ContourPair]] = {}
    for p in pairs:
        by_frame.setdefault(p.frame, []).append(p)
    count = max((len(v) for v in by_frame.values()), default=0)
    out = []
    for i in range(count):
        ps = sorted((v[i] for v in by_frame.values() if len(v) > i), key=lambda p: p.frame)
        if not ps[0].frame <= frame <= ps[-1].frame:
            continue
        lo = max((p for p in ps if p.frame <= frame), key=lambda p: p.frame)
        hi = min((p for p in ps if p.frame >= frame), key=lambda p: p.frame)
        w = 0.0 if hi.frame == lo.frame else (frame - lo.frame) / (hi.frame - lo.frame)

        def lerp(a, b):
            return tuple(tuple(float((1 - w) * a[j][c] + w * b[j][c]) for c in range(2)) for j in range(2))

        src = f"contour segment {i} (keyframe {lo.frame})" if lo.frame == hi.frame else \
            f"contour segment {i} (keyframes {lo.frame}-{hi.frame})"
        out.append(Segment(name=str(i), garment=lerp(lo.garment, hi.garment), actor=lerp(lo.actor, hi.actor), source=src))
    return out


@dataclass(frozen=True)
class Contour:
    points: np.ndarray  # (n, 2) float64 pixel centres, in order around the region
    normals: np.ndarray  # (n, 2) float64 outward unit normals


def contours(mask: np.ndarray, min_points: int = 8) -> list[Contour]:
    """Every closed contour of a (h, w) bool mask (outer outlines and holes), ordered, with
    outward normals (pointing out of the mask)."""
    import cv2

    m = np.ascontiguousarray(mask, np.uint8)
    found, _ = cv2.findContours(m, cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
    blur = cv2.GaussianBlur(m.astype(np.float32), (0, 0), 2.0)
    gy, gx = np.gradient(blur)
    out = []
    for c in found:
        p = c[:, 0, :].astype(np.int64)
        if len(p) < min_points:
            continue
        n = -np.stack([gx[p[:, 1], p[:, 0]], gy[p[:, 1], p[:, 0]]], axis=1)
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-9)
        out.append(Contour(points=p.astype(np.float64) + 0.5, normals=n))
    return out


def _median_along(values: np.ndarray, valid: np.ndarray, window: int) -> np.ndarray:
    """Median of the valid values in a window around each point of a closed contour."""
    n = len(values)
    if window <= 1 or n < 3:
        return values
    h = min(window // 2, (n - 1) // 2)
    idx = (np.arange(n)[:, None] + np.arange(-h, h + 1)[None]) % n
    v = np.where(valid[idx][..., None], values[idx], np.nan)
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            med = np.nanmedian(v, axis=1)
    return np.where(np.isfinite(med), med, values)


def auto_matches(garment: np.ndarray, occupied: np.ndarray, body: np.ndarray, actor: np.ndarray,
                 params: SilhouetteParams) -> tuple[np.ndarray, np.ndarray]:
    """Automatic correspondences (source point p, actor point q), as (M, 2) arrays [px].

    garment (h, w) bool: the garment's coverage; occupied: garment or body rendered; body:
    the body model's silhouette; actor: the actor's silhouette. `params.source` "body": p on
    the body's outline near the garment (the body model's misfit, carried over to the garment
    by the warp: a garment keeps its ease and a skirt its flare); "garment": p on the
    garment's outline where it lies on the rendered outline and hugs the body (the garment's
    outline pulled onto the actor's)."""
    import cv2
    from scipy.spatial import cKDTree

    act = contours(actor)
    if not act:
        return np.zeros((0, 2)), np.zeros((0, 2))
    apts = np.concatenate([c.points for c in act])
    anrm = np.concatenate([c.normals for c in act])
    atree = cKDTree(apts)
    H, W = garment.shape
    if params.source == "body":
        k = 2 * int(params.near) + 1
        region = cv2.dilate(garment.astype(np.uint8), np.ones((k, k), np.uint8)).astype(bool)
        sources = contours(body)
        btree = None
    else:
        region = cv2.dilate((~occupied).astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        sources = contours(garment)
        bod = contours(body)
        btree = cKDTree(np.concatenate([c.points for c in bod])) if bod else None
    ps, qs = [], []
    for c in sources:
        ix = np.clip(c.points[:, 0].astype(int), 0, W - 1)
        iy = np.clip(c.points[:, 1].astype(int), 0, H - 1)
        sel = region[iy, ix]
        if params.source == "garment":
            if btree is None:
                continue
            db, _ = btree.query(c.points)
            sel &= db <= params.tight
        if not sel.any():
            continue
        d, j = atree.query(c.points, distance_upper_bound=params.max_dist)
        ok = np.isfinite(d)
        jj = np.where(ok, j, 0)
        dot = (anrm[jj] * c.normals).sum(1)
        disp = apts[jj] + (anrm[jj] * params.stand_off if params.source == "garment" else 0.0) - c.points
        along = np.abs((disp * c.normals).sum(1)) >= 0.5 * np.linalg.norm(disp, axis=1) - 1.0
        sel &= ok & (dot >= params.min_normal_dot) & along
        if not sel.any():
            continue
        disp = _median_along(disp, sel, params.median)
        keep = np.nonzero(sel)[0][:: params.step]
        ps.append(c.points[keep])
        qs.append(c.points[keep] + disp[keep])
    if not ps:
        return np.zeros((0, 2)), np.zeros((0, 2))
    return np.concatenate(ps), np.concatenate(qs)


def _trace(contour: Contour, a: int, b: int) -> np.ndarray:
    """The points from index a to b along a closed contour, the shorter way round."""
    n = len(contour.points)
    fwd = (b - a) % n
    if fwd <= n - fwd:
        idx = (a + np.arange(fwd + 1)) % n
    else:
        idx = (a - np.arange(n - fwd + 1)) % n
    return contour.points[idx]


def _snap(cs: list[Contour], point: tuple[float, float], snap: float, what: str) -> tuple[int, int]:
    best = (np.inf, -1, -1)
    for ci, c in enumerate(cs):
        d = np.linalg.norm(c.points - np.asarray(point), axis=1)
        j = int(np.argmin(d))
        if d[j] < best[0]:
            best = (float(d[j]), ci, j)
    if best[1] < 0 or best[0] > snap:
        got = "there is no contour" if best[1] < 0 else f"the nearest contour pixel is {best[0]:.0f} px away"
        raise InputError(f"{what} point {tuple(round(v) for v in point)} is off every contour: {got} (at most {snap:.0f} px allowed)")
    return best[1], best[2]


def _arc_resample(points: np.ndarray, n: int) -> np.ndarray:
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0:
        return np.repeat(points[:1], n, axis=0)
    u = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(u, s, points[:, 0]), np.interp(u, s, points[:, 1])], axis=1)


def segment_matches(segments: list[Segment], garment: np.ndarray, actor: np.ndarray, frame: int,
                    params: SilhouetteParams) -> tuple[np.ndarray, np.ndarray]:
    """Correspondences (garment p, actor q) (M, 2) of the user segments at this frame."""
    gc, ac = contours(garment), contours(actor)
    ps, qs = [], []
    for s in segments:
        where = f"frame {frame}, {s.source or s.name}"
        g0, g1 = (_snap(gc, s.garment[i], params.snap, f"{where}: garment {'start' if i == 0 else 'end'}") for i in range(2))
        a0, a1 = (_snap(ac, s.actor[i], params.snap, f"{where}: actor {'start' if i == 0 else 'end'}") for i in range(2))
        if g0[0] != g1[0]:
            raise InputError(f"{where}: the garment start and end points snap to different contours")
        if a0[0] != a1[0]:
            raise InputError(f"{where}: the actor start and end points snap to different contours")
        gp = _trace(gc[g0[0]], g0[1], g1[1])
        ap = _trace(ac[a0[0]], a0[1], a1[1])
        n = max(2, max(len(gp), len(ap)) // max(1, params.step))
        ps.append(_arc_resample(gp, n))
        qs.append(_arc_resample(ap, n))
    if not ps:
        return np.zeros((0, 2)), np.zeros((0, 2))
    return np.concatenate(ps), np.concatenate(qs)


def rbf_field(p: np.ndarray, q: np.ndarray, shape: tuple[int, int], params: SilhouetteParams) -> np.ndarray:
    """(h, w, 2) float32 backward warp: output pixels near actor points q sample the layer at
    the matched garment points p; thin-plate-spline RBF through the centres q, faded to zero
    with distance from them (Gaussian, σ = params.sigma)."""
    import cv2
    from scipy.interpolate import RBFInterpolator
    from scipy.spatial import cKDTree

    h, w = shape
    out = np.zeros((h, w, 2), np.float32)
    if len(q) < 3:
        return out
    # duplicates would make the RBF system singular
    q, keep = np.unique(np.round(q, 2), axis=0, return_index=True)
    p = p[keep]
    g = params.grid
    gh, gw = -(-h // g), -(-w // g)
    ys, xs = np.mgrid[0:gh, 0:gw]
    pts = np.stack([(xs.ravel() + 0.5) * g, (ys.ravel() + 0.5) * g], axis=1)
    dist, _ = cKDTree(q).query(pts)
    near = dist < 3 * params.sigma
    vals = np.zeros((len(pts), 2))
    if near.any():
        rbf = RBFInterpolator(q, p - q, kernel="thin_plate_spline", smoothing=params.smoothing, neighbors=min(len(q), 48))
        vals[near] = rbf(pts[near]) * np.exp(-0.5 * (dist[near] / params.sigma) ** 2)[:, None]
    coarse = vals.reshape(gh, gw, 2).astype(np.float32)
    full = cv2.resize(coarse, (gw * g, gh * g), interpolation=cv2.INTER_LINEAR)
    out[:] = full[:h, :w]
    return out
