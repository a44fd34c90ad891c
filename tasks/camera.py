"""Per-frame pinhole cameras (OpenCV convention) and projection."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from schemas.errors import InputError


@dataclass(frozen=True)
class Camera:
    """Cameras of a sequence's frames.

    K: (N, 3, 3) float64 intrinsics [px]; R: (N, 3, 3) float64 world->camera rotations;
    t: (N, 3) float64 world->camera translations [m]; width, height: image size [px].
    A world point X projects to pixel ~ K (R X + t); image origin is the top-left corner.
    """

    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    width: int
    height: int

    def __post_init__(self) -> None:
        n = self.K.shape[0] if self.K.ndim == 3 else -1
        for name, arr, shape in (("K", self.K, (n, 3, 3)), ("R", self.R, (n, 3, 3)), ("t", self.t, (n, 3))):
            if n < 1 or arr.shape != shape:
                raise InputError(f"Camera.{name} must have shape {shape} (N >= 1), got {arr.shape}")
        if self.width < 1 or self.height < 1:
            raise InputError(f"Camera image size must be positive, got {self.width}x{self.height}")

    @property
    def frames(self) -> int:
        return int(self.K.shape[0])

    def project(self, points: np.ndarray, frame: int) -> tuple[np.ndarray, np.ndarray]:
        """Project world points `(P, 3)` [m] at `frame`: pixels `(P, 2)` float64 and depths `(P,)` [m]."""
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise InputError(f"points must have shape (P, 3), got {pts.shape}")
        if not 0 <= frame < self.frames:
            raise InputError(f"frame must be in [0, {self.frames}), got {frame}")
        cam = pts @ self.R[frame].T + self.t[frame]
        z = cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = (cam @ self.K[frame].T)[:, :2] / z[:, None]
        return uv, z
