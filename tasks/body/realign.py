"""The filtered track realigned with each frame's silhouette (beyond the thesis).

The temporal filter (tasks/body/track.py `smooth_pose`) spreads the return pass's jumps over
a few frames, and in doing so moves every frame's pose off its own silhouette: the mean of a
walk's stride fits none of its frames. `realign_pose` starts from the filtered pose and runs one
short sweep of the blocks (no probes, no alternative starts), with the smoothing term E_t and
the feet's contact anchors measured from the filtered pose, so the silhouette is met again
where the mean cost it; and it moves no joint further than `RealignParams.move_m` from the
filtered pose, so the filter's work (no joint jumping between frames) stays done.

It is a node of its own, after the filter, so that changing it recomputes only it and what
reads the body, never the chains before it.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
from pydantic import Field

from schemas.params import TaskParams
from schemas.task import task
from tasks.body.fit import PoseFit, PoseFitParams, _frame_energy, _result, optimise_pose
from tasks.body.keypoints import Keypoints
from tasks.body.rig import Rig
from tasks.camera import Camera


class RealignParams(TaskParams):
    """`fit`: the frame's fit settings (its energy); `evals`: energy evaluations per block of
    the one sweep; `move_m`: the most [m] any joint may move from the filtered pose."""

    fit: PoseFitParams
    evals: int = Field(default=24, ge=4, description="energy evaluations per block in the one sweep of the blocks")
    move_m: float = Field(default=0.05, gt=0, description=(
        "[m] no joint moves further than this from the filtered pose: where the refit would, the pose goes 3/4, "
        "1/2 or 1/4 of the way, or keeps the filtered pose"))


@task(version=1)
def realign_pose(rig: Rig, mask: np.ndarray, camera: Camera, fit: PoseFit, params: RealignParams,
                 keypoints: Keypoints | None = None) -> PoseFit:
    """Frame `params.fit.frame`'s filtered pose `fit` refitted to its silhouette (mask: (H, W)
    bool) and keypoints, held within `params.move_m` [m] of it per joint. The result's energy
    is E_pose with the filtered pose as the smoothing reference; `evaluations` and `seconds`
    add to the filtered fit's."""
    t0 = time.perf_counter()
    fp = params.fit.model_copy(update={"sweeps": 1, "block_evals": params.evals, "probe_rad": 0.0,
                                       "straighten": False, "reach": False, "hinge": False})
    en, x0 = _frame_energy(rig, mask, camera, fit, fp, None, keypoints)
    x1 = optimise_pose(en, x0, fp)
    start = en.pose(x0)[3].joints
    x = x0
    for part in (1.0, 0.75, 0.5, 0.25):
        xp = x0 + part * (x1 - x0)
        if float(np.linalg.norm(en.pose(xp)[3].joints - start, axis=1).max()) <= params.move_m:
            x = xp
            break
    r = _result(en, x, params.fit.frame, en.evals, time.perf_counter() - t0)
    return replace(r, evaluations=fit.evaluations + en.evals, seconds=round(r.seconds + fit.seconds, 3))


__all__ = ["RealignParams", "realign_pose"]
