"""Per-pixel features the priors are learned over and evaluated on, quantised to bins.

Colour: HSV with OpenCV's ranges (H in [0, 180), S and V in [0, 255]) of the sRGB frame.
Gradient: Sobel magnitudes of the V channel, horizontal and vertical. Both are quantised
to bin indices so a prior is a histogram lookup.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from pydantic import Field

from schemas.errors import InputError
from schemas.params import TaskParams


class FeatureParams(TaskParams):
    """Histogram bin counts (documented defaults; the thesis gives none)."""

    hue_bins: int = Field(default=32, ge=2)
    sat_bins: int = Field(default=16, ge=2)
    val_bins: int = Field(default=16, ge=2)
    grad_bins: int = Field(default=16, ge=2, description="per gradient axis, on a sqrt scale up to grad_max")
    grad_max: float = Field(default=1020.0, gt=0, description="Sobel 3x3 magnitude that saturates the last bin")
    diff_bins: int = Field(default=16, ge=2, description="per axis of the neighbour hue/saturation difference")


@dataclass(frozen=True)
class Features:
    """Quantised features of one frame (all (H, W) int32 bin indices): hsv colour bin `colour`,
    gradient pair bin `grad`, gradient magnitude bin `gmag`; and for the right and down
    neighbours the hue/saturation difference bins `diff_right` (H, W-1) and `diff_down` (H-1, W)."""

    colour: np.ndarray
    grad: np.ndarray
    gmag: np.ndarray
    diff_right: np.ndarray
    diff_down: np.ndarray


def _quant(x: np.ndarray, top: float, bins: int) -> np.ndarray:
    return np.clip((x * (bins / top)).astype(np.int32), 0, bins - 1)


def features(frame: np.ndarray, params: FeatureParams) -> Features:
    """`frame` (H, W, 3) uint8 sRGB -> quantised features."""
    if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
        raise InputError(f"frame must be (H, W, 3) uint8, got {frame.shape} {frame.dtype}")
    hsv = cv2.cvtColor(frame, cv2.COLOR_RGB2HSV)
    h, s, v = (hsv[..., k].astype(np.float32) for k in range(3))
    hb = _quant(h, 180.0, params.hue_bins)
    sb = _quant(s, 256.0, params.sat_bins)
    vb = _quant(v, 256.0, params.val_bins)
    colour = (hb * params.sat_bins + sb) * params.val_bins + vb
    gx = np.abs(cv2.Sobel(v, cv2.CV_32F, 1, 0, ksize=3))
    gy = np.abs(cv2.Sobel(v, cv2.CV_32F, 0, 1, ksize=3))
    top = np.sqrt(params.grad_max)
    gxb = _quant(np.sqrt(gx), top, params.grad_bins)
    gyb = _quant(np.sqrt(gy), top, params.grad_bins)
    gmag = _quant(np.sqrt(np.hypot(gx, gy)), top, params.grad_bins)

    def diff(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
        dh = np.abs(a[0] - b[0])
        dh = np.minimum(dh, 180.0 - dh)  # hue is circular
        ds = np.abs(a[1] - b[1])
        return _quant(dh, 90.0 + 1e-3, params.diff_bins) * params.diff_bins + _quant(ds, 256.0, params.diff_bins)

    right = diff((h[:, 1:], s[:, 1:]), (h[:, :-1], s[:, :-1]))
    down = diff((h[1:], s[1:]), (h[:-1], s[:-1]))
    return Features(colour=colour, grad=gxb * params.grad_bins + gyb, gmag=gmag, diff_right=right, diff_down=down)


def rescale_image(image: np.ndarray, scale: float) -> np.ndarray:
    """`image` (H, W, ...) resized by `scale` with area averaging (unchanged at 1)."""
    if scale == 1.0:
        return image
    h, w = image.shape[:2]
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA)


def rescale_mask(mask: np.ndarray, scale: float) -> np.ndarray:
    """(H, W) bool mask resized by `scale`: a pixel is foreground when most of its area is."""
    if scale == 1.0:
        return mask
    return rescale_image(mask.astype(np.float32), scale) > 0.5


def upsample_mask(mask: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """A mask solved at reduced resolution back to (H, W) = `shape`, with bilinear edges."""
    if mask.shape == shape:
        return mask
    return cv2.resize(mask.astype(np.float32), (shape[1], shape[0]), interpolation=cv2.INTER_LINEAR) > 0.5
