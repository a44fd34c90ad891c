"""2D and 3D body keypoints from a learned detector, and the pose-energy terms they give.

Beyond the thesis: a silhouette cannot tell a limb in front of the body from the same limb
behind it, nor which way the body turns about the vertical. MediaPipe's BlazePose (the pose
landmarker whose model ships inside the `mediapipe` 0.10.14 wheel; nothing is downloaded)
finds 33 landmarks per frame: image positions with a visibility, and hip-centred 3D positions
in metres in the camera's axes ("world landmarks": x right, y down, z away from the camera).
Six terms use them:

- E_kp (2D): Σ_j c_j σ² d_j² / (d_j² + σ²) over the shoulders, elbows, wrists, hips, knees
  and ankles, d_j the distance [px at the fitting resolution] between the fitted joint's
  projection and its landmark, c_j the landmark's visibility (0 below `min_visibility`).
  Geman-McClure: ~d² near the landmark, at most σ² per joint, so a mis-detected or
  swapped limb costs a bounded amount instead of dragging the body.
- E_depth (ordinal depth): the detector's depths are too shallow (about half the true ones
  on our synthetic sequences) but their signs are right where they are large. For an elbow,
  wrist, knee, ankle or shoulder whose landmark lies more than `depth_min` [m] in front of
  or behind the hips' centre, the fitted joint must lie at least `depth_share` of that on
  the same side: Σ_j max(0, share |m_j| - sign(m_j) (z_j - z_hips)) [m].
- E_turn (the body's turn about the vertical): the detector's 3D shoulder line and hip line,
  seen from above (their direction in the camera's x-z plane), follow the true ones within
  ~5° on our synthetic yoga, where the silhouette and the 2D keypoints let the fit lag a
  turn by 20-40°. For each line whose landmarks are both seen and which spans at least
  `turn_min` [m] in that plane: c (1 - cos Δθ), Δθ the angle between the fitted line
  (left joint to right joint) and the detected one, c the lower of its two visibilities;
  smooth near the detection and bounded (at most 2) where the detector swaps left and right.
- E_lean (the trunk's lean towards or away from the camera): the detector's 3D line from the
  hips' centre to the shoulders' centre, seen from the side (its direction in the camera's
  y-z plane), followed the true one within 1-6° (the standard deviation per 20 frames) over
  the whole of yoga, the fold included; the silhouette barely sees such a lean, and the fit
  leaned 20° towards the camera in warrior 2 (a nearer trunk looks wider, and made up for
  shoulders fitted ~2 cm too narrow) and lagged the fold by 30°. Where all four landmarks are
  seen and the line spans at least `turn_min` [m] in that plane: c (1 - cos Δφ), Δφ the angle
  between the fitted line and the detected one, c the lowest of the four visibilities.
- E_hand (2D): E_kp's Geman-McClure cost for each hand, d the distance between the fitted
  hand's centre (the mean of its rest vertices, carried by the wrist bone) and the detected
  hand (`hand_uv`: the mean of its index and pinky landmarks, both seen). The wrist's
  landmark says where the hand starts, not which way it points; on yoga the detected hand
  lay 12-17 px (median, 1080p) from the true one, the fitted one 34-75 px where its wrist
  bent away; with E_hand at weight 1, 3-26 px (MPJPE 83.6 -> 79.1 mm; weight 2: 90.3 mm;
  the hand's offset from the wrist in place of its position, weight 2: 94.5 mm).

- E_face (2D): E_kp's Geman-McClure cost for the nose and both ears (FACE_LANDMARKS), d the
  distance between the detected landmark and a point carried by the fitted head
  (`face_points`: the nose tip, and a point beside each ear where the detector puts it). A
  head's silhouette barely shows which way it faces. The ears pin the turn about the
  vertical, which the eyes, 3 cm either side of the nose, did not (an earlier E_face on the
  nose and eyes, in every fit: yoga's head 32 -> 28 deg from the truth). Off in the chains
  (EnergyParams.face_weight, which says why); the realignment refits each frame's neck and
  head with it (tasks/body/realign.py).

The detector itself, a per-worker resource, is tasks/body/detector.py.

Joint <-> landmark: anny's upperarm01 (shoulder), lowerarm01 (elbow), wrist, upperleg01
(hip), lowerleg01 (knee) and foot (ankle) heads, .L being the actor's left as in BlazePose.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from tasks.body.joints import INDEX

#: BlazePose's 33 landmarks.
LANDMARKS: tuple[str, ...] = (
    "nose", "left_eye_inner", "left_eye", "left_eye_outer", "right_eye_inner", "right_eye", "right_eye_outer",
    "left_ear", "right_ear", "mouth_left", "mouth_right", "left_shoulder", "right_shoulder", "left_elbow",
    "right_elbow", "left_wrist", "right_wrist", "left_pinky", "right_pinky", "left_index", "right_index",
    "left_thumb", "right_thumb", "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle",
    "left_heel", "right_heel", "left_foot_index", "right_foot_index",
)
L = len(LANDMARKS)
_LM = {n: i for i, n in enumerate(LANDMARKS)}

#: (anny joint, BlazePose landmark) pairs E_kp compares.
JOINT_LANDMARKS: tuple[tuple[str, str], ...] = tuple(
    (f"{joint}.{s[0].upper()}", f"{s}_{lm}")
    for s in ("left", "right")
    for joint, lm in (("upperarm01", "shoulder"), ("lowerarm01", "elbow"), ("wrist", "wrist"),
                      ("upperleg01", "hip"), ("lowerleg01", "knee"), ("foot", "ankle"))
)
_KP_JOINTS = np.asarray([INDEX[j] for j, _ in JOINT_LANDMARKS])
#: (wrist joint, (index landmark, pinky landmark)) of each hand, left first
HAND_LANDMARKS: tuple[tuple[str, tuple[str, str]], ...] = (
    ("wrist.L", ("left_index", "left_pinky")), ("wrist.R", ("right_index", "right_pinky")))
_HAND_MARKS = np.asarray([[LANDMARKS.index(a), LANDMARKS.index(b)] for _, (a, b) in HAND_LANDMARKS])
#: the landmarks E_face compares with points of the fitted head (`face_points`)
FACE_LANDMARKS: tuple[str, ...] = ("nose", "left_ear", "right_ear")
_FACE_MARKS = np.asarray([_LM[m] for m in FACE_LANDMARKS])
_KP_MARKS = np.asarray([_LM[m] for _, m in JOINT_LANDMARKS])
#: the subset whose depth relative to the hips E_depth orders (every pair but the hips)
_DEPTH = np.asarray([k for k, (j, _) in enumerate(JOINT_LANDMARKS) if not j.startswith("upperleg01")])
_HIP_JOINTS = np.asarray([INDEX["upperleg01.L"], INDEX["upperleg01.R"]])
_HIP_MARKS = np.asarray([_LM["left_hip"], _LM["right_hip"]])
_SHOULDER_JOINTS = np.asarray([INDEX["upperarm01.L"], INDEX["upperarm01.R"]])
_SHOULDER_MARKS = np.asarray([_LM["left_shoulder"], _LM["right_shoulder"]])
#: the lines whose turn E_turn compares: (left joint, right joint), (left landmark, right landmark)
_TURN_LINES = (
    ((INDEX["upperarm01.L"], INDEX["upperarm01.R"]), (_LM["left_shoulder"], _LM["right_shoulder"])),
    ((INDEX["upperleg01.L"], INDEX["upperleg01.R"]), (_LM["left_hip"], _LM["right_hip"])),
)

@dataclass(frozen=True)
class Keypoints:
    """One frame's landmarks (BlazePose order, LANDMARKS): uv (L, 2) float32 [px, source
    resolution, from the top-left corner]; visibility (L,) float32 in [0, 1] (all 0 when no
    person was found); world (L, 3) float32 [m], hip-centred, camera axes (x right, y down,
    z away from the camera); found; frame; width, height of the frame [px]."""

    uv: np.ndarray
    visibility: np.ndarray
    world: np.ndarray
    found: bool
    frame: int
    width: int
    height: int

    @classmethod
    def none(cls, frame: int, width: int, height: int) -> "Keypoints":
        return cls(uv=np.zeros((L, 2), np.float32), visibility=np.zeros(L, np.float32), world=np.zeros((L, 3), np.float32),
                   found=False, frame=frame, width=width, height=height)


#: where the detector's ears lie from the head's outermost vertex on each side [m]: (inward, forward, up),
#: calibrated on `walk` (75 frames; for each landmark the head vertex whose projection lies nearest the detection,
#: median over the frames; the two sides averaged)
EAR_OFFSET = (0.020, 0.033, 0.0125)


def face_points(vertices: np.ndarray, body_part: np.ndarray, head_part: int) -> np.ndarray:
    """(3, 3) float64 rest positions [m] standing for FACE_LANDMARKS - the nose tip and the
    left and right ear - from the vertices (V, 3) [m] whose body_part (V,) is `head_part`.
    anny's rest frame: the body faces -Y, +X is the actor's left, +Z up. The nose tip is the
    head's most forward vertex within 5 mm of its midline (the mean X of its vertices). The
    detector's ear is not the head's outermost point (the rim of the ear) but EAR_OFFSET from
    it, nearer the face. On yoga's true body the detector's nose lies 7.7 px (median, 1080p)
    from the nose tip, its ears 14.0 and 10.2 px from these points (21.6 and 15.1 px from the
    outermost vertices)."""
    head = np.flatnonzero(np.asarray(body_part) == head_part)
    if head.size < 3:
        raise ValueError(f"face_points: the head (body part {head_part}) has {head.size} vertices, expected at least 3")
    v = np.asarray(vertices, np.float64)[head]
    off = np.abs(v[:, 0] - v[:, 0].mean())
    mid = off <= max(0.005, off.min())
    nose = v[mid][np.argmin(v[mid, 1])]
    inward, forward, up = EAR_OFFSET
    left = v[np.argmax(v[:, 0])] + [-inward, -forward, up]
    right = v[np.argmin(v[:, 0])] + [inward, -forward, up]
    return np.stack([nose, left, right])


# --------------------------------------------------------------------------------------
# the energy terms
def _seen(keypoints: Keypoints, marks: np.ndarray, min_visibility: float) -> np.ndarray:
    """(K,) float64 visibility of landmarks `marks` (K,), or of the least visible of each row
    of `marks` (K, M), 0 where it is below min_visibility or no person was found."""
    vis = np.asarray(keypoints.visibility, np.float64)[marks]
    if vis.ndim == 2:
        vis = vis.min(axis=1)
    return np.where(vis >= min_visibility, vis, 0.0) if keypoints.found else np.zeros(len(marks))


def face_uv(keypoints: Keypoints, min_visibility: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """The detected face, FACE_LANDMARKS order: ((3, 2) float64 [px, source resolution];
    (3,) float64 visibility, 0 where it is below min_visibility or no person was found)."""
    return np.asarray(keypoints.uv, np.float64)[_FACE_MARKS], _seen(keypoints, _FACE_MARKS, min_visibility)


def hand_uv(keypoints: Keypoints, min_visibility: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """The detected hands, HAND_LANDMARKS order: ((2, 2) float64 [px, source resolution]: the
    mean of each hand's index and pinky landmarks; (2,) float64: the lower of their two
    visibilities, 0 where it is below min_visibility or no person was found)."""
    return np.asarray(keypoints.uv, np.float64)[_HAND_MARKS].mean(axis=1), _seen(keypoints, _HAND_MARKS, min_visibility)


class KeypointTerms:
    """E_kp, E_hand, E_depth, E_turn and E_lean of one frame at the fitting resolution (see the module doc).

    keypoints: the frame's landmarks; scale: fitting / source pixels; sigma [px],
    min_visibility, depth_min [m], depth_share as in EnergyParams."""

    def __init__(self, keypoints: Keypoints, scale: float, sigma: float, min_visibility: float,
                 depth_min: float, depth_share: float, turn_min: float = 0.1) -> None:
        vis = np.asarray(keypoints.visibility, np.float64)
        self.conf = _seen(keypoints, _KP_MARKS, min_visibility)
        self.uv = np.asarray(keypoints.uv, np.float64)[_KP_MARKS] * scale
        self.s2 = float(sigma) ** 2
        hands, self.hand_conf = hand_uv(keypoints, min_visibility)
        self.hand_uv = hands * scale
        face, self.face_conf = face_uv(keypoints, min_visibility)
        self.face_uv = face * scale
        world = np.asarray(keypoints.world, np.float64)
        m = world[_KP_MARKS[_DEPTH], 2] - world[_HIP_MARKS, 2].mean()
        hips_seen = keypoints.found and bool((vis[_HIP_MARKS] >= min_visibility).all())
        use = hips_seen & (self.conf[_DEPTH] > 0) & (np.abs(m) > depth_min)
        self.depth_idx = _DEPTH[use]
        self.depth_need = depth_share * np.abs(m[use])
        self.depth_sign = np.sign(m[use])
        turn = []
        for joints, (a, b) in _TURN_LINES:
            d = world[b, [0, 2]] - world[a, [0, 2]]
            c = min(vis[a], vis[b])
            if keypoints.found and c >= min_visibility and np.hypot(*d) >= turn_min:
                turn.append((joints, d / np.hypot(*d), float(c)))
        self.turn_lines = turn
        self.lean: tuple[np.ndarray, float] | None = None
        d = world[_SHOULDER_MARKS, 1:].mean(axis=0) - world[_HIP_MARKS, 1:].mean(axis=0)
        c = float(vis[np.r_[_SHOULDER_MARKS, _HIP_MARKS]].min())
        if keypoints.found and c >= min_visibility and np.hypot(*d) >= turn_min:
            self.lean = (d / np.hypot(*d), c)
        self.active = bool(self.conf.any() or self.hand_conf.any() or self.face_conf.any())

    def reprojection(self, joints_uv: np.ndarray) -> float:
        """E_kp [px²]: joints_uv (J, 3)->(J, 2) projections of all major joints [px, fitting res]."""
        return self._robust(joints_uv[_KP_JOINTS], self.uv, self.conf)

    def _robust(self, got: np.ndarray, want: np.ndarray, conf: np.ndarray) -> float:
        """Σ_k conf_k σ² d_k² / (d_k² + σ²), d_k the distance of got (K, 2) to want (K, 2) [px]."""
        d2 = ((np.asarray(got, np.float64) - want) ** 2).sum(axis=1)
        return float((conf * self.s2 * d2 / (d2 + self.s2)).sum())

    def hands(self, hands_uv: np.ndarray) -> float:
        """E_hand [px²]: hands_uv (2, 2) projections of the fitted hands' centres, left first
        [px, fitting res]."""
        return self._robust(hands_uv, self.hand_uv, self.hand_conf)

    def face(self, face_uv: np.ndarray) -> float:
        """E_face [px²]: face_uv (3, 2) projections of the fitted head's nose tip and ears
        (`face_points`), FACE_LANDMARKS order [px, fitting res]."""
        return self._robust(face_uv, self.face_uv, self.face_conf)

    def depth_order(self, joints_depth: np.ndarray) -> float:
        """E_depth [m]: joints_depth (J,) camera depths of all major joints [m]."""
        if not len(self.depth_idx):
            return 0.0
        rel = joints_depth[_KP_JOINTS[self.depth_idx]] - joints_depth[_HIP_JOINTS].mean()
        return float(np.maximum(0.0, self.depth_need - self.depth_sign * rel).sum())

    def turn(self, joints_cam: np.ndarray) -> float:
        """E_turn [unitless, at most 2 per line]: joints_cam (J, 3) all major joints in camera
        coordinates [m] (x right, y down, z forward)."""
        e = 0.0
        for (a, b), want, c in self.turn_lines:
            d = joints_cam[b, [0, 2]] - joints_cam[a, [0, 2]]
            n = np.hypot(*d)
            cos = float(d @ want / n) if n > 1e-9 else 0.0
            e += c * (1.0 - cos)
        return e

    def lean_off(self, joints_cam: np.ndarray) -> float:
        """E_lean [unitless, at most 2]: joints_cam (J, 3) all major joints in camera
        coordinates [m] (x right, y down, z forward); 0 where the detector gave no trunk line."""
        if self.lean is None:
            return 0.0
        want, c = self.lean
        d = joints_cam[_SHOULDER_JOINTS, 1:].mean(axis=0) - joints_cam[_HIP_JOINTS, 1:].mean(axis=0)
        n = np.hypot(*d)
        return c * (1.0 - (float(d @ want / n) if n > 1e-9 else 0.0))


def joint_uv(keypoints: Keypoints) -> tuple[np.ndarray, np.ndarray]:
    """((len(JOINT_LANDMARKS), 2) [px], (len(JOINT_LANDMARKS),) visibility): the landmarks
    E_kp compares, in JOINT_LANDMARKS order."""
    return np.asarray(keypoints.uv)[_KP_MARKS], np.asarray(keypoints.visibility)[_KP_MARKS] * keypoints.found


__all__ = ["FACE_LANDMARKS", "HAND_LANDMARKS", "JOINT_LANDMARKS", "KeypointTerms", "Keypoints", "LANDMARKS", "face_points",
           "face_uv", "hand_uv", "joint_uv"]
