"""The renderer against analytic references: sphere radiance, a cast shadow, plane depth."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from schemas.errors import InputError
from tasks.render.color import hsv_to_rgb, linear_to_srgb, linear_to_srgb8, linear_to_srgb_fast, rgb_to_hsv, srgb_to_linear
from tasks.render.embree import (
    AOParams,
    Mesh,
    PointLight,
    RenderParams,
    View,
    ambient_occlusion,
    render,
    vertex_motion,
)

W, H, F = 96, 72, 110.0


def view(R=np.eye(3), t=(0.0, 0.0, 0.0)) -> View:
    K = np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1.0]])
    return View(K=K, R=np.asarray(R, float), t=np.asarray(t, float), width=W, height=H)


def sphere(center, radius, albedo, subdiv=5) -> Mesh:
    m = trimesh.creation.icosphere(subdivisions=subdiv, radius=radius)
    v = m.vertices + np.asarray(center)
    n = m.vertices / radius
    return Mesh(v, m.faces, normals=n, albedo=np.tile(np.asarray(albedo, np.float32), (len(v), 1)))


def plane(z=None, y=None, size=20.0, albedo=(0.5, 0.5, 0.5)) -> Mesh:
    s = size / 2
    if z is not None:
        v = np.array([[-s, -s, z], [s, -s, z], [s, s, z], [-s, s, z]])
    else:
        v = np.array([[-s, y, -s], [s, y, -s], [s, y, s], [-s, y, s]])
    return Mesh(v, np.array([[0, 1, 2], [0, 2, 3]]), albedo=np.tile(np.asarray(albedo, np.float32), (4, 1)))


def ray_sphere(o, d, c, r):
    oc = o - c
    b = np.einsum("ij,ij->i", d, oc)
    dd = np.einsum("ij,ij->i", d, d)
    disc = b * b - dd * (np.einsum("ij,ij->i", oc, oc) - r * r)
    t = (-b - np.sqrt(np.maximum(disc, 0))) / dd
    return np.where(disc > 0, t, np.nan)


def test_lambertian_sphere_radiance_within_one_percent():
    c, r, rho = np.array([0.0, 0.0, 4.0]), 1.0, np.array([0.8, 0.5, 0.2])
    light = PointLight(np.array([3.0, -2.0, 0.0]), np.array([30.0, 30.0, 30.0]))
    res = render([sphere(c, r, rho)], [light], view(), RenderParams(spp=1, jitter=False))
    ys, xs = np.mgrid[0:H, 0:W]
    xy = np.stack([xs.ravel() + 0.5, ys.ravel() + 0.5], 1)
    d = np.concatenate([(xy - [W / 2, H / 2]) / F, np.ones((len(xy), 1))], 1)
    t = ray_sphere(np.zeros_like(d), d, c, r)
    p = d * t[:, None]
    n = (p - c) / r
    to_l = light.position - p
    dist = np.linalg.norm(to_l, axis=1)
    cos = np.einsum("ij,ij->i", n, to_l / dist[:, None])
    ref = rho[None] / np.pi * light.intensity[None] * (np.clip(cos, 0, None) / dist**2)[:, None]
    ok = np.isfinite(t) & (cos > 0.05)
    # keep pixels whose neighbours are on the sphere too (no silhouette pixels)
    inner = ok.reshape(H, W)
    inner = inner & np.roll(inner, 1, 0) & np.roll(inner, -1, 0) & np.roll(inner, 1, 1) & np.roll(inner, -1, 1)
    got = res.linear.reshape(-1, 3)[inner.ravel()]
    want = ref[inner.ravel()]
    assert inner.sum() > 500
    rel = np.abs(got - want) / want
    assert np.median(rel) < 0.002 and rel.max() < 0.01, (np.median(rel), rel.max())
    np.testing.assert_allclose(res.depth.ravel()[inner.ravel()], t[inner.ravel()], rtol=2e-3)


def test_shadow_cast_by_a_sphere_onto_a_plane():
    # the camera at the origin looks along +Z at a floor z = 6; a ball between them, the
    # light off to the side so the ball's shadow falls beside it in the image
    floor = plane(z=6.0)
    c, r = np.array([0.0, 0.0, 4.5]), 0.5
    light = PointLight(np.array([2.0, 0.0, 2.0]), np.array([50.0, 50.0, 50.0]))
    res = render([floor, sphere(c, r, (0.9, 0.9, 0.9))], [light], view(), RenderParams(spp=1, jitter=False))
    ys, xs = np.mgrid[0:H, 0:W]
    px = np.stack([(xs.ravel() + 0.5 - W / 2) / F * 6, (ys.ravel() + 0.5 - H / 2) / F * 6, np.full(W * H, 6.0)], 1)
    # analytic shadow: the distance from the ball's centre to the segment floor point -> light
    seg = light.position - px
    s_ = np.clip(np.einsum("ij,ij->i", c - px, seg) / np.einsum("ij,ij->i", seg, seg), 0, 1)
    gap = np.linalg.norm(px + seg * s_[:, None] - c, axis=1)
    floor_px = (res.object == 0).ravel()
    in_shadow = floor_px & (gap < 0.9 * r)
    lit = floor_px & (gap > 1.1 * r)
    assert in_shadow.sum() > 30 and lit.sum() > 1000
    got = res.linear.reshape(-1, 3)
    assert got[in_shadow].max() == 0.0
    d2 = np.einsum("ij,ij->i", seg, seg)
    want = 0.5 / np.pi * 50.0 * (np.abs(seg[:, 2]) / np.sqrt(d2)) / d2  # the floor faces the camera
    np.testing.assert_allclose(got[lit, 0], want[lit], rtol=1e-3)
    # without shadow rays the same pixels are lit
    res2 = render([floor, sphere(c, r, (0.9, 0.9, 0.9))], [light], view(), RenderParams(spp=1, jitter=False, shadows=False))
    assert res2.linear.reshape(-1, 3)[in_shadow].min() > 0


def test_depth_of_a_tilted_plane():
    # plane through (0, 0, 5) with normal (0, -sin a, -cos a) seen by an identity camera
    a = np.radians(30)
    nrm = np.array([0.0, -np.sin(a), -np.cos(a)])
    u = np.array([1.0, 0, 0])
    w = np.cross(nrm, u)
    c = np.array([0, 0, 5.0])
    v = np.array([c - 10 * u - 10 * w, c + 10 * u - 10 * w, c + 10 * u + 10 * w, c - 10 * u + 10 * w])
    res = render([Mesh(v, [[0, 1, 2], [0, 2, 3]], albedo=np.full((4, 3), 0.5))], [], view(), RenderParams(spp=1))
    ys, xs = np.mgrid[0:H, 0:W]
    d = np.stack([(xs + 0.5 - W / 2) / F, (ys + 0.5 - H / 2) / F, np.ones_like(xs, dtype=float)], -1)
    z = (c @ nrm) / (d @ nrm)
    np.testing.assert_allclose(res.depth, z, rtol=1e-5)
    assert (res.object == 0).all() and (res.alpha == 1).all()


def test_antialiasing_gives_fractional_coverage_and_misses_are_inf():
    res = render([sphere([0, 0, 4.0], 1.0, (1, 1, 1))], [], view(), RenderParams(spp=16, ambient=(1.0, 1.0, 1.0)))
    edge = (res.alpha > 0.05) & (res.alpha < 0.95)
    assert edge.sum() > 20  # soft silhouette
    assert np.isinf(res.depth[0, 0]) and res.object[0, 0] == -1 and res.alpha[0, 0] == 0
    # area of the disc: coverage sums to the projected area (radius F * r / sqrt(d^2 - r^2))
    rp = F * 1.0 / np.sqrt(16 - 1)
    assert abs(res.alpha.sum() - np.pi * rp**2) / (np.pi * rp**2) < 0.02
    # ambient radiance of a white surface with no AO is exactly 1 -> sRGB 255 inside
    assert res.rgb[H // 2, W // 2].tolist() == [255, 255, 255]


def test_renders_are_deterministic():
    scene = [plane(z=6.0), sphere([0, 0, 4.0], 0.5, (0.9, 0.2, 0.2))]
    light = [PointLight(np.array([1.0, -1.0, 1.0]), np.array([20.0, 15.0, 10.0]))]
    a = render(scene, light, view(), RenderParams(spp=4, seed=3))
    b = render(scene, light, view(), RenderParams(spp=4, seed=3))
    assert a.rgb.tobytes() == b.rgb.tobytes() and a.linear.tobytes() == b.linear.tobytes()


def test_ambient_occlusion_of_a_floor_under_a_ball():
    floor = plane(z=0.0, size=4.0)
    ball = sphere([0, 0, 0.3], 0.25, (1, 1, 1), subdiv=3)
    pts = np.array([[0.0, 0.0, 0.0], [1.5, 1.5, 0.0]])
    ao = ambient_occlusion(pts, np.array([[0, 0, 1.0], [0, 0, 1.0]]), [floor, ball], AOParams(rays=256, max_dist=2.0))
    assert ao[1] == 1.0 and ao[0] < 0.6


def test_textured_mesh_lookup():
    tex = np.zeros((8, 8, 3), np.float32)
    tex[:4, :4] = (1, 0, 0)  # top-left quadrant = uv (0..0.5, 0.5..1)
    tex[4:, 4:] = (0, 0, 1)  # bottom-right = uv (0.5..1, 0..0.5)
    v = np.array([[-5, -5, 5.0], [5, -5, 5.0], [5, 5, 5.0], [-5, 5, 5.0]])
    uv = np.array([[0, 1.0], [1, 1.0], [1, 0.0], [0, 0.0]])  # image top (y=-5) is v=1
    m = Mesh(v, [[0, 1, 2], [0, 2, 3]], uv=uv, uv_faces=[[0, 1, 2], [0, 2, 3]], texture=tex)
    res = render([m], [], view(), RenderParams(spp=1, jitter=False, ambient=(1, 1, 1)))
    assert res.linear[5, 5].tolist() == pytest.approx([1, 0, 0]) and res.linear[H - 5, W - 5].tolist() == pytest.approx([0, 0, 1])
    np.testing.assert_allclose(res.albedo[5, 5], [1, 0, 0], atol=1e-6)  # the G-buffer's interpolated colour


def test_vertex_motion_of_a_translating_point():
    v0 = np.array([[0.0, 0.0, 4.0]])
    mv = vertex_motion(v0, v0 + [0.4, 0.0, 0.0], view(), view())
    np.testing.assert_allclose(mv, [[F * 0.1, 0.0]], rtol=1e-6)


def test_colour_conversions_round_trip():
    rgb = np.random.default_rng(0).random((100, 3)).astype(np.float32)
    np.testing.assert_allclose(srgb_to_linear(linear_to_srgb(rgb)), rgb, atol=1e-5)
    np.testing.assert_allclose(linear_to_srgb_fast(rgb), linear_to_srgb(rgb), atol=1e-4)
    np.testing.assert_array_equal(linear_to_srgb8(rgb), np.rint(linear_to_srgb(rgb) * 255).astype(np.uint8))
    np.testing.assert_allclose(hsv_to_rgb(rgb_to_hsv(rgb)), rgb, atol=1e-5)
    assert rgb_to_hsv(np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]]))[:, 0].tolist() == pytest.approx([0, 1 / 3, 2 / 3])


def test_bad_input_is_named():
    with pytest.raises(InputError, match="square number"):
        render([plane(z=5.0)], [], view(), RenderParams(spp=3))
    with pytest.raises(InputError, match=r"Mesh.vertices must have shape \(V, 3\)"):
        Mesh(np.zeros((3, 2)), [[0, 1, 2]], albedo=np.zeros((3, 3)))
    with pytest.raises(InputError, match="albedo or a texture"):
        Mesh(np.zeros((3, 3)), [[0, 1, 2]])
