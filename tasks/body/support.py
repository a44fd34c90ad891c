"""The support polygon of a standing body: the convex hull of what touches the floor, and how
far the centre of mass lies outside it. Shared by the body fit (E_balance) and the synthetic
routines (which keep their actor balanced), so that neither depends on the other's code."""

from __future__ import annotations

import cv2
import numpy as np


def hull_halfplanes(hull: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Outward unit edge normals n (E, 2) and offsets (E,) of a convex polygon `hull` (H, 2), in
    either winding (as cv2.convexHull returns it): a point x lies max(n x - off) outside it
    (negative inside, exact; outside, a lower bound of its distance)."""
    edge = np.roll(hull, -1, axis=0) - hull
    length = np.linalg.norm(edge, axis=1)
    ok = length > 1e-9
    n = np.stack([edge[ok, 1], -edge[ok, 0]], axis=1) / length[ok, None]
    off = np.einsum("ij,ij->i", n, hull[ok])
    if (n @ hull.mean(axis=0) - off).max() > 0:  # the sign that puts the centroid inside
        n, off = -n, -off
    return n, off


def balance_excess(proxy: np.ndarray, contact_m: float, margin: float) -> float:
    """E_balance before its weight [m]: how far the centre of mass, seen from above, lies
    beyond `margin` inside the support polygon - the convex hull of the proxy vertices within
    `contact_m` of the floor (z = 0). proxy (P, 3) [m], the decimated surface, whose vertex
    mean stands for the centre of mass (its vertices are about evenly spread over the skin).
    The distance is the largest of the hull's edge-line distances: exact inside, a lower
    bound outside; a support of one or two points (no area) counts as that point or segment."""
    com = proxy[:, :2].mean(axis=0)
    low = proxy[proxy[:, 2] < contact_m, :2]
    if not len(low):
        return 0.0
    hull = cv2.convexHull(low.astype(np.float32)).reshape(-1, 2).astype(np.float64)
    if len(hull) >= 3:
        n, off = hull_halfplanes(hull)
        return max(float((n @ com - off).max()) + margin, 0.0)
    a, b = hull[0], hull[-1]
    ab = b - a
    t = np.clip((com - a) @ ab / max(ab @ ab, 1e-12), 0.0, 1.0)
    return float(np.linalg.norm(com - (a + t * ab))) + margin


__all__ = ["balance_excess", "hull_halfplanes"]
