"""One frame's warp of the garment layer: the motion correction (thesis §6.2.2) composed with
the silhouette warp (§6.2.3), applied once.

Motion correction. For the tracks of the fit keyframe before this frame and of the one after
(weighted by temporal proximity; one of them at the sequence's ends), each live track whose
garment point is visible gives D = T_I − T_B (Eq. 6.1): how far the actor's point has moved
away from where the body model's garment carries it. −D is stored at the actor's position
T_I (the backward field: that output pixel samples the rendered garment at T_B), on a grid of
`cell` px; outliers go with a median over the neighbouring samples; the holes are filled by
normalized convolution with the domain-transform filter guided by the frame (tasks/warp/
dtfilter.py), so the correction follows the actor's regions and not across their edges.

Silhouette warp. The motion-corrected garment, body and rendered-actor masks are matched
against the actor's silhouette (tasks/warp/silhouette.py) and diffused into a field near the
contour. Composition: W(y) = W_s(y) + W_m(y + W_s(y)).

Misalignment (reported before, after the motion correction, after both): the fraction of
garment pixels outside the actor's silhouette, and the mean distance [px] of the garment's
outline on the rendered actor's outline to the actor's contour.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from pydantic import Field

from schemas.errors import InputError
from schemas.params import TaskParams
from schemas.task import task
from tasks.camera import Camera
from tasks.cloth.garment import Garment
from tasks.cloth.render import GarmentLayer
from tasks.cloth.sim import ClothState
from tasks.warp.dtfilter import fill_holes
from tasks.warp.silhouette import Segment, SilhouetteParams, auto_matches, rbf_field, segment_matches
from tasks.warp.track import Anchors, Tracks, body_trajectory

__all__ = ["SmoothParams", "WarpField", "WarpParams", "apply_warp", "compose", "covered", "smooth_warp", "misalignment", "warp_field", "warp_box"]


@dataclass(frozen=True)
class WarpField:
    """The backward warp of frame `frame`'s garment layer inside `box` = (x0, y0, x1, y1).

    field (h, w, 2) float32 [px]: the output pixel (x0 + j, y0 + i) shows the layer at its
    centre plus field[i, j]; motion (h, w, 2) float16: the motion-correction part alone;
    silhouette (h, w, 2) float16: the silhouette warp alone (field = the two composed);
    keys: the fit keyframes whose tracks were used; tracks: live, visible tracks used;
    contour_points: silhouette correspondences (user: from user segments); outside_*:
    fraction of garment pixels outside the actor's silhouette before / after the motion
    correction / after both; boundary_*: mean outline distance [px], same stages."""

    box: tuple[int, int, int, int]
    field: np.ndarray
    motion: np.ndarray
    silhouette: np.ndarray
    frame: int
    keys: tuple[int, ...]
    tracks: int
    contour_points: int
    user_points: int
    outside_before: float
    outside_motion: float
    outside_after: float
    boundary_before: float
    boundary_motion: float
    boundary_after: float


class WarpParams(TaskParams):
    frame: int = Field(ge=0)
    margin: int = Field(default=48, ge=0, description="the warp box is the layer's box grown by this [px]")
    cell: int = Field(default=4, ge=1, description="grid cell of the motion-correction map [px] (the seeds' spacing: about one "
                      "sample a cell, so the median sees a neighbourhood)")
    median: int = Field(default=5, ge=1, description="median window over correction samples [cells] (odd)")
    sigma_s: float = Field(default=40.0, gt=0, description="domain-transform spatial sigma [px] for hole filling")
    sigma_r: float = Field(default=0.3, gt=0, description="domain-transform range sigma (colours in [0, 1])")
    iterations: int = Field(default=3, ge=1)
    max_correction: float = Field(default=60.0, gt=0, description="corrections longer than this [px] are outliers")
    depth_tol: float = Field(default=0.02, gt=0, description="a track's garment point is visible within this [m] of the layer's depth")
    min_tracks: int = Field(default=20, ge=0, description="with fewer live tracks there is no motion correction")
    motion: bool = Field(default=True, description="apply the motion correction")
    silhouette: bool = Field(default=True, description="apply the silhouette warp")
    contour: SilhouetteParams = Field(default_factory=SilhouetteParams)
    stand_off: float = Field(default=0.0, ge=0, description="automatic garment matches keep the garment's outline this far [m] "
                             "outside the actor's (its ease over the skin); converted to pixels at the garment's depth")
    segments: tuple[Segment, ...] = Field(default=(), description="user contour segments at this frame (interpolated)")


def covered(alpha: np.ndarray) -> np.ndarray:
    """Pixels the garment covers at least half of (robust to resampling noise: the renderer's
    coverage takes values k / spp, exactly 0.5 often)."""
    return np.asarray(alpha) >= 0.499


def warp_box(layer: GarmentLayer, margin: int) -> tuple[int, int, int, int]:
    x0, y0, x1, y1 = layer.box
    return max(0, x0 - margin), max(0, y0 - margin), min(layer.width, x1 + margin), min(layer.height, y1 + margin)


def apply_warp(image: np.ndarray, field: np.ndarray, interpolation: int | None = None, fill: float = 0.0) -> np.ndarray:
    """image (h, w, ...) resampled by a backward field (h, w, 2) [px] of the same box."""
    import cv2

    h, w = field.shape[:2]
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    a = np.ascontiguousarray(image)
    dtype = a.dtype
    src = a.astype(np.float32) if dtype in (np.float16, np.bool_) else a
    out = cv2.remap(src, xs + field[..., 0], ys + field[..., 1], cv2.INTER_LINEAR if interpolation is None else interpolation,
                    borderMode=cv2.BORDER_CONSTANT, borderValue=fill)
    if dtype == np.bool_:
        return out > 0.5
    return out.astype(dtype)


def _crop(layer: GarmentLayer, name: str, box: tuple[int, int, int, int], fill: float = 0.0) -> np.ndarray:
    """A layer array in `box` (which contains the layer's own box)."""
    a = getattr(layer, name)
    x0, y0, x1, y1 = box
    out = np.full((y1 - y0, x1 - x0) + a.shape[2:], fill, a.dtype)
    lx0, ly0, lx1, ly1 = layer.box
    out[ly0 - y0:ly1 - y0, lx0 - x0:lx1 - x0] = a
    return out


def misalignment(garment: np.ndarray, occupied: np.ndarray, actor: np.ndarray) -> tuple[float, float]:
    """(fraction of garment pixels outside the actor, mean distance [px] from the garment's
    outline where it is the rendered actor's outline to the actor's contour); all (h, w) bool."""
    import cv2

    n = int(garment.sum())
    if n == 0:
        return 0.0, 0.0
    outside = float((garment & ~actor).sum()) / n
    edge = actor ^ cv2.erode(actor.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    dist = cv2.distanceTransform((~edge).astype(np.uint8), cv2.DIST_L2, 5)
    g_edge = garment & ~cv2.erode(garment.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    near_empty = cv2.dilate((~occupied).astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    rim = g_edge & near_empty
    return outside, float(dist[rim].mean()) if rim.any() else 0.0


def _motion_field(layer: GarmentLayer, state: ClothState, garment: Garment, camera: Camera, guide: np.ndarray,
                  tracks: list[tuple[Tracks, Anchors, float]], box: tuple[int, int, int, int], params: WarpParams) -> tuple[np.ndarray, int]:
    import cv2

    x0, y0, x1, y1 = box
    c = params.cell
    gh, gw = -(-(y1 - y0) // c), -(-(x1 - x0) // c)
    acc = np.zeros((gh, gw, 2))
    wsum = np.zeros((gh, gw))
    used = 0
    for tr, anchors, weight in tracks:
        if weight <= 0 or not len(tr.position):
            continue
        tb, vis = body_trajectory(anchors, state, garment, camera, layer, depth_tol=params.depth_tol)
        ti = tr.position
        d = np.where(vis[:, None], ti - tb, 0.0)
        ok = tr.alive & vis & (np.linalg.norm(d, axis=1) <= params.max_correction)
        gx = np.floor((ti[:, 0] - x0) / c).astype(int)
        gy = np.floor((ti[:, 1] - y0) / c).astype(int)
        ok &= (gx >= 0) & (gx < gw) & (gy >= 0) & (gy < gh)
        used += int(ok.sum())
        np.add.at(acc, (gy[ok], gx[ok]), -d[ok] * weight)
        np.add.at(wsum, (gy[ok], gx[ok]), weight)
    zero = np.zeros((y1 - y0, x1 - x0, 2), np.float32)
    if used < params.min_tracks:
        return zero, used
    known = wsum > 0
    vals = np.where(known[..., None], acc / np.maximum(wsum, 1e-12)[..., None], np.nan)
    # median over the neighbouring samples (outliers of the flow or the visibility test)
    r = params.median // 2
    if r > 0:
        pad = np.pad(vals, ((r, r), (r, r), (0, 0)), constant_values=np.nan)
        win = np.lib.stride_tricks.sliding_window_view(pad, (2 * r + 1, 2 * r + 1), axis=(0, 1))
        ki, kj = np.nonzero(known)
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            med = np.nanmedian(win[ki, kj].reshape(len(ki), 2, -1), axis=2)
        vals[ki, kj] = med
    small = cv2.resize(guide, (gw, gh), interpolation=cv2.INTER_AREA).astype(np.float64) / 255.0
    filled, _ = fill_holes(np.nan_to_num(vals), known, small, params.sigma_s / c, params.sigma_r, params.iterations)
    full = cv2.resize(filled.astype(np.float32), (gw * c, gh * c), interpolation=cv2.INTER_LINEAR)
    return full[: y1 - y0, : x1 - x0], used


@task(version=1, libraries=("opencv-python-headless", "scipy"))
def warp_field(layer: GarmentLayer, state: ClothState, garment: Garment, camera: Camera, frame: np.ndarray,
               mask: np.ndarray, body_mask: np.ndarray, params: WarpParams,
               before: Tracks | None = None, after: Tracks | None = None,
               before_anchors: Anchors | None = None, after_anchors: Anchors | None = None) -> WarpField:
    """The warp of frame `params.frame`'s garment layer onto the actor.

    layer, state: the frame's garment layer and simulated garment; frame (H, W, 3) uint8: the
    source frame (the guide of the hole filling); mask (H, W) bool: the actor's silhouette;
    body_mask (H, W) bool: the body model's silhouette; before / after: the tracks of the fit
    keyframes before and after this frame, moved to it (None at the sequence's ends), each
    with its keyframe's garment points (before_anchors / after_anchors)."""
    t = params.frame
    H, W = layer.height, layer.width
    for name, a in (("frame", frame[..., 0] if frame.ndim == 3 else frame), ("mask", mask), ("body_mask", body_mask)):
        if a.shape != (H, W):
            raise InputError(f"warp_field: frame {t}'s {name} is {a.shape}, its garment layer {(H, W)}")
    if layer.frame != t or state.frame not in (t, -1):  # -1: the drape, the state of the first frame
        raise InputError(f"warp_field: frame {t} got the layer of frame {layer.frame} and the state of frame {state.frame}")
    for name, tr, an in (("before", before, before_anchors), ("after", after, after_anchors)):
        if tr is not None and tr.frame != t:
            raise InputError(f"warp_field: frame {t} got {name!r} tracks at frame {tr.frame}")
        if tr is not None and (an is None or an.key != tr.key or len(an.prim) != len(tr.origin)):
            got = "none" if an is None else f"keyframe {an.key}'s {len(an.prim)}"
            raise InputError(f"warp_field: frame {t}'s {name!r} tracks (keyframe {tr.key}, {len(tr.origin)} seeds) need their "
                             f"keyframe's anchors, got {got}")
    box = warp_box(layer, params.margin)
    x0, y0, x1, y1 = box
    alpha = _crop(layer, "linear", box)[..., 3].astype(np.float32)
    occ = covered(alpha) | np.isfinite(_crop(layer, "body_depth", box, np.inf))
    actor = np.ascontiguousarray(mask[y0:y1, x0:x1])
    body = np.ascontiguousarray(body_mask[y0:y1, x0:x1])
    guide = np.ascontiguousarray(frame[y0:y1, x0:x1])
    # motion correction, weighted by the keyframes' proximity
    pairs: list[tuple[Tracks, Anchors, float]] = []
    if before is not None and after is not None and after.key != before.key:
        wb = (after.key - t) / (after.key - before.key)
        pairs = [(before, before_anchors, wb), (after, after_anchors, 1.0 - wb)]
    else:
        pairs = [(tr, an, 1.0) for tr, an in ((before, before_anchors), (after, after_anchors)) if tr is not None]
    keys = tuple(sorted({tr.key for tr, _a, w in pairs if w > 0}))
    if params.motion and pairs:
        mot, used = _motion_field(layer, state, garment, camera, guide, pairs, box, params)
    else:
        mot, used = np.zeros((y1 - y0, x1 - x0, 2), np.float32), 0
    g_m = covered(apply_warp(alpha, mot))
    occ_m = apply_warp(occ, mot)
    body_m = apply_warp(body, mot)
    # silhouette warp of the motion-corrected layer
    sil = np.zeros_like(mot)
    n_user = n_pts = 0
    if params.silhouette:
        offset = np.array([x0, y0], np.float64)
        local = [s.model_copy(update={"garment": tuple(tuple(np.subtract(p, offset)) for p in s.garment),
                                      "actor": tuple(tuple(np.subtract(p, offset)) for p in s.actor)}) for s in params.segments]
        up, uq = segment_matches(local, g_m, actor, t, params.contour)
        contour = params.contour
        if params.stand_off > 0 and contour.source == "garment":
            z = _crop(layer, "depth", box, np.inf)
            z = float(np.median(z[np.isfinite(z)])) if np.isfinite(z).any() else 1.0
            contour = contour.model_copy(update={"stand_off": params.stand_off * float(camera.K[t][0, 0]) / max(z, 1e-3)})
        ap, aq = auto_matches(g_m, occ_m, body_m, actor, contour)
        if len(up) and len(aq):  # the user's segments replace the automatic matches near them
            from scipy.spatial import cKDTree

            d, _ = cKDTree(up).query(ap)
            far = d > 2 * params.contour.sigma
            ap, aq = ap[far], aq[far]
        p = np.concatenate([up, ap]) if len(up) else ap
        q = np.concatenate([uq, aq]) if len(uq) else aq
        n_user, n_pts = len(up), len(p)
        sil = rbf_field(p, q, (y1 - y0, x1 - x0), params.contour)
    total = compose(sil, mot)
    ob, bb, om, bm, oa, ba = _measure(alpha, occ, actor, mot, total)
    return WarpField(box=box, field=total, motion=mot.astype(np.float16), silhouette=sil.astype(np.float16), frame=t, keys=keys,
                     tracks=used, contour_points=n_pts, user_points=n_user,
                     outside_before=round(ob, 6), outside_motion=round(om, 6), outside_after=round(oa, 6),
                     boundary_before=round(bb, 4), boundary_motion=round(bm, 4), boundary_after=round(ba, 4))


def compose(sil: np.ndarray, mot: np.ndarray) -> np.ndarray:
    """W(y) = W_s(y) + W_m(y + W_s(y)): the silhouette warp applied to the motion-corrected layer."""
    import cv2

    h, w = mot.shape[:2]
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    mot_at = cv2.remap(np.ascontiguousarray(mot, np.float32), xs + sil[..., 0], ys + sil[..., 1], cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_REPLICATE)
    return (sil + mot_at).astype(np.float32)


def _measure(alpha: np.ndarray, occ: np.ndarray, actor: np.ndarray, mot: np.ndarray, total: np.ndarray) -> tuple[float, ...]:
    """Misalignment (outside fraction, boundary px) before, after the motion correction, after both."""
    ob, bb = misalignment(covered(alpha), occ, actor)
    om, bm = misalignment(covered(apply_warp(alpha, mot)), apply_warp(occ, mot), actor)
    oa, ba = misalignment(covered(apply_warp(alpha, total)), apply_warp(occ, total), actor)
    return ob, bb, om, bm, oa, ba


class SmoothParams(TaskParams):
    frame: int = Field(ge=0)
    sigma: float = Field(default=1.5, gt=0, description="temporal Gaussian of the silhouette warp [frames]")
    gate: bool = Field(default=True, description="scale the motion correction by the share of neighbouring frames where it helped")
    tolerance: float = Field(default=0.002, ge=0, description="... helped: the garment's fraction outside the actor grew by at most this")


def _paste(a: np.ndarray, box: tuple[int, int, int, int], into: tuple[int, int, int, int]) -> np.ndarray:
    """A box array moved into another box (zero where it does not reach)."""
    x0, y0, x1, y1 = into
    out = np.zeros((y1 - y0, x1 - x0) + a.shape[2:], np.float32)
    bx0, by0, bx1, by1 = box
    ix0, iy0, ix1, iy1 = max(x0, bx0), max(y0, by0), min(x1, bx1), min(y1, by1)
    if ix1 > ix0 and iy1 > iy0:
        out[iy0 - y0:iy1 - y0, ix0 - x0:ix1 - x0] = a[iy0 - by0:iy1 - by0, ix0 - bx0:ix1 - bx0]
    return out


@task(version=1, libraries=("opencv-python-headless",))
def smooth_warp(warps: list[WarpField], layer: GarmentLayer, mask: np.ndarray, params: SmoothParams) -> WarpField:
    """Frame `params.frame`'s warp with its silhouette part averaged over the neighbouring
    frames' (`warps`: this frame's and its neighbours', Gaussian weights in time): matching
    contours frame by frame makes the garment's edge flicker, the actor's does not. The
    motion correction (temporally coherent by construction) is kept, scaled by the share of
    the neighbouring frames where it did not work against the actor's silhouette."""
    t = params.frame
    me = next((w for w in warps if w.frame == t), None)
    if me is None or layer.frame != t:
        raise InputError(f"smooth_warp: frame {t} got the warps of frames {[w.frame for w in warps]} and the layer of {layer.frame}")
    box = me.box
    ks = [float(np.exp(-0.5 * ((w.frame - t) / params.sigma) ** 2)) for w in warps]  # Gaussian weights in time
    acc = np.zeros(me.field.shape, np.float32)
    for k, w in zip(ks, warps):
        acc += k * _paste(w.silhouette.astype(np.float32), w.box, box)
    sil = acc / sum(ks)
    gate = 1.0
    if params.gate:
        # the share of the neighbouring frames where the motion correction did not put more
        # of the garment outside the actor: a correction that works against the silhouette
        # (flow dragged off by fast limbs or loose clothes) fades out smoothly
        ok = [float(w.outside_motion <= w.outside_before + params.tolerance) for w in warps]
        gate = float(np.dot(ks, ok) / np.sum(ks))
    mot = me.motion.astype(np.float32) * np.float32(gate)
    total = compose(sil, mot)
    alpha = _crop(layer, "linear", box)[..., 3].astype(np.float32)
    occ = covered(alpha) | np.isfinite(_crop(layer, "body_depth", box, np.inf))
    x0, y0, x1, y1 = box
    ob, bb, om, bm, oa, ba = _measure(alpha, occ, np.ascontiguousarray(mask[y0:y1, x0:x1]), mot, total)
    return dataclasses.replace(me, field=total, silhouette=sil.astype(np.float16),
                               outside_before=round(ob, 6), outside_motion=round(om, 6), outside_after=round(oa, 6),
                               boundary_before=round(bb, 4), boundary_motion=round(bm, 4), boundary_after=round(ba, 4))
