"""The explicit table of pipeline stages, in order. Later stages append themselves here."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from flows.stages import Context, body, cloth, composite, ingest, light, markers, segment, synth


@dataclass(frozen=True)
class Stage:
    name: str
    description: str
    build: Callable[[Context], bool]
    export: Callable[[Context, Path], list[Path]] | None = None
    #: None from `metrics` means the stage does not apply to this sequence
    metrics: Callable[[Context], dict[str, float] | None] | None = None
    #: warnings about cached results that `reclothe status` shows (e.g. diverged fits)
    flags: Callable[[Context], list[str]] | None = None


def _built_by_ingest(ctx: Context) -> bool:
    return True  # synthetic sequences are rendered where ingest needs their frames


STAGES: tuple[Stage, ...] = (
    Stage("ingest", "decode frames (or render a synthetic sequence); camera; source.mp4; contact sheet",
          ingest.build, ingest.export, ingest.metrics),
    Stage("synth", "ground truth of synthetic sequences: masks, depth, poses, albedo, lights; truth sheet",
          _built_by_ingest, synth.export, synth.metrics),
    Stage("segment", "silhouettes: graph cut over priors learned from keyframe masks, chains restarted at keyframes",
          segment.build, segment.export, segment.metrics),
    Stage("markers", "marker-suit sequences only: detection, Feature Context + HOG descriptors, RVM pose regression, silhouette baseline",
          markers.build, markers.export, markers.metrics),
    Stage("body", "shape and pose from silhouettes: initial pose edit, Nelder-Mead shape (MACRO, MICRO), pose chains; BVH, glTF",
          body.build, body.export, body.metrics, body.flags),
    Stage("light", "albedo and lights from the posed body: colour samples, hue/SV k-means albedo, NNLS over 400 candidate lights, temporal filter",
          light.build, light.export, light.metrics, light.flags),
    Stage("cloth", "garment on the body at rest, draped, simulated with newton VBD frame by frame (an edit at frame t "
          "recomputes the simulation from t on), rendered under the recovered lights",
          cloth.build, cloth.export, cloth.metrics, cloth.flags),
    Stage("composite", "garment aligned to the actor (flow trajectories from fit keyframes, silhouette warp) and composited; "
          "augmented.mp4, side_by_side.mp4, report",
          composite.build, composite.export, composite.metrics, composite.flags),
)


def flags(ctx: Context) -> list[str]:
    """Every built stage's warnings about its cached results."""
    return [w for s in STAGES if s.flags is not None and s.name in ctx.outputs for w in s.flags(ctx)]


def stage_names() -> list[str]:
    return [s.name for s in STAGES]


def upto(name: str | None) -> tuple[Stage, ...]:
    """The stages up to and including `name` (all when None)."""
    if name is None:
        return STAGES
    names = stage_names()
    if name not in names:
        raise ValueError(f"unknown stage {name!r}; stages are {names}")
    return STAGES[: names.index(name) + 1]
