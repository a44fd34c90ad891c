"""Body shape and pose from silhouettes (thesis ch. 4).

- `initial_pose`: the user's initial pose Φα at a reference frame (a preset of the pose
  library plus per-joint overrides, §4.4), aligned to the silhouette automatically: root
  translation, rotation about the vertical and (through the root's depth) scale.
- `estimate_shape`: E_shape = E_s + α E_h (Eq. 4.1-4.3) by Nelder-Mead, first over anny's
  MACRO phenotypes, then over the MICRO local changes (§4.2.2), the reference pose refined
  between the stages.
- `fit_pose`: per frame E_pose = E_s + β E_t + γ E_i (Eq. 4.4-4.6) from the neighbouring
  frame's pose (§4.3), the joints a keyframe edit pins guided towards it (§4.4).

The passes over a whole track beyond the thesis (the return pass, the temporal filter) are in
tasks/body/track.py.

Beyond the thesis, each with its weight in EnergyParams (0 turns it off): E_box, the bounding
box of the silhouette; E_reach, an arm behind the chest; and, where the frame has keypoints
from the pose detector, E_kp (their 2D positions), E_depth (their front/back order about
the hips), E_turn (their 3D shoulder and hip lines seen from above: the body's turn about
the vertical) and E_lean (their hips-to-shoulders line seen from the side: the trunk's lean
towards or away from the camera), tasks/body/keypoints.py; and, where the actor stands on a known floor,
E_contact: of the feet that stood in the previous frame, one - the pivot - stays where it
stood (the cheapest counts, so the other may swivel, drag or lift); and E_balance: the centre
of mass, seen from above, stays inside the polygon the floor contacts span (a silhouette
barely sees the body lean towards or away from the camera; a standing actor cannot lean far
without falling). The synthetic routines are not balanced everywhere (their fold, their step
into warrior 2 and their tree hold the centre of mass 15-57 cm off the support): on yoga
E_balance still lowers the fold's errors, and in warrior 2 and the tree it lowers MPJPE but
raises PA-MPJPE (the hips go over the standing foot, the routine's do not).

The block optimiser starts each limb three ways and keeps the best: where it was, straightened
(a limb bent towards the camera looks like a shorter straight one) and straightened towards
where its hand or foot was (`straight_reach`: rising arms had bent their elbows 17-21 cm
towards the camera with the hands in place). The silhouettes compare like with like: the
proxy mesh is inflated by how far decimation cut inside the body, and the masks' half-covered
fitting pixels are split evenly (tasks/body/silhouette.py); with both biases (-1.4 % of area
each) the fit stood the body ~5 cm nearer the camera.

Units: E_s and E_h in pixels at the fitting resolution (tasks/body/silhouette.py); E_t in
the thesis' form Σ exp(δ|φ_t - φ_ref|) - 1 over the pose parameters (radians; the root
translation counts `trans_weight` rad per metre); E_i in metres of penetration summed over
the proxy vertices (capsule proxies of the body parts, as SMPLify does).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
from pydantic import Field, model_validator
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation

from schemas.edits import PoseKeyframe
from schemas.errors import InputError
from schemas.params import TaskParams
from schemas.task import task
from tasks.body.joints import INDEX, JOINT_LIMITS, MAJOR_JOINTS, PARENTS, J, joint_index, within_limits
from tasks.body.keypoints import _HIP_JOINTS, _SHOULDER_JOINTS, HAND_LANDMARKS, Keypoints, KeypointTerms, face_points
from tasks.body.model import LOCAL_CHANGE_RANGE, MICRO_CHANGES, PHENOTYPES, BodyModel, Pose, Shape
from tasks.body.kernels import KernelPoser, PoseTerms
from tasks.body.rig import Poser, Rig, RigParams, build_rig, surface_normals
from tasks.body.silhouette import FitView, Rasteriser, downscale_mask, fit_view, height_mismatch, iou, mismatch, rasterise, vertical_extent
from tasks.body.space import PoseSpace, make_space
from tasks.camera import Camera

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------------------
# results
@dataclass(frozen=True)
class PoseFit:
    """A fitted pose of one frame: root_translation (3,) float32 [m]; rotvecs (J, 3) float32
    [rad] (MAJOR_JOINTS order); frame; energy and its terms (E_s, E_t, E_i in their units,
    see the module doc); iou of the proxy silhouette at the fitting resolution; evaluations
    of the energy; seconds the fit took."""

    root_translation: np.ndarray
    rotvecs: np.ndarray
    frame: int
    energy: float
    e_s: float
    e_t: float
    e_i: float
    iou: float
    evaluations: int
    seconds: float

    def pose(self) -> Pose:
        return Pose(self.root_translation, self.rotvecs)


@dataclass(frozen=True)
class ShapeFit:
    """The estimated shape and the reference frame's refined pose: shape; frame;
    root_translation (3,) float32 [m]; rotvecs (J, 3) float32 [rad]; energies (E_shape summed
    over the views) before and after each stage (macro, micro); iou of the reference frame;
    evaluations; seconds; the frames E_shape saw (the reference first) and each one's IoU."""

    shape: Shape
    frame: int
    root_translation: np.ndarray
    rotvecs: np.ndarray
    energy_initial: float
    energy_macro: float
    energy_micro: float
    iou: float
    evaluations: int
    seconds: float
    views: tuple[int, ...] = ()
    view_iou: tuple[float, ...] = ()


@dataclass(frozen=True)
class FittedBody:
    """The fitted body of one frame (same fields as the synthetic BodyFrame): vertices,
    normals (V, 3) float32 [m]; joints (J, 3) float32 [m]; root_translation (3,) float32
    [m]; rotvecs (J, 3) float32 [rad]."""

    vertices: np.ndarray
    normals: np.ndarray
    joints: np.ndarray
    root_translation: np.ndarray
    rotvecs: np.ndarray


# --------------------------------------------------------------------------------------
# params
class EnergyParams(TaskParams):
    """The pose energy's constants (thesis §4.3.1) and the fitting resolution."""

    fit_height: int = Field(default=540, ge=64, description="fitting resolution: the frame scaled to this height [px]")
    floor: bool = Field(default=True, description="the actor stands on the world's z = 0 plane (synthetic scenes); False: root height free")
    beta: float = Field(default=20.0, ge=0, description="weight of E_t [px per unit]; not given in the thesis")
    delta: float = Field(default=2.5, gt=0, description="δ of Eq. 4.5")
    gamma: float = Field(default=500.0, ge=0, description="γ of Eq. 4.6 [px per metre of penetration]")
    trans_weight: float = Field(default=2.0, gt=0, description="root translation in E_t: rad per metre")
    limit_weight: float = Field(default=1e4, ge=0, description="penalty [px per rad] for leaving a joint's limits")
    extent_weight: float = Field(default=30.0, ge=0, description=(
        "beyond the thesis: weight [px per px] of E_box, the thesis' E_h (Eq. 4.3) extended to all four sides "
        "of the silhouette's bounding box; a hand or foot the model does not reach costs more than its few pixels"))
    reach_weight: float = Field(default=2000.0, ge=0, description=(
        "beyond the thesis: weight [px per unit] of E_reach, an elbow or wrist behind the chest's frontal plane "
        "(see the module doc); 0: off"))
    reach_behind: float = Field(default=0.3, ge=0, le=1, description=(
        "E_reach starts where the shoulder-to-elbow or shoulder-to-wrist direction points this far behind the "
        "chest's frontal plane (the sine of the angle; 0.3: 17 degrees)"))
    keypoint_weight: float = Field(default=2.0, ge=0, description=(
        "beyond the thesis: weight of E_kp, the detected 2D keypoints (tasks/body/keypoints.py) [px per px²]; "
        "0: off. Used only where the frame has keypoints"))
    hand_weight: float = Field(default=1.0, ge=0, description=(
        "beyond the thesis: weight of E_hand, the fitted hands' centres against the detected hands (the mean of "
        "each hand's index and pinky landmarks) [px per px², with E_kp's σ]; 0: off"))
    face_weight: float = Field(default=0.0, ge=0, description=(
        "beyond the thesis: weight of E_face, the fitted head's nose tip and ears against the detected ones "
        "[px per px², with E_kp's σ]: the silhouette of a head barely shows which way it faces. 0 (off) in the "
        "chains: with it at 1 in every fit (and the neck and head a block of their own) yoga's head came within "
        "12.0 deg of the truth, but the chains took another path (MPJPE 60.8 -> 81.6 mm, IoU 0.923 -> 0.911); "
        "the realignment turns the head instead (tasks/body/realign.py, RealignParams.face_weight)"))
    keypoint_sigma: float = Field(default=10.0, gt=0, description="E_kp's robust scale σ [px at the fitting resolution]: a joint costs at most σ²")
    keypoint_min_visibility: float = Field(default=0.5, ge=0, le=1, description="landmarks the detector sees less surely than this are ignored")
    depth_weight: float = Field(default=3000.0, ge=0, description=(
        "beyond the thesis: weight of E_depth, the detector's front/back order of the limbs about the hips [px per m]; 0: off"))
    depth_min: float = Field(default=0.15, ge=0, description="E_depth orders only landmarks this far [m] in front of or behind the hips")
    depth_share: float = Field(default=0.5, ge=0, le=2, description=(
        "E_depth asks the fitted joint to lie at least this share of the detector's depth on the same side "
        "(its depths run about half the true ones)"))
    turn_weight: float = Field(default=8000.0, ge=0, description=(
        "beyond the thesis: weight of E_turn, the detector's 3D shoulder and hip lines seen from above "
        "[px per unit of 1 - cos; 20 degrees off cost ~480 px]; 0: off"))
    turn_min: float = Field(default=0.1, ge=0, description="E_turn uses a line only where the detector's spans this much [m] seen from above")
    lean_weight: float = Field(default=8000.0, ge=0, description=(
        "beyond the thesis: weight of E_lean, the detector's 3D line from the hips to the shoulders seen from the side: "
        "the trunk's lean towards or away from the camera [px per unit of 1 - cos, as E_turn]; 0: off"))
    contact_weight: float = Field(default=3000.0, ge=0, description=(
        "beyond the thesis: weight of E_contact, a foot that stood on the floor in the previous frame sliding over it "
        "[px per m]; only with `floor`; 0: off"))
    contact_m: float = Field(default=0.02, gt=0, description=(
        "E_contact: a foot whose lowest point is within this height [m] of the floor stands (as the synthetic routines' feet)"))
    balance_weight: float = Field(default=3000.0, ge=0, description=(
        "beyond the thesis: weight of E_balance, the body's centre of mass too near or beyond the edge of the "
        "polygon its floor contacts span [px per m]; only with `floor`; 0: off"))
    balance_margin: float = Field(default=0.05, description=(
        "E_balance starts where the centre of mass, seen from above, comes this close [m] to the support polygon's "
        "edge (a standing actor's stays ~10 cm inside)"))
    contact_cap: float = Field(default=0.08, gt=0, description=(
        "E_contact counts a pivot's slip up to this [m]: a wrong anchor, or the support changing feet between two "
        "frames, costs at most `contact_weight` times it"))


class PoseFitParams(TaskParams):
    """Per-frame pose fit. `method`: 'blocks' (ours: Nelder-Mead per block of the kinematic
    tree, root first, `sweeps` times) or 'nelder-mead' (the thesis: all parameters at once,
    at most `maxiter` iterations, N <= 200 in §4.3.2)."""

    frame: int = Field(ge=0)
    energy: EnergyParams = EnergyParams()
    method: Literal["blocks", "nelder-mead"] = "blocks"
    maxiter: int = Field(default=200, ge=1, description="nelder-mead: iterations (thesis: N <= 200)")
    sweeps: int = Field(default=2, ge=1, description="blocks: passes over the blocks")
    block_evals: int = Field(default=40, ge=4, description="blocks: energy evaluations per block and pass")
    step_rad: float = Field(default=0.12, gt=0, description="initial simplex step of a rotation parameter [rad]")
    step_m: float = Field(default=0.04, gt=0, description="initial simplex step of a translation [m]")
    probe_rad: float = Field(default=0.25, ge=0, description="blocks: a compass-search pass of this step [rad] before each block's first simplex (0: none)")
    probe_rounds: int = Field(default=2, ge=1, description="blocks: compass-search moves kept at most")
    polish: float = Field(default=1.0, gt=0, le=1, description="blocks: evaluations of the later sweeps, as a fraction of block_evals")
    straighten: bool = Field(default=True, description="blocks: also start each limb straightened (elbow, wrist, knee, ankle at rest) and keep the better")
    reach: bool = Field(default=True, description=(
        "blocks: also start each limb straightened and turned at its shoulder or hip so that it points where its "
        "wrist or ankle was (`straight_reach`), and keep the best"))
    guide_frame: int | None = Field(default=None, description="the keyframe whose pinned joints guide this frame (§4.4)")
    hinge: bool = Field(default=True, description="blocks: after each sweep, the root refitted with the thighs kept in their world orientation (a hip hinge)")


class InitialPoseParams(TaskParams):
    frame: int = Field(ge=0)
    energy: EnergyParams = EnergyParams()
    rig: RigParams = RigParams()
    yaw_steps: int = Field(default=12, ge=1, description="rotations about the vertical tried before refining (30° apart)")
    refine_evals: int = Field(default=120, ge=10, description="evaluations refining each of the three best turns")


class ShapeFitParams(TaskParams):
    """Shape estimation (thesis §4.2): α of Eq. 4.1, the MACRO and MICRO stages."""

    frame: int = Field(ge=0)
    energy: EnergyParams = EnergyParams()
    rig: RigParams = RigParams()
    alpha: float = Field(default=30.0, ge=0, description="α of Eq. 4.1")
    keypoint_weight: float = Field(default=0.0, ge=0, description=(
        "beyond the thesis: weight of E_kp, the detected keypoints against the shaped body's joints at the views' poses, "
        "in E_shape [px per px², as EnergyParams.keypoint_weight]; 0: off (the default). A silhouette in the reference "
        "pose shows the outline but less where the knees and shoulders are. At 0.5 the shape is better: on walk the "
        "T-pose vertex error falls from 21.7 to 9.0 mm and the stature error from +2.9 to +0.75 cm (1: 13.9 mm, "
        "+1.5 cm), on yoga 13.7 -> 11.4 mm and -0.69 -> -0.48 cm (2: 14.8 mm). But the pose chains on that shape "
        "came out worse: yoga MPJPE 79 -> 110 mm, PA-MPJPE 44 -> 57 mm, IoU 0.885 -> 0.884; walk PA-MPJPE 58 -> 70 mm. "
        "The chains move onto another path with any change to the shape or the pose energy (three other changes that "
        "fit each frame as well or better gave 88-102 mm on yoga), so it stays off until they are steadier"))
    macro: tuple[str, ...] = PHENOTYPES
    macro_evals: int = Field(default=200, ge=10)
    micro: tuple[str, ...] = MICRO_CHANGES
    micro_evals: int = Field(default=400, ge=0)
    pose: PoseFitParams = PoseFitParams(frame=0, sweeps=2, block_evals=60)
    track: tuple[int, ...] = Field(default=(), description=(
        "beyond the thesis: frames after (or before) the reference, in order, to which the pose is tracked "
        "from it on the first shape guess, as the pose chains do (fit_pose); empty: the thesis' single frame"))
    views: tuple[int, ...] = Field(default=(), description=(
        "frames of `track` whose silhouettes join the reference frame's in E_shape (the sum over the frames), "
        "each with its own pose refined between the stages"))
    views_macro_evals: int = Field(default=120, ge=0, description="with views: MACRO evaluations of the stage over all of them")
    views_micro_evals: int = Field(default=240, ge=0, description="with views: MICRO evaluations of the stage over all of them")

    @model_validator(mode="after")
    def _check_views(self) -> "ShapeFitParams":
        if not set(self.views) <= set(self.track):
            raise ValueError(f"shape views {sorted(set(self.views) - set(self.track))} are not tracked frames {list(self.track)}")
        if self.frame in self.track or len(set(self.track)) != len(self.track):
            raise ValueError(f"shape track {list(self.track)}: frames must be distinct and not the reference frame {self.frame}")
        return self


# --------------------------------------------------------------------------------------
# the energy of one frame
class Target:
    """The actor's silhouette at the fitting resolution and the camera that sees it."""

    def __init__(self, mask: np.ndarray, camera: Camera, frame: int, fit_height: int,
                 keypoints: Keypoints | None = None, energy: "EnergyParams | None" = None) -> None:
        m = np.asarray(mask)
        if m.shape != (camera.height, camera.width):
            raise InputError(f"mask of frame {frame}: expected shape ({camera.height}, {camera.width}), got {m.shape}")
        self.view: FitView = fit_view(camera, frame, min(fit_height, camera.height))
        self.mask = downscale_mask(m, self.view)
        ext = vertical_extent(self.mask)
        if ext is None:
            raise InputError(f"frame {frame}: the actor's mask is empty; a body cannot be fitted to it")
        self.extent = ext
        self.rect = tuple(int(v) for v in cv2.boundingRect(self.mask))  # x, y, w, h
        self.box = np.asarray(self.rect, np.float64)
        self._raster: Rasteriser | None = None
        self._raster_faces: np.ndarray | None = None
        self.keypoints: KeypointTerms | None = None
        if keypoints is not None:
            if (keypoints.width, keypoints.height) != (camera.width, camera.height):
                raise InputError(f"keypoints of frame {frame}: found on a {keypoints.width}x{keypoints.height} image, "
                                 f"the camera is {camera.width}x{camera.height}")
            p = energy or EnergyParams()
            kt = KeypointTerms(keypoints, self.view.scale, p.keypoint_sigma, p.keypoint_min_visibility, p.depth_min, p.depth_share,
                               p.turn_min)
            self.keypoints = kt if kt.active else None

    def rasteriser(self, faces: np.ndarray, points: int) -> Rasteriser:
        """The rasteriser `silhouette` fills for a mesh of `points` points and `faces` (Q, 3),
        made on first use (a new mesh replaces it)."""
        r = self._raster
        if r is None or self._raster_faces is not faces or r.points != points:
            r = self._raster = Rasteriser(faces, self.view.width, self.view.height, points, cull=True)
            self._raster_faces = faces
        return r

    def silhouette(self, points: np.ndarray, faces: np.ndarray) -> np.ndarray:
        """(h, w) uint8 {0, 1}: the silhouette of the closed mesh (points (P, 3), faces (Q, 3)),
        the union of its triangles facing the camera; the buffer is reused by the next call."""
        r = self.rasteriser(faces, len(points))
        uv, _ = self.view.project(points)
        return r(uv)

    def last_mismatch(self, raster: Rasteriser | None = None) -> tuple[int, tuple[int, int, int, int]]:
        """(E_s, bounding box (x, y, w, h)) of the silhouette the last `silhouette` call filled
        (or `raster` last filled): the pixels where it and the mask differ, counted in the
        window of their two boxes (outside it both are empty)."""
        r = raster if raster is not None else self._raster
        if r is None:
            raise InputError("Target.last_mismatch: no silhouette has been filled yet")
        return r.mismatch_with(self.mask, self.rect), r.box  # a Rasteriser, or a held pose's union (tasks/body/kernels.py)


_ARMS = tuple((INDEX[f"upperarm01.{s}"], INDEX[f"lowerarm01.{s}"], INDEX[f"wrist.{s}"]) for s in "LR")
_CHEST = INDEX["spine01"]


def _chain(j: int) -> tuple[int, ...]:
    """Joint j and its ancestors, root first."""
    out = []
    while j >= 0:
        out.append(j)
        j = PARENTS[j]
    return tuple(reversed(out))


_CHEST_CHAIN = _chain(_CHEST)


def reach_excess(heads: np.ndarray, root_translation: np.ndarray, rotvecs: np.ndarray, joints: np.ndarray,
                 behind: float, rot: np.ndarray | None = None) -> float:
    """E_reach before its weight: over both arms' elbow and wrist, how far the direction from
    the shoulder points behind the chest's frontal plane beyond `behind` (sines, summed).
    heads (J, 3) rest joint heads [m]; root_translation (3,) [m]; rotvecs (J, 3) [rad]; joints
    (J, 3) the posed joint positions [m]; rot (J, 3, 3), the joints' world rotations where
    already known (`Posed.rot`), else composed here from rotvecs."""
    if rot is not None:
        rot = rot[_CHEST]
    else:
        rot = np.eye(3)
        for m in Rotation.from_rotvec(np.asarray(rotvecs, np.float64)[list(_CHEST_CHAIN)]).as_matrix():
            rot = rot @ m  # the chest's world rotation: its chain's local rotations, root first
    back = rot[:, 1]  # the chest's rest +Y (the body's back) in the world
    total = 0.0
    for shoulder, *ends in _ARMS:
        d = joints[ends] - joints[shoulder]
        b = d @ back / np.maximum(np.linalg.norm(d, axis=1), 1e-9)
        total += float(np.maximum(b - behind, 0.0).sum())
    return total


_FEET = (INDEX["foot.L"], INDEX["foot.R"])


def foot_state(proxy: np.ndarray, feet: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Each foot's height and place: proxy (P, 3) posed proxy vertices [m]; feet, per foot
    (left, right), the indices (or the boolean mask (P,)) of its proxy vertices. Returns height (2,) [m] of the
    foot's lowest vertex above the floor (z = 0) and centre (2, 2) [m], the centroid of its
    vertices in the floor plane - the point the synthetic routines keep still (tasks/synth/stance.py)."""
    height = np.array([proxy[m, 2].min() for m in feet])
    centre = np.stack([proxy[m, :2].mean(axis=0) for m in feet])
    return height, centre


@dataclass(frozen=True)
class FootAnchors:
    """The previous frame's feet for E_contact: standing (2,) bool (left, right), within
    `contact_m` of the floor; centre (2, 2) [m] their centroids in the floor plane."""

    standing: np.ndarray
    centre: np.ndarray


def contact_slide(height: np.ndarray, centre: np.ndarray, anchors: FootAnchors, contact_m: float, cap: float) -> float:
    """E_contact before its weight [m]: the pivot's slip. Each foot that stood at the anchors
    pays how far its centre slid plus how far it rose above `contact_m`; the cheapest such foot
    is the pivot (an actor turning or stepping keeps at least one foot where it stands, while
    the other may swivel, drag or lift), and its cost counts, at most `cap` (a wrong anchor,
    or the support changing feet between two frames, costs no more). height (2,) [m] and
    centre (2, 2) [m] from `foot_state`; 0 where no foot stood."""
    # in Python floats (it runs every evaluation): the same operations in the same order as
    # np.linalg.norm(centre - anchors.centre, axis=1) + np.maximum(height - contact_m, 0), to the bit
    best = None
    for f in (0, 1):
        if anchors.standing[f]:
            dx = float(centre[f][0]) - float(anchors.centre[f][0])
            dy = float(centre[f][1]) - float(anchors.centre[f][1])
            cost = math.sqrt(dx * dx + dy * dy) + max(float(height[f]) - contact_m, 0.0)
            best = cost if best is None else min(best, cost)
    return 0.0 if best is None else float(min(best, cap))


class PoseEnergy:
    """E_pose(x) for a pose space, rig and target; x_ref is the smoothing term's reference;
    anchors, the previous frame's standing feet (E_contact)."""

    def __init__(self, rig: Rig, poser: Poser, space: PoseSpace, target: Target, params: EnergyParams,
                 x_ref: np.ndarray | None, fixed: dict[int, float] | None = None) -> None:
        self.rig, self.poser, self.space, self.target, self.p = rig, poser, space, target, params
        self.x_ref = x_ref
        self.fixed = fixed or {}
        self.feet = (np.flatnonzero(poser.proxy_part == _FEET[0]), np.flatnonzero(poser.proxy_part == _FEET[1]))
        self.anchors: FootAnchors | None = None
        self.evals = 0
        self._memo: dict[bytes, float] = {}  # E at the parameters seen (the optimisers revisit their best points)
        # E_hand: each hand's centre (the mean of its rest vertices) relative to its wrist's head
        self.hands = np.asarray([INDEX[j] for j, _ in HAND_LANDMARKS])
        self.hand_offset = np.stack([
            rig.vertices[rig.body_part == j].astype(np.float64).mean(axis=0) - rig.heads[j].astype(np.float64)
            if (rig.body_part == j).any() else np.zeros(3) for j in self.hands])
        # E_face: the nose tip and the ears, carried by the head
        self.face_joint = INDEX["head"]
        self.face_offset = (face_points(rig.vertices, rig.body_part, MAJOR_JOINTS.index("head"))
                            - rig.heads[self.face_joint].astype(np.float64))
        self.lo = JOINT_LIMITS[:, :, 0].astype(np.float64)
        self.hi = JOINT_LIMITS[:, :, 1].astype(np.float64)
        w = np.ones(space.size)
        w[: space.n_trans] = params.trans_weight
        self.t_weight = w
        # the posing, projection, fill and capsule test of `terms` in warp kernels
        self.kernel = KernelPoser(poser, space.floor, target.rasteriser(rig.proxy_faces, len(poser.proxy_rest)), target.view)
        # and the terms over the joints and feet, in one more
        self.extras = PoseTerms(self.kernel, target.view, _CHEST, _ARMS, params.reach_behind, target.keypoints,
                                self.hand_offset, self.hands, _HIP_JOINTS, _SHOULDER_JOINTS, self.feet, params.contact_m,
                                params.balance_margin, self.face_joint, self.face_offset)

    def anchor(self, fit: PoseFit) -> FootAnchors:
        """Anchor E_contact at the feet of `fit`, the previous frame's pose (stood on the floor
        by its lowest point, as this energy stands its poses)."""
        proxy = self.poser.pose(fit.root_translation.astype(np.float64), fit.rotvecs.astype(np.float64)).proxy
        height, centre = foot_state(proxy - [0, 0, proxy[:, 2].min()], self.feet)
        self.anchors = FootAnchors(standing=height < self.p.contact_m, centre=centre)
        self._memo.clear()
        return self.anchors

    def _pinned(self, x: np.ndarray) -> np.ndarray:
        """x as float64 with the pinned parameters set (a copy where any are)."""
        x = np.asarray(x, np.float64)
        if self.fixed:
            x = x.copy()
            for i, v in self.fixed.items():
                x[i] = v
        return x

    def pose(self, x: np.ndarray):
        x = self._pinned(x)
        t, r = self.space.to_pose(x, 0.0)
        posed = self.poser.pose(t, r)
        if self.space.floor:
            lift = -posed.proxy[:, 2].min()
            posed = type(posed)(joints=posed.joints + [0, 0, lift], proxy=posed.proxy + [0, 0, lift],
                                cap_p0=posed.cap_p0 + [0, 0, lift], cap_p1=posed.cap_p1 + [0, 0, lift], rot=posed.rot)
            t = t + [0, 0, lift]
        return x, t, r, posed

    def terms(self, x: np.ndarray, silhouette: bool = True) -> tuple[float, float, float, float, np.ndarray | None]:
        """(E, E_s, E_t, E_i, model silhouette) at parameters x; the silhouette is a buffer
        the next call overwrites (None without `silhouette`: the optimisers need only E).
        Posed as `pose` does, in the kernels of tasks/body/kernels.py."""
        self.evals += 1
        x = self._pinned(x)
        t, r = self.space.to_pose(x, 0.0)
        k = self.kernel
        k.pose(t, r)  # lifted onto the floor in its buffers, which the fill and the terms' kernel read
        k.fill()
        # the kernels' own fill: another mesh's `silhouette` call may have replaced the target's since
        e_s, (sx, sy, sw, sh) = self.target.last_mismatch(k.filled)
        e_s = float(e_s)
        e_t = 0.0
        if self.x_ref is not None and self.p.beta > 0:
            e_t = float(np.sum(np.expm1(self.p.delta * np.abs(x - self.x_ref) * self.t_weight)))
        e_i = k.penetration() if self.p.gamma > 0 else 0.0
        out = np.maximum(r - self.hi, 0) + np.maximum(self.lo - r, 0)
        e = e_s + self.p.beta * e_t + self.p.gamma * e_i + self.p.limit_weight * float(out[1:].sum())
        # reach_excess, the KeypointTerms, foot_state and balance_excess of this pose, in one kernel (tasks/body/kernels.py)
        ex = self.extras()
        if self.p.reach_weight > 0:
            e += self.p.reach_weight * float(ex[0])
        kt = self.target.keypoints
        if kt is not None and (self.p.keypoint_weight > 0 or self.p.depth_weight > 0 or self.p.turn_weight > 0
                               or self.p.lean_weight > 0 or self.p.hand_weight > 0 or self.p.face_weight > 0):
            e += self.p.keypoint_weight * float(ex[1]) + self.p.depth_weight * float(ex[2])
            if self.p.hand_weight > 0 and kt.hand_conf.any():
                e += self.p.hand_weight * float(ex[3])
            if self.p.face_weight > 0 and kt.face_conf.any():
                e += self.p.face_weight * float(ex[13])
            if self.p.turn_weight > 0 or self.p.lean_weight > 0:
                e += self.p.turn_weight * float(ex[4]) + self.p.lean_weight * float(ex[5])
        if self.space.floor and self.p.balance_weight > 0:
            e += self.p.balance_weight * float(ex[12])
        if self.anchors is not None and self.space.floor and self.p.contact_weight > 0:
            e += self.p.contact_weight * contact_slide(ex[6:8], ex[8:12].reshape(2, 2), self.anchors, self.p.contact_m,
                                                       self.p.contact_cap)
        if self.p.extent_weight > 0:
            bx, by, bw, bh = self.target.box
            e += self.p.extent_weight * (abs(sx - bx) + abs(sy - by) + abs(sx + sw - bx - bw) + abs(sy + sh - by - bh))
        return e, e_s, e_t, e_i, (k.filled.image if silhouette else None)

    def hold(self, x: np.ndarray, idx) -> bool:
        """Until `release`, evaluate poses that differ from x only in the parameters `idx` by
        posing, filling and testing only the part of the body those move (`KernelPoser.hold`:
        the same energies to the bit, in about half the time for a limb). Returns whether
        anything is held (not where the parameters move the root)."""
        x = self._pinned(x)
        t, r = self.space.to_pose(x, 0.0)
        moving = np.zeros(len(r), bool)
        for i in np.asarray(idx, int).ravel():
            y = x.copy()
            y[i] += 0.1
            t2, r2 = self.space.to_pose(self._pinned(y), 0.0)
            if not np.array_equal(t2, t):
                return False
            moving |= np.any(r2 != r, axis=1)
        return self.kernel.hold(t, r, moving)

    def release(self) -> None:
        """Evaluate every pose whole again (`hold`)."""
        self.kernel.release()

    def __call__(self, x: np.ndarray) -> float:
        key = np.asarray(x, np.float64).tobytes()
        e = self._memo.get(key)
        if e is None:
            e = self._memo[key] = self.terms(x, silhouette=False)[0]
        return e


def _nelder_mead(fun, x0: np.ndarray, steps: np.ndarray, maxfev: int, maxiter: int | None = None) -> np.ndarray:
    simplex = np.vstack([x0, x0 + np.diag(steps)])
    res = minimize(fun, x0, method="Nelder-Mead",
                   options={"initial_simplex": simplex, "maxfev": maxfev, "maxiter": maxiter or maxfev, "xatol": 1e-4, "fatol": 0.5})
    best = res.x if res.fun <= fun(x0) else x0
    return np.asarray(best, np.float64)


def _steps(space: PoseSpace, params: PoseFitParams) -> np.ndarray:
    s = np.full(space.size, params.step_rad)
    s[: space.n_trans] = params.step_m
    return s


def _probe(fun, y0: np.ndarray, step: float, n_trans: int, idx: np.ndarray, rounds: int = 1) -> np.ndarray:
    """Compass search: every parameter moved by -step and +step (rotations [rad]; translations
    by a quarter of it [m]), the best single move kept if it lowers `fun`, `rounds` times.
    Gets a block out of the minimum where its distal joints compensate for a proximal one
    that moved."""
    y = np.asarray(y0, np.float64).copy()
    e = fun(y)
    for _ in range(rounds):
        best = None
        for k, i in enumerate(idx):
            d = step / 4 if i < n_trans else step
            for s in (-d, d):
                z = y.copy()
                z[k] += s
                ez = fun(z)
                if ez < e and (best is None or ez < best[0]):
                    best = (ez, z)
        if best is None:
            break
        e, y = best
    return y


def optimise_pose(energy: PoseEnergy, x0: np.ndarray, params: PoseFitParams, free: set[int] | None = None) -> np.ndarray:
    """Minimise `energy` from x0 with the method of `params`, over the parameters in `free`
    (all but the pinned ones by default)."""
    space = energy.space
    free = set(range(space.size)) - set(energy.fixed) if free is None else free
    steps = _steps(space, params)
    x = np.asarray(x0, np.float64).copy()
    if params.method == "nelder-mead":
        idx = np.asarray(sorted(free))
        def sub(y: np.ndarray) -> float:
            z = x.copy()
            z[idx] = y
            return energy(z)
        y = _nelder_mead(sub, x[idx], steps[idx], maxfev=params.maxiter * 2, maxiter=params.maxiter)
        x[idx] = y
        return x
    for sweep in range(params.sweeps):
        for name, block in space.blocks.items():
            idx = np.asarray([i for i in block if i in free])
            if not len(idx):
                continue
            base = x.copy()
            def sub(y: np.ndarray, base=base, idx=idx) -> float:
                z = base.copy()
                z[idx] = y
                return energy(z)
            starts = [x[idx]]
            if params.straighten and sweep == 0 and name in space.distal:
                # a limb bent towards or away from the camera looks like a shorter straight one:
                # also try it straightened, from where its proximal joint points
                y = x[idx].copy()
                y[np.isin(idx, space.distal[name])] = 0.0
                if not np.allclose(y, starts[0]):
                    starts.append(y)
            if params.reach and sweep == 0 and name in _LIMBS:
                # and straightened towards where its end (wrist, ankle) is: a limb that bent its
                # elbow towards the camera while rising keeps the hand where the silhouette has it
                y = straight_reach(space, energy.poser.heads, x, name)[idx]
                if all(not np.allclose(y, s0) for s0 in starts):
                    starts.append(y)
            energy.hold(base, idx)  # only this block's part of the body moves from here
            try:
                if params.probe_rad > 0 and sweep == 0:
                    starts = [_probe(sub, y0, params.probe_rad, space.n_trans, idx, params.probe_rounds) for y0 in starts]
                best = None
                for y0 in starts:
                    y = _nelder_mead(sub, y0, steps[idx], maxfev=params.block_evals if sweep == 0 else max(4, int(params.block_evals * params.polish)))
                    e = sub(y)
                    if best is None or e < best[0]:
                        best = (e, y)
            finally:
                energy.release()
            x[idx] = best[1]
        if params.hinge:
            x = _hip_hinge(energy, x, free, steps, params.block_evals if sweep == 0 else max(4, int(params.block_evals * params.polish)))
    return x


#: limb blocks: (proximal joint, middle joint, end joint) - shoulder, elbow, wrist; hip, knee, ankle
_LIMBS = {**{f"arm.{s}": (INDEX[f"upperarm01.{s}"], INDEX[f"lowerarm01.{s}"], INDEX[f"wrist.{s}"]) for s in "LR"},
          **{f"leg.{s}": (INDEX[f"upperleg01.{s}"], INDEX[f"lowerleg01.{s}"], INDEX[f"foot.{s}"]) for s in "LR"}}


def straight_reach(space: PoseSpace, heads: np.ndarray, x: np.ndarray, limb: str) -> np.ndarray:
    """Parameters x with limb `limb` (a key of _LIMBS) straightened - its middle and end joints
    at rest - and its proximal joint turned, about its head, by the smallest rotation that
    points the straight limb where its end joint was: the limb's outline moves least while its
    bend goes. heads (J, 3) rest joint heads [m]; x, the parameters; returns a copy."""
    from tasks.body.rig import joint_transforms

    top, mid, end = _LIMBS[limb]
    t, r = space.to_pose(x, 0.0)
    GR, Gt = joint_transforms(heads, t, r)
    h = np.asarray(heads, np.float64)
    pos = np.einsum("jab,jb->ja", GR, h) + Gt
    want = pos[end] - pos[top]
    r2 = r.copy()
    r2[mid] = 0.0
    r2[end] = 0.0
    GR2, Gt2 = joint_transforms(heads, t, r2)
    have = (GR2[end] @ h[end] + Gt2[end]) - (GR2[top] @ h[top] + Gt2[top])
    if np.linalg.norm(want) < 1e-9 or np.linalg.norm(have) < 1e-9:
        return space.from_pose(t, r2)
    align, _ = Rotation.align_vectors(want[None], have[None])
    parent = PARENTS[top]
    Gp = GR[parent] if parent >= 0 else np.eye(3)
    local = Gp.T @ align.as_matrix() @ Gp @ Rotation.from_rotvec(r[top]).as_matrix()
    r2[top] = Rotation.from_matrix(local).as_rotvec()
    return space.from_pose(t, r2)


def _hip_hinge(energy: PoseEnergy, x: np.ndarray, free: set[int], steps: np.ndarray, evals: int) -> np.ndarray:
    """The root's block again, with both thighs kept in their world orientation: the pelvis
    tilts over planted legs (a forward fold, a lunge) instead of tilting the whole body, which
    no single block can do (the root tilts the legs, the legs cannot move the pelvis)."""
    space = energy.space
    root = space.indices("root")
    thighs = [space.indices(f"upperleg01.{s}") for s in "LR"]
    idx = np.asarray([i for i in (*range(space.n_trans), *root) if i in free])
    if not set(root) <= free or not all(set(t) <= free for t in thighs):
        return x
    # rotations in the root and thigh groups are plain rotation vectors (full axes, one joint)
    r_root = Rotation.from_rotvec(x[root])
    world = [r_root * Rotation.from_rotvec(x[t]) for t in thighs]

    def place(y: np.ndarray) -> np.ndarray:
        z = x.copy()
        z[idx] = y
        inv = Rotation.from_rotvec(z[root]).inv()
        for t, g in zip(thighs, world):
            z[t] = (inv * g).as_rotvec()
        return z

    z = place(_nelder_mead(lambda y: energy(place(y)), x[idx], steps[idx], maxfev=evals))
    return z if energy(z) <= energy(x) else x


# --------------------------------------------------------------------------------------
# the initial pose
def keyframe_rotvecs(edit: PoseKeyframe) -> np.ndarray:
    """(J, 3) rotation vectors of a pose keyframe edit: its preset (if any) with its joint
    overrides; InputError naming the edit for an unknown preset or joint or a rotation
    outside the joint's limits."""
    from tasks.synth.poses import POSES, preset

    where = f"pose keyframe at frame {edit.frame}"
    if edit.preset is not None and edit.preset not in POSES:
        raise InputError(f"{where}: unknown preset {edit.preset!r}; the pose library has {', '.join(sorted(POSES))}")
    r = preset(edit.preset) if edit.preset else np.zeros((J, 3), np.float32)
    for name, vec in edit.joints.items():
        try:
            j = joint_index(name)
        except InputError:
            raise InputError(f"{where}: unknown joint {name!r}; valid joints are {', '.join(MAJOR_JOINTS)}") from None
        r[j] = vec
    ok = within_limits(r)
    if not ok[1:].all():
        bad = [MAJOR_JOINTS[j] for j in range(1, J) if not ok[j]]
        j = MAJOR_JOINTS.index(bad[0])
        lim = JOINT_LIMITS[j]
        raise InputError(f"{where}: joint {bad[0]} rotation {np.round(r[j], 3).tolist()} is outside its limits "
                         f"x {lim[0].tolist()}, y {lim[1].tolist()}, z {lim[2].tolist()} rad")
    if edit.root_rotation is not None:
        r[0] = edit.root_rotation
    return r


def _place(target: Target, poser: Poser, space: PoseSpace, x: np.ndarray, energy: EnergyParams) -> np.ndarray:
    """Move the root so that the model's silhouette sits where the actor's is: on the floor
    under the mask's lowest point (floor), or at the depth that gives the mask's height."""
    view = target.view
    ys, xs = np.nonzero(target.mask)
    t, r = space.to_pose(x, 0.0)
    posed = poser.pose(np.zeros(3), r)
    Kinv = np.linalg.inv(view.K)
    if space.floor:
        u = np.array([xs.mean(), ys.max() + 0.5, 1.0])
        d = view.R.T @ (Kinv @ u)
        c = -view.R.T @ view.t
        s = -c[2] / d[2] if abs(d[2]) > 1e-9 else 5.0
        foot = c + s * d
        low = posed.proxy[posed.proxy[:, 2] < posed.proxy[:, 2].min() + 0.05].mean(axis=0)
        x = x.copy()
        x[0], x[1] = foot[0] - low[0], foot[1] - low[1]
        return x
    h_px = ys.max() - ys.min() + 1
    heights = posed.proxy @ -view.R[1]  # along the image's up
    span = heights.max() - heights.min()
    depth = view.K[1, 1] * span / max(h_px, 1)
    u = np.array([xs.mean(), ys.mean(), 1.0])
    ray = view.R.T @ (Kinv @ u)
    c = -view.R.T @ view.t
    centre = posed.proxy.mean(axis=0)
    p = c + depth * ray  # K^-1 u has camera depth 1, so this point lies `depth` in front of the camera
    x = x.copy()
    x[:3] = p - centre
    return x


def _upright(camera_R: np.ndarray) -> Rotation:
    """The rotation that stands anny's Z-up body upright in front of a camera whose world has
    no floor (its image 'up' is -y of the camera): body Z -> camera -y, body front (-Y) -> camera -z."""
    up = -camera_R[1]
    toward = -camera_R[2]  # from the scene to the camera
    front = toward - up * (toward @ up)
    front /= np.linalg.norm(front)
    back = -front
    left = np.cross(back, up)  # body +X = Y x Z (a right-handed frame)
    M = np.stack([left, back, up], axis=1)  # columns: images of body X, Y, Z
    return Rotation.from_matrix(M)


def _stature_phenotype(body: BodyModel, target: Target, floor: bool, rig_params: RigParams) -> Shape:
    """The average body with the `height` phenotype that matches the actor's height in the
    image, when the floor fixes the depth (the mask's top and bottom rows back-projected
    onto the vertical through the feet); otherwise the average body."""
    if not floor:
        return Shape()
    view = target.view
    ys, xs = np.nonzero(target.mask)
    Kinv = np.linalg.inv(view.K)
    c = -view.R.T @ view.t
    d_foot = view.R.T @ (Kinv @ np.array([xs.mean(), ys.max() + 1.0, 1.0]))
    if abs(d_foot[2]) < 1e-9 or -c[2] / d_foot[2] <= 0:
        return Shape()
    foot = c + (-c[2] / d_foot[2]) * d_foot
    d_top = view.R.T @ (Kinv @ np.array([xs[ys == ys.min()].mean(), ys.min(), 1.0]))
    # the point of the top ray nearest the vertical line through the foot
    horiz = np.array([d_top[0], d_top[1], 0.0])
    s = float(np.dot(foot[:2] - c[:2], horiz[:2]) / max(np.dot(horiz[:2], horiz[:2]), 1e-12))
    stature = float(c[2] + s * d_top[2])
    lo, hi = (build_rig(body, Shape(macro={"height": h}), rig_params).stature for h in (0.2, 0.8))
    h = float(np.clip(0.2 + 0.6 * (stature - lo) / max(hi - lo, 1e-6), 0.0, 1.0))
    return Shape(macro={"height": round(h, 4)})


@task(version=1)
def initial_pose(mask: np.ndarray, camera: Camera, body: BodyModel, edit: PoseKeyframe, params: InitialPoseParams,
                 keypoints: Keypoints | None = None) -> PoseFit:
    """Φα at `params.frame`: the edit's pose on the average body scaled to the actor's
    height, its root placed, turned (`yaw_steps` candidates about the vertical, the best
    three refined, unless the edit gives the root rotation) and refined to the silhouette
    (and to the frame's keypoints, when given: they tell the body's front from its back).
    mask: (H, W) bool at the camera's size."""
    t0 = time.perf_counter()
    target = Target(mask, camera, params.frame, params.energy.fit_height, keypoints, params.energy)
    rig = build_rig(body, _stature_phenotype(body, target, params.energy.floor, params.rig), params.rig)
    poser = Poser(rig)
    space = make_space(rig.heads, params.energy.floor)
    r = keyframe_rotvecs(edit).astype(np.float64)
    root = Rotation.from_rotvec(r[0])
    if not params.energy.floor:
        root = _upright(camera.R[params.frame]) * root
    yaws = [0.0] if edit.root_rotation is not None else list(np.arange(params.yaw_steps) * 2 * np.pi / params.yaw_steps)
    no_smooth = params.energy.model_copy(update={"beta": 0.0})
    en = PoseEnergy(rig, poser, space, target, no_smooth, None)
    up = np.array([0, 0, 1.0]) if params.energy.floor else -camera.R[params.frame][1]
    def with_yaw(x: np.ndarray, yaw: float) -> np.ndarray:
        rr = r.copy()
        rr[0] = (Rotation.from_rotvec(up * yaw) * root).as_rotvec()
        t, _ = space.to_pose(x, 0.0)
        return space.from_pose(t, rr)

    cands = []
    for yaw in yaws:
        x = _place(target, poser, space, with_yaw(space.from_pose(np.zeros(3), r), yaw), params.energy)
        cands.append((en(x), x, yaw))
    cands.sort(key=lambda c: c[0])
    # refine where the body stands and its turn about the vertical (and, without a floor, how far
    # away it is); the preset's own tilt stays, as the user gave it
    nt = space.n_trans
    best = None
    for _, x, yaw in cands[:3]:
        def sub(y: np.ndarray, x=x) -> float:
            z = with_yaw(x, float(y[nt]))
            z[:nt] = y[:nt]
            return en(z)
        y = _nelder_mead(sub, np.r_[x[:nt], yaw], np.r_[np.full(nt, 0.05), 0.15], maxfev=params.refine_evals)
        z = with_yaw(x, float(y[nt]))
        z[:nt] = y[:nt]
        e = en(z)
        if best is None or e < best[0]:
            best = (e, z)
    assert best is not None
    return _result(en, best[1], params.frame, en.evals, time.perf_counter() - t0)


class TruthPoseParams(TaskParams):
    frame: int = Field(ge=0)


@task(version=1)
def truth_initial_pose(pose: "FittedBody", params: TruthPoseParams) -> PoseFit:
    """The initial pose taken from a synthetic sequence's ground truth (an upper bound that
    evaluation compares the user's preset against): `pose` is the synthetic BodyFrame, read
    through FittedBody's identical fields."""
    return PoseFit(root_translation=np.asarray(pose.root_translation, np.float32), rotvecs=np.asarray(pose.rotvecs, np.float32),
                   frame=params.frame, energy=0.0, e_s=0.0, e_t=0.0, e_i=0.0, iou=0.0, evaluations=0, seconds=0.0)


def _result(en: PoseEnergy, x: np.ndarray, frame: int, evals: int, seconds: float) -> PoseFit:
    e, e_s, e_t, e_i, sil = en.terms(x)
    _, t, r, _ = en.pose(x)
    return PoseFit(root_translation=t.astype(np.float32), rotvecs=r.astype(np.float32), frame=frame, energy=e, e_s=e_s,
                   e_t=e_t, e_i=e_i, iou=round(iou(sil, en.target.mask), 6), evaluations=evals, seconds=round(seconds, 3))


# --------------------------------------------------------------------------------------
# shape
def shaped_vertices(body: BodyModel, shape: Shape, pose: Pose | list[Pose], joints: bool = False):
    """(V, 3) float64: anny's vertices for `shape` in `pose` - BodyModel.forward without the
    normals, a third of its time, which the shape fit's hundreds of evaluations skip; (B, V, 3)
    for a list of B poses, in one batched forward pass. With `joints`, also the major joints'
    positions, (J, 3) or (B, J, 3) [m]."""
    import roma
    import torch

    poses = pose if isinstance(pose, list) else [pose]
    n = len(poses)
    dt = body._dtype
    deltas = torch.eye(4, dtype=dt).repeat(n, len(body.bone_labels), 1, 1)
    rot = np.stack([p.rotvecs for p in poses])
    deltas[:, body._major_bones, :3, :3] = roma.rotvec_to_rotmat(torch.as_tensor(rot, dtype=dt))
    deltas[:, 0, :3, 3] = torch.as_tensor(np.stack([p.root_translation for p in poses]), dtype=dt)
    pheno = {k: torch.full((n,), float(v), dtype=dt) for k, v in zip(PHENOTYPES, shape.macro_vector())}
    micro = torch.zeros((n, len(body.model.local_change_labels)), dtype=dt)
    if body._micro_cols:
        micro[:, body._micro_cols] = torch.as_tensor([shape.micro.get(k, 0.0) for k in body.config.micro], dtype=dt)
    with torch.no_grad():
        out = body.model(pose_parameters=deltas, phenotype_kwargs=pheno, local_changes_kwargs=micro)
    v = out["vertices"].to(torch.float64).cpu().numpy()
    if joints:
        j = out["bone_poses"][:, body._major_bones, :3, 3].to(torch.float64).cpu().numpy()
        return (v, j) if isinstance(pose, list) else (v[0], j[0])
    return v if isinstance(pose, list) else v[0]


@dataclass
class ShapeView:
    """One frame E_shape sees: its silhouette target and the body's pose there."""

    frame: int
    target: Target
    pose: Pose


class ShapeEnergy:
    """E_shape = Σ_views E_s + α E_h (Eq. 4.1) of shape parameters, each view at its fixed pose
    (the thesis: one view, the reference frame)."""

    def __init__(self, body: BodyModel, rig: Rig, views: list[ShapeView], floor: bool, alpha: float,
                 base: Shape, names: tuple[str, ...], kind: str, keypoint_weight: float = 0.0) -> None:
        self.body, self.rig, self.views, self.floor, self.alpha = body, rig, views, floor, alpha
        self.base, self.names, self.kind = base, names, kind
        self.keypoint_weight = keypoint_weight
        self.evals = 0

    def shape(self, y: np.ndarray) -> Shape:
        lo, hi = (0.0, 1.0) if self.kind == "macro" else LOCAL_CHANGE_RANGE
        vals = {k: float(np.clip(v, lo, hi)) for k, v in zip(self.names, y)}
        if self.kind == "macro":
            return Shape(macro={**self.base.macro, **vals}, micro=self.base.micro)
        return Shape(macro=self.base.macro, micro={**self.base.micro, **vals})

    def per_view(self, y: np.ndarray) -> list[float]:
        """E_s + α E_h (+ the keypoint weight times E_kp, where the view has keypoints) of each view [px]."""
        verts, joints = shaped_vertices(self.body, self.shape(y), [v.pose for v in self.views], joints=True)
        out = []
        for v, jt, view in zip(verts, joints, self.views):
            if self.floor:
                dz = v[:, 2].min()
                v[:, 2] -= dz
                jt[:, 2] -= dz
            proxy = v[self.rig.proxy_index]
            if self.rig.proxy_inflate:  # as the rig's proxy: out along the posed normals
                proxy = proxy + self.rig.proxy_inflate * surface_normals(proxy, self.rig.proxy_faces)
            sil = view.target.silhouette(proxy, self.rig.proxy_faces)
            e = float(mismatch(sil, view.target.mask)) + self.alpha * height_mismatch(sil, view.target.extent)
            if self.keypoint_weight > 0 and view.target.keypoints is not None:
                e += self.keypoint_weight * view.target.keypoints.reprojection(view.target.view.project(jt)[0])
            out.append(e)
        return out

    def __call__(self, y: np.ndarray) -> float:
        self.evals += 1
        lo, hi = (0.0, 1.0) if self.kind == "macro" else LOCAL_CHANGE_RANGE
        out = float(np.sum(np.maximum(y - hi, 0) + np.maximum(lo - y, 0)))
        return float(sum(self.per_view(y))) + 1e4 * out


@task(version=1)
def estimate_shape(init: PoseFit, mask: np.ndarray, camera: Camera, body: BodyModel, params: ShapeFitParams,
                   keypoints: Keypoints | None = None, track_masks: list[np.ndarray] | None = None,
                   track_keypoints: list[Keypoints] | None = None) -> ShapeFit:
    """The body shape at the reference frame: MACRO phenotypes, the pose refined, MICRO local
    changes, the pose refined again (to the silhouette and, when given, the frame's
    keypoints). mask: (H, W) bool at the camera's size.

    With `params.track`, the pose is then tracked from the reference frame through those
    frames (`track_masks`, (H, W) bool each, and `track_keypoints`, in the same order) on that
    shape, and both stages run again, from it in finer steps, with the frames in
    `params.views` joining E_shape: a body that stands with straight legs and its arms down
    shows its outline but not where its knees, hips and shoulders are; raised arms, a turn or
    a bend show them, and one shape must fit all. The energies returned are then those of
    this second pass (all views)."""
    t0 = time.perf_counter()
    unknown = [k for k in params.micro if k not in body.config.micro]
    if unknown:
        raise InputError(f"shape micro parameters {unknown} are not in the body model's local changes")
    masks = list(track_masks or [])
    if len(masks) != len(params.track):
        raise InputError(f"estimate_shape: params.track lists {len(params.track)} frames {list(params.track)}, "
                         f"got {len(masks)} track masks")
    kps: list[Keypoints | None] = list(track_keypoints) if track_keypoints is not None else [None] * len(masks)
    if len(kps) != len(masks):
        raise InputError(f"estimate_shape: {len(masks)} track masks, got {len(kps)} track keypoints")
    target = Target(mask, camera, params.frame, params.energy.fit_height, keypoints, params.energy)
    shape = _stature_phenotype(body, target, params.energy.floor, params.rig)
    rig = build_rig(body, shape, params.rig)
    views = [ShapeView(params.frame, target, init.pose())]
    evals = 0

    def stage(kind: str, names: tuple[str, ...], budget: int, start: float) -> None:
        nonlocal shape, evals
        base = shape
        en = ShapeEnergy(body, rig, views, params.energy.floor, params.alpha, base, names, kind, params.keypoint_weight)
        y0 = np.asarray([base.macro.get(k, 0.5) if kind == "macro" else base.micro.get(k, 0.0) for k in names])
        y = _nelder_mead(en, y0, np.full(len(names), start), maxfev=budget)
        shape = en.shape(y)
        evals += en.evals

    def e_shape() -> float:
        return ShapeEnergy(body, rig, views, params.energy.floor, params.alpha, shape, (), "macro", params.keypoint_weight)(np.zeros(0))

    def refine() -> None:
        nonlocal rig, views, evals
        rig = build_rig(body, shape, params.rig)
        poser = Poser(rig)
        space = make_space(rig.heads, params.energy.floor)
        out = []
        for v in views:
            en = PoseEnergy(rig, poser, space, v.target, params.energy.model_copy(update={"beta": 0.0}), None)
            x = optimise_pose(en, space.from_pose(v.pose.root_translation, v.pose.rotvecs), params.pose)
            _, t, r, _ = en.pose(x)
            out.append(ShapeView(v.frame, v.target, Pose(t.astype(np.float32), r.astype(np.float32))))
            evals += en.evals
        views = out

    def stages(macro_evals: int, micro_evals: int, macro_step: float, micro_step: float) -> tuple[float, float, float]:
        e0 = e_shape()
        if params.macro:
            stage("macro", params.macro, macro_evals, macro_step)
        refine()
        e_macro = e_shape()
        if params.micro and micro_evals:
            stage("micro", params.micro, micro_evals, micro_step)
            refine()
        return e0, e_macro, e_shape()

    energies = stages(params.macro_evals, params.micro_evals, 0.15, 0.4)  # the thesis: the reference frame
    if params.track:
        prev = PoseFit(root_translation=views[0].pose.root_translation, rotvecs=views[0].pose.rotvecs, frame=params.frame,
                       energy=0.0, e_s=0.0, e_t=0.0, e_i=0.0, iou=0.0, evaluations=0, seconds=0.0)
        for f, m, k in zip(params.track, masks, kps):  # the pose chains' way, on that shape
            prev = fit_pose(rig, m, camera, prev, PoseFitParams(frame=f, energy=params.energy, method=params.pose.method), keypoints=k)
            evals += prev.evaluations
            if f in params.views:
                views.append(ShapeView(f, Target(m, camera, f, params.energy.fit_height, k, params.energy), prev.pose()))
        # then every view at once, from there, in finer steps
        energies = stages(params.views_macro_evals, params.views_micro_evals if params.micro_evals else 0, 0.05, 0.15)
    e0, e_macro, e_micro = energies
    shape = Shape(macro={k: round(v, 4) for k, v in shape.macro.items()}, micro={k: round(v, 4) for k, v in shape.micro.items()})
    rig = build_rig(body, shape, params.rig)
    poser = Poser(rig)
    ious = tuple(round(iou(v.target.silhouette(poser.pose(v.pose.root_translation, v.pose.rotvecs).proxy, rig.proxy_faces),
                           v.target.mask), 6) for v in views)
    pose = views[0].pose
    return ShapeFit(shape=shape, frame=params.frame, root_translation=pose.root_translation, rotvecs=pose.rotvecs,
                    energy_initial=e0, energy_macro=e_macro, energy_micro=e_micro, iou=ious[0],
                    evaluations=evals, seconds=round(time.perf_counter() - t0, 3),
                    views=tuple(v.frame for v in views), view_iou=ious)


@task(version=1)
def make_rig(fit: ShapeFit, body: BodyModel, params: RigParams) -> Rig:
    """The fitting rig of the estimated shape (fixed for the rest of the sequence)."""
    return build_rig(body, fit.shape, params)


# --------------------------------------------------------------------------------------
# per-frame pose
def _guide(space: PoseSpace, edit: PoseKeyframe | None) -> dict[int, float]:
    """Parameter values a per-joint keyframe pins: {parameter index: value}."""
    if edit is None:
        return {}
    r = keyframe_rotvecs(edit).astype(np.float64)
    names = list(edit.joints) + (["root"] if edit.root_rotation is not None else [])
    if edit.preset is not None:  # a whole pose: every joint but the root, which is found
        names = [n for n in MAJOR_JOINTS[1:]] + (["root"] if edit.root_rotation is not None else [])
    x = space.from_pose(np.zeros(3), r)
    out: dict[int, float] = {}
    for name in names:
        for i in space.indices(name):
            out[i] = float(x[i])
    return out


def _frame_energy(rig: Rig, mask: np.ndarray, camera: Camera, prev: PoseFit, params: PoseFitParams,
                  guide: PoseKeyframe | None, keypoints: Keypoints | None) -> tuple[PoseEnergy, np.ndarray]:
    """The energy of frame `params.frame` with `prev`, the neighbouring frame's fit, as the
    smoothing term's reference and E_contact's anchor, and the start it gives: `prev`'s
    parameters with a guide's pinned joints set."""
    target = Target(mask, camera, params.frame, params.energy.fit_height, keypoints, params.energy)
    poser = Poser(rig)
    space = make_space(rig.heads, params.energy.floor)
    x_prev = space.from_pose(prev.root_translation, prev.rotvecs)
    x_ref = x_prev.copy()
    fixed: dict[int, float] = {}
    pins = _guide(space, guide)
    if pins:
        if params.guide_frame is None:
            raise InputError("fit_pose: a guide keyframe needs params.guide_frame")
        gap = abs(params.guide_frame - params.frame)
        for i, v in pins.items():
            if gap == 0:
                fixed[i] = v
            else:
                x_ref[i] = x_prev[i] + (v - x_prev[i]) / (gap + 1)
    en = PoseEnergy(rig, poser, space, target, params.energy, x_ref, fixed)
    if space.floor and params.energy.contact_weight > 0:
        en.anchor(prev)
    x0 = x_ref.copy()
    for i, v in fixed.items():
        x0[i] = v
    return en, x0


@task(version=1)
def fit_pose(rig: Rig, mask: np.ndarray, camera: Camera, prev: PoseFit, params: PoseFitParams,
             guide: PoseKeyframe | None = None, keypoints: Keypoints | None = None) -> PoseFit:
    """The pose of frame `params.frame`, started from the neighbouring frame's `prev`.

    With `guide`, a keyframe edit at `params.guide_frame` (this frame or one further along the
    chain), the joints it names are steered towards it: the smoothing term's reference for
    them is the linear interpolation between `prev` and the keyframe, reaching the keyframe
    at its frame, where they are pinned (thesis §4.4). With `keypoints`, the frame's detected
    landmarks add E_kp and E_depth (tasks/body/keypoints.py). mask: (H, W) bool."""
    t0 = time.perf_counter()
    en, x0 = _frame_energy(rig, mask, camera, prev, params, guide, keypoints)
    x = optimise_pose(en, x0, params)
    return _result(en, x, params.frame, en.evals, time.perf_counter() - t0)


class ReferencePoseParams(TaskParams):
    frame: int = Field(ge=0)


@task(version=1)
def reference_pose(fit: ShapeFit, params: ReferencePoseParams) -> PoseFit:
    """The reference frame's pose (refined with the shape) as the start of its chains."""
    return PoseFit(root_translation=fit.root_translation, rotvecs=fit.rotvecs, frame=fit.frame, energy=0.0, e_s=0.0,
                   e_t=0.0, e_i=0.0, iou=fit.iou, evaluations=0, seconds=0.0)


class PosedBodyParams(TaskParams):
    frame: int = Field(ge=0)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) float32 area-weighted unit vertex normals (`surface_normals`)."""
    return surface_normals(vertices, faces).astype(np.float32)


@task(version=1)
def posed_body(rig: Rig, fit: PoseFit, params: PosedBodyParams) -> FittedBody:
    """The full body mesh in a fitted pose (what later stages light, dress and composite)."""
    poser = Poser(rig)
    v = poser.full(fit.root_translation, fit.rotvecs)
    GR_joints = poser.pose(fit.root_translation, fit.rotvecs).joints
    return FittedBody(vertices=v, normals=vertex_normals(v, rig.faces), joints=GR_joints.astype(np.float32),
                      root_translation=fit.root_translation, rotvecs=fit.rotvecs)


class SilhouetteParams(TaskParams):
    frame: int = Field(ge=0)


@task(version=1)
def body_silhouette(body: FittedBody, rig: Rig, camera: Camera, params: SilhouetteParams) -> np.ndarray:
    """(H, W) bool: the full mesh's silhouette at the camera's resolution."""
    view = fit_view(camera, params.frame, camera.height)
    uv, _ = view.project(body.vertices.astype(np.float64))
    return rasterise(uv, rig.faces, view.width, view.height).astype(bool)


__all__ = [
    "EnergyParams", "FittedBody", "InitialPoseParams", "PoseEnergy", "PoseFit", "PoseFitParams", "ShapeFit", "ShapeFitParams",
    "Target", "body_silhouette", "estimate_shape", "fit_pose", "initial_pose", "keyframe_rotvecs", "make_rig", "optimise_pose",
    "posed_body", "reference_pose", "ReferencePoseParams",
]
