"""The filtered track realigned with each frame's silhouette (beyond the thesis).

The temporal filter (tasks/body/track.py `smooth_pose`) spreads the return pass's jumps over
a few frames, and in doing so moves every frame's pose off its own silhouette: the mean of a
walk's stride fits none of its frames. `realign_pose` starts from the filtered pose and runs one
short sweep of the blocks (no probes, no alternative starts), with the smoothing term E_t and
the feet's contact anchors measured from the filtered pose, so the silhouette is met again
where the mean cost it; and it moves no joint further than `RealignParams.move_m` from the
filtered pose, so the filter's work (no joint jumping between frames) stays done.

Then, where the frame has the detector's landmarks, the neck and head alone are refitted with
E_face (tasks/body/keypoints.py: the detected nose and ears against the fitted head's) and no
smoothing term: a head's silhouette barely shows which way it faces, and the chains, fitted
without E_face, leave it where the torso's few evaluations turned it (yoga: 37 deg from the
truth on average). The refit starts from the best few of a grid of nods and turns (63 seeds,
one evaluation each): on yoga the chains leave the head nodded 40-50 deg too far forward
through the first bends, beyond where the nose's robust cost pulls it back from one start.
The chains themselves stay without E_face: with it in every fit they took another path
(EnergyParams.face_weight), while here each frame's head is turned on its own and the rest of
the body keeps its track.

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
from tasks.body.joints import INDEX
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
    face_weight: float = Field(default=3.0, ge=0, description=(
        "E_face's weight in the head's refit after the sweep (EnergyParams.face_weight's units); 0: no head refit. "
        "On yoga (100 frames, the default seeds): 1.0 leaves the head 20.2 deg from the truth at silhouette IoU 0.9231, "
        "3.0 15.1 deg at 0.9226, 10.0 16.2 deg at 0.9210"))
    head_evals: int = Field(default=30, ge=4, description=(
        "energy evaluations of the head's refit from each start (after a compass search)"))
    head_probe_rad: float = Field(default=0.25, ge=0, description="the head refit's compass-search step [rad] (0: none)")
    head_nods_deg: tuple[float, ...] = Field(default=(-80.0, -60.0, -40.0, -20.0, 0.0, 20.0, 40.0, 60.0, 80.0),
                                             min_length=1, description=(
        "the seeds' nods of the head (about the axis from ear to ear) [deg], each shared equally by the neck and the head"))
    head_turns_deg: tuple[float, ...] = Field(default=(-90.0, -60.0, -30.0, 0.0, 30.0, 60.0, 90.0), min_length=1,
                                              description=(
        "the seeds' turns of the head (about its vertical) [deg], each shared equally by the neck and the head: the "
        "seeds are every nod with every turn, and the head_starts of them with the lowest energy are refitted"))
    head_starts: int = Field(default=5, ge=1, description=(
        "how many of the seeds are refitted (the lowest energies; the lowest after the refit is kept). On yoga "
        "(100 frames, E_face at weight 3) the head 15.1 deg from the truth, against 22.4 deg from five turns about "
        "its vertical alone (0, +-45, +-90 deg; at weight 1, 21.1 deg at weight 3 on half the frames): a head the "
        "chains left nodded 40-50 deg too far forward - a silhouette barely shows it - lies beyond the nose's robust "
        "cost, so only a start near the nod reaches it"))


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
    evals = en.evals
    if params.face_weight > 0 and keypoints is not None:
        x, n = _refit_head(rig, mask, camera, fit, fp, keypoints, x, params)
        evals += n
    r = _result(en, x, params.fit.frame, evals, time.perf_counter() - t0)
    return replace(r, evaluations=fit.evaluations + evals, seconds=round(r.seconds + fit.seconds, 3))


def _refit_head(rig: Rig, mask: np.ndarray, camera: Camera, fit: PoseFit, fp: PoseFitParams, keypoints: Keypoints,
                x: np.ndarray, params: RealignParams) -> tuple[np.ndarray, int]:
    """Parameters x with the neck's and head's refitted under E_pose + E_face (no smoothing
    term), and the evaluations it took; x itself where the detector saw no face. The starts are
    the lowest-energy `head_starts` of the seeds (every nod of `head_nods_deg` with every turn of
    `head_turns_deg`, one evaluation each, the earlier seed first on a tie)."""
    hp = fp.model_copy(update={"energy": fp.energy.model_copy(update={"face_weight": params.face_weight}),
                               "block_evals": params.head_evals, "probe_rad": params.head_probe_rad})
    en, _ = _frame_energy(rig, mask, camera, fit, hp, None, keypoints)
    kt = en.target.keypoints
    if kt is None or not kt.face_conf.any():
        return x, 0
    en.x_ref = None  # the filtered head is the one to correct
    space = en.space
    idx = space.indices("neck01") + space.indices("head")
    joints = [INDEX["neck01"], INDEX["head"]]
    t, r = space.to_pose(x, 0.0)
    seeds = []
    for nod in params.head_nods_deg:
        for turn in params.head_turns_deg:
            # shared by the neck and the head: each can take about half of a large nod within its limits
            turned = r.copy()
            turned[joints] += np.radians([nod, 0.0, turn]) / 2
            y = x.copy()
            y[idx] = space.from_pose(t, turned)[idx]
            seeds.append((en(y), y))
    seeds.sort(key=lambda s: s[0])  # stable: the earlier seed first on a tie
    best = None
    for _, y in seeds[: params.head_starts]:
        y = optimise_pose(en, y, hp, free=set(idx))
        e = en(y)
        if best is None or e < best[0]:
            best = (e, y)
    return best[1], en.evals


__all__ = ["RealignParams", "realign_pose"]
