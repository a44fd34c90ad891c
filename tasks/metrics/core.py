"""Masks, poses, meshes, colours, lights, images."""

from __future__ import annotations

import cv2
import numpy as np

from schemas.errors import InputError


def _same_shape(a: np.ndarray, b: np.ndarray, what: str) -> None:
    if np.shape(a) != np.shape(b):
        raise InputError(f"{what}: shapes differ, {np.shape(a)} vs {np.shape(b)}")


def mask_iou(pred: np.ndarray, gt: np.ndarray) -> float:
    """Intersection over union of two (H, W) bool masks; 1.0 when both are empty."""
    _same_shape(pred, gt, "mask_iou")
    p, g = np.asarray(pred, bool), np.asarray(gt, bool)
    union = np.logical_or(p, g).sum()
    return 1.0 if union == 0 else float(np.logical_and(p, g).sum() / union)


def _boundary(mask: np.ndarray) -> np.ndarray:
    m = mask.astype(np.uint8)
    return (m - cv2.erode(m, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_CONSTANT)) > 0


def boundary_f(pred: np.ndarray, gt: np.ndarray, tol_px: float | None = None) -> float:
    """Boundary F-measure (DAVIS): precision/recall of boundary pixels matched within `tol_px`
    (default: 0.8 % of the image diagonal, as DAVIS uses)."""
    _same_shape(pred, gt, "boundary_f")
    p, g = _boundary(np.asarray(pred, bool)), _boundary(np.asarray(gt, bool))
    if not p.any() and not g.any():
        return 1.0
    if not p.any() or not g.any():
        return 0.0
    tol = tol_px if tol_px is not None else max(1.0, 0.008 * float(np.hypot(*p.shape)))
    dist_to_g = cv2.distanceTransform((~g).astype(np.uint8), cv2.DIST_L2, 5)
    dist_to_p = cv2.distanceTransform((~p).astype(np.uint8), cv2.DIST_L2, 5)
    precision = float((dist_to_g[p] <= tol).mean())
    recall = float((dist_to_p[g] <= tol).mean())
    return 0.0 if precision + recall == 0 else 2 * precision * recall / (precision + recall)


def _rotmats(rotvecs: np.ndarray) -> np.ndarray:
    r = np.asarray(rotvecs, np.float64).reshape(-1, 3)
    out = np.empty((len(r), 3, 3))
    for i, v in enumerate(r):
        out[i], _ = cv2.Rodrigues(v)
    return out


def joint_angle_errors_deg(pred_rotvecs: np.ndarray, gt_rotvecs: np.ndarray) -> np.ndarray:
    """(J,) geodesic angle [deg] between predicted and true joint rotations (J, 3) rotation vectors."""
    _same_shape(pred_rotvecs, gt_rotvecs, "joint_angle_errors_deg")
    a, b = _rotmats(pred_rotvecs), _rotmats(gt_rotvecs)
    rel = np.einsum("nji,njk->nik", a, b)  # A^T B
    cos = np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1.0, 1.0)
    return np.degrees(np.arccos(cos)).reshape(np.shape(pred_rotvecs)[:-1])


def mpjpe(pred: np.ndarray, gt: np.ndarray) -> float:
    """Mean per-joint position error [mm] of (J, 3) or (N, J, 3) positions given in metres."""
    _same_shape(pred, gt, "mpjpe")
    return float(np.linalg.norm(np.asarray(pred, float) - np.asarray(gt, float), axis=-1).mean() * 1000)


def _kabsch(X0: np.ndarray, Y0: np.ndarray) -> tuple[np.ndarray, float]:
    """The rotation R (3, 3) minimising |X0 R - Y0| for centred (P, 3) point sets, and the
    least-squares scale that goes with it."""
    U, S, Vt = np.linalg.svd(X0.T @ Y0)
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U @ Vt))
    return U @ D @ Vt, float((S * np.diag(D)).sum() / max((X0**2).sum(), 1e-12))


def procrustes(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """`pred` (J, 3) moved by the similarity (scale, rotation, translation) that best fits `gt`."""
    X, Y = np.asarray(pred, float), np.asarray(gt, float)
    mx, my = X.mean(0), Y.mean(0)
    X0, Y0 = X - mx, Y - my
    R, scale = _kabsch(X0, Y0)
    return scale * X0 @ R + my


def orientation_error_deg(pred: np.ndarray, gt: np.ndarray) -> float:
    """Angle [deg] of the rotation that best aligns the (P, 3) points `pred` with the same
    points `gt` (both centred first): how far a rigid part (a head) is turned from the truth,
    wherever it is."""
    _same_shape(pred, gt, "orientation_error_deg")
    X, Y = np.asarray(pred, float), np.asarray(gt, float)
    R, _ = _kabsch(X - X.mean(0), Y - Y.mean(0))
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def pa_mpjpe(pred: np.ndarray, gt: np.ndarray) -> float:
    """MPJPE [mm] after Procrustes alignment (per frame when given (N, J, 3))."""
    _same_shape(pred, gt, "pa_mpjpe")
    p, g = np.asarray(pred, float), np.asarray(gt, float)
    if p.ndim == 2:
        return mpjpe(procrustes(p, g), g)
    return float(np.mean([mpjpe(procrustes(a, b), b) for a, b in zip(p, g)]))


def vertex_error(pred: np.ndarray, gt: np.ndarray) -> float:
    """Mean vertex distance [mm] of (V, 3) meshes in metres with the same topology."""
    return mpjpe(pred, gt)


def hsv_errors(pred_rgb: np.ndarray, gt_rgb: np.ndarray) -> dict[str, float]:
    """Errors of (N, 3) RGB colours in [0, 1], as fractions: mean circular hue distance
    (of a full turn, weighted by the true saturation so greys do not count), mean |dS|,
    mean |dV| and mean |dV| after the best single scale on V (V is recoverable only up to scale)."""
    from tasks.render.color import rgb_to_hsv

    _same_shape(pred_rgb, gt_rgb, "hsv_errors")
    p, g = rgb_to_hsv(np.asarray(pred_rgb)), rgb_to_hsv(np.asarray(gt_rgb))
    dh = np.abs(p[:, 0] - g[:, 0])
    dh = np.minimum(dh, 1.0 - dh)
    w = g[:, 1]
    hue = float((dh * w).sum() / max(w.sum(), 1e-12))
    scale = float((p[:, 2] * g[:, 2]).sum() / max((p[:, 2] ** 2).sum(), 1e-12))
    return {
        "hue_err": hue,
        "sat_err": float(np.abs(p[:, 1] - g[:, 1]).mean()),
        "val_err": float(np.abs(p[:, 2] - g[:, 2]).mean()),
        "val_err_scaled": float(np.abs(scale * p[:, 2] - g[:, 2]).mean()),
    }


def white_balanced(pred_rgb: np.ndarray, gt_rgb: np.ndarray) -> np.ndarray:
    """(N, 3) linear RGB `pred_rgb` times one scale per channel, the median ratio of `gt_rgb`
    to it (robust, and the same weight for dark colours as for bright): what of an albedo's
    error is left once the white balance (the per-channel scale that images under coloured
    lights cannot fix) is set right."""
    _same_shape(pred_rgb, gt_rgb, "white_balanced")
    p, g = np.asarray(pred_rgb, float), np.asarray(gt_rgb, float)
    ok = (p > 1e-6).all(1) & (g > 1e-6).all(1)
    k = np.median(g[ok] / p[ok], axis=0) if ok.any() else np.ones(p.shape[1])
    return p * k[None]


def light_direction_error_deg(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Angle [deg] between (..., 3) direction vectors (any length)."""
    _same_shape(pred, gt, "light_direction_error_deg")
    a, b = np.asarray(pred, float), np.asarray(gt, float)
    cos = (a * b).sum(-1) / np.maximum(np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1), 1e-12)
    return np.degrees(np.arccos(np.clip(cos, -1, 1)))


def psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None, peak: float | None = None) -> float:
    """PSNR [dB] of two images (uint8: peak 255, float: peak 1), optionally inside an (H, W) mask."""
    _same_shape(a, b, "psnr")
    peak = peak if peak is not None else (255.0 if np.asarray(a).dtype == np.uint8 else 1.0)
    d = (np.asarray(a, float) - np.asarray(b, float)) ** 2
    if mask is not None:
        d = d[np.asarray(mask, bool)]
    mse = float(d.mean()) if d.size else 0.0
    return float("inf") if mse == 0 else 10 * np.log10(peak**2 / mse)


def ssim(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Mean SSIM (Wang et al. 2004: Gaussian window sigma 1.5, K1 0.01, K2 0.03) of grey or
    RGB images, uint8 or float in [0, 1]; RGB is the mean over channels; with an (H, W) bool
    `mask`, the mean of the SSIM map inside it."""
    _same_shape(a, b, "ssim")
    x = np.asarray(a, np.float64) / (255.0 if np.asarray(a).dtype == np.uint8 else 1.0)
    y = np.asarray(b, np.float64) / (255.0 if np.asarray(b).dtype == np.uint8 else 1.0)
    if mask is not None and np.asarray(mask).shape != x.shape[:2]:
        raise InputError(f"ssim: the mask is {np.asarray(mask).shape}, the images {x.shape[:2]}")
    if x.ndim == 3:
        return float(np.mean([ssim(x[..., c], y[..., c], mask) for c in range(x.shape[2])]))
    c1, c2 = 0.01**2, 0.03**2

    def blur(z: np.ndarray) -> np.ndarray:
        return cv2.GaussianBlur(z, (11, 11), 1.5, borderType=cv2.BORDER_REFLECT)

    mx, my = blur(x), blur(y)
    sxx, syy, sxy = blur(x * x) - mx * mx, blur(y * y) - my * my, blur(x * y) - mx * my
    s = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sxx + syy + c2))
    if mask is not None:
        m = np.asarray(mask, bool)
        return float(s[m].mean()) if m.any() else 1.0
    return float(s.mean())
