"""Writing what people watch: H.264 previews (browser-playable) and PNGs."""

from __future__ import annotations

import json
from collections.abc import Callable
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
    return write_mp4s([(path, frame_digests, load)], fps, progress)[0]


def write_mp4s(videos: list[tuple[Path, list[str], Callable[[str], np.ndarray]]], fps: float,
               progress: Callable[[int], None] | None = None) -> list[Path]:
    """`write_mp4` for several videos of as many frames at once, frame i of each loaded and
    sent before frame i + 1 of any: loaders that share a decoded frame (a cache over the same
    composite) then decode it once. Each video is skipped when it already holds its frames."""
    import imageio_ffmpeg

    todo = []
    for path, digests, load in videos:
        stamp = path.with_suffix(path.suffix + ".json")
        fingerprint = hash_struct("mp4", digests, fps)
        if path.exists() and stamp.exists():
            try:
                if json.loads(stamp.read_text()).get("fingerprint") == fingerprint:
                    continue
            except ValueError:
                pass
        todo.append((path, digests, load, stamp, fingerprint))
    if len({len(d) for _, d, *_ in todo}) > 1:
        raise ReclotheError(f"write_mp4s: the videos have {sorted({len(d) for _, d, *_ in todo})} frames, expected the same count")
    open_ = []
    try:
        for path, digests, load, stamp, fingerprint in todo:
            path.parent.mkdir(parents=True, exist_ok=True)
            first = load(digests[0])
            h, w = first.shape[:2]
            tmp = path.with_name(path.stem + ".part.mp4")
            writer = imageio_ffmpeg.write_frames(
                str(tmp), (w + w % 2, h + h % 2), fps=max(fps, 1.0), codec="libx264", pix_fmt_in="rgb24", pix_fmt_out="yuv420p",
                quality=None, bitrate=None, macro_block_size=2,
                output_params=["-crf", "20", "-preset", "veryfast", "-movflags", "+faststart"],
            )
            writer.send(None)
            open_.append((path, digests, load, stamp, fingerprint, tmp, writer, first, (h, w)))
        for i in range(len(todo[0][1]) if todo else 0):
            for path, digests, load, _stamp, _fp, _tmp, writer, first, (h, w) in open_:
                f = first if i == 0 else load(digests[i])
                if f.shape[:2] != (h, w):
                    raise ReclotheError(f"{path.name}: frame {i} is {f.shape[1]}x{f.shape[0]}, the video is {w}x{h}")
                if h % 2 or w % 2:
                    f = np.pad(f, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge")
                writer.send(np.ascontiguousarray(f).tobytes())
            if progress:
                progress(i)
        for path, digests, _load, stamp, fingerprint, tmp, writer, *_ in open_:
            writer.close()
            tmp.replace(path)
            stamp.write_text(json.dumps({"fingerprint": fingerprint, "frames": len(digests), "fps": fps}))
    finally:
        for *_, writer, _first, _hw in open_:
            writer.close()  # (again after an error: the partial file stays a .part)
    return [path for path, *_ in videos]
