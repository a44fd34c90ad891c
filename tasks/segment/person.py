"""A learned person prior for the graph cut (beyond the thesis).

The thesis segments from colour, gradient and temporal statistics learned on keyframes; in
front of a plain backdrop that suffices. In a furnished room the actor's colours recur in the
background, and the cut takes in whatever matches them: on the `taiji` clip a white poster
by the actor's head and the dark furniture behind the trousers, so that the body fit swelled
to cover them. BlazePose's segmentation head (MediaPipe, the same model that finds the body
keypoints, inside the installed wheel) gives every pixel a probability p of being the
person's. The cut adds σ_p (-log p) to a pixel's foreground energy and σ_p (-log(1 - p)) to
its background one (p clipped to [floor, 1 - floor], so the learned tables can still
overrule it: fast limbs blur out of the network's mask), and GrabCut keyframes start with the
rectangle's pixels outside the person as probable background.
"""

from __future__ import annotations

import numpy as np
from pydantic import Field

from schemas.errors import InputError
from schemas.params import TaskParams
from schemas.task import task
from tasks.body.detector import PoseDetector


class PersonParams(TaskParams):
    frame: int = Field(ge=0)


@task(version=1, libraries=("mediapipe",))
def person_prior(frame: np.ndarray, detector: PoseDetector, params: PersonParams) -> np.ndarray:
    """(H, W) uint8: the probability that each pixel of `frame` (H, W, 3) uint8 RGB shows the
    person, x 255 and rounded (the same bytes for the same frame); all 0 where no person was
    found."""
    im = np.asarray(frame)
    if im.ndim != 3 or im.shape[2] != 3 or im.dtype != np.uint8:
        raise InputError(f"frame {params.frame}: the person prior needs an (H, W, 3) uint8 RGB image, got {im.shape} {im.dtype}")
    return np.round(detector.person(im) * 255.0).astype(np.uint8)


def person_energies(person: np.ndarray, floor: float) -> tuple[np.ndarray, np.ndarray]:
    """(E_bg, E_fg) (H, W) float32 [nats]: -log(1 - p) and -log p of the prior `person` (H, W)
    uint8 (p x 255), p clipped to [floor, 1 - floor]."""
    p = np.clip(person.astype(np.float32) / 255.0, floor, 1.0 - floor)
    return -np.log1p(-p), -np.log(p)


__all__ = ["PersonParams", "person_energies", "person_prior"]
