"""Graph-cut segmentation over learned priors, on small synthetic frames built here."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from schemas.errors import InputError
from tasks.metrics import mask_iou
from tasks.segment.graphcut import GraphCutParams, segment_frame, unary_energies
from tasks.segment.priors import PriorParams, learn_priors


def scene(cx: int, seed: int, w: int = 96, h: int = 72, speckle: float = 0.0):
    """A reddish actor-like blob on a textured blue-green background, with sensor noise."""
    rng = np.random.default_rng(seed)
    bg = np.zeros((h, w, 3), np.float32)
    bg[..., 1] = 120 + 40 * np.sin(np.arange(w) / 5.0)[None]
    bg[..., 2] = 150 + 30 * np.cos(np.arange(h) / 7.0)[:, None]
    bg[..., 0] = 40
    mask = np.zeros((h, w), np.uint8)
    cv2.ellipse(mask, (cx, h // 2), (12, 24), 0, 0, 360, 1, -1)
    cv2.circle(mask, (cx, h // 2 - 28), 7, 1, -1)
    fg = np.array([200, 80, 60], np.float32)
    img = np.where(mask[..., None] > 0, fg, bg) + rng.normal(0, 6, (h, w, 3))
    if speckle:
        spots = rng.random((h, w)) < speckle
        img[spots & (mask == 0)] = fg  # isolated actor-coloured pixels in the background
    return np.clip(img, 0, 255).astype(np.uint8), mask.astype(bool)


def test_priors_shapes_and_smoothing():
    f, m = scene(40, 0)
    p = learn_priors([f], [m], [False], PriorParams())
    fp = PriorParams().features
    assert p.colour.shape == (2, fp.hue_bins * fp.sat_bins * fp.val_bins) and p.grad.shape == (2, fp.grad_bins**2)
    assert np.isfinite(p.colour).all() and (p.colour > 0).all()  # Laplace smoothing: no infinite energy
    assert p.pairs == 0 and p.labels_temporal[1, 1, 1] < p.labels_temporal[0, 1, 1]  # persistence fallback
    assert (p.pair_cut >= 0).all()
    # the foreground colour is much likelier under the foreground table
    fg_bin = np.bincount(__import__("tasks.segment.features", fromlist=["features"]).features(f, fp).colour[m]).argmax()
    assert p.colour[1, fg_bin] < p.colour[0, fg_bin] - 2


def test_segments_a_moved_actor_from_one_keyframe():
    f0, m0 = scene(30, 0)
    f1, m1 = scene(60, 1)
    pri = learn_priors([f0], [m0], [False], PriorParams())
    got = segment_frame(f1, pri, None, None, GraphCutParams())
    assert got.dtype == bool and got.shape == m1.shape
    assert mask_iou(got, m1) > 0.95


def test_pairwise_term_removes_speckle():
    f0, m0 = scene(30, 0)
    f1, m1 = scene(60, 1, speckle=0.02)
    pri = learn_priors([f0], [m0], [False], PriorParams())
    loose = segment_frame(f1, pri, None, None, GraphCutParams(sigma_n=0.0, potts=0.0))
    tight = segment_frame(f1, pri, None, None, GraphCutParams())
    assert mask_iou(tight, m1) > mask_iou(loose, m1) + 0.05
    assert (tight & ~m1).sum() < (loose & ~m1).sum() / 4


def test_temporal_terms_learned_from_consecutive_frames_favour_the_previous_labels():
    frames, masks = zip(*(scene(30 + 2 * i, i) for i in range(4)))
    pri = learn_priors(list(frames), list(masks), [False, True, True, True], PriorParams())
    assert pri.pairs == 3
    assert pri.labels_temporal[1, 1, 1] < pri.labels_temporal[0, 1, 1]
    f, m = scene(38, 9)
    params = GraphCutParams(sigma_c=0.0, sigma_g=0.0, sigma_n=0.0, sigma_m=0.0, sigma_t=1.0, potts=0.0)
    # with only the temporal label prior, the result follows the previous labels
    got = segment_frame(f, pri, masks[-1], masks[-2], params)
    assert mask_iou(got, masks[-1]) == 1.0
    e_bg, e_fg, _ = unary_energies(f, pri, masks[-1], masks[-2], GraphCutParams())
    assert e_bg.shape == e_fg.shape == m.shape


def test_bad_input_is_named():
    f, m = scene(30, 0)
    with pytest.raises(InputError, match="at least one segmented keyframe"):
        learn_priors([], [], [], PriorParams())
    with pytest.raises(InputError, match=r"mask 0 must be \(H, W\) bool"):
        learn_priors([f], [m[:10]], [False], PriorParams())
    pri = learn_priors([f], [m], [False], PriorParams())
    with pytest.raises(InputError, match="prev must be an"):
        segment_frame(f, pri, m[:5], None, GraphCutParams())
