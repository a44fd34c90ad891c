"""The baseline the graph cut is measured against: OpenCV GrabCut propagated frame to frame."""

from __future__ import annotations

import cv2
import numpy as np
from pydantic import Field

from schemas.errors import InputError
from schemas.params import TaskParams
from schemas.task import task


class GrabCutParams(TaskParams):
    iterations: int = Field(default=3, ge=1)
    band: float = Field(default=0.1, gt=0, description="uncertain band around the previous mask, fraction of its height")


@task(version=1, libraries=("opencv-python-headless",))
def grabcut_propagate(frame: np.ndarray, prev: np.ndarray, params: GrabCutParams) -> np.ndarray:
    """GrabCut of `frame` (H, W, 3) uint8 initialised from the previous mask `prev` (H, W) bool:
    probably foreground inside it, probably background in a band around it, background beyond."""
    if prev.shape != frame.shape[:2]:
        raise InputError(f"prev must have shape {frame.shape[:2]}, got {prev.shape}")
    if not prev.any():
        return np.zeros(prev.shape, bool)
    ys = np.nonzero(prev.any(axis=1))[0]
    r = max(2, int(params.band * (ys[-1] - ys[0] + 1)))
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    gc = np.full(prev.shape, cv2.GC_BGD, np.uint8)
    gc[cv2.dilate(prev.astype(np.uint8), k) > 0] = cv2.GC_PR_BGD
    gc[prev] = cv2.GC_PR_FGD
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    cv2.setRNGSeed(0)
    cv2.grabCut(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR), gc, None, bgd, fgd, params.iterations, cv2.GC_INIT_WITH_MASK)
    return (gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD)
