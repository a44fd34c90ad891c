"""Graph-cut segmentation over learned priors, on small synthetic frames built here."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from schemas.errors import InputError
from tasks.metrics import mask_iou
from tasks.segment.graphcut import GraphCutParams, segment_frame, unary_energies
from tasks.segment.priors import PriorParams, learn_priors


def scene(cx: int, seed: int, w: int = 96, h: int = 72, speckle: float = 0.0):
    """A reddish actor-like blob on a textured blue-green background, with sensor noise."""
    rng = np.random.default_rng(seed)
    bg = np.zeros((h, w, 3), np.float32)
    bg[..., 1] = 120 + 40 * np.sin(np.arange(w) / 5.0)[None]
    bg[..., 2] = 150 + 30 * np.cos(np.arange(h) / 7.0)[:, None]
    bg[..., 0] = 40
    mask = np.zeros((h, w), np.uint8)
    cv2.ellipse(mask, (cx, h // 2), (12, 24), 0, 0, 360, 1, -1)
    cv2.circle(mask, (cx, h // 2 - 28), 7, 1, -1)
    fg = np.array([200, 80, 60], np.float32)
    img = np.where(mask[..., None] > 0, fg, bg) + rng.normal(0, 6, (h, w, 3))
    if speckle:
        spots = rng.random((h, w)) < speckle
        img[spots & (mask == 0)] = fg  # isolated actor-coloured pixels in the background
    return np.clip(img, 0, 255).astype(np.uint8), mask.astype(bool)


def test_priors_shapes_and_smoothing():
    f, m = scene(40, 0)
    p = learn_priors([f], [m], PriorParams())
    fp = PriorParams().features
    assert p.colour.shape == (2, fp.hue_bins * fp.sat_bins * fp.val_bins) and p.grad.shape == (2, fp.grad_bins**2)
    assert np.isfinite(p.colour).all() and (p.colour > 0).all()  # Laplace smoothing: no infinite energy
    assert p.pairs == 0 and p.labels_temporal[1, 1, 1] < p.labels_temporal[0, 1, 1]  # persistence fallback
    assert (p.pair_cut >= 0).all()
    # the foreground colour is much likelier under the foreground table
    fg_bin = np.bincount(__import__("tasks.segment.features", fromlist=["features"]).features(f, fp).colour[m]).argmax()
    assert p.colour[1, fg_bin] < p.colour[0, fg_bin] - 2


def test_segments_a_moved_actor_from_one_keyframe():
    f0, m0 = scene(30, 0)
    f1, m1 = scene(60, 1)
    pri = learn_priors([f0], [m0], PriorParams())
    got = segment_frame(f1, pri, GraphCutParams())
    assert got.dtype == bool and got.shape == m1.shape
    assert mask_iou(got, m1) > 0.95


def test_reduced_resolution_cut_matches_full_resolution_and_checks_the_priors_scale():
    f0, m0 = scene(60, 0, w=192, h=144)
    f1, m1 = scene(70, 1, w=192, h=144)
    full = segment_frame(f1, learn_priors([f0], [m0], PriorParams()), GraphCutParams(), m0, m0)
    pri = learn_priors([f0], [m0], PriorParams(scale=0.5))
    assert pri.scale == 0.5
    half = segment_frame(f1, pri, GraphCutParams(scale=0.5), m0, m0)
    assert half.shape == m1.shape and half.dtype == bool  # back at the frame's resolution
    # a 24x48 px blob: half resolution loses about a pixel of its outline
    assert mask_iou(full, m1) > 0.95 and mask_iou(half, m1) > 0.9 and mask_iou(half, full) > 0.9
    with pytest.raises(InputError, match="scale 0.5.*scale 1.0"):
        segment_frame(f1, pri, GraphCutParams(), m0, m0)


def test_pairwise_term_removes_speckle():
    f0, m0 = scene(30, 0)
    f1, m1 = scene(60, 1, speckle=0.02)
    pri = learn_priors([f0], [m0], PriorParams())
    loose = segment_frame(f1, pri, GraphCutParams(sigma_n=0.0, potts=0.0))
    tight = segment_frame(f1, pri, GraphCutParams())
    assert mask_iou(tight, m1) > mask_iou(loose, m1) + 0.05
    assert (tight & ~m1).sum() < (loose & ~m1).sum() / 4


def test_temporal_terms_learned_from_consecutive_frames_favour_the_previous_labels():
    frames, masks = zip(*(scene(30 + 2 * i, i) for i in range(4)))
    pri = learn_priors(list(frames), list(masks), PriorParams(consecutive=(False, True, True, True)))
    assert pri.pairs == 3
    assert pri.labels_temporal[1, 1, 1] < pri.labels_temporal[0, 1, 1]
    f, m = scene(38, 9)
    params = GraphCutParams(sigma_c=0.0, sigma_g=0.0, sigma_n=0.0, sigma_m=0.0, sigma_t=1.0, potts=0.0)
    # with only the temporal label prior, the result follows the previous labels
    got = segment_frame(f, pri, params, masks[-1], masks[-2])
    assert mask_iou(got, masks[-1]) == 1.0
    e_bg, e_fg, _ = unary_energies(f, pri, masks[-1], masks[-2], GraphCutParams())
    assert e_bg.shape == e_fg.shape == m.shape


def test_bad_input_is_named():
    f, m = scene(30, 0)
    with pytest.raises(InputError, match="at least one segmented keyframe"):
        learn_priors([], [], PriorParams())
    with pytest.raises(InputError, match=r"mask 0 must be \(H, W\) bool"):
        learn_priors([f], [m[:10]], PriorParams())
    pri = learn_priors([f], [m], PriorParams())
    with pytest.raises(InputError, match="prev must be an"):
        segment_frame(f, pri, GraphCutParams(), m[:5])


# -- the segment stage in the flow ------------------------------------------------------



def tiny_seq(tmp_path, edits_yaml: str | None = None, truth: int = 0, frames: int = 12):
    from flows import sequences

    d = tmp_path / "sequences"
    d.mkdir(exist_ok=True)
    (d / "t.yaml").write_text(
        "name: t\nsource: {kind: synthetic, recipe: yoga, params: "
        f"{{frames: {frames}, fps: 1.0, width: 128, height: 72, spp: 1, truth_keyframes: {truth}}}}}\n"
    )
    if edits_yaml is not None:
        (d / "t.edits.yaml").write_text(edits_yaml)
    return sequences.load("t", d)


def two_specs(tmp_path, names: tuple[str, str], frames: int, override: str):
    """A folder with two tiny synthetic yoga specs: names[0] with the YAML line `override`,
    names[1] without it."""
    d = tmp_path / "sequences"
    d.mkdir()
    spec = ("source: {kind: synthetic, recipe: yoga, params: "
            f"{{frames: {frames}, width: 64, height: 36, spp: 1, truth_keyframes: 1}}}}\n")
    (d / f"{names[0]}.yaml").write_text(f"name: {names[0]}\n" + spec + override + "\n")
    (d / f"{names[1]}.yaml").write_text(f"name: {names[1]}\n" + spec)
    return d


def run_seq(seq, store):
    from flows.pipeline import augment
    from flows.run import Runner

    with Runner(store, scheduler="sync") as r:
        return augment(seq, store, r, out_dir=None)


@pytest.mark.body
def test_segment_stage_keyframe_edits_recompute_only_their_chains(tmp_path, store):
    # ground-truth masks written out as the user's keyframe PNGs
    ctx, _ = run_seq(tiny_seq(tmp_path, truth=0), store)
    assert "segment" in ctx.blocked and "reclothe edit mask" in ctx.blocked["segment"]
    d = tmp_path / "sequences"
    for k in (0, 5, 10):
        m = ctx.read(ctx.outputs["synth"]["masks"][k], np.ndarray)
        cv2.imwrite(str(d / f"k{k}.png"), m.astype(np.uint8) * 255)
    edits = "mask_keyframes:\n" + "".join(f"  - {{frame: {k}, mask: k{k}.png}}\n" for k in (0, 5, 10))
    ctx, summary = run_seq(tiny_seq(tmp_path, edits), store)
    masks = ctx.outputs["segment"]["masks"]
    assert sorted(masks) == list(range(12))
    truth = ctx.outputs["synth"]["masks"]
    ious = [mask_iou(ctx.read(masks[i], np.ndarray), ctx.read(truth[i], np.ndarray)) for i in range(12) if i not in (0, 5, 10)]
    # a ~30 px actor, the routine at 1 fps (0.73; frames 6-7 rise out of the fold between keyframes):
    # accuracy itself is measured by eval on -small and full sequences
    assert np.mean(ious) > 0.7
    # edit the keyframe at 10: the chain 0..4 (bounded by 0 and 5) stays cached
    m = cv2.imread(str(d / "k10.png"), cv2.IMREAD_GRAYSCALE)
    cv2.imwrite(str(d / "k10.png"), cv2.erode(m, np.ones((3, 3), np.uint8)))
    from flows.status import plan

    # `reclothe status` shows it before anything runs: only the chain from 10 on is out of date
    _, statuses = plan(tiny_seq(tmp_path, edits), store)
    fresh = {s.id for s in statuses if s.stage == "segment" and s.state != "cached"}
    assert fresh == {"segment/keyframe/000010", "segment/priors/000005-000010", "segment/priors/000010",
                     *(f"segment/mask/{i:06d}" for i in (6, 7, 8, 9, 11))}
    ctx2, _ = run_seq(tiny_seq(tmp_path, edits), store)
    ran = {n for n in ctx2.result.ran if n.startswith("segment/")}
    assert "segment/keyframe/000010" in ran
    assert not any(n in ran for n in ("segment/mask/000001", "segment/mask/000004", "segment/priors/000000-000005"))
    assert {"segment/mask/000006", "segment/mask/000011"} <= ran


@pytest.mark.body
def test_static_camera_spec_drops_the_motion_inputs_and_sets_the_scale(tmp_path, store):
    from flows import sequences

    d = two_specs(tmp_path, ("s", "m"), 4, "segment: {camera: static, scale: 0.5}")
    nodes = {name: run_seq(sequences.load(name, d), store)[0].graph.nodes for name in ("s", "m")}
    static = nodes["s"]["segment/mask/000001"]
    assert "prev_frame" not in static.inputs and static.params.scale == 0.5
    assert "neighbours" not in nodes["s"]["segment/priors/000000"].inputs
    assert nodes["s"]["segment/priors/000000"].params.scale == 0.5
    moving = nodes["m"]["segment/mask/000001"]
    assert "prev_frame" in moving.inputs and moving.params.scale == 1.0


@pytest.mark.body
def test_keyframe_errors_name_the_frame(tmp_path, store):
    d = tmp_path / "sequences"
    d.mkdir()
    cv2.imwrite(str(d / "small.png"), np.full((10, 10), 255, np.uint8))
    cv2.imwrite(str(d / "empty.png"), np.zeros((72, 128), np.uint8))
    from flows.run import NodeFailed

    with pytest.raises(NodeFailed, match=r"keyframe 2: mask .*small.png is 10x10, the frame is 128x72"):
        run_seq(tiny_seq(tmp_path, "mask_keyframes: [{frame: 2, mask: small.png}]\n", frames=4), store)
    with pytest.raises(NodeFailed, match=r"keyframe 1: the mask is empty; give one with"):
        run_seq(tiny_seq(tmp_path, "mask_keyframes: [{frame: 1, mask: empty.png}]\n", frames=4), store)
    with pytest.raises(NodeFailed, match=r"keyframe 0: rect \(100, 0, 50, 10\) reaches outside the 128x72 frame"):
        run_seq(tiny_seq(tmp_path, "mask_keyframes: [{frame: 0, rect: [100, 0, 50, 10]}]\n", frames=4), store)


def test_grabcut_keyframe_from_a_rectangle():
    from schemas.edits import MaskKeyframe
    from tasks.segment.keyframes import KeyframeParams, keyframe_mask

    f, m = scene(48, 3, h=96)
    ys, xs = np.nonzero(m)
    rect = (int(xs.min()) - 4, int(ys.min()) - 4, int(np.ptp(xs)) + 9, int(np.ptp(ys)) + 9)
    assert min(rect) >= 0
    got = keyframe_mask(f, MaskKeyframe(frame=0, rect=rect), KeyframeParams(frame=0))
    assert mask_iou(got, m) > 0.9


def test_edit_mask_cli_writes_the_edits_file(tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from flows.cli import app
    from schemas.edits import Edits
    from schemas.yamlio import load_yaml

    tiny_seq(tmp_path)
    monkeypatch.chdir(tmp_path)
    res = CliRunner().invoke(app, ["edit", "mask", "t", "--frame", "3", "--rect", "10,5,40,50"])
    assert res.exit_code == 0, res.output
    e = load_yaml(tmp_path / "sequences" / "t.edits.yaml", Edits)
    assert e.mask_keyframes[0].rect == (10, 5, 40, 50)
    res = CliRunner().invoke(app, ["edit", "mask", "t", "--frame", "3", "--rect", "10,5"])
    assert res.exit_code == 2 and "x,y,w,h" in res.output


@pytest.mark.body
def test_truth_keyframe_count_does_not_re_render(tmp_path, store):
    ctx, _ = run_seq(tiny_seq(tmp_path, truth=3, frames=6), store)
    ctx2, _ = run_seq(tiny_seq(tmp_path, truth=2, frames=6), store)
    assert not any(n.startswith("synth/") for n in ctx2.result.ran)
    assert any(n.startswith("segment/") for n in ctx2.result.ran)


def test_background_band_learns_the_surroundings_of_the_actor():
    f, m = scene(40, 0)
    far = learn_priors([f], [m], PriorParams(bg_band=0.0))
    near = learn_priors([f], [m], PriorParams(bg_band=0.3))
    # the band sees fewer background pixels, so its background table is less peaked
    assert not np.allclose(far.colour[0], near.colour[0])
    np.testing.assert_array_equal(far.colour[1], near.colour[1])  # the foreground table is the same


@pytest.mark.body
def test_eval_measures_the_grabcut_baseline_on_the_same_frames(tmp_path, store):
    from flows.pipeline import evaluate
    from flows.run import Runner

    seq = tiny_seq(tmp_path, truth=3, frames=6)
    ctx, _ = run_seq(seq, store)
    assert not any(n.startswith("segment/grabcut/") for n in ctx.graph.nodes)  # augment does not pay for it
    with Runner(store, scheduler="sync") as r:
        m = evaluate(seq, store, r, stage="segment")
    assert {"iou_mean", "iou_min", "boundary_f", "flicker", "s_per_frame", "grabcut_iou_mean"} <= set(m)
    assert 0 < m["grabcut_iou_mean"] <= 1 and m["frames"] == 3


def test_grabcut_propagation_follows_a_moving_actor():
    from tasks.segment.baseline import GrabCutParams, grabcut_propagate

    f0, m0 = scene(40, 0, h=96)
    f1, m1 = scene(44, 1, h=96)
    got = grabcut_propagate(f1, m0, GrabCutParams())
    assert mask_iou(got, m1) > 0.85


# -- motion: a panning camera, an actor moving across it -------------------------------


def panned(t: int, w: int = 120, h: int = 80, actor_speed: int = 5, pan: int = 3, distractor: bool = True):
    """Frame t of a camera panning `pan` px/frame over a textured world in which a red
    disc (the actor) walks `actor_speed` px/frame, and a second red disc of the same colour
    stands still in the world (a spectator) whom the actor reaches by frame 4."""
    rng = np.random.default_rng(7)
    world = cv2.GaussianBlur(rng.integers(40, 220, (h, w + 200, 3)).astype(np.uint8), (0, 0), 2.0)
    x0 = 60 + pan * t
    img = world[:, x0 : x0 + w].copy()
    mask = np.zeros((h, w), np.uint8)
    cv2.circle(mask, (30 + actor_speed * t, h // 2), 12, 1, -1)
    spot = np.zeros((h, w), np.uint8)
    if distractor:
        cv2.circle(spot, (85 - pan * t, h // 2 + 16), 12, 1, -1)
    red = np.array([210, 40, 40], np.uint8)
    noise = np.random.default_rng(t).normal(0, 4, (h, w, 3))
    img = np.clip(np.where((mask | spot)[..., None] > 0, red, img) + noise, 0, 255).astype(np.uint8)
    return img, mask.astype(bool)


def test_frame_motion_finds_the_camera_pan_and_the_moving_actor():
    from tasks.segment.motion import MotionParams, frame_motion, warp_mask

    f0, m0 = panned(0, distractor=False)
    f1, m1 = panned(1, distractor=False)
    mo = frame_motion(f1, f0, m0, MotionParams())
    # the camera panned 3 px right: a background pixel was 3 px further left a frame ago... in
    # image terms the world moved left, so a pixel now came from x + 3
    assert mo.homography[0, 2] == pytest.approx(3.0, abs=0.5)
    assert abs(mo.homography[1, 2]) < 0.5
    inner = cv2.erode(m1.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
    far = ~(cv2.dilate(m1.astype(np.uint8), np.ones((15, 15), np.uint8)) > 0)
    assert np.median(mo.residual[far]) < 0.5
    assert np.median(mo.residual[inner]) > 4.0  # the actor moved 5 px against a 3 px pan: ~8 px
    # carried along the flow, the previous mask lands on the actor's new place
    assert mask_iou(warp_mask(m0, mo.flow), m1) > mask_iou(m0, m1) + 0.2


def test_motion_table_and_flow_follow_a_fast_actor_past_a_spectator_of_the_same_colour():
    frames, masks = zip(*(panned(t, actor_speed=10) for t in range(5)))
    pri = learn_priors([frames[0]], [masks[0]], PriorParams(), [frames[1]])
    assert pri.motion.shape == (2, 16)
    # large residuals are likelier on the actor, near-zero ones on the background
    assert pri.motion[1, -6:].mean() < pri.motion[0, -6:].mean()
    assert pri.motion[0, 0] < pri.motion[1, 0]
    assert not learn_priors([frames[0]], [masks[0]], PriorParams()).motion.any()  # no neighbours: flat
    # the spectator (red, still in the world) costs more as foreground once motion is known
    from tasks.segment.motion import MotionParams, frame_motion

    spec = (panned(2, actor_speed=10)[0] != panned(2, actor_speed=10, distractor=False)[0]).any(axis=2) & ~masks[2]
    mo = frame_motion(frames[2], frames[1], masks[1], MotionParams())
    params = GraphCutParams()
    with_r = unary_energies(frames[2], pri, masks[1], masks[1], params, mo.residual)
    without = unary_energies(frames[2], pri, masks[1], masks[1], params)
    assert (with_r[1] - with_r[0])[spec].mean() > (without[1] - without[0])[spec].mean() + 0.5 * params.sigma_r
    ious = {}
    for name, use in (("colour", False), ("motion", True)):
        prev2 = prev = masks[0]
        got = []
        for t in range(1, 5):
            m = segment_frame(frames[t], pri, params, prev, prev2, frames[t - 1] if use else None)
            got.append(mask_iou(m, masks[t]))
            prev2, prev = prev, m
        ious[name] = float(np.mean(got))
    # 10 px a frame is almost the actor's radius: without the flow the mask falls behind and is lost
    assert ious["motion"] > 0.95
    assert ious["colour"] < 0.8


def test_motion_inputs_are_checked():
    f0, m0 = panned(0)
    f1, _ = panned(1)
    pri = learn_priors([f0], [m0], PriorParams(), [f1])
    with pytest.raises(InputError, match="prev_frame"):
        segment_frame(f1, pri, GraphCutParams(), m0, m0, f0[:40])
    with pytest.raises(InputError, match="neighbours"):
        learn_priors([f0], [m0], PriorParams(), [f1, f1])
    with pytest.raises(InputError, match="neighbour of keyframe 0"):
        learn_priors([f0], [m0], PriorParams(), [f1[:40]])


def _person_prior(mask: np.ndarray, p_in: float = 0.95, p_out: float = 0.02) -> np.ndarray:
    """A person prior as the detector's: p_in on the actor, p_out elsewhere (x 255, uint8)."""
    return np.where(mask, round(p_in * 255), round(p_out * 255)).astype(np.uint8)


def test_person_prior_cuts_off_an_actor_coloured_patch_touching_the_actor():
    """A background patch of the actor's colour, touching the actor, joins the cut on colour
    alone (keep_connected cannot drop it); the person prior, near 0 there, leaves it out, and
    does not carve into the actor it covers."""
    from tasks.segment.person import person_energies

    f0, m0 = scene(40, 0)
    f1, m1 = scene(40, 1)
    patch = np.zeros_like(m1)
    patch[30:44, 52:64] = True  # the ellipse's right edge is at x = 52
    f1 = f1.copy()
    f1[patch & ~m1] = (200, 80, 60)
    pri = learn_priors([f0], [m0], PriorParams())
    # (a noiseless render's colour tables are surer than footage's: the patch's exact actor colour
    # costs 4.7 nats more as background than as foreground, beyond the default weight's -log(0.05) = 3)
    params = GraphCutParams(sigma_p=3.0)
    plain = segment_frame(f1, pri, params, prev=m0, prev2=m0)
    with_prior = segment_frame(f1, pri, params, prev=m0, prev2=m0, person=_person_prior(m1))
    assert (plain & patch & ~m1).sum() > 0.8 * (patch & ~m1).sum()
    assert (with_prior & patch & ~m1).sum() < 0.1 * (patch & ~m1).sum()
    assert mask_iou(with_prior, m1) > 0.95 > mask_iou(plain, m1)
    # the energies: -log(1 - p), -log p with p clipped to [floor, 1 - floor]
    e_bg, e_fg = person_energies(np.array([[0, 128, 255]], np.uint8), 0.05)
    assert e_fg[0].tolist() == pytest.approx([-np.log(0.05), -np.log(128 / 255), -np.log(0.95)], rel=1e-5)
    assert e_bg[0].tolist() == pytest.approx([-np.log(0.95), -np.log(1 - 128 / 255), -np.log(0.05)], rel=1e-5)
    with pytest.raises(InputError, match=r"person must be an \(H, W\) = \(72, 96\) uint8 prior, got \(72, 95\) uint8"):
        segment_frame(f1, pri, GraphCutParams(), person=np.zeros((72, 95), np.uint8))


def test_person_prior_keeps_a_grabcut_keyframe_off_the_room_inside_its_rectangle():
    from schemas.edits import MaskKeyframe
    from tasks.segment.keyframes import KeyframeParams, keyframe_mask

    f, m = scene(48, 3, h=96)
    ys, xs = np.nonzero(m)
    # a loose rectangle, and an actor-coloured shelf beside the actor inside it
    rect = (int(xs.min()) - 14, int(ys.min()) - 4, int(np.ptp(xs)) + 29, int(np.ptp(ys)) + 9)
    shelf = np.zeros_like(m)
    shelf[60:66, rect[0]:int(xs.min()) - 3] = True
    f = f.copy()
    f[shelf] = (200, 80, 60)
    edit = MaskKeyframe(frame=0, rect=rect)
    plain = keyframe_mask(f, edit, KeyframeParams(frame=0))
    got = keyframe_mask(f, edit, KeyframeParams(frame=0), person=_person_prior(m))
    assert (plain & shelf).sum() > 0.5 * shelf.sum() and not (got & shelf).any()
    assert mask_iou(got, m) > 0.9
    # a prior that found no one leaves the rectangle to GrabCut alone
    assert np.array_equal(keyframe_mask(f, edit, KeyframeParams(frame=0), person=np.zeros_like(m, np.uint8)), plain)


def test_the_detectors_person_prior_covers_a_real_dancer():
    """BlazePose's segmentation head on a DAVIS frame, against its ground-truth mask."""
    from tests.conftest import shared_path
    from tasks.body.detector import DetectorConfig, load_pose_detector
    from tasks.segment.person import PersonParams, person_prior

    d = shared_path("data", "real", "davis_dance_twirl")
    frame = cv2.cvtColor(cv2.imread(str(d / "frames" / "00010.jpg")), cv2.COLOR_BGR2RGB)
    truth = cv2.imread(str(d / "masks" / "00010.png"), cv2.IMREAD_GRAYSCALE) > 0
    p = person_prior(frame, load_pose_detector(DetectorConfig(segmentation=True)), PersonParams(frame=10))
    assert p.dtype == np.uint8 and p.shape == truth.shape
    assert mask_iou(p >= 128, truth) > 0.75
    with pytest.raises(InputError, match="started without segmentation"):
        load_pose_detector(DetectorConfig()).person(frame)
    with pytest.raises(InputError, match=r"frame 3: the person prior needs an \(H, W, 3\) uint8 RGB image"):
        person_prior(frame[..., 0], load_pose_detector(DetectorConfig(segmentation=True)), PersonParams(frame=3))


@pytest.mark.body
def test_person_prior_joins_the_cut_where_the_spec_asks_and_synthetic_sequences_go_without(tmp_path, store):
    from flows import sequences
    from flows.stages.segment import uses_person

    d = two_specs(tmp_path, ("p", "q"), 3, "segment: {person: true}")
    ctx_p, _ = run_seq(sequences.load("p", d), store)
    ctx_q, _ = run_seq(sequences.load("q", d), store)
    assert uses_person(ctx_p) and not uses_person(ctx_q)  # a synthetic sequence goes without it unless asked
    nodes = ctx_p.graph.nodes
    assert sorted(n for n in nodes if n.startswith("segment/person/")) == [f"segment/person/{i:06d}" for i in range(3)]
    assert nodes["segment/mask/000001"].inputs["person"].node == "segment/person/000001"
    assert "person" not in ctx_q.graph.nodes["segment/mask/000001"].inputs
    prior = ctx_p.read(ctx_p.outputs["segment"]["person"][1], np.ndarray)
    assert prior.shape == (36, 64) and prior.dtype == np.uint8
