"""Sequence specs: what footage to process and how to read it.

A spec is a YAML file under `sequences/` (see `sequences/README.md`), e.g.::

    name: taiji
    source: {kind: video, path: ../../shared/data/real/taiji/taiji.mp4}
    frames: {start: 0, stop: 120}

Relative paths are relative to the spec file's folder.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from schemas.garment import ClothSpec

NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.-]*$"

#: Horizontal field of view assumed when a sequence gives no intrinsics (degrees).
DEFAULT_HFOV_DEG = 50.0


class _Model(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class Intrinsics(_Model):
    """Pinhole intrinsics in pixels (OpenCV convention, origin at the top-left pixel corner)."""

    fx: float = Field(gt=0)
    fy: float = Field(gt=0)
    cx: float
    cy: float

    @classmethod
    def default_for(cls, width: int, height: int, hfov_deg: float = DEFAULT_HFOV_DEG) -> "Intrinsics":
        """Square pixels, principal point at the image centre, `hfov_deg` horizontal field of view."""
        if width <= 0 or height <= 0:
            raise ValueError(f"frame size must be positive, got {width}x{height}")
        f = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
        return cls(fx=f, fy=f, cx=width / 2.0, cy=height / 2.0)

    def matrix(self) -> list[list[float]]:
        return [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]]


class FrameRange(_Model):
    """Frames `start, start+step, ...` below `stop` (None: to the end), in source frame numbers."""

    start: int = Field(default=0, ge=0)
    stop: int | None = Field(default=None, ge=1)
    step: int = Field(default=1, ge=1)

    @model_validator(mode="after")
    def _ordered(self) -> "FrameRange":
        if self.stop is not None and self.stop <= self.start:
            raise ValueError(f"stop ({self.stop}) must be greater than start ({self.start})")
        return self

    def indices(self, available: int) -> list[int]:
        stop = available if self.stop is None else min(self.stop, available)
        return list(range(self.start, stop, self.step))


class VideoSource(_Model):
    """Any file OpenCV's FFmpeg backend can decode (mp4, mov, avi, mkv, ...)."""

    kind: Literal["video"] = "video"
    path: str = Field(min_length=1)


class ImageFolderSource(_Model):
    """A folder of same-sized frames, taken in file-name order."""

    kind: Literal["images"] = "images"
    path: str = Field(min_length=1)
    pattern: str = Field(default="*", description="glob of the frame files inside the folder")
    extensions: tuple[str, ...] = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".exr", ".webp")


class SyntheticSource(_Model):
    """A ground-truth synthetic sequence rendered by tasks/synth from a named recipe."""

    kind: Literal["synthetic"] = "synthetic"
    recipe: str = Field(pattern=NAME_PATTERN)
    params: dict[str, Any] = Field(default_factory=dict)


Source = Annotated[VideoSource | ImageFolderSource | SyntheticSource, Field(discriminator="kind")]


class MarkerSpec(_Model):
    """A marker-suit sequence's pose estimation (thesis ch. 3): `train` names the sequence
    whose frames and poses the regressors learn from (absent: this sequence is a training
    sequence itself)."""

    train: str | None = Field(default=None, pattern=NAME_PATTERN)


class SegmentSpec(_Model):
    """How the actor's silhouette is cut. `camera: static` drops the optical-flow motion term
    (a tripod shot gains nothing from it and it is most of a frame's cost); `scale` solves
    the cut at that fraction of the resolution (0.5: 4x fewer pixels, for real-time use)."""

    camera: Literal["moving", "static"] = "moving"
    scale: float = Field(default=1.0, gt=0, le=1)
    person: bool | None = Field(default=None, description=(
        "add a learned person prior (BlazePose's segmentation, tasks/segment/person.py) to the cut and to GrabCut "
        "keyframes; None: yes for footage, no for synthetic sequences (a clean render the learned tables cut well)"))


class BodySpec(_Model):
    """How the body is fitted. `floor`: the actor stands on the world's z = 0 plane, which fixes
    the root's height and, with a calibrated camera, the body's scale; None: yes for synthetic
    sequences, no for footage (whose default camera defines no floor)."""

    floor: bool | None = None
    micro: bool = Field(default=True, description="after the MACRO phenotypes, also fit the MICRO local changes (finer, ~4x slower)")
    method: Literal["blocks", "nelder-mead"] = Field(
        default="blocks", description="pose optimiser: Nelder-Mead per block of the kinematic tree, or the thesis' one simplex over all DOF")
    truth_init: bool = Field(
        default=False, description="synthetic sequences: start from the true pose at the initial-pose frames (an upper bound, for evaluation)")
    shape_views: int = Field(default=1, ge=1, le=8, description=(
        "frames the shape is fitted over: the initial pose's and shape_views - 1 more, shape_view_gap_s apart, to "
        "which the pose is first tracked (every shape_track_s); 1: the thesis' single reference frame"))
    shape_view_gap_s: float = Field(default=2.0, gt=0, description="seconds between the shape's frames")
    shape_track_s: float = Field(default=0.4, gt=0, description="seconds between the frames the pose is tracked through to reach them")
    keypoints: bool = Field(default=True, description=(
        "also fit each frame's body keypoints, found by a learned 2D/3D pose detector (BlazePose): they tell a limb "
        "in front from one behind and the body's front from its back, which a silhouette cannot; false: silhouettes "
        "alone, as the thesis"))
    shape_keypoints: float = Field(default=0.0, ge=0, description=(
        "weight of the detected keypoints in the shape fit (tasks/body/fit.py ShapeFitParams.keypoint_weight; 0: off, "
        "silhouettes alone): at 0.5 walk's shape is much nearer the truth (T-pose error 21.7 -> 9.0 mm), but on yoga "
        "and walk the pose chains on it came out worse, so it is off by default"))
    return_pass: bool = Field(default=True, description=(
        "after a chain has tracked its frames away from its initial pose, walk them again from its far end back, each "
        "frame fitted from both its outward fit and its neighbour's return, the lower energy kept (tasks/body/track.py; "
        "two more fits per frame, one of them beside the way out); false: one pass, as the thesis"))
    return_window_s: float = Field(default=2.0, ge=0, description=(
        "the return pass in walks of this many seconds each (tasks/body/track.py, flows/stages/body.py "
        "return_walks), each starting from the outward fit return_lead_s beyond its window, so that the walks run "
        "beside the way out instead of after it (yoga's body stage on 2 workers 1.75x faster than on 1, against 1.31x; "
        "IoU 0.904, MPJPE 69.6 mm against 0.903, 68.6 mm, but 3 frames under IoU 0.8 against 1, at a window's end); "
        "0: one walk from the chain's far end"))
    return_lead_s: float = Field(default=0.0, ge=0, description=(
        "seconds a windowed return walks through beyond its window before reaching it (at most return_window_s; "
        "those frames are fitted twice more and dropped)"))
    search_evals: int = Field(default=1500, ge=0, description=(
        "on the return pass, where the fit it chose for a frame has a silhouette IoU under search_below_iou, a joint "
        "search of all the pose's parameters (CMA-ES, this many energy evaluations; tasks/body/track.py search_pose) "
        "before the blocks refine it again: the coordinated moves no block makes alone; 0: off"))
    search_below_iou: float = Field(default=0.95, ge=0, le=1, description=(
        "the IoU (at the fitting resolution) of the return's choice under which it searches (yoga: 0.9 gave IoU "
        "0.912, MPJPE 64.0 mm; 0.95 gave 0.920, 61.7 mm, with 1.3x the evaluations); 1: every frame"))
    smooth_s: float = Field(default=0.12, ge=0, description=(
        "half-width [s] of a triangular temporal filter over the automatic track's pose parameters (tasks/body/track.py "
        "smooth_pose; 0.12 s is weights 1, 2, 3, 2, 1 at 25 fps): the return pass's corrections jump, and the garment "
        "takes a jump for an explosion; 0, or under two frames: off"))
    smooth_iou_loss: float = Field(default=1.0, ge=0, le=1, description=(
        "the most silhouette IoU the filter may cost a frame away from jumps (a joint moving over 15 cm between "
        "frames, which are filtered whole); where the filtered pose costs more it moves only part of the way. 1 (the "
        "default): the plain filter. 0.01 fits walk's swinging legs better (IoU 0.878 -> 0.897) but leaves the garment "
        "jumps to take for explosions (yoga's T-shirt: one explosion, one frame flagged; tasks/body/track.py)"))
    realign_evals: int = Field(default=24, ge=0, description=(
        "after the filter, each filtered pose refitted to its frame: one sweep of the blocks at this many energy "
        "evaluations each, no joint moving more than realign_move_m from the filtered pose (tasks/body/realign.py; "
        "walk: IoU 0.883 -> 0.900, none under 0.8; yoga 0.920 -> 0.923); 0: the filtered track as it is"))
    realign_move_m: float = Field(default=0.05, gt=0, description="[m] the most the realignment may move any joint from the filtered pose")
    guide_span_s: float = Field(default=0.5, ge=0, description=(
        "a per-joint pose keyframe steers the frames this many seconds on either side of it towards its joints, "
        "linearly less with distance (tasks/body/retouch.py); the frames further away keep the automatic track"))

    @model_validator(mode="after")
    def _lead_within_window(self) -> "BodySpec":
        if self.return_window_s > 0 and self.return_lead_s > self.return_window_s:
            raise ValueError(f"return_lead_s ({self.return_lead_s}) must be at most return_window_s "
                             f"({self.return_window_s}): a walk's lead-in lies in the next window")
        if 0 < self.realign_evals < 4:
            raise ValueError(f"realign_evals must be 0 (off) or at least 4 (a block's simplex), got {self.realign_evals}")
        return self


class LightSpec(_Model):
    """How the lighting stage runs. `geometry`: `fitted` (the body stage's fit, what footage
    has) or `truth` (a synthetic sequence's true body: separates the lighting's own errors
    from the body fit's)."""

    geometry: Literal["fitted", "truth"] = "fitted"
    refine: int = Field(default=8, ge=0, le=32, description=(
        "rounds of alternating least squares after the thesis' statistical albedo: the albedo that best explains "
        "every frame's samples under the lights just recovered, then the lights again (0: the thesis' single pass)"))
    refine_frames: int = Field(default=60, ge=0, description=(
        "frames the refinement rounds solve lights on and refit the albedo from, evenly spread over the sequence "
        "(0: every frame); the statistical albedo and the final lights use every frame"))
    white: Literal["patch", "light", "albedo"] = Field(default="patch", description=(
        "the colour balance the frames cannot fix (one scale per channel between albedo and lights): 'patch', the "
        "actor's palest clothing (white or grey, if any) is taken for grey, else as 'albedo'; 'light', the light on "
        "the actor averaged over the sequence is white, as a camera's white balance leaves footage; 'albedo', the "
        "statistical albedo's balance is kept (the thesis'). It also sets the colour of the light the garment is "
        "rendered under. yoga, true body: 'patch' hue error 1.4 %, saturation 4.3 %, the lights' colour within 0.03; "
        "'albedo' 1.3 %, 7.5 %, 0.07; 'light' 2.2 %, 4.9 % (its lights sum to a slightly magenta white)"))
    radius: float | None = Field(default=None, gt=0, description=(
        "distance [m] of the candidate lights from the body's centre; None: chosen from the frames (the distance whose "
        "lights explain the colour samples of `radius_frames` frames best, see tasks/light/illum.py light_radius)"))
    radius_frames: int = Field(default=6, ge=1, description="frames, evenly spread, the lights' distance is chosen on")
    place: int = Field(default=2, ge=0, description=(
        "the brightest lights of every frame's final solve moved off the candidates' grid to where they explain the "
        "samples best (tasks/light/place.py; 0: the grid alone, the thesis')"))
    hand_px: float = Field(default=0.0, ge=0, description=(
        "with the pose detector's landmarks: leave a fitted hand out of the colour samples in the frames where it lies "
        "farther than this [px at 1080p] from the detected hand (0: off; see tasks/light/sample.py for what 30 did)"))


class SequenceSpec(_Model):
    name: str = Field(pattern=NAME_PATTERN)
    description: str = ""
    source: Source
    intrinsics: Intrinsics | None = None
    frames: FrameRange = FrameRange()
    fps: float | None = Field(default=None, gt=0, description="overrides the container's frame rate")
    masks: str | None = Field(
        default=None, description="folder of ground-truth mask PNGs (nonzero = actor), one per frame in file-name order, for eval"
    )
    edits: str | None = Field(default=None, description="edits file; default <spec stem>.edits.yaml beside the spec")
    segment: SegmentSpec = SegmentSpec()
    body: BodySpec = BodySpec()
    light: LightSpec = LightSpec()
    cloth: ClothSpec = ClothSpec()
    markers: MarkerSpec | None = Field(default=None, description="marker-suit pose estimation (`reclothe markers ...`)")

    @field_validator("edits")
    @classmethod
    def _yaml_edits(cls, v: str | None) -> str | None:
        if v is not None and not v.endswith((".yaml", ".yml")):
            raise ValueError(f"edits must name a .yaml file, got {v!r}")
        return v

    def resolve(self, relative: str, base_dir: Path) -> Path:
        """A path of this spec, made absolute against the spec file's folder."""
        p = Path(relative).expanduser()
        return p if p.is_absolute() else (base_dir / p)
