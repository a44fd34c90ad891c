"""Motion between consecutive frames: dense optical flow, the camera's dominant motion and
each pixel's departure from it.

Hand-held footage pans and shakes, so a pixel's motion alone says little. The camera's
motion seen by the background is close to a homography (a rotating camera, or a distant
scene), fitted with RANSAC to the flow outside the actor's dilated previous mask; the
*residual* — how far a pixel's flow departs from that homography, in pixels — is near zero
on the background and large on a moving actor. The segmentation uses it twice: the previous
frame's mask is carried to the current frame along the flow (so the temporal terms compare
like with like while the actor and the camera move), and the residual is a sixth learned
likelihood table (see priors.py).

Flow is OpenCV's DIS (Kroeger et al. 2016), computed at `flow_width` and rescaled; a
1920x1080 frame costs ~0.05 s that way.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
from pydantic import Field

from schemas.errors import InputError
from schemas.params import TaskParams

PRESETS = {"ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST, "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
           "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM}


class MotionParams(TaskParams):
    preset: Literal["ultrafast", "fast", "medium"] = Field(default="medium", description="DIS optical-flow preset")
    flow_width: int = Field(default=960, ge=64, description="flow is computed on frames resized to at most this width (px)")
    exclude: float = Field(
        default=0.06, ge=0,
        description="the camera's motion is fitted outside the previous mask dilated by this fraction of its height",
    )
    ransac_px: float = Field(default=1.0, gt=0, description="RANSAC inlier threshold of the homography fit (px at flow resolution)")
    samples: int = Field(default=4000, ge=8, description="background pixels the homography is fitted to (a fixed-seed sample)")
    bins: int = Field(default=16, ge=2, description="residual bins, on a log2(1 + r) scale up to max_px")
    max_px: float = Field(default=64.0, gt=0, description="residual (px at frame resolution) that saturates the last bin")


@dataclass(frozen=True)
class Motion:
    """`flow` (H, W, 2) float32: for each pixel of the current frame, the displacement in px
    to where it was in the previous frame; `residual` (H, W) float32 px: the flow's distance
    from the camera's homography; `homography` (3, 3) current -> previous pixel coordinates."""

    flow: np.ndarray
    residual: np.ndarray
    homography: np.ndarray


def _grey(frame: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    g = cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY)
    return g if g.shape[::-1] == size else cv2.resize(g, size, interpolation=cv2.INTER_AREA)


def frame_motion(frame: np.ndarray, prev_frame: np.ndarray, prev_mask: np.ndarray | None,
                 params: MotionParams) -> Motion:
    """Flow from `frame` to `prev_frame` (both (H, W, 3) uint8) and its residual against the
    camera motion, fitted away from `prev_mask` ((H, W) bool, the actor a frame ago, or None)."""
    if frame.shape != prev_frame.shape or frame.ndim != 3 or frame.dtype != np.uint8:
        raise InputError(f"frame and prev_frame must be equal (H, W, 3) uint8 images, got {frame.shape} {frame.dtype} and "
                         f"{prev_frame.shape} {prev_frame.dtype}")
    H, W = frame.shape[:2]
    s = min(1.0, params.flow_width / W)
    w, h = max(8, round(W * s)), max(8, round(H * s))
    dis = cv2.DISOpticalFlow_create(PRESETS[params.preset])
    fl = dis.calc(_grey(frame, (w, h)), _grey(prev_frame, (w, h)), None)
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    bg = np.ones((h, w), bool)
    if prev_mask is not None and prev_mask.any():
        m = cv2.resize(prev_mask.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST)
        rows = np.nonzero(m.any(axis=1))[0]
        r = max(1, round(params.exclude * (rows[-1] - rows[0] + 1)))
        bg = cv2.dilate(m, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))) == 0
    idx = np.flatnonzero(bg)
    hom = None
    if idx.size >= 8:
        rng = np.random.default_rng(0)
        idx = idx[rng.choice(idx.size, min(idx.size, params.samples), replace=False)]
        src = np.stack([xs.ravel()[idx], ys.ravel()[idx]], axis=1)
        hom, _ = cv2.findHomography(src, src + fl.reshape(-1, 2)[idx], cv2.RANSAC, params.ransac_px)
    if hom is None:  # too little background, or a degenerate fit: the median translation
        t = np.median(fl[bg] if bg.any() else fl.reshape(-1, 2), axis=0)
        hom = np.array([[1, 0, t[0]], [0, 1, t[1]], [0, 0, 1]], np.float64)
    p = cv2.perspectiveTransform(np.stack([xs, ys], axis=-1).reshape(-1, 1, 2), hom).reshape(h, w, 2)
    res = np.linalg.norm(p - np.stack([xs + fl[..., 0], ys + fl[..., 1]], axis=-1), axis=-1) / s
    if s < 1.0:
        fl = cv2.resize(fl, (W, H), interpolation=cv2.INTER_LINEAR) / s
        res = cv2.resize(res, (W, H), interpolation=cv2.INTER_LINEAR)
        scale = np.diag([s, s, 1.0])
        hom = np.linalg.inv(scale) @ hom @ scale
    return Motion(flow=fl.astype(np.float32), residual=res.astype(np.float32), homography=hom)


def warp_mask(mask: np.ndarray, flow: np.ndarray) -> np.ndarray:
    """Carry a previous frame's (H, W) bool `mask` to the current frame along `flow` (H, W, 2)
    (current -> previous). Outside the frame the border is continued, so an actor leaving the
    frame edge keeps touching it."""
    H, W = mask.shape
    xs, ys = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    m = cv2.remap(mask.astype(np.float32), xs + flow[..., 0], ys + flow[..., 1], cv2.INTER_LINEAR,
                  borderMode=cv2.BORDER_REPLICATE)
    return m > 0.5


def residual_bins(residual: np.ndarray, params: MotionParams) -> np.ndarray:
    """(H, W) int64 bin index of the residual in px, on a log2(1 + r) scale."""
    top = np.log2(1.0 + params.max_px)
    return np.clip((np.log2(1.0 + residual) * (params.bins / top)).astype(np.int64), 0, params.bins - 1)
