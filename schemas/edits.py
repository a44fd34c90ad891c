"""User edits: the keyframes a user gives to steer the pipeline.

An edits file is YAML beside the sequence spec (`sequences/<name>.edits.yaml`)::

    pose_keyframes:
      - frame: 0
        preset: a_pose
        joints: {upperarm01.L: [0.0, -1.05, 0.0]}
    mask_keyframes:
      - {frame: 0, mask: masks/00000.png}
      - {frame: 40, rect: [120, 30, 200, 400]}
    contour_pairs:
      - frame: 12
        garment: [[410, 300], [415, 420]]
        actor: [[405, 298], [409, 421]]
    fit_keyframes: [{frame: 12}, {frame: 80}]

Each flow node hashes only the edits it reads, so changing the keyframe at frame 40
recomputes the work that depends on frame 40 and nothing else.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, model_validator

Vec3 = tuple[float, float, float]
Point = tuple[float, float]


class _Model(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class PoseKeyframe(_Model):
    """A pose the user fixes at one frame: a named preset and/or per-joint rotation vectors (rad).
    With a preset it is an initial pose the tracking starts from; without, a correction of the
    named joints that steers the frames near it (BodySpec.guide_span_s), or with `carry`, one
    the tracking also goes on from."""

    frame: int = Field(ge=0)
    preset: str | None = None
    joints: dict[str, Vec3] = Field(default_factory=dict)
    root_translation: Vec3 | None = None
    root_rotation: Vec3 | None = None
    carry: bool = Field(default=False, description=(
        "without a preset: the tracking goes on from the corrected pose (for a failure that lasts), not only the "
        "frames near it"))

    @model_validator(mode="after")
    def _not_empty(self) -> "PoseKeyframe":
        if self.preset is None and not self.joints and self.root_translation is None and self.root_rotation is None:
            raise ValueError("a pose keyframe needs a preset, joints, root_translation or root_rotation")
        return self


class MaskKeyframe(_Model):
    """A silhouette the user gives at one frame: a mask PNG, or a GrabCut rectangle with scribbles."""

    frame: int = Field(ge=0)
    mask: str | None = Field(default=None, description="PNG, nonzero = actor")
    rect: tuple[int, int, int, int] | None = Field(default=None, description="x, y, width, height in pixels")
    fg: str | None = Field(default=None, description="PNG of foreground scribbles (nonzero)")
    bg: str | None = Field(default=None, description="PNG of background scribbles (nonzero)")

    @model_validator(mode="after")
    def _source(self) -> "MaskKeyframe":
        if self.mask is None and self.rect is None:
            raise ValueError("a mask keyframe needs `mask` (a PNG) or `rect` (x, y, w, h)")
        if self.mask is not None and (self.rect or self.fg or self.bg):
            raise ValueError("give either `mask` or `rect`/`fg`/`bg`, not both")
        if self.rect is not None:
            x, y, w, h = self.rect
            if x < 0 or y < 0 or w <= 0 or h <= 0:
                raise ValueError(f"rect must have x, y >= 0 and w, h > 0, got {self.rect}")
        return self

    def files(self) -> list[str]:
        return [p for p in (self.mask, self.fg, self.bg) if p is not None]


class ContourPair(_Model):
    """Matching contour segments (start, end points in pixels) on the garment and the actor."""

    frame: int = Field(ge=0)
    garment: tuple[Point, Point]
    actor: tuple[Point, Point]


class FitKeyframe(_Model):
    """A frame where the user judged the garment to sit right on the actor."""

    frame: int = Field(ge=0)


class Edits(_Model):
    pose_keyframes: list[PoseKeyframe] = Field(default_factory=list)
    mask_keyframes: list[MaskKeyframe] = Field(default_factory=list)
    contour_pairs: list[ContourPair] = Field(default_factory=list)
    fit_keyframes: list[FitKeyframe] = Field(default_factory=list)

    @model_validator(mode="after")
    def _unique_frames(self) -> "Edits":
        for field in ("pose_keyframes", "mask_keyframes", "fit_keyframes"):
            frames = [k.frame for k in getattr(self, field)]
            dup = sorted({f for f in frames if frames.count(f) > 1})
            if dup:
                raise ValueError(f"{field}: frame(s) {dup} given more than once")
        return self

    def keyframes(self, kind: str) -> list[int]:
        """Sorted frames of one edit kind ('pose_keyframes', 'mask_keyframes', ...)."""
        if kind not in type(self).model_fields:
            raise ValueError(f"unknown edit kind {kind!r}; expected one of {sorted(type(self).model_fields)}")
        return sorted({k.frame for k in getattr(self, kind)})

    def at(self, kind: str, frame: int) -> list[BaseModel]:
        """The edits of `kind` that sit at `frame` (what a per-frame node reads)."""
        self.keyframes(kind)
        return [k for k in getattr(self, kind) if k.frame == frame]

    def with_edit(self, kind: str, edit: BaseModel) -> "Edits":
        """A copy with `edit` added, replacing an edit of the same kind at the same frame."""
        self.keyframes(kind)
        kept = [k for k in getattr(self, kind) if k.frame != getattr(edit, "frame")]
        items = sorted([*kept, edit], key=lambda k: k.frame)
        return self.model_copy(update={kind: items})
