"""The sequence camera: given intrinsics, or a documented default from the frame size."""

from __future__ import annotations

import numpy as np
from pydantic import Field

from schemas.params import TaskParams
from schemas.sequence import DEFAULT_HFOV_DEG, Intrinsics
from schemas.task import task
from tasks.camera import Camera


class CameraParams(TaskParams):
    width: int = Field(gt=0)
    height: int = Field(gt=0)
    frames: int = Field(gt=0)
    intrinsics: Intrinsics | None = Field(
        default=None, description=f"None: square pixels, centred, {DEFAULT_HFOV_DEG:g} degree horizontal field of view"
    )


@task(version=1)
def make_camera(params: CameraParams) -> Camera:
    """A static camera at the world origin looking down +Z (OpenCV axes) for every frame.

    Monocular footage fixes no world frame, so the camera defines it; later stages place
    the body relative to it.
    """
    intr = params.intrinsics or Intrinsics.default_for(params.width, params.height)
    n = params.frames
    K = np.repeat(np.asarray(intr.matrix(), dtype=np.float64)[None], n, axis=0)
    R = np.repeat(np.eye(3, dtype=np.float64)[None], n, axis=0)
    t = np.zeros((n, 3), dtype=np.float64)
    return Camera(K=K, R=R, t=t, width=params.width, height=params.height)
