"""Video and image-folder decoding with OpenCV (FFmpeg backend for video)."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np
from pydantic import Field

from schemas.errors import InputError
from schemas.params import NoParams, TaskParams
from schemas.task import task

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class VideoInfo:
    """What a decode of the whole file found: `frame_count` frames really decoded (not the
    container's estimate), `width` x `height` pixels, `fps` as the container states it."""

    frame_count: int
    width: int
    height: int
    fps: float
    codec: str


def _open(video: str) -> cv2.VideoCapture:
    cap = cv2.VideoCapture(video)
    if not cap.isOpened():
        raise InputError(
            f"video {video}: OpenCV could not open it (no backend among "
            f"{[cv2.videoio_registry.getBackendName(b) for b in cv2.videoio_registry.getBackends()]} "
            "reads this file; is it a video, and complete?)"
        )
    return cap


def _fourcc(cap: cv2.VideoCapture) -> str:
    code = int(cap.get(cv2.CAP_PROP_FOURCC))
    text = "".join(chr((code >> (8 * i)) & 0xFF) for i in range(4))
    return text if text.isprintable() and text.strip() else str(code)


@task(version=1, libraries=("opencv-python-headless",))
def probe_video(video: str, params: NoParams) -> VideoInfo:
    """Count the decodable frames of `video` and read its size and frame rate."""
    cap = _open(video)
    try:
        reported = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        ok, first = cap.read()
        if not ok or first is None:
            raise InputError(
                f"video {video}: OpenCV opened it ({cap.getBackendName()}, codec {_fourcc(cap)}) "
                f"but decoded no frame (container reports {reported} frames)"
            )
        n = 1
        while cap.grab():
            n += 1
        if n != reported:
            log.info("video %s: container reports %d frames, %d decode", video, reported, n)
        return VideoInfo(
            frame_count=n,
            width=int(first.shape[1]),
            height=int(first.shape[0]),
            fps=float(cap.get(cv2.CAP_PROP_FPS) or 0.0),
            codec=_fourcc(cap),
        )
    finally:
        cap.release()


class DecodeParams(TaskParams):
    """Which source frames (0-based, increasing) one decode node reads."""

    frames: tuple[int, ...] = Field(min_length=1)
    width: int = Field(gt=0)
    height: int = Field(gt=0)


def _to_rgb(img: np.ndarray, what: str) -> np.ndarray:
    """(H, W), (H, W, 3) or (H, W, 4) in OpenCV's BGR(A), 8 or 16 bit -> (H, W, 3) uint8 RGB."""
    if img.dtype == np.uint16:
        img = ((img.astype(np.uint32) + 128) // 257).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise InputError(f"{what}: expected 8- or 16-bit pixels, got {img.dtype}")
    if img.ndim == 2:
        return np.ascontiguousarray(np.repeat(img[:, :, None], 3, axis=2))
    if img.ndim == 3 and img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    if img.ndim == 3 and img.shape[2] == 3:
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    raise InputError(f"{what}: expected 1, 3 or 4 channels, got shape {img.shape}")


@task(version=1, libraries=("opencv-python-headless",))
def decode_video_frames(video: str, params: DecodeParams) -> list[np.ndarray]:
    """Decode `params.frames` of `video`: one `(H, W, 3) uint8` RGB array per frame.

    Decodes sequentially from the first requested frame (one seek, then reads), so the
    frames are the same whatever chunking the flow chose.
    """
    frames = list(params.frames)
    if frames != sorted(set(frames)) or frames[0] < 0:
        raise InputError(f"params.frames must be increasing and non-negative, got {frames[:8]}...")
    cap = _open(video)
    out: list[np.ndarray] = []
    try:
        pos = 0
        if frames[0] > 0:
            cap.set(cv2.CAP_PROP_POS_FRAMES, frames[0])
            pos = int(round(cap.get(cv2.CAP_PROP_POS_FRAMES)))
            if pos != frames[0]:  # backend could not seek exactly: decode from the start
                cap.release()
                cap = _open(video)
                pos = 0
        wanted = iter(frames)
        target = next(wanted)
        while True:
            if pos < target:
                if not cap.grab():
                    break
                pos += 1
                continue
            ok, img = cap.read()
            if not ok or img is None:
                break
            pos += 1
            rgb = _to_rgb(img, f"video {video} frame {target}")
            if rgb.shape[:2] != (params.height, params.width):
                raise InputError(
                    f"video {video} frame {target}: expected {params.width}x{params.height}, "
                    f"got {rgb.shape[1]}x{rgb.shape[0]} (the frame size changes mid-stream)"
                )
            out.append(rgb)
            target = next(wanted, None)
            if target is None:
                break
    finally:
        cap.release()
    if len(out) != len(frames):
        raise InputError(
            f"video {video}: frame {frames[len(out)]} could not be decoded "
            f"(got {len(out)} of {len(frames)} requested frames)"
        )
    return out


@dataclass(frozen=True)
class ImageInfo:
    width: int
    height: int


def _imread(image: str) -> np.ndarray:
    img = cv2.imread(image, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"image {image}: OpenCV could not read it (missing, unreadable or not an image)")
    return img


@task(version=1, libraries=("opencv-python-headless",))
def probe_image(image: str, params: NoParams) -> ImageInfo:
    """Size of the first frame of an image folder."""
    rgb = _to_rgb(_imread(image), f"image {image}")
    return ImageInfo(width=int(rgb.shape[1]), height=int(rgb.shape[0]))


class ReadImageParams(TaskParams):
    width: int = Field(gt=0)
    height: int = Field(gt=0)


@task(version=1, libraries=("opencv-python-headless",))
def read_image(image: str, params: ReadImageParams) -> np.ndarray:
    """One frame file -> `(H, W, 3) uint8` RGB; every frame of a folder must share one size."""
    rgb = _to_rgb(_imread(image), f"image {image}")
    if rgb.shape[:2] != (params.height, params.width):
        raise InputError(
            f"image {image}: expected {params.width}x{params.height} like the first frame, "
            f"got {rgb.shape[1]}x{rgb.shape[0]}"
        )
    return rgb
