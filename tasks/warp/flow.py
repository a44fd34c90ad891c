"""Dense optical flow of the source video around the actor.

Method: OpenCV's DIS flow (Kroeger et al. 2016, preset MEDIUM plus variational refinement) on
grey frames scaled by `scale`, forward (t-1 -> t) and backward (t -> t-1), inside the union of
both frames' actor boxes (padded). DIS is dense, robust to the large displacements of fast
limbs (coarse-to-fine patch search) and ~0.1 s per 1080p pair at half size; it is not
long-range by itself: tasks/warp/track.py accumulates it frame by frame along trajectories
and drops a trajectory the first time the forward-backward check fails, which is what keeps
the accumulated positions accurate over tens of frames.

Positions are continuous pixel coordinates of the full-size frame, pixel (0, 0)'s centre at
(0.5, 0.5), as in tasks/render/embree.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import Field

from schemas.errors import InputError
from schemas.params import TaskParams
from schemas.task import task

__all__ = ["FlowPair", "FlowParams", "actor_box", "pair_flow", "sample"]


@dataclass(frozen=True)
class FlowPair:
    """Flow between the frames `previous` and `frame` (t; the one before it in the sequence)
    inside `box` = (x0, y0, x1, y1) [full-size px].

    forward (h, w, 2) float16: displacement [full-size px] from each pixel of the previous
    frame to frame t; backward (h, w, 2) float16: from each pixel of frame t to the previous. The grids
    are the box at `scale` (h = round((y1 - y0) * scale), ...): grid cell (i, j) is centred at
    full-size position (x0 + (j + 0.5) / scale, y0 + (i + 0.5) / scale). frame: t."""

    box: tuple[int, int, int, int]
    scale: float
    forward: np.ndarray
    backward: np.ndarray
    frame: int
    previous: int


class FlowParams(TaskParams):
    frame: int = Field(ge=1, description="t: the flow runs between the previous frame and t")
    previous: int = Field(ge=0, description="the frame before t in the sequence")
    scale: float = Field(default=0.5, gt=0, le=1, description="flow is computed at this fraction of the frame size")
    pad: int = Field(default=64, ge=0, description="pixels around the actor's boxes [full-size px]")
    preset: str = Field(default="medium", pattern="^(ultrafast|fast|medium)$", description="DIS preset")


def actor_box(masks: list[np.ndarray], pad: int) -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1): the padded bounding box of every mask's pixels (the whole frame if empty)."""
    H, W = masks[0].shape
    ys, xs = [], []
    for m in masks:
        y, x = np.nonzero(m)
        ys.append(y)
        xs.append(x)
    y, x = np.concatenate(ys), np.concatenate(xs)
    if not y.size:
        return 0, 0, W, H
    return (max(0, int(x.min()) - pad), max(0, int(y.min()) - pad), min(W, int(x.max()) + 1 + pad), min(H, int(y.max()) + 1 + pad))


def _grey(rgb: np.ndarray, box: tuple[int, int, int, int], size: tuple[int, int]) -> np.ndarray:
    import cv2

    x0, y0, x1, y1 = box
    g = cv2.cvtColor(np.ascontiguousarray(rgb[y0:y1, x0:x1]), cv2.COLOR_RGB2GRAY)
    return cv2.resize(g, size, interpolation=cv2.INTER_AREA)


@task(version=1, libraries=("opencv-python-headless",))
def pair_flow(before: np.ndarray, after: np.ndarray, mask_before: np.ndarray, mask_after: np.ndarray,
              params: FlowParams) -> FlowPair:
    """Forward and backward DIS flow between the previous frame (`before`, (H, W, 3) uint8) and frame t
    (`after`) around the actor (masks (H, W) bool of both frames)."""
    import cv2

    for name, a in (("before", before), ("after", after)):
        if a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.uint8:
            raise InputError(f"pair_flow: frame {name!r} must be (H, W, 3) uint8, got {a.shape} {a.dtype}")
    if before.shape != after.shape:
        raise InputError(f"pair_flow: frames {params.previous} and {params.frame} differ in size: {before.shape} vs {after.shape}")
    for name, m in (("mask_before", mask_before), ("mask_after", mask_after)):
        if m.shape != before.shape[:2]:
            raise InputError(f"pair_flow: {name} is {m.shape}, the frame {before.shape[:2]}")
    box = actor_box([mask_before, mask_after], params.pad)
    x0, y0, x1, y1 = box
    size = (max(8, round((x1 - x0) * params.scale)), max(8, round((y1 - y0) * params.scale)))
    a, b = _grey(before, box, size), _grey(after, box, size)
    preset = {"ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST, "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
              "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM}[params.preset]
    dis = cv2.DISOpticalFlow_create(preset)
    fw = dis.calc(a, b, None)
    bw = dis.calc(b, a, None)
    # grid units -> full-size pixels (the box may not scale exactly by `scale`)
    k = np.array([(x1 - x0) / size[0], (y1 - y0) / size[1]], np.float32)
    return FlowPair(box=box, scale=float(params.scale), forward=(fw * k).astype(np.float16),
                    backward=(bw * k).astype(np.float16), frame=params.frame, previous=params.previous)


def sample(field: np.ndarray, box: tuple[int, int, int, int], points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear values of a box grid `field` (h, w, C) at full-size positions `points` (N, 2):
    values (N, C) float32 and (N,) bool inside the grid."""
    import cv2

    x0, y0, x1, y1 = box
    h, w = field.shape[:2]
    p = np.asarray(points, np.float32)
    gx = (p[:, 0] - x0) * (w / (x1 - x0)) - 0.5
    gy = (p[:, 1] - y0) * (h / (y1 - y0)) - 0.5
    inside = (gx >= -0.5) & (gx <= w - 0.5) & (gy >= -0.5) & (gy <= h - 0.5)
    f = np.ascontiguousarray(field, np.float32)
    n = len(p)
    rows = max(1, -(-n // 1024))  # remap maps are limited to 32767 per side
    mx = np.zeros(rows * 1024, np.float32)
    my = np.zeros(rows * 1024, np.float32)
    mx[:n], my[:n] = gx, gy
    out = cv2.remap(f, mx.reshape(rows, 1024), my.reshape(rows, 1024), cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(rows * 1024, -1)[:n], inside
