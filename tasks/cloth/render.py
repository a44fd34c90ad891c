"""The garment layer of a frame: the simulated garment rendered under the frame's recovered
lights, over the posed body that occludes it and that it shadows.

Fabric BRDF: Lambert plus a sheen lobe (the "Charlie" distribution of Estevez & Kulla 2017,
with Neubelt & Pettineo's visibility term), which brightens cloth at grazing angles as its
fibres scatter forward. Direct light from each point light with shadow rays against body and
garment; ambient light weighted by per-vertex ambient occlusion of the garment against body
and garment. Shading is computed once per pixel at its centre; coverage (the alpha) is
stratified over `spp` samples, so edges are anti-aliased.

Everything is rendered inside the actor's bounding box (body and garment projected, padded):
the layer arrays are that crop, `box` says where it lies in the frame.

Radiometry as in tasks/render/embree: a light of intensity I [W/sr] at distance d gives the
irradiance I cos θ / d²; Lambert radiance ρ/π E; the ambient term ρ · ambient · ao.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import Field

from schemas.errors import InputError
from schemas.params import TaskParams
from schemas.task import task
from schemas.garment import Material
from tasks.body.rig import Rig
from tasks.camera import Camera
from tasks.cloth.garment import Garment, vertex_normals
from tasks.cloth.sim import ClothState, PosedBody
from tasks.light.illum import Lights
from tasks.render.color import linear_to_srgb8
from tasks.synth.recipes import SequencePlan
from tasks.render.embree import EPS, AOParams, Mesh, Scene, View, ambient_occlusion, camera_rays

__all__ = ["GarmentLayer", "GarmentRenderParams", "PreviewParams", "TextureParams", "load_texture", "TruthLightParams", "layer_over", "render_garment", "sheen_brdf", "truth_lights"]


@dataclass(frozen=True)
class GarmentLayer:
    """A frame's garment layer, cropped to `box` = (x0, y0, x1, y1) [px] of the (height, width)
    frame; h = y1 - y0, w = x1 - x0.

    linear (h, w, 4) float16: premultiplied linear RGB and alpha (coverage by the garment in
    front of the body); srgb (h, w, 4) uint8: the same layer with its colour sRGB-encoded and
    then premultiplied; depth (h, w) float32 camera z [m] of the garment at pixel centres (+inf
    where none); motion (h, w, 2) float32 [px] how far the garment point seen at each pixel
    moved on screen since the previous frame (0 without one); body_depth (h, w) float32 [m]
    of the body (+inf where none); body_part (h, w) int8 the body part (index into
    MAJOR_JOINTS, -1 none) at each pixel centre; body_shade (h, w) float16 in [0, 1]: the
    fraction of the body's direct light the garment leaves at each body pixel (its cast shadow);
    frame: the frame index."""

    box: tuple[int, int, int, int]
    height: int
    width: int
    linear: np.ndarray
    srgb: np.ndarray
    depth: np.ndarray
    motion: np.ndarray
    body_depth: np.ndarray
    body_part: np.ndarray
    body_shade: np.ndarray
    frame: int

    def full(self, name: str, fill: float = 0.0) -> np.ndarray:
        """The cropped array `name` placed in a frame-sized array filled with `fill`."""
        a = getattr(self, name)
        out = np.full((self.height, self.width) + a.shape[2:], fill, a.dtype)
        x0, y0, x1, y1 = self.box
        out[y0:y1, x0:x1] = a
        return out


class GarmentRenderParams(TaskParams):
    frame: int = Field(ge=0)
    spp: int = Field(default=4, ge=1, description="coverage samples per pixel (a square number)")
    scale: float = Field(default=1.0, gt=0, le=1, description="render at this fraction of the frame's size")
    ao_rays: int = Field(default=16, ge=1, description="ambient-occlusion rays per garment vertex")
    ao_dist: float = Field(default=0.3, gt=0, description="occluders farther than this [m] do not darken the ambient light")
    pad: int = Field(default=4, ge=0, description="pixels around the actor's projected bounding box")
    material: Material | None = Field(default=None, description="the look (colour, texture scale, sheen); None: the garment's own")
    seed: int = 0


def sheen_brdf(n_l: np.ndarray, n_v: np.ndarray, n_h: np.ndarray, roughness: float) -> np.ndarray:
    """The sheen lobe's BRDF value [1/sr] per shading point (cosines (M,) in [0, 1]): the
    Charlie distribution D = (2 + 1/r) sin^(1/r)(θh) / 2π times V = 1 / (4 (n·l + n·v − n·l n·v))."""
    r = max(float(roughness), 1e-3)
    sin_h = np.sqrt(np.clip(1.0 - n_h**2, 0.0, 1.0))
    D = (2.0 + 1.0 / r) * sin_h ** (1.0 / r) / (2.0 * np.pi)
    V = 1.0 / np.maximum(4.0 * (n_l + n_v - n_l * n_v), 1e-4)
    return (D * V).astype(np.float32)


def _view(camera: Camera, i: int, scale: float) -> View:
    W, H = int(camera.width), int(camera.height)
    w, h = max(1, round(W * scale)), max(1, round(H * scale))
    K = np.array(camera.K[i], np.float64)
    K[:2] *= np.array([[w / W], [h / H]])
    return View(K, np.asarray(camera.R[i]), np.asarray(camera.t[i]), w, h)


def _project(view: View, pts: np.ndarray) -> np.ndarray:
    cam = np.asarray(pts, np.float64) @ np.asarray(view.R, np.float64).T + np.asarray(view.t, np.float64)
    uvw = cam @ np.asarray(view.K, np.float64).T
    return uvw[:, :2] / np.maximum(uvw[:, 2:3], 1e-9)


def _albedo(garment: Garment, mat: Material, texture: np.ndarray | None, prim: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    from tasks.render.embree import _texture

    if texture is None:
        return np.broadcast_to(np.asarray(mat.color, np.float32), (len(prim), 3)).copy()
    c = garment.uv[garment.uv_faces[prim]]
    uv = c[:, 0] * (1 - u - v)[:, None] + c[:, 1] * u[:, None] + c[:, 2] * v[:, None]
    return _texture(texture, uv * np.float32(mat.texture_scale))


@task(version=1, libraries=("embreex",))
def render_garment(state: ClothState, garment: Garment, body: PosedBody, rig: Rig, lights: Lights, camera: Camera,
                   params: GarmentRenderParams, previous: ClothState | None = None,
                   texture: np.ndarray | None = None) -> GarmentLayer:
    """Render frame `params.frame`'s garment layer.

    state: the garment at this frame; body: the posed body (vertices (V, 3) [m]); rig: its
    faces and body parts; lights: the frame's lights; previous: the garment at the previous
    frame (for motion vectors); texture (T_h, T_w, 3) float32 linear, if the material has one."""
    i = params.frame
    s = int(round(np.sqrt(params.spp)))
    if s * s != params.spp:
        raise InputError(f"params.spp must be a square number, got {params.spp}")
    if not 0 <= i < camera.frames:
        raise InputError(f"params.frame must be in [0, {camera.frames}), got {i}")
    x = np.asarray(state.positions, np.float32)
    if x.shape != garment.vertices.shape:
        raise InputError(f"render_garment: the state has {x.shape} positions, the garment {garment.vertices.shape}")
    bv = np.asarray(body.vertices, np.float32)
    if bv.shape != rig.vertices.shape:
        raise InputError(f"render_garment: the body has {bv.shape} vertices, the rig {rig.vertices.shape}")
    view = _view(camera, i, params.scale)
    W, H = view.width, view.height
    gn = vertex_normals(x.astype(np.float64), garment.faces).astype(np.float32)
    gn[~(np.abs(gn).sum(1) > 0.5)] = (0.0, 0.0, 1.0)  # a vertex of no triangle with area
    body_mesh = Mesh(bv, rig.faces, albedo=np.zeros_like(bv))
    cloth = Mesh(x, garment.faces, normals=gn, albedo=np.zeros_like(x))
    ao = ambient_occlusion(x, gn, [body_mesh, cloth], AOParams(rays=params.ao_rays, max_dist=params.ao_dist, seed=params.seed + i))
    # the actor's box on screen
    px = _project(view, np.concatenate([bv, x]))
    x0 = int(np.clip(np.floor(px[:, 0].min()) - params.pad, 0, W))
    x1 = int(np.clip(np.ceil(px[:, 0].max()) + params.pad, 0, W))
    y0 = int(np.clip(np.floor(px[:, 1].min()) - params.pad, 0, H))
    y1 = int(np.clip(np.ceil(px[:, 1].max()) + params.pad, 0, H))
    h, w = max(0, y1 - y0), max(0, x1 - x0)
    n = h * w
    ys, xs = np.mgrid[y0:y1, x0:x1]
    xs = xs.ravel().astype(np.float32)
    ys = ys.ravel().astype(np.float32)
    scene = Scene([body_mesh, cloth])
    body_only = Scene([body_mesh])
    cloth_only = Scene([cloth])
    try:
        o, d = camera_rays(view, np.stack([xs + 0.5, ys + 0.5], axis=1))
        g = scene.intersect(o, d)
        hit_g = (g["geom"] == 1) & (g["prim"] >= 0)
        hit_b = (g["geom"] == 0) & (g["prim"] >= 0)
        # coverage
        cov = np.zeros(n, np.float32)
        rng = np.random.default_rng([params.seed, i])
        for k in range(s * s):
            jit = rng.random((n, 2), dtype=np.float32)
            xy = np.stack([xs + (k % s + jit[:, 0]) / s, ys + (k // s + jit[:, 1]) / s], axis=1)
            oo, dd = camera_rays(view, xy)
            hh = scene.intersect(oo, dd)
            cov += ((hh["geom"] == 1) & (hh["prim"] >= 0)).astype(np.float32)
        cov /= s * s
        # shading at pixel centres that see the garment (or whose samples do)
        shade_px = np.nonzero(hit_g | (cov > 0))[0]
        rgb = np.zeros((n, 3), np.float32)
        lit_list = [(lights.positions[j], lights.intensity[j]) for j in np.nonzero(lights.intensity.max(1) > 0)[0]]
        if shade_px.size:
            # pixels whose centre misses the garment but whose samples hit it: shade the nearest
            # garment point along the centre ray's neighbourhood by re-casting through the garment alone
            miss = shade_px[~hit_g[shade_px]]
            prim = g["prim"][shade_px].copy()
            u, v, t = g["u"][shade_px].copy(), g["v"][shade_px].copy(), g["t"][shade_px].copy()
            if miss.size:
                hh = cloth_only.intersect(o[miss], d[miss])
                j = np.searchsorted(shade_px, miss)
                ok = hh["prim"] >= 0
                prim[j[ok]], u[j[ok]], v[j[ok]], t[j[ok]] = hh["prim"][ok], hh["u"][ok], hh["v"][ok], hh["t"][ok]
                keep = np.ones(len(shade_px), bool)
                keep[j[~ok]] = False
                shade_px, prim, u, v, t = shade_px[keep], prim[keep], u[keep], v[keep], t[keep]
            f = garment.faces[prim]
            w0, w1, w2 = (1 - u - v)[:, None], u[:, None], v[:, None]
            p = o[shade_px] + d[shade_px] * t[:, None]
            nrm = gn[f[:, 0]] * w0 + gn[f[:, 1]] * w1 + gn[f[:, 2]] * w2
            nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
            view_dir = -d[shade_px] / np.linalg.norm(d[shade_px], axis=1, keepdims=True)
            flip = np.einsum("ij,ij->i", nrm, view_dir) < 0  # two-sided: the inside of a sleeve faces the camera
            nrm[flip] *= -1
            a_o = (ao[f[:, 0]] * w0[:, 0] + ao[f[:, 1]] * w1[:, 0] + ao[f[:, 2]] * w2[:, 0]).astype(np.float32)
            mat = params.material or garment.material
            alb = _albedo(garment, mat, texture, prim, u, v)
            sheen_col = np.float32(mat.sheen) * (0.5 + 0.5 * alb)
            rad = alb * np.asarray(lights.ambient, np.float32)[None] * a_o[:, None]
            n_v = np.clip(np.einsum("ij,ij->i", nrm, view_dir), 0, 1)
            for pos, inten in lit_list:
                to_l = np.asarray(pos, np.float32)[None] - p
                dist = np.linalg.norm(to_l, axis=1)
                ldir = to_l / np.maximum(dist, 1e-12)[:, None]
                n_l = np.einsum("ij,ij->i", nrm, ldir)
                lit = n_l > 0
                if lit.any():
                    li = np.nonzero(lit)[0]
                    blocked = scene.occluded(p[li] + nrm[li] * EPS, ldir[li], dist[li] - 2 * EPS)
                    lit[li[blocked]] = False
                e = np.where(lit, n_l / np.maximum(dist, 1e-12) ** 2, 0.0).astype(np.float32)
                hv = ldir + view_dir
                hv /= np.maximum(np.linalg.norm(hv, axis=1, keepdims=True), 1e-12)
                n_h = np.clip(np.einsum("ij,ij->i", nrm, hv), 0, 1)
                f_r = alb / np.pi + sheen_col * sheen_brdf(np.clip(n_l, 0, 1), n_v, n_h, mat.roughness)[:, None]
                rad += f_r * (np.asarray(inten, np.float32)[None] * e[:, None])
            rgb[shade_px] = rad
        # the garment's shadow on the body: direct light with and without the garment
        shade_b = np.ones(n, np.float32)
        bi = np.nonzero(hit_b)[0]
        if bi.size and lit_list:
            bn = vertex_normals(bv.astype(np.float64), rig.faces).astype(np.float32)
            f = rig.faces[g["prim"][bi]]
            uu, vv = g["u"][bi, None], g["v"][bi, None]
            nb = bn[f[:, 0]] * (1 - uu - vv) + bn[f[:, 1]] * uu + bn[f[:, 2]] * vv
            nb /= np.maximum(np.linalg.norm(nb, axis=1, keepdims=True), 1e-12)
            pb = o[bi] + d[bi] * g["t"][bi, None]
            with_g = np.zeros(len(bi), np.float32)
            without = np.zeros(len(bi), np.float32)
            for pos, inten in lit_list:
                to_l = np.asarray(pos, np.float32)[None] - pb
                dist = np.linalg.norm(to_l, axis=1)
                ldir = to_l / np.maximum(dist, 1e-12)[:, None]
                cos = np.einsum("ij,ij->i", nb, ldir)
                li = np.nonzero(cos > 0)[0]
                if not li.size:
                    continue
                e = (cos[li] / dist[li] ** 2) * float(np.asarray(inten).mean())
                org, dl, tl = pb[li] + nb[li] * EPS, ldir[li], dist[li] - 2 * EPS
                ob = body_only.occluded(org, dl, tl)
                # blocked with the garment = blocked by the body or by the garment: only the
                # rays the body leaves free are cast again, against the garment alone
                oa = ob.copy()
                free = np.nonzero(~ob)[0]
                if free.size:
                    oa[free] = cloth_only.occluded(org[free], dl[free], tl[free])
                without[li] += np.where(ob, 0.0, e)
                with_g[li] += np.where(oa, 0.0, e)
            shade_b[bi] = np.where(without > 1e-12, with_g / np.maximum(without, 1e-12), 1.0)
        # motion vectors of the garment point at each pixel centre
        motion = np.zeros((n, 2), np.float32)
        gi = np.nonzero(hit_g)[0]
        if previous is not None and gi.size and i > 0:
            prev_view = _view(camera, i - 1, params.scale)
            f = garment.faces[g["prim"][gi]]
            uu, vv = g["u"][gi, None], g["v"][gi, None]
            xp = np.asarray(previous.positions, np.float64)
            pp = xp[f[:, 0]] * (1 - uu - vv) + xp[f[:, 1]] * uu + xp[f[:, 2]] * vv
            motion[gi] = (np.stack([xs[gi] + 0.5, ys[gi] + 0.5], axis=1) - _project(prev_view, pp)).astype(np.float32)
    finally:
        scene.close()
        body_only.close()
        cloth_only.close()
    alpha = cov
    lin = np.concatenate([rgb * alpha[:, None], alpha[:, None]], axis=1).reshape(h, w, 4)
    srgb = linear_to_srgb8(rgb.reshape(h, w, 3)).astype(np.float32)
    srgb8 = np.concatenate([np.rint(srgb * alpha.reshape(h, w, 1)), np.rint(alpha.reshape(h, w, 1) * 255)], axis=2)
    part = np.full(n, -1, np.int8)
    if bi.size:
        f = rig.faces[g["prim"][bi]]
        bary = np.column_stack([1 - g["u"][bi] - g["v"][bi], g["u"][bi], g["v"][bi]])
        part[bi] = rig.body_part[f[np.arange(len(bi)), np.argmax(bary, axis=1)]]
    return GarmentLayer(
        box=(x0, y0, x1, y1), height=H, width=W,
        linear=lin.astype(np.float16), srgb=np.clip(srgb8, 0, 255).astype(np.uint8),
        depth=np.where(hit_g, g["t"], np.inf).astype(np.float32).reshape(h, w),
        motion=motion.reshape(h, w, 2),
        body_depth=np.where(hit_b, g["t"], np.inf).astype(np.float32).reshape(h, w),
        body_part=part.reshape(h, w), body_shade=shade_b.reshape(h, w).astype(np.float16), frame=i,
    )


# --------------------------------------------------------------------------------------
class TruthLightParams(TaskParams):
    frame: int = Field(ge=0)
    ambient: float = Field(default=0.05, ge=0, description="the synthetic scene's ambient radiance factor")


@task(version=1)
def truth_lights(plan: SequencePlan, params: TruthLightParams) -> Lights:
    """A synthetic sequence's true lights of one frame as a `Lights` (plan: the sequence plan,
    light_pos and light_rgb (N, K, 3))."""
    i = params.frame
    pos = np.asarray(plan.light_pos[i], np.float32)
    rgb = np.asarray(plan.light_rgb[i], np.float32)
    return Lights(positions=pos, intensity=rgb, ambient=np.full(3, params.ambient, np.float32),
                  centre=pos.mean(axis=0).astype(np.float32), valid=True, residual=0.0, points=0,
                  active=int((rgb.max(1) > 0).sum()), frame=i)



class TextureParams(TaskParams):
    max_size: int = Field(default=2048, ge=16, description="textures larger than this are scaled down [px]")


@task(version=1, libraries=("opencv-python-headless",))
def load_texture(image: str, params: TextureParams) -> np.ndarray:
    """A garment texture file (any image OpenCV reads, sRGB) as (h, w, 3) float32 linear RGB."""
    import cv2

    from tasks.render.color import srgb_to_linear

    img = cv2.imread(str(image), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(f"garment texture {image}: OpenCV could not read it as an image")
    h, w = img.shape[:2]
    if max(h, w) > params.max_size:
        k = params.max_size / max(h, w)
        img = cv2.resize(img, (max(1, round(w * k)), max(1, round(h * k))), interpolation=cv2.INTER_AREA)
    return srgb_to_linear(cv2.cvtColor(img, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0).astype(np.float32)


class PreviewParams(TaskParams):
    frame: int = Field(ge=0)


@task(version=1)
def layer_over(frame: np.ndarray, layer: GarmentLayer, params: PreviewParams) -> np.ndarray:
    """(H, W, 3) uint8: the garment layer laid over the frame (H, W, 3) uint8 (a preview; the
    compositing stage warps it to the actor first)."""
    H, W = frame.shape[:2]
    if (layer.height, layer.width) != (H, W):
        raise InputError(f"frame {params.frame}: the layer is {layer.height}x{layer.width}, the frame {H}x{W}")
    out = frame.astype(np.float32)
    x0, y0, x1, y1 = layer.box
    a = layer.srgb[..., 3:].astype(np.float32) / 255.0
    out[y0:y1, x0:x1] = layer.srgb[..., :3].astype(np.float32) + out[y0:y1, x0:x1] * (1.0 - a)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)
