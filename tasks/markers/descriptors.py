"""The pose descriptor x = [H_FC, H_HOG, bbox] of thesis §3.4.4-3.4.7 (U = N + M + 4 = 304).

- Feature Context (§3.4.4): for each detected marker, a log-polar histogram of the other
  markers within R = 15 % of the silhouette height, per colour class: 5 radial bins on a
  log2 scale from R/16 to R, 12 angular bins (image orientation, not rotation-normalised —
  the orientation is pose information), soft (bilinear) binning, L1-normalised.
- Compression (§3.4.5): a k-means codebook of N = 200 per-marker histograms; each marker
  votes for its 5 nearest codewords with weights ~ 1 / distance; the frame's vote
  histogram is L1-normalised.
- HOG (§3.4.6): Sobel gradients of the frame masked by the silhouette (so the silhouette
  edge and the marker edges count, the background not), an axis-aligned grid of
  `grid` x `grid` cells scaled to the silhouette box, 36 signed-orientation bins per cell
  with soft binning, magnitude-weighted, L2-normalised per cell; a k-means codebook of
  M = 100 cell histograms and the same soft vote.
- bbox (§3.4.7): silhouette box x, y, w, h divided by the frame width/height.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np
from pydantic import Field
from scipy.spatial import cKDTree

from schemas.errors import InputError
from schemas.params import TaskParams
from schemas.task import task
from tasks.markers.detect import Markers, silhouette_box

if TYPE_CHECKING:
    from tasks.markers.pattern import Pattern


class FeatureContextParams(TaskParams):
    radius_frac: float = Field(default=0.15, gt=0, description="R as a fraction of the silhouette height (thesis: 15 %)")
    radial_bins: int = Field(default=5, ge=1, description="log-radial bins (thesis: 5)")
    angular_bins: int = Field(default=12, ge=1, description="angular bins (thesis: 12)")
    inner_frac: float = Field(default=1 / 16, gt=0, lt=1, description="the innermost radial bin starts at this fraction of R")
    classes: int = Field(default=3, ge=1)


def marker_histograms(markers: Markers, params: FeatureContextParams) -> np.ndarray:
    """(n, classes * radial * angular) float32: one L1-normalised log-polar histogram per
    marker (all zeros for a marker without neighbours within R)."""
    n = len(markers.xy)
    A, Rb, C = params.angular_bins, params.radial_bins, params.classes
    out = np.zeros((n, C, Rb, A), np.float32)
    if n < 2 or markers.height <= 0:
        return out.reshape(n, C * Rb * A)
    if markers.cls.size and int(markers.cls.max()) >= C:
        raise InputError(f"markers have class {int(markers.cls.max())}, the descriptor was set up for {C} classes")
    R = params.radius_frac * markers.height
    tree = cKDTree(markers.xy)
    pairs = tree.query_pairs(R, output_type="ndarray")
    if len(pairs) == 0:
        return out.reshape(n, C * Rb * A)
    i = np.concatenate([pairs[:, 0], pairs[:, 1]])
    j = np.concatenate([pairs[:, 1], pairs[:, 0]])
    d = markers.xy[j] - markers.xy[i]
    r = np.hypot(d[:, 0], d[:, 1])
    # continuous bin coordinates: radial on log2 from inner_frac * R (bin 0) to R (bin Rb)
    lo = np.log2(params.inner_frac)
    rc = np.clip((np.log2(np.maximum(r, 1e-6) / R) - lo) / (-lo) * Rb - 0.5, 0, Rb - 1)
    ac = (np.arctan2(d[:, 1], d[:, 0]) % (2 * np.pi)) / (2 * np.pi) * A - 0.5
    r0 = np.floor(rc).astype(np.int64)
    fr = rc - r0
    a0 = np.floor(ac).astype(np.int64)
    fa = ac - a0
    c = markers.cls[j].astype(np.int64)
    for dr, wr in ((0, 1 - fr), (1, fr)):
        rr = np.minimum(r0 + dr, Rb - 1)
        for da, wa in ((0, 1 - fa), (1, fa)):
            np.add.at(out, (i, c, rr, (a0 + da) % A), (wr * wa).astype(np.float32))
    flat = out.reshape(n, -1)
    s = flat.sum(axis=1, keepdims=True)
    return np.divide(flat, s, out=np.zeros_like(flat), where=s > 0)


class CodebookParams(TaskParams):
    size: int = Field(default=200, ge=2, description="codewords (thesis: N = 200 for Feature Context, M = 100 for HOG)")
    votes: int = Field(default=5, ge=1, description="nearest codewords each histogram votes for (thesis: 5)")
    seed: int = 0
    max_samples: int = Field(default=100_000, ge=100, description="histograms k-means is fitted to (a seeded sample)")


@task(version=1)
def learn_codebook(histograms: list[np.ndarray], params: CodebookParams) -> np.ndarray:
    """k-means (k-means++ init, seeded) over the rows of all `histograms` ((n_i, D) each) ->
    (size, D) float32 codewords."""
    rows = [h for h in histograms if len(h)]
    if not rows:
        raise InputError("learning a codebook needs histograms, got none (no markers or silhouettes in the training frames?)")
    x = np.concatenate(rows).astype(np.float64)
    x = x[np.abs(x).sum(axis=1) > 0]
    if len(x) < params.size:
        raise InputError(f"a codebook of {params.size} words needs at least as many non-empty histograms, got {len(x)}")
    rng = np.random.default_rng(params.seed)
    if len(x) > params.max_samples:
        x = x[rng.choice(len(x), params.max_samples, replace=False)]
    centres, _ = kmeans(x, params.size, params.seed)
    return centres.astype(np.float32)


def vote(histograms: np.ndarray, codebook: np.ndarray, votes: int) -> np.ndarray:
    """(size,) float32: each non-empty row of `histograms` (n, D) votes for its `votes`
    nearest codewords, weights ~ 1 / distance summing to 1; L1-normalised (zeros if none)."""
    out = np.zeros(len(codebook), np.float32)
    h = histograms[np.abs(histograms).sum(axis=1) > 0] if len(histograms) else histograms
    if len(h) == 0:
        return out
    if h.shape[1] != codebook.shape[1]:
        raise InputError(f"histograms have {h.shape[1]} bins, the codebook {codebook.shape[1]}")
    k = min(votes, len(codebook))
    d2 = (h**2).sum(1)[:, None] - 2 * h @ codebook.T + (codebook**2).sum(1)[None]
    idx = np.argpartition(d2, k - 1, axis=1)[:, :k]
    d = np.sqrt(np.maximum(np.take_along_axis(d2, idx, axis=1), 0)) + 1e-6
    w = (1 / d) / (1 / d).sum(axis=1, keepdims=True)
    np.add.at(out, idx.ravel(), w.ravel().astype(np.float32))
    return out / out.sum()


class HogParams(TaskParams):
    grid: int = Field(default=8, ge=1, description="cells per side of the grid over the silhouette box")
    bins: int = Field(default=36, ge=2, description="signed orientation bins (thesis: 36)")


def hog_cells(frame: np.ndarray, mask: np.ndarray, params: HogParams) -> np.ndarray:
    """(grid * grid, bins) float32 per-cell orientation histograms (L2-normalised; empty
    cells zero) of the silhouette-masked frame; (0, bins) for an empty silhouette."""
    box = silhouette_box(mask)
    if box[2] <= 0:
        return np.zeros((0, params.bins), np.float32)
    bx, by, bw, bh = (int(v) for v in box)
    # a 2 px margin so the silhouette's own outline (mask -> 0) gives gradients
    H, W = mask.shape
    x0, y0, x1, y1 = max(0, bx - 2), max(0, by - 2), min(W, bx + bw + 2), min(H, by + bh + 2)
    grey = cv2.cvtColor(np.ascontiguousarray(frame[y0:y1, x0:x1]), cv2.COLOR_RGB2GRAY).astype(np.float32)
    grey *= mask[y0:y1, x0:x1]
    gx = cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3, borderType=cv2.BORDER_CONSTANT)
    gy = cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3, borderType=cv2.BORDER_CONSTANT)
    mag, ang = cv2.cartToPolar(gx, gy)  # angle in [0, 2 pi)
    B, G = params.bins, params.grid
    cy = np.clip(((np.arange(y0, y1) - by) * G) // bh, 0, G - 1)
    cx = np.clip(((np.arange(x0, x1) - bx) * G) // bw, 0, G - 1)
    on = mag > 0  # only the silhouette's pixels and its outline carry gradients
    cell = (cy[:, None] * G + cx[None, :])[on]
    m = mag[on].astype(np.float64)
    oc = ang[on].astype(np.float64) / (2 * np.pi) * B - 0.5
    o0 = np.floor(oc).astype(np.int64)
    fo = oc - o0
    hist = np.bincount(cell * B + o0 % B, m * (1 - fo), minlength=G * G * B)
    hist += np.bincount(cell * B + (o0 + 1) % B, m * fo, minlength=G * G * B)
    hist = hist.reshape(G * G, B)
    n = np.linalg.norm(hist, axis=1, keepdims=True)
    return np.divide(hist, n, out=np.zeros_like(hist), where=n > 0).astype(np.float32)


def fingerprint(pattern: Pattern) -> str:
    """A short stable id of a pattern's layout (12 hex digits of the SHA-1 of its grid)."""
    import hashlib

    g = np.ascontiguousarray(pattern.grid, dtype=np.int8)
    return hashlib.sha1(f"{g.shape}:{pattern.classes}:".encode() + g.tobytes()).hexdigest()[:12]


@dataclass(frozen=True)
class Codebooks:
    """`fc` (N, classes * radial * angular) and `hog` (M, bins) float32 codewords; `pattern`
    the fingerprint of the marker pattern they were learned on ("" if not known)."""

    fc: np.ndarray
    hog: np.ndarray
    pattern: str = ""


class DescriptorParams(TaskParams):
    """The pose descriptor's layout. The thesis' x = [H_FC, H_HOG, bbox] (U = 304) is
    `hog_bands=1, silhouette=False`. The default goes beyond it, chosen by cross-validation
    on markers_train: the HOG cells vote in 4 bands of grid rows (where on the body a
    gradient was seen, which one global histogram loses) and the silhouette's Shape Context
    histogram is appended, U = 200 + 4 * 100 + 4 + 100 = 704 (markers_test, 900 frames, no
    filter: 4.88° -> 4.82°, limbs better than the silhouette baseline 7 -> 8 of 8)."""

    fc: FeatureContextParams = FeatureContextParams()
    hog: HogParams = HogParams()
    votes: int = Field(default=5, ge=1)
    hog_bands: int = Field(default=4, ge=1, description="HOG votes pooled separately over this many bands of cell rows (thesis: 1)")
    silhouette: bool = Field(default=True, description="append the silhouette's Shape Context vote histogram (thesis: no)")


def kmeans(x: np.ndarray, k: int, seed: int, iters: int = 20) -> tuple[np.ndarray, np.ndarray]:
    """Lloyd's k-means with k-means++ seeding, distances by matrix products (fast for the
    thousands of 300-dimensional rows here): (centres (k, D) float64, labels (n,))."""
    x = np.asarray(x, np.float64)
    n = len(x)
    if not 1 <= k <= n:
        raise InputError(f"k-means needs 1 <= k <= {n} rows, got k = {k}")
    rng = np.random.default_rng(seed)
    sq = (x**2).sum(axis=1)
    centres = np.empty((k, x.shape[1]))
    centres[0] = x[rng.integers(n)]
    d2 = np.maximum(sq - 2 * x @ centres[0] + centres[0] @ centres[0], 0)
    for j in range(1, k):
        total = d2.sum()
        c = x[rng.choice(n, p=d2 / total)] if total > 0 else x[rng.integers(n)]
        centres[j] = c
        d2 = np.minimum(d2, np.maximum(sq - 2 * x @ c + c @ c, 0))
    labels = np.zeros(n, np.int64)
    for it in range(iters):
        dist = sq[:, None] - 2 * x @ centres.T + (centres**2).sum(axis=1)[None]
        new = np.argmin(dist, axis=1)
        if it and np.array_equal(new, labels):
            break
        labels = new
        counts = np.bincount(labels, minlength=k)
        sums = np.zeros_like(centres)
        np.add.at(sums, labels, x)
        filled = counts > 0
        centres[filled] = sums[filled] / counts[filled, None]
        if not filled.all():  # an empty cluster restarts at the row farthest from its centre
            far = np.argsort(-dist[np.arange(n), labels])[: int((~filled).sum())]
            centres[~filled] = x[far]
    return centres, labels
