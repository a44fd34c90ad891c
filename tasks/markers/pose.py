"""Regression targets, training and prediction of the marker method and of its baseline.

Targets (thesis §3.5): each of the body's 22 major joint rotations (root orientation
included) as XYZ Euler angles, each angle as (sin, cos), plus the root joint's location in
camera coordinates [m]: V = 22 * 6 + 3 = 135 (the thesis' skeleton had 20 joints, V = 123).

Baseline (thesis Fig. 3.9; Agarwal & Triggs 2006): the silhouette only — 100 points
sampled evenly along the outer contour, a log-polar Shape Context histogram per point
(5 x 12 bins, radius twice the mean distance between the points), a codebook of 100 words
and the same soft vote, regressed by the same RVM.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from pydantic import Field
from scipy.ndimage import gaussian_filter1d
from scipy.spatial.transform import Rotation

from schemas.errors import InputError
from schemas.params import TaskParams
from schemas.task import task
from tasks.body.joints import J, MAJOR_JOINTS
from tasks.camera import Camera
from tasks.markers.descriptors import (
    CodebookParams,
    Codebooks,
    DescriptorParams,
    fingerprint,
    FeatureContextParams,
    hog_cells,
    learn_codebook,
    marker_histograms,
    vote,
)
from tasks.markers.detect import Markers
from tasks.markers.pattern import Pattern
from tasks.markers.rvm import RvmModel, RvmParams, predict, train_rvm
from tasks.synth.frame import BodyFrame

V = 6 * J + 3


class TargetParams(TaskParams):
    frame: int = Field(ge=0)


@task(version=1)
def pose_target(body: BodyFrame, camera: Camera, params: TargetParams) -> np.ndarray:
    """(V,) float32: sin/cos of each joint's XYZ Euler angles, then the root location in the
    frame's camera coordinates [m]."""
    eul = Rotation.from_rotvec(body.rotvecs.astype(np.float64)).as_euler("xyz")
    sc = np.stack([np.sin(eul), np.cos(eul)], axis=-1).ravel()
    i = params.frame
    root = camera.R[i] @ body.joints[0].astype(np.float64) + camera.t[i]
    return np.concatenate([sc, root]).astype(np.float32)


def decode(y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(n, V) targets -> rotation vectors (n, J, 3) [rad] and root locations (n, 3) [m]."""
    y = np.atleast_2d(y)
    sc = y[:, : 6 * J].reshape(len(y), J, 3, 2)
    eul = np.arctan2(sc[..., 0], sc[..., 1])
    rot = Rotation.from_euler("xyz", eul.reshape(-1, 3)).as_rotvec().reshape(len(y), J, 3)
    return rot.astype(np.float32), y[:, 6 * J :].astype(np.float32)


def joint_errors_deg(pred: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(n, J) angle [°] of the rotation between predicted and true joint rotations."""
    a, _ = decode(pred)
    b, _ = decode(truth)
    ra = Rotation.from_rotvec(a.reshape(-1, 3).astype(np.float64))
    rb = Rotation.from_rotvec(b.reshape(-1, 3).astype(np.float64))
    return np.degrees((ra.inv() * rb).magnitude()).reshape(a.shape[:2])


@dataclass(frozen=True)
class FrameFeatures:
    """One frame's raw descriptor parts: `fc` (n_markers, C * 5 * 12) per-marker Feature
    Context histograms; `hog` (cells, 36) per-cell HOG histograms; `bbox` (4,) the silhouette
    box over the frame size; `valid`: a silhouette and at least one marker were found."""

    fc: np.ndarray
    hog: np.ndarray
    bbox: np.ndarray
    valid: bool


@task(version=1, libraries=("opencv-python-headless",))
def frame_features(frame: np.ndarray, mask: np.ndarray, markers: Markers, params: DescriptorParams) -> FrameFeatures:
    """Feature Context and HOG histograms of one frame (H, W, 3) uint8 with silhouette (H, W) bool."""
    H, W = mask.shape
    valid = bool(mask.any()) and len(markers.xy) > 0
    return FrameFeatures(
        fc=marker_histograms(markers, params.fc),
        hog=hog_cells(frame, mask, params.hog),
        bbox=(markers.bbox / np.array([W, H, W, H], np.float32)).astype(np.float32),
        valid=valid,
    )


class CodebooksParams(TaskParams):
    fc: CodebookParams = CodebookParams(size=200)
    hog: CodebookParams = CodebookParams(size=100)


@task(version=1)
def learn_codebooks(features: list[FrameFeatures], params: CodebooksParams, pattern: Pattern | None = None) -> Codebooks:
    """The N = 200 Feature Context and M = 100 HOG codewords of the training frames, marked
    with the suit's `pattern` (its fingerprint) when given."""
    use = [f for f in features if f.valid]
    return Codebooks(fc=learn_codebook([f.fc for f in use], params.fc), hog=learn_codebook([f.hog for f in use], params.hog),
                     pattern=fingerprint(pattern) if pattern is not None else "")


@task(version=1)
def pose_descriptor(features: FrameFeatures, codebooks: Codebooks, params: DescriptorParams,
                    pattern: Pattern | None = None, silhouette: np.ndarray | None = None) -> np.ndarray:
    """x = [H_FC (N), H_HOG (hog_bands * M), bbox (4), H_SC (len(silhouette)) if
    params.silhouette] float32 (thesis layout: U = N + M + 4 = 304); all zeros for an invalid
    frame. `silhouette`: the frame's `shape_descriptor`. Given the suit's `pattern`, codebooks
    learned on another pattern are refused (same sizes, but every code would sit elsewhere on
    the body)."""
    N, M = len(codebooks.fc), len(codebooks.hog)
    if pattern is not None and codebooks.pattern and fingerprint(pattern) != codebooks.pattern:
        raise InputError(f"the codebooks were learned on marker pattern {codebooks.pattern}, this sequence's suit has pattern "
                         f"{fingerprint(pattern)}: train on a sequence filmed in this suit")
    if features.fc.shape[1] != codebooks.fc.shape[1]:
        raise InputError(f"the frame's Feature Context has {features.fc.shape[1]} bins, the codebook {codebooks.fc.shape[1]} "
                         "(a model trained on another pattern or descriptor layout)")
    if params.silhouette and silhouette is None:
        raise InputError("params.silhouette asks for the frame's Shape Context histogram; none was given")
    B = params.hog_bands
    sc = np.asarray(silhouette, np.float32) if params.silhouette else np.zeros(0, np.float32)
    x = np.zeros(N + B * M + 4 + len(sc), np.float32)
    if not features.valid:
        return x
    x[:N] = vote(features.fc, codebooks.fc, params.votes)
    G = params.hog.grid
    if len(features.hog) != G * G:
        raise InputError(f"the frame has {len(features.hog)} HOG cells, params.hog.grid = {G} asks for {G * G}")
    band = np.arange(G * G) // G * B // G  # the band of each cell's grid row
    for b in range(B):
        x[N + b * M : N + (b + 1) * M] = vote(features.hog[band == b], codebooks.hog, params.votes) / B
    x[N + B * M : N + B * M + 4] = features.bbox
    x[N + B * M + 4 :] = sc
    return x


class ShapeContextParams(TaskParams):
    points: int = Field(default=100, ge=8, description="contour samples (Agarwal & Triggs: 100)")
    radial_bins: int = 5
    angular_bins: int = 12
    radius: float = Field(default=2.0, gt=0, description="histogram radius in mean inter-point distances")


@task(version=1, libraries=("opencv-python-headless",))
def shape_context(mask: np.ndarray, params: ShapeContextParams) -> np.ndarray:
    """(points, radial * angular) float32 Shape Context histograms of the silhouette's outer
    contour; (0, radial * angular) for an empty silhouette."""
    D = params.radial_bins * params.angular_bins
    cs, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not cs:
        return np.zeros((0, D), np.float32)
    c = max(cs, key=cv2.contourArea)[:, 0].astype(np.float64)
    if len(c) < 3:
        return np.zeros((0, D), np.float32)
    seg = np.linalg.norm(np.diff(np.vstack([c, c[:1]]), axis=0), axis=1)
    s = np.concatenate([[0], np.cumsum(seg)])
    at = np.linspace(0, s[-1], params.points, endpoint=False)
    closed = np.vstack([c, c[:1]])
    pts = np.stack([np.interp(at, s, closed[:, 0]), np.interp(at, s, closed[:, 1])], axis=1)
    d = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    R = params.radius * float(d[np.triu_indices(len(pts), 1)].mean())
    mk = Markers(pts.astype(np.float32), np.zeros(len(pts), np.int8), np.ones(len(pts), np.float32), R, np.zeros(4, np.float32))
    fc = FeatureContextParams(radius_frac=1.0, radial_bins=params.radial_bins, angular_bins=params.angular_bins, classes=1)
    return marker_histograms(mk, fc)


@task(version=1)
def learn_shape_codebook(histograms: list[np.ndarray], params: CodebookParams) -> np.ndarray:
    return learn_codebook(histograms, params)


class VoteParams(TaskParams):
    votes: int = Field(default=5, ge=1)


@task(version=1)
def shape_descriptor(histograms: np.ndarray, codebook: np.ndarray, params: VoteParams) -> np.ndarray:
    """(M,) float32 soft-vote histogram of one silhouette's Shape Contexts (zeros if empty)."""
    return vote(histograms, codebook, params.votes)


@task(version=1)
def train_regressor(descriptors: list[np.ndarray], targets: list[np.ndarray], params: RvmParams) -> RvmModel:
    """An RVM from per-frame descriptors (U,) and targets (V,); frames whose descriptor is all
    zeros (no silhouette or no markers) are left out."""
    x = np.stack(descriptors)
    y = np.stack(targets)
    ok = np.abs(x).sum(axis=1) > 0
    if ok.sum() < 3:
        raise InputError(f"only {int(ok.sum())} of {len(x)} training frames have a descriptor (markers and a silhouette)")
    return train_rvm(x[ok], y[ok], params)


class PredictParams(TaskParams):
    smooth_frames: float = Field(default=1.0, ge=0, description="temporal Gaussian filter sigma over video frames (0: off)")


@dataclass(frozen=True)
class Prediction:
    """y (n, V) float32 per frame (interpolated across frames without a pose); valid (n,) bool:
    the frame had a descriptor ("no pose" frames are False)."""

    y: np.ndarray
    valid: np.ndarray


@task(version=1)
def predict_poses(model: RvmModel, descriptors: list[np.ndarray], params: PredictParams) -> Prediction:
    """Regress every frame; frames without a descriptor are flagged and filled by linear
    interpolation of their neighbours' (sin, cos) targets; optional temporal smoothing."""
    x = np.stack(descriptors)
    valid = np.abs(x).sum(axis=1) > 0
    y = np.zeros((len(x), model.weights.shape[1]), np.float32)
    if not valid.any():
        return Prediction(y=y, valid=valid)
    y[valid] = predict(model, x[valid])
    idx = np.arange(len(x))
    for v in range(y.shape[1]):
        y[~valid, v] = np.interp(idx[~valid], idx[valid], y[valid, v])
    if params.smooth_frames > 0 and len(x) > 1:
        y = gaussian_filter1d(y, params.smooth_frames, axis=0, mode="nearest").astype(np.float32)
    return Prediction(y=y, valid=valid)


LIMBS = ("lowerarm01.L", "lowerarm01.R", "wrist.L", "wrist.R", "lowerleg01.L", "lowerleg01.R", "foot.L", "foot.R")
__all__ = ["LIMBS", "MAJOR_JOINTS", "V"]
