"""Per-joint keyframe edits as local corrections of the automatic track (thesis §4.4).

The thesis uses a per-joint key frame "as a guiding constraint in an additional pose
optimization iteration": linear interpolation between the key frame and the last estimate
steers the smoothing term. Re-running the tracking chain from the corrected pose would carry
any correction, however small, into every later frame, and the silhouette tracker is not
contractive: on yoga, a 0.1 rad turn of one forearm at frame 149 moved the head of frame 170
by 50 deg and the root by 10 cm, while the silhouette fitted no better. So `refit_pose` is
that additional iteration, one frame at a time: it polishes the track's own fit of the frame
(no restarts, small simplex steps: `POLISH`), keeps the other joints near it (the smoothing
term's reference is the track's pose) and moves the keyframe's joints by the correction the
user made at the key frame (key minus the track's fit there): fully at the key frame, where
they are pinned, and linearly less over `span` frames on either side, so that a moving joint
keeps its motion. The frames further away keep the track's fits, so the edit recomputes only
what those frames feed. On yoga (a 0.1 rad forearm correction at frame 149, 13 frames either
side) the refits kept every other joint within 0.06 rad of the track (0.105 on the last
frame) and the root within 9 mm, the silhouette IoU as good or better, at 0.9 s per 1080p
frame. A keyframe with `carry` also
restarts the tracking from its corrected pose (flows/stages/body.py), for a failure the
tracker would otherwise keep.
"""

from __future__ import annotations

import time

import numpy as np
from pydantic import Field

from schemas.edits import PoseKeyframe
from schemas.errors import InputError
from schemas.params import TaskParams
from schemas.task import task
from tasks.body.fit import PoseEnergy, PoseFit, PoseFitParams, Target, _guide, _result, optimise_pose
from tasks.body.keypoints import Keypoints
from tasks.body.rig import Poser, Rig
from tasks.body.space import make_space
from tasks.camera import Camera


#: a refit polishes the track's pose: no restarts (compass probe, straightened limbs, reach,
#: hip hinge), one sweep of small simplex steps
POLISH = {"probe_rad": 0.0, "straighten": False, "reach": False, "hinge": False, "step_rad": 0.04, "step_m": 0.01, "sweeps": 1}


class RefitParams(TaskParams):
    """A frame's refit towards a per-joint keyframe: `fit` (its frame, energy and optimiser;
    `fit.guide_frame` the keyframe's frame) and `span`, the frames on either side of the
    keyframe that it steers."""

    fit: PoseFitParams
    span: int = Field(ge=0, description="frames on either side of the keyframe that it steers")


def steer_weight(gap: int, span: int) -> float:
    """How far a frame `gap` frames from a keyframe is steered towards it: 1 at the keyframe,
    falling linearly to 0 at `span` + 1 frames."""
    if gap < 0 or span < 0:
        raise InputError(f"steer_weight: gap {gap} and span {span}, expected both >= 0")
    return max(0.0, 1.0 - gap / (span + 1))


@task(version=1)
def refit_pose(rig: Rig, mask: np.ndarray, camera: Camera, track: PoseFit, keyed: PoseFit, guide: PoseKeyframe,
               params: RefitParams, keypoints: Keypoints | None = None) -> PoseFit:
    """The pose of frame `params.fit.frame` refitted from `track` (the automatic track's fit of
    the frame) with the joints that `guide` (a keyframe at `params.fit.guide_frame`) names moved
    by its correction of `keyed` (the track's fit at the keyframe), scaled by `steer_weight`.
    mask: (H, W) bool."""
    t0 = time.perf_counter()
    p = params.fit
    if p.guide_frame is None:
        raise InputError("refit_pose: params.fit.guide_frame is None, expected the keyframe's frame")
    if track.frame != p.frame:
        raise InputError(f"refit_pose: the track's fit is of frame {track.frame}, expected frame {p.frame}")
    if keyed.frame != p.guide_frame:
        raise InputError(f"refit_pose: the keyed fit is of frame {keyed.frame}, expected the keyframe's {p.guide_frame}")
    if guide.frame != p.guide_frame:
        raise InputError(f"refit_pose: the keyframe is at frame {guide.frame}, expected frame {p.guide_frame}")
    gap = abs(p.guide_frame - p.frame)
    w = steer_weight(gap, params.span)
    if w == 0:
        raise InputError(f"refit_pose: frame {p.frame} is {gap} frames from the keyframe at {p.guide_frame}, "
                         f"beyond its span of {params.span}")
    target = Target(mask, camera, p.frame, p.energy.fit_height, keypoints, p.energy)
    poser = Poser(rig)
    space = make_space(rig.heads, p.energy.floor)
    x_ref = space.from_pose(track.root_translation, track.rotvecs)
    x_key = space.from_pose(keyed.root_translation, keyed.rotvecs)
    fixed: dict[int, float] = {}
    for i, v in _guide(space, guide).items():
        if gap == 0:
            fixed[i] = v
        else:
            x_ref[i] += w * (v - x_key[i])
    en = PoseEnergy(rig, poser, space, target, p.energy, x_ref, fixed)
    if space.floor and p.energy.contact_weight > 0:
        en.anchor(track)  # the feet that stand in the track's pose stay where they stand
    x0 = x_ref.copy()
    for i, v in fixed.items():
        x0[i] = v
    x = optimise_pose(en, x0, p)
    return _result(en, x, p.frame, en.evals, time.perf_counter() - t0)


__all__ = ["POLISH", "RefitParams", "refit_pose", "steer_weight"]
