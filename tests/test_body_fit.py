"""Shape and pose from silhouettes: the fast rig, silhouettes, energies, the fits, the edits
and the exports, on small synthetic views built here."""

from __future__ import annotations

import numpy as np
import pytest

from schemas.edits import PoseKeyframe
from schemas.errors import InputError
from tasks.body.joints import INDEX, J
from tasks.body.model import Pose, Shape
from tasks.camera import Camera

SHAPE = Shape(macro={"gender": 0.3, "height": 0.6, "weight": 0.4})


def _camera(w: int = 320, h: int = 240, frames: int = 4) -> Camera:
    from tasks.synth.recipes import look_at

    R, t = look_at(np.array([0.0, -5.0, 1.0]), np.array([0.0, 0.0, 0.95]))
    f = (w / 2) / np.tan(np.radians(22.5))
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
    return Camera(K=np.repeat(K[None], frames, 0), R=np.repeat(R[None], frames, 0), t=np.repeat(t[None], frames, 0), width=w, height=h)


@pytest.fixture(scope="module")
def rig(body):
    from tasks.body.rig import RigParams, build_rig

    return build_rig(body, SHAPE, RigParams())


def _truth_mask(rig, cam: Camera, frame: int, t: np.ndarray, r: np.ndarray) -> np.ndarray:
    from tasks.body.rig import Poser
    from tasks.body.silhouette import fit_view, rasterise

    v = Poser(rig).full(t, r).astype(np.float64)
    v[:, 2] -= v[:, 2].min()
    view = fit_view(cam, frame, cam.height)
    uv, _ = view.project(v)
    return rasterise(uv, rig.faces, cam.width, cam.height).astype(bool)


def test_rig_matches_anny_forward(body, rig):
    from tasks.body.rig import Poser

    rng = np.random.default_rng(3)
    for _ in range(3):
        r = rng.normal(0, 0.3, (J, 3)).astype(np.float32)
        t = rng.normal(0, 0.2, 3).astype(np.float32)
        ref = body.forward(SHAPE, [Pose(t, r)])
        poser = Poser(rig)
        err = np.linalg.norm(poser.full(t, r) - ref.vertices[0], axis=1)  # m
        assert err.mean() < 3e-4 and err.max() < 6e-3
        assert np.abs(poser.pose(t, r).joints - ref.joints[0]).max() < 1e-5
    assert np.allclose(rig.weights.sum(1), 1, atol=1e-5)
    from tasks.body.fit import shaped_vertices

    assert np.abs(shaped_vertices(body, SHAPE, Pose(t, r)) - ref.vertices[0]).max() < 1e-5
    assert 1.4 < rig.stature < 2.1


def test_proxy_silhouette_agrees_with_the_full_mesh(body, rig):
    from tasks.body.rig import Poser
    from tasks.body.silhouette import fit_view, iou, rasterise

    cam = _camera(480, 360)
    view = fit_view(cam, 0, 360)
    poser = Poser(rig)
    r = np.zeros((J, 3))
    r[INDEX["upperarm01.L"]] = (0, -0.9, 0)
    posed = poser.pose(np.zeros(3), r)
    full = rasterise(view.project(poser.full(np.zeros(3), r).astype(np.float64))[0], rig.faces, view.width, view.height).copy()
    proxy = rasterise(view.project(posed.proxy)[0], rig.proxy_faces, view.width, view.height)
    assert full.sum() > 3000
    assert iou(full, proxy) > 0.95
    assert len(rig.proxy_faces) < len(rig.faces) / 5
    # the decimated proxy cuts inside the curved surface; inflated by proxy_inflate it covers
    # about what the full mesh does, where the bare one fell short
    from tasks.body.rig import RigParams, build_rig

    assert 0.0002 < rig.proxy_inflate < 0.003
    bare = build_rig(body, SHAPE, RigParams(inflate=False))
    assert bare.proxy_inflate == 0.0 and np.allclose(bare.proxy_rest, bare.vertices[bare.proxy_index])
    bare_sil = rasterise(view.project(Poser(bare).pose(np.zeros(3), r).proxy)[0], bare.proxy_faces, view.width, view.height)
    assert abs(proxy.sum() / full.sum() - 1) < 0.5 * abs(bare_sil.sum() / full.sum() - 1)


def test_replayed_launch_runs_the_recorded_kernel_and_falls_back_without_warps_packing(monkeypatch):
    """`replay` of a recorded CPU launch runs it on the buffers it was recorded with (every call
    sees their current contents), and where this warp lacks the packing it uses, it is the
    recorded launch itself."""
    import warp as wp

    import warp._src.context as wctx
    from tasks.body.silhouette import _quiet, replay

    _quiet(wp)

    @wp.kernel
    def twice(a: wp.array(dtype=wp.float64), out: wp.array(dtype=wp.float64)):
        i = wp.tid()
        out[i] = a[i] * wp.float64(2.0)

    a, out = np.arange(5.0), np.zeros(5)
    cmd = wp.launch(twice, dim=5, device="cpu", record_cmd=True,
                    inputs=[wp.array(a, dtype=wp.float64, device="cpu", copy=False),
                            wp.array(out, dtype=wp.float64, device="cpu", copy=False)])
    run = replay(cmd)
    assert run != cmd.launch
    a[:] = [1, 2, 3, 4, 5]
    run()
    assert np.array_equal(out, [2, 4, 6, 8, 10])
    monkeypatch.delattr(wctx, "_build_cpu_args_structs")
    assert replay(cmd) == cmd.launch


def test_rasteriser_writes_exactly_the_spans_it_computes():
    """The kernel writes each span as 8-byte words of the image's buffer: against the same
    spans (float32, the kernel's arithmetic) written pixel by pixel, the image is the same to
    the pixel, at widths that are and are not multiples of 8 (words then run across rows), for
    spans of one pixel to whole rows and triangles past every border."""
    from tasks.body.silhouette import Rasteriser

    f32 = np.float32

    def spans(uv, faces, w, h):
        img = np.zeros((h, w), np.uint8)
        for f in faces:
            a, b, c = (uv[i].astype(f32) for i in f)
            y0 = max(int(np.ceil(min(a[1], b[1], c[1]) - f32(0.5))), 0)
            y1 = min(int(np.floor(max(a[1], b[1], c[1]) - f32(0.5))), h - 1)
            for y in range(y0, y1 + 1):
                py = f32(y) + f32(0.5)
                lo, hi = f32(1e30), f32(-1e30)
                for p, q in ((a, b), (b, c), (c, a)):
                    if (p[1] <= py <= q[1]) or (q[1] <= py <= p[1]):
                        if q[1] != p[1]:
                            x = p[0] + (py - p[1]) * (q[0] - p[0]) / (q[1] - p[1])
                            lo, hi = min(lo, x), max(hi, x)
                        else:
                            lo, hi = min(lo, p[0], q[0]), max(hi, p[0], q[0])
                x0 = max(int(np.ceil(lo - f32(0.5))), 0)
                x1 = min(int(np.floor(hi - f32(0.5))), w - 1)
                if x0 <= x1:
                    img[y, x0:x1 + 1] = 1
        return img

    rng = np.random.default_rng(3)
    for w, h in ((64, 24), (61, 23), (9, 7)):
        for scale in (3.0, 0.3 * w):  # slivers a pixel or two wide, and triangles wider than the image
            uv = rng.uniform(-0.2 * w, 1.2 * w, (60, 2)).astype(np.float32)
            faces = rng.integers(0, 60, (40, 3))
            faces[:, 1:] = faces[:, :1]  # each triangle small around its first corner
            uv2 = np.concatenate([uv, uv + rng.normal(0, scale, uv.shape).astype(np.float32),
                                  uv + rng.normal(0, scale, uv.shape).astype(np.float32)])
            faces = np.stack([faces[:, 0], faces[:, 1] + 60, faces[:, 2] + 120], 1)
            got = Rasteriser(faces, w, h, len(uv2))(uv2)
            want = spans(uv2, faces, w, h)
            assert want.sum() > 10 and np.array_equal(got, want), (w, h, scale)


def test_rasteriser_fills_the_pixels_whose_centres_the_triangles_cover():
    """Against a point-in-triangle test at every pixel centre: the union of random, overlapping
    triangles of either winding (no even-odd holes), only the camera-facing ones with `cull`,
    points far off or behind the camera (non-finite) harmless, bad faces refused."""
    from tasks.body.silhouette import Rasteriser, rasterise

    rng = np.random.default_rng(5)
    w, h = 61, 47
    uv = rng.uniform(-10, 70, (40, 2))
    faces = rng.integers(0, 40, (30, 3))
    faces = faces[(faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])]
    yy, xx = np.mgrid[0:h, 0:w] + 0.5
    p = np.stack([xx.ravel(), yy.ravel()], 1)

    def side(a, b):
        return (b[0] - a[0]) * (p[:, 1] - a[1]) - (b[1] - a[1]) * (p[:, 0] - a[0])

    def reference(cull: bool) -> np.ndarray:
        out = np.zeros(len(p), bool)
        for f in faces:
            a, b, c = uv[f]
            area = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
            if area == 0 or (cull and area < 0):
                continue
            s = np.sign(area)
            out |= (s * side(a, b) >= 0) & (s * side(b, c) >= 0) & (s * side(c, a) >= 0)
        return out.reshape(h, w)

    for cull in (False, True):
        got = Rasteriser(faces, w, h, len(uv), cull=cull)(uv).astype(bool)
        ref = reference(cull)
        assert ref.sum() > 200 and (got != ref).sum() <= 2  # float32 corners: a centre on an edge may go either way
    assert np.array_equal(rasterise(uv, faces, w, h), Rasteriser(faces, w, h, len(uv))(uv))
    # fill after fill into the same buffers: each the fresh image, its box cv2's bounding rect
    import cv2

    r = Rasteriser(faces, w, h, len(uv))
    for k in range(4):
        moved = uv * (0.4 + 0.3 * k) + 9 * k - 15
        img = r(moved)
        assert np.array_equal(img, rasterise(moved, faces, w, h)) and r.box == cv2.boundingRect(img), k
    r(np.full_like(uv, -100.0))  # everything off the image
    assert r.box == (0, 0, 0, 0) and not r.image.any()
    bad = uv.copy()
    bad[0] = (np.nan, np.inf)
    assert Rasteriser(faces, w, h, len(uv))(bad).shape == (h, w)
    with pytest.raises(InputError, match="faces index points"):
        Rasteriser(faces, w, h, 10)


def test_fit_view_scales_the_camera():
    from tasks.body.silhouette import fit_view

    cam = _camera(640, 480)
    v = fit_view(cam, 1, 240)
    assert (v.width, v.height) == (320, 240)
    p = np.array([[0.1, 0.2, 1.0]])
    full_uv, _ = cam.project(p, 1)
    uv, _ = v.project(p)
    assert np.allclose(uv, full_uv * 0.5)


def test_interpenetration_proxies_against_a_mesh_inside_test(rig):
    """E_i's capsules agree with a mesh inside test (the convex hull of the rest torso):
    nothing inside for the library's poses or an arm beside the body, more and deeper as the
    arm swings into the torso."""
    import trimesh

    from tasks.body.rig import Poser
    from tasks.synth.poses import preset

    poser = Poser(rig)
    for name in ("a_pose", "t_pose", "mountain", "arms_up", "warrior2"):
        assert poser.penetration(poser.pose(np.zeros(3), preset(name))).sum() < 0.01, name
    torso = np.isin(rig.body_part, [INDEX[n] for n in ("spine05", "spine04", "spine03", "spine02")])
    hull = trimesh.Trimesh(rig.vertices[torso]).convex_hull
    arm = np.isin(rig.body_part[rig.proxy_index], [INDEX["upperarm01.L"], INDEX["lowerarm01.L"]])
    depths, inside = [], []
    for ang in (0.0, 0.5, 0.9, 1.1):  # +Y lowers the left arm from the A-pose into the torso
        r = np.zeros((J, 3))
        r[INDEX["upperarm01.L"]] = (0, ang, 0)
        posed = poser.pose(np.zeros(3), r)
        depths.append(poser.penetration(posed).sum())
        inside.append(hull.contains(posed.proxy[arm]).mean())
    assert depths[0] == depths[1] == 0 and inside[0] == inside[1] == 0
    assert depths[3] > depths[2] > 0.05
    assert inside[3] > inside[2] > 0.1


def test_pose_space_round_trip_and_excluded_twists(rig):
    from tasks.body.space import make_space

    space = make_space(rig.heads, floor=True)
    assert 45 <= space.size <= 55  # the thesis used 53 DOF
    x = np.random.default_rng(0).normal(0, 0.2, space.size)
    t, r = space.to_pose(x, 0.3)
    assert t[2] == pytest.approx(0.3)
    assert np.allclose(space.from_pose(t, r), x, atol=1e-9)
    # a forearm cannot twist about its own bone
    d = rig.heads[INDEX["wrist.L"]] - rig.heads[INDEX["lowerarm01.L"]]
    idx = space.indices("lowerarm01.L")
    y = np.zeros(space.size)
    y[idx] = 1.0
    assert abs(np.dot(space.to_pose(y)[1][INDEX["lowerarm01.L"]], d / np.linalg.norm(d))) < 1e-6
    assert {i for b in space.blocks.values() for i in b} == set(range(space.size))  # every parameter in a block
    assert list(space.blocks)[0] == "shift" and space.blocks["shift"] == (0, 1)  # where it stands, first


def test_keyframe_edits_are_validated():
    from tasks.body.fit import keyframe_rotvecs

    r = keyframe_rotvecs(PoseKeyframe(frame=3, preset="t_pose", joints={"head": (0.1, 0, 0)}))
    assert r[INDEX["head"], 0] == pytest.approx(0.1)
    with pytest.raises(InputError, match="frame 3.*unknown joint 'elbow'.*valid joints"):
        keyframe_rotvecs(PoseKeyframe(frame=3, joints={"elbow": (0, 0, 0)}))
    with pytest.raises(InputError, match="frame 3.*lowerleg01.L.*outside its limits"):
        keyframe_rotvecs(PoseKeyframe(frame=3, joints={"lowerleg01.L": (-2.0, 0, 0)}))
    with pytest.raises(InputError, match="unknown preset 'lotus'.*library"):
        keyframe_rotvecs(PoseKeyframe(frame=3, preset="lotus"))


def test_energy_terms(rig):
    from tasks.body.fit import EnergyParams, PoseEnergy, Target
    from tasks.body.rig import Poser
    from tasks.body.space import make_space

    cam = _camera()
    space = make_space(rig.heads, floor=True)
    x_true = space.from_pose(np.zeros(3), np.zeros((J, 3)))
    mask = _truth_mask(rig, cam, 0, np.zeros(3), space.to_pose(x_true)[1])
    target = Target(mask, cam, 0, 240)
    en = PoseEnergy(rig, Poser(rig), space, target, EnergyParams(fit_height=240), x_true)
    e, e_s, e_t, e_i, sil = en.terms(x_true)
    assert e_t == 0 and e_i < 0.01 and e_s < 0.08 * mask.sum()
    moved = x_true.copy()
    moved[0] += 0.15
    e2, e_s2, e_t2, _, _ = en.terms(moved)
    assert e_s2 > e_s + 100 and e_t2 > 0 and e2 > e
    with pytest.raises(InputError, match="frame 0.*empty"):
        Target(np.zeros_like(mask), cam, 0, 240)
    with pytest.raises(InputError, match="expected shape"):
        Target(mask[:10], cam, 0, 240)


def test_reach_prior_breaks_the_forward_backward_mirror(rig):
    """An arm swung 50 degrees forward and the same arm swung 50 degrees backward look alike
    to a camera in front; E_reach is zero for the first and adds its weight times the excess
    to the second."""
    from tasks.body.fit import EnergyParams, PoseEnergy, Target, reach_excess
    from tasks.body.rig import Poser
    from tasks.body.space import make_space
    from tasks.metrics import mask_iou

    cam = _camera(480, 360)
    poser = Poser(rig)
    space = make_space(rig.heads, floor=True)
    sil, x = {}, {}
    for name, sign in (("forward", -1.0), ("backward", 1.0)):
        r = np.zeros((J, 3))
        r[INDEX["upperarm01.L"]] = (sign * 0.9, 0.0, 0.0)  # about the body's left-right axis
        posed = poser.pose(np.zeros(3), r)
        elbow = posed.joints[INDEX["lowerarm01.L"]] - posed.joints[INDEX["upperarm01.L"]]
        assert np.sign(elbow[1]) == sign  # +Y is the body's back
        x[name] = space.from_pose(np.zeros(3), r)
        sil[name] = _truth_mask(rig, cam, 0, np.zeros(3), r)
        excess = reach_excess(poser.heads, np.zeros(3), r, posed.joints, 0.3)
        assert (excess == 0) if name == "forward" else (excess > 0.2)
    assert mask_iou(sil["forward"], sil["backward"]) > 0.85
    excess = reach_excess(poser.heads, np.zeros(3), space.to_pose(x["backward"])[1], poser.pose(*space.to_pose(x["backward"])).joints, 0.3)
    for seen in sil.values():
        target = Target(seen, cam, 0, 360)
        on = PoseEnergy(rig, poser, space, target, EnergyParams(fit_height=360), None)
        off = PoseEnergy(rig, poser, space, target, EnergyParams(fit_height=360, reach_weight=0), None)
        assert on(x["forward"]) == off(x["forward"])
        assert on(x["backward"]) - off(x["backward"]) == pytest.approx(2000.0 * excess, rel=1e-6)
    # it breaks near ties only: the forward silhouette prefers the forward arm by the prior's
    # margin more, while the backward silhouette, ~1,000 px different here, still gets its own arm
    fwd, back = (PoseEnergy(rig, poser, space, Target(sil[k], cam, 0, 360), EnergyParams(fit_height=360), None)
                 for k in ("forward", "backward"))
    assert fwd(x["backward"]) - fwd(x["forward"]) > 2000.0 * excess
    assert back(x["backward"]) < back(x["forward"])


def test_contact_holds_the_standing_foot(rig):
    """E_contact: from a standing pose, sliding the whole body costs its weight times the
    slide; lifting one foot (a knee bent) while the other stays costs nothing, since the
    cheapest standing foot is the pivot; a foot that rises pays its rise; the cost is capped."""
    from tasks.body.fit import EnergyParams, FootAnchors, PoseEnergy, PoseFit, Target, contact_slide, foot_state
    from tasks.body.rig import Poser
    from tasks.body.space import make_space

    a = FootAnchors(standing=np.array([True, True]), centre=np.array([[0.1, 0.0], [-0.1, 0.0]]))
    assert contact_slide(np.zeros(2), a.centre + [[0.05, 0.0], [0.0, 0.02]], a, 0.02, 0.08) == pytest.approx(0.02)
    # the right foot slid less but rose 6 cm above contact: the left is the pivot
    assert contact_slide(np.array([0.0, 0.08]), a.centre + [[0.05, 0.0], [0.01, 0.0]], a, 0.02, 0.08) == pytest.approx(0.05)
    assert contact_slide(np.array([0.03, 0.0]), a.centre + [[0.0, 0.0], [0.06, 0.0]], a, 0.02, 0.08) == pytest.approx(0.01)
    assert contact_slide(np.zeros(2), a.centre + 1.0, a, 0.02, 0.08) == pytest.approx(0.08)
    only_left = FootAnchors(np.array([True, False]), a.centre)
    assert contact_slide(np.zeros(2), a.centre + [[0.03, 0.0], [0.0, 0.0]], only_left, 0.02, 0.08) == pytest.approx(0.03)
    assert contact_slide(np.zeros(2), a.centre + 1.0, FootAnchors(np.array([False, False]), a.centre), 0.02, 0.08) == 0.0

    cam = _camera(480, 360)
    poser = Poser(rig)
    space = make_space(rig.heads, floor=True)
    r0 = np.zeros((J, 3))
    target = Target(_truth_mask(rig, cam, 0, np.zeros(3), r0), cam, 0, 360)
    on = PoseEnergy(rig, poser, space, target, EnergyParams(fit_height=360), None)
    off = PoseEnergy(rig, poser, space, target, EnergyParams(fit_height=360, contact_weight=0), None)
    _, t0, _, _ = on.pose(space.from_pose(np.zeros(3), r0))
    prev = PoseFit(root_translation=t0.astype(np.float32), rotvecs=r0.astype(np.float32), frame=0, energy=0.0, e_s=0.0,
                   e_t=0.0, e_i=0.0, iou=1.0, evaluations=0, seconds=0.0)
    anchors = on.anchor(prev)
    assert anchors.standing.all()
    x0 = space.from_pose(np.zeros(3), r0)
    assert on(x0) == pytest.approx(off(x0), abs=1e-6)
    slid = x0.copy()
    slid[1] += 0.05  # 5 cm away from the camera
    assert on(slid) - off(slid) == pytest.approx(3000.0 * 0.05, rel=1e-3)
    slid[1] += 0.5  # beyond the cap
    assert on(slid) - off(slid) == pytest.approx(3000.0 * 0.08, rel=1e-3)
    r = r0.copy()
    r[INDEX["upperleg01.L"]] = (-0.6, 0, 0)
    r[INDEX["lowerleg01.L"]] = (1.2, 0, 0)
    lifted = space.from_pose(np.zeros(3), r)
    height, centre = foot_state(on.pose(lifted)[3].proxy, on.feet)
    assert height[0] > 0.08 and height[1] < 0.01
    assert on(lifted) - off(lifted) < 3000.0 * 0.005


def test_balance_wants_the_centre_of_mass_over_the_feet(rig):
    """E_balance: standing upright the centre of mass lies well inside the feet's
    polygon (no cost); the whole body tipped forward over its toes, or one knee raised
    without the hips moving over the other foot, puts it outside (cost, exactly the weight
    times the excess); a support of one point counts as that point."""
    from tasks.body.fit import EnergyParams, PoseEnergy, Target
    from tasks.body.support import balance_excess
    from tasks.body.rig import Poser
    from tasks.body.space import make_space

    poser = Poser(rig)

    def excess(r: np.ndarray, margin: float = 0.05) -> float:
        p = poser.pose(np.zeros(3), r).proxy
        p[:, 2] -= p[:, 2].min()
        return balance_excess(p, 0.02, margin)

    r = np.zeros((J, 3))
    assert excess(r) == 0.0 and excess(r, margin=-0.05) == 0.0
    tipped = r.copy()
    tipped[0] = (0.35, 0, 0)  # 20 degrees forward, stiff
    assert excess(tipped) > 0.25
    knee = r.copy()
    knee[INDEX["upperleg01.L"]] = (-0.6, 0, 0)
    knee[INDEX["lowerleg01.L"]] = (1.2, 0, 0)
    assert excess(knee) > 0.1
    one = np.array([[0.0, 0.0, 0.0], [0.3, 0.4, 1.0], [0.3, 0.4, 1.2]])
    assert balance_excess(one, 0.02, 0.05) == pytest.approx(np.hypot(0.2, 0.8 / 3) + 0.05)
    cam = _camera(480, 360)
    space = make_space(rig.heads, floor=True)
    target = Target(_truth_mask(rig, cam, 0, np.zeros(3), r), cam, 0, 360)
    on = PoseEnergy(rig, poser, space, target, EnergyParams(fit_height=360), None)
    off = PoseEnergy(rig, poser, space, target, EnergyParams(fit_height=360, balance_weight=0.0), None)
    x = space.from_pose(np.zeros(3), tipped)
    assert on(x) - off(x) == pytest.approx(3000.0 * excess(tipped), rel=1e-6)
    assert on(space.from_pose(np.zeros(3), r)) == off(space.from_pose(np.zeros(3), r))


def test_hip_hinge_tilts_the_pelvis_over_planted_legs(rig):
    """Seen from the side, a body folded 20 degrees at the hips: from upright, the hinge step
    finds the pelvis' tilt with the thighs' world orientation unchanged, where the root's
    own block (which tilts the legs with it) cannot."""
    from scipy.spatial.transform import Rotation

    from tasks.body.fit import EnergyParams, PoseEnergy, PoseFitParams, Target, _hip_hinge, _nelder_mead, _steps
    from tasks.body.rig import Poser
    from tasks.body.space import make_space
    from tasks.synth.recipes import look_at

    w, h = 480, 360
    R, t = look_at(np.array([-5.0, -0.5, 1.0]), np.array([0.0, 0.0, 0.9]))
    f = (w / 2) / np.tan(np.radians(22.5))
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
    cam = Camera(K=K[None].repeat(2, 0), R=R[None].repeat(2, 0), t=t[None].repeat(2, 0), width=w, height=h)
    r = np.zeros((J, 3))
    r[0] = (0.35, 0, 0)
    r[INDEX["upperleg01.L"]] = r[INDEX["upperleg01.R"]] = (-0.35, 0, 0)
    poser = Poser(rig)
    space = make_space(rig.heads, floor=True)
    en = PoseEnergy(rig, poser, space, Target(_truth_mask(rig, cam, 1, np.zeros(3), r), cam, 1, h), EnergyParams(fit_height=h), None)
    x0 = space.from_pose(np.zeros(3), np.zeros((J, 3)))
    steps = _steps(space, PoseFitParams(frame=1))
    x = _hip_hinge(en, x0, set(range(space.size)), steps, 60)
    root = space.indices("root")
    assert abs(x[root][0] - 0.35) < 0.05 and en(x) < 0.2 * en(x0)
    for s in "LR":
        thigh = Rotation.from_rotvec(x[root]) * Rotation.from_rotvec(x[space.indices(f"upperleg01.{s}")])
        assert thigh.magnitude() < 1e-9
    idx = np.asarray([*range(space.n_trans), *root])

    def root_block(y):
        z = x0.copy()
        z[idx] = y
        return en(z)

    assert root_block(_nelder_mead(root_block, x0[idx], steps[idx], maxfev=60)) > 3 * en(x)


def test_shape_estimation_recovers_stature(body):
    """A tall heavy body's silhouette from the average body in the right pose: the MACRO
    stage finds its stature (E_h) and lowers E_shape."""
    from tasks.body.fit import PoseFit, ShapeFitParams, EnergyParams, estimate_shape
    from tasks.body.rig import RigParams, build_rig

    truth = build_rig(body, Shape(macro={"height": 0.8, "weight": 0.7}), RigParams())
    cam = _camera(480, 360)
    r = np.zeros((J, 3), np.float32)
    mask = _truth_mask(truth, cam, 0, np.zeros(3), r)
    init = PoseFit(root_translation=np.zeros(3, np.float32), rotvecs=r, frame=0, energy=0, e_s=0, e_t=0, e_i=0, iou=0,
                   evaluations=0, seconds=0.0)
    fit = estimate_shape(init, mask, cam, body, ShapeFitParams(frame=0, energy=EnergyParams(fit_height=360), macro_evals=120, micro_evals=0))
    got = build_rig(body, fit.shape, RigParams())
    assert abs(got.stature - truth.stature) < 0.04
    assert fit.energy_macro < 0.5 * fit.energy_initial and fit.iou > 0.9


@pytest.mark.parametrize("limb", ["arm.L", "leg.R"])
def test_straight_reach_points_the_straight_limb_at_the_old_end(rig, limb):
    """The straightened limb points from its shoulder (hip) where its wrist (ankle) was; its
    elbow (knee) and wrist (ankle) are at rest and no other parameter moves."""
    from tasks.body.fit import _LIMBS, straight_reach
    from tasks.body.rig import Poser
    from tasks.body.space import make_space

    space = make_space(rig.heads, True)
    top, mid, end = _LIMBS[limb]
    r = np.zeros((J, 3))
    r[0] = (0.1, 0.0, 0.6)
    r[top] = (0.5, -0.4, 0.2)
    r[mid] = (1.1, 0.2, 0.0) if limb.startswith("arm") else (-1.0, 0.0, 0.1)
    x = space.from_pose(np.zeros(3), r)
    poser = Poser(rig)
    before = poser.pose(*space.to_pose(x)).joints
    y = straight_reach(space, poser.heads, x, limb)
    t2, r2 = space.to_pose(y)
    after = poser.pose(t2, r2).joints
    assert np.abs(r2[[mid, end]]).max() < 1e-9
    d0, d1 = before[end] - before[top], after[end] - after[top]
    assert d0 @ d1 / np.linalg.norm(d0) / np.linalg.norm(d1) > 0.9999
    moved = set(np.flatnonzero(np.abs(y - x) > 1e-9))
    assert moved <= set(space.blocks[limb]) and moved
    assert np.allclose(after[top], before[top])


def test_shape_over_several_views(body):
    """The pose tracked from the reference frame through two more frames (arms rising, the body
    turning), the shape fitted over the reference and the last: every view fits, E_shape falls,
    the shape is nearer the truth than the average body, and a track without its masks is refused."""
    from tasks.body.export import shape_errors
    from tasks.body.fit import PoseFit, ShapeFitParams, EnergyParams, estimate_shape
    from tasks.body.rig import Poser, RigParams, build_rig

    truth = build_rig(body, Shape(macro={"height": 0.75, "weight": 0.65, "gender": 0.2}), RigParams())
    cam = _camera(480, 360, frames=3)
    poses = []
    for k in range(3):
        r = np.zeros((J, 3), np.float32)
        r[INDEX["upperarm01.L"]] = (0, -0.35 * k, 0)
        r[INDEX["upperarm01.R"]] = (0, 0.35 * k, 0)
        r[0] = (0, 0, 0.15 * k)
        poses.append(r)
    masks = [_truth_mask(truth, cam, k, np.zeros(3), r) for k, r in enumerate(poses)]
    lift = -Poser(truth).pose(np.zeros(3), poses[0]).proxy[:, 2].min()
    init = PoseFit(root_translation=np.array([0, 0, lift], np.float32), rotvecs=poses[0], frame=0, energy=0, e_s=0, e_t=0,
                   e_i=0, iou=0, evaluations=0, seconds=0.0)
    params = ShapeFitParams(frame=0, energy=EnergyParams(fit_height=360), macro_evals=120, micro_evals=0, track=(1, 2), views=(2,))
    fit = estimate_shape(init, masks[0], cam, body, params, track_masks=masks[1:])
    assert fit.views == (0, 2) and min(fit.view_iou) > 0.9
    assert fit.energy_micro <= 1.02 * fit.energy_initial  # the joint pass starts from the single-frame shape
    got = shape_errors(build_rig(body, fit.shape, RigParams()), truth.vertices, truth.heads)
    average = shape_errors(build_rig(body, Shape(), RigParams()), truth.vertices, truth.heads)
    assert abs(got["stature_error_cm"]) < 4 and got["tpose_vertex_mm"] < 0.6 * average["tpose_vertex_mm"]
    with pytest.raises(InputError, match="track masks"):
        estimate_shape(init, masks[0], cam, body, params, track_masks=masks[1:2])
    with pytest.raises(ValueError, match="not tracked frames"):
        ShapeFitParams(frame=0, track=(1,), views=(2,))


@pytest.mark.parametrize("method", ["blocks", "nelder-mead"])
def test_pose_fit_recovers_a_perturbed_pose(rig, method):
    """From the previous frame's rest pose, the silhouette mismatch more than halves with either
    optimiser, deterministically, and the blocks find the raised arm."""
    from tasks.body.fit import EnergyParams, PoseFit, PoseFitParams, fit_pose
    from tasks.body.rig import Poser

    cam = _camera(640, 480)
    r_prev = np.zeros((J, 3), np.float32)
    r_true = r_prev.copy()
    r_true[INDEX["upperarm01.L"]] = (0, -0.35, 0)
    r_true[INDEX["lowerleg01.R"]] = (0.3, 0, 0)
    r_true[0] = (0, 0, 0.1)
    mask = _truth_mask(rig, cam, 1, np.zeros(3), r_true)
    poser = Poser(rig)
    lift = -poser.pose(np.zeros(3), r_prev).proxy[:, 2].min()
    prev = PoseFit(root_translation=np.array([0, 0, lift], np.float32), rotvecs=r_prev, frame=0, energy=0, e_s=0, e_t=0,
                   e_i=0, iou=1.0, evaluations=0, seconds=0.0)
    params = PoseFitParams(frame=1, method=method, energy=EnergyParams(fit_height=480))
    fit = fit_pose(rig, mask, cam, prev, params)
    # the blocks find the raised arm (the knee bent straight towards the camera and a 6-degree
    # turn are all but invisible in this 200 px silhouette); the thesis' single simplex over
    # all 49 parameters stops short of it within its 200 iterations
    if method == "blocks":
        assert abs(fit.rotvecs[INDEX["upperarm01.L"], 1] - r_true[INDEX["upperarm01.L"], 1]) < 0.12
    from tasks.body.fit import PoseEnergy, Target
    from tasks.body.space import make_space

    space = make_space(rig.heads, floor=True)
    en = PoseEnergy(rig, poser, space, Target(mask, cam, 1, 480), params.energy, None)
    e_prev = en.terms(space.from_pose(prev.root_translation, prev.rotvecs))[1]
    assert fit.iou > 0.9 and fit.e_s < 0.5 * e_prev
    assert fit.evaluations > 50 and fit.e_s > 0
    again = fit_pose(rig, mask, cam, prev, params)
    assert np.array_equal(again.rotvecs, fit.rotvecs) and again.energy == fit.energy


def test_the_return_pass_keeps_the_better_of_its_two_starts(rig):
    """The return pass optimises a frame from the neighbour's return (fit_pose) and from its own
    outward fit (refine_outward) under the same energy; return_pose keeps the lower, never above
    the better start, and counts every fit's time and evaluations."""
    from tasks.body.fit import EnergyParams, PoseFit, PoseFitParams, _frame_energy, fit_pose
    from tasks.body.track import ReturnParams, SearchParams, refine_outward, return_pose

    cam = _camera(640, 480)
    r_true = np.zeros((J, 3), np.float32)
    r_true[INDEX["upperarm01.L"]] = (0, -0.5, 0)
    mask = _truth_mask(rig, cam, 1, np.zeros(3), r_true)
    r_wrong = r_true.copy()
    r_wrong[INDEX["upperarm01.L"]] = (0, 0.7, 0)  # the arm lowered across the body instead
    r_near = r_true.copy()
    r_near[INDEX["lowerarm01.L"]] = (0, -0.1, 0)

    def fit_of(r, frame, seconds=0.0, evals=0):
        return PoseFit(root_translation=np.zeros(3, np.float32), rotvecs=r, frame=frame, energy=0, e_s=0, e_t=0, e_i=0,
                       iou=0.0, evaluations=evals, seconds=seconds)

    params = PoseFitParams(frame=1, energy=EnergyParams(fit_height=240), block_evals=8, sweeps=1)
    choose = ReturnParams(fit=params, search=SearchParams(evals=0))
    for prev, outward, better in ((fit_of(r_wrong, 2), fit_of(r_near, 1, 2.0, 100), "outward"),
                                  (fit_of(r_near, 2), fit_of(r_wrong, 1, 2.0, 100), "prev")):
        en, x_prev = _frame_energy(rig, mask, cam, prev, params, None, None)
        x_out = en.space.from_pose(outward.root_translation, outward.rotvecs)
        e_start = min(en(x_prev), en(x_out))
        assert (en(x_out) < en(x_prev)) == (better == "outward")
        first = fit_pose(rig, mask, cam, prev, params)
        second = refine_outward(rig, mask, cam, prev, outward, params)
        assert second.energy <= en(x_out) + 1e-6 and second.evaluations > 100 and second.seconds >= 2.0
        got = return_pose(rig, mask, cam, prev, first, second, choose)
        assert got.energy == min(first.energy, second.energy) <= e_start + 1e-6 and got.iou > 0.9
        assert got.evaluations == first.evaluations + second.evaluations and got.seconds >= 2.0
    assert return_pose(rig, mask, cam, prev, first, first, choose).energy == first.energy  # a tie keeps the first
    with pytest.raises(InputError, match="outward candidate is the fit of frame 2, expected frame 1"):
        return_pose(rig, mask, cam, prev, first, fit_of(r_near, 2), choose)
    with pytest.raises(InputError, match="start is the fit of frame 2, expected frame 1"):
        refine_outward(rig, mask, cam, prev, fit_of(r_near, 2), params)


def test_the_joint_search_moves_every_parameter_together(rig):
    """search_pose (CMA-ES over all free parameters) is deterministic, leaves numpy's global
    random state alone and never moves a pinned parameter; return_pose runs it only below its
    IoU threshold and keeps its choice unless the search ends lower, and on a start perturbed in
    every joint at once, the search and the blocks end lower than the blocks alone."""
    from tasks.body.fit import EnergyParams, PoseFit, PoseFitParams, _frame_energy, _result, _steps, optimise_pose
    from tasks.body.track import ReturnParams, SearchParams, return_pose, search_pose

    cam = _camera(640, 480)
    r_true = np.zeros((J, 3), np.float32)
    r_true[INDEX["upperarm01.L"]] = (0, -0.6, 0)
    r_true[INDEX["upperarm01.R"]] = (0, 0.5, 0)
    r_true[INDEX["upperleg01.L"]] = (0.3, 0, 0)
    mask = _truth_mask(rig, cam, 1, np.zeros(3), r_true)
    params = PoseFitParams(frame=1, energy=EnergyParams(fit_height=240), block_evals=10, sweeps=1)
    truth = PoseFit(root_translation=np.zeros(3, np.float32), rotvecs=r_true, frame=1, energy=0, e_s=0, e_t=0, e_i=0,
                    iou=1.0, evaluations=0, seconds=0.0)
    en, x_true = _frame_energy(rig, mask, cam, truth, params, None, None)
    rng = np.random.default_rng(3)
    x0 = x_true.copy()
    x0[en.space.n_trans:] += rng.normal(0, 0.15, en.space.size - en.space.n_trans)
    search = SearchParams(evals=600, sigma=1.0)
    step = _steps(en.space, params)
    np.random.seed(7)
    state = np.random.get_state()[1].copy()
    a = search_pose(en, x0, step, search)
    assert np.array_equal(np.random.get_state()[1], state)
    assert np.array_equal(a, search_pose(en, x0, step, search))
    assert np.array_equal(search_pose(en, x0, step, SearchParams(evals=0)), x0)
    en.fixed[en.space.size - 1] = float(x0[-1])  # a pinned parameter stays where it is
    assert search_pose(en, x0, step, search)[-1] == x0[-1]
    del en.fixed[en.space.size - 1]

    blocks = optimise_pose(en, x0, params)
    searched = optimise_pose(en, a, params)
    assert en(searched) < en(blocks)

    start = _result(en, x0, 1, 10, 1.0)  # as the return's choice of the frame
    assert 0.2 < start.iou < 0.5
    off = return_pose(rig, mask, cam, truth, start, start, ReturnParams(fit=params, search=SearchParams(evals=0)))
    assert np.array_equal(off.rotvecs, start.rotvecs) and off.evaluations == 20
    above = return_pose(rig, mask, cam, truth, start, start, ReturnParams(fit=params, search=SearchParams(evals=600, below_iou=0.2)))
    assert np.array_equal(above.rotvecs, start.rotvecs) and above.evaluations == 20  # IoU above the threshold: no search
    low = return_pose(rig, mask, cam, truth, start, start, ReturnParams(fit=params, search=SearchParams(evals=600, sigma=1.0)))
    assert low.energy < start.energy and low.iou > start.iou and low.evaluations > 620 and low.seconds > 2.0


def test_smoothing_averages_the_window_and_keeps_a_still_pose(rig):
    """smooth_pose: a window of one pose gives it back; a step is spread by the weights, as far
    as the frame's silhouette allows (max_iou_loss) unless it is a jump (jump_m); a window of
    the wrong length or with another frame in the middle is refused."""
    from tasks.body.fit import EnergyParams, PoseFit, PoseFitParams
    from tasks.body.track import SmoothPoseParams, smooth_pose

    cam = _camera(640, 480)
    r0 = np.zeros((J, 3), np.float32)
    r1 = r0.copy()
    r1[INDEX["upperarm01.L"]] = (0, -0.9, 0)
    mask = _truth_mask(rig, cam, 2, np.zeros(3), r0)

    def fit_of(r, frame):
        return PoseFit(root_translation=np.zeros(3, np.float32), rotvecs=r, frame=frame, energy=0, e_s=0, e_t=0, e_i=0,
                       iou=0.0, evaluations=10, seconds=1.0)

    params = SmoothPoseParams(fit=PoseFitParams(frame=2, energy=EnergyParams(fit_height=240)))
    still = smooth_pose(rig, mask, cam, [fit_of(r0, f) for f in range(5)], params)
    assert np.allclose(still.rotvecs, r0, atol=1e-6) and still.iou > 0.95 and still.e_t == 0
    assert still.evaluations == 10 and still.seconds >= 1.0
    stepped = [fit_of(r0, 0), fit_of(r0, 1), fit_of(r0, 2), fit_of(r1, 3), fit_of(r1, 4)]
    step = smooth_pose(rig, mask, cam, stepped, params)  # the default: the plain mean
    assert np.allclose(step.rotvecs[INDEX["upperarm01.L"]], (0, -0.9 * 3 / 9, 0), atol=1e-5)  # (2 + 1) of 9 weights on the step
    assert step.e_t > 0  # the smoothing moved it off the centre fit
    assert step.iou < still.iou - 0.01  # ... and off the silhouette, which the centre fit matched
    # with an allowance of 0.01 of IoU: the arm swings its hand ~0.5 m between frames 2 and 3,
    # a jump (over jump_m), spread whole
    jumped = smooth_pose(rig, mask, cam, stepped, params.model_copy(update={"max_iou_loss": 0.01}))
    assert np.allclose(jumped.rotvecs, step.rotvecs, atol=1e-6)
    # as a motion (jump_m above it), the mean may cost the frame at most 0.01 of its IoU
    guarded = smooth_pose(rig, mask, cam, stepped, params.model_copy(update={"jump_m": 10.0, "max_iou_loss": 0.01}))
    moved = guarded.rotvecs[INDEX["upperarm01.L"], 1] / (-0.9 * 3 / 9)
    assert guarded.iou >= still.iou - 0.01 - 1e-3 and any(abs(moved - p) < 1e-4 for p in (0.0, 0.25, 0.5, 0.75))
    # a centre fit off its silhouette between neighbours on it: the mean helps, all of it is taken
    off = smooth_pose(rig, mask, cam, [fit_of(r0, 0), fit_of(r0, 1), fit_of(r1, 2), fit_of(r0, 3), fit_of(r0, 4)],
                      params.model_copy(update={"jump_m": 10.0, "max_iou_loss": 0.01}))
    assert np.allclose(off.rotvecs[INDEX["upperarm01.L"]], (0, -0.9 * 3 / 9, 0), atol=1e-5)
    with pytest.raises(InputError, match="4 fits in the window, expected 5"):
        smooth_pose(rig, mask, cam, [fit_of(r0, f) for f in range(4)], params)
    with pytest.raises(InputError, match="middle fit is frame 3, expected frame 2"):
        smooth_pose(rig, mask, cam, [fit_of(r0, f) for f in range(1, 6)], params)
    with pytest.raises(ValueError, match="odd count"):
        SmoothPoseParams(fit=PoseFitParams(frame=2), weights=(1.0, 1.0))


def test_realigning_brings_a_filtered_pose_back_onto_its_silhouette_within_its_bound(rig):
    """realign_pose: a filtered pose whose arm the mean moved off the silhouette is refitted onto
    it (IoU up, energy down); held within move_m of the filtered pose per joint, it moves only
    that far (or part of the way); a pose on its silhouette stays where it is."""
    from tasks.body.fit import EnergyParams, PoseFit, PoseFitParams
    from tasks.body.realign import RealignParams, realign_pose
    from tasks.body.silhouette import iou

    cam = _camera(640, 480)
    r0 = np.zeros((J, 3), np.float32)
    mask = _truth_mask(rig, cam, 2, np.zeros(3), r0)
    off = r0.copy()
    off[INDEX["upperarm01.L"]] = (0, -0.3, 0)  # the arm raised ~17 degrees off the silhouette

    def fit_of(r):
        return PoseFit(root_translation=np.zeros(3, np.float32), rotvecs=r, frame=2, energy=0, e_s=0, e_t=0, e_i=0,
                       iou=0.0, evaluations=10, seconds=1.0)

    fp = PoseFitParams(frame=2, energy=EnergyParams(fit_height=240))
    params = RealignParams(fit=fp, evals=24, move_m=0.5)
    on = realign_pose(rig, mask, cam, fit_of(r0), params)
    assert on.iou > 0.95 and np.abs(on.rotvecs - r0).max() < 0.05
    assert on.evaluations > 10 and on.seconds >= 1.0  # the filtered fit's work added
    from tasks.body.fit import _frame_energy
    en, x_off = _frame_energy(rig, mask, cam, fit_of(off), fp, None, None)
    e_before, *_, sil = en.terms(x_off)
    iou_before = iou(sil, en.target.mask)
    back = realign_pose(rig, mask, cam, fit_of(off), params)
    assert back.iou > iou_before + 0.01 and back.energy < e_before
    arm = np.linalg.norm(back.rotvecs[INDEX["upperarm01.L"]] - off[INDEX["upperarm01.L"]])
    assert arm > 0.1  # it moved the arm most of the way back
    # within 2 cm of the filtered pose: the hand may move only that far
    start = en.pose(x_off)[3].joints  # both stood on the floor as the energy stands its poses
    held = realign_pose(rig, mask, cam, fit_of(off), params.model_copy(update={"move_m": 0.02}))
    moved = np.linalg.norm(en.pose(en.space.from_pose(held.root_translation, held.rotvecs))[3].joints - start, axis=1)
    assert moved.max() <= 0.02 + 1e-6
    assert held.iou <= back.iou + 1e-6


def test_a_guide_keyframe_pins_its_joint(rig):
    from tasks.body.fit import EnergyParams, PoseFit, PoseFitParams, fit_pose

    cam = _camera()
    r = np.zeros((J, 3), np.float32)
    mask = _truth_mask(rig, cam, 2, np.zeros(3), r)
    prev = PoseFit(root_translation=np.zeros(3, np.float32), rotvecs=r, frame=1, energy=0, e_s=0, e_t=0, e_i=0, iou=1.0,
                   evaluations=0, seconds=0.0)
    key = PoseKeyframe(frame=2, joints={"lowerarm01.L": (0.0, 0.0, 0.0), "head": (0.3, 0.0, 0.0)})
    fit = fit_pose(rig, mask, cam, prev, PoseFitParams(frame=2, energy=EnergyParams(fit_height=240), guide_frame=2, block_evals=8, sweeps=1), key)
    assert np.allclose(fit.rotvecs[INDEX["head"]], (0.3, 0, 0), atol=1e-6)
    with pytest.raises(InputError, match="guide_frame"):
        fit_pose(rig, mask, cam, prev, PoseFitParams(frame=2, energy=EnergyParams(fit_height=240)), key)


def test_steering_takes_the_nearest_keyframe_within_the_span():
    from flows.stages.body import steering
    from tasks.body.retouch import steer_weight

    chain = [5, 6, 7, 8, 9, 10, 11]
    assert steering(chain, {7, 10}, 1) == {6: 7, 7: 7, 8: 7, 9: 10, 10: 10, 11: 10}
    assert steering(chain, {8}, 1) == {7: 8, 8: 8, 9: 8}
    assert steering(chain, {6}, 3) == {6: 6, 7: 6, 8: 6, 9: 6}  # never the chain's initial pose (5)
    assert steering(chain, {7, 9}, 2) == {6: 7, 7: 7, 8: 9, 9: 9, 10: 9, 11: 9}  # a tie goes to the one further on
    assert steering(chain, {5, 42}, 2) == {} and steering([3, 2, 1], {2}, 0) == {2: 2}
    with pytest.raises(InputError, match="span -1"):
        steering(chain, {7}, -1)
    assert [steer_weight(g, 2) for g in range(4)] == pytest.approx([1, 2 / 3, 1 / 3, 0])
    with pytest.raises(InputError, match="gap -1"):
        steer_weight(-1, 2)


def test_refit_moves_the_keyframes_joints_by_its_correction(rig):
    from tasks.body.fit import EnergyParams, PoseFit, PoseFitParams
    from tasks.body.retouch import POLISH, RefitParams, refit_pose

    cam = _camera()
    r = np.zeros((J, 3), np.float32)
    key = PoseKeyframe(frame=3, joints={"head": (0.4, 0.0, 0.0)})

    def fit_of(frame: int, head: float = 0.0):
        rv = r.copy()
        rv[INDEX["head"], 0] = head
        return PoseFit(root_translation=np.zeros(3, np.float32), rotvecs=rv, frame=frame, energy=0, e_s=0, e_t=0, e_i=0, iou=1.0,
                       evaluations=0, seconds=0.0)

    def refit(frame: int, span: int = 2, guide: PoseKeyframe = key, keyed=None, head: float = 0.0):
        mask = _truth_mask(rig, cam, frame, np.zeros(3), r)
        fit = PoseFitParams(frame=frame, energy=EnergyParams(fit_height=240), guide_frame=3, block_evals=8, **POLISH)
        return refit_pose(rig, mask, cam, fit_of(frame, head), keyed or fit_of(3), guide, RefitParams(fit=fit, span=span))

    at = refit(3)
    assert np.allclose(at.rotvecs[INDEX["head"]], (0.4, 0, 0), atol=1e-6)  # pinned at the keyframe
    near = refit(2)
    assert 0.1 < near.rotvecs[INDEX["head"], 0] < 0.4  # two thirds of the correction, the data pulling back
    assert np.abs(np.delete(near.rotvecs, INDEX["head"], 0)).max() < 0.1  # the rest stays near the track
    # the correction is an offset: where the track had turned the head 0.3 at the keyframe, it is 0.1 here
    small = refit(2, keyed=fit_of(3, 0.3))
    assert small.rotvecs[INDEX["head"], 0] < near.rotvecs[INDEX["head"], 0] - 0.03
    with pytest.raises(InputError, match="beyond its span of 2"):
        refit(0)
    with pytest.raises(InputError, match="keyframe is at frame 4, expected frame 3"):
        refit(2, guide=PoseKeyframe(frame=4, joints={"head": (0.4, 0.0, 0.0)}))
    with pytest.raises(InputError, match="keyed fit is of frame 2"):
        refit(2, keyed=fit_of(2))


def test_bvh_round_trip_and_gltf(rig):
    from tasks.body.export import animated_gltf, motion_bvh
    from tasks.body.rig import Poser
    from tasks.synth.bvh import forward_kinematics, parse_bvh

    rng = np.random.default_rng(1)
    rot = rng.normal(0, 0.3, (3, J, 3))
    trans = rng.normal(0, 0.3, (3, 3))
    bvh = parse_bvh(motion_bvh(rig, trans, rot, 25.0))
    assert bvh.frames == 3 and len(bvh.names) == J
    _, pos = forward_kinematics(bvh)
    C = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])
    for i in range(3):
        joints = Poser(rig).pose(trans[i], rot[i]).joints
        order = [bvh.names.index(n) for n in __import__("tasks.body.joints", fromlist=["MAJOR_JOINTS"]).MAJOR_JOINTS]
        assert np.allclose(pos[i, order] / 100.0, joints @ C.T, atol=1e-4)
    glb = animated_gltf(rig, trans, rot, 25.0)
    import trimesh

    scene = trimesh.load(trimesh.util.wrap_as_stream(glb), file_type="glb")
    assert sum(len(g.vertices) for g in scene.geometry.values()) == len(rig.vertices)
    with pytest.raises(InputError, match="rotvecs"):
        motion_bvh(rig, trans, rot[:, :5], 25.0)


# -- the body stage in the flow ---------------------------------------------------------
def _seq(tmp_path, edits: str, body: str = "{micro: false}"):
    from flows import sequences

    d = tmp_path / "sequences"
    d.mkdir(exist_ok=True)
    (d / "b.yaml").write_text(
        "name: b\nsource: {kind: synthetic, recipe: yoga, params: {frames: 6, fps: 1.0, width: 256, height: 144, spp: 1, "
        f"truth_keyframes: 6}}}}\nbody: {body}\n")
    (d / "b.edits.yaml").write_text(edits)
    return sequences.load("b", d)


def _run(seq, store, stage="body"):
    from flows.pipeline import augment, evaluate
    from flows.run import Runner

    with Runner(store, scheduler="sync") as r:
        ctx, summary = augment(seq, store, r, out_dir=None, stage=stage)
        return ctx, summary, evaluate(seq, store, r, stage=stage)


@pytest.mark.body
def test_body_stage_chains_edits_and_eval(tmp_path, store, monkeypatch):
    from flows.status import plan

    anchors = "pose_keyframes:\n  - {frame: 0, preset: mountain}\n  - {frame: 4, preset: arms_up}\n"
    ctx, _, m = _run(_seq(tmp_path, anchors), store)
    o = ctx.outputs["body"]
    assert sorted(o["fits"]) == list(range(6)) and o["anchors"] == [0, 4]
    # chains run from each initial pose: 0 -> 1, 2; 4 -> 3 and 4 -> 5
    nodes = ctx.graph.nodes
    assert nodes["body/pose/000003"].inputs["prev"].node == "body/pose/000004"
    assert nodes["body/pose/000001"].inputs["prev"].node == "body/pose/000000"
    # and walk back from their far ends: frame 1 again, from frame 2's fit and from its own outward one
    # (two nodes, which two workers run side by side), the lower energy kept
    ret, a, b = (nodes[f"body/return/{k}000001"] for k in ("", "neighbour/", "outward/"))
    assert ret.inputs["neighbour"].node == a.id and ret.inputs["outward"].node == b.id
    assert a.inputs["prev"].node == b.inputs["prev"].node == "body/pose/000002" and b.inputs["start"].node == "body/pose/000001"
    assert o["fits"][1].node == "body/return/000001" and o["fits"][2].node == "body/pose/000002"
    assert not [n for n in nodes if n.startswith("body/smooth/")]  # at 1 fps 0.12 s is under two frames: no filter
    assert not [n for n in nodes if n.startswith("body/return/") and not n.endswith("/000001")]  # 4 -> 3, 4 -> 5: one step each
    assert m["frames"] == 6 and m["initial_pose_edits"] == 2 and m["pose_edits"] == 0
    assert m["iou_gt_mean"] > 0.7 and abs(m["stature_error_cm"]) < 10 and m["tpose_vertex_mm"] < 60
    assert 0 < m["mpjpe_mm"] < 400 and m["pa_mpjpe_mm"] <= m["mpjpe_mm"] + 1e-6
    assert {"joint_angle_deg.root", "joint_angle_deg.lowerleg01.L", "shape.height"} <= set(m)
    assert m["keypoints"] and 0 <= m["keypoints.frames_found"] <= 6
    assert all(isinstance(v, (int, float)) for v in m.values())  # `eval --json` is one flat object of numbers
    # the keypoints' weight in the shape fit comes from the spec (off by default); setting it re-fits the shape
    ctxk, statuses = plan(_seq(tmp_path, anchors, body="{micro: false, shape_keypoints: 0.5}"), store)
    assert nodes["body/shape"].params.keypoint_weight == 0.0 and ctxk.graph.nodes["body/shape"].params.keypoint_weight == 0.5
    assert "body/shape" in {s.id for s in statuses if s.state != "cached"}
    # a per-joint edit at frame 1 touches only the chain 0 -> 1, 2 (`status` says so before running)
    edited = anchors + "  - {frame: 1, joints: {head: [0.2, 0.0, 0.0]}}\n"
    _, statuses = plan(_seq(tmp_path, edited), store)
    stale = {s.id for s in statuses if s.stage == "body" and s.state != "cached"}
    # it refits frames 1 and 2 (0.5 s at 1 fps: one frame on either side) from the automatic track, which stays cached
    assert {"body/refit/000001", "body/refit/000002", "body/mesh/000001", "body/mesh/000002"} <= stale
    assert not stale & {"body/pose/000001", "body/pose/000002", "body/mesh/unsteered/000001", "body/mesh/unsteered/000002"}
    assert not stale & {"body/pose/000003", "body/pose/000004", "body/pose/000005", "body/shape", "body/rig"}
    assert not [s for s in stale if s.startswith("body/keypoints")]  # they depend on the frame alone
    ctx2, _, m2 = _run(_seq(tmp_path, edited), store)
    o2 = ctx2.outputs["body"]
    assert o2["fits"][1].node == "body/refit/000001" and o2["fits"][3].node == "body/pose/000003"
    assert ctx2.graph.nodes["body/refit/000001"].inputs["track"].node == "body/return/000001"
    assert np.allclose(ctx2.read(o2["fits"][1]).get("rotvecs")[INDEX["head"]], (0.2, 0, 0), atol=1e-5)
    assert o2["unsteered"][1].node == "body/mesh/unsteered/000001" and o2["unsteered"][0] == o2["bodies"][0]
    # the albedo rounds read the unsteered bodies' samples; the edited frames' own lights the refitted ones'
    ctxp, _ = plan(_seq(tmp_path, edited), store)
    nodes = ctxp.graph.nodes
    first = [r.node for r in nodes["light/albedo/0"].inputs["samples"]]
    assert first[:4] == ["light/samples/000000", "light/samples/unsteered/000001", "light/samples/unsteered/000002", "light/samples/000003"]
    assert nodes["light/raw/000001"].inputs["samples"].node == "light/samples/000001"
    assert nodes["light/raw/0/000001"].inputs["samples"].node == "light/samples/unsteered/000001"
    # with `carry` the tracking goes on from the corrected pose: frame 2 is tracked from it, then refitted
    _, statuses = plan(_seq(tmp_path, anchors + "  - {frame: 1, joints: {head: [0.2, 0.0, 0.0]}, carry: true}\n"), store)
    stale = {s.id for s in statuses if s.stage == "body" and s.state != "cached"}
    assert "body/pose/000002" in stale and "body/pose/000001" not in stale
    # a carried keyframe ends the way back: the frames before it return from its outward fit, not from the edit
    _, statuses = plan(_seq(tmp_path, anchors + "  - {frame: 2, joints: {head: [0.2, 0.0, 0.0]}, carry: true}\n"), store)
    stale = {s.id for s in statuses if s.stage == "body" and s.state != "cached"}
    assert "body/refit/000002" in stale and not stale & {"body/return/000001", "body/return/outward/000001", "body/pose/000002"}
    assert m2["pose_edits"] == 1
    # `status` flags diverged fits (here: all, with the threshold raised above any IoU)
    import flows.stages.body as stage
    from flows.registry import flags

    ctx3, _ = plan(_seq(tmp_path, edited), store)
    assert flags(ctx3) == [] or "IoU below" in flags(ctx3)[0]
    monkeypatch.setattr(stage, "DIVERGED_IOU", 1.01)
    warned = flags(ctx3)
    assert len(warned) == 1 and "6 frame(s)" in warned[0] and "reclothe edit pose b" in warned[0]


@pytest.mark.body
def test_body_stage_bad_edits_name_the_edit(tmp_path, store):
    with pytest.raises(InputError, match="pose keyframe at frame 9: not a frame of 'b'"):
        _run(_seq(tmp_path, "pose_keyframes: [{frame: 9, preset: mountain}]\n"), store)
    with pytest.raises(InputError, match="frame 2: unknown joint 'knee'"):
        _run(_seq(tmp_path, "pose_keyframes: [{frame: 0, preset: mountain}, {frame: 2, joints: {knee: [0, 0, 0]}}]\n"), store)
    ctx, _, _ = None, None, None
    from flows.pipeline import augment
    from flows.run import Runner

    with Runner(store, scheduler="sync") as r:
        ctx, _ = augment(_seq(tmp_path, "pose_keyframes: [{frame: 2, joints: {head: [0, 0, 0]}}]\n"), store, r, out_dir=None, stage="body")
    assert "no initial pose" in ctx.blocked["body"] and "reclothe edit pose" in ctx.blocked["body"]


def test_edit_pose_cli_writes_and_merges_keyframes(tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from flows.cli import app
    from schemas.edits import Edits
    from schemas.yamlio import load_yaml

    _seq(tmp_path, "pose_keyframes: [{frame: 0, preset: mountain}]\n")
    monkeypatch.chdir(tmp_path)
    cli = CliRunner()
    res = cli.invoke(app, ["edit", "pose", "b", "--frame", "3", "--joint", "head", "--rot", "0.1,0,0"])
    assert res.exit_code == 0, res.output
    res = cli.invoke(app, ["edit", "pose", "b", "--frame", "3", "--joint", "neck01", "--rot", "0,0,0.2"])
    assert res.exit_code == 0, res.output
    e = load_yaml(tmp_path / "sequences" / "b.edits.yaml", Edits)
    assert [k.frame for k in e.pose_keyframes] == [0, 3] and e.pose_keyframes[0].preset == "mountain"
    assert e.pose_keyframes[1].joints == {"head": (0.1, 0.0, 0.0), "neck01": (0.0, 0.0, 0.2)}
    assert not e.pose_keyframes[1].carry  # a local correction unless asked
    for flag, want in (("--carry", True), (None, True), ("--local", False)):  # kept until changed
        res = cli.invoke(app, ["edit", "pose", "b", "--frame", "3", *([flag] if flag else []), "--joint", "head", "--rot", "0.1,0,0"])
        assert res.exit_code == 0, res.output
        assert load_yaml(tmp_path / "sequences" / "b.edits.yaml", Edits).pose_keyframes[1].carry is want
    before = (tmp_path / "sequences" / "b.edits.yaml").read_text()
    for args, msg in ((["--joint", "elbow", "--rot", "0,0,0"], "unknown joint 'elbow'"),
                      (["--joint", "lowerleg01.L", "--rot", "-2,0,0"], "outside its limits"),
                      (["--joint", "head"], "one --rot per --joint"),
                      (["--preset", "lotus"], "unknown preset")):
        res = cli.invoke(app, ["edit", "pose", "b", "--frame", "4", *args])
        assert res.exit_code == 2 and msg in res.output, res.output
    assert (tmp_path / "sequences" / "b.edits.yaml").read_text() == before  # a refused edit changes nothing


def _glb_arrays(glb: bytes):
    import json as _json
    import struct

    n_json = struct.unpack("<I", glb[12:16])[0]
    doc = _json.loads(glb[20:20 + n_json])
    binary = glb[20 + n_json + 8:]
    types = {"SCALAR": 1, "VEC3": 3, "VEC4": 4, "MAT4": 16}
    dt = {5126: np.float32, 5123: np.uint16, 5125: np.uint32}

    def acc(i: int) -> np.ndarray:
        a = doc["accessors"][i]
        v = doc["bufferViews"][a["bufferView"]]
        raw = np.frombuffer(binary, dt[a["componentType"]], a["count"] * types[a["type"]], v["byteOffset"])
        return raw.reshape(a["count"], types[a["type"]]) if types[a["type"]] > 1 else raw

    return doc, acc


def test_gltf_animation_reproduces_the_fitted_body(rig):
    """Skinning the exported glTF by hand at a keyframe gives the rig's own vertices."""
    from scipy.spatial.transform import Rotation

    from tasks.body.export import animated_gltf
    from tasks.body.joints import PARENTS
    from tasks.body.rig import Poser

    rng = np.random.default_rng(5)
    rot = rng.normal(0, 0.3, (2, J, 3))
    trans = rng.normal(0, 0.2, (2, 3))
    doc, acc = _glb_arrays(animated_gltf(rig, trans, rot, 25.0))
    prim = doc["meshes"][0]["primitives"][0]["attributes"]
    V, jw, ww = acc(prim["POSITION"]), acc(prim["JOINTS_0"]), acc(prim["WEIGHTS_0"])
    ibm = acc(doc["skins"][0]["inverseBindMatrices"]).reshape(J, 4, 4).transpose(0, 2, 1)
    samplers = doc["animations"][0]["samplers"]
    frame = 1
    local = []
    for j, node in enumerate(doc["nodes"][:J]):
        q = acc(samplers[j]["output"])[frame]
        M = np.eye(4)
        M[:3, :3] = Rotation.from_quat(q).as_matrix()
        M[:3, 3] = acc(samplers[J]["output"])[frame] if j == 0 else node["translation"]
        local.append(M)
    world = []
    for j in range(J):
        world.append(local[j] if PARENTS[j] < 0 else world[PARENTS[j]] @ local[j])
    jm = np.stack([world[j] @ ibm[j] for j in range(J)])
    Vh = np.c_[V, np.ones(len(V))]
    got = np.einsum("vk,vkab,vb->va", ww, jm[jw.astype(int)], Vh)[:, :3]
    C = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])
    want = Poser(rig).full(trans[frame], rot[frame]) @ C.T
    err = np.linalg.norm(got - want, axis=1)
    assert np.median(err) < 1e-3 and err.max() < 0.03  # four weights per vertex instead of nine


def test_truth_initialised_upper_bound_and_thesis_optimiser_are_selectable(tmp_path, store):
    from flows import sequences
    from flows.status import plan
    from tasks.body.fit import truth_initial_pose

    d = tmp_path / "sequences"
    d.mkdir()
    (d / "u.yaml").write_text("name: u\nsource: {kind: synthetic, recipe: yoga, params: {frames: 3, width: 64, height: 36, "
                              "truth_keyframes: 3}}\nbody: {truth_init: true, method: nelder-mead}\n")
    (d / "u.edits.yaml").write_text("pose_keyframes: [{frame: 0, preset: mountain}]\n")
    ctx, _ = plan(sequences.load("u", d), store)
    nodes = ctx.graph.nodes
    assert nodes["body/initial/000000"].task is truth_initial_pose
    assert nodes["body/initial/000000"].inputs["pose"].node == "synth/body/000000"
    assert nodes["body/pose/000001"].params.method == "nelder-mead"
    assert {nodes[f"body/return/{k}/000001"].params.method for k in ("neighbour", "outward")} == {"nelder-mead"}  # the return pass fits as the way out did
    # keypoints on by default: one detector node per frame feeding that frame's fit; off, none
    assert nodes["body/pose/000002"].inputs["keypoints"].node == "body/keypoints/000002"
    assert nodes["body/keypoints/000002"].inputs["frame"].node == ctx.outputs["ingest"]["frames"][2].node
    (d / "u.yaml").write_text((d / "u.yaml").read_text().replace("method: nelder-mead", "method: nelder-mead, keypoints: false"))
    ctx, _ = plan(sequences.load("u", d), store)
    assert not [n for n in ctx.graph.nodes if n.startswith("body/keypoints")]
    assert "keypoints" not in ctx.graph.nodes["body/pose/000002"].inputs
    # the thesis' single pass: no return
    (d / "u.yaml").write_text((d / "u.yaml").read_text().replace("keypoints: false", "keypoints: false, return_pass: false"))
    ctx, _ = plan(sequences.load("u", d), store)
    assert not [n for n in ctx.graph.nodes if n.startswith("body/return")]
    # the filtered pose realigned with its frame (realign_evals; 0: the filtered pose as it is)
    assert ctx.outputs["body"]["fits"][1].node == "body/realign/000001"
    assert ctx.graph.nodes["body/realign/000001"].inputs["fit"].node == "body/smooth/000001"
    assert ctx.graph.nodes["body/realign/000001"].params.evals == 24
    assert "body/realign/000000" not in ctx.graph.nodes  # the initial pose is kept
    (d / "u.yaml").write_text((d / "u.yaml").read_text().replace("return_pass: false", "return_pass: false, realign_evals: 0"))
    ctx, _ = plan(sequences.load("u", d), store)
    assert ctx.outputs["body"]["fits"][1].node == "body/smooth/000001"
    assert not [n for n in ctx.graph.nodes if n.startswith("body/realign")]
    # at 25 fps the track is filtered over 0.12 s (weights 1, 2, 3, 2, 1), the window clipped at the ends
    sm = ctx.graph.nodes["body/smooth/000001"]
    assert sm.params.weights == (1, 2, 3, 2, 1) and [w.node for w in sm.inputs["window"]] == [
        "body/pose/000000", "body/pose/000000", "body/pose/000001", "body/pose/000002", "body/pose/000002"]
    assert "body/smooth/000000" not in ctx.graph.nodes  # the initial pose is kept
    (d / "u.yaml").write_text((d / "u.yaml").read_text().replace("realign_evals: 0", "realign_evals: 0, smooth_s: 0"))
    ctx, _ = plan(sequences.load("u", d), store)
    assert not [n for n in ctx.graph.nodes if n.startswith("body/smooth")]
    assert ctx.outputs["body"]["fits"][1].node == "body/pose/000001"


def test_a_windowed_return_pass_walks_each_window_from_the_way_out_beyond_it(tmp_path, store):
    """With `return_window_s`, the return pass walks each window from the outward fit a lead-in
    beyond it: no walk waits for another's returns, so the walks can run beside the way out;
    the lead-in's fits only carry the walk, and every frame's fit is its own window's return."""
    import pydantic
    from flows import sequences
    from flows.status import plan
    from schemas.sequence import BodySpec

    d = tmp_path / "sequences"
    d.mkdir()
    # 8 frames at 25 fps: the chain 0 -> 7; windows of 3 frames (0.12 s), a lead-in of 1 (0.04 s)
    (d / "u.yaml").write_text("name: u\nsource: {kind: synthetic, recipe: yoga, params: {frames: 8, width: 64, height: 36, "
                              "truth_keyframes: 8}}\nbody: {keypoints: false, return_window_s: 0.12, return_lead_s: 0.04}\n")
    (d / "u.edits.yaml").write_text("pose_keyframes: [{frame: 0, preset: mountain}]\n")
    ctx, _ = plan(sequences.load("u", d), store)
    nodes = ctx.graph.nodes
    prev = lambda nid: nodes[nid].inputs["prev"].node
    # walk 1: frames 3, 2, 1, from frame 5's outward fit through frame 4 as its lead-in
    assert prev("body/return/lead/neighbour/000004") == "body/pose/000005"
    assert nodes["body/return/lead/outward/000004"].inputs["start"].node == "body/pose/000004"
    assert prev("body/return/neighbour/000003") == "body/return/lead/000004"
    assert prev("body/return/neighbour/000001") == "body/return/000002"
    assert nodes["body/return/outward/000002"].inputs["start"].node == "body/pose/000002"
    # walk 2: frames 6, 5, 4 from the chain's far end, which keeps its outward fit
    assert prev("body/return/neighbour/000006") == "body/pose/000007"
    assert prev("body/return/neighbour/000004") == "body/return/000005"
    assert "body/return/000007" not in nodes and "body/return/lead/000003" not in nodes

    def upstream(nid: str) -> set[str]:
        seen, todo = set(), [nid]
        while todo:
            for dep in nodes[todo.pop()].deps():
                if dep.node not in seen:
                    seen.add(dep.node)
                    todo.append(dep.node)
        return seen
    first = upstream("body/return/000001")
    assert not {n for n in first if n.startswith("body/return/") and not n.startswith("body/return/lead/")} - {
        f"body/return/{k}/00000{f}" for k in ("neighbour", "outward") for f in (1, 2, 3)} - {
        f"body/return/00000{f}" for f in (2, 3)}  # walk 1 reads no return of walk 2
    assert "body/pose/000006" not in first  # nor the way out beyond its start
    # the filter reads every frame's own return, never a lead-in's
    window = [w.node for w in nodes["body/smooth/000004"].inputs["window"]]
    assert window == ["body/return/000002", "body/return/000003", "body/return/000004", "body/return/000005",
                      "body/return/000006"]
    # a lead-in longer than the window is refused, naming both settings
    with pytest.raises(pydantic.ValidationError, match="return_lead_s.*return_window_s"):
        BodySpec(return_window_s=1.0, return_lead_s=2.0)
    # a realignment of fewer evaluations than a block's simplex needs is refused, naming the setting
    with pytest.raises(pydantic.ValidationError, match="realign_evals must be 0 .* got 2"):
        BodySpec(realign_evals=2)
    assert BodySpec(realign_evals=0).realign_evals == 0


def test_footage_without_a_floor_stands_the_body_up_in_front_of_the_camera(body):
    """A real clip's default camera (at the origin, looking down +Z) defines no floor: the
    initial pose stands anny upright, facing the camera, at the depth the mask's height gives."""
    from tasks.body.fit import EnergyParams, InitialPoseParams, initial_pose
    from tasks.body.rig import Poser, RigParams, build_rig
    from tasks.body.silhouette import fit_view, rasterise
    from tasks.body.fit import _upright

    R = _upright(np.eye(3)).as_matrix()
    assert np.linalg.det(R) == pytest.approx(1.0) and np.allclose(R @ [0, 0, 1], [0, -1, 0])  # body up = image up
    assert np.allclose(R @ [0, -1, 0], [0, 0, -1])  # the body's front faces the camera
    K = np.array([[400.0, 0, 160], [0, 400.0, 120], [0, 0, 1]])
    cam = Camera(K=K[None], R=np.eye(3)[None], t=np.zeros((1, 3)), width=320, height=240)
    rig = build_rig(body, Shape(), RigParams())
    r = np.zeros((J, 3))
    r[0] = _upright(np.eye(3)).as_rotvec()
    v = Poser(rig).full(np.array([0.1, 0.0, 4.0]), r).astype(np.float64)
    mask = rasterise(fit_view(cam, 0, 240).project(v)[0], rig.faces, 320, 240).astype(bool)
    fit = initial_pose(mask, cam, body, PoseKeyframe(frame=0, preset="a_pose"),
                       InitialPoseParams(frame=0, energy=EnergyParams(floor=False, fit_height=240), yaw_steps=4))
    assert fit.iou > 0.8
    assert abs(fit.root_translation[2] - 4.0) < 0.6


def test_kernel_poser_matches_numpy(rig):
    """The warp posing of the pose energy agrees with the numpy Poser: joints, proxy, capsule
    ends and rotations to 1e-12 m, the penetration sum to 1e-12 m, the same silhouette pixels;
    and the energy is the same whichever path poses (E_s, E_i, E)."""
    from tasks.body.fit import EnergyParams, PoseEnergy, Target
    from tasks.body.kernels import KernelPoser
    from tasks.body.rig import Poser
    from tasks.body.silhouette import Rasteriser, fit_view
    from tasks.body.space import make_space

    cam = _camera()
    view = fit_view(cam, 0, cam.height)
    poser = Poser(rig)
    ras = Rasteriser(rig.proxy_faces, view.width, view.height, len(poser.proxy_rest), cull=True)
    kp = KernelPoser(poser, True, ras, view)
    rng = np.random.default_rng(5)
    pens = []
    for _ in range(20):
        t, r = rng.normal(0, 0.1, 3), rng.normal(0, 0.5, (J, 3))
        ref = poser.pose(t, r)
        lift = -ref.proxy[:, 2].min()
        want = ras(view.project(ref.proxy + [0, 0, lift])[0]).copy()
        assert abs(kp.pose(t, r) - lift) < 1e-12
        assert np.abs(kp.proxy - (ref.proxy + [0, 0, lift])).max() < 1e-12
        assert np.abs(kp.joints - (ref.joints + [0, 0, lift])).max() < 1e-12
        assert np.abs(kp.cap_p0 - (ref.cap_p0 + [0, 0, lift])).max() < 1e-12
        assert np.abs(kp.cap_p1 - (ref.cap_p1 + [0, 0, lift])).max() < 1e-12
        assert np.abs(kp.rot - ref.rot).max() < 1e-12
        kp.fill()
        assert np.array_equal(kp.filled.image, want)
        pens.append(kp.penetration())
        assert abs(pens[-1] - poser.penetration(ref).sum()) < 1e-12
    assert max(pens) > 0.01  # random poses put limbs through the body: the test exercises the capsules
    # the energy: its kernels against the numpy posing
    space = make_space(rig.heads, True)
    x = space.from_pose(np.zeros(3), np.zeros((J, 3)))
    mask = _truth_mask(rig, cam, 0, np.zeros(3), np.zeros((J, 3)))
    en = PoseEnergy(rig, poser, space, Target(mask, cam, 0, cam.height), EnergyParams(), x.copy())
    for _ in range(5):
        y = x + rng.normal(0, 0.2, len(x))
        e, e_s, _, e_i, _ = en.terms(y)
        _, _, _, posed = en.pose(y)
        assert e_s == float((en.target.silhouette(posed.proxy, rig.proxy_faces) != en.target.mask).sum())
        assert abs(e_i - poser.penetration(posed).sum()) < 1e-12


def test_held_part_gives_the_whole_evaluation_to_the_bit(rig, monkeypatch):
    """While one block's part of the body is held (`PoseEnergy.hold`), an evaluation that moves
    only that part gives the same E, E_s, E_t, E_i and silhouette to the bit as posing the whole
    body; a pose that moves anything else, or lifts the body off the floor differently, is posed
    whole and still agrees; the root holds nothing; and a block fit ends where it ends whole."""
    import tasks.body.fit as F
    from tasks.body.fit import EnergyParams, PoseEnergy, PoseFitParams, Target
    from tasks.body.rig import Poser
    from tasks.body.space import make_space

    cam = _camera()
    poser = Poser(rig)
    space = make_space(rig.heads, True)
    rng = np.random.default_rng(11)
    x0 = space.from_pose(np.zeros(3), np.zeros((J, 3)))
    x0[space.n_trans:] += rng.normal(0, 0.1, space.size - space.n_trans)
    mask = _truth_mask(rig, cam, 0, np.zeros(3), np.zeros((J, 3)))
    whole = PoseEnergy(rig, poser, space, Target(mask, cam, 0, cam.height), EnergyParams(), x0.copy())
    held = PoseEnergy(rig, poser, space, Target(mask, cam, 0, cam.height), EnergyParams(), x0.copy())
    assert not held.hold(x0, space.blocks["root"])  # the root moves everything
    n_held = n_whole = 0
    for block in ("arm.L", "leg.R"):
        idx = np.asarray(space.blocks[block])
        assert held.hold(x0, idx)
        for k in range(40):
            y = x0.copy()
            if k % 10 == 9:  # another block moves too: posed whole
                y[np.asarray(space.blocks["torso"])] += 0.05
            y[idx] += rng.normal(0, 0.3, len(idx))
            a, b = whole.terms(y), held.terms(y)
            assert a[:4] == b[:4], (block, k)
            assert np.array_equal(a[4], b[4]), (block, k)
            n_held += held.kernel._last_held
            n_whole += not held.kernel._last_held
        held.release()
    assert n_held > 20 and n_whole >= 8  # both paths ran: the held part and the fallback (other blocks, the floor)
    # a whole fit by blocks: the same parameters whether parts are held or not
    params = PoseFitParams(frame=0, sweeps=1, block_evals=12, probe_rad=0.0, straighten=False, reach=False, hinge=False)
    got = F.optimise_pose(held, x0, params)
    monkeypatch.setattr(PoseEnergy, "hold", lambda self, x, idx: False)
    want = F.optimise_pose(whole, x0, params)
    assert np.array_equal(got, want)
