"""A contact sheet: a grid of thumbnails with frame numbers, to see a sequence at a glance."""

from __future__ import annotations

import cv2
import numpy as np
from pydantic import Field

from schemas.errors import InputError
from schemas.params import TaskParams
from schemas.task import task


class ContactSheetParams(TaskParams):
    labels: tuple[int, ...] = Field(description="frame number printed on each thumbnail")
    columns: int = Field(default=4, ge=1)
    tile_width: int = Field(default=320, ge=16)


def sample_frames(frames: list[int], count: int = 12) -> list[int]:
    """Up to `count` frames evenly spread over `frames`, first and last included."""
    if len(frames) <= count:
        return list(frames)
    idx = np.linspace(0, len(frames) - 1, count).round().astype(int)
    return [frames[i] for i in sorted(set(idx.tolist()))]


@task(version=1, libraries=("opencv-python-headless",))
def contact_sheet(frames: list[np.ndarray], params: ContactSheetParams) -> np.ndarray:
    """`frames`: same-sized `(H, W, 3) uint8` RGB -> one `(rows*h, columns*w, 3) uint8` RGB sheet."""
    if not frames:
        raise InputError("contact_sheet needs at least one frame, got none")
    if len(params.labels) != len(frames):
        raise InputError(f"params.labels has {len(params.labels)} entries for {len(frames)} frames")
    h0, w0 = frames[0].shape[:2]
    for i, f in enumerate(frames):
        if f.shape != (h0, w0, 3) or f.dtype != np.uint8:
            raise InputError(f"frames[{i}] must be ({h0}, {w0}, 3) uint8 like frames[0], got {f.shape} {f.dtype}")
    tw = params.tile_width
    th = max(1, round(h0 * tw / w0))
    cols = min(params.columns, len(frames))
    rows = -(-len(frames) // cols)
    sheet = np.full((rows * th, cols * tw, 3), 24, np.uint8)
    scale = max(0.4, tw / 640)
    for i, (f, label) in enumerate(zip(frames, params.labels)):
        tile = cv2.resize(f, (tw, th), interpolation=cv2.INTER_AREA)
        text = f"{label}"
        org = (6, th - 8)
        cv2.putText(tile, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(tile, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)
        r, c = divmod(i, cols)
        sheet[r * th:(r + 1) * th, c * tw:(c + 1) * tw] = tile
    return sheet
