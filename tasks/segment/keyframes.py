"""Keyframe masks: the user's input to the segmentation, from a PNG or from GrabCut."""

from __future__ import annotations

import cv2
import numpy as np
from pydantic import Field

from schemas.edits import MaskKeyframe
from schemas.errors import InputError
from schemas.params import TaskParams
from schemas.task import task

HOW = "give one with `reclothe edit mask SEQ --frame N --rect x,y,w,h` or a PNG under mask_keyframes in the edits file"


def _read_mask_png(path: str, shape: tuple[int, int], frame: int) -> np.ndarray:
    m = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if m is None:
        raise InputError(f"keyframe {frame}: cannot read the mask PNG {path}")
    if m.ndim == 3:
        m = m.max(axis=2)
    if m.shape != shape:
        raise InputError(f"keyframe {frame}: mask {path} is {m.shape[1]}x{m.shape[0]}, the frame is {shape[1]}x{shape[0]}")
    return m > 0


class KeyframeParams(TaskParams):
    frame: int = Field(ge=0)
    grabcut_iterations: int = Field(default=5, ge=1)
    person_start: float = Field(default=0.5, gt=0, lt=1, description=(
        "with a person prior: the pixels at or above this probability are the person's"))
    person_band: float = Field(default=0.03, gt=0, lt=0.5, description=(
        "with a person prior: GrabCut decides only the band this fraction of the rectangle's height either side of "
        "the person's outline; inside it is foreground, outside background"))


@task(version=1, libraries=("opencv-python-headless",))
def keyframe_mask(frame: np.ndarray, edit: MaskKeyframe, params: KeyframeParams,
                  mask: str | None = None, fg: str | None = None, bg: str | None = None,
                  person: np.ndarray | None = None) -> np.ndarray:
    """The (H, W) bool keyframe mask of `frame` (H, W, 3) uint8: the PNG `mask` if the edit
    names one, else GrabCut from the edit's rectangle and the optional scribble PNGs `fg`/`bg`
    (nonzero pixels are certain foreground / background). `person`: the frame's person prior
    (H, W) uint8 (tasks/segment/person.py), or None: GrabCut then decides only a band around
    the person's outline inside the rectangle (`person_band`); the scribbles still win."""
    H, W = frame.shape[:2]
    k = params.frame
    if mask is not None:
        out = _read_mask_png(mask, (H, W), k)
    else:
        if edit.rect is None:
            raise InputError(f"keyframe {k}: needs a mask PNG or a rectangle; {HOW}")
        x, y, w, h = edit.rect
        if x + w > W or y + h > H:
            raise InputError(f"keyframe {k}: rect {edit.rect} reaches outside the {W}x{H} frame")
        gc = np.full((H, W), cv2.GC_BGD, np.uint8)
        gc[y:y + h, x:x + w] = cv2.GC_PR_FGD
        if person is not None:
            if person.shape != (H, W) or person.dtype != np.uint8:
                raise InputError(f"keyframe {k}: the person prior must be ({H}, {W}) uint8 like the frame, got {person.shape} {person.dtype}")
            inside = np.zeros((H, W), bool)
            inside[y:y + h, x:x + w] = True
            sure = inside & (person >= params.person_start * 255)
            if sure.any():  # a prior that found no one leaves the rectangle as it is
                # GrabCut decides the band around the person's outline; farther in is the actor,
                # farther out is not (the rectangle's colours alone took in the room behind them)
                band = max(2, round(params.person_band * h))
                disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * band + 1, 2 * band + 1))
                near = cv2.dilate(sure.astype(np.uint8), disc) > 0
                core = cv2.erode(sure.astype(np.uint8), disc) > 0
                gc[inside & ~near] = cv2.GC_BGD
                gc[inside & near & ~sure] = cv2.GC_PR_BGD
                gc[core] = cv2.GC_FGD
        if fg is not None:
            gc[_read_mask_png(fg, (H, W), k)] = cv2.GC_FGD
        if bg is not None:
            gc[_read_mask_png(bg, (H, W), k)] = cv2.GC_BGD
        bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
        cv2.setRNGSeed(0)  # GrabCut's GMM initialisation is random
        cv2.grabCut(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR), gc, (x, y, w, h), bgd, fgd, params.grabcut_iterations,
                    cv2.GC_INIT_WITH_MASK)
        out = (gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD)
    if not out.any():
        raise InputError(f"keyframe {k}: the mask is empty; {HOW}")
    return out


class ReadMaskParams(TaskParams):
    width: int = Field(gt=0)
    height: int = Field(gt=0)
    frame: int = Field(ge=0)


@task(version=1, libraries=("opencv-python-headless",))
def read_mask(mask: str, params: ReadMaskParams) -> np.ndarray:
    """A ground-truth mask PNG (nonzero = actor) -> (H, W) bool, checked against the frame size."""
    return _read_mask_png(mask, (params.height, params.width), params.frame)
