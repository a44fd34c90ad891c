"""Colour conversions: sRGB <-> linear (IEC 61966-2-1) and RGB <-> HSV, vectorised."""

from __future__ import annotations

import numpy as np


def srgb_to_linear(srgb: np.ndarray) -> np.ndarray:
    """`(..., 3)` sRGB in [0, 1] (float) or uint8 -> linear float32 in [0, 1]."""
    c = np.asarray(srgb)
    c = c.astype(np.float32) / 255.0 if c.dtype == np.uint8 else c.astype(np.float32)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4).astype(np.float32)


def linear_to_srgb(linear: np.ndarray) -> np.ndarray:
    """`(..., 3)` linear float -> sRGB float32 in [0, 1] (clipped)."""
    c = np.clip(np.asarray(linear, dtype=np.float32), 0.0, 1.0)
    return np.where(c <= 0.0031308, 12.92 * c, 1.055 * np.power(c, 1 / 2.4) - 0.055).astype(np.float32)


def to_uint8(srgb: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(np.asarray(srgb) * 255.0), 0, 255).astype(np.uint8)


_LUT_SIZE = 1 << 16
#: 8-bit sRGB of linear values i / (_LUT_SIZE - 1): finer than half an 8-bit step everywhere.
_SRGB8_LUT = to_uint8(linear_to_srgb(np.linspace(0.0, 1.0, _LUT_SIZE, dtype=np.float64)))


_SRGB_LUT = linear_to_srgb(np.linspace(0.0, 1.0, _LUT_SIZE, dtype=np.float64))


def linear_to_srgb_fast(linear: np.ndarray) -> np.ndarray:
    """linear_to_srgb through a 65,536-entry table: within 1e-4 of the exact curve (0.03 of
    an 8-bit level), several times faster on whole frames."""
    i = np.clip(np.asarray(linear, dtype=np.float32), 0.0, 1.0) * np.float32(_LUT_SIZE - 1)
    return _SRGB_LUT[np.rint(i).astype(np.int32)]


def linear_to_srgb8(linear: np.ndarray) -> np.ndarray:
    """`(..., 3)` linear float -> uint8 sRGB through a 65,536-entry table (fast on big images)."""
    i = np.clip(np.asarray(linear, dtype=np.float32), 0.0, 1.0) * np.float32(_LUT_SIZE - 1)
    return _SRGB8_LUT[np.rint(i).astype(np.int32)]


def rgb_to_hsv(rgb: np.ndarray) -> np.ndarray:
    """`(..., 3)` RGB in [0, 1] -> HSV with H in [0, 1) (fraction of a turn), S, V in [0, 1]."""
    c = np.asarray(rgb, dtype=np.float32)
    mx, mn = c.max(axis=-1), c.min(axis=-1)
    d = mx - mn
    r, g, b = c[..., 0], c[..., 1], c[..., 2]
    safe = np.where(d > 0, d, 1.0)
    h = np.where(mx == r, ((g - b) / safe) % 6.0, np.where(mx == g, (b - r) / safe + 2.0, (r - g) / safe + 4.0))
    h = np.where(d > 0, h / 6.0, 0.0) % 1.0
    s = np.where(mx > 0, d / np.where(mx > 0, mx, 1.0), 0.0)
    return np.stack([h, s, mx], axis=-1).astype(np.float32)


def hsv_to_rgb(hsv: np.ndarray) -> np.ndarray:
    """Inverse of rgb_to_hsv."""
    x = np.asarray(hsv, dtype=np.float32)
    h, s, v = x[..., 0] % 1.0 * 6.0, x[..., 1], x[..., 2]
    i = np.floor(h).astype(int) % 6
    f = h - np.floor(h)
    p, q, t = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
    table = np.stack([
        np.stack([v, t, p], -1), np.stack([q, v, p], -1), np.stack([p, v, t], -1),
        np.stack([p, q, v], -1), np.stack([t, p, v], -1), np.stack([v, p, q], -1),
    ], axis=0)
    return np.take_along_axis(table, i[None, ..., None].repeat(3, -1), axis=0)[0].astype(np.float32)
