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

Planted feet alone do not make a routine an actor could hold: interpolated key poses keep
the pelvis where the recipe put it, so the forward fold held its centre of mass 21-28 cm
ahead of its feet, the lift into the tree 16-40 cm beside the standing foot, the step out of
the fold up to 54 cm (measured from above, outside the convex hull of the vertices on the
floor). With `balance` (SynthParams) the pelvis moves over the support first - a hip
strategy: both legs swing about their hips by the same rotation, each foot turned back so it
stays flat, and planting then carries the rest of the body over the feet. The shift is
solved on the fine grid for the centre of mass to lie `balance_margin` inside the support
(or at its centre, where it is narrower) and smoothed in time, so that the weight moves
onto the standing foot before the other one lifts, as a real actor's does.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
from pydantic import Field

from schemas.errors import InputError
from schemas.params import TaskParams
from schemas.task import task
from scipy.ndimage import gaussian_filter1d, maximum_filter1d
from scipy.spatial.transform import Rotation

from tasks.body.support import hull_halfplanes
from tasks.body.joints import J, PARENTS, joint_index
from tasks.body.model import BodyModel, Pose
from tasks.body.rig import joint_transforms
from tasks.synth.recipes import SequencePlan, SynthParams, cameras_and_lights, motion_at


class PlantParams(TaskParams):
    synth: SynthParams = Field(description="the recipe whose motion is re-sampled on the fine grid (`plant_feet` set)")
    step_s: float = Field(default=0.02, gt=0, le=0.2, description="time step of the contact tracking [s]")
    contact_m: float = Field(
        default=0.02, gt=0, description="a foot whose lowest point is within this height [m] of the body's lowest point stands"
    )
    batch: int = Field(default=64, ge=1, description="poses per body forward pass")
    balance_margin: float = Field(
        default=0.02, ge=0, description="with `balance`: the centre of mass [m] kept at least this far inside the support "
                                        "polygon seen from above (at its centre where the polygon is narrower)")
    balance_smooth_s: float = Field(
        default=0.3, gt=0, description="with `balance`: std. dev. [s] of the temporal smoothing of the pelvis shift")
    balance_contact_m: float = Field(
        default=0.05, gt=0, description="with `balance`: vertices this near the floor [m] in the motion as keyed bear weight "
                                        "(a foot sliding out into a wide stance skims the floor: its toes carry some)")
    balance_max_m: float = Field(default=0.3, gt=0, description="with `balance`: the largest pelvis shift [m]")
    balance_iterations: int = Field(default=10, ge=1, le=50, description="with `balance`: shift updates on the fine grid")


@dataclasses.dataclass(frozen=True)
class FootTrack:
    """Per fine-grid time (M,): times [s]; height (M, 2) float32 [m] of each foot's lowest point
    above the body's lowest point (left, right); centre (M, 2, 2) float32 [m], each foot's
    vertex centroid in the floor plane, before any correction."""

    times: np.ndarray
    height: np.ndarray
    centre: np.ndarray


def _measure(body: BodyModel, params: PlantParams, times: np.ndarray, rot: np.ndarray, xy: np.ndarray,
             support: np.ndarray | None = None) -> tuple[FootTrack, np.ndarray, np.ndarray]:
    """Pose (rot, xy) at `times` (M,) and measure the feet; also which vertices are within
    `balance_contact_m` of the floor (M, V) bool, and with `support` (M, V) bool each pose's centre-of-mass correction (M, 2)
    [m] over those vertices (`support_shift`; zeros without)."""
    p = params.synth
    parts = body.body_part
    feet = [parts == joint_index("foot.L"), parts == joint_index("foot.R")]
    height = np.zeros((len(times), 2), np.float32)
    centre = np.zeros((len(times), 2, 2), np.float32)
    shift = np.zeros((len(times), 2))
    floor = np.zeros((len(times), len(parts)), bool)
    for a in range(0, len(times), params.batch):
        b = min(a + params.batch, len(times))
        out = body.forward(p.shape, [Pose(np.array([xy[i, 0], xy[i, 1], 0.0], np.float32), rot[i]) for i in range(a, b)])
        v = out.vertices
        low = v[:, :, 2].min(axis=1)
        floor[a:b] = v[:, :, 2] - low[:, None] < params.balance_contact_m
        for k, sel in enumerate(feet):
            height[a:b, k] = v[:, sel, 2].min(axis=1) - low
            centre[a:b, k] = v[:, sel, :2].mean(axis=1)
        if support is not None:
            for i in range(b - a):
                shift[a + i] = support_shift(v[i, :, :2], v[i, support[a + i], :2], params.balance_margin)
    return FootTrack(times=times, height=height, centre=centre), floor, shift


def _grid(params: PlantParams, duration: float) -> np.ndarray:
    m = int(np.floor(duration / params.step_s + 1e-9)) + 1
    times = np.arange(m, dtype=np.float64) * params.step_s
    if times[-1] < duration - 1e-9:
        times = np.append(times, duration)
    return times


def support_shift(points: np.ndarray, support: np.ndarray, margin: float) -> np.ndarray:
    """`(2,) float64` [m]: the smallest move of the centre of mass (the mean of the body's
    vertices `points` (V, 2) in the floor plane, as E_balance of the body fit takes it) that
    puts it `margin` inside the support - the convex hull of `support` (S, 2), the vertices on
    the floor - found by projecting onto the hull's edges moved in by `margin`; where the hull
    is too narrow for that, the move to its centroid. Zero when the centre already lies so
    deep, or when the support has no area."""
    com = points.mean(axis=0).astype(np.float64)
    if len(support) < 3:
        return np.zeros(2)
    hull = cv2.convexHull(support.astype(np.float32)).reshape(-1, 2).astype(np.float64)
    if len(hull) < 3:
        return np.zeros(2)
    n, off = hull_halfplanes(hull)
    x = com.copy()
    for _ in range(100):  # cyclic projection onto the half-planes n x <= off - margin
        over = n @ x - off + margin
        k = int(np.argmax(over))
        if over[k] <= 1e-6:
            return x - com
        x -= over[k] * n[k]
    return hull.mean(axis=0) - com  # no point lies `margin` inside: as deep as it gets


_HIPS = (joint_index("upperleg01.L"), joint_index("upperleg01.R"))
_FEET = (joint_index("foot.L"), joint_index("foot.R"))


def swing_legs(rotvecs: np.ndarray, shift: np.ndarray, heads: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """`(N, J, 3) float32`: `rotvecs` (N, J, 3) [rad] with each leg swung about its hip by the
    smallest rotation that moves its ankle by -shift (N, 2) [m] in the floor plane relative to
    the pelvis (its distance to the hip kept, so a straight leg slants and the pelvis sinks a
    little), scaled by the leg's `weight` (N, 2) in [0, 1] (1 for a standing leg, 0 for one in
    the air), and the foot turned back to its orientation before: the soles stay as flat as
    they were. With the feet planted, the pelvis then moves by `shift`. heads (J, 3) [m], the
    rest joint positions."""
    r = np.asarray(rotvecs, np.float64).copy()
    s = np.asarray(shift, np.float64)
    w = np.asarray(weight, np.float64)
    if r.ndim != 3 or r.shape[1:] != (J, 3) or s.shape != (len(r), 2) or w.shape != (len(r), 2):
        raise InputError(f"swing_legs needs rotvecs (N, {J}, 3), shift (N, 2) and weight (N, 2), "
                         f"got {r.shape}, {s.shape} and {w.shape}")
    h = np.asarray(heads, np.float64)
    for i in np.flatnonzero(np.linalg.norm(s, axis=1) > 1e-9):
        GR, Gt = joint_transforms(h, np.zeros(3), r[i])
        at = np.einsum("jab,jb->ja", GR, h) + Gt  # posed joint positions
        for k, (hip, foot) in enumerate(zip(_HIPS, _FEET)):
            if w[i, k] <= 0:
                continue
            v = at[foot] - at[hip]
            u_h = v[:2] - s[i]
            u = np.array([u_h[0], u_h[1], -np.sqrt(max(v @ v - u_h @ u_h, 0.25 * (v @ v)))])
            axis = np.cross(v, u)
            angle = np.arctan2(np.linalg.norm(axis), v @ u) * w[i, k]
            if np.linalg.norm(axis) < 1e-12:
                continue
            T = Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle).as_matrix()
            P = GR[PARENTS[hip]]  # the world rotation T about the hip, in the hip's parent's axes
            r[i, hip] = Rotation.from_matrix(P.T @ T @ P @ Rotation.from_rotvec(r[i, hip]).as_matrix()).as_rotvec()
            F = GR[PARENTS[foot]]  # the foot's parent turned by T: turn the foot back by T^-1
            r[i, foot] = Rotation.from_matrix(F.T @ T.T @ F @ Rotation.from_rotvec(r[i, foot]).as_matrix()).as_rotvec()
    return r.astype(np.float32)


def stance_weight(track: FootTrack, params: PlantParams) -> np.ndarray:
    """`(M, 2) float64` in [0, 1]: 1 while a foot stands and for `2 balance_smooth_s` around,
    easing to 0 in the air (a leg swings with the pelvis shift only while its foot is down)."""
    n = int(round(2 * params.balance_smooth_s / params.step_s))
    stand = maximum_filter1d((track.height < params.contact_m).astype(np.float64), 2 * n + 1, axis=0, mode="nearest")
    return np.clip(gaussian_filter1d(stand, n / 2, axis=0, mode="nearest") * 2 - 1, 0, 1) ** 0.5 if n else stand


def balance_shift(body: BodyModel, params: PlantParams, times: np.ndarray, rot: np.ndarray, xy: np.ndarray,
                  heads: np.ndarray, weight: np.ndarray, support: np.ndarray) -> np.ndarray:
    """`(M, 2) float64` [m]: the pelvis shift at each fine-grid time that puts the centre of
    mass over the support (`support_shift` over the vertices `support` (M, V) bool that stand on
    the floor in the motion as keyed, wherever the shift moves them), smoothed with `balance_smooth_s`: per iteration
    the remaining correction, divided by how much of the body the legs' swing carries (~0.8),
    is added and the sum smoothed; at most `balance_max_m`."""
    d = np.zeros((len(times), 2))
    sigma = params.balance_smooth_s / params.step_s
    for _ in range(params.balance_iterations):
        r = _measure(body, params, times, swing_legs(rot, d, heads, weight), xy, support)[2]
        d = gaussian_filter1d(d + r / 0.8, sigma, axis=0, mode="nearest")
        size = np.linalg.norm(d, axis=1, keepdims=True)
        d *= np.minimum(1.0, params.balance_max_m / np.maximum(size, 1e-12))
    return d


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


@task(version=2)
def plant_feet(plan: SequencePlan, body: BodyModel, params: PlantParams) -> SequencePlan:
    """`plan` with its root path `root_xy` (N, 2) [m] corrected so that standing feet do not
    slide, and its cameras re-aimed for that path (a following camera follows it); with the
    recipe's `balance`, first its legs swung so that the body stands over its feet
    (`balance_shift`; the plan's rotvecs change)."""
    p = params.synth
    if not p.plant_feet:
        raise InputError("plant_feet: params.synth.plant_feet is false; the plan needs no correction")
    n = len(plan.times)
    if n != p.frames:
        raise InputError(f"plant_feet: the plan has {n} frames, its recipe {p.frames}")
    if n < 2:
        return plan
    duration = float(plan.times[-1])
    times = _grid(params, duration)
    rot, xy0 = motion_at(p, times, duration)
    rotvecs = plan.rotvecs
    if p.balance:
        heads = body.forward(p.shape, [Pose.rest()]).joints[0]
        track, support, _ = _measure(body, params, times, rot, xy0)
        weight = stance_weight(track, params)
        d = balance_shift(body, params, times, rot, xy0, heads, weight, support)
        rot = swing_legs(rot, d, heads, weight)
        at = lambda a: np.stack([np.interp(plan.times, times, a[:, k]) for k in (0, 1)], axis=1)  # noqa: E731
        rotvecs = swing_legs(plan.rotvecs, at(d), heads, at(weight))
    track = _measure(body, params, times, rot, xy0)[0]
    off = plant_offsets(track, params.contact_m)
    off -= (off.min(axis=0) + off.max(axis=0)) / 2  # the routine's footprint centred where the recipe stands
    xy = plan.root_xy.astype(np.float64) + np.stack([np.interp(plan.times, track.times, off[:, k]) for k in (0, 1)], axis=1)
    K, R, t, lp, lr = cameras_and_lights(p, xy, plan.times)
    return dataclasses.replace(plan, rotvecs=rotvecs, root_xy=xy.astype(np.float32), K=K, R=R, t=t, light_pos=lp, light_rgb=lr)


__all__ = ["FootTrack", "PlantParams", "balance_shift", "plant_feet", "plant_offsets", "support_shift", "swing_legs"]
