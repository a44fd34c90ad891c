"""Metrics on hand-made cases with known answers."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from schemas.errors import InputError
from tasks import metrics as M


def disc(r, c=(32, 32), size=(64, 64)):
    m = np.zeros(size, np.uint8)
    cv2.circle(m, c, r, 1, -1)
    return m.astype(bool)


def test_mask_iou():
    a = np.zeros((10, 10), bool)
    b = a.copy()
    a[:, :5] = True
    b[:, 2:8] = True
    assert M.mask_iou(a, b) == pytest.approx(30 / 80)
    assert M.mask_iou(a, a) == 1.0 and M.mask_iou(~a & a, ~a & a) == 1.0
    with pytest.raises(InputError, match="shapes differ"):
        M.mask_iou(a, b[:5])


def test_boundary_f_tolerates_small_shifts_only():
    a = disc(20)
    assert M.boundary_f(a, a) == 1.0
    assert M.boundary_f(a, disc(20, (33, 32)), tol_px=1.5) == 1.0
    assert M.boundary_f(a, disc(20, (40, 32)), tol_px=1.5) < 0.5
    assert M.boundary_f(a, np.zeros_like(a)) == 0.0


def test_joint_angles():
    p = np.array([[0, 0, 0.3], [0.1, 0, 0]])
    g = np.array([[0, 0, 0.0], [0.1, 0, 0]])
    np.testing.assert_allclose(M.joint_angle_errors_deg(p, g), [np.degrees(0.3), 0.0], atol=1e-6)
    # the same rotation written two ways (theta and theta - 2 pi) has no error
    assert M.joint_angle_errors_deg(np.array([[0, 0, np.pi - 0.1]]), np.array([[0, 0, -np.pi - 0.1]]))[0] < 1e-4


def test_mpjpe_and_procrustes():
    rng = np.random.default_rng(0)
    g = rng.normal(size=(17, 3))
    assert M.mpjpe(g + [0.01, 0, 0], g) == pytest.approx(10.0)
    R, _ = cv2.Rodrigues(np.array([0.3, -0.2, 0.5]))
    p = 1.3 * g @ R.T + [1.0, 2.0, 3.0]
    assert M.mpjpe(p, g) > 100 and M.pa_mpjpe(p, g) == pytest.approx(0.0, abs=1e-6)
    assert M.pa_mpjpe(np.stack([p, p]), np.stack([g, g])) == pytest.approx(0.0, abs=1e-6)


def test_orientation_error_is_the_angle_of_the_turn_wherever_the_part_is():
    rng = np.random.default_rng(1)
    g = rng.normal(size=(50, 3)) * [0.08, 0.1, 0.12]  # a head-sized point cloud
    for deg in (0.0, 12.0, 75.0, 170.0):
        R, _ = cv2.Rodrigues(np.radians(deg) * np.array([0.2, -0.6, 0.77]) / np.linalg.norm([0.2, -0.6, 0.77]))
        p = g @ R.T + [0.5, -1.0, 2.0]  # turned and moved
        assert M.orientation_error_deg(p, g) == pytest.approx(deg, abs=1e-6)
        assert M.orientation_error_deg(g, p) == pytest.approx(deg, abs=1e-6)
    with pytest.raises(Exception, match="orientation_error_deg"):
        M.orientation_error_deg(g, g[:10])


def test_hsv_errors():
    g = np.array([[0.8, 0.2, 0.2], [0.2, 0.8, 0.2]])
    e = M.hsv_errors(g * 0.5, g)
    assert e["hue_err"] == pytest.approx(0) and e["sat_err"] == pytest.approx(0)
    assert e["val_err"] == pytest.approx(0.4) and e["val_err_scaled"] == pytest.approx(0, abs=1e-6)
    # hue wraps: 0.98 and 0.02 of a turn are 0.04 apart
    from tasks.render.color import hsv_to_rgb

    a = hsv_to_rgb(np.array([[0.98, 1.0, 1.0]]))
    b = hsv_to_rgb(np.array([[0.02, 1.0, 1.0]]))
    assert M.hsv_errors(a, b)["hue_err"] == pytest.approx(0.04, abs=1e-5)


def test_white_balance_undoes_one_scale_per_channel_only():
    rng = np.random.default_rng(0)
    g = rng.uniform(0.1, 0.9, (50, 3))
    tinted = g * np.array([1.3, 0.9, 0.6])
    assert np.allclose(M.white_balanced(tinted, g), g)
    assert M.hsv_errors(tinted, g)["hue_err"] > 0.02
    noisy = g + rng.normal(0, 0.05, g.shape)  # not a per-channel scale: stays off
    assert np.abs(M.white_balanced(noisy, g) - g).mean() > 0.02


def test_light_direction_and_images():
    assert M.light_direction_error_deg(np.array([1, 0, 0]), np.array([0, 2, 0])) == pytest.approx(90)
    img = np.random.default_rng(1).integers(0, 256, (40, 50, 3), dtype=np.uint8)
    assert M.psnr(img, img) == float("inf") and M.ssim(img, img) == pytest.approx(1.0)
    noisy = np.clip(img.astype(int) + 10, 0, 255).astype(np.uint8)
    d = (img.astype(float) - noisy) ** 2
    assert M.psnr(img, noisy) == pytest.approx(10 * np.log10(255**2 / d.mean()))
    blurred = cv2.GaussianBlur(img, (7, 7), 2)
    assert 0 < M.ssim(img, blurred) < 0.9
    mask = np.zeros((40, 50), bool)
    mask[:10] = True
    half = img.copy()
    half[10:] = 0
    assert M.psnr(img, half, mask) == float("inf")
