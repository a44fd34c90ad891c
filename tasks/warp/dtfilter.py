"""The edge-preserving domain-transform filter (Gastal & Oliveira, SIGGRAPH 2011), recursive
filter (RF) variant, and the normalized convolution built on it that fills holes.

The guide image I (h, w, C) defines, along each row (and column), the transformed distance
ct(x) = ∫ 1 + σ_s/σ_r Σ_c |I'_c| dx; a 1D recursive filter J[n] = (1 − a^d) I[n] + a^d J[n−1]
with d the transformed distance between neighbours and a = exp(−√2 / σ_H) then smooths
strongly inside regions and hardly across edges. N iterations alternate horizontal and
vertical passes with σ_H,i = σ_s √3 2^(N−i) / √(4^N − 1) (Eq. 14 of the paper), so the result
approximates a 2D filter of standard deviation σ_s.

Hole filling (normalized convolution): RF(v·m) / RF(m) for values v known where m = 1: every
hole receives the edge-aware weighted mean of the known values around it; where none is
near, the confidence RF(m) says so.
"""

from __future__ import annotations

import numpy as np

from schemas.errors import InputError

__all__ = ["domain_transform", "fill_holes"]


def _pass(img: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """One left-to-right and right-to-left recursive pass along axis 1 (img (h, w, C), weights (h, w))."""
    out = img.copy()
    w = out.shape[1]
    for j in range(1, w):
        out[:, j] += weights[:, j, None] * (out[:, j - 1] - out[:, j])
    for j in range(w - 2, -1, -1):
        out[:, j] += weights[:, j + 1, None] * (out[:, j + 1] - out[:, j])
    return out


def domain_transform(values: np.ndarray, guide: np.ndarray, sigma_s: float, sigma_r: float, iterations: int = 3) -> np.ndarray:
    """Filter `values` (h, w) or (h, w, C) float with the edges of `guide` (h, w) or (h, w, C)
    float (in the units σ_r is given in, e.g. [0, 1] colours); σ_s in pixels."""
    v = np.asarray(values, np.float64)
    g = np.asarray(guide, np.float64)
    squeeze = v.ndim == 2
    if squeeze:
        v = v[..., None]
    if g.ndim == 2:
        g = g[..., None]
    if v.shape[:2] != g.shape[:2]:
        raise InputError(f"domain_transform: values are {v.shape[:2]}, the guide {g.shape[:2]}")
    if sigma_s <= 0 or sigma_r <= 0 or iterations < 1:
        raise InputError(f"domain_transform: sigma_s, sigma_r > 0 and iterations >= 1 needed, got {sigma_s}, {sigma_r}, {iterations}")
    # transformed distances between horizontal / vertical neighbours (the first column/row unused)
    dx = np.zeros(g.shape[:2])
    dy = np.zeros(g.shape[:2])
    dx[:, 1:] = 1.0 + sigma_s / sigma_r * np.abs(np.diff(g, axis=1)).sum(-1)
    dy[1:, :] = 1.0 + sigma_s / sigma_r * np.abs(np.diff(g, axis=0)).sum(-1)
    out = v.copy()
    n = iterations
    for i in range(n):
        sigma_h = sigma_s * np.sqrt(3.0) * 2.0 ** (n - i - 1) / np.sqrt(4.0**n - 1.0)
        a = np.exp(-np.sqrt(2.0) / sigma_h)
        out = _pass(out, a**dx)
        out = _pass(out.transpose(1, 0, 2), (a**dy).T).transpose(1, 0, 2)
    return out[..., 0] if squeeze else out


def fill_holes(values: np.ndarray, known: np.ndarray, guide: np.ndarray, sigma_s: float, sigma_r: float,
               iterations: int = 3, min_confidence: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """Normalized convolution: `values` (h, w, C) known where `known` (h, w) bool, spread into
    the holes along the guide's regions. Returns (h, w, C) float64 filled values (0 where the
    confidence is below `min_confidence`) and the (h, w) confidence in [0, 1]."""
    m = np.asarray(known, bool)
    v = np.asarray(values, np.float64)
    if v.ndim == 2:
        v = v[..., None]
    if m.shape != v.shape[:2]:
        raise InputError(f"fill_holes: the known mask is {m.shape}, the values {v.shape[:2]}")
    stacked = np.concatenate([np.where(m[..., None], v, 0.0), m[..., None].astype(np.float64)], axis=2)
    f = domain_transform(stacked, guide, sigma_s, sigma_r, iterations)
    conf = np.clip(f[..., -1], 0.0, 1.0)
    out = np.where(conf[..., None] > min_confidence, f[..., :-1] / np.maximum(conf[..., None], 1e-12), 0.0)
    out[m] = v[m]
    return out, conf
