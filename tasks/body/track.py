"""Passes over a whole pose track, beyond the thesis (whose chains walk each frame once).

- The return pass: a chain, having tracked its frames away from its initial pose
  (`fit_pose`, tasks/body/fit.py), walks them again towards it, in walks of 2 s each from
  the outward fit just beyond their window (flows/stages/body.py `return_walks`,
  BodySpec.return_window_s; 0: one walk from the chain's far end), so that the walks run
  beside the way out and beside each other instead of after it. Each frame is
  optimised twice under the same energy, E_pose with the return's fit of the neighbouring
  frame one step further out as the smoothing reference: from that neighbour's pose
  (`fit_pose` again) and from the frame's own outward fit (`refine_outward`); `return_pose`
  keeps the lower energy. A frame where the way out slipped into a wrong minimum (the body
  turned 30 deg with the legs making up for it) is so reached from the other side. The two
  optimisations are two nodes, which two workers run side by side. Where the lower of them
  still fits the silhouette poorly, `return_pose` searches all the pose's parameters
  together with CMA-ES (`search_pose`), which finds coordinated moves (the whole body
  turning back while the legs turn the other way) that no block of the kinematic tree
  makes alone, and refines by blocks from the best pose it found.
- `smooth_pose`: the track filtered over time, against the jumps where the return switched
  to a better fit, as far as each frame's silhouette allows.

Units and energies as in tasks/body/fit.py.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
from pydantic import Field, model_validator

from schemas.errors import InputError
from schemas.params import TaskParams
from schemas.task import task
from tasks.body.fit import PoseEnergy, PoseFit, PoseFitParams, _frame_energy, _result, _steps, optimise_pose
from tasks.body.keypoints import Keypoints
from tasks.body.rig import Rig
from tasks.body.silhouette import iou
from tasks.camera import Camera


@task(version=1)
class SearchParams(TaskParams):
    """The return pass's joint search (`search_pose`): CMA-ES over every free pose parameter,
    each scaled by its simplex step (PoseFitParams.step_rad, step_m)."""

    evals: int = Field(default=1500, ge=0, description="CMA-ES evaluations of the energy; 0: no search")
    sigma: float = Field(default=0.3, gt=0, description=(
        "CMA-ES' initial spread, in simplex steps (0.3: 2 degrees per rotation parameter, 1.2 cm of translation)"))
    below_iou: float = Field(default=0.95, ge=0, le=1, description=(
        "search only where the start's silhouette IoU (at the fitting resolution) is below this; 1: every frame"))
    seed: int = Field(default=0, ge=0, description="CMA-ES' random seed (the search is deterministic)")


def search_pose(energy: PoseEnergy, x0: np.ndarray, step: np.ndarray, params: SearchParams) -> np.ndarray:
    """The lowest-energy pose CMA-ES (Hansen's `cma`) samples around x0 within `params.evals`
    evaluations, over the parameters `energy` does not pin, each in units of `step` (the
    simplex steps: rad, m). Not itself a minimum: it is where the block refinement starts,
    in a basin the blocks alone do not reach (yoga frame 200: E_pose 8,867 -> 6,691, IoU 0.78
    -> 0.83 after the blocks, which from x0 alone stop at 8,857). numpy's global random state
    is left as it was."""
    free = np.asarray(sorted(set(range(energy.space.size)) - set(energy.fixed)))
    x0 = np.asarray(x0, np.float64)
    if params.evals == 0 or not len(free):
        return x0.copy()
    import cma

    scale = np.asarray(step, np.float64)[free]

    def at(y: np.ndarray) -> np.ndarray:
        z = x0.copy()
        z[free] = x0[free] + np.asarray(y) * scale
        return z

    state = np.random.get_state()  # cma seeds numpy's global generator
    try:
        es = cma.CMAEvolutionStrategy(np.zeros(len(free)), params.sigma, {
            "maxfevals": params.evals, "seed": params.seed + 1, "verbose": -9, "tolfun": 1e-3})
        es.optimize(lambda y: energy(at(y)))
        best = es.result.xbest
    finally:
        np.random.set_state(state)
    return at(best) if best is not None else x0.copy()


@task(version=1)
def refine_outward(rig: Rig, mask: np.ndarray, camera: Camera, prev: PoseFit, start: PoseFit, params: PoseFitParams,
                   keypoints: Keypoints | None = None) -> PoseFit:
    """Frame `params.frame` optimised from `start`, its fit on the way out, under the energy
    `fit_pose` gives it from `prev` (the return's fit of the neighbouring frame: the smoothing
    reference and E_contact's anchor): the return pass's second start. `seconds` and
    `evaluations` count `start`'s fit and this one. mask: (H, W) bool."""
    if start.frame != params.frame:
        raise InputError(f"refine_outward: the start is the fit of frame {start.frame}, expected frame {params.frame}")
    t0 = time.perf_counter()
    en, _ = _frame_energy(rig, mask, camera, prev, params, None, keypoints)
    x = optimise_pose(en, en.space.from_pose(start.root_translation, start.rotvecs), params)
    r = _result(en, x, params.frame, en.evals, time.perf_counter() - t0)
    return replace(r, evaluations=r.evaluations + start.evaluations, seconds=round(r.seconds + start.seconds, 3))


class ReturnParams(TaskParams):
    """The return pass's choice for frame `fit.frame` and, where the choice fits the silhouette
    poorly, its joint search."""

    fit: PoseFitParams
    search: SearchParams = SearchParams()


@task(version=2)
def return_pose(rig: Rig, mask: np.ndarray, camera: Camera, prev: PoseFit, neighbour: PoseFit, outward: PoseFit,
                params: ReturnParams, keypoints: Keypoints | None = None) -> PoseFit:
    """Frame `params.fit.frame`'s fit on the return pass: of its two optimisations under the
    same energy (`fit_pose`'s from `prev`, the return's fit of the neighbouring frame),
    `neighbour` (`fit_pose` from `prev`) and `outward` (`refine_outward` from its own fit on
    the way out), the lower energy, the first on a tie. So the return never ends above where
    the way out did, under this frame's energy.

    On yoga (299 frames, one initial pose at frame 0), against the way out alone: silhouette
    IoU 0.885 -> 0.903, MPJPE 79.4 -> 70.5 mm, PA-MPJPE 44.2 -> 38.2 mm; optimising only from
    the better of the two starts: 0.897, 77.8 mm, 41.3 mm; taking the outward fit optimised
    under its own way's energy (the outward neighbour as the reference, which would not wait
    for the return) as the second candidate: 0.886, 72.4 mm, 45.8 mm.

    Where the choice's silhouette IoU is below `params.search.below_iou`, `search_pose`
    searches every parameter together from it, the blocks refine from where it leads, and
    the lower energy is kept; the next frame of the walk starts from the result. On yoga
    (then the temporal filter): silhouette IoU 0.903 -> 0.920 (min 0.75 -> 0.79), MPJPE 69.6
    -> 61.7 mm, PA-MPJPE 37.8 -> 30.9 mm, searching below IoU 0.95 (0.9: 0.912, 64.0 mm,
    35.7 mm); searched from the outward fit instead of the choice, 0.906: the neighbour's fit
    stayed the lower in 166 of the 181 frames searched.

    `seconds` and `evaluations` of the result count every fit of the frame. mask: (H, W) bool."""
    fp = params.fit
    for name, fit in (("neighbour", neighbour), ("outward", outward)):
        if fit.frame != fp.frame:
            raise InputError(f"return_pose: the {name} candidate is the fit of frame {fit.frame}, expected frame {fp.frame}")
    best = outward if outward.energy < neighbour.energy else neighbour
    evals, seconds = neighbour.evaluations + outward.evaluations, neighbour.seconds + outward.seconds
    if params.search.evals and best.iou < params.search.below_iou:
        t0 = time.perf_counter()
        en, _ = _frame_energy(rig, mask, camera, prev, fp, None, keypoints)
        x = en.space.from_pose(best.root_translation, best.rotvecs)
        e = en(x)
        y = optimise_pose(en, search_pose(en, x, _steps(en.space, fp), params.search), fp)
        if en(y) < e:
            best = _result(en, y, fp.frame, 0, 0.0)
        evals, seconds = evals + en.evals, seconds + time.perf_counter() - t0
    return replace(best, evaluations=evals, seconds=round(seconds, 3))


class SmoothPoseParams(TaskParams):
    """Temporal smoothing of the automatic track: `fit` as the frames' fits were made (its
    energy scores the smoothed pose), `weights` over the window's frames, centre in the middle."""

    fit: PoseFitParams
    weights: tuple[float, ...] = Field(default=(1.0, 2.0, 3.0, 2.0, 1.0), min_length=1, description=(
        "weights of the frames around this one, an odd count, this frame in the middle"))
    max_iou_loss: float = Field(default=1.0, ge=0, le=1, description=(
        "the most silhouette IoU (at the fitting resolution) the filter may cost this frame away from jumps; where "
        "the weighted mean costs more, the pose moves 3/4, 1/2 or 1/4 of the way to it, or keeps its fit; 1 (the "
        "default): the mean always"))
    jump_m: float = Field(default=0.15, gt=0, description=(
        "[m] where the window's fits move a joint further than this from one frame to the next (a jump: the true "
        "yoga body moves at most 9 cm, a walk's feet up to 16 cm), the frame takes the whole mean, whatever it costs "
        "the silhouette: spreading jumps is what the filter is for"))

    @model_validator(mode="after")
    def _odd(self) -> "SmoothPoseParams":
        if len(self.weights) % 2 == 0 or min(self.weights) < 0 or sum(self.weights) <= 0:
            raise ValueError(f"smoothing weights must be an odd count of non-negative numbers with a positive sum, got {self.weights}")
        return self


def _largest_step(en: PoseEnergy, window: list[PoseFit]) -> float:
    """[m] the furthest any joint moves between consecutive fits of `window`."""
    if len(window) < 2:
        return 0.0
    joints = np.stack([en.poser.pose(f.root_translation, f.rotvecs).joints for f in window])  # (n, J, 3)
    return float(np.linalg.norm(np.diff(joints, axis=0), axis=2).max())


@task(version=2)
def smooth_pose(rig: Rig, mask: np.ndarray, camera: Camera, window: list[PoseFit], params: SmoothPoseParams,
                keypoints: Keypoints | None = None) -> PoseFit:
    """This frame's pose as the weighted mean of the pose parameters over `window`, the fits of
    the frames around it in order (as many as params.weights, this frame's in the middle; at
    the sequence's ends the end frame's fit repeated), stood on the floor as the fit stands
    its poses (beyond the thesis).

    Why: the return pass corrects the way out where it had slipped into a wrong minimum, and
    the frame where it switches jumps (yoga: a shin by 34 cm, the neck by 30 cm in 1/25 s, where
    the true body moves at most 9 cm), which the garment, dragged along, takes as an explosion.
    With (1, 2, 3, 2, 1) over yoga's return-pass fits: no joint moves over 15 cm between frames
    (it was 34 cm), the median frame's fastest joint 42 -> 23 mm (the truth: 20 mm), MPJPE
    70.4 -> 68.7 mm, PA-MPJPE 38.2 -> 37.2 mm, silhouette IoU 0.903 -> 0.901.

    Away from jumps (no joint moving more than `params.jump_m` between the window's frames),
    where the mean would cost the frame more than `params.max_iou_loss` of its silhouette IoU,
    the pose moves only part of the way towards it: a walk's legs swing through a silhouette
    in a few frames, and the mean of a stride's frames fits none of them. Guarding every frame
    so at 0.01 (frames under IoU 0.8 in brackets): walk 0.878 (6) -> 0.897 (0; unfiltered
    0.901), taiji 0.872 (21) -> 0.881 (3), yoga 0.903 (1) -> 0.904 (0); but on yoga 3 frames
    kept a joint jump over 15 cm (none with the plain mean, 14 unfiltered), and the T-shirt
    dragged along had 2 explosions and 4 flagged frames (none with the plain mean). With jumps
    filtered whole (`jump_m`), yoga 0.903 (1), and the T-shirt still one explosion and one
    flagged frame; walk, offline, 0.885 (5). So the plain mean is the default, and the
    allowance a choice for a track that no garment follows.

    The result's energy is this frame's E_pose with the centre fit as the smoothing reference
    (E_t then measures how far the smoothing moved it); `evaluations` and `seconds` add to the
    centre fit's. mask: (H, W) bool."""
    t0 = time.perf_counter()
    if len(window) != len(params.weights):
        raise InputError(f"smooth_pose: {len(window)} fits in the window, expected {len(params.weights)} (one per weight)")
    centre = window[len(window) // 2]
    if centre.frame != params.fit.frame:
        raise InputError(f"smooth_pose: the window's middle fit is frame {centre.frame}, expected frame {params.fit.frame}")
    en, _ = _frame_energy(rig, mask, camera, centre, params.fit, None, keypoints)
    w = np.asarray(params.weights, np.float64)
    xs = np.stack([en.space.from_pose(f.root_translation, f.rotvecs) for f in window])
    xc = xs[len(window) // 2]
    mean = (w[:, None] * xs).sum(axis=0) / w.sum()
    x = mean
    if params.max_iou_loss < 1 and _largest_step(en, window) <= params.jump_m:
        floor = iou(en.terms(xc)[-1], en.target.mask) - params.max_iou_loss
        x = xc
        for part in (1.0, 0.75, 0.5, 0.25):
            xp = xc + part * (mean - xc)
            if iou(en.terms(xp)[-1], en.target.mask) >= floor:
                x = xp
                break
    r = _result(en, x, params.fit.frame, en.evals, time.perf_counter() - t0)
    return replace(r, evaluations=centre.evaluations, seconds=round(r.seconds + centre.seconds, 3))


__all__ = ["ReturnParams", "SearchParams", "SmoothPoseParams", "refine_outward", "return_pose", "search_pose", "smooth_pose"]
