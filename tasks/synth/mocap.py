"""Synthetic sequences driven by a BVH capture instead of the pose library."""

from __future__ import annotations

import numpy as np
from pydantic import Field

from schemas.errors import InputError
from schemas.params import TaskParams
from schemas.task import task
from tasks.synth.bvh import Motion, read_bvh, resample, retarget
from tasks.synth.frame import RestBody
from tasks.synth.recipes import SequencePlan, SynthParams, cameras_and_lights


class MocapParams(TaskParams):
    """Which part of a BVH capture drives a sequence, at the sequence's frame rate."""

    fps: float = Field(gt=0)
    start: int = Field(default=0, ge=0, description="first file frame")
    frames: int = Field(gt=0, description="sequence frames to take")


@task(version=1)
def motion_from_bvh(bvh: str, rest: RestBody, params: MocapParams) -> Motion:
    """Read a BVH file, resample it to `params.fps` and retarget it onto `rest`'s joints."""
    data = read_bvh(bvh)
    idx = resample(data.frames, 1.0 / data.frame_time, params.fps, params.start)[: params.frames]
    if len(idx) < params.frames:
        raise InputError(f"{bvh}: {params.frames} frames at {params.fps} fps need {params.frames / params.fps:.1f} s "
                         f"of capture after frame {params.start}, the file has {len(idx) / params.fps:.1f} s")
    m = retarget(data, rest.joints, frames=idx)
    return Motion(rotvecs=m.rotvecs, root=m.root, fps=params.fps)


@task(version=1)
def plan_from_motion(motion: Motion, params: SynthParams) -> SequencePlan:
    """A recipe's plan (camera, lights) with its poses and root path taken from a capture."""
    n = params.frames
    if len(motion.rotvecs) < n:
        raise InputError(f"motion has {len(motion.rotvecs)} frames, the recipe wants {n}")
    times = np.arange(n, dtype=np.float64) / params.fps
    xy = motion.root[:n, :2].astype(np.float64)
    K, R, t, lp, lr = cameras_and_lights(params, xy, times)
    return SequencePlan(rotvecs=motion.rotvecs[:n].astype(np.float32), root_xy=xy.astype(np.float32), K=K, R=R, t=t,
                        light_pos=lp, light_rgb=lr, times=times)
