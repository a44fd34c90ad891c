"""Ingest: videos and image folders into per-frame RGB artifacts, camera, errors that name the file."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from flows.pipeline import augment
from flows.run import Runner
from flows.sequences import Sequence, from_path
from schemas.edits import Edits
from schemas.errors import InputError
from schemas.params import NoParams
from schemas.sequence import FrameRange, Intrinsics, SequenceSpec, VideoSource
from tasks.camera import Camera
from tasks.ingest.camera import CameraParams, make_camera
from tasks.ingest.contact import ContactSheetParams, contact_sheet, sample_frames
from tasks.ingest.video import DecodeParams, decode_video_frames, probe_video
from tests.conftest import shared_path


def synthetic_frame(i: int, w: int = 64, h: int = 48) -> np.ndarray:
    """BGR: a red disc moving right over a green ramp."""
    f = np.zeros((h, w, 3), np.uint8)
    f[:, :, 1] = np.linspace(0, 200, w, dtype=np.uint8)[None]
    cv2.circle(f, (8 + 2 * i, h // 2), 6, (0, 0, 255), -1)
    return f


def write_video(path, frames: int, fourcc: str = "MJPG", size=(64, 48)) -> None:
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), 25, size)
    assert w.isOpened()
    for i in range(frames):
        w.write(synthetic_frame(i, *size))
    w.release()


def read_all(path) -> list[np.ndarray]:
    cap = cv2.VideoCapture(str(path))
    out = []
    while True:
        ok, f = cap.read()
        if not ok:
            return out
        out.append(cv2.cvtColor(f, cv2.COLOR_BGR2RGB))


def run_ingest(seq: Sequence, store, out_dir=None):
    with Runner(store, scheduler="sync") as r:
        return augment(seq, store, r, out_dir=out_dir, stage="ingest")


def frames_of(ctx) -> dict[int, np.ndarray]:
    return {i: ctx.read(ref, np.ndarray) for i, ref in ctx.outputs["ingest"]["frames"].items()}


@pytest.mark.parametrize("fourcc,ext", [("MJPG", "avi"), ("mp4v", "mp4")])
def test_video_ingest_matches_a_sequential_decode(tmp_path, store, fourcc, ext):
    video = tmp_path / f"clip.{ext}"
    write_video(video, 60, fourcc)
    ctx, summary = run_ingest(from_path(video, tmp_path), store, tmp_path / "out")
    got = frames_of(ctx)
    want = read_all(video)
    assert sorted(got) == list(range(60)) and len(want) == 60
    for i in range(60):  # chunked decoding (with seeks) gives the sequential decode's pixels
        assert got[i].dtype == np.uint8 and got[i].shape == (48, 64, 3)
        np.testing.assert_array_equal(got[i], want[i])
    # the disc is red in RGB order and moves right
    assert got[0][24, 8, 0] > 150 and got[0][24, 8, 2] < 100
    assert np.argmax(got[20][24, :, 0]) > np.argmax(got[0][24, :, 0])
    assert (tmp_path / "out" / "ingest" / "contact_sheet.png").exists()
    assert summary["computed"] == summary["nodes"]


def test_second_run_is_all_cache_hits_and_a_rewritten_file_recomputes(tmp_path, store):
    video = tmp_path / "clip.avi"
    write_video(video, 30)
    _, first = run_ingest(from_path(video, tmp_path), store)
    _, second = run_ingest(from_path(video, tmp_path), store)
    assert second["cache_hits"] == second["nodes"] == first["nodes"] and second["computed"] == 0
    moved = tmp_path / "moved.avi"
    video.rename(moved)  # a path change alone changes no key
    spec = SequenceSpec(name="clip", source=VideoSource(path=str(moved)))
    _, third = run_ingest(Sequence(spec, tmp_path, Edits(), tmp_path / "e.yaml"), store)
    assert third["computed"] == 0
    write_video(moved, 31)
    _, fourth = run_ingest(Sequence(spec, tmp_path, Edits(), tmp_path / "e.yaml"), store)
    assert fourth["computed"] > 0


def test_frame_range_and_given_intrinsics(tmp_path, store):
    video = tmp_path / "clip.avi"
    write_video(video, 40)
    spec = SequenceSpec(
        name="part", source=VideoSource(path=str(video)), frames=FrameRange(start=5, stop=35, step=3),
        intrinsics=Intrinsics(fx=100, fy=101, cx=31.5, cy=23.5),
    )
    ctx, _ = run_ingest(Sequence(spec, tmp_path, Edits(), tmp_path / "e.yaml"), store)
    frames = frames_of(ctx)
    assert sorted(frames) == list(range(5, 35, 3))
    np.testing.assert_array_equal(frames[8], read_all(video)[8])
    cam = ctx.read(ctx.outputs["ingest"]["camera"], Camera)
    assert cam.frames == 10 and cam.K[0, 0, 0] == 100 and cam.K[3, 1, 1] == 101 and cam.K[0, 0, 2] == 31.5


def test_default_camera_has_a_50_degree_horizontal_field_of_view():
    cam = make_camera(CameraParams(width=1280, height=720, frames=2))
    fov = 2 * np.degrees(np.arctan(640 / cam.K[0, 0, 0]))
    assert abs(fov - 50.0) < 1e-9 and cam.K[1, 1, 2] == 360
    uv, z = cam.project(np.array([[0.0, 0.0, 2.0], [0.5, 0.0, 2.0]]), 1)
    np.testing.assert_allclose(uv[0], [640, 360])
    assert uv[1, 0] > 640 and z[1] == 2.0


def test_image_folder_ingest_is_pixel_exact(tmp_path, store):
    folder = tmp_path / "frames"
    folder.mkdir()
    for i in range(5):
        cv2.imwrite(str(folder / f"{i:05d}.png"), synthetic_frame(i))
    (folder / "notes.txt").write_text("not a frame")
    ctx, _ = run_ingest(from_path(folder, tmp_path), store)
    frames = frames_of(ctx)
    assert sorted(frames) == list(range(5))
    for i in range(5):
        np.testing.assert_array_equal(frames[i], cv2.cvtColor(synthetic_frame(i), cv2.COLOR_BGR2RGB))


def test_image_folder_with_mixed_sizes_names_the_odd_file(tmp_path, store):
    folder = tmp_path / "frames"
    folder.mkdir()
    cv2.imwrite(str(folder / "00000.png"), synthetic_frame(0))
    cv2.imwrite(str(folder / "00001.png"), synthetic_frame(1, 32, 32))
    from flows.run import NodeFailed

    with pytest.raises(NodeFailed, match=r"00001.png: expected 64x48 like the first frame, got 32x32"):
        run_ingest(from_path(folder, tmp_path), store)


def test_unreadable_video_names_the_file(tmp_path):
    bad = tmp_path / "broken.mp4"
    bad.write_bytes(b"this is not a video" * 100)
    with pytest.raises(InputError, match=r"broken.mp4: OpenCV could not open it"):
        probe_video(str(bad), NoParams())


def test_empty_video_names_the_file(tmp_path):
    empty = tmp_path / "empty.avi"
    w = cv2.VideoWriter(str(empty), cv2.VideoWriter_fourcc(*"MJPG"), 25, (64, 48))
    w.release()
    with pytest.raises(InputError, match=r"empty.avi: OpenCV (could not open it|opened it .* but decoded no frame)"):
        probe_video(str(empty), NoParams())


def test_decode_past_the_end_says_which_frame(tmp_path):
    video = tmp_path / "clip.avi"
    write_video(video, 10)
    with pytest.raises(InputError, match=r"frame 10 could not be decoded \(got 2 of 3"):
        decode_video_frames(str(video), DecodeParams(frames=(8, 9, 10), width=64, height=48))


def test_contact_sheet_layout():
    frames = [np.full((48, 64, 3), i * 20, np.uint8) for i in range(6)]
    sheet = contact_sheet(frames, ContactSheetParams(labels=tuple(range(6)), columns=4, tile_width=32))
    assert sheet.shape == (2 * 24, 4 * 32, 3)
    assert sheet[2, 32 + 2, 0] == 20 and sheet[24 + 2, 2, 0] == 80
    assert sample_frames(list(range(100)), 5) == [0, 25, 50, 74, 99]


def test_real_clip_taiji(tmp_path, store):
    video = shared_path("data", "real", "taiji", "taiji.mp4")
    spec = SequenceSpec(name="taiji", source=VideoSource(path=str(video)), frames=FrameRange(start=100, stop=130))
    ctx, summary = run_ingest(Sequence(spec, tmp_path, Edits(), tmp_path / "e.yaml"), store)
    frames = frames_of(ctx)
    assert len(frames) == 30 and frames[100].shape == (720, 1280, 3)
    cap = cv2.VideoCapture(str(video))
    cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
    for _ in range(110):
        cap.grab()
    ok, f110 = cap.read()
    np.testing.assert_array_equal(frames[110], cv2.cvtColor(f110, cv2.COLOR_BGR2RGB))
