"""The five likelihood look-up tables of thesis Eq. 3.1-3.5, learned from segmented frames.

Every table is a histogram of feature bins per label configuration with Laplace (+1)
smoothing, stored as negative log-likelihoods (energies) so a graph cut only looks them up:

- colour C (Eq. 3.1): p(HSV bin | label)
- neighbourhood N (Eq. 3.2): p(hue/saturation difference of two 4-neighbours | labels equal
  or different); the pairwise weight is the log-likelihood ratio, clipped at 0
- gradient G (Eq. 3.3): p((g_h, g_v) bin | label)
- temporal gradient M (Eq. 3.4): p(|g| bin | label now, label before)
- temporal labels T (Eq. 3.5): p(label now | the two labels before), a 2nd-order Markov chain
- residual motion R (beyond the thesis, for moving cameras): p(bin of the pixel's departure
  from the camera's motion | label), learned from each keyframe and a neighbouring frame
  (motion.py). The thesis filmed with a fixed camera in front of a plain background; on
  hand-held footage in a crowd, colour alone confuses the actor with the people behind
  them, and their motion tells them apart (DAVIS dance-twirl: IoU 0.62 -> 0.84)

M and T need consecutive segmented frames. Without any, they fall back to documented
persistence priors (a pixel keeps its label with probability `persistence`), so a chain
of frames is still temporally smoothed.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from pydantic import Field

from schemas.errors import InputError
from schemas.params import TaskParams
from schemas.task import task
from tasks.segment.features import FeatureParams, Features, features, rescale_image, rescale_mask
from tasks.segment.motion import MotionParams, frame_motion, residual_bins


class PriorParams(TaskParams):
    features: FeatureParams = FeatureParams()
    motion: MotionParams = MotionParams()
    laplace: float = Field(default=1.0, gt=0, description="pseudo-count added to every histogram bin")
    persistence: float = Field(default=0.95, gt=0.5, lt=1, description="fallback p(label unchanged) for M and T")
    bg_band: float = Field(
        default=0.3, ge=0,
        description=(
            "learn the background colour and gradient tables only within this fraction of the "
            "mask's height around the mask (0: the whole frame); the pixels near the actor are the ones a cut must tell apart"
        ),
    )
    scale: float = Field(
        default=1.0, gt=0, le=1,
        description="learn at this fraction of the frames' resolution (must match GraphCutParams.scale; the features are scale-dependent)",
    )
    consecutive: tuple[bool, ...] = Field(
        default=(), description="per training frame: does it directly follow the previous one (for M and T); empty: none does"
    )


@dataclass(frozen=True)
class Priors:
    """Energies (negative log-likelihoods), float32, label axis 0 = background, 1 = foreground:
    colour (2, C); grad (2, G2); gmag_temporal (2, 2, G) [now, before, bin];
    labels_temporal (2, 2, 2) [now, before, before-before]; pair_cut (D,) the cost of
    cutting between neighbours with difference bin d (>= 0); motion (2, R) residual-motion
    bins (all zeros when no neighbouring frames were given); counts: frames, pairs used; the
    resolution scale the tables were learned at."""

    colour: np.ndarray
    grad: np.ndarray
    gmag_temporal: np.ndarray
    labels_temporal: np.ndarray
    pair_cut: np.ndarray
    motion: np.ndarray
    frames: int
    pairs: int
    scale: float = 1.0


def _nll(counts: np.ndarray, laplace: float, axis: int = -1) -> np.ndarray:
    c = counts.astype(np.float64) + laplace
    return (-np.log(c / c.sum(axis=axis, keepdims=True))).astype(np.float32)


@task(version=2, libraries=("opencv-python-headless",))
def learn_priors(frames: list[np.ndarray], masks: list[np.ndarray], params: PriorParams,
                 neighbours: list[np.ndarray] | None = None) -> Priors:
    """Learn the tables from segmented `frames` (H, W, 3) uint8 and `masks` (H, W) bool;
    `params.consecutive[i]` says frame i directly follows frame i-1 (for M and T);
    `neighbours[i]`, the frame next to frame i in the video (H, W, 3) uint8, teaches the
    residual-motion table R (without them R is flat and has no effect)."""
    if not frames:
        raise InputError("learning the priors needs at least one segmented keyframe, got none")
    consecutive = params.consecutive or (False,) * len(frames)
    if len(frames) != len(masks) or len(consecutive) != len(frames):
        raise InputError(f"frames, masks and params.consecutive must have one entry each, got {len(frames)}, {len(masks)}, {len(consecutive)}")
    if neighbours is not None and len(neighbours) != len(frames):
        raise InputError(f"neighbours must have one frame per keyframe, got {len(neighbours)} for {len(frames)} keyframes")
    for i, (f, m) in enumerate(zip(frames, masks)):
        if m.shape != f.shape[:2] or m.dtype != bool:
            raise InputError(f"mask {i} must be (H, W) bool matching its frame {f.shape[:2]}, got {m.shape} {m.dtype}")
    if params.scale != 1.0:
        masks = [rescale_mask(m, params.scale) for m in masks]
        frames = [rescale_image(f, params.scale) for f in frames]
        neighbours = [rescale_image(f, params.scale) for f in neighbours] if neighbours is not None else None
    fp = params.features
    C = fp.hue_bins * fp.sat_bins * fp.val_bins
    G2, G, D = fp.grad_bins**2, fp.grad_bins, fp.diff_bins**2
    colour = np.zeros((2, C))
    grad = np.zeros((2, G2))
    pair = np.zeros((2, D))  # [same, different]
    gm = np.zeros((2, 2, G))
    tl = np.zeros((2, 2, 2))
    feats: list[Features] = []
    for i, (f, m) in enumerate(zip(frames, masks)):
        ft = features(f, fp)
        feats.append(ft)
        lab = m.astype(np.int64)
        near = np.ones_like(m)
        if params.bg_band > 0 and m.any():
            ys = np.nonzero(m.any(axis=1))[0]
            band = max(2.0, params.bg_band * float(ys[-1] - ys[0] + 1))
            near = cv2.distanceTransform((~m).astype(np.uint8), cv2.DIST_L2, 5) <= band
        for a in (0, 1):
            sel = (lab == a) & (near if a == 0 else True)
            colour[a] += np.bincount(ft.colour[sel], minlength=C)
            grad[a] += np.bincount(ft.grad[sel], minlength=G2)
        for d, same in ((ft.diff_right, lab[:, 1:] == lab[:, :-1]), (ft.diff_down, lab[1:] == lab[:-1])):
            pair[0] += np.bincount(d[same], minlength=D)
            pair[1] += np.bincount(d[~same], minlength=D)
    R = params.motion.bins
    motion = np.zeros((2, R))
    for i, (f, m) in enumerate(zip(frames, masks) if neighbours is not None else ()):
        if neighbours[i].shape != f.shape:
            raise InputError(f"neighbour of keyframe {i} must have the keyframe's shape {f.shape}, got {neighbours[i].shape}")
        rb = residual_bins(frame_motion(f, neighbours[i], m, params.motion).residual, params.motion)
        for a in (0, 1):
            motion[a] += np.bincount(rb[m == bool(a)], minlength=R)
    pairs = 0
    for i in range(1, len(frames)):
        if not consecutive[i]:
            continue
        now, before = masks[i].astype(np.int64), masks[i - 1].astype(np.int64)
        for a in (0, 1):
            for b in (0, 1):
                gm[a, b] += np.bincount(feats[i].gmag[(now == a) & (before == b)], minlength=G)
        if i >= 2 and consecutive[i - 1]:
            bb = masks[i - 2].astype(np.int64)
            np.add.at(tl, (now.ravel(), before.ravel(), bb.ravel()), 1)
        pairs += 1
    if pairs == 0:
        p = params.persistence
        gm_e = np.empty((2, 2, G), np.float32)
        for a in (0, 1):
            for b in (0, 1):
                gm_e[a, b] = -np.log(p if a == b else 1 - p)
        tl_e = np.empty((2, 2, 2), np.float32)
        for a in (0, 1):
            for b in (0, 1):
                tl_e[a, b] = -np.log(p if a == b else 1 - p)
    else:
        gm_e = _nll(gm, params.laplace, axis=2)  # -log p(|g| | label now, label before)
        if tl.sum() == 0:
            p = params.persistence
            tl_e = np.array([[[-np.log(p if a == b else 1 - p)] * 2 for b in (0, 1)] for a in (0, 1)], np.float32)
        else:
            tl_e = _nll(tl, params.laplace, axis=0)
    same, diff = _nll(pair[0], params.laplace), _nll(pair[1], params.laplace)
    # cutting costs -log p(d | different) - (-log p(d | same)): cheap where boundaries look like this
    pair_cut = np.maximum(0.0, diff - same).astype(np.float32)
    return Priors(
        colour=_nll(colour, params.laplace), grad=_nll(grad, params.laplace),
        gmag_temporal=gm_e, labels_temporal=tl_e.astype(np.float32), pair_cut=pair_cut,
        motion=_nll(motion, params.laplace) if neighbours is not None else np.zeros((2, R), np.float32),
        frames=len(frames), pairs=pairs, scale=params.scale,
    )
