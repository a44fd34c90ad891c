"""Synthetic sequences: recipes, motion, clothing, and generation through the engine."""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest

from flows.pipeline import augment, evaluate
from flows.run import Runner
from flows.sequences import Sequence
from schemas.edits import Edits
from schemas.errors import SpecError
from schemas.sequence import SequenceSpec, SyntheticSource
from store import Store
from tasks.body.joints import joint_index
from tasks.body.model import Pose, Shape
from tasks.synth.frame import BodyFrame, PoseFrameParams, pose_frame
from tasks.synth.poses import POSES, interpolate, preset
from tasks.synth.recipes import RECIPES, SynthParams, plan_sequence, walk
from tasks.synth.stance import PlantParams, plant_feet, support_shift
from tasks.synth.scene import REGIONS, ClothingParams, assign_regions, dress

pytestmark = pytest.mark.body


def tiny(tmp_path, recipe="yoga", **params) -> Sequence:
    p = {"frames": 4, "fps": 1.0, "width": 96, "height": 64, "spp": 1, **params}
    spec = SequenceSpec(name=f"{recipe}-tiny", source=SyntheticSource(recipe=recipe, params=p))
    return Sequence(spec, tmp_path, Edits(), tmp_path / "e.yaml", spec_path=tmp_path / f"{recipe}-tiny.yaml")


def test_recipes_validate_and_name_bad_fields():
    for name, make in RECIPES.items():
        extra = {"bvh": "x.bvh"} if name == "mocap" else {}
        assert isinstance(make(**extra), SynthParams), name
    with pytest.raises(ValueError, match="needs `bvh`"):
        RECIPES["mocap"]()
    with pytest.raises(ValueError, match="frames"):
        SynthParams(frames=0)
    with pytest.raises(ValueError, match="unknown pose preset .lotus.; the library has"):
        SynthParams(motion=[{"t": 0, "preset": "lotus"}])
    with pytest.raises(ValueError, match="increasing times"):
        SynthParams(motion=[{"t": 1, "preset": "tree"}, {"t": 1, "preset": "tree"}])


def test_spec_errors_point_into_the_spec(tmp_path, store):
    with Runner(store, scheduler="sync") as r:
        with pytest.raises(SpecError, match=r"source.params.colour.*Extra inputs"):
            augment(tiny(tmp_path, colour=3), store, r, out_dir=None)
        bad = tiny(tmp_path)
        bad = Sequence(bad.spec.model_copy(update={"source": SyntheticSource(recipe="ballet")}), tmp_path, Edits(), tmp_path / "e.yaml")
        with pytest.raises(SpecError, match="unknown recipe; recipes are dynamic_light, markers, mocap, walk, yoga"):
            augment(bad, store, r, out_dir=None)


def test_interpolation_hits_keys_and_eases():
    a, b = preset("mountain"), preset("arms_up")
    out = interpolate(np.array([0.0, 0.5, 1.0, 2.0]), [(0.0, a), (1.0, b)])
    np.testing.assert_allclose(out[0], a, atol=1e-6)
    np.testing.assert_allclose(out[2], b, atol=1e-6)
    np.testing.assert_allclose(out[3], b, atol=1e-6)
    L = joint_index("upperarm01.L")
    assert b[L, 1] < out[1, L, 1] < a[L, 1]
    assert set(POSES) >= {"mountain", "arms_up", "forward_fold", "warrior2", "tree"}


def test_walk_plan_moves_along_the_path_facing_forward():
    p = walk(frames=20, width=64, height=48)
    plan = plan_sequence(p)
    d = plan.root_xy[-1] - plan.root_xy[0]
    assert d[0] > 2.5  # walked left to right
    # the body's front (-Y at rest) turned by the root yaw points along the motion
    from scipy.spatial.transform import Rotation

    front = Rotation.from_rotvec(plan.rotvecs[10, joint_index("root")]).apply([0, -1.0, 0])
    step = plan.root_xy[11] - plan.root_xy[9]
    assert np.dot(front[:2], step / np.linalg.norm(step)) > 0.8
    # the camera pans to follow: its forward axis turns with the actor
    assert np.degrees(np.arccos(np.clip(plan.R[0][2] @ plan.R[-1][2], -1, 1))) > 5


def _feet(body, plan, shape):
    """Per frame: each foot's vertex centroid in the floor plane (N, 2, 2) [m] and its lowest point's height (N, 2) [m]."""
    sel = [body.body_part == joint_index("foot.L"), body.body_part == joint_index("foot.R")]
    c, h = [], []
    for i in range(len(plan.times)):
        b = pose_frame(plan, body, PoseFrameParams(frame=i, shape=shape))
        c.append([b.vertices[m, :2].mean(axis=0) for m in sel])
        h.append([b.vertices[m, 2].min() for m in sel])
    return np.asarray(c), np.asarray(h)


def test_warrior2_stands_on_both_feet(body):
    """Both soles flat on the floor (heel and toe, inner and outer edge) and inside the joint limits."""
    from tasks.body.joints import within_limits

    r = preset("warrior2")
    assert within_limits(r).all()
    v = body.forward(Shape(), [Pose(np.zeros(3, np.float32), r)]).vertices[0]
    v = v - [0, 0, v[:, 2].min()]
    for side in ("L", "R"):
        f = v[body.body_part == joint_index(f"foot.{side}")]
        c = f[:, :2] - f[:, :2].mean(axis=0)
        axes = np.linalg.svd(c, full_matrices=False)[2]
        for a in axes:  # along the foot and across it: the lowest point of each end is on the floor
            s = c @ a
            assert f[s < np.quantile(s, 0.3), 2].min() < 0.01 and f[s > np.quantile(s, 0.7), 2].min() < 0.01, side
    left, right = (v[body.body_part == joint_index(f"foot.{s}"), :2].mean(axis=0) for s in "LR")
    assert np.linalg.norm(left - right) > 0.9  # a wide stance, not feet together


def test_planted_feet_do_not_slide(body):
    """A turn in place, a step out into warrior 2 and a weight shift into the tree: without
    planting the standing feet slide over the floor, planted the pivot foot stays put."""
    p = SynthParams(frames=90, fps=25.0, width=64, height=48, plant_feet=True, motion=[
        {"t": 0.0, "preset": "mountain", "yaw_deg": -30}, {"t": 0.9, "preset": "mountain", "yaw_deg": 30},
        {"t": 2.0, "preset": "warrior2", "yaw_deg": 40}, {"t": 3.56, "preset": "tree", "yaw_deg": 0}])
    raw = plan_sequence(p)
    planted = plant_feet(raw, body, PlantParams(synth=p))
    assert np.array_equal(planted.rotvecs, raw.rotvecs) and not np.allclose(planted.root_xy, raw.root_xy)

    def pivot_slide(plan):
        c, h = _feet(body, plan, p.shape)
        stand = (h[1:] < 0.02) & (h[:-1] < 0.02)
        d = np.linalg.norm(np.diff(c, axis=0), axis=2)
        d = np.where(stand, d, np.inf).min(axis=1)  # the standing foot that moves least, per frame
        assert np.isfinite(d).all()  # a foot stands in every frame
        return d

    before, after = pivot_slide(raw), pivot_slide(planted)
    assert before.sum() > 0.3 and before.max() > 0.01  # ~50 cm of sliding, up to 2.5 cm a frame
    assert after.sum() < 0.1 * before.sum() and after.max() < 0.005
    c, h = _feet(body, planted, p.shape)
    assert h[-1].max() > 0.4 and h[50].max() < 0.01  # the tree lifts a foot; warrior 2 (t = 2 s) has both down
    # a following camera follows the corrected path, and a walk sets its own
    with pytest.raises(ValueError, match="plant_feet"):
        walk(plant_feet=True)


def test_support_shift_moves_the_centre_of_mass_just_inside_the_feet():
    square = np.array([[0, 0], [0.3, 0], [0.3, 0.2], [0, 0.2]], float)
    assert np.array_equal(support_shift(np.array([[0.15, 0.1]]), square, 0.02), np.zeros(2))  # deep inside
    d = support_shift(np.array([[0.5, 0.1]]), square, 0.02)  # 20 cm beyond the right edge: straight back in
    assert np.allclose(d, [-0.22, 0.0])
    d = support_shift(np.array([[0.4, 0.3]]), square, 0.02)  # beyond a corner: to the corner moved in
    assert np.allclose(np.array([0.4, 0.3]) + d, [0.28, 0.18])
    thin = np.array([[0, 0], [1.0, 0], [1.0, 0.01], [0, 0.01]], float)  # narrower than twice the margin
    assert np.allclose(np.array([0.5, 0.5]) + support_shift(np.array([[0.5, 0.5]]), thin, 0.02), thin.mean(axis=0))
    assert np.array_equal(support_shift(np.array([[3.0, 3.0]]), square[:2], 0.02), np.zeros(2))  # no area: nothing


def test_swung_legs_move_the_feet_and_keep_the_soles(body):
    """A leg swung by a shift moves its ankle by -shift relative to the pelvis in the floor plane,
    keeps the hip-ankle distance and the foot's orientation; a leg of weight 0 stays as it was."""
    from tasks.body.rig import joint_transforms
    from tasks.synth.stance import swing_legs

    heads = body.forward(Shape(), [Pose.rest()]).joints[0].astype(np.float64)
    r = preset("warrior2")[None]
    out = swing_legs(r, np.array([[0.08, -0.05]]), heads, np.array([[1.0, 0.0]]))
    before, after = (joint_transforms(heads, np.zeros(3), x[0]) for x in (r, out))
    at = [np.einsum("jab,jb->ja", GR, heads) + Gt for GR, Gt in (before, after)]
    hip, ankle = joint_index("upperleg01.L"), joint_index("foot.L")
    v0, v1 = at[0][ankle] - at[0][hip], at[1][ankle] - at[1][hip]
    assert np.allclose(v1[:2] - v0[:2], [-0.08, 0.05], atol=1e-5)
    assert np.isclose(np.linalg.norm(v0), np.linalg.norm(v1), atol=1e-5)
    assert np.allclose(before[0][ankle], after[0][ankle], atol=1e-5)  # the sole as flat as it was
    assert np.array_equal(out[0, joint_index("upperleg01.R")], r[0, joint_index("upperleg01.R")])  # weight 0
    changed = np.flatnonzero(np.abs(out[0] - r[0]).max(axis=1) > 0)
    assert set(changed) <= {hip, ankle}
    with pytest.raises(ValueError, match="shift"):
        swing_legs(r, np.zeros((2, 2)), heads, np.ones((1, 2)))


def test_a_balanced_routine_stands_over_its_feet(body):
    """A forward fold as keyed holds its centre of mass well ahead of its feet; balanced, the
    pelvis moves back over them, the feet stay planted and flat, and only the legs change."""
    from tasks.body.support import balance_excess

    keys = [{"t": 0.0, "preset": "mountain", "yaw_deg": 0}, {"t": 1.2, "preset": "forward_fold", "yaw_deg": 0},
            {"t": 2.0, "preset": "forward_fold", "yaw_deg": 0}]
    common = dict(frames=21, fps=10.0, width=64, height=48, plant_feet=True, motion=keys)
    excess, plans = {}, {}
    for balance in (False, True):
        p = SynthParams(balance=balance, **common)
        plans[balance] = plant_feet(plan_sequence(p), body, PlantParams(synth=p))
        excess[balance] = np.array([balance_excess(pose_frame(plans[balance], body, PoseFrameParams(frame=i)).vertices
                                                   .astype(np.float64), 0.02, 0.0) for i in range(21)])
    assert excess[False].max() > 0.15  # the fold as keyed leans ~20 cm beyond the toes
    assert excess[True].max() < 0.005
    legs = [joint_index(n) for n in ("upperleg01.L", "foot.L", "upperleg01.R", "foot.R")]
    rest = np.setdiff1d(np.arange(plans[True].rotvecs.shape[1]), legs)
    assert np.array_equal(plans[True].rotvecs[:, rest], plans[False].rotvecs[:, rest])
    c, h = _feet(body, plans[True], Shape())
    # planted, both soles down (the foot's vertex centroid, which planting holds, includes the
    # ankle's skin that follows the slanting shin: the sole under it moves ~1.6 cm)
    assert h.max() < 0.01 and np.linalg.norm(c - c[0], axis=2).max() < 0.02
    with pytest.raises(ValueError, match="plant_feet"):
        SynthParams(balance=True)


def test_clothing_regions(body):
    out = body.forward(Shape(), [Pose.rest()])
    v, j = out.vertices[0], out.joints[0]
    region = assign_regions(v, j, body.body_part, ClothingParams())
    top = int(np.argmax(v[:, 2]))
    assert REGIONS[region[top]] == "hair"
    assert REGIONS[region[int(np.argmin(v[:, 2]))]] == "shoes"
    chest = np.argmin(np.linalg.norm(v - (j[joint_index("spine02")] + [0, -0.12, 0]), axis=1))
    assert REGIONS[region[chest]] == "shirt"
    knee = np.argmin(np.linalg.norm(v - j[joint_index("lowerleg01.L")], axis=1))
    assert REGIONS[region[knee]] == "legs"
    c = dress(v, j, body.body_part, body.faces, ClothingParams(loose_shirt=True))
    assert len(c.shirt_faces) > 1000 and c.shirt_offset.max() > 0.05 and c.shirt_offset[region != 2].max() == 0
    assert c.albedo.shape == (len(v), 3) and 0 <= c.albedo.min() and c.albedo.max() <= 1


def run_tiny(tmp_path, seq, name):
    st = Store(tmp_path / name)
    st.check_writable()
    with Runner(st, scheduler="sync") as r:
        ctx, summary = augment(seq, st, r, out_dir=tmp_path / f"out-{name}")
    return st, ctx, summary


def test_generation_is_deterministic_cached_and_consistent(tmp_path):
    seq = tiny(tmp_path, loose_shirt=True)
    st_a, ctx_a, first = run_tiny(tmp_path, seq, "a")
    st_b, ctx_b, _ = run_tiny(tmp_path, seq, "b")
    assert ctx_a.result.digests == ctx_b.result.digests  # byte-identical artifacts
    with Runner(st_a, scheduler="sync") as r:
        _, again = augment(seq, st_a, r, out_dir=None)
    assert again["computed"] == 0 and again["cache_hits"] == first["nodes"]
    o = ctx_a.outputs["synth"]
    for i, ref in o["masks"].items():
        mask = ctx_a.read(ref, np.ndarray)
        assert mask.dtype == bool and 0.02 < mask.mean() < 0.6
        body = ctx_a.read(o["bodies"][i], BodyFrame)
        assert abs(float(body.vertices[:, 2].min())) < 1e-5  # standing on the floor
    with Runner(st_a, scheduler="sync") as r:
        m = evaluate(seq, st_a, r, stage="synth")
    assert m["frames"] == 4 and m["joints_in_mask_frac"] > 0.95
    out = tmp_path / "out-a"
    assert (out / "synth" / "truth_sheet.png").exists() and (out / "source.mp4").exists()


def test_a_recipe_change_recomputes_only_what_it_touches(tmp_path):
    seq = tiny(tmp_path)
    st, ctx, first = run_tiny(tmp_path, seq, "a")
    with Runner(st, scheduler="sync") as r:
        ctx2, second = augment(tiny(tmp_path, noise_sigma=3.0), st, r, out_dir=None)
    ran = set(ctx2.result.ran)
    assert {n for n in ran if n.startswith("synth/render/")} == {f"synth/render/{i:06d}" for i in range(4)}
    assert not any(n.startswith(("synth/body/", "synth/rest", "synth/room", "synth/clothing")) for n in ran)


def test_yoga_small_end_to_end_preview(tmp_path, monkeypatch):
    from tests.conftest import ROOT
    from typer.testing import CliRunner
    from flows.cli import app

    monkeypatch.chdir(tmp_path)
    # up to the lights: at 2.5 fps a simulated garment needs 100 substeps a frame (tests/test_cloth.py runs the
    # cloth stage on a 25 fps sequence)
    res = CliRunner().invoke(app, ["augment", "yoga-small", "--sequences", str(ROOT / "sequences"), "--scheduler", "sync", "-q",
                                   "--stage", "light"], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    video = tmp_path / "out" / "yoga-small" / "source.mp4"
    import imageio_ffmpeg

    probe = subprocess.run([imageio_ffmpeg.get_ffmpeg_exe(), "-hide_banner", "-i", str(video)], capture_output=True, text=True).stderr
    assert "h264" in probe and "yuv420p" in probe and "480x270" in probe
    body = tmp_path / "out" / "yoga-small" / "body"  # the body stage ran from sequences/yoga-small.edits.yaml
    assert all((body / f).stat().st_size > 0 for f in ("motion.bvh", "body.glb", "camera.json", "shape.json", "fit_sheet.png"))
    light = tmp_path / "out" / "yoga-small" / "light"  # lit from the fitted body
    assert all((light / f).stat().st_size > 0 for f in ("albedo.ply", "albedo.png", "lights.json", "light_sheet.png"))
    lights = json.loads((light / "lights.json").read_text())
    assert len(lights) == 30 and all(v["valid"] and v["lights"] for v in lights.values())
    res = CliRunner().invoke(app, ["eval", "yoga-small", "--sequences", str(ROOT / "sequences"), "--stage", "synth", "--json", "--scheduler", "sync"])
    m = json.loads(res.output)
    assert m["frames"] == 30 and m["joints_in_mask_frac"] > 0.95 and m["actor_luma_std"] > 1.0
    # the keypoint detector finds the rendered actor on nearly every frame, within a few pixels of its true joints
    res = CliRunner().invoke(app, ["eval", "yoga-small", "--sequences", str(ROOT / "sequences"), "--stage", "body", "--json", "--scheduler", "sync"])
    m = json.loads(res.output)
    assert m["keypoints.frames_found"] >= 27 and m["keypoints.detector_px_median"] < 6, m
    assert (body / "keypoints.json").stat().st_size > 0


def test_a_bvh_capture_drives_a_sequence(tmp_path):
    from tests.test_bvh import TPOSE

    (tmp_path / "arm.bvh").write_text(TPOSE)
    seq = tiny(tmp_path, recipe="mocap", bvh="arm.bvh", frames=2, fps=25.0)
    st, ctx, summary = run_tiny(tmp_path, seq, "m")
    assert "synth/mocap" in ctx.graph.nodes and summary["computed"] == summary["nodes"]
    b0, b1 = (ctx.read(ctx.outputs["synth"]["bodies"][i], BodyFrame) for i in (0, 1))
    el, wr = joint_index("lowerarm01.L"), joint_index("wrist.L")
    assert (b1.joints[wr] - b1.joints[el])[2] > 0.15 > (b0.joints[wr] - b0.joints[el])[2]  # the arm goes up
    missing = tiny(tmp_path, recipe="mocap", bvh="nope.bvh")
    with Runner(st, scheduler="sync") as r, pytest.raises(Exception, match=r"BVH capture .*nope.bvh does not exist"):
        augment(missing, st, r, out_dir=None)


def test_random_motion_is_seeded_varied_and_within_the_joint_limits():
    from tasks.body.joints import within_limits
    from tasks.synth.recipes import markers, plan_sequence

    a = plan_sequence(markers(frames=40, fps=10.0))
    b = plan_sequence(markers(frames=40, fps=10.0))
    c = plan_sequence(markers(frames=40, fps=10.0, random_motion={"every_s": 0.4, "seed": 5}))
    assert np.array_equal(a.rotvecs, b.rotvecs) and not np.array_equal(a.rotvecs, c.rotvecs)
    assert within_limits(a.rotvecs)[:, 1:].mean() > 0.99  # keys are clamped; slerp between them stays (almost) inside
    # poses change over the sequence (a new random key every 0.4 s), continuously between keys
    from tasks.body.joints import MAJOR_JOINTS

    r = a.rotvecs[:, 1:]
    limbs = [i - 1 for i, n in enumerate(MAJOR_JOINTS) if i > 0 and not n.startswith("spine")]  # the spine bends as a whole
    assert (r[:, limbs].std(axis=0).max(axis=1) > 0.04).mean() > 0.8  # most joints move (jitter: up to 10°)
    d1, d4 = np.abs(r[1:] - r[:-1]).mean(), np.abs(r[4:] - r[:-4]).mean()
    assert d1 < 0.6 * d4


def test_random_motion_bends_the_spine_as_a_whole():
    from scipy.spatial.transform import Rotation

    from tasks.body.joints import MAJOR_JOINTS
    from tasks.synth.recipes import markers, motion_keys

    sp = [MAJOR_JOINTS.index(n) for n in MAJOR_JOINTS if n.startswith("spine")]
    for spine in ("shared", "independent"):
        p = markers(frames=10, random_motion={"presets": ("t_pose",), "spine": spine, "jitter_deg": 20.0, "seed": 3})
        keys, _, _ = motion_keys(p, 2.0)
        rv = np.stack([r for _, r in keys])[:, sp].astype(np.float64)  # t_pose: the spine's own rotation is zero
        angles = np.degrees(np.linalg.norm(rv, axis=-1))
        if spine == "shared":
            # one rotation about one axis, split evenly: every vertebra the same, a fifth of the bend each
            assert np.allclose(rv, rv[:, :1], atol=1e-6)
            assert angles.max() <= 20.0 / len(sp) + 1e-3
            total = Rotation.from_rotvec(rv[:, 0] * len(sp)).magnitude()
            assert np.degrees(total).max() > 8.0  # it does bend
        else:
            assert not np.allclose(rv, rv[:, :1], atol=1e-3) and angles.max() > 20.0 / len(sp)
