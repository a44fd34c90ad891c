"""Body keypoints: the detector task on real pixels, and the E_kp / E_depth terms on
landmarks made here from a known pose (their values, robustness, and the ambiguities of a
silhouette they resolve)."""

from __future__ import annotations

import numpy as np
import pytest

from schemas.edits import PoseKeyframe
from schemas.errors import InputError
from tasks.body.joints import INDEX, J
from tasks.body.keypoints import JOINT_LANDMARKS, LANDMARKS, Keypoints
from tasks.camera import Camera
from tests.test_body_fit import SHAPE, _camera, _truth_mask


@pytest.fixture(scope="module")
def rig(body):
    from tasks.body.rig import RigParams, build_rig

    return build_rig(body, SHAPE, RigParams())


def _landmarks(rig, cam: Camera, frame: int, t: np.ndarray, r: np.ndarray, depth_scale: float = 0.5) -> Keypoints:
    """What a perfect detector would report for the body in pose (t, r): the joints' pixels at
    the camera's resolution, and their hip-centred camera-axis positions with the depth
    shrunk by `depth_scale`, as BlazePose's come out."""
    from tasks.body.rig import Poser
    from tasks.body.silhouette import fit_view

    joints = Poser(rig).pose(t, r).joints.astype(np.float64)
    joints[:, 2] -= Poser(rig).pose(t, r).proxy[:, 2].min()  # on the floor, as _truth_mask puts the mesh
    view = fit_view(cam, frame, cam.height)
    uv, _ = view.project(joints)
    camxyz = joints @ view.R.T + view.t
    hips = camxyz[[INDEX["upperleg01.L"], INDEX["upperleg01.R"]]].mean(axis=0)
    out_uv = np.zeros((len(LANDMARKS), 2), np.float32)
    world = np.zeros((len(LANDMARKS), 3), np.float32)
    vis = np.zeros(len(LANDMARKS), np.float32)
    for j, m in JOINT_LANDMARKS:
        k = LANDMARKS.index(m)
        out_uv[k] = uv[INDEX[j]]
        world[k] = (camxyz[INDEX[j]] - hips) * [1, 1, depth_scale]
        vis[k] = 0.99
    return Keypoints(uv=out_uv, visibility=vis, world=world, found=True, frame=frame, width=cam.width, height=cam.height)


def test_detector_task_validates_its_frame_and_reports_an_empty_one():
    from tasks.body.detector import DetectorConfig, KeypointParams, detect_keypoints, load_pose_detector

    det = load_pose_detector(DetectorConfig())
    with pytest.raises(InputError, match=r"frame 4: keypoints need an \(H, W, 3\) uint8 RGB image, got \(40, 60\)"):
        detect_keypoints(np.zeros((40, 60), np.uint8), det, KeypointParams(frame=4))
    k = detect_keypoints(np.full((144, 256, 3), 90, np.uint8), det, KeypointParams(frame=2))
    assert not k.found and not k.visibility.any() and (k.width, k.height, k.frame) == (256, 144, 2)


def test_keypoint_reprojection_term_is_zero_at_the_truth_and_robust(rig):
    from tasks.body.fit import EnergyParams, PoseEnergy, Target
    from tasks.body.rig import Poser
    from tasks.body.space import make_space

    cam = _camera(480, 360)
    r = np.zeros((J, 3))
    r[INDEX["upperarm01.L"]] = (0, -0.9, 0)
    kp = _landmarks(rig, cam, 0, np.zeros(3), r)
    mask = _truth_mask(rig, cam, 0, np.zeros(3), r)
    # E_lean off: these landmarks' depths are the detector's, half the true ones, which tilts the trunk seen
    # from the side (its own test is below)
    params = EnergyParams(fit_height=360, lean_weight=0.0)
    target = Target(mask, cam, 0, 360, kp, params)
    kt = target.keypoints
    poser, space = Poser(rig), make_space(rig.heads, floor=True)
    en = PoseEnergy(rig, poser, space, target, params, None)
    x = space.from_pose(np.zeros(3), r)
    _, _, _, posed = en.pose(x)
    uv, z = target.view.project(posed.joints)
    assert kt.reprojection(uv) < 1e-6 and kt.depth_order(z) == 0.0
    # one landmark 5 px off: Geman-McClure's c σ² d² / (d² + σ²); 1,000 px off: at most c σ²
    wrist = [k for k, (j, _) in enumerate(JOINT_LANDMARKS) if j == "wrist.L"][0]
    for d, expect in ((5.0, 0.99 * 100 * 25 / 125), (1000.0, 0.99 * 100 * 1e6 / (1e6 + 100))):
        moved = uv.copy()
        moved[INDEX["wrist.L"], 0] += d
        assert kt.reprojection(moved) == pytest.approx(expect, rel=1e-4)
    assert kt.reprojection(uv + 1e4) < len(JOINT_LANDMARKS) * 100
    # the weights: E adds keypoint_weight * E_kp; landmarks seen less surely than the threshold do not count
    off = PoseEnergy(rig, poser, space, Target(mask, cam, 0, 360), params, None)
    far = x.copy()
    far[space.indices("lowerarm01.L")[0]] += 0.6
    assert en(far) - off(far) == pytest.approx(params.keypoint_weight * kt.reprojection(target.view.project(en.pose(far)[3].joints)[0]), rel=1e-6)
    dim = Keypoints(uv=kp.uv, visibility=np.where(np.arange(len(LANDMARKS)) == LANDMARKS.index(JOINT_LANDMARKS[wrist][1]), 0.3, kp.visibility),
                    world=kp.world, found=True, frame=0, width=480, height=360)
    kt_dim = Target(mask, cam, 0, 360, dim, params).keypoints
    moved = uv.copy()
    moved[INDEX["wrist.L"], 0] += 30
    assert kt_dim.reprojection(moved) < 1e-6 < kt.reprojection(moved)
    # landmarks from another image size are refused; a frame without a person adds nothing
    with pytest.raises(InputError, match="keypoints of frame 0: found on a 640x360 image, the camera is 480x360"):
        Target(mask, cam, 0, 360, Keypoints.none(0, 640, 360), params)
    assert Target(mask, cam, 0, 360, Keypoints.none(0, 480, 360), params).keypoints is None


def test_depth_order_breaks_the_leg_in_front_or_behind_mirror(rig):
    """Seen from the front, a leg swung forward and the same leg swung back have nearly the
    same silhouette and the same 2D keypoints; the detector's depth order tells them apart."""
    from tasks.body.fit import EnergyParams, PoseEnergy, Target
    from tasks.body.rig import Poser
    from tasks.body.space import make_space
    from tasks.metrics import mask_iou

    cam = _camera(480, 360)
    poser, space = Poser(rig), make_space(rig.heads, floor=True)
    params = EnergyParams(fit_height=360)
    pose, sil, kps, x = {}, {}, {}, {}
    for name, sign in (("forward", -1.0), ("backward", 1.0)):
        r = np.zeros((J, 3))
        r[INDEX["upperleg01.L"]] = (sign * 0.7, 0, 0)  # -X swings the leg forward
        pose[name] = r
        sil[name] = _truth_mask(rig, cam, 0, np.zeros(3), r)
        kps[name] = _landmarks(rig, cam, 0, np.zeros(3), r)
        x[name] = space.from_pose(np.zeros(3), r)
    assert mask_iou(sil["forward"], sil["backward"]) > 0.85
    ankle = LANDMARKS.index("left_ankle")
    assert kps["forward"].world[ankle, 2] < -0.15 < 0.15 < kps["backward"].world[ankle, 2]  # in front / behind the hips
    for name, other in (("forward", "backward"), ("backward", "forward")):
        target = Target(sil[name], cam, 0, 360, kps[name], params)
        en = PoseEnergy(rig, poser, space, target, params, None)
        no_depth = PoseEnergy(rig, poser, space, target, params.model_copy(update={"depth_weight": 0.0}), None)
        # the 2D terms barely separate them; the depth order costs the mirrored leg decimetres
        _, _, _, wrong = en.pose(x[other])
        excess = target.keypoints.depth_order(target.view.project(wrong.joints)[1])
        assert excess > 0.1
        assert en(x[other]) - no_depth(x[other]) == pytest.approx(params.depth_weight * excess, rel=1e-6)
        assert en(x[name]) == no_depth(x[name])
        assert en(x[name]) < en(x[other])


@pytest.mark.body
def test_keypoints_tell_the_initial_pose_its_front_from_its_back(body, rig):
    """An actor turned away from the camera casts almost the silhouette of one facing it; the
    initial pose's search over turns about the vertical finds the back with its keypoints."""
    from tasks.body.fit import EnergyParams, InitialPoseParams, initial_pose
    from tasks.synth.poses import preset

    cam = _camera(320, 240, frames=1)
    r = preset("arms_up").astype(np.float64)
    r[0] = (0, 0, np.pi - 0.3)  # facing away, a little turned
    kp = _landmarks(rig, cam, 0, np.zeros(3), r)
    mask = _truth_mask(rig, cam, 0, np.zeros(3), r)
    params = InitialPoseParams(frame=0, energy=EnergyParams(fit_height=240))
    from scipy.spatial.transform import Rotation

    def turn_error(keypoints) -> float:
        fit = initial_pose(mask, cam, body, PoseKeyframe(frame=0, preset="arms_up"), params, keypoints)
        return float(np.degrees((Rotation.from_rotvec(fit.rotvecs[0]) * Rotation.from_rotvec(r[0]).inv()).magnitude()))

    assert turn_error(kp) < 15
    # the silhouette alone barely tells them apart: the actor facing the camera, turned the
    # other way, covers the mask almost as well, and only the keypoints make it cost
    from tasks.body.fit import PoseEnergy, Target
    from tasks.body.rig import Poser
    from tasks.body.silhouette import iou
    from tasks.body.space import make_space

    poser, space = Poser(rig), make_space(rig.heads, floor=True)
    front = r.copy()
    front[0] = (0, 0, 0.3)

    def energy(keypoints, rv):
        en = PoseEnergy(rig, poser, space, Target(mask, cam, 0, 240, keypoints, params.energy), params.energy, None)
        return en.terms(space.from_pose(np.zeros(3), rv))

    e_back, e_front = energy(None, r), energy(None, front)
    assert iou(e_front[4], Target(mask, cam, 0, 240).mask) > 0.85 and e_front[1] < e_back[1] + 400
    assert energy(kp, front)[0] - energy(kp, r)[0] > 2 * abs(e_front[0] - e_back[0]) + 500


def test_turn_term_follows_the_detected_shoulder_and_hip_lines(rig):
    """E_turn is zero at the detected turn, c (1 - cos Δθ) per line away from it, bounded where
    the detector swaps left and right, and ignores lines it cannot trust."""
    import dataclasses

    from scipy.spatial.transform import Rotation

    from tasks.body.fit import EnergyParams, PoseEnergy, Target
    from tasks.body.rig import Poser
    from tasks.body.space import make_space

    cam = _camera(480, 360)
    poser, space = Poser(rig), make_space(rig.heads, floor=True)
    params = EnergyParams(fit_height=360)
    r = np.zeros((J, 3))
    r[0] = (0, 0, 0.5)  # turned 29 degrees about the vertical
    kp = _landmarks(rig, cam, 0, np.zeros(3), r, depth_scale=1.0)
    target = Target(_truth_mask(rig, cam, 0, np.zeros(3), r), cam, 0, 360, kp, params)
    kt = target.keypoints
    en = PoseEnergy(rig, poser, space, target, params, None)
    no_turn = PoseEnergy(rig, poser, space, target, params.model_copy(update={"turn_weight": 0.0}), None)

    def turned(deg: float) -> tuple[np.ndarray, float]:
        q = r.copy()
        q[0] = (Rotation.from_rotvec([0, 0, np.radians(deg)]) * Rotation.from_rotvec(r[0])).as_rotvec()
        x = space.from_pose(np.zeros(3), q)
        _, _, _, posed = en.pose(x)
        return x, kt.turn(posed.joints @ target.view.R.T + target.view.t)

    assert len(kt.turn_lines) == 2 and turned(0.0)[1] < 1e-6
    values = [turned(d)[1] for d in (10, 20, 45, 90)]
    assert np.all(np.diff(values) > 0)
    assert values[1] == pytest.approx(2 * 0.99 * (1 - np.cos(np.radians(20))), rel=0.05)
    assert turned(180.0)[1] == pytest.approx(2 * 0.99 * 2, rel=0.02)  # left and right swapped: bounded
    x, e = turned(20.0)
    assert en(x) - no_turn(x) == pytest.approx(params.turn_weight * e, rel=1e-6)
    # hips seen too dimly, shoulders one above the other from above: neither counts
    vis = kp.visibility.copy()
    vis[[LANDMARKS.index("left_hip"), LANDMARKS.index("right_hip")]] = 0.3
    world = kp.world.copy()
    world[LANDMARKS.index("right_shoulder"), [0, 2]] = world[LANDMARKS.index("left_shoulder"), [0, 2]]
    dim = Target(target.mask, cam, 0, 360, dataclasses.replace(kp, visibility=vis, world=world), params).keypoints
    assert dim.turn_lines == []


def test_lean_term_follows_the_detected_trunk_seen_from_the_side(rig):
    """E_lean is zero at the detected trunk, c (1 - cos Δφ) as the trunk leans towards the
    camera away from it, blind to a turn about the vertical (E_turn's part), and off where the
    detector does not see the shoulders."""
    import dataclasses

    from scipy.spatial.transform import Rotation

    from tasks.body.fit import EnergyParams, PoseEnergy, Target
    from tasks.body.rig import Poser
    from tasks.body.space import make_space

    cam = _camera(480, 360)
    poser, space = Poser(rig), make_space(rig.heads, floor=True)
    params = EnergyParams(fit_height=360)
    r = np.zeros((J, 3))
    kp = _landmarks(rig, cam, 0, np.zeros(3), r, depth_scale=1.0)
    target = Target(_truth_mask(rig, cam, 0, np.zeros(3), r), cam, 0, 360, kp, params)
    kt = target.keypoints
    en = PoseEnergy(rig, poser, space, target, params, None)
    no_lean = PoseEnergy(rig, poser, space, target, params.model_copy(update={"lean_weight": 0.0}), None)
    side = cam.R[0].T @ np.array([1.0, 0.0, 0.0])  # the camera's x axis in the world: a lean towards it turns about this

    def posed(axis: np.ndarray, deg: float) -> tuple[np.ndarray, float]:
        q = r.copy()
        q[0] = (Rotation.from_rotvec(np.radians(deg) * axis) * Rotation.from_rotvec(r[0])).as_rotvec()
        x = space.from_pose(np.zeros(3), q)
        _, _, _, p = en.pose(x)
        return x, kt.lean_off(p.joints @ target.view.R.T + target.view.t)

    assert kt.lean is not None and posed(side, 0.0)[1] < 1e-6
    values = [posed(side, d)[1] for d in (10, 20, 40)]
    assert np.all(np.diff(values) > 0)
    assert values[1] == pytest.approx(0.99 * (1 - np.cos(np.radians(20))), rel=0.05)
    assert posed(np.array([0.0, 0.0, 1.0]), 40.0)[1] < 2e-3  # turning about the vertical is not a lean
    x, e = posed(side, 20.0)
    assert en(x) - no_lean(x) == pytest.approx(params.lean_weight * e, rel=1e-6)
    vis = kp.visibility.copy()
    vis[LANDMARKS.index("left_shoulder")] = 0.3
    assert Target(target.mask, cam, 0, 360, dataclasses.replace(kp, visibility=vis), params).keypoints.lean is None


def test_hand_term_turns_the_wrist_towards_the_detected_hand(rig):
    """The wrist's landmark says where the hand starts, not where it points: a hand hanging by
    the thigh and bent towards the camera casts almost the silhouette of a straight one, and
    E_hand (the fitted hand's centre against the mean of the detected index and pinky
    landmarks) finds the bend."""
    from scipy.spatial.transform import Rotation

    from tasks.body.fit import EnergyParams, PoseEnergy, PoseFitParams, Target, optimise_pose
    from tasks.body.keypoints import HAND_LANDMARKS
    from tasks.body.rig import Poser
    from tasks.body.space import make_space

    cam = _camera(480, 360)
    r = np.zeros((J, 3))
    r[INDEX["wrist.L"]] = (0.9, 0.0, 0.0)
    poser, space = Poser(rig), make_space(rig.heads, floor=True)
    r = space.to_pose(space.from_pose(np.zeros(3), r), 0.0)[1]  # the fit's space has no twist about the bone
    kp = _landmarks(rig, cam, 0, np.zeros(3), r)
    # the detected hand: both landmarks at the true hand's centre
    posed = poser.pose(np.zeros(3), r)
    lift = [0, 0, -posed.proxy[:, 2].min()]
    part = rig.body_part == INDEX["wrist.L"]
    hand = (poser.full(np.zeros(3), r)[part].mean(axis=0) + lift)[None]
    uv_full, _ = cam.project(hand, 0)
    marks = kp.uv.copy()
    vis = kp.visibility.copy()
    for m in HAND_LANDMARKS[0][1]:
        marks[LANDMARKS.index(m)] = uv_full[0]
        vis[LANDMARKS.index(m)] = 0.99
    seen = Keypoints(uv=marks, visibility=vis, world=kp.world, found=True, frame=0, width=480, height=360)
    mask = _truth_mask(rig, cam, 0, np.zeros(3), r)
    params = EnergyParams(fit_height=360, lean_weight=0.0)
    x_true = space.from_pose(np.zeros(3), r)
    wrist = space.indices("wrist.L")
    start = x_true.copy()
    start[wrist] = space.from_pose(np.zeros(3), np.zeros((J, 3)))[wrist]

    def fitted_bend(keypoints, hand_weight) -> float:
        p = params.model_copy(update={"hand_weight": hand_weight})
        target = Target(mask, cam, 0, 360, keypoints, p)
        en = PoseEnergy(rig, poser, space, target, p, None)
        x = optimise_pose(en, start, PoseFitParams(frame=0, energy=p, sweeps=2, block_evals=60), free=set(wrist))
        got = space.to_pose(x, 0.0)[1][INDEX["wrist.L"]]
        return float(np.degrees((Rotation.from_rotvec(got) * Rotation.from_rotvec(r[INDEX["wrist.L"]]).inv()).magnitude()))

    # at the truth E_hand is ~0 (the landmarks are the hand's centre); the bend off costs it
    target = Target(mask, cam, 0, 360, seen, params)
    en = PoseEnergy(rig, poser, space, target, params, None)
    w = en.hands

    def cost(x) -> float:
        posed = en.pose(x)[3]
        hands = target.view.project(posed.joints[w] + np.einsum("hab,hb->ha", posed.rot[w], en.hand_offset))[0]
        return target.keypoints.hands(hands)

    assert target.keypoints.hand_conf.tolist() == [pytest.approx(0.99), 0.0]
    # (~1.4 px off at the truth: the rigidly carried rest centre against the skinned one)
    assert cost(x_true) < 5.0 < 20.0 < cost(start)

    with_hand, without = fitted_bend(seen, 2.0), fitted_bend(seen, 0.0)
    assert with_hand < 5 < 20 < without, (with_hand, without)  # measured 1.4 and 33 degrees


def test_face_points_sit_on_the_nose_and_beside_the_ears(rig):
    """The rest-mesh points E_face stands for the detector's nose and ears: the nose tip in
    front of the head on its midline, the ears left (+X) and right of it, mirror images."""
    from tasks.body.joints import MAJOR_JOINTS
    from tasks.body.keypoints import EAR_OFFSET, face_points

    head = rig.body_part == MAJOR_JOINTS.index("head")
    v = rig.vertices[head].astype(np.float64)
    nose, left, right = face_points(rig.vertices, rig.body_part, MAJOR_JOINTS.index("head"))
    assert nose[1] == pytest.approx(v[:, 1].min(), abs=0.01)  # the most forward (-Y)
    assert abs(nose[0] - v[:, 0].mean()) <= 0.005
    assert left[0] == pytest.approx(v[:, 0].max() - EAR_OFFSET[0]) and right[0] == pytest.approx(v[:, 0].min() + EAR_OFFSET[0])
    assert left[1] == pytest.approx(right[1], abs=0.01) and left[2] == pytest.approx(right[2], abs=0.01)
    assert nose[1] < left[1] - 0.05  # the ears well behind the nose
    with pytest.raises(ValueError, match="head"):
        face_points(rig.vertices, rig.body_part, 99)


def _with_face(rig, cam: Camera, r: np.ndarray) -> Keypoints:
    """A perfect detector's landmarks of the body in pose r (root at the origin, stood on the
    floor), with its nose and ears where the fitted head carries `face_points`."""
    from tasks.body.joints import MAJOR_JOINTS
    from tasks.body.keypoints import FACE_LANDMARKS, face_points
    from tasks.body.rig import Poser

    kp = _landmarks(rig, cam, 0, np.zeros(3), r)
    posed = Poser(rig).pose(np.zeros(3), r)
    lift = np.array([0, 0, -posed.proxy[:, 2].min()])
    h = INDEX["head"]
    pts = face_points(rig.vertices, rig.body_part, MAJOR_JOINTS.index("head"))
    uv_full, _ = cam.project(posed.joints[h] + (pts - rig.heads[h]) @ posed.rot[h].T + lift, 0)
    marks, vis = kp.uv.copy(), kp.visibility.copy()
    for m, at in zip(FACE_LANDMARKS, uv_full):
        marks[LANDMARKS.index(m)] = at
        vis[LANDMARKS.index(m)] = 0.99
    return Keypoints(uv=marks, visibility=vis, world=kp.world, found=True, frame=0, width=cam.width, height=cam.height)


def test_face_term_turns_the_head_towards_the_detected_face(rig):
    """A head turned to one side casts almost the silhouette of one turned as far to the
    other; E_face (the fitted nose tip and ears against the detected ones) tells them apart."""
    from scipy.spatial.transform import Rotation

    from tasks.body.fit import EnergyParams, PoseEnergy, PoseFitParams, Target, optimise_pose
    from tasks.body.rig import Poser
    from tasks.body.space import make_space

    cam = _camera(480, 360)
    poser, space = Poser(rig), make_space(rig.heads, floor=True)
    r = np.zeros((J, 3))
    r[INDEX["head"]] = (0.0, 0.0, 0.7)  # turned 40 degrees about the vertical
    r = space.to_pose(space.from_pose(np.zeros(3), r), 0.0)[1]
    seen = _with_face(rig, cam, r)
    posed = poser.pose(np.zeros(3), r)
    h = INDEX["head"]
    mask = _truth_mask(rig, cam, 0, np.zeros(3), r)
    params = EnergyParams(fit_height=360, lean_weight=0.0)
    x_true = space.from_pose(np.zeros(3), r)
    free = space.indices("neck01") + space.indices("head")
    start = x_true.copy()
    start[space.indices("head")] = -x_true[space.indices("head")]  # the mirror turn

    target = Target(mask, cam, 0, 360, seen, params)
    en = PoseEnergy(rig, poser, space, target, params, None)

    def e_face(x) -> float:
        en.terms(x)
        return float(en.extras()[13])

    assert e_face(x_true) < 1.0 < 50.0 < e_face(start)

    def fitted_turn(face_weight) -> float:
        p = params.model_copy(update={"face_weight": face_weight})
        e = PoseEnergy(rig, poser, space, Target(mask, cam, 0, 360, seen, p), p, None)
        x = optimise_pose(e, start, PoseFitParams(frame=0, energy=p, sweeps=2), free=set(free))
        got = poser.pose(*space.to_pose(x, 0.0)).rot[h]
        return float(np.degrees((Rotation.from_matrix(got) * Rotation.from_matrix(posed.rot[h]).inv()).magnitude()))

    with_face, without = fitted_turn(1.0), fitted_turn(0.0)
    assert with_face < 8 < 25 < without, (with_face, without)  # measured 2.6 and 66 degrees

    # the realignment turns the head of a filtered pose (the chains fit without E_face); without
    # the landmarks, or at weight 0, it leaves the head as the sweep has it
    from tasks.body.fit import PoseFit
    from tasks.body.realign import RealignParams, realign_pose

    t0, r_start = space.to_pose(start, 0.0)
    filtered = PoseFit(root_translation=t0.astype(np.float32), rotvecs=r_start.astype(np.float32), frame=0, energy=0, e_s=0,
                       e_t=0, e_i=0, iou=0.0, evaluations=10, seconds=1.0)
    rp = RealignParams(fit=PoseFitParams(frame=0, energy=params), evals=24, move_m=0.5)

    def realigned_turn(p, keypoints) -> float:
        fit = realign_pose(rig, mask, cam, filtered, p, keypoints=keypoints)
        got = poser.pose(fit.root_translation.astype(np.float64), fit.rotvecs.astype(np.float64)).rot[h]
        return float(np.degrees((Rotation.from_matrix(got) * Rotation.from_matrix(posed.rot[h]).inv()).magnitude()))

    turned, off, blind = (realigned_turn(rp, seen), realigned_turn(rp.model_copy(update={"face_weight": 0.0}), seen),
                          realigned_turn(rp, None))
    assert turned < 8 < 25 < min(off, blind), (turned, off, blind)


def test_head_refit_finds_a_nod_the_chains_missed(rig):
    """realign_pose's head refit from its grid of nods and turns: a head nodded 60 deg
    forward (neck and head) whose filtered pose holds it upright comes back to the nod, which
    the refit from the filtered head alone stops short of (yoga's first bends)."""
    from scipy.spatial.transform import Rotation

    from tasks.body.fit import EnergyParams, PoseFit, PoseFitParams
    from tasks.body.realign import RealignParams, realign_pose
    from tasks.body.rig import Poser
    from tasks.body.space import make_space

    cam = _camera(480, 360)
    poser, space = Poser(rig), make_space(rig.heads, floor=True)
    r = np.zeros((J, 3))
    r[INDEX["neck01"]] = (0.5, 0.0, 0.0)
    r[INDEX["head"]] = (0.55, 0.0, 0.0)
    r = space.to_pose(space.from_pose(np.zeros(3), r), 0.0)[1]
    h = INDEX["head"]
    truth = poser.pose(np.zeros(3), r).rot[h]
    seen, mask = _with_face(rig, cam, r), _truth_mask(rig, cam, 0, np.zeros(3), r)
    upright = r.copy()
    upright[[INDEX["neck01"], h]] = 0.0
    t0, r0 = space.to_pose(space.from_pose(np.zeros(3), upright), 0.0)
    filtered = PoseFit(root_translation=t0.astype(np.float32), rotvecs=r0.astype(np.float32), frame=0, energy=0, e_s=0,
                       e_t=0, e_i=0, iou=0.0, evaluations=10, seconds=1.0)
    rp = RealignParams(fit=PoseFitParams(frame=0, energy=EnergyParams(fit_height=360, lean_weight=0.0)), evals=4, move_m=0.01)

    def nod_error(p) -> float:
        fit = realign_pose(rig, mask, cam, filtered, p, keypoints=seen)
        got = poser.pose(fit.root_translation.astype(np.float64), fit.rotvecs.astype(np.float64)).rot[h]
        return float(np.degrees((Rotation.from_matrix(got) * Rotation.from_matrix(truth).inv()).magnitude()))

    grid = nod_error(rp)
    alone = nod_error(rp.model_copy(update={"head_nods_deg": (0.0,), "head_turns_deg": (0.0,), "head_starts": 1}))
    assert grid < 8 < 12 < alone, (grid, alone)  # measured 5.4 and 17.3 degrees

def test_shape_keypoint_term_tells_where_the_knee_is(body, rig):
    """E_shape's keypoint term: zero at the true shape, and growing as a longer thigh on a shorter
    shin moves the knee away from its landmark (a standing silhouette shows how long a leg is,
    less where its knee bends)."""
    from tasks.body.fit import EnergyParams, ShapeEnergy, ShapeView, Target
    from tasks.body.model import Pose

    cam = _camera(480, 360)
    r = np.zeros((J, 3), np.float32)
    t = np.zeros(3, np.float32)
    target = Target(_truth_mask(rig, cam, 0, t, r), cam, 0, 360, _landmarks(rig, cam, 0, t, r), EnergyParams(fit_height=360))
    names = ("measure-upperleg-height-incr", "measure-lowerleg-height-incr")

    def energy(weight: float, y) -> float:
        en = ShapeEnergy(body, rig, [ShapeView(0, target, Pose(t, r))], True, 30.0, SHAPE, names, "micro", keypoint_weight=weight)
        return en(np.asarray(y, np.float64))

    kp = [energy(1.0, (a, -a)) - energy(0.0, (a, -a)) for a in (0.0, 0.5, 1.0)]
    assert kp[0] < 1.0, kp  # [px²]: the landmarks sit on the true joints
    assert 20.0 < kp[1] < kp[2], kp


def test_pose_terms_kernel_matches_the_numpy_terms(rig):
    """The pose energy's one-launch terms (tasks/body/kernels.py PoseTerms) against the numpy
    functions they stand for - E_reach, E_kp, E_depth, E_hand, E_turn, E_lean, E_face and each foot's
    height and centre - over random poses, to 1e-12 relative, with every term non-zero in some."""
    from tasks.body.fit import EnergyParams, PoseEnergy, Target, foot_state, reach_excess
    from tasks.body.rig import Poser
    from tasks.body.space import make_space
    from tasks.body.support import balance_excess

    cam = _camera()
    t0, r0 = np.zeros(3), np.zeros((J, 3))
    kp = _landmarks(rig, cam, 0, t0, r0)
    uv, vis = kp.uv.copy(), kp.visibility.copy()
    for side in ("left", "right"):  # the hands: index and pinky beside the wrist
        w = uv[LANDMARKS.index(f"{side}_wrist")]
        for m, off in (("index", (6.0, 9.0)), ("pinky", (-4.0, 11.0))):
            uv[LANDMARKS.index(f"{side}_{m}")] = w + off
            vis[LANDMARKS.index(f"{side}_{m}")] = 0.9
    # the face: nose and ears above the shoulders' middle
    for m, off in (("nose", (0.0, 8.0)), ("left_ear", (7.0, 2.0)), ("right_ear", (-7.0, 2.0))):
        uv[LANDMARKS.index(m)] = uv[LANDMARKS.index("left_shoulder")] * 0.5 + uv[LANDMARKS.index("right_shoulder")] * 0.5 + off - (0.0, 60.0)
        vis[LANDMARKS.index(m)] = 0.8
    world = kp.world.copy()  # a wrist and a knee clearly in front of, behind the hips: E_depth orders them
    world[LANDMARKS.index("left_wrist"), 2] -= 0.4
    world[LANDMARKS.index("right_knee"), 2] += 0.3
    kp = Keypoints(uv=uv, visibility=vis, world=world, found=True, frame=0, width=kp.width, height=kp.height)
    space = make_space(rig.heads, True)
    x0 = space.from_pose(t0, r0)
    en = PoseEnergy(rig, Poser(rig), space, Target(_truth_mask(rig, cam, 0, t0, r0), cam, 0, cam.height, kp, EnergyParams()),
                    EnergyParams(), x0.copy())
    kt, view = en.target.keypoints, en.target.view
    assert kt.turn_lines and kt.lean is not None and len(kt.depth_idx) and kt.hand_conf.all() and kt.face_conf.all()
    rng = np.random.default_rng(3)
    seen = np.zeros(14, bool)
    p = en.p
    for _ in range(40):
        x = x0 + rng.normal(0, 0.3, len(x0))
        en.terms(x)
        got = en.extras().copy()
        k = en.kernel
        t, r = space.to_pose(x, 0.0)
        juv, z = view.project(k.joints)
        huv, _ = view.project(k.joints[en.hands] + np.einsum("hab,hb->ha", k.rot[en.hands], en.hand_offset))
        fuv, _ = view.project(k.joints[en.face_joint] + en.face_offset @ k.rot[en.face_joint].T)
        camj = k.joints @ view.R.T + view.t
        height, centre = foot_state(k.proxy, en.feet)
        want = np.r_[reach_excess(en.poser.heads, t, r, k.joints, en.p.reach_behind, k.rot), kt.reprojection(juv),
                     kt.depth_order(z), kt.hands(huv), kt.turn(camj), kt.lean_off(camj), height, centre.ravel(),
                     balance_excess(k.proxy, p.contact_m, p.balance_margin), kt.face(fuv)]
        assert np.allclose(got, want, rtol=1e-12, atol=1e-12), np.abs(got - want).max()
        seen |= np.abs(want) > 1e-6
    assert seen.all()
    # E_balance's support polygon on made-up floors: one point, a segment, collinear points,
    # duplicates, a square with the centre of mass inside and beyond its edge
    k = en.kernel
    P = len(k.proxy)
    for floor in ([(0.1, 0.2)], [(0.0, 0.0), (0.3, 0.1)], [(0.0, 0.0), (0.1, 0.1), (0.2, 0.2), (0.05, 0.05)],
                  [(0.2, 0.0)] * 5, [(-0.1, -0.1), (0.1, -0.1), (0.1, 0.1), (-0.1, 0.1), (0.0, 0.05)],
                  [(0.3, 0.0), (0.5, 0.0), (0.5, 0.2), (0.3, 0.2), (0.4, 0.1), (0.3, 0.1)]):
        pts = rng.normal(0, 0.05, (P, 3)) + [0.0, 0.0, 1.0]  # the body above the floor
        pts[: len(floor), :2] = floor
        pts[: len(floor), 2] = 0.0
        k.proxy[:] = pts
        got = en.extras()[12]
        assert got == pytest.approx(balance_excess(pts, p.contact_m, p.balance_margin), rel=1e-12, abs=1e-12), floor
