"""Silhouettes of the posed body at the fitting resolution, and the thesis' silhouette terms.

Fitting resolution: the frame scaled so that its height is `fit_height` pixels (default 540:
960x540 for a 16:9 frame; a standing actor spans ~300-400 px), the camera's intrinsics
scaled with it. The model silhouette is the union of the proxy mesh's triangles, each
filled with `cv2.fillConvexPoly` at 1/16 px precision: a single `fillPoly` over a mesh fills
even-odd, so overlapping triangles would punch holes into it.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from schemas.errors import InputError
from tasks.camera import Camera

_SHIFT = 4
_ONE = 1 << _SHIFT


@dataclass(frozen=True)
class FitView:
    """A frame's camera at the fitting resolution: K (3, 3), R (3, 3), t (3,) float64
    (world -> camera, OpenCV axes); width, height [px]; scale = fit / source pixels."""

    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    width: int
    height: int
    scale: float

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (P, 2) float64 and depths (P,) [m] of world points (P, 3)."""
        cam = points @ self.R.T + self.t
        z = cam[:, 2]
        uv = (cam @ self.K.T)[:, :2] / np.maximum(z, 1e-6)[:, None]
        return uv, z


def fit_view(camera: Camera, frame: int, fit_height: int) -> FitView:
    """The camera of `frame` scaled to a `fit_height`-pixel-high image."""
    if not 0 <= frame < camera.frames:
        raise InputError(f"frame {frame} is outside the camera's {camera.frames} frames")
    s = fit_height / camera.height
    S = np.diag([s, s, 1.0])
    K = S @ camera.K[frame]  # pixel coordinates start at the top-left corner, so they just scale
    return FitView(K=K, R=camera.R[frame].astype(np.float64), t=camera.t[frame].astype(np.float64),
                   width=max(1, int(round(camera.width * s))), height=int(fit_height), scale=s)


def downscale_mask(mask: np.ndarray, view: FitView) -> np.ndarray:
    """A (H, W) bool source-resolution mask at the fitting resolution, (h, w) uint8 in {0, 1}
    (a fit pixel is inside when at least half its area is)."""
    m = np.asarray(mask)
    if m.ndim != 2:
        raise InputError(f"mask must be (H, W), got shape {m.shape}")
    small = cv2.resize(m.astype(np.float32), (view.width, view.height), interpolation=cv2.INTER_AREA)
    return (small >= 0.5).astype(np.uint8)


def rasterise(uv: np.ndarray, faces: np.ndarray, width: int, height: int, out: np.ndarray | None = None) -> np.ndarray:
    """(height, width) uint8 {0, 1}: the union of the triangles `faces` (Q, 3) over pixel
    positions `uv` (P, 2) (pixel (0, 0)'s centre at (0.5, 0.5)). `out`, if given, is cleared and reused."""
    img = np.zeros((height, width), np.uint8) if out is None else out
    if out is not None:
        img.fill(0)
    # cv2 puts pixel centres at integers, our cameras at +0.5 (pixel coordinates from the corner)
    fixed = np.rint((np.clip(uv, -4 * width, 5 * width) - 0.5) * _ONE).astype(np.int32)
    tri = fixed[faces]  # Q x 3 x 2
    # cheap culling: triangles entirely outside the image
    lo, hi = tri.min(axis=1), tri.max(axis=1)
    inside = (hi[:, 0] >= 0) & (hi[:, 1] >= 0) & (lo[:, 0] < width * _ONE) & (lo[:, 1] < height * _ONE)
    fill = cv2.fillConvexPoly
    for t in tri[inside]:
        fill(img, t, 1, cv2.LINE_8, _SHIFT)
    return img


def mismatch(model: np.ndarray, target: np.ndarray) -> int:
    """E_s (Eq. 4.2): the number of pixels where the model and the actor's mask differ."""
    return int(cv2.countNonZero(cv2.bitwise_xor(model, target)))


def vertical_extent(mask: np.ndarray) -> tuple[int, int] | None:
    """(ymin, ymax) of the non-zero rows of a mask, None when empty."""
    rows = np.flatnonzero(mask.any(axis=1))
    if not len(rows):
        return None
    return int(rows[0]), int(rows[-1])


def height_mismatch(model: np.ndarray, target_extent: tuple[int, int]) -> float:
    """E_h (Eq. 4.3): |ymin_M - ymin_B| + |ymax_M - ymax_B| [px]; a model with no pixels
    counts the whole target height twice."""
    ext = vertical_extent(model)
    if ext is None:
        return 2.0 * (target_extent[1] - target_extent[0] + 1)
    return float(abs(ext[0] - target_extent[0]) + abs(ext[1] - target_extent[1]))


def iou(a: np.ndarray, b: np.ndarray) -> float:
    inter = cv2.countNonZero(cv2.bitwise_and(a, b))
    union = cv2.countNonZero(cv2.bitwise_or(a, b))
    return float(inter / union) if union else 1.0


__all__ = ["FitView", "downscale_mask", "fit_view", "height_mismatch", "iou", "mismatch", "rasterise", "vertical_extent"]
