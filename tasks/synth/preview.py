"""Pictures of a sequence's truth: masks and skeletons drawn over frames."""

from __future__ import annotations

import cv2
import numpy as np

from schemas.errors import InputError
from schemas.params import TaskParams
from schemas.task import task
from tasks.body.joints import PARENTS
from tasks.camera import Camera
from tasks.synth.frame import BodyFrame


class AnnotateParams(TaskParams):
    frame: int = 0


@task(version=1, libraries=("opencv-python-headless",))
def annotate(frame: np.ndarray, mask: np.ndarray, body: BodyFrame, camera: Camera, params: AnnotateParams) -> np.ndarray:
    """`frame` (H, W, 3) uint8 with the mask (H, W) bool tinted and outlined and the skeleton of
    the body's joints (J, 3) [m] projected with `camera` at plan index `params.frame`."""
    joints = body.joints
    if mask.shape != frame.shape[:2]:
        raise InputError(f"mask must have shape {frame.shape[:2]}, got {mask.shape}")
    out = frame.astype(np.float32)
    tint = np.array([40, 230, 90], np.float32)
    out[mask] = out[mask] * 0.7 + tint * 0.3
    out = out.astype(np.uint8)
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    thick = max(1, frame.shape[1] // 480)
    cv2.drawContours(out, contours, -1, (40, 255, 90), thick, cv2.LINE_AA)
    uv, z = camera.project(np.asarray(joints, np.float64), params.frame)
    pts = [tuple(int(round(c)) for c in p) for p in uv]
    for j, pj in enumerate(PARENTS):
        if pj >= 0 and z[j] > 0 and z[pj] > 0:
            cv2.line(out, pts[j], pts[pj], (255, 230, 40), thick + 1, cv2.LINE_AA)
    for j, p in enumerate(pts):
        if z[j] > 0:
            cv2.circle(out, p, thick + 2, (255, 60, 40), -1, cv2.LINE_AA)
    return out
