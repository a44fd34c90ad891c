"""Marker detection (thesis §3.4.3): per-class Gaussian colour likelihood in HSV (Eq. 3.7),
minus the suit base's, blurred, local maxima inside the silhouette.

Colours are modelled per class by the mean and standard deviation of hue (degrees, with the
circular distance), saturation and value (in [0, 1]), learned from labelled suit pixels.
Scales follow the silhouette: a marker on the thesis' suit is ~2.5 cm on a ~1.75 m actor,
so `marker_frac` of the silhouette height, and blur and maximum window scale with it.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from pydantic import Field

from schemas.errors import InputError
from schemas.params import TaskParams
from schemas.task import task


@dataclass(frozen=True)
class ColourModel:
    """`mean`, `std` (K + 1, 3) float32: per class (row 0 the suit base, rows 1..K the marker
    classes) hue in degrees, saturation and value in [0, 1]; `pixels` (K + 1,) samples used."""

    mean: np.ndarray
    std: np.ndarray
    pixels: np.ndarray


def hsv(frame: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(H, W, 3) uint8 sRGB -> hue in degrees [0, 360), saturation, value in [0, 1] (float32)."""
    x = cv2.cvtColor(frame, cv2.COLOR_RGB2HSV_FULL).astype(np.float32)
    return x[..., 0] * (360.0 / 256.0), x[..., 1] / 255.0, x[..., 2] / 255.0


class LearnColourParams(TaskParams):
    min_std: tuple[float, float, float] = Field(
        default=(4.0, 0.04, 0.15), description="floor of the learned std (hue °, S, V); V varies with shading (thesis §3.4.2), so its floor is wide"
    )


@task(version=1, libraries=("opencv-python-headless",))
def learn_colours(frames: list[np.ndarray], labels: list[np.ndarray], params: LearnColourParams) -> ColourModel:
    """From `frames` (H, W, 3) uint8 and `labels` (H, W) int8 (-1 suit base, 0..K-1 marker
    class, anything below -1 ignored), the per-class HSV Gaussians of Eq. 3.7."""
    if not frames or len(frames) != len(labels):
        raise InputError(f"learn_colours needs frames and label maps one for one, got {len(frames)} and {len(labels)}")
    k = int(max(int(lab.max()) for lab in labels)) + 1
    if k < 1:
        raise InputError("the label maps contain no marker pixels (classes 0..K-1)")
    acc: list[list[np.ndarray]] = [[] for _ in range(k + 1)]
    for f, lab in zip(frames, labels):
        if lab.shape != f.shape[:2]:
            raise InputError(f"label map {lab.shape} does not match its frame {f.shape[:2]}")
        h, s, v = hsv(f)
        for c in range(-1, k):
            sel = lab == c
            acc[c + 1].append(np.stack([h[sel], s[sel], v[sel]], axis=1))
    mean = np.zeros((k + 1, 3), np.float32)
    std = np.zeros((k + 1, 3), np.float32)
    count = np.zeros(k + 1, np.int64)
    for c, parts in enumerate(acc):
        x = np.concatenate(parts)
        count[c] = len(x)
        if len(x) < 10:
            raise InputError(f"class {c - 1} has {len(x)} labelled pixels; at least 10 are needed to learn its colour")
        ang = np.deg2rad(x[:, 0])
        mh = np.rad2deg(np.arctan2(np.sin(ang).mean(), np.cos(ang).mean())) % 360.0
        dh = (x[:, 0] - mh + 180.0) % 360.0 - 180.0
        mean[c] = (mh, x[:, 1].mean(), x[:, 2].mean())
        std[c] = np.maximum((np.sqrt((dh**2).mean()), x[:, 1].std(), x[:, 2].std()), params.min_std)
    return ColourModel(mean=mean, std=std, pixels=count)


def likelihoods(frame: np.ndarray, colours: ColourModel) -> np.ndarray:
    """(K + 1, H, W) float32 Eq. 3.7 per class (row 0 the base)."""
    h, s, v = hsv(frame)
    out = np.empty((len(colours.mean), *h.shape), np.float32)
    for c, (mu, sd) in enumerate(zip(colours.mean, colours.std)):
        dh = np.abs(h - mu[0])
        dh = np.minimum(dh, 360.0 - dh)
        out[c] = np.exp(-0.5 * ((dh / sd[0]) ** 2 + ((s - mu[1]) / sd[1]) ** 2 + ((v - mu[2]) / sd[2]) ** 2))
    return out


class DetectParams(TaskParams):
    marker_frac: float = Field(default=0.014, gt=0, description="a marker's size as a fraction of the silhouette height (2.5 cm / 1.75 m)")
    blur: float = Field(default=0.35, gt=0, description="Gaussian blur sigma, in marker sizes")
    min_score: float = Field(default=0.08, gt=0, description="smallest blurred likelihood difference that counts as a marker")
    min_px: float = Field(default=3.0, gt=0, description="smallest marker size in px the scales are clamped to")


@dataclass(frozen=True)
class Markers:
    """Detected marker centres: `xy` (n, 2) float32 px (x right, y down), `cls` (n,) int8 the
    marker class, `score` (n,) float32 the blurred likelihood difference at the centre;
    `height` float: the silhouette height in px the scales used; `bbox` (4,) float32 x, y, w, h px."""

    xy: np.ndarray
    cls: np.ndarray
    score: np.ndarray
    height: float
    bbox: np.ndarray


def silhouette_box(mask: np.ndarray) -> np.ndarray:
    ys, xs = np.nonzero(mask)
    if ys.size == 0:
        return np.zeros(4, np.float32)
    return np.array([xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1], np.float32)


@task(version=1, libraries=("opencv-python-headless",))
def detect_markers(frame: np.ndarray, mask: np.ndarray, colours: ColourModel, params: DetectParams) -> Markers:
    """Marker centres and classes in `frame` (H, W, 3) uint8 inside the silhouette `mask`
    (H, W) bool. An empty silhouette gives no markers (the caller flags the frame)."""
    if mask.shape != frame.shape[:2] or mask.dtype != bool:
        raise InputError(f"mask must be (H, W) = {frame.shape[:2]} bool, got {mask.shape} {mask.dtype}")
    box = silhouette_box(mask)
    empty = Markers(np.zeros((0, 2), np.float32), np.zeros(0, np.int8), np.zeros(0, np.float32), float(box[3]), box)
    if not mask.any():
        return empty
    size = max(params.min_px, params.marker_frac * float(box[3]))
    # work inside the silhouette's box only (a few marker sizes of margin for the blur)
    pad = int(2 * size) + 2
    x0, y0 = max(0, int(box[0]) - pad), max(0, int(box[1]) - pad)
    x1, y1 = min(frame.shape[1], int(box[0] + box[2]) + pad), min(frame.shape[0], int(box[1] + box[3]) + pad)
    frame, mask = frame[y0:y1, x0:x1], mask[y0:y1, x0:x1]
    lk = likelihoods(frame, colours)
    diff = lk[1:] - lk[:1]
    win = 2 * int(round(size / 2)) + 1
    kernel = np.ones((win, win), np.uint8)
    inside = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    xy, cls, score = [], [], []
    for c in range(len(diff)):
        d = cv2.GaussianBlur(diff[c], (0, 0), params.blur * size)
        peak = (d >= cv2.dilate(d, kernel)) & (d > params.min_score) & inside
        ys, xs = np.nonzero(peak)
        xy.append(np.stack([xs, ys], axis=1).astype(np.float32))
        cls.append(np.full(len(xs), c, np.int8))
        score.append(d[ys, xs])
    xy_a, cls_a, sc = np.concatenate(xy), np.concatenate(cls), np.concatenate(score).astype(np.float32)
    # plateaus give several equal maxima: keep one per marker-sized neighbourhood, best first
    keep: list[int] = []
    order = np.argsort(-sc, kind="stable")
    taken = np.zeros(mask.shape, bool)
    r = max(1, win // 2)
    for i in order:
        x, y = int(xy_a[i, 0]), int(xy_a[i, 1])
        if taken[y, x]:
            continue
        keep.append(i)
        taken[max(0, y - r) : y + r + 1, max(0, x - r) : x + r + 1] = True
    k = np.array(sorted(keep), np.int64)
    if k.size == 0:
        return empty
    return Markers(xy_a[k] + np.array([x0, y0], np.float32), cls_a[k], sc[k], float(box[3]), box)
