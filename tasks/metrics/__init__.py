"""Metric functions every stage's evaluation uses. Pure numpy/OpenCV, tested on hand-made cases."""

from tasks.metrics.core import (
    boundary_f,
    hsv_errors,
    joint_angle_errors_deg,
    light_direction_error_deg,
    mask_iou,
    mpjpe,
    orientation_error_deg,
    pa_mpjpe,
    psnr,
    ssim,
    vertex_error,
    white_balanced,
)

__all__ = [
    "boundary_f", "hsv_errors", "joint_angle_errors_deg", "light_direction_error_deg", "mask_iou",
    "mpjpe", "orientation_error_deg", "pa_mpjpe", "psnr", "ssim", "vertex_error", "white_balanced",
]
