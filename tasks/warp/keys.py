"""Fit keyframes: the frames the motion correction starts its trajectories from (thesis
§6.2.2: "a manually selected ideal cloth fit", ten or fewer per sequence).

The user's `fit_keyframes` edits are used as given. Without any, one keyframe per window of
`every` frames is chosen where the body model's silhouette agrees best with the actor's
(IoU inside their joint bounding box): where the garment, carried by the body, sits best.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, Field

from schemas.errors import InputError
from schemas.params import TaskParams
from schemas.task import task
from tasks.metrics.core import mask_iou

__all__ = ["AgreementParams", "KeyframeChoice", "KeyframeParams", "choose_keyframes", "silhouette_agreement"]


class AgreementParams(TaskParams):
    frame: int = Field(ge=0)


@task(version=1)
def silhouette_agreement(body_mask: np.ndarray, mask: np.ndarray, params: AgreementParams) -> float:
    """IoU of the body model's silhouette and the actor's ((H, W) bool each) at one frame."""
    if body_mask.shape != mask.shape:
        raise InputError(f"frame {params.frame}: the body silhouette is {body_mask.shape}, the actor mask {mask.shape}")
    if not (body_mask.any() or mask.any()):
        return 0.0  # nothing to agree on: never a keyframe
    return mask_iou(body_mask, mask)


class KeyframeParams(TaskParams):
    frames: tuple[int, ...] = Field(description="the sequence's frames, in order")
    every: int = Field(default=30, ge=1, description="one automatic keyframe per this many frames")
    user: tuple[int, ...] = Field(default=(), description="the user's fit keyframes (used as given when any)")


class KeyframeChoice(BaseModel):
    frames: tuple[int, ...]
    automatic: bool
    scores: tuple[float, ...] = ()


@task(version=1)
def choose_keyframes(scores: list[float], params: KeyframeParams) -> KeyframeChoice:
    """The fit keyframes (scores: one silhouette agreement per frame of params.frames)."""
    frames = list(params.frames)
    if params.user:
        missing = sorted(set(params.user) - set(frames))
        if missing:
            raise InputError(f"fit keyframe(s) {missing}: not frames of the sequence ({frames[0]}..{frames[-1]})")
        return KeyframeChoice(frames=tuple(sorted(params.user)), automatic=False)
    if len(scores) != len(frames):
        raise InputError(f"choose_keyframes: {len(scores)} scores for {len(frames)} frames")
    s = np.asarray(scores, np.float64)
    n = len(frames)
    windows = max(1, int(round(n / params.every)))
    bounds = np.linspace(0, n, windows + 1).round().astype(int)
    chosen, got = [], []
    for a, b in zip(bounds[:-1], bounds[1:]):
        if b <= a:
            continue
        idx = np.arange(a, b)
        centre = (a + b - 1) / 2
        # best agreement; among near-ties (within 0.002) the frame nearest the window's centre
        good = idx[s[idx] >= s[idx].max() - 0.002]
        j = int(good[np.argmin(np.abs(good - centre))])
        chosen.append(frames[j])
        got.append(round(float(s[j]), 5))
    return KeyframeChoice(frames=tuple(chosen), automatic=True, scores=tuple(got))
