"""Scores of the composite: against a reference composite (PSNR, SSIM inside the garment
region), the garment's temporal jitter relative to the actor, and a picture of the alignment.

Jitter: for every garment pixel y of frame t (after the warp), where the garment point seen
there was shown at frame t-1 (the rendered point z = y + W_t(y) moved back by the renderer's
motion vector, then through the previous frame's warp), compared with where the actor's
point at y was at t-1 (the video's backward flow): the mean distance [px]. Without the warp
(`before`) the same with W = 0. A garment that sticks to the actor scores ~0.
"""

from __future__ import annotations

import numpy as np
from pydantic import Field

from schemas.errors import InputError
from schemas.params import TaskParams
from schemas.task import task
from tasks.cloth.render import GarmentLayer
from tasks.composite.composite import CompositeFrame
from tasks.metrics.core import psnr, ssim
from tasks.warp.field import WarpField, _crop, apply_warp, covered
from tasks.warp.flow import FlowPair, sample

__all__ = ["AlignmentParams", "JitterParams", "ScoreParams", "alignment_picture", "garment_jitter", "score_composite"]


class ScoreParams(TaskParams):
    frame: int = Field(ge=0)


def _coverage(c: CompositeFrame, shape: tuple[int, int]) -> np.ndarray:
    out = np.zeros(shape, bool)
    x0, y0, x1, y1 = c.box
    out[y0:y1, x0:x1] = c.garment[..., 3] > 127
    return out


@task(version=1, libraries=("opencv-python-headless",))
def score_composite(result: CompositeFrame, reference: CompositeFrame, params: ScoreParams) -> dict[str, float]:
    """PSNR [dB] and SSIM of the composite against the reference inside the union of both
    garments' coverage, and the IoU of the two coverages."""
    if result.rgb.shape != reference.rgb.shape:
        raise InputError(f"score_composite: frame {params.frame}: {result.rgb.shape} vs the reference's {reference.rgb.shape}")
    H, W = result.rgb.shape[:2]
    a, b = _coverage(result, (H, W)), _coverage(reference, (H, W))
    region = a | b
    if not region.any():
        return {"psnr_db": 100.0, "ssim": 1.0, "garment_iou": 1.0}
    ys, xs = np.nonzero(region)
    y0, y1, x0, x1 = max(0, ys.min() - 8), ys.max() + 9, max(0, xs.min() - 8), xs.max() + 9
    p = psnr(result.rgb, reference.rgb, mask=region)
    s = ssim(result.rgb[y0:y1, x0:x1], reference.rgb[y0:y1, x0:x1], mask=region[y0:y1, x0:x1])
    return {"psnr_db": round(min(p, 100.0), 4), "ssim": round(s, 5), "garment_iou": round(float((a & b).sum() / region.sum()), 5)}


class JitterParams(TaskParams):
    frame: int = Field(ge=1)


@task(version=1, libraries=("opencv-python-headless",))
def garment_jitter(layer: GarmentLayer, warp: WarpField, previous: WarpField, flow: FlowPair, mask: np.ndarray,
                   params: JitterParams) -> dict[str, float]:
    """Mean garment-vs-actor motion residual [px] at frame t, without (`before`) and with (`after`) the warps."""
    t = params.frame
    if warp.frame != t or flow.frame != t or previous.frame != flow.previous:
        raise InputError(f"garment_jitter: frame {t} got the warp of {warp.frame}, the previous warp of {previous.frame} and "
                         f"the flow {flow.previous} -> {flow.frame}")
    box = warp.box
    x0, y0, x1, y1 = box
    alpha = _crop(layer, "linear", box)[..., 3].astype(np.float32)
    motion = _crop(layer, "motion", box)
    act = mask[y0:y1, x0:x1]
    ys, xs = np.mgrid[y0:y1, x0:x1]
    centre = np.stack([xs + 0.5, ys + 0.5], axis=-1).astype(np.float32)

    def residual(field: np.ndarray | None, prev: WarpField | None) -> float:
        if field is None:
            g = covered(alpha) & act
            y = centre[g]
            z = y
            m = motion[g]
        else:
            g = covered(apply_warp(alpha, field)) & act
            y = centre[g]
            z = y + field[g]
            m, _ = sample(motion, box, z)
        if not len(y):
            return 0.0
        zp = z - m
        if prev is not None:
            wp, _ = sample(prev.field, prev.box, zp)
            shown = zp - wp
        else:
            shown = zp
        back, inside = sample(flow.backward, flow.box, y)
        actor_prev = y + back
        d = np.linalg.norm(shown - actor_prev, axis=1)
        return float(np.mean(d[inside])) if inside.any() else 0.0

    return {"before": round(residual(None, None), 4), "after": round(residual(warp.field, previous), 4)}


class AlignmentParams(TaskParams):
    frame: int = Field(ge=0)
    width: int = Field(default=480, ge=64)
    height: int = Field(default=480, ge=64)


def alignment_picture(frame: np.ndarray, layer: GarmentLayer, warp: WarpField, mask: np.ndarray, params: AlignmentParams) -> np.ndarray:
    """(height, width, 3) uint8: the frame around the actor with the actor's outline (green),
    the garment's outline as rendered (red) and after the warp (yellow)."""
    import cv2

    x0, y0, x1, y1 = warp.box
    crop = np.ascontiguousarray(frame[y0:y1, x0:x1]).copy()
    alpha = _crop(layer, "linear", warp.box)[..., 3].astype(np.float32)
    for m, colour in ((mask[y0:y1, x0:x1], (40, 220, 60)), (covered(alpha), (230, 40, 40)), (covered(apply_warp(alpha, warp.field)), (250, 220, 0))):
        cs, _ = cv2.findContours(np.ascontiguousarray(m, np.uint8), cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(crop, cs, -1, colour, 2, cv2.LINE_AA)
    h, w = crop.shape[:2]
    k = min(params.width / w, params.height / h)
    small = cv2.resize(crop, (max(1, round(w * k)), max(1, round(h * k))), interpolation=cv2.INTER_AREA)
    out = np.full((params.height, params.width, 3), 24, np.uint8)
    oy, ox = (params.height - small.shape[0]) // 2, (params.width - small.shape[1]) // 2
    out[oy:oy + small.shape[0], ox:ox + small.shape[1]] = small
    return out
