"""Image-space alignment: flow, trajectories, the domain-transform fill, the silhouette warp,
the combined warp field, keyframes, and the composite."""

from __future__ import annotations

import numpy as np
import pytest

from schemas.edits import ContourPair
from schemas.errors import InputError


def _texture(h: int, w: int, seed: int = 0) -> np.ndarray:
    import cv2

    rng = np.random.default_rng(seed)
    noise = rng.random((h // 4, w // 4, 3)).astype(np.float32)
    return (cv2.resize(noise, (w, h), interpolation=cv2.INTER_CUBIC).clip(0, 1) * 255).astype(np.uint8)


def _disc(h: int, w: int, c: tuple[float, float], r: float) -> np.ndarray:
    ys, xs = np.mgrid[0:h, 0:w]
    return (xs + 0.5 - c[0]) ** 2 + (ys + 0.5 - c[1]) ** 2 <= r * r


def _layer(alpha: np.ndarray, frame: int = 0, body: np.ndarray | None = None):
    """A hand-made garment layer over the whole frame: grey garment of coverage `alpha`."""
    from tasks.cloth.render import GarmentLayer

    h, w = alpha.shape
    a = alpha.astype(np.float32)
    lin = np.stack([a * 0.2, a * 0.2, a * 0.6, a], axis=-1).astype(np.float16)
    srgb = np.zeros((h, w, 4), np.uint8)
    depth = np.where(a > 0, 2.0, np.inf).astype(np.float32)
    bd = np.where(body, 2.05, np.inf).astype(np.float32) if body is not None else np.full((h, w), np.inf, np.float32)
    return GarmentLayer(box=(0, 0, w, h), height=h, width=w, linear=lin, srgb=srgb, depth=depth, motion=np.zeros((h, w, 2), np.float32),
                        body_depth=bd, body_part=np.where(np.isfinite(bd), 3, -1).astype(np.int8),
                        body_shade=np.ones((h, w), np.float16), frame=frame)


# --------------------------------------------------------------------------------------
# the domain-transform filter
def test_domain_transform_smooths_inside_regions_and_keeps_edges():
    from tasks.warp.dtfilter import domain_transform

    guide = np.zeros((40, 80))
    guide[:, 40:] = 1.0
    step = np.where(np.arange(80) < 40, 0.0, 1.0)[None].repeat(40, 0)
    noisy = step + np.random.default_rng(0).normal(0, 0.1, step.shape)
    out = domain_transform(noisy, guide, sigma_s=10, sigma_r=0.1)
    assert np.abs(out - step).std() < 0.3 * np.abs(noisy - step).std()  # the noise is smoothed away ...
    assert out[:, 38].mean() < 0.05 and out[:, 41].mean() > 0.95  # ... the edge is not
    # on a flat guide it is a low-pass of about sigma_s: an impulse spreads to a std of ~sigma_s
    imp = np.zeros((1, 201))
    imp[0, 100] = 1.0
    r = domain_transform(imp, np.zeros((1, 201)), sigma_s=8, sigma_r=1.0)[0]
    x = np.arange(201) - 100
    assert abs(r.sum() - 1.0) < 0.02 and 6 < np.sqrt((r * x * x).sum() / r.sum()) < 10


def test_fill_holes_spreads_known_values_within_their_regions():
    from tasks.warp.dtfilter import fill_holes

    guide = np.zeros((60, 60))
    guide[:, 30:] = 1.0
    vals = np.zeros((60, 60, 2))
    vals[:, :30] = (3.0, -1.0)
    vals[:, 30:] = (-2.0, 5.0)
    known = np.zeros((60, 60), bool)
    known[::9, ::9] = True
    filled, conf = fill_holes(vals, known, guide, sigma_s=20, sigma_r=0.1)
    assert np.abs(filled - vals).max() < 0.05  # every hole gets its own side's value
    assert conf.shape == (60, 60) and (conf > 0).all()
    with pytest.raises(InputError, match="known mask is"):
        fill_holes(vals, known[:10], guide, 20, 0.1)


# --------------------------------------------------------------------------------------
# flow and tracks
def _shifted_pair(shift=(3, -2)):
    import cv2

    tex = _texture(120, 160)
    M = np.float32([[1, 0, shift[0]], [0, 1, shift[1]]])
    moved = cv2.warpAffine(tex, M, (160, 120), borderMode=cv2.BORDER_REFLECT)
    mask = np.zeros((120, 160), bool)
    mask[20:100, 30:130] = True
    return tex, moved, mask


def test_dis_flow_recovers_a_shift_both_ways():
    from tasks.warp.flow import FlowParams, pair_flow, sample

    a, b, mask = _shifted_pair((3, -2))
    fp = pair_flow(a, b, mask, mask, FlowParams(frame=1, previous=0, pad=8))
    assert fp.frame == 1 and fp.previous == 0 and fp.box == (22, 12, 138, 108)
    pts = np.array([[60.0, 50.0], [100.0, 70.0], [80.5, 40.5]])
    fw, inside = sample(fp.forward, fp.box, pts)
    bw, _ = sample(fp.backward, fp.box, pts + (3, -2))
    assert inside.all() and np.allclose(fw, (3, -2), atol=0.3) and np.allclose(bw, (-3, 2), atol=0.3)
    with pytest.raises(InputError, match="differ in size"):
        pair_flow(a, b[:100], mask, mask, FlowParams(frame=1, previous=0))


def test_tracks_follow_the_video_and_die_where_it_cannot_be_followed():
    from tasks.warp.flow import FlowParams, pair_flow
    from tasks.warp.track import TrackParams, Tracks, advance_tracks

    a, b, mask = _shifted_pair((3, -2))
    fp = pair_flow(a, b, mask, mask, FlowParams(frame=1, previous=0, pad=8))
    pts = np.array([[60.5, 50.5], [100.5, 70.5], [128.5, 50.5]], np.float32)  # the last one steps off the actor
    tr = Tracks(key=0, frame=0, origin=pts, position=pts.copy(), alive=np.ones(3, bool))
    out = advance_tracks(tr, fp, mask, TrackParams(frame=1, direction="forward", mask_margin=0))
    assert out.frame == 1 and out.alive.tolist() == [True, True, False]
    assert np.allclose(out.position[:2], pts[:2] + (3, -2), atol=0.3)
    back = advance_tracks(out, fp, mask, TrackParams(frame=0, direction="backward", mask_margin=0))
    assert np.allclose(back.position[:2], pts[:2], atol=0.4) and not back.alive[2]
    with pytest.raises(InputError, match="tracks are at frame 1"):
        advance_tracks(out, fp, mask, TrackParams(frame=1, direction="forward"))


# --------------------------------------------------------------------------------------
# the silhouette warp
def test_automatic_contour_matches_move_the_garment_or_the_body_outline_onto_the_actor():
    from tasks.warp.field import apply_warp, misalignment
    from tasks.warp.silhouette import SilhouetteParams, auto_matches, rbf_field

    h, w = 100, 120
    body = _disc(h, w, (60, 50), 20)  # the fitted body is 5 px too thin ...
    garment = _disc(h, w, (60, 50), 22)  # ... the garment stands 2 px off it ...
    actor = _disc(h, w, (60, 50), 25)  # ... and the actor is wider
    params = SilhouetteParams(source="body")
    p, q = auto_matches(garment, garment | body, body, actor, params)
    assert len(p) > 20 and np.allclose(np.linalg.norm(q - p, axis=1), 5.0, atol=1.5)  # radially outwards by the misfit
    field = rbf_field(p, q, (h, w), params)
    warped = apply_warp(garment.astype(np.float32), field) > 0.5
    ys, xs = np.nonzero(warped)
    r = np.sqrt((xs + 0.5 - 60) ** 2 + (ys + 0.5 - 50) ** 2)
    assert abs(r.max() - 27.0) < 1.5  # the garment keeps its 2 px of ease over the corrected body
    assert misalignment(warped, warped, actor)[0] > 0  # (so it stands out of the actor's outline)
    # the garment's own outline pulled onto the actor's instead
    pg, qg = auto_matches(garment, garment | body, body, actor, params.model_copy(update={"source": "garment"}))
    assert np.allclose(np.linalg.norm(qg - pg, axis=1), 3.0, atol=1.5)
    warped_g = apply_warp(garment.astype(np.float32), rbf_field(pg, qg, (h, w), params)) > 0.5
    assert misalignment(warped_g, warped_g, actor)[1] < 0.4 * misalignment(garment, garment, actor)[1]
    # ... or kept 2 px outside it
    pk, qk = auto_matches(garment, garment | body, body, actor, params.model_copy(update={"source": "garment", "stand_off": 2.0}))
    assert np.allclose(np.linalg.norm(qk - pk, axis=1), 5.0, atol=1.5)
    # a body on the actor's outline: nothing moves
    p0, q0 = auto_matches(garment, garment, actor, actor, params)
    assert np.abs(rbf_field(p0, q0, (h, w), params)).max() < 0.05


def test_user_segments_interpolate_snap_and_name_bad_points():
    from tasks.warp.silhouette import SilhouetteParams, interpolate_segments, segment_matches

    pairs = [ContourPair(frame=10, garment=((10, 10), (10, 50)), actor=((5, 10), (5, 50))),
             ContourPair(frame=20, garment=((30, 10), (30, 50)), actor=((25, 10), (25, 50)))]
    segs = interpolate_segments(pairs, 15)
    assert len(segs) == 1 and np.allclose(segs[0].garment, ((20, 10), (20, 50))) and np.allclose(segs[0].actor, ((15, 10), (15, 50)))
    assert interpolate_segments(pairs, 25) == [] and len(interpolate_segments(pairs, 10)) == 1
    # a square garment 20..60, an actor square 15..65: the left sides match, 5 px apart
    garment = np.zeros((80, 80), bool)
    garment[20:60, 20:60] = True
    actor = np.zeros((80, 80), bool)
    actor[15:65, 15:65] = True
    from tasks.warp.silhouette import Segment

    seg = Segment(name="0", garment=((21, 25), (21, 55)), actor=((16, 25), (16, 55)))
    p, q = segment_matches([seg], garment, actor, 3, SilhouetteParams())
    assert len(p) >= 5 and np.allclose(q[:, 0] - p[:, 0], -5, atol=1.01) and np.allclose(q[:, 1], p[:, 1], atol=1.5)
    off = Segment(name="0", garment=((21, 25), (21, 55)), actor=((70, 5), (16, 55)), source="contour segment 0 (keyframe 3)")
    with pytest.raises(InputError, match=r"frame 3, contour segment 0 \(keyframe 3\): actor start point .* off every contour"):
        segment_matches([off], garment, actor, 3, SilhouetteParams(snap=4))


# --------------------------------------------------------------------------------------
# the warp field
def _patch_scene():
    from tests.test_cloth import _scene
    from tasks.cloth.render import GarmentRenderParams, render_garment
    from types import SimpleNamespace

    g, rig, cam, lights, state = _scene()
    lay = render_garment(state(g.vertices), g, SimpleNamespace(vertices=rig.vertices), rig, lights, cam, GarmentRenderParams(frame=1))
    return g, rig, cam, state(g.vertices), lay


def test_motion_correction_moves_the_garment_with_the_actor():
    """The actor moved 4 px right of where the body model carries the garment: the warp
    moves the garment 4 px right (sign and placement of D = T_I - T_B)."""
    import dataclasses

    from tasks.warp.field import WarpParams, warp_field
    from tasks.warp.track import AnchorParams, SeedParams, anchor_tracks, seed_tracks

    g, rig, cam, st, lay = _patch_scene()
    H, W = lay.height, lay.width
    alpha = lay.full("linear")[..., 3].astype(np.float32)
    mask = np.isfinite(lay.full("body_depth", np.inf)) | (alpha > 0)
    seeds = seed_tracks(mask, SeedParams(frame=1, spacing=2))
    # every seed on the actor, on the frame-aligned grid
    assert len(seeds.origin) == mask[::2, ::2].sum() and (np.mod(seeds.origin - 0.5, 2) == 0).all()
    anchors = anchor_tracks(seeds, lay, st, g, cam, AnchorParams(frame=1))
    on = anchors.prim >= 0
    ix, iy = np.floor(seeds.origin[:, 0]).astype(int), np.floor(seeds.origin[:, 1]).astype(int)
    assert on.sum() > 50 and (alpha[iy[on], ix[on]] >= 0.5).all()  # anchored only where the garment shows
    assert np.allclose(anchors.bary[on].sum(1), 1, atol=1e-5) and (anchors.bary[~on] == 0).all()
    moved = dataclasses.replace(seeds, position=seeds.position + np.float32([4.0, 0.0]))
    frame = np.full((H, W, 3), 128, np.uint8)
    wf = warp_field(lay, st, g, cam, frame, mask, mask, WarpParams(frame=1, silhouette=False), before=moved, before_anchors=anchors)
    assert 0.9 * on.sum() <= wf.tracks <= on.sum() and wf.keys == (0 + 1,)
    x0, y0, x1, y1 = wf.box
    from tasks.warp.field import _crop, apply_warp

    a = _crop(lay, "linear", wf.box)[..., 3].astype(np.float32)
    b = apply_warp(a, wf.field)
    xs = np.arange(x1 - x0)[None]
    shift = (b * xs).sum() / b.sum() - (a * xs).sum() / a.sum()
    assert abs(shift - 4.0) < 0.3 and abs(b.sum() - a.sum()) < 0.05 * a.sum()
    # no displacement at the keyframe itself: the field is zero
    still = warp_field(lay, st, g, cam, frame, mask, mask, WarpParams(frame=1, silhouette=False), before=seeds, before_anchors=anchors)
    assert np.abs(still.field).max() < 1e-3
    with pytest.raises(InputError, match="got 'before' tracks at frame 1"):
        warp_field(dataclasses.replace(lay, frame=2), dataclasses.replace(st, frame=2), g, cam, frame, mask, mask,
                   WarpParams(frame=2), before=seeds, before_anchors=anchors)
    with pytest.raises(InputError, match="need their keyframe's anchors, got none"):
        warp_field(lay, st, g, cam, frame, mask, mask, WarpParams(frame=1), before=seeds)
    with pytest.raises(InputError, match="the tracks of keyframe 1 at frame 2"):
        anchor_tracks(dataclasses.replace(seeds, frame=2), lay, st, g, cam, AnchorParams(frame=1))
    with pytest.raises(InputError, match="must be \\(H, W\\) bool"):
        seed_tracks(mask.astype(np.uint8), SeedParams(frame=1))


def test_silhouette_warp_in_the_field_and_the_composite():
    from tasks.composite.composite import CompositeParams, composite
    from tasks.warp.field import WarpParams, warp_field

    h, w = 100, 120
    garment = _disc(h, w, (60, 50), 22)
    body = _disc(h, w, (60, 50), 21)
    actor = _disc(h, w, (60, 50), 26)
    lay = _layer(garment.astype(np.float32))
    frame = _texture(h, w)
    from tasks.cloth.sim import ClothState

    none = np.zeros((0, 3), np.float32)
    st = ClothState(none, none, 0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, "")  # no tracks: nothing of it is read
    wf = warp_field(lay, st, None, None, frame, actor, body, WarpParams(frame=0))
    assert wf.tracks == 0 and wf.contour_points > 10 and wf.user_points == 0
    assert wf.outside_before == 0.0 and wf.boundary_after < 0.4 * wf.boundary_before
    c = composite(frame, lay, actor, CompositeParams(frame=0), warp=wf)
    before = composite(frame, lay, actor, CompositeParams(frame=0))
    assert c.coverage_px > before.coverage_px and c.uncovered_frac < 0.5 * before.uncovered_frac
    far = ~_disc(h, w, (60, 50), 40)
    assert (c.rgb[far] == frame[far]).all()  # nothing changes away from the garment
    core = _disc(h, w, (60, 50), 18)
    from tasks.render.color import linear_to_srgb8

    assert np.abs(c.rgb[core].astype(int) - linear_to_srgb8(np.array([0.2, 0.2, 0.6]))).max() <= 1  # opaque: the garment's colour
    assert c.garment.shape[2] == 4 and c.garment[..., 3].max() == 255


# --------------------------------------------------------------------------------------
# keyframes
def test_keyframes_come_from_edits_or_where_the_body_fits_best():
    from tasks.warp.keys import AgreementParams, KeyframeParams, choose_keyframes, silhouette_agreement

    a = _disc(40, 40, (20, 20), 10)
    assert silhouette_agreement(a, a, AgreementParams(frame=0)) == 1.0
    assert silhouette_agreement(a, _disc(40, 40, (24, 20), 10), AgreementParams(frame=0)) < 0.8
    frames = tuple(range(60))
    scores = [0.9] * 60
    scores[7], scores[44] = 0.97, 0.99
    got = choose_keyframes(scores, KeyframeParams(frames=frames, every=30))
    assert got.frames == (7, 44) and got.automatic
    flat = choose_keyframes([0.9] * 60, KeyframeParams(frames=frames, every=30))
    assert flat.frames == (14, 44)  # ties: the middle of each window
    assert choose_keyframes([], KeyframeParams(frames=frames, user=(50, 3))).frames == (3, 50)
    with pytest.raises(InputError, match=r"fit keyframe\(s\) \[70\]: not frames"):
        choose_keyframes([], KeyframeParams(frames=frames, user=(70,)))


def test_the_silhouette_warp_is_averaged_over_neighbouring_frames():
    from tasks.warp.field import SmoothParams, WarpField, smooth_warp

    h, w = 60, 80
    lay = _layer(_disc(h, w, (40, 30), 15).astype(np.float32), frame=5)

    def wf(frame: int, dx: float, box=(0, 0, w, h)) -> WarpField:
        bw, bh = box[2] - box[0], box[3] - box[1]
        sil = np.zeros((bh, bw, 2), np.float16)
        sil[..., 0] = dx
        return WarpField(box=box, field=sil.astype(np.float32), motion=np.zeros((bh, bw, 2), np.float16), silhouette=sil,
                         frame=frame, keys=(), tracks=0, contour_points=0, user_points=0, outside_before=0.0, outside_motion=0.0,
                         outside_after=0.0, boundary_before=0.0, boundary_motion=0.0, boundary_after=0.0)

    mask = _disc(h, w, (40, 30), 15)
    out = smooth_warp([wf(4, 1.0), wf(5, 3.0), wf(6, 5.0, box=(10, 0, w, h))], lay, mask, SmoothParams(frame=5, sigma=1.0))
    k = np.exp(-0.5)
    assert np.allclose(out.field[:, 20:, 0], (k * 1 + 3 + k * 5) / (1 + 2 * k), atol=0.01)  # where all three reach
    assert np.allclose(out.field[:, :10, 0], (k * 1 + 3) / (1 + 2 * k), atol=0.01)  # the third's box does not
    assert out.outside_before == 0.0 and out.outside_after > 0  # re-measured on the smoothed field
    # a motion correction that put more of the garment outside the actor in two of the three frames fades
    import dataclasses

    push = [dataclasses.replace(wf(f, 0.0), motion=np.full((h, w, 2), 2.0, np.float16), outside_motion=0.2 if f != 5 else 0.0)
            for f in (4, 5, 6)]
    gated = smooth_warp(push, lay, mask, SmoothParams(frame=5, sigma=1.0))
    assert np.allclose(gated.field, 2.0 * 1 / (1 + 2 * k), atol=0.01)
    assert np.allclose(smooth_warp(push, lay, mask, SmoothParams(frame=5, gate=False)).field, 2.0)
    with pytest.raises(InputError, match="got the warps of frames"):
        smooth_warp([wf(4, 1.0)], lay, mask, SmoothParams(frame=5))
