"""Writing what people watch: H.264 previews (browser-playable) and PNGs."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from schemas.errors import ReclotheError
from store.hashing import hash_struct


def write_png(path: Path, rgb: np.ndarray) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR)):
        raise ReclotheError(f"could not write {path}")
    return path


def write_pngs(folder: Path, items: list[tuple[str, str, Any]]) -> list[Path]:
    """Write (name, digest, make) PNGs into `folder`: make() gives (H, W) grey, (H, W, 3) RGB or
    (H, W, 4) RGBA uint8; a PNG whose digest is the one `folder/index.json` recorded for it is
    kept as it is (a re-run after an edit writes only the frames it changed)."""
    folder.mkdir(parents=True, exist_ok=True)
    index_path = folder / "index.json"
    try:
        index = json.loads(index_path.read_text()) if index_path.exists() else {}
    except ValueError:
        index = {}
    written = []
    for name, digest, make in items:
        p = folder / name
        if index.get(name) != digest or not p.exists():
            img = make()
            if img.ndim == 3 and img.shape[2] == 4:
                img = cv2.cvtColor(img, cv2.COLOR_RGBA2BGRA)
            elif img.ndim == 3:
                img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
            tmp = p.with_name(p.stem + ".part.png")
            cv2.imwrite(str(tmp), img)
            tmp.replace(p)
            index[name] = digest
        written.append(p)
    index_path.write_text(json.dumps(index, indent=0))
    return written


def write_mp4(path: Path, frame_digests: list[str], load: Callable[[str], np.ndarray], fps: float,
              progress: Callable[[int], None] | None = None) -> Path:
    """Encode frames (H, W, 3) uint8 RGB as H.264 yuv420p MP4 (plays in browsers).

    Skipped when `path` already holds exactly these frames (a sidecar JSON records their
    digests), so a cached re-run does not re-encode.
    """
    return write_mp4s([(path, frame_digests, load)], fps, progress)[0]


#: frames per separately encoded piece of a video: a re-run after an edit encodes again only
#: the pieces that hold changed frames and joins them to the others without re-encoding
PIECE = 30


def _piece_writer(path: Path, size: tuple[int, int], fps: float) -> Any:
    import imageio_ffmpeg

    writer = imageio_ffmpeg.write_frames(
        str(path), size, fps=max(fps, 1.0), codec="libx264", pix_fmt_in="rgb24", pix_fmt_out="yuv420p",
        quality=None, bitrate=None, macro_block_size=2, output_params=["-crf", "20", "-preset", "veryfast", "-f", "mpegts"],
    )
    writer.send(None)
    return writer


def _join(pieces: list[Path], out: Path) -> None:
    """The pieces (MPEG-TS, H.264) joined into one MP4 without re-encoding, index up front."""
    import subprocess

    import imageio_ffmpeg

    listing = out.with_name(out.stem + ".pieces.txt")
    quoted = (str(p.resolve()).replace("'", "'\\''") for p in pieces)  # the concat list's own quoting
    listing.write_text("".join(f"file '{q}'\n" for q in quoted))
    try:
        run = subprocess.run([imageio_ffmpeg.get_ffmpeg_exe(), "-y", "-loglevel", "error", "-f", "concat", "-safe", "0", "-i",
                              str(listing), "-c", "copy", "-movflags", "+faststart", str(out)], capture_output=True, text=True)
    finally:
        listing.unlink(missing_ok=True)
    if run.returncode != 0:
        raise ReclotheError(f"could not join the pieces of {out.name}: {run.stderr.strip()[-500:]}")


def write_mp4s(videos: list[tuple[Path, list[str], Callable[[str], np.ndarray]]], fps: float,
               progress: Callable[[int], None] | None = None) -> list[Path]:
    """`write_mp4` for several videos of as many frames at once, frame i of each loaded and
    sent before frame i + 1 of any: loaders that share a decoded frame (a cache over the same
    composite) then decode it once. Each video is skipped when it already holds its frames.

    A video is encoded in pieces of `PIECE` frames, kept beside it under `.pieces/` (named by
    their frames' digests), and joined into the MP4 without re-encoding: after an edit only the
    pieces that hold changed frames are encoded again. `progress(i)` is called per frame
    encoded."""
    todo = []
    for path, digests, load in videos:
        if not digests:
            raise ReclotheError(f"{path.name}: no frames to encode")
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
    if not todo:
        return [path for path, *_ in videos]
    n = len(todo[0][1])
    spans = [(a, min(a + PIECE, n)) for a in range(0, n, PIECE)]
    plans = []  # per video: its piece files, in order
    for path, digests, load, _stamp, _fp in todo:
        folder = path.parent / ".pieces" / path.stem
        folder.mkdir(parents=True, exist_ok=True)
        plans.append([folder / f"{hash_struct('mp4-piece', digests[a:b], fps)}.ts" for a, b in spans])
    sizes: dict[int, tuple[int, int]] = {}
    done = 0
    for j, (a, b) in enumerate(spans):
        open_ = []
        try:
            for v, (path, digests, load, _stamp, _fp) in enumerate(todo):
                piece = plans[v][j]
                if piece.exists():
                    continue
                first = load(digests[a])
                h, w = sizes.setdefault(v, first.shape[:2])
                tmp = piece.with_name(piece.stem + ".part.ts")
                open_.append((v, path, digests, load, piece, tmp, _piece_writer(tmp, (w + w % 2, h + h % 2), fps), first))
            for i in range(a, b):
                for v, path, digests, load, _piece, _tmp, writer, first in open_:
                    f = first if i == a else load(digests[i])
                    h, w = sizes[v]
                    if f.shape[:2] != (h, w):
                        raise ReclotheError(f"{path.name}: frame {i} is {f.shape[1]}x{f.shape[0]}, the video is {w}x{h}")
                    if h % 2 or w % 2:
                        f = np.pad(f, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge")
                    writer.send(np.ascontiguousarray(f).tobytes())
                if progress and open_:
                    progress(done)
                done += 1 if open_ else 0
            for *_rest, piece, tmp, writer, _first in open_:
                writer.close()
                tmp.replace(piece)
        finally:
            for *_rest, writer, _first in open_:
                writer.close()  # (again after an error: the partial piece stays a .part)
    for v, (path, digests, _load, stamp, fingerprint) in enumerate(todo):
        tmp = path.with_name(path.stem + ".part.mp4")
        _join(plans[v], tmp)
        tmp.replace(path)
        stamp.write_text(json.dumps({"fingerprint": fingerprint, "frames": len(digests), "fps": fps}))
        keep = set(plans[v])
        for old in plans[v][0].parent.glob("*.ts"):  # pieces of earlier versions
            if old not in keep:
                old.unlink(missing_ok=True)
    return [path for path, *_ in videos]
