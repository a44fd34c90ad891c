"""The augmented frame: the garment layer, warped onto the actor, over the source frame.

Occlusion: the layer's coverage already leaves out every pixel where the body model lies in
front of the garment (the renderer casts rays against body and garment together: a hand or a
forearm before the shirt, the other leg before the skirt), so those body parts of the source
frame stay visible; the warp moves those holes together with the garment. Edges are soft:
the coverage is the renderer's stratified anti-aliasing, resampled bilinearly by the warp,
and the over operation runs on premultiplied linear colour. Where the body is visible beside
the garment, its shading is multiplied by the layer's `body_shade` (the garment's cast
shadow on the skin, e.g. under a sleeve).

`uncovered_frac`: actor pixels next to the garment (within `band` px) that neither the garment
nor the body model covers — the actor's own clothing sticking out where the garment should
hide it — per garment pixel.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import Field

from schemas.errors import InputError
from schemas.params import TaskParams
from schemas.task import task
from tasks.cloth.render import GarmentLayer
from tasks.render.color import linear_to_srgb8, srgb_to_linear
from tasks.warp.field import WarpField, _crop, apply_warp, covered, warp_box

__all__ = ["CompositeFrame", "CompositeParams", "composite", "garment_rgba", "side_by_side"]


@dataclass(frozen=True)
class CompositeFrame:
    """rgb (H, W, 3) uint8 sRGB: the augmented frame; garment (h, w, 4) uint8: the warped
    garment layer in `box` (sRGB, straight alpha); coverage_px: garment pixels (alpha > 0.5);
    uncovered_frac: see the module doc."""

    rgb: np.ndarray
    garment: np.ndarray
    box: tuple[int, int, int, int]
    frame: int
    coverage_px: int
    uncovered_frac: float


class CompositeParams(TaskParams):
    frame: int = Field(ge=0)
    shadow: bool = Field(default=True, description="darken the visible body by the garment's cast shadow")
    band: int = Field(default=8, ge=1, description="width [px] of the ring around the garment where uncovered actor pixels count")


def garment_rgba(linear: np.ndarray) -> np.ndarray:
    """(h, w, 4) uint8 sRGB straight-alpha RGBA of a premultiplied linear RGBA layer."""
    a = np.clip(linear[..., 3:].astype(np.float32), 0.0, 1.0)
    rgb = linear[..., :3].astype(np.float32) / np.maximum(a, 1e-6)
    return np.concatenate([linear_to_srgb8(np.clip(rgb, 0, None)), np.rint(a * 255).astype(np.uint8)], axis=2)


@task(version=1, libraries=("opencv-python-headless",))
def composite(frame: np.ndarray, layer: GarmentLayer, mask: np.ndarray, params: CompositeParams,
              warp: WarpField | None = None) -> CompositeFrame:
    """Frame `params.frame` augmented: frame (H, W, 3) uint8, its garment layer, the actor's
    mask (H, W) bool, and the layer's warp (None: composite unwarped, e.g. a reference)."""
    import cv2

    t = params.frame
    H, W = frame.shape[:2]
    if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
        raise InputError(f"composite: frame {t} must be (H, W, 3) uint8, got {frame.shape} {frame.dtype}")
    if (layer.height, layer.width) != (H, W) or mask.shape != (H, W):
        raise InputError(f"composite: frame {t} is {H}x{W}, its layer {layer.height}x{layer.width}, its mask {mask.shape}")
    if layer.frame != t or (warp is not None and warp.frame != t):
        raise InputError(f"composite: frame {t} got the layer of frame {layer.frame}"
                         + (f" and the warp of frame {warp.frame}" if warp is not None else ""))
    box = warp.box if warp is not None else warp_box(layer, 0)
    x0, y0, x1, y1 = box
    lin = _crop(layer, "linear", box).astype(np.float32)
    shade = _crop(layer, "body_shade", box, 1.0).astype(np.float32)
    body = np.isfinite(_crop(layer, "body_depth", box, np.inf))
    if warp is not None:
        if warp.field.shape[:2] != lin.shape[:2]:
            raise InputError(f"composite: frame {t}'s warp field is {warp.field.shape[:2]}, its box {lin.shape[:2]}")
        lin = apply_warp(lin, warp.field)
        shade = apply_warp(shade, warp.field, fill=1.0)
        body = apply_warp(body, warp.field)
    src = srgb_to_linear(frame[y0:y1, x0:x1].astype(np.float32) / 255.0)
    a = np.clip(lin[..., 3:], 0.0, 1.0)
    if params.shadow:
        src = src * np.where(body[..., None] & mask[y0:y1, x0:x1, None], shade[..., None], 1.0)
    out = lin[..., :3] + src * (1.0 - a)
    rgb = frame.copy()
    rgb[y0:y1, x0:x1] = linear_to_srgb8(np.clip(out, 0.0, 1.0))
    g = covered(a[..., 0])
    n = int(g.sum())
    k = 2 * params.band + 1
    ring = cv2.dilate(g.astype(np.uint8), np.ones((k, k), np.uint8)).astype(bool) & ~g
    loose = ring & mask[y0:y1, x0:x1] & ~body & (a[..., 0] < 0.5)
    return CompositeFrame(rgb=rgb, garment=garment_rgba(lin), box=box, frame=t, coverage_px=n,
                          uncovered_frac=round(float(loose.sum()) / n, 6) if n else 0.0)


def side_by_side(source: np.ndarray, augmented: np.ndarray, width: int | None = None) -> np.ndarray:
    """(h, 2w, 3) uint8: the source frame left, the augmented one right (scaled to `width` each)."""
    import cv2

    if source.shape != augmented.shape:
        raise InputError(f"side_by_side: the frames differ in size: {source.shape} vs {augmented.shape}")
    if width is not None and width != source.shape[1]:
        h = round(source.shape[0] * width / source.shape[1])
        source = cv2.resize(source, (width, h), interpolation=cv2.INTER_AREA)
        augmented = cv2.resize(augmented, (width, h), interpolation=cv2.INTER_AREA)
    return np.concatenate([source, augmented], axis=1)
