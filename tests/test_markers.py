"""Marker-suit pose estimation: pattern, detection, descriptors, regression (thesis ch. 3)."""

from __future__ import annotations

import numpy as np
import pytest

from schemas.errors import InputError
from tasks.markers.pattern import SHEARS, PatternParams, TextureParams, generate_pattern, pattern_texture, transforms, verify


def test_transforms_are_the_rotations_and_the_limited_shears():
    ident, every = transforms(SHEARS)
    assert len(ident) == 4 and len(every) == 20  # 4 rotations; 4 shears x 4 rotations, all distinct
    centre = (0, 0)
    for t in every:
        assert t[4] == centre  # the reading is always centred on its cell
        assert max(max(abs(r), abs(c)) for r, c in t) <= 2  # a shear moves a window row by one cell


@pytest.fixture(scope="module")
def pattern():
    return generate_pattern(PatternParams(seed=3))


def test_thesis_pattern_is_unique_under_every_rotation_and_shear(pattern):
    assert pattern.grid.shape == (20, 20) and set(np.unique(pattern.grid)) == {0, 1, 2}
    assert verify(pattern.grid, 3, SHEARS) == []
    # the check itself is exhaustive: a copied neighbourhood, or a rotated copy, is caught
    g = pattern.grid.copy()
    g[4:7, 4:7] = pattern.grid[12:15, 9:12]
    assert verify(g, 3, ()) != []
    g = pattern.grid.copy()
    g[4:7, 4:7] = np.rot90(pattern.grid[12:15, 9:12])
    assert any("rotated code" in p for p in verify(g, 3, ()))
    # a sheared neighbourhood copied elsewhere reads as the wrong cell under shear only
    src = pattern.grid[12:15, 9:12]  # the neighbourhood of cell (13, 10)
    g = pattern.grid.copy()
    g[3, 4:7], g[4, 5:8], g[5, 6:9] = src  # cell (4, 6) read with the "h+" shear
    assert "a sheared reading of cell (4, 6) reads as cell (13, 10)" in " ".join(verify(g, 3, ("h+",)))


def test_generation_is_seeded():
    a, b = (generate_pattern(PatternParams(rows=8, cols=8, seed=1)) for _ in range(2))
    c = generate_pattern(PatternParams(rows=8, cols=8, seed=2))
    assert np.array_equal(a.grid, b.grid) and not np.array_equal(a.grid, c.grid)


def test_an_impossible_pattern_says_what_to_change():
    with pytest.raises(InputError, match="more classes"):
        generate_pattern(PatternParams(rows=12, cols=12, classes=2, restarts=3, backtrack=50))
    with pytest.raises(ValueError, match="unknown shear"):
        PatternParams(shears=("x+",))


def test_texture_has_square_markers_in_hues_90_degrees_apart(pattern):
    import cv2

    tex = pattern_texture(pattern, TextureParams(cell_px=16))
    rgb, cls = tex["rgb"], tex["classes"]
    assert rgb.shape == (320, 320, 3) and cls.shape == (320, 320)
    hsv = cv2.cvtColor((rgb * 255).astype(np.uint8), cv2.COLOR_RGB2HSV_FULL).astype(float)
    hues = [np.median(hsv[..., 0][cls == k]) * 360 / 256 for k in (-1, 0, 1, 2)]
    assert np.allclose(hues, [270, 0, 90, 180], atol=3)
    sat = [np.median(hsv[..., 1][cls == k]) for k in (-1, 0)]
    assert sat[0] < sat[1] - 80  # the base is told apart by saturation
    # one square per cell, of the documented size, centred
    n, side = cv2.connectedComponentsWithStats((cls >= 0).astype(np.uint8))[0] - 1, round(0.55 * 16)
    assert n == 400
    assert (cls[:16, :16] >= 0).sum() == side * side
    assert cls[8, 8] == pattern.grid[0, 0]


# -- RVM -------------------------------------------------------------------------------


def test_rvm_keeps_exactly_the_relevant_bases_shared_by_all_outputs():
    from tasks.markers.rvm import RvmParams, fit_weights

    rng = np.random.default_rng(0)
    n, B = 400, 40
    phi = np.concatenate([rng.normal(size=(n, B - 1)), np.ones((n, 1))], axis=1)
    relevant = [3, 17, 29]
    w = rng.normal(0, 1, (3, 4)) + np.sign(rng.normal(size=(3, 4)))  # 4 outputs, one relevance
    y = phi[:, relevant] @ w + rng.normal(0, 0.05, (n, 4))
    mu, alpha, beta, keep, it = fit_weights(phi, y, RvmParams())
    kept = set(np.flatnonzero(keep[:-1]))
    assert set(relevant) <= kept and len(kept) < (B - 1) // 2  # sparse
    assert np.allclose(mu[relevant], w, atol=0.02)
    # bases the noise lets in (q.q > V s by chance) carry next to nothing
    others = sorted(kept - set(relevant))
    assert np.abs(mu[others]).max(initial=0) < 0.02
    assert 1 / np.sqrt(beta) == pytest.approx(0.05, rel=0.15)  # it estimates the noise too


def test_rvm_regresses_a_smooth_multi_output_function_sparsely():
    from tasks.markers.rvm import RvmParams, predict, train_rvm

    rng = np.random.default_rng(1)
    f = lambda x: np.stack([np.sin(2 * x[:, 0]) * np.cos(x[:, 1]), x[:, 0] * x[:, 1], np.cos(3 * x[:, 1])], axis=1)
    x = rng.uniform(-1.5, 1.5, (400, 2))
    model = train_rvm(x, f(x) + rng.normal(0, 0.02, (400, 3)), RvmParams(basis=100))
    assert model.candidates == 100 and len(model.basis) < 60  # relevance vectors: a sparse subset
    test = rng.uniform(-1.4, 1.4, (300, 2))
    assert np.abs(predict(model, test) - f(test)).mean() < 0.03
    with pytest.raises(InputError, match="U = 3"):
        predict(model, np.zeros((1, 3)))
    with pytest.raises(InputError, match="same n"):
        train_rvm(x, f(x)[:10], RvmParams())


# -- detection ---------------------------------------------------------------------------


def suit_image(pattern, cell=10, pad=30, noise=5.0, seed=0):
    """The pattern texture as a flat suit in front of a grey backdrop, with sensor noise:
    (image uint8, silhouette, per-pixel labels (-2 backdrop, -1 base, k marker), centres)."""
    tex = pattern_texture(pattern, TextureParams(cell_px=cell))
    h, w = tex["classes"].shape
    img = np.full((h + 2 * pad, w + 2 * pad, 3), 0.45, np.float32)
    img[pad : pad + h, pad : pad + w] = tex["rgb"]
    lab = np.full(img.shape[:2], -2, np.int8)
    lab[pad : pad + h, pad : pad + w] = tex["classes"]
    rng = np.random.default_rng(seed)
    img = np.clip(img * 255 + rng.normal(0, noise, img.shape), 0, 255).astype(np.uint8)
    rows, cols = pattern.grid.shape
    cy, cx = np.mgrid[0:rows, 0:cols]
    centres = np.stack([pad + cx * cell + (cell - 1) / 2, pad + cy * cell + (cell - 1) / 2], axis=-1).reshape(-1, 2)
    return img, lab >= -1, lab, centres, pattern.grid.ravel()


def test_detection_finds_every_marker_with_its_class(pattern):
    from scipy.spatial import cKDTree

    from tasks.markers.detect import DetectParams, LearnColourParams, detect_markers, learn_colours

    img, mask, lab, centres, cls = suit_image(pattern)
    colours = learn_colours([img], [lab], LearnColourParams())
    assert np.allclose(colours.mean[1:, 0], [0, 90, 180], atol=4) or abs(colours.mean[1, 0] - 360) < 4
    test, *_ = suit_image(pattern, seed=1)  # new noise
    found = detect_markers(test, mask, colours, DetectParams(marker_frac=6 / 200))
    d, j = cKDTree(centres).query(found.xy)
    hit = (d <= 1.5) & (found.cls == cls[j])
    assert hit.mean() >= 0.98  # precision
    assert len(np.unique(j[hit])) >= 0.98 * len(centres)  # recall
    assert found.height == 200 and np.allclose(found.bbox, [30, 30, 200, 200])
    # outside the silhouette nothing is detected; an empty silhouette gives no markers
    half = mask.copy()
    half[:, 130:] = False
    assert (detect_markers(test, half, colours, DetectParams(marker_frac=6 / 200)).xy[:, 0] < 130).all()
    assert len(detect_markers(test, np.zeros_like(mask), colours, DetectParams()).xy) == 0
    with pytest.raises(InputError, match="mask must be"):
        detect_markers(test, mask[:10], colours, DetectParams())


# -- descriptors -------------------------------------------------------------------------


def markers_of(xy, cls, height):
    from tasks.markers.detect import Markers

    xy = np.asarray(xy, np.float32)
    return Markers(xy, np.asarray(cls, np.int8), np.ones(len(xy), np.float32), float(height),
                   np.array([0, 0, 10, height], np.float32))


def test_feature_context_is_a_normalised_log_polar_histogram_per_class():
    from tasks.markers.descriptors import FeatureContextParams, marker_histograms

    p = FeatureContextParams()
    # B lies right of A at half of R = 0.15 * 100 px, exactly on an angular bin centre
    ang = np.pi / 12  # centre of angular bin 0 (bins are 30° wide starting at 0°)
    b = 7.5 * np.array([np.cos(ang), np.sin(ang)])
    h = marker_histograms(markers_of([[0, 0], b], [0, 1], 100), p).reshape(2, 3, 5, 12)
    assert np.allclose(h.sum(axis=(1, 2, 3)), 1)
    assert h[0, 1].sum() == pytest.approx(1) and h[0, 1, :, 0].sum() == pytest.approx(1)  # class 1, angle bin 0
    assert h[1, 0, :, 6].sum() == pytest.approx(1)  # seen from B, A is opposite (bin 6)
    # radial: log2(0.5 R) sits 3/4 of the way out of [R/16, R] -> continuous bin 3.75 - 0.5
    assert h[0, 1, 3, 0] == pytest.approx(0.75) and h[0, 1, 4, 0] == pytest.approx(0.25)
    # scale invariance: the same layout twice the size, on a silhouette twice as tall
    rng = np.random.default_rng(0)
    xy, cls = rng.uniform(0, 30, (40, 2)), rng.integers(0, 3, 40)
    a = marker_histograms(markers_of(xy, cls, 100), p)
    assert np.allclose(a, marker_histograms(markers_of(2 * xy, cls, 200), p), atol=1e-5)
    # a 30° rotation of the layout shifts every histogram by one angular bin
    t = np.deg2rad(30)
    rot = xy @ np.array([[np.cos(t), np.sin(t)], [-np.sin(t), np.cos(t)]])
    r = marker_histograms(markers_of(rot, cls, 100), p).reshape(40, 3, 5, 12)
    assert np.allclose(np.roll(a.reshape(40, 3, 5, 12), 1, axis=3), r, atol=1e-4)
    # a lone marker has no neighbours: an all-zero row
    assert not marker_histograms(markers_of([[0, 0], [90, 90]], [0, 1], 100), p).any()


def test_codebook_and_soft_vote():
    from tasks.markers.descriptors import CodebookParams, learn_codebook, vote

    rng = np.random.default_rng(0)
    centres = rng.random((8, 6)).astype(np.float32)
    data = [np.repeat(centres, 50, axis=0) + rng.normal(0, 0.01, (400, 6))]
    cb = learn_codebook(data, CodebookParams(size=8, seed=1))
    assert np.allclose(np.sort(cb[:, 0]), np.sort(centres[:, 0]), atol=0.02)
    assert np.array_equal(cb, learn_codebook(data, CodebookParams(size=8, seed=1)))
    v = vote(cb[[2]], cb, 5)
    assert v.sum() == pytest.approx(1) and np.argmax(v) == 2 and (v > 0).sum() == 5
    assert not vote(np.zeros((3, 6), np.float32), cb, 5).any()
    with pytest.raises(InputError, match="at least as many"):
        learn_codebook([centres[:3]], CodebookParams(size=8))


def test_hog_sees_the_silhouette_edges_by_orientation():
    from tasks.markers.descriptors import HogParams, hog_cells

    frame = np.full((60, 60, 3), 200, np.uint8)
    mask = np.zeros((60, 60), bool)
    mask[10:50, 20:40] = True  # a tall box: its left/right edges are vertical
    cells = hog_cells(frame, mask, HogParams(grid=2, bins=36))
    assert cells.shape == (4, 36)
    total = cells.sum(axis=0)
    # masking leaves gradients at the box outline: x-gradients (0° and 180°) and y (90°, 270°)
    assert {int(np.argmax(total[0:18])) // 9, int(np.argmax(total[18:])) // 9} <= {0, 1}
    assert np.allclose(np.linalg.norm(cells, axis=1), 1, atol=1e-5)
    assert hog_cells(frame, np.zeros_like(mask), HogParams()).shape == (0, 36)


def test_pose_descriptor_layouts_thesis_u_304_and_default_u_704(pattern):
    from tasks.markers.descriptors import Codebooks, DescriptorParams
    from tasks.markers.pose import frame_features, pose_descriptor

    rng = np.random.default_rng(0)
    cbs = Codebooks(fc=rng.random((200, 180)).astype(np.float32), hog=rng.random((100, 36)).astype(np.float32))
    img, mask, lab, centres, cls = suit_image(pattern)
    mk = markers_of(centres, cls, 200)
    mk = type(mk)(mk.xy, mk.cls, mk.score, 200.0, np.array([30, 30, 200, 200], np.float32))
    ft = frame_features(img, mask, mk, DescriptorParams())
    thesis = DescriptorParams(hog_bands=1, silhouette=False)
    x = pose_descriptor(ft, cbs, thesis)
    H, W = mask.shape
    assert x.shape == (304,) and x[:200].sum() == pytest.approx(1) and x[200:300].sum() == pytest.approx(1)
    assert np.allclose(x[300:], np.array([30, 30, 200, 200]) / np.array([W, H, W, H]))
    sc = np.full(100, 0.01, np.float32)
    y = pose_descriptor(ft, cbs, DescriptorParams(), silhouette=sc)
    assert y.shape == (704,) and y[:200].sum() == pytest.approx(1)
    bands = y[200:600].reshape(4, 100)
    assert bands.sum() == pytest.approx(1, abs=1e-5) and (bands.sum(axis=1) > 0).sum() >= 2  # HOG split by grid rows
    assert np.array_equal(y[600:604], x[300:]) and np.array_equal(y[604:], sc)
    with pytest.raises(InputError, match="Shape Context"):
        pose_descriptor(ft, cbs, DescriptorParams())
    empty = frame_features(img, mask, markers_of(np.zeros((0, 2)), [], 200), DescriptorParams())
    assert not pose_descriptor(empty, cbs, thesis).any() and not pose_descriptor(empty, cbs, DescriptorParams(), silhouette=sc).any()


# -- the markers stage, end to end on tiny marker-suit sequences ------------------------


def tiny_marker_seqs(tmp_path):
    from flows import sequences

    d = tmp_path / "sequences"
    d.mkdir(exist_ok=True)
    common = "recipe: markers, params: {fps: 4, width: 320, height: 180, spp: 1, truth_keyframes: 3"
    (d / "mtrain.yaml").write_text(
        f"name: mtrain\nsource: {{kind: synthetic, {common}, frames: 14, random_motion: {{every_s: 0.5, seed: 0, yaw_deg: [-30, 30]}}}}}}\n"
        "markers: {}\n")
    (d / "mtest.yaml").write_text(
        f"name: mtest\nsource: {{kind: synthetic, {common}, frames: 5, seed: 1, random_motion: {{every_s: 1.0, seed: 1, yaw_deg: [-20, 20]}}}}}}\n"
        "markers: {train: mtrain}\n")
    return sequences.load("mtrain", d), sequences.load("mtest", d)


@pytest.mark.body
def test_markers_stage_trains_then_regresses_a_test_sequence_reusing_the_training(tmp_path, store):
    from flows.pipeline import augment, evaluate
    from flows.run import Runner

    train, test = tiny_marker_seqs(tmp_path)
    with Runner(store, scheduler="sync") as r:
        ctx, summary = augment(train, store, r, out_dir=tmp_path / "out" / "mtrain")
    o = ctx.outputs["markers"]
    assert o["trained"]["sizes"] == [14]  # fewer frames than the smallest S: all of them
    labels = ctx.read(ctx.outputs["synth"]["labels"][0], np.ndarray)
    assert set(np.unique(labels)) >= {-2, -1, 0, 1, 2}  # the suit is on, with all three marker classes
    x = ctx.read(o["per_frame"]["x"][3], np.ndarray)
    assert x.shape == (704,) and x[:200].sum() == pytest.approx(1, abs=1e-4)
    with Runner(store, scheduler="sync") as r:
        ctx2, _ = augment(test, store, r, out_dir=tmp_path / "out" / "mtest")
        metrics = evaluate(test, store, r, stage="markers")
    ran = set(ctx2.result.ran)
    # the training sequence's nodes were built into the test graph under train/ and all found cached
    assert any(n.startswith("train/markers/rvm/") for n in ctx2.graph.nodes)
    assert not any(n.startswith("train/") for n in ran)
    # the test sequence (seed 1: other noise, room, motion) wears the very suit it was trained on
    keys = ctx2.result.keys
    assert keys["synth/pattern"] == keys["train/synth/pattern"] and keys["synth/room"] != keys["train/synth/room"]
    assert {f"markers/predict/{k}/S14" for k in ("markers", "baseline")} <= ran
    assert metrics["frames"] == 5 and metrics["no_pose_frames"] == 0
    assert 0 < metrics["err_deg"] < 60 and 0 < metrics["baseline_err_deg"] < 60
    out = tmp_path / "out" / "mtest" / "markers"
    assert {"poses.json", "errors.json", "error_per_joint.png", "markers_vs_silhouette.png"} <= {p.name for p in out.iterdir()}


def test_models_from_another_layout_are_refused_by_name():
    from tasks.markers.descriptors import Codebooks, DescriptorParams
    from tasks.markers.pose import FrameFeatures, pose_descriptor

    cbs = Codebooks(fc=np.ones((200, 180), np.float32), hog=np.ones((100, 36), np.float32))
    four_classes = FrameFeatures(fc=np.ones((5, 240), np.float32), hog=np.ones((64, 36), np.float32),
                                 bbox=np.zeros(4, np.float32), valid=True)
    with pytest.raises(InputError, match="240 bins, the codebook 180"):
        pose_descriptor(four_classes, cbs, DescriptorParams())


def test_codebooks_of_another_pattern_are_refused_naming_both():
    from tasks.markers.descriptors import Codebooks, DescriptorParams, fingerprint
    from tasks.markers.pattern import PatternParams, generate_pattern
    from tasks.markers.pose import FrameFeatures, pose_descriptor

    a, b = generate_pattern(PatternParams(seed=0)), generate_pattern(PatternParams(seed=1))
    assert fingerprint(a) == fingerprint(generate_pattern(PatternParams(seed=0))) != fingerprint(b)
    cbs = Codebooks(fc=np.ones((200, 180), np.float32), hog=np.ones((100, 36), np.float32), pattern=fingerprint(a))
    ft = FrameFeatures(fc=np.ones((5, 180), np.float32), hog=np.ones((64, 36), np.float32), bbox=np.zeros(4, np.float32), valid=True)
    assert pose_descriptor(ft, cbs, DescriptorParams(), a, silhouette=np.zeros(100, np.float32)).shape == (704,)
    with pytest.raises(InputError, match=f"pattern {fingerprint(a)}.*pattern {fingerprint(b)}"):
        pose_descriptor(ft, cbs, DescriptorParams(), b)


def test_frames_without_markers_are_flagged_and_interpolated():
    from tasks.markers.pose import PredictParams, predict_poses
    from tasks.markers.rvm import RvmParams, train_rvm

    rng = np.random.default_rng(0)
    x = rng.random((40, 6))
    model = train_rvm(x, np.stack([x[:, 0], 2 * x[:, 1]], axis=1), RvmParams(basis=20))
    xs = [x[0], np.zeros(6), x[2]]
    p = predict_poses(model, xs, PredictParams(smooth_frames=0))
    assert p.valid.tolist() == [True, False, True]
    assert np.allclose(p.y[1], (p.y[0] + p.y[2]) / 2)  # no silent zero pose: filled from its neighbours


def test_limb_difference_interval_separates_a_real_gain_from_noise():
    from flows.stages.markers import limb_difference_interval
    from tasks.body.joints import MAJOR_JOINTS
    from tasks.markers.pose import LIMBS

    rng = np.random.default_rng(0)
    n, J = 300, len(MAJOR_JOINTS)
    base = 5 + rng.normal(0, 1, (n, J))
    mk = base + rng.normal(0, 1, (n, J))  # no difference on average
    k = MAJOR_JOINTS.index(LIMBS[0])
    mk[:, k] -= 2.0  # a clear gain on the first limb
    lo, hi = limb_difference_interval(mk, base, block=25)
    assert lo.shape == hi.shape == (len(LIMBS),) and (lo <= hi).all()
    assert -2.5 < lo[0] and hi[0] < -1.5
    assert ((lo[1:] < 0) & (hi[1:] > 0)).mean() >= 0.7  # mostly undecided where nothing differs
    again = limb_difference_interval(mk, base, block=25)
    assert np.array_equal(again[0], lo)  # seeded


def test_rvm_rank_one_updates_match_a_fresh_posterior():
    from tasks.markers.rvm import _Model

    rng = np.random.default_rng(0)
    n, B, V = 200, 30, 3
    phi = np.concatenate([rng.normal(size=(n, B - 1)), np.ones((n, 1))], axis=1)
    G, pty = phi.T @ phi, phi.T @ rng.normal(size=(n, V))
    alpha = np.full(B, np.inf)
    alpha[[3, 7, B - 1]] = [2.0, 0.5, 1.0]
    st = _Model(G, pty, alpha, 2.0)
    for op, i, a in (("add", 5, 0.7), ("re", 3, 4.0), ("del", 7, None), ("add", 0, 0.3), ("re", 0, 0.05)):
        {"add": lambda: st.add(i, a), "re": lambda: st.reestimate(i, a), "del": lambda: st.delete(i)}[op]()
        ref = _Model(G, pty, st.alpha.copy(), st.beta)
        assert list(st.k) == list(ref.k), op
        for got, want in ((st.sigma, ref.sigma), (st.mu, ref.mu), (st.S, ref.S), (st.Q, ref.Q)):
            assert np.allclose(got, want, rtol=1e-9, atol=1e-9), op
