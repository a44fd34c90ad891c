"""Silhouettes of the posed body at the fitting resolution, and the thesis' silhouette terms.

Fitting resolution: the frame scaled so that its height is `fit_height` pixels (default 540:
960x540 for a 16:9 frame; a standing actor spans ~300-400 px), the camera's intrinsics
scaled with it. The model silhouette is the union of the proxy mesh's triangles: a pixel is
inside when its centre lies in one of them (edges included). A small warp kernel fills them,
one span per triangle and row, on the CPU: a single `cv2.fillPoly` over a mesh fills
even-odd, so overlapping triangles would punch holes into it, and a `cv2.fillConvexPoly` call
per triangle spent ~5 µs of call overhead on each of the ~1,200 front-facing ones (half of a
pose fit's time), and draws half a pixel wider than the triangles. A span is written eight
pixels at a time, as 8-byte words of the image's buffer (the buffer padded to whole words):
byte by byte, the stores were ~40 % of a fill.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from schemas.errors import InputError
from tasks.camera import Camera

_KERNEL = None


def _quiet(wp) -> None:
    """Keep warp's banner and per-module load timings (INFO) off stdout."""
    import logging

    wp.config.quiet = True
    wp.config.log_level = max(int(wp.config.log_level), logging.WARNING)


def replay(cmd) -> "Callable[[], None]":
    """A callable running the recorded CPU launch `cmd` (`wp.launch(..., record_cmd=True)`).

    `cmd.launch()` packs every argument into a fresh ctypes structure on each call, ~0.3 µs a
    field (the pose energy's terms kernel has 37 of them; ~30 µs of a 0.55 ms evaluation in
    all). The arguments of a recorded launch never change, so the structure is packed once
    here, by warp's own packing, and the kernel's entry point called with it. Where this
    warp does not have that packing (another version), the recorded launch itself is
    returned."""
    import ctypes

    try:
        from warp._src.context import _build_cpu_args_structs

        if not cmd.device.is_cpu or cmd.adjoint or cmd.block_dim > 1:
            return cmd.launch
        args, _ = _build_cpu_args_structs(cmd.kernel, cmd.hooks, cmd.params, False)
        forward, bounds, packed = cmd.hooks.forward, ctypes.byref(cmd.params[0]), ctypes.byref(args)
    except (ImportError, AttributeError, TypeError):
        return cmd.launch

    def run() -> None:
        forward(bounds, packed)

    run.keep = (cmd, args)  # the launch (its module and arrays) and the packed arguments stay alive
    return run


def _kernel():
    """The span-filling kernel, compiled on first use (cached under ~/.cache/warp)."""
    global _KERNEL
    if _KERNEL is None:
        import warp as wp

        _quiet(wp)

        @wp.func
        def widen(p: wp.vec2, q: wp.vec2, py: float, span: wp.vec2) -> wp.vec2:
            # span [lo, hi] grown by where edge p-q meets the row through py, if it does
            lo = span[0]
            hi = span[1]
            if (p[1] <= py and q[1] >= py) or (q[1] <= py and p[1] >= py):
                if q[1] != p[1]:
                    x = p[0] + (py - p[1]) * (q[0] - p[0]) / (q[1] - p[1])
                    lo = wp.min(lo, x)
                    hi = wp.max(hi, x)
                else:
                    lo = wp.min(lo, wp.min(p[0], q[0]))
                    hi = wp.max(hi, wp.max(p[0], q[0]))
            return wp.vec2(lo, hi)

        @wp.kernel
        def fill(uv: wp.array(dtype=wp.vec2), faces: wp.array(dtype=wp.int32, ndim=2), cull: int, h: int, w: int,
                 words: wp.array(dtype=wp.uint64), box: wp.array(dtype=wp.int32)):
            # img (h, w) uint8, row-major, is the first h * w bytes of `words`; byte i of a
            # word is its bits 8i..8i+7 (little-endian, as every CPU warp runs on)
            k = wp.tid()
            a = uv[faces[k, 0]]
            b = uv[faces[k, 1]]
            c = uv[faces[k, 2]]
            if cull != 0:
                if (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]) <= 0.0:
                    return
            ones = wp.uint64(0x0101010101010101)
            y0 = wp.max(int(wp.ceil(wp.min(wp.min(a[1], b[1]), c[1]) - 0.5)), 0)
            y1 = wp.min(int(wp.floor(wp.max(wp.max(a[1], b[1]), c[1]) - 0.5)), h - 1)
            # the filled pixels' bounding box (x min, y min, x max, y max): this triangle's, then
            # merged into the image's, once per triangle instead of once per row
            bx0 = int(w)
            by0 = int(h)
            bx1 = int(-1)
            by1 = int(-1)
            for y in range(y0, y1 + 1):
                py = float(y) + 0.5
                span = wp.vec2(1.0e30, -1.0e30)
                span = widen(a, b, py, span)
                span = widen(b, c, py, span)
                span = widen(c, a, py, span)
                x0 = wp.max(int(wp.ceil(span[0] - 0.5)), 0)
                x1 = wp.min(int(wp.floor(span[1] - 0.5)), w - 1)
                if x0 <= x1:
                    bx0 = wp.min(bx0, x0)
                    by0 = wp.min(by0, y)
                    bx1 = wp.max(bx1, x1)
                    by1 = wp.max(by1, y)
                    # bytes y w + x0 .. y w + x1 set to 1: the words they lie in, the first and
                    # last of them only in part
                    b0 = y * w + x0
                    b1 = y * w + x1
                    w0 = b0 >> 3
                    w1 = b1 >> 3
                    head = ones << wp.uint64(8 * (b0 & 7))
                    tail = ones >> wp.uint64(8 * (7 - (b1 & 7)))
                    if w0 == w1:
                        words[w0] = words[w0] | (head & tail)
                    else:
                        words[w0] = words[w0] | head
                        for i in range(w0 + 1, w1):
                            words[i] = ones
                        words[w1] = words[w1] | tail
            if bx1 >= 0:
                wp.atomic_min(box, 0, bx0)
                wp.atomic_min(box, 1, by0)
                wp.atomic_max(box, 2, bx1)
                wp.atomic_max(box, 3, by1)

        _KERNEL = fill
    return _KERNEL


def box_union(*boxes: tuple[int, int, int, int]) -> tuple[int, int, int, int]:
    """The smallest box (x, y, w, h) holding `boxes` ((0, 0, 0, 0): empty, and empty ones skipped)."""
    if len(boxes) == 2:  # the pose energy's case, twice an evaluation: without the generators
        (ax, ay, aw, ah), (bx, by, bw, bh) = boxes
        if aw <= 0 or ah <= 0:
            return (bx, by, bw, bh) if bw > 0 and bh > 0 else (0, 0, 0, 0)
        if bw <= 0 or bh <= 0:
            return (ax, ay, aw, ah)
        x0, y0 = min(ax, bx), min(ay, by)
        return (x0, y0, max(ax + aw, bx + bw) - x0, max(ay + ah, by + bh) - y0)
    some = [b for b in boxes if b[2] > 0 and b[3] > 0]
    if not some:
        return (0, 0, 0, 0)
    x0 = min(b[0] for b in some)
    y0 = min(b[1] for b in some)
    return (x0, y0, max(b[0] + b[2] for b in some) - x0, max(b[1] + b[3] for b in some) - y0)


def box_window(*boxes: tuple[int, int, int, int]) -> tuple[slice, slice]:
    """(rows, columns) of `box_union(*boxes)`."""
    x, y, w, h = box_union(*boxes)
    return slice(y, y + h), slice(x, x + w)


class Rasteriser:
    """Fills the union of a fixed set of triangles (`faces` (Q, 3) into a point array) into a
    (height, width) uint8 {0, 1} image, again and again: the buffers stay allocated, so one
    fill of ~1,200 triangles at 960x540 costs about a millisecond. With `cull`, only the
    triangles whose image-space corners turn clockwise on screen (positive area with y down:
    the side a closed surface shows the camera, in the rig's winding) are filled. `box` is the
    filled pixels' bounding box (x, y, w, h), as cv2.boundingRect gives it; only that box is
    cleared before the next fill, and the launch is recorded once and replayed. With `share`,
    the point buffer is that rasteriser's: two sets of faces over the same points, filled
    apart (tasks/body/kernels.py fills the moving part of a body so)."""

    def __init__(self, faces: np.ndarray, width: int, height: int, points: int, cull: bool = False,
                 share: "Rasteriser | None" = None) -> None:
        import warp as wp

        _quiet(wp)  # before warp's first array: it would announce itself on stdout
        if share is not None and share.points != points:
            raise InputError(f"rasterise: the shared point buffer holds {share.points} points, expected {points}")
        f = np.ascontiguousarray(faces, np.int32)
        if f.ndim != 2 or f.shape[1] != 3:
            raise InputError(f"rasterise: faces must be (Q, 3), got {f.shape}")
        if len(f) and (f.min() < 0 or f.max() >= points):
            raise InputError(f"rasterise: faces index points 0..{points - 1}, got indices {f.min()}..{f.max()}")
        if sys.byteorder != "little":  # the kernel writes bytes as parts of little-endian words
            raise InputError(f"rasterise: needs a little-endian CPU, this one is {sys.byteorder}-endian")
        self.width, self.height, self.points, self.cull = int(width), int(height), int(points), bool(cull)
        n = self.height * self.width
        self._words = np.zeros(-(-n // 8), np.uint64)  # the image's bytes, padded to whole words
        self.image = self._words.view(np.uint8)[:n].reshape(self.height, self.width)
        self._uv = share._uv if share is not None else np.zeros((self.points, 2), np.float32)
        self._faces = f
        self._box = np.zeros(4, np.int32)
        self._w = (share._w[0] if share is not None else wp.array(self._uv, dtype=wp.vec2, device="cpu", copy=False),
                   wp.array(self._faces, dtype=wp.int32, device="cpu", copy=False),
                   wp.array(self._words, dtype=wp.uint64, device="cpu", copy=False),
                   wp.array(self._box, dtype=wp.int32, device="cpu", copy=False))
        self._cmd = (replay(wp.launch(_kernel(), dim=len(f), device="cpu", record_cmd=True, inputs=[
            self._w[0], self._w[1], int(self.cull), self.height, self.width, self._w[2], self._w[3]])) if len(f) else None)
        self.box = (0, 0, 0, 0)

    def roi(self, other: tuple[int, int, int, int]) -> tuple[slice, slice]:
        """(rows, columns): the smallest window holding the last fill's box and `other` (x, y,
        w, h), outside which both are empty."""
        return box_window(self.box, other)

    def mismatch_with(self, mask: np.ndarray, rect: tuple[int, int, int, int]) -> int:
        """E_s of the last fill against `mask` (height, width) uint8 {0, 1}, whose pixels lie in
        `rect` (x, y, w, h): the pixels where they differ, counted in the window of the two boxes."""
        rows, cols = self.roi(rect)
        return mismatch(self.image[rows, cols], mask[rows, cols])

    def __call__(self, uv: np.ndarray) -> np.ndarray:
        """The filled image for pixel positions `uv` (P, 2) (pixel (0, 0)'s centre at (0.5,
        0.5)); the returned array is this rasteriser's buffer, overwritten by the next call."""
        u = np.asarray(uv)
        if u.shape != (self.points, 2):
            raise InputError(f"rasterise: expected ({self.points}, 2) pixel positions, got {u.shape}")
        # far-off or non-finite points (behind the camera) clamped a few images away: the spans stay short
        np.clip(np.nan_to_num(u, nan=-1e6, posinf=1e6, neginf=-1e6), -4.0 * self.width, 5.0 * self.width, out=self._uv)
        return self.fill_projected()

    def fill_projected(self) -> np.ndarray:
        """The filled image for the pixel positions already in the point buffer (`__call__`
        puts them there; tasks/body/kernels.py projects into it directly)."""
        x, y, w, h = self.box
        self.image[y:y + h, x:x + w] = 0  # everything else is still clear
        self._box[:] = (self.width, self.height, -1, -1)
        if self._cmd is not None:
            self._cmd()
        x0, y0, x1, y1 = (int(v) for v in self._box)
        self.box = (x0, y0, x1 - x0 + 1, y1 - y0 + 1) if x1 >= x0 else (0, 0, 0, 0)
        return self.image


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
    """A (H, W) bool source-resolution mask at the fitting resolution, (h, w) uint8 in {0, 1}:
    a fit pixel is inside when more than half its area is, and when exactly half is, on every
    other pixel (a checkerboard), so that the outline stays where it was - at a 2x reduction
    half the pixels along an edge are ties, and counting them all in widened the silhouette by
    a quarter of a pixel on every side."""
    m = np.asarray(mask)
    if m.ndim != 2:
        raise InputError(f"mask must be (H, W), got shape {m.shape}")
    small = cv2.resize(m.astype(np.float32), (view.width, view.height), interpolation=cv2.INTER_AREA)
    tie = np.abs(small - 0.5) < 1e-4
    yy, xx = np.indices(small.shape)
    return ((small > 0.5 + 1e-4) | (tie & ((xx + yy) % 2 == 0))).astype(np.uint8)


def rasterise(uv: np.ndarray, faces: np.ndarray, width: int, height: int, out: np.ndarray | None = None) -> np.ndarray:
    """(height, width) uint8 {0, 1}: the union of the triangles `faces` (Q, 3) over pixel
    positions `uv` (P, 2) (pixel (0, 0)'s centre at (0.5, 0.5)); a pixel is inside when its
    centre is. `out`, if given, receives the image and is returned. Fills many times over
    the same faces go faster through a `Rasteriser`."""
    img = Rasteriser(faces, width, height, len(uv))(uv)
    if out is None:
        return img
    if out.shape != img.shape:
        raise InputError(f"rasterise: out has shape {out.shape}, expected {img.shape}")
    out[...] = img
    return out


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


__all__ = ["FitView", "Rasteriser", "box_union", "box_window", "downscale_mask", "fit_view", "height_mismatch", "iou", "mismatch", "rasterise", "vertical_extent"]
