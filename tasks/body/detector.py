"""The keypoint detector: MediaPipe's BlazePose as a per-worker resource, and the task that
runs it on one frame (what it finds and how the fit uses it: tasks/body/keypoints.py)."""

from __future__ import annotations

import contextlib
import os
import threading
import warnings
from collections.abc import Iterator

import numpy as np
from pydantic import Field

from schemas.errors import InputError
from schemas.params import TaskParams
from schemas.task import task
from tasks.body.keypoints import Keypoints

#: the pinned release: the last whose wheel carries the pose models (later ones download them)
MEDIAPIPE = "mediapipe==0.10.14"
INSTALL = (f"the keypoint detector and the person prior need {MEDIAPIPE}: `make setup` installs it "
           f"(by hand: pip install --no-deps {MEDIAPIPE}), or set `body: {{keypoints: false}}` and `segment: {{person: false}}` "
           "in the sequence's YAML to fit and cut from silhouettes and colours alone, as the thesis does")


@contextlib.contextmanager
def _quiet_native_stderr() -> Iterator[None]:
    """TensorFlow Lite and absl print start-up notes straight to file descriptor 2; keep them
    off the user's terminal while the detector starts and runs its first frame."""
    try:
        saved = os.dup(2)
    except OSError:  # no stderr to silence
        yield
        return
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 2)
            yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


class DetectorConfig(TaskParams):
    """BlazePose as a per-worker resource (the full model; one image at a time, no tracking
    between frames, so every frame's result depends on that frame alone)."""

    min_detection_confidence: float = Field(default=0.5, gt=0, lt=1)
    segmentation: bool = Field(default=False, description=(
        "also cut the person out (BlazePose's segmentation head): `person` gives its per-pixel probability"))


class PoseDetector:
    """MediaPipe's pose solution in static-image mode (one frame at a time: a worker running
    several tasks in threads shares it behind a lock)."""

    def __init__(self, config: DetectorConfig) -> None:
        self._lock = threading.Lock()
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*GetPrototype", category=UserWarning)  # protobuf, inside mediapipe
            try:
                from mediapipe.python.solutions import pose as mp_pose
            except ImportError as e:
                raise InputError(f"{INSTALL} ({e})") from None
        self.config = config
        with _quiet_native_stderr():
            self._pose = mp_pose.Pose(static_image_mode=True, model_complexity=1, enable_segmentation=config.segmentation,
                                      min_detection_confidence=config.min_detection_confidence)
            self._pose.process(np.zeros((64, 64, 3), np.uint8))  # the first frame starts TFLite's delegate

    def _process(self, rgb: np.ndarray):
        """MediaPipe's result for one (H, W, 3) uint8 RGB image, one call at a time."""
        with self._lock, warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*GetPrototype", category=UserWarning)
            return self._pose.process(np.ascontiguousarray(rgb))

    def detect(self, rgb: np.ndarray, frame: int) -> Keypoints:
        h, w = rgb.shape[:2]
        res = self._process(rgb)
        if res.pose_landmarks is None or res.pose_world_landmarks is None:
            return Keypoints.none(frame, w, h)
        lm = res.pose_landmarks.landmark
        wl = res.pose_world_landmarks.landmark
        return Keypoints(
            uv=np.asarray([[p.x * w, p.y * h] for p in lm], np.float32),
            visibility=np.clip(np.asarray([p.visibility for p in lm], np.float32), 0, 1),
            world=np.asarray([[p.x, p.y, p.z] for p in wl], np.float32),
            found=True, frame=frame, width=w, height=h,
        )

    def person(self, rgb: np.ndarray) -> np.ndarray:
        """(H, W) float32 in [0, 1]: the probability that each pixel of `rgb` (H, W, 3) uint8 is
        the person's (all 0 where no person was found). Needs `segmentation` in the config."""
        if not self.config.segmentation:
            raise InputError("this detector was started without segmentation (DetectorConfig(segmentation=True))")
        res = self._process(rgb)
        m = res.segmentation_mask
        if m is None or res.pose_landmarks is None:
            return np.zeros(rgb.shape[:2], np.float32)
        return np.clip(np.asarray(m, np.float32), 0.0, 1.0)


def load_pose_detector(config: DetectorConfig) -> PoseDetector:
    """The resource factory flows use (one detector per worker process)."""
    return PoseDetector(config)


class KeypointParams(TaskParams):
    frame: int = Field(ge=0)


@task(version=1, libraries=("mediapipe",))
def detect_keypoints(frame: np.ndarray, detector: PoseDetector, params: KeypointParams) -> Keypoints:
    """BlazePose landmarks of one frame. frame: (H, W, 3) uint8 RGB. A frame without a
    person gives `found=False` and zero visibilities (the fit then uses its silhouette only)."""
    im = np.asarray(frame)
    if im.ndim != 3 or im.shape[2] != 3 or im.dtype != np.uint8:
        raise InputError(f"frame {params.frame}: keypoints need an (H, W, 3) uint8 RGB image, got {im.shape} {im.dtype}")
    return detector.detect(im, params.frame)



__all__ = ["DetectorConfig", "KeypointParams", "PoseDetector", "detect_keypoints", "load_pose_detector"]
