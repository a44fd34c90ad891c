"""Ingest stage: footage -> per-frame RGB artifacts, the camera, a contact sheet."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from flows.graph import FileInput, Node, Out
from flows.media import write_mp4, write_png
from flows.stages import Context, synth
from schemas.errors import InputError, ReclotheError
from schemas.sequence import ImageFolderSource, SyntheticSource, VideoSource
from store.hashing import file_digest
from tasks.camera import Camera
from tasks.ingest.camera import CameraParams, make_camera
from tasks.ingest.contact import ContactSheetParams, contact_sheet, sample_frames
from tasks.ingest.video import (
    DecodeParams,
    ReadImageParams,
    decode_video_frames,
    probe_image,
    probe_video,
    read_image,
)

STAGE = "ingest"
#: Frames decoded by one node: long enough to amortise a seek, short enough to spread.
CHUNK = 24


def _file(path: Path, what: str) -> FileInput:
    if not path.exists():
        raise InputError(f"{what} {path} does not exist")
    if not path.is_file():
        raise InputError(f"{what} {path} is not a file")
    return FileInput(path=str(path), digest=file_digest(path))


def _image_files(folder: Path, src: ImageFolderSource) -> list[Path]:
    if not folder.is_dir():
        raise InputError(f"image folder {folder} does not exist or is not a folder")
    files = sorted(p for p in folder.glob(src.pattern) if p.is_file() and p.suffix.lower() in src.extensions)
    if not files:
        raise InputError(f"image folder {folder}: no files match {src.pattern!r} with extensions {list(src.extensions)}")
    return files


def build(ctx: Context) -> bool:
    """Add the ingest nodes; False (plan mode only) when the frame count is not known yet."""
    spec = ctx.seq.spec
    src = spec.source
    frames: dict[int, Out] = {}
    camera_ref: Out | None = None
    if isinstance(src, SyntheticSource):
        made = synth.build(ctx, src)
        frames, indices, camera_ref = made["frames"], made["indices"], made["camera"]
        width, height, fps = made["width"], made["height"], made["fps"]
    elif isinstance(src, VideoSource):
        video = _file(ctx.seq.source_path(), "video")
        probe = ctx.add(Node("ingest/probe", probe_video, STAGE, files={"video": video}))
        info = ctx.value(probe.id)
        if info is None:
            ctx.blocked[STAGE] = "frame count unknown until ingest/probe runs"
            return False
        width, height, fps = info.width, info.height, info.fps
        indices = spec.frames.indices(info.frame_count)
        if not indices:
            raise InputError(f"sequence {spec.name!r}: frames {spec.frames} select nothing of the {info.frame_count} frames")
        for c in range(0, len(indices), CHUNK):
            chunk = indices[c:c + CHUNK]
            node = ctx.add(Node(
                f"ingest/decode/{chunk[0]:06d}-{chunk[-1]:06d}",
                decode_video_frames,
                STAGE,
                params=DecodeParams(frames=tuple(chunk), width=width, height=height),
                files={"video": video},
                outputs=tuple(f"{i:06d}" for i in chunk),
            ))
            frames.update({i: Out(node.id, f"{i:06d}") for i in chunk})
    elif isinstance(src, ImageFolderSource):
        files = _image_files(ctx.seq.source_path(), src)
        indices = spec.frames.indices(len(files))
        if not indices:
            raise InputError(f"sequence {spec.name!r}: frames {spec.frames} select nothing of the {len(files)} images")
        first = _file(files[indices[0]], "image")
        info = ctx.value(ctx.add(Node("ingest/probe", probe_image, STAGE, files={"image": first})).id)
        if info is None:
            ctx.blocked[STAGE] = "frame size unknown until ingest/probe runs"
            return False
        width, height, fps = info.width, info.height, spec.fps or 0.0
        read = ReadImageParams(width=width, height=height)
        for i in indices:
            f = first if i == indices[0] else _file(files[i], "image")
            node = ctx.add(Node(f"ingest/read/{i:06d}", read_image, STAGE, params=read, files={"image": f}, frame=i))
            frames[i] = Out(node.id)
    else:  # pragma: no cover - the schema's union is closed
        raise ReclotheError(f"unsupported source {src!r}")

    if camera_ref is None:
        camera_ref = Out(ctx.add(Node(
            "ingest/camera", make_camera, STAGE,
            params=CameraParams(width=width, height=height, frames=len(indices), intrinsics=spec.intrinsics),
        )).id)
    shown = sample_frames(indices)
    sheet = ctx.add(Node(
        "ingest/contact_sheet", contact_sheet, STAGE,
        inputs={"frames": [frames[i] for i in shown]},
        params=ContactSheetParams(labels=tuple(shown)),
    ))
    ctx.outputs[STAGE] = {
        "frames": frames,
        "indices": indices,
        "camera": camera_ref,
        "sheet": Out(sheet.id),
        "fps": spec.fps or fps,
        "size": (width, height),
    }
    return True


def export(ctx: Context, out_dir: Path) -> list[Path]:
    """Write what a person looks at: source.mp4 (H.264), the contact sheet and the camera."""
    o = ctx.outputs[STAGE]
    d = out_dir / STAGE
    d.mkdir(parents=True, exist_ok=True)
    sheet_path = write_png(d / "contact_sheet.png", ctx.read(o["sheet"], np.ndarray))
    cam: Camera = ctx.read(o["camera"], Camera)
    cam_path = d / "camera.json"
    cam_path.write_text(json.dumps({
        "width": cam.width,
        "height": cam.height,
        "frames": o["indices"],
        "fps": o["fps"],
        "K": cam.K[0].tolist(),
        "R": cam.R[0].tolist(),
        "t": cam.t[0].tolist(),
        "static": bool(np.allclose(cam.R, cam.R[0]) and np.allclose(cam.t, cam.t[0])),
        "convention": "OpenCV pinhole, world->camera [R|t], pixels from the top-left corner; per-frame values in the store",
    }, indent=2))
    digests = [ctx.result.digests[o["frames"][i].node][o["frames"][i].output] for i in o["indices"]]
    video = write_mp4(out_dir / "source.mp4", digests, lambda dg: ctx.store.read(dg).arrays["data"], float(o["fps"] or 25.0))
    return [video, sheet_path, cam_path]


def metrics(ctx: Context) -> dict[str, float]:
    o = ctx.outputs[STAGE]
    decode_s = 0.0
    for nid, node in ctx.graph.nodes.items():
        if node.stage == STAGE and node.task in (decode_video_frames, read_image):
            m = ctx.store.manifest(ctx.result.keys[nid])
            decode_s += m.wall_s if m else 0.0
    n = len(o["indices"])
    return {
        "frames": n,
        "width": o["size"][0],
        "height": o["size"][1],
        "fps": float(o["fps"]),
        "decode_s_per_frame": round(decode_s / max(1, n), 6),
    }
