"""Albedo and lights (thesis ch. 5) on small scenes built here: a two-coloured sphere turning
under known point lights, rendered by our renderer, then sampled, clustered and relit."""

from __future__ import annotations

import numpy as np
import pytest

from schemas.errors import InputError
from tasks.camera import Camera
from tasks.light.albedo import AlbedoParams, RefineParams, estimate_albedo, grow_labels, refine_albedo
from tasks.light.illum import (
    LightParams,
    Lights,
    dominant_direction,
    estimate_lights,
    golden_hemisphere,
    light_system,
    light_transport,
    solve_frame_lights,
)
from tasks.light.relight import RelightParams, relight_frame, true_dominant
from tasks.light.smooth import SmoothParams, merge_lights, smooth_lights
from tasks.light.sample import ColorSamples, MeshTopology, PosedSurface, SampleParams, sample_colors
from tasks.metrics import hsv_errors, light_direction_error_deg
from tasks.render.color import linear_to_srgb
from tasks.render.embree import Mesh, PointLight, RenderParams, View, render

W, H = 200, 150
RED, BLUE = (0.60, 0.12, 0.08), (0.08, 0.25, 0.60)


def _camera(frames: int) -> Camera:
    from tasks.synth.recipes import look_at

    R, t = look_at(np.array([0.0, -3.0, 1.0]), np.array([0.0, 0.0, 1.0]))
    f = (W / 2) / np.tan(np.radians(20))
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
    return Camera(K=np.repeat(K[None], frames, 0), R=np.repeat(R[None], frames, 0), t=np.repeat(t[None], frames, 0), width=W, height=H)


LIGHTS = [PointLight(np.array([-2.0, -2.2, 2.4]), np.array([22.0, 20.0, 18.0])),
          PointLight(np.array([2.2, -1.2, 0.8]), np.array([2.0, 2.5, 3.5]))]
AMBIENT = 0.05


class Scene:
    """A sphere of radius 0.3 m at (0, 0, 1), red on one half and blue on the other, turning
    a full circle about the vertical over `frames` frames."""

    def __init__(self, frames: int = 8, lights: list[PointLight] = LIGHTS, band: tuple[float, float, float] | None = None):
        import trimesh

        sph = trimesh.creation.icosphere(subdivisions=3, radius=0.3)
        self.faces = sph.faces.astype(np.int32)
        self.albedo = np.where((sph.vertices[:, 0] > 0)[:, None], RED, BLUE).astype(np.float32)
        if band is not None:  # a third material along the meridians between the two halves
            self.albedo[np.abs(sph.vertices[:, 0]) < 0.07] = band
        self.camera = _camera(frames)
        self.frames, self.masks, self.bodies = [], [], []
        for i in range(frames):
            a = 2 * np.pi * i / frames
            Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])
            v = (sph.vertices @ Rz.T + [0, 0, 1.0]).astype(np.float32)
            n = (sph.vertex_normals @ Rz.T).astype(np.float32)
            view = View(self.camera.K[i], self.camera.R[i], self.camera.t[i], W, H)
            res = render([Mesh(v, self.faces, normals=n, albedo=self.albedo)], lights, view,
                         RenderParams(spp=4, ambient=(AMBIENT,) * 3, seed=i))
            self.frames.append(res.rgb)
            self.masks.append(res.alpha >= 0.5)
            self.bodies.append(PosedSurface(v, n))
        self.topology = MeshTopology(self.faces)

    def samples(self, i: int, keypoints=None, parts=None, **kw) -> ColorSamples:
        return sample_colors(self.frames[i], self.masks[i], self.bodies[i], self.topology, self.camera, SampleParams(frame=i, **kw),
                             keypoints=keypoints, parts=parts)


@pytest.fixture(scope="module")
def scene() -> Scene:
    return Scene()


@pytest.fixture(scope="module")
def samples(scene) -> list[ColorSamples]:
    return [scene.samples(i) for i in range(len(scene.frames))]


def test_golden_hemisphere_covers_the_cap_evenly():
    pole = np.array([0.3, -1.0, 0.2])
    d = golden_hemisphere(400, pole)
    assert d.shape == (400, 3) and np.allclose(np.linalg.norm(d, axis=1), 1)
    cos = d @ (pole / np.linalg.norm(pole))
    assert cos.min() >= -1e-9 and cos.max() > 0.99  # the hemisphere about the pole, up to the rim
    near = np.sort(np.linalg.norm(d[:, None] - d[None], axis=2), axis=1)[:, 1]
    assert near.max() < 2.0 * near.mean() and near.min() > 0.5 * near.mean()  # equidistant: no clumps, no holes
    cap = golden_hemisphere(100, pole, cap_deg=30)
    assert (cap @ (pole / np.linalg.norm(pole)) >= np.cos(np.radians(30)) - 1e-9).all()


def test_samples_are_the_visible_front_and_match_the_render(scene, samples):
    s = samples[0]
    cam_dir = -scene.camera.R[0].T @ scene.camera.t[0] - scene.bodies[0].vertices
    facing = np.einsum("ij,ij->i", scene.bodies[0].normals, cam_dir) > 0
    assert s.valid.any() and not s.valid[~facing].any()  # no vertex of the far side
    assert (s.cos_view[s.valid] > np.sin(np.radians(10))).all()  # alpha_min: no grazing samples
    assert 0.3 < s.valid.mean() < 0.5
    # the sampled colour is albedo times the shading the renderer gave it (compare red channel of red vertices)
    from tasks.light.illum import light_transport

    idx = np.nonzero(s.valid)[0]
    b = scene.bodies[0]
    shade = light_transport(b.vertices[idx], b.normals[idx], np.stack([li.position for li in LIGHTS]).astype(np.float32), None)
    pred = scene.albedo[idx] * (shade @ np.stack([li.intensity for li in LIGHTS]) + AMBIENT * s.ao[idx, None])
    ratio = s.rgb[idx].sum(1) / pred.sum(1)
    assert abs(np.median(ratio) - 1) < 0.03
    assert 0 < s.ao.min() and s.ao.max() <= 1


def test_samples_respect_the_mask_and_occlusion(scene):
    half = scene.masks[0].copy()
    half[:, : W // 2] = False  # the actor's mask covers only the right half of the image
    s = sample_colors(scene.frames[0], half, scene.bodies[0], scene.topology, scene.camera, SampleParams(frame=0))
    uv, _ = scene.camera.project(scene.bodies[0].vertices, 0)
    assert s.valid.any() and (uv[s.valid, 0] > W // 2 - 1).all()
    # a second sphere in front of the first hides its middle from the camera
    import trimesh

    ball = trimesh.creation.icosphere(subdivisions=2, radius=0.12)
    v = np.concatenate([scene.bodies[0].vertices, (ball.vertices + [0, -0.6, 1.0]).astype(np.float32)])
    n = np.concatenate([scene.bodies[0].normals, ball.vertex_normals.astype(np.float32)])
    f = np.concatenate([scene.faces, ball.faces + len(scene.bodies[0].vertices)]).astype(np.int32)
    both = sample_colors(scene.frames[0], np.ones((H, W), bool), PosedSurface(v, n), MeshTopology(f), scene.camera,
                         SampleParams(frame=0, inside_mask=False))
    centre_front = np.argmin(np.linalg.norm(scene.bodies[0].vertices - [0, -0.3, 1.0], axis=1))
    assert not both.valid[centre_front] and s.valid.sum() > 0


def test_a_hand_held_far_from_the_detected_one_is_not_sampled(scene, samples):
    from tasks.body.joints import MAJOR_JOINTS
    from tasks.body.keypoints import LANDMARKS, Keypoints
    from tasks.light.sample import BodyParts

    i, b = 1, scene.bodies[1]
    hand = b.vertices[:, 1] < -0.15  # the sphere's front cap plays the right hand
    parts = BodyParts(np.where(hand, MAJOR_JOINTS.index("wrist.R"), 0).astype(np.int8))
    centre = scene.camera.project(b.vertices[hand].astype(np.float64).mean(0, keepdims=True), i)[0][0]
    mark = {n: k for k, n in enumerate(LANDMARKS)}

    def seen_at(uv, vis=1.0):
        pts = np.zeros((len(LANDMARKS), 2), np.float32)
        v = np.zeros(len(LANDMARKS), np.float32)
        for name in ("right_index", "right_pinky"):
            pts[mark[name]], v[mark[name]] = uv, vis
        return Keypoints(uv=pts, visibility=v, world=np.zeros((len(LANDMARKS), 3), np.float32), found=True, frame=i, width=W, height=H)

    base = samples[i]
    assert (base.valid & hand).sum() > 20
    # the tolerance, 30 px at 1080p, is 4.2 px in these 150-px-high frames
    near = scene.samples(i, keypoints=seen_at(centre + [3.0, -2.0]), parts=parts, hand_px=30.0)
    assert np.array_equal(near.valid, base.valid) and np.array_equal(near.rgb, base.rgb)  # where the detector sees it: kept
    far = scene.samples(i, keypoints=seen_at(centre + [40.0, 0.0]), parts=parts, hand_px=30.0)
    assert not (far.valid & hand).any() and np.array_equal(far.valid[~hand], base.valid[~hand])
    unseen = scene.samples(i, keypoints=seen_at(centre + [40.0, 0.0], vis=0.2), parts=parts, hand_px=30.0)
    assert np.array_equal(unseen.valid, base.valid)  # a hand the detector does not see is kept
    off = scene.samples(i, keypoints=seen_at(centre + [40.0, 0.0]), parts=parts)  # the default: off
    assert np.array_equal(off.valid, base.valid)
    with pytest.raises(InputError, match="both the landmarks and the body parts, got only the landmarks"):
        scene.samples(i, keypoints=seen_at(centre))


def test_bad_inputs_are_named(scene):
    with pytest.raises(InputError, match="uint8"):
        sample_colors(scene.frames[0].astype(np.float32), scene.masks[0], scene.bodies[0], scene.topology, scene.camera, SampleParams(frame=0))
    with pytest.raises(InputError, match="mask must be"):
        sample_colors(scene.frames[0], scene.masks[0][:10], scene.bodies[0], scene.topology, scene.camera, SampleParams(frame=0))
    with pytest.raises(InputError, match="faces must be"):
        sample_colors(scene.frames[0], scene.masks[0], scene.bodies[0], MeshTopology(scene.faces + 10_000), scene.camera, SampleParams(frame=0))


def _albedo_errors(albedo, truth):
    est = np.clip(albedo.rgb / max(1.0, float(albedo.rgb.max())), 0, 1)
    return hsv_errors(linear_to_srgb(est), linear_to_srgb(truth))


def test_statistical_albedo_recovers_the_two_materials(scene, samples):
    a = estimate_albedo(samples, scene.topology, scene.bodies[0], AlbedoParams())
    e = _albedo_errors(a, scene.albedo)
    assert e["hue_err"] < 0.02 and e["sat_err"] < 0.08, e
    assert a.seen.mean() > 0.8  # the sphere turned: most of it was seen
    assert len(a.centres) <= 20 * 3
    again = estimate_albedo(samples, scene.topology, scene.bodies[0], AlbedoParams())
    assert np.array_equal(a.rgb, again.rgb) and np.array_equal(a.label, again.label)  # seeded: identical bytes


#: a warm light on the left, a cool one on the right: the sphere's sides take on their colours
COLOURED = [PointLight(np.array([-2.4, -1.6, 1.8]), np.array([30.0, 16.0, 6.0])),
            PointLight(np.array([2.4, -1.6, 1.4]), np.array([5.0, 12.0, 26.0]))]


@pytest.fixture(scope="module")
def coloured() -> Scene:
    return Scene(frames=8, lights=COLOURED)


def test_alternating_least_squares_separates_the_albedo_from_coloured_light(coloured):
    sc = coloured
    samples = [sc.samples(i) for i in range(len(sc.frames))]
    a0 = estimate_albedo(samples, sc.topology, sc.bodies[0], AlbedoParams())
    rounds, residuals = _rounds(sc, samples, 8, trace=True, white="albedo")
    a = rounds[-1]
    e0, e = _albedo_errors(a0, sc.albedo), _albedo_errors(a, sc.albedo)
    # the rounds lower the squared error the frames are explained with (over-relaxed steps and the light
    # pruning let it rise a little in a round, not more)
    assert residuals[-1] < 0.15 * residuals[0] and all(b < 1.05 * r for r, b in zip(residuals, residuals[1:])), residuals
    assert e["val_err_scaled"] < 0.75 * e0["val_err_scaled"], (e0, e)
    # the gauge: the statistical albedo's colour balance and brightness are kept
    seen = a.seen
    assert np.allclose(np.median(a.rgb[seen] / a0.rgb[seen], axis=0), 1.0, atol=2e-3)
    # what is left once the white balance is set right (the one thing the frames cannot fix)
    from tasks.metrics import white_balanced

    wb = hsv_errors(linear_to_srgb(np.clip(white_balanced(a.rgb, sc.albedo), 0, 1)), linear_to_srgb(sc.albedo))
    wb0 = hsv_errors(linear_to_srgb(np.clip(white_balanced(a0.rgb, sc.albedo), 0, 1)), linear_to_srgb(sc.albedo))
    assert wb["hue_err"] < 0.5 * wb0["hue_err"] and wb["sat_err"] < 0.7 * wb0["sat_err"], (wb0, wb)


#: a warm key and a cool fill from either side whose sum is white
WHITE_SUM = [PointLight(np.array([-2.4, -1.6, 1.6]), np.array([30.0, 16.0, 6.0])),
             PointLight(np.array([2.4, -1.6, 1.6]), np.array([6.0, 20.0, 30.0]))]


def test_the_white_light_gauge_sets_the_colour_balance_the_frames_cannot(coloured):
    from tasks.light.illum import LightParams, light_system, solve_frame_lights

    balance = {}
    for name, sc in (("white", Scene(frames=8, lights=WHITE_SUM)), ("coloured", coloured)):
        samples = [sc.samples(i) for i in range(len(sc.frames))]
        systems = [light_system(s, b, sc.topology, sc.camera, LightParams(frame=s.frame)) for s, b in zip(samples, sc.bodies)]
        for white in ("light", "albedo"):
            albedos = _rounds(sc, samples, 8, trace=True, white=white)[0]
            a, a0 = albedos[-1], albedos[0]
            k = np.median(sc.albedo[a.seen] / a.rgb[a.seen], axis=0)
            balance[name, white] = k / k.mean()  # the truth's per-channel scale against the estimate's
            # the brightness is the statistical albedo's either way
            assert np.exp(np.log(np.median(a.rgb[a.seen] / a0.rgb[a.seen], axis=0)).mean()) == pytest.approx(1.0, abs=2e-3)
            if white == "light":  # the invariant: lights solved with the albedo put white light on the surface
                shading = [solve_frame_lights(y, s, a, b, sc.topology, LightParams(frame=s.frame))[1]
                           for y, s, b in zip(systems, samples, sc.bodies)]
                light = sum(sh[s.valid].sum(axis=0) for sh, s in zip(shading, samples))
                assert np.allclose(light / light.mean(), 1.0, atol=0.01), light
    # under lights that sum to white the balance comes out right; the statistical albedo's keeps the key's warmth
    assert np.abs(balance["white", "light"] - 1).max() < 0.04, balance
    assert np.abs(balance["white", "albedo"] - 1).max() > 0.25, balance
    # under lights that do not, what is left is their own colour, less than the statistical albedo's bias
    for name in ("white", "coloured"):
        assert np.abs(balance[name, "light"] - 1).max() < 0.6 * np.abs(balance[name, "albedo"] - 1).max(), balance


def test_white_patch_scales_make_the_palest_classes_grey_and_leave_coloured_actors_alone():
    from tasks.light.albedo import PatchParams, white_patch

    rng = np.random.default_rng(0)
    tint = np.array([1.15, 1.0, 0.85])  # a warm light's colour, left in the albedo
    rho = np.concatenate([np.full((300, 3), 0.7) * tint, np.tile([0.6, 0.12, 0.08], (600, 1)) * tint,
                          np.tile([0.08, 0.25, 0.6], (600, 1)) * tint]) * rng.uniform(0.9, 1.1, (1500, 1))
    label = np.repeat([0, 1, 2], [300, 600, 600])
    seen = np.ones(1500, bool)
    k = white_patch(rho, seen, label, PatchParams())
    assert np.exp(np.log(k).mean()) == pytest.approx(1.0)  # the brightness is kept
    grey = np.median(rho[:300] * k, axis=0)
    assert np.ptp(grey) / grey.max() < 1e-6 and np.allclose(k / k.mean(), (1 / tint) / (1 / tint).mean())
    # nothing pale (the white class unseen, or too small to trust): the balance is left as it is
    assert np.array_equal(white_patch(rho, np.r_[np.zeros(300, bool), np.ones(1200, bool)], label, PatchParams()), np.ones(3))
    assert np.array_equal(white_patch(rho, seen, label, PatchParams(min_frac=0.25)), np.ones(3))


#: yoga's two lights: a warm key, a cool fill
YOGA_LIGHTS = [PointLight(np.array([-2.4, -1.6, 1.8]), np.array([34.0, 22.0, 12.0])),
               PointLight(np.array([2.4, -1.6, 1.4]), np.array([8.0, 16.0, 30.0]))]


def test_the_white_patch_gauge_recovers_the_colours_under_coloured_light():
    from tasks.light.albedo import PatchParams, balance_albedo

    # the two-coloured sphere with white bands between its halves, under a warm key and a cool fill
    sc = Scene(frames=8, lights=YOGA_LIGHTS, band=(0.7, 0.7, 0.7))
    band = np.abs(sc.albedo[:, 0] - 0.7) < 1e-6
    assert band.sum() > 0.1 * len(band)
    samples = [sc.samples(i) for i in range(len(sc.frames))]
    errs, balance, pale = {}, {}, {}
    rounds = _rounds(sc, samples, 8, white="albedo")
    for white, a in (("patch", balance_albedo(rounds, PatchParams())), ("albedo", rounds)):
        errs[white] = hsv_errors(linear_to_srgb(np.clip(a.rgb, 0, 1)), linear_to_srgb(sc.albedo))
        k = np.median(sc.albedo[a.seen] / a.rgb[a.seen], axis=0)
        balance[white] = np.abs(k / np.exp(np.log(k).mean()) - 1).max()  # the truth's channel scales against ours
        c = np.median(a.rgb[band & a.seen], axis=0)
        pale[white] = 1 - c.min() / c.max()
    assert pale["patch"] < 0.08 < 0.25 < pale["albedo"], pale  # the statistical albedo keeps the key's warmth on white
    assert balance["patch"] < 0.5 * balance["albedo"], balance
    assert errs["patch"]["sat_err"] < 0.7 * errs["albedo"]["sat_err"] and errs["patch"]["hue_err"] < errs["albedo"]["hue_err"], errs
    # an actor in nothing pale (a red and a blue half): the statistical balance, bit for bit
    plain = Scene(frames=4, lights=COLOURED)
    ps = [plain.samples(i) for i in range(4)]
    a = _rounds(plain, ps, 2)
    assert balance_albedo(a, PatchParams()) is a


def test_refined_albedo_fills_unseen_vertices_is_deterministic_and_names_bad_input(scene, samples):
    a0 = estimate_albedo(samples, scene.topology, scene.bodies[0], AlbedoParams())
    systems = [light_system(s, b, scene.topology, scene.camera, LightParams(frame=s.frame)) for s, b in zip(samples, scene.bodies)]
    shading = [solve_frame_lights(y, s, a0, b, scene.topology, LightParams(frame=s.frame))[1]
               for y, s, b in zip(systems, samples, scene.bodies)]
    hidden = scene.bodies[0].vertices[:, 2] > 1.2  # the sphere's top: never sampled here
    cut = [ColorSamples(rgb=s.rgb, valid=s.valid & ~hidden, ao=s.ao, cos_view=s.cos_view, frame=s.frame) for s in samples]
    a = refine_albedo(cut, shading, a0, a0, scene.topology, scene.bodies[0], RefineParams())
    assert not a.seen[hidden].any() and a.seen[~hidden].any()
    # each unseen vertex takes the median of its class's seen ones, or in a class seen nowhere, its nearest
    # seen mesh neighbour's
    by_class = np.zeros(len(a0.label), bool)
    for lab in np.unique(a0.label[hidden]):
        have = (a0.label == lab) & a.seen
        if have.any():
            fill = hidden & (a0.label == lab)
            assert np.allclose(a.rgb[fill], np.median(a.rgb[have], axis=0), atol=1e-4), lab
            by_class |= fill
    grown = hidden & ~by_class
    assert grown.any() and by_class.any()  # both cases happen on this sphere
    donors = {tuple(c) for c in a.rgb[~grown]}
    assert all(tuple(c) in donors for c in a.rgb[grown])
    again = refine_albedo(cut, shading, a0, a0, scene.topology, scene.bodies[0], RefineParams())
    assert np.array_equal(a.rgb, again.rgb) and a.rgb.dtype == np.float32
    with pytest.raises(InputError, match="one shading per frame of samples is needed, got 8 frames of samples and 2"):
        refine_albedo(samples, shading[:2], a0, a0, scene.topology, scene.bodies[0], RefineParams())
    with pytest.raises(InputError, match=r"frame 3: expected samples rgb \(\d+, 3\), valid \(\d+,\) and shading"):
        refine_albedo(samples, shading[:3] + [shading[3][:10]] + shading[4:], a0, a0, scene.topology, scene.bodies[0], RefineParams())


def test_the_light_system_is_the_geometry_part_of_a_light_solve(scene, samples):
    a = estimate_albedo(samples, scene.topology, scene.bodies[0], AlbedoParams())
    s, b = samples[1], scene.bodies[1]
    p = LightParams(frame=1, spacing=0.08)  # coarser than the sphere's vertices
    y = light_system(s, b, scene.topology, scene.camera, p)
    assert np.array_equal(y.sampled, np.nonzero(s.valid)[0]) and y.visible.dtype == np.uint8
    assert len(y.rows) < len(y.sampled)  # an equidistant subset of the sampled vertices
    vis = y.visibility()
    assert vis.shape == (len(y.sampled), len(y.positions))
    facing = light_transport(b.vertices[y.sampled], b.normals[y.sampled], y.positions, None) > 0
    assert not (vis & ~facing).any() and vis.sum() > 0.9 * facing.sum()  # a convex sphere shadows nothing it faces away from
    # a wall between the sphere and half the candidates: their light no longer reaches it
    import trimesh

    wall = trimesh.creation.box(extents=(0.05, 4.0, 4.0))
    wall.apply_translation([-0.45, 0.0, 1.0])
    topo2 = MeshTopology(np.concatenate([scene.faces, wall.faces + len(b.vertices)]).astype(np.int32))
    both = PosedSurface(np.concatenate([b.vertices, wall.vertices]).astype(np.float32),
                        np.concatenate([b.normals, wall.vertex_normals]).astype(np.float32))
    s2 = ColorSamples(rgb=np.pad(s.rgb, ((0, len(wall.vertices)), (0, 0))), valid=np.pad(s.valid, (0, len(wall.vertices))),
                      ao=np.pad(s.ao, (0, len(wall.vertices))), cos_view=np.pad(s.cos_view, (0, len(wall.vertices))), frame=1)
    y2 = light_system(s2, both, topo2, scene.camera, p)
    behind = y2.positions[:, 0] < -0.6
    assert behind.any() and y2.visibility()[:, behind].mean() < 0.05 < vis[:, behind].mean()
    L, sh = solve_frame_lights(y, s, a, b, scene.topology, p)
    L2, sh2 = estimate_lights(s, a, b, scene.topology, scene.camera, p)
    assert np.array_equal(L.intensity, L2.intensity) and np.array_equal(sh, sh2)
    with pytest.raises(InputError, match="the light system is frame 1's"):
        solve_frame_lights(y, samples[2], a, scene.bodies[2], scene.topology, p.model_copy(update={"frame": 2}))


def test_albedo_without_samples_names_the_frames(scene, samples):
    empty = [ColorSamples(rgb=s.rgb, valid=np.zeros_like(s.valid), ao=s.ao, cos_view=s.cos_view, frame=s.frame) for s in samples[:3]]
    with pytest.raises(InputError, match=r"frames used: 0-2"):
        estimate_albedo(empty, scene.topology, scene.bodies[0], AlbedoParams())


def test_hole_filling_grows_from_the_nearest_neighbour():
    # a strip of 6 vertices along x: 0 and 5 labelled, the rest grows inward from the nearer end
    x = np.array([0.0, 1.0, 2.0, 3.1, 4.0, 5.0])
    v = np.stack([np.r_[x, x], np.r_[np.zeros(6), np.ones(6)], np.zeros(12)], 1)
    faces = np.array([[i, i + 1, i + 6] for i in range(5)] + [[i + 1, i + 7, i + 6] for i in range(5)])
    label = -np.ones(12, int)
    label[[0, 6]], label[[5, 11]] = 1, 2
    out = grow_labels(label, v, faces)
    assert (out >= 0).all() and out[1] == 1 and out[4] == 2
    # a separate shell no labelled vertex reaches takes the nearest labelled vertex in space
    v2 = np.concatenate([v, [[5.5, 0, 0], [5.5, 1, 0], [6.5, 0, 0]]])
    f2 = np.concatenate([faces, [[12, 13, 14]]])
    out2 = grow_labels(np.r_[label, -1, -1, -1], v2, f2)
    assert (out2[12:] == 2).all()


def _rounds(scene, samples, rounds: int, trace: bool = False, white: str = "albedo"):
    """The stage's loop: the statistical albedo, then `rounds` times lights -> least-squares albedo
    (with trace: every round's albedo and the mean light residual of each round's solves)."""
    a0 = a = estimate_albedo(samples, scene.topology, scene.bodies[0], AlbedoParams())
    systems = [light_system(s, b, scene.topology, scene.camera, LightParams(frame=s.frame)) for s, b in zip(samples, scene.bodies)]
    albedos, residuals = [a0], []
    for _ in range(rounds):
        solved = [solve_frame_lights(y, s, a, b, scene.topology, LightParams(frame=s.frame))
                  for y, s, b in zip(systems, samples, scene.bodies)]
        residuals.append(float(np.mean([L.residual for L, _ in solved])))
        a = refine_albedo(samples, [sh for _, sh in solved], a, a0, scene.topology, scene.bodies[0], RefineParams(white=white))
        albedos.append(a)
    return (albedos, residuals) if trace else a


def test_lights_recover_the_key_light_and_relight_the_sphere(scene, samples):
    from schemas.sequence import LightSpec

    a = _rounds(scene, samples, LightSpec().refine)
    errs = []
    for s, b in zip(samples, scene.bodies):
        L, shading = estimate_lights(s, a, b, scene.topology, scene.camera, LightParams(frame=s.frame))
        assert L.valid and 1 <= L.active <= 12 and shading.shape == (len(b.vertices), 3)
        assert (shading[~s.valid] == 0).all() and (shading[s.valid].max(1) > 0).all()
        truth = true_dominant(np.stack([li.position for li in LIGHTS]), np.stack([li.intensity for li in LIGHTS]), L.centre)
        errs.append(float(light_direction_error_deg(dominant_direction(L), truth)))
    assert np.median(errs) < 15, errs
    # the body re-rendered under the recovered lights matches the frame
    L2, _ = estimate_lights(samples[2], a, scene.bodies[2], scene.topology, scene.camera, LightParams(frame=2))
    r = relight_frame(scene.frames[2], scene.masks[2], scene.bodies[2], scene.topology, a, L2, samples[2], scene.camera,
                      RelightParams(frame=2, scale=1.0))
    assert r.body.sum() > 500 and r.psnr > 28, r.psnr  # the bar of dynamic_light


def _known_albedo(sc: Scene):
    from tasks.light.albedo import Albedo

    V = len(sc.albedo)
    return Albedo(rgb=sc.albedo, hsv=sc.albedo, label=np.zeros(V, np.int16), seen=np.ones(V, bool), votes=np.ones(V, np.int32),
                  centres=sc.albedo[:1], frames=[0], samples=V)


def test_a_moving_light_is_followed():
    # one light circling in front of the sphere: the recovered direction turns with it
    frames = 6
    az = np.radians(np.linspace(-60, 60, frames))
    est, true = [], []
    for i in range(frames):
        p = np.array([2.5 * np.sin(az[i]), -2.5 * np.cos(az[i]), 1.8])
        sc = Scene(frames=1, lights=[PointLight(p, np.array([20.0, 20.0, 20.0]))])
        s = sc.samples(0)
        # one still frame cannot separate albedo from shading (§5.4): light it with the known albedo
        L, _ = estimate_lights(s, _known_albedo(sc), sc.bodies[0], sc.topology, sc.camera, LightParams(frame=0))
        est.append(dominant_direction(L))
        true.append((p - L.centre) / np.linalg.norm(p - L.centre))
    err = light_direction_error_deg(np.array(est), np.array(true))
    assert np.median(err) < 15, err
    from tasks.light.relight import unwrap_azimuth

    assert np.corrcoef(unwrap_azimuth(np.array(est)), unwrap_azimuth(np.array(true)))[0, 1] > 0.9


def test_the_lights_distance_is_chosen_from_the_frames():
    from tasks.light.illum import RadiusParams, light_radius

    direction = np.array([-0.6, -0.7, 0.4]) / np.linalg.norm([-0.6, -0.7, 0.4])
    params = RadiusParams(radii=(1.0, 1.5, 2.0, 3.0, 5.0))
    chosen = {}
    for dist in (1.3, 4.0):  # a light near the sphere and one across the room, in the same direction
        sc = Scene(frames=2, lights=[PointLight(np.array([0.0, 0.0, 1.0]) + dist * direction, np.array([1.0, 1.0, 1.0]) * 4 * dist ** 2)])
        smp = [sc.samples(i) for i in range(2)]
        got = light_radius(smp, sc.bodies, sc.topology, sc.camera, _known_albedo(sc), params)
        assert got.radii.tolist() == list(params.radii) and got.frames.tolist() == [0, 1]
        # the chosen distance explains the frames at least as well as every distance tried
        assert got.residuals.min() == got.residuals[np.argmin(np.abs(np.log(got.radii / got.radius)))]
        chosen[dist] = got.radius
    # a small sphere tells distance by little more than its falloff across 0.6 m: the near light comes out
    # at 1.23 m, the far one at 3.1 (3 and 4 m explain its frames almost equally)
    assert 1.0 <= chosen[1.3] <= 1.6 and chosen[4.0] >= 3.0, chosen
    # frames where the body is not seen keep the default distance
    blind = [ColorSamples(rgb=x.rgb, valid=np.zeros_like(x.valid), ao=x.ao, cos_view=x.cos_view, frame=x.frame) for x in smp]
    none = light_radius(blind, sc.bodies, sc.topology, sc.camera, _known_albedo(sc), params)
    assert none.radius == params.fallback and np.isnan(none.residuals).all()
    with pytest.raises(InputError, match="as many posed bodies"):
        light_radius(smp, sc.bodies[:1], sc.topology, sc.camera, _known_albedo(sc), params)
    with pytest.raises(ValueError, match="increasing"):
        RadiusParams(radii=(2.0, 1.0))


def _lights(frame: int, valid: bool = True, scale: float = 1.0) -> Lights:
    pos = np.array([[3.0, 0, 1], [0, -3.0, 1], [0, 0, 4.0]], np.float32)
    inten = np.array([[scale, scale, scale], [0, 0, 0], [0, 0, 0]], np.float32) if valid else np.zeros((3, 3), np.float32)
    return Lights(positions=pos, intensity=inten, ambient=np.full(3, 0.1 * scale, np.float32), centre=np.array([0, 0, 1.0], np.float32),
                  valid=valid, residual=0.0, points=10, active=int(valid), frame=frame)


def test_matched_lights_error_scores_the_lights_as_a_set():
    from tasks.light.relight import matched_lights_error_deg

    centre = np.zeros(3, np.float32)
    pos = np.array([[3.0, 0, 0], [0, 3.0, 0]], np.float32)  # two equal lights 90 deg apart
    inten = np.ones((2, 3), np.float32)
    both = Lights(positions=pos, intensity=inten, ambient=np.zeros(3, np.float32), centre=centre, valid=True,
                  residual=0.0, points=10, active=2, frame=0)
    assert matched_lights_error_deg(both, pos, inten) == pytest.approx(0.0, abs=1e-4)
    # only the first recovered: the second true light (half the weight) is 90 deg from it
    one = Lights(positions=pos, intensity=np.array([[1, 1, 1], [0, 0, 0]], np.float32), ambient=np.zeros(3, np.float32),
                 centre=centre, valid=True, residual=0.0, points=10, active=1, frame=0)
    assert matched_lights_error_deg(one, pos, inten) == pytest.approx(0.5 * 0.5 * 90, abs=1e-3)
    # the brighter of two equal lights is a coin toss; as a set they are found
    flip = Lights(positions=pos, intensity=np.array([[1, 1, 1], [1.1, 1.1, 1.1]], np.float32), ambient=np.zeros(3, np.float32),
                  centre=centre, valid=True, residual=0.0, points=10, active=2, frame=0)
    assert light_direction_error_deg(dominant_direction(flip), true_dominant(pos, inten * [[1.1], [1.0]], centre)) > 80
    assert matched_lights_error_deg(flip, pos, inten) == pytest.approx(0.0, abs=1e-4)
    # a light split over neighbouring candidates is one light
    near = np.array([[3.0, 0, 0], [2.95, 0.3, 0], [2.95, -0.3, 0], [0, 3.0, 0]], np.float32)
    split = Lights(positions=near, intensity=np.array([[0.4] * 3, [0.3] * 3, [0.3] * 3, [1.0] * 3], np.float32),
                   ambient=np.zeros(3, np.float32), centre=centre, valid=True, residual=0.0, points=10, active=4, frame=0)
    assert matched_lights_error_deg(split, pos, inten) < 1.0
    dark = Lights(positions=pos, intensity=np.zeros((2, 3), np.float32), ambient=np.zeros(3, np.float32), centre=centre,
                  valid=False, residual=0.0, points=0, active=0, frame=0)
    assert matched_lights_error_deg(dark, pos, inten) == 180.0


def test_smoothing_averages_valid_neighbours_and_borrows_when_blind():
    same = smooth_lights([_lights(f) for f in range(5)], SmoothParams(frame=2))
    assert np.allclose(same.intensity, _lights(2).intensity) and same.valid
    flicker = smooth_lights([_lights(0, scale=1.0), _lights(1, scale=3.0), _lights(2, scale=1.0)], SmoothParams(frame=1))
    assert 1.0 < flicker.intensity[0, 0] < 3.0  # the spike is damped
    blind = smooth_lights([_lights(0, valid=False), _lights(1), _lights(2)], SmoothParams(frame=0))
    assert not blind.valid and blind.intensity[0, 0] > 0  # no samples itself: its neighbours' lights, flagged
    prev = _lights(9, scale=2.0)
    dark = smooth_lights([_lights(10, valid=False)], SmoothParams(frame=10), previous=prev)
    assert not dark.valid and np.allclose(dark.intensity[0], 2.0)  # nothing valid near: the previous frame's lights
    with pytest.raises(InputError, match="must hold frame 4"):
        smooth_lights([_lights(0)], SmoothParams(frame=4))


def _cap(centre: np.ndarray, pole: np.ndarray, count: int = 400) -> np.ndarray:
    return (centre[None] + 3.0 * golden_hemisphere(count, pole, 150.0)).astype(np.float32)


def test_merging_keeps_a_split_light_whole_where_pruning_dropped_it():
    centre = np.array([0, 0, 1.0], np.float32)
    pos = _cap(centre, np.array([0, -1.0, 0]))
    d = (pos - centre) / 3.0
    key = int(np.argmax(d @ np.array([0.6, -0.6, 0.53])))
    # a weak fill from the other side, split by the solve over the candidates within 9 deg of
    # it (all within 18 deg of each other) at 0.15 % of the light on the centre each (below
    # min_share 0.2 %), more than 0.4 % together
    fill_dir = np.array([-0.7, -0.5, 0.5]) / np.linalg.norm([-0.7, -0.5, 0.5])
    fill = np.nonzero(d @ fill_dir > np.cos(np.radians(9.0)))[0]
    assert len(fill) >= 3
    inten = np.zeros((len(pos), 3), np.float32)
    inten[key] = 1.0
    inten[fill] = 0.0015
    raw = Lights(positions=pos, intensity=inten, ambient=np.zeros(3, np.float32), centre=centre, valid=True,
                 residual=0.0, points=10, active=1 + len(fill), frame=0)
    pruned = smooth_lights([raw], SmoothParams(frame=0, merge_deg=0))
    merged = smooth_lights([raw], SmoothParams(frame=0))
    assert pruned.active == 1  # the fill is gone
    assert merged.active == 2 and np.allclose(merged.intensity.sum(0), inten.sum(0), atol=1e-4)
    assert np.array_equal(merged.positions[key], pos[key]) and merged.intensity[key, 0] == pytest.approx(1.0)
    f = int(np.argmax(merged.intensity[:, 0] * (np.arange(len(pos)) != key)))
    got = (merged.positions[f] - centre) / np.linalg.norm(merged.positions[f] - centre)
    assert np.degrees(np.arccos(np.clip(got @ fill_dir, -1, 1))) < 4.0  # at the pieces' mean, between candidates
    assert np.linalg.norm(merged.positions[f] - centre) == pytest.approx(3.0, abs=1e-4)
    assert np.array_equal(smooth_lights([raw], SmoothParams(frame=0)).positions, merged.positions)  # deterministic


def test_merge_lights_leaves_lights_apart_alone_and_names_bad_shapes():
    centre = np.zeros(3, np.float32)
    pos = np.array([[3.0, 0, 0], [0, 3.0, 0], [0, 0, 3.0]], np.float32)
    inten = np.array([[1, 0.5, 0.2], [0.1, 0.1, 0.1], [0, 0, 0]], np.float32)
    p2, i2 = merge_lights(pos, centre, inten, 20.0)
    assert np.array_equal(p2, pos) and np.allclose(i2, inten)
    alone, _ = merge_lights(pos, centre, inten, 0.0)  # a cone of 0 deg: every light its own group
    assert np.array_equal(alone, pos)
    with pytest.raises(InputError, match=r"both be \(L, 3\)"):
        merge_lights(pos, centre, inten[:2], 20.0)


def test_light_stage_on_the_true_body_runs_past_a_blocked_body_and_recomputes_only_what_changed(tmp_path):
    from flows.pipeline import augment, evaluate
    from flows.run import Runner
    from schemas.sequence import LightSpec
    from store import Store
    from tests.test_synth import tiny

    import dataclasses

    base = tiny(tmp_path, width=160, height=96)
    seq = dataclasses.replace(base, spec=base.spec.model_copy(update={"light": LightSpec(geometry="truth")}))
    st = Store(tmp_path / "st")
    with Runner(st, scheduler="sync") as r:
        ctx, summary = augment(seq, st, r, out_dir=tmp_path / "out")
    assert "light" in summary["stages"] and "body" in summary["stopped"]  # no initial pose: no fitted body, truth lights anyway
    d = tmp_path / "out" / "light"
    assert all((d / f).stat().st_size > 0 for f in ("albedo.ply", "albedo.png", "lights.json", "light_sheet.png"))
    with Runner(st, scheduler="sync") as r:
        m = evaluate(seq, st, r, stage="light")
    for k in ("hue_err", "sat_err", "val_err_scaled", "light_dir_err_deg_median", "relit_psnr_db", "s_per_frame"):
        assert k in m and np.isfinite(m[k]), k
    assert m["geometry_truth"] and m["frames"] == 4 and m["frames_without_samples"] == 0
    assert 1.5 <= m["lights_radius_m"] <= 5.0 and m["lights_radius_s"] > 0  # chosen within the distances tried
    # a thesis-only run (no refinement) reuses every colour sample and the first albedo
    seq = dataclasses.replace(base, spec=base.spec.model_copy(update={"light": LightSpec(geometry="truth", refine=0)}))
    with Runner(st, scheduler="sync") as r:
        ctx2, again = augment(seq, st, r, out_dir=None)
    ran = set(ctx2.result.ran)
    assert ran and not any("/samples/" in n or n.endswith("albedo/0") or "/raw/0/" in n for n in ran)
    assert all(n.startswith("light/") for n in ran), sorted(ran)
    # the final lights change unless the refined run had kept round 0's anyway (which round fits
    # best depends on the numerics of the machine's scipy)
    assert any(n.startswith("light/lights/") for n in ran) == (m["albedo_round"] != 0), (m["albedo_round"], sorted(ran))
    # refinement rounds on a spread of the frames (the first and the last of the four); the
    # statistical albedo, the samples and the final lights still cover every frame
    seq = dataclasses.replace(base, spec=base.spec.model_copy(update={"light": LightSpec(geometry="truth", refine=2, refine_frames=2)}))
    with Runner(st, scheduler="sync") as r:
        ctx3, _ = augment(seq, st, r, out_dir=None)
    frames = ctx3.outputs["light"]["frames"]
    for k in range(3):
        solved = sorted(int(n.rsplit("/", 1)[1]) for n in ctx3.graph.nodes if n.startswith(f"light/raw/{k}/"))
        assert solved == [frames[0], frames[-1]], (k, solved)
    assert sorted(int(n.rsplit("/", 1)[1]) for n in ctx3.graph.nodes if n.startswith("light/raw/") and n.count("/") == 2) == frames
    assert not any("/samples/" in n or n.endswith("albedo/0") for n in ctx3.result.ran)
    assert all(ctx3.result.digests[ctx3.outputs["light"]["lights"][f].node] for f in frames)
    # a distance fixed in the spec: nothing chooses it, and the candidates stand at it
    from tasks.light.illum import LightSystem

    seq = dataclasses.replace(base, spec=base.spec.model_copy(update={"light": LightSpec(geometry="truth", radius=2.5, refine=0)}))
    with Runner(st, scheduler="sync") as r:
        ctx4, _ = augment(seq, st, r, out_dir=None)
    assert "light/radius" not in ctx4.graph.nodes and ctx4.outputs["light"]["radius"] is None
    system = ctx4.read(ctx4.outputs["light"]["systems"][frames[0]], LightSystem)
    assert np.allclose(np.linalg.norm(system.positions - system.centre, axis=1), 2.5, atol=1e-3)


def test_the_round_whose_lights_fit_best_is_kept(scene, samples):
    from dataclasses import replace

    from tasks.light.illum import ChooseParams, choose_albedo

    a = estimate_albedo(samples[:2], scene.topology, scene.bodies[0], AlbedoParams())
    b = replace(a, rgb=a.rgb * 0.5)
    fits = [replace(_lights(0), residual=r) for r in (0.3, 0.2, 0.1, 0.15)]  # round 0: 0.25 mean, round 1: 0.125
    assert choose_albedo([a, b], fits, ChooseParams(frames=2)) is b
    with pytest.raises(InputError, match="need 4 lights, got 3"):
        choose_albedo([a, b], fits[:3], ChooseParams(frames=2))


def test_frames_without_the_body_borrow_lights_and_are_flagged(tmp_path):
    import dataclasses

    import flows.registry as registry
    from flows.pipeline import augment
    from flows.run import Runner
    from schemas.sequence import LightSpec
    from store import Store
    from tests.test_synth import tiny

    # the actor walks out of the picture: frames 2-4 show no body
    base = tiny(tmp_path, width=160, height=96, frames=5, walk_path=[(0.0, 0.0), (0.0, 0.0), (0.0, 0.0), (9.0, 0.0)],
                plant_feet=False)  # the path moves the root, not the feet
    seq = dataclasses.replace(base, spec=base.spec.model_copy(update={"light": LightSpec(geometry="truth", refine=0)}))
    st = Store(tmp_path / "st")
    with Runner(st, scheduler="sync") as r:
        ctx, _ = augment(seq, st, r, out_dir=None)
    assert registry.flags(ctx) == ["light: 3 frame(s) had no valid colour sample of the body and take their neighbours' lights: 2, 3, 4"]
    o = ctx.outputs["light"]
    seen, gone = ctx.read(o["lights"][1], Lights), ctx.read(o["lights"][4], Lights)
    assert seen.valid and not gone.valid and gone.intensity.max() > 0  # the last frame with a body lends its lights
    assert np.isclose(gone.intensity.sum(), ctx.read(o["lights"][3], Lights).intensity.sum(), rtol=1e-5)


def test_placing_the_brightest_light_finds_a_near_light_between_the_candidates():
    from pydantic import ValidationError

    from tasks.light.place import PlaceParams, place_lights

    # a key light 1.35 m from the sphere's centre: the candidates sit at 3 m, ~10 deg apart
    key = PointLight(np.array([-0.8, -0.9, 1.6]), np.array([6.0, 5.5, 5.0]))
    sc = Scene(frames=1, lights=[key, LIGHTS[1]])
    s, b, a = sc.samples(0), sc.bodies[0], _known_albedo(sc)
    p = LightParams(frame=0)
    y = light_system(s, b, sc.topology, sc.camera, p)
    grid, grid_sh = solve_frame_lights(y, s, a, b, sc.topology, p)
    off, off_sh = place_lights(y, s, a, b, sc.topology, PlaceParams(frame=0, light=p))
    assert off.valid and off.residual < 0.6 * grid.residual, (grid.residual, off.residual)
    moved = np.nonzero(np.any(off.positions != y.positions, axis=1))[0]
    assert 1 <= len(moved) <= 2
    near = np.linalg.norm(off.positions[moved] - key.position, axis=1).min()
    assert near < 0.25, off.positions[moved]  # the grid's nearest candidate is 1.7 m from it
    assert (off_sh[~s.valid] == 0).all() and off_sh.shape == grid_sh.shape
    relit = [relight_frame(sc.frames[0], sc.masks[0], b, sc.topology, a, L, s, sc.camera, RelightParams(frame=0, scale=1.0)).psnr
             for L in (grid, off)]
    assert relit[1] > relit[0] + 2, relit
    # deterministic, and with count 0 the grid solve itself
    again, _ = place_lights(y, s, a, b, sc.topology, PlaceParams(frame=0, light=p))
    assert np.array_equal(again.positions, off.positions) and np.array_equal(again.intensity, off.intensity)
    none, _ = place_lights(y, s, a, b, sc.topology, PlaceParams(frame=0, light=p, count=0))
    assert np.array_equal(none.intensity, grid.intensity) and np.array_equal(none.positions, grid.positions)
    with pytest.raises(ValidationError, match="grid solve's params are for frame 0, the placement's for frame 3"):
        PlaceParams(frame=3, light=p)


def test_smoothing_keeps_a_placed_light_where_it_is_and_the_light_it_sheds():
    # three frames whose brightest light was placed 1.5 m from the body, between the 3-m candidates
    centre = np.array([0, 0, 1.0], np.float32)
    pos = _cap(centre, np.array([0, -1.0, 0]))
    window = []
    for f, az in enumerate((-4.0, 0.0, 4.0)):
        a = np.radians(az - 40.0)
        p = pos.copy()
        p[0] = centre + 1.5 * np.array([np.sin(a) * 0.8, -np.cos(a) * 0.8, 0.6])
        inten = np.zeros((len(pos), 3), np.float32)
        inten[0] = (2.0, 1.8, 1.6)
        inten[5] = 0.3  # a candidate far from it, on the grid
        window.append(Lights(positions=p, intensity=inten, ambient=np.zeros(3, np.float32), centre=centre, valid=True,
                             residual=0.0, points=10, active=2, frame=f))
    out = smooth_lights(window, SmoothParams(frame=1, fps=25.0, sigma_s=0.04))
    on = np.nonzero(out.intensity.max(1) > 0)[0]
    r = np.linalg.norm(out.positions[on] - centre, axis=1)
    k = on[np.argmin(r)]
    assert np.linalg.norm(out.positions[k] - centre) == pytest.approx(1.5, abs=1e-3)  # not moved out onto the grid
    d = (out.positions[k] - centre) / 1.5
    assert np.degrees(np.arccos(np.clip(d @ ((window[1].positions[0] - centre) / 1.5), -1, 1))) < 1.0  # the mean direction
    assert np.allclose(out.intensity[k], (2.0, 1.8, 1.6), rtol=1e-3)  # the same light on the body
    assert len(on) == 2 and np.allclose(out.intensity[on[on != k][0]], 0.3, rtol=1e-3)
