"""Feet that stay where they stand.

A keyframed routine turns and re-poses the body about its pelvis, and each frame is then
stood on the floor by its lowest point; a standing foot slides over the floor as it does
(the yoga routine's stance foot slid ~40 cm into warrior 2 and ~60 cm into the tree). No
actor moves like that, and a body fit that keeps its feet still is then penalised for
being right. `plant_feet` moves the root horizontally so that the feet on the floor keep
their place: while both stand, the body turns about the point between them; while one
stands, about that foot; a lifted foot moves freely and lands where the motion takes it.

The contacts are tracked on a fine time grid of its own (`step_s`), not the sequence's
frames, so that a sequence and its low-frame-rate `-small` version walk the same path.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from pydantic import Field

from schemas.errors import InputError
from schemas.params import TaskParams
from schemas.task import task
from tasks.body.joints import joint_index
from tasks.body.model import BodyModel, Pose
from tasks.synth.recipes import SequencePlan, SynthParams, cameras_and_lights, motion_at


class PlantParams(TaskParams):
    synth: SynthParams = Field(description="the recipe whose motion is re-sampled on the fine grid (`plant_feet` set)")
    step_s: float = Field(default=0.02, gt=0, le=0.2, description="time step of the contact tracking [s]")
    contact_m: float = Field(
        default=0.02, gt=0, description="a foot whose lowest point is within this height [m] of the body's lowest point stands"
    )
    batch: int = Field(default=64, ge=1, description="poses per body forward pass")


@dataclasses.dataclass(frozen=True)
class FootTrack:
    """Per fine-grid time (M,): times [s]; height (M, 2) float32 [m] of each foot's lowest point
    above the body's lowest point (left, right); centre (M, 2, 2) float32 [m], each foot's
    vertex centroid in the floor plane, before any correction."""

    times: np.ndarray
    height: np.ndarray
    centre: np.ndarray


def track_feet(body: BodyModel, params: PlantParams, duration: float) -> FootTrack:
    """Pose the recipe's motion every `step_s` seconds over [0, duration] and measure the feet."""
    p = params.synth
    m = int(np.floor(duration / params.step_s + 1e-9)) + 1
    times = np.arange(m, dtype=np.float64) * params.step_s
    if times[-1] < duration - 1e-9:
        times = np.append(times, duration)
    rot, xy = motion_at(p, times, duration)
    parts = body.body_part
    feet = [parts == joint_index("foot.L"), parts == joint_index("foot.R")]
    height = np.zeros((len(times), 2), np.float32)
    centre = np.zeros((len(times), 2, 2), np.float32)
    for a in range(0, len(times), params.batch):
        b = min(a + params.batch, len(times))
        out = body.forward(p.shape, [Pose(np.array([xy[i, 0], xy[i, 1], 0.0], np.float32), rot[i]) for i in range(a, b)])
        v = out.vertices
        low = v[:, :, 2].min(axis=1)
        for k, sel in enumerate(feet):
            height[a:b, k] = v[:, sel, 2].min(axis=1) - low
            centre[a:b, k] = v[:, sel, :2].mean(axis=1)
    return FootTrack(times=times, height=height, centre=centre)


def plant_offsets(track: FootTrack, contact_m: float) -> np.ndarray:
    """`(M, 2) float64` [m]: the root's horizontal correction at each track time, zero at the
    start (`plant_feet` then centres the range it spans). Between consecutive times one foot
    standing at both, the pivot, stays where it is: the previous pivot while it stands, unless
    the motion moves the other standing foot less than half as much (a step out from it, a
    weight shift onto it); when no foot stands at both (a hand or knee is lowest, or the feet
    swap in one step), the lower foot at the later time."""
    stand = track.height < contact_m
    c = track.centre.astype(np.float64)
    off = np.zeros((len(track.times), 2))
    pivot = -1
    for i in range(1, len(off)):
        d = c[i - 1] - c[i]  # (2 feet, 2): how far the motion moves each foot
        use = stand[i - 1] & stand[i]
        if use.any():
            moved = np.where(use, np.linalg.norm(d, axis=1), np.inf)
            best = int(np.argmin(moved))
            if pivot < 0 or not use[pivot] or moved[best] < 0.5 * moved[pivot]:
                pivot = best
        else:
            pivot = int(np.argmin(track.height[i]))
        off[i] = off[i - 1] + d[pivot]
    return off


@task(version=1)
def plant_feet(plan: SequencePlan, body: BodyModel, params: PlantParams) -> SequencePlan:
    """`plan` with its root path `root_xy` (N, 2) [m] corrected so that standing feet do not
    slide, and its cameras re-aimed for that path (a following camera follows it)."""
    p = params.synth
    if not p.plant_feet:
        raise InputError("plant_feet: params.synth.plant_feet is false; the plan needs no correction")
    n = len(plan.times)
    if n != p.frames:
        raise InputError(f"plant_feet: the plan has {n} frames, its recipe {p.frames}")
    if n < 2:
        return plan
    track = track_feet(body, params, float(plan.times[-1]))
    off = plant_offsets(track, params.contact_m)
    off -= (off.min(axis=0) + off.max(axis=0)) / 2  # the routine's footprint centred where the recipe stands
    xy = plan.root_xy.astype(np.float64) + np.stack([np.interp(plan.times, track.times, off[:, k]) for k in (0, 1)], axis=1)
    K, R, t, lp, lr = cameras_and_lights(p, xy, plan.times)
    return dataclasses.replace(plan, root_xy=xy.astype(np.float32), K=K, R=R, t=t, light_pos=lp, light_rgb=lr)


__all__ = ["FootTrack", "PlantParams", "plant_feet", "plant_offsets", "track_feet"]
