"""Writing what people watch: H.264 previews (browser-playable) and PNGs."""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable
from pathlib import Path

import cv2
import numpy as np

from schemas.errors import ReclotheError
from store.hashing import hash_struct


def write_png(path: Path, rgb: np.ndarray) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR)):
        raise ReclotheError(f"could not write {path}")
    return path


def write_mp4(path: Path, frame_digests: list[str], load: Callable[[str], np.ndarray], fps: float,
              progress: Callable[[int], None] | None = None) -> Path:
    """Encode frames (H, W, 3) uint8 RGB as H.264 yuv420p MP4 (plays in browsers).

    Skipped when `path` already holds exactly these frames (a sidecar JSON records their
    digests), so a cached re-run does not re-encode.
    """
    import imageio_ffmpeg

    stamp = path.with_suffix(path.suffix + ".json")
    fingerprint = hash_struct("mp4", frame_digests, fps)
    if path.exists() and stamp.exists():
        try:
            if json.loads(stamp.read_text()).get("fingerprint") == fingerprint:
                return path
        except ValueError:
            pass
    path.parent.mkdir(parents=True, exist_ok=True)
    first = load(frame_digests[0])
    h, w = first.shape[:2]
    tmp = path.with_name(path.stem + ".part.mp4")
    writer = imageio_ffmpeg.write_frames(
        str(tmp), (w + w % 2, h + h % 2), fps=max(fps, 1.0), codec="libx264", pix_fmt_in="rgb24", pix_fmt_out="yuv420p",
        quality=None, bitrate=None, macro_block_size=2,
        output_params=["-crf", "20", "-preset", "veryfast", "-movflags", "+faststart"],
    )
    writer.send(None)
    frames: Iterable[np.ndarray] = (first if i == 0 else load(d) for i, d in enumerate(frame_digests))
    for i, f in enumerate(frames):
        if f.shape[:2] != (h, w):
            raise ReclotheError(f"frame {i} is {f.shape[1]}x{f.shape[0]}, the video is {w}x{h}")
        if h % 2 or w % 2:
            f = np.pad(f, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge")
        writer.send(np.ascontiguousarray(f).tobytes())
        if progress:
            progress(i)
    writer.close()
    tmp.replace(path)
    stamp.write_text(json.dumps({"fingerprint": fingerprint, "frames": len(frame_digests), "fps": fps}))
    return path
