"""Checking the recovered scene: the body re-rendered under the recovered lights, pictures of
the lights and of the albedo, and the truth the evaluation compares against."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from pydantic import Field

from schemas.errors import InputError
from schemas.params import TaskParams
from schemas.task import task
from tasks.camera import Camera
from tasks.light.albedo import Albedo
from tasks.light.illum import LUMA, Lights, light_groups
from tasks.light.sample import ColorSamples, MeshTopology, PosedSurface, check_surface
from tasks.metrics import psnr
from tasks.render.color import linear_to_srgb8
from tasks.render.embree import Mesh, PointLight, RenderParams, View, render


@dataclass(frozen=True)
class Relit:
    """The body re-rendered under a frame's recovered lights, at `scale` of the frame's size.

    image (h, w, 3) uint8 sRGB: the frame with the re-rendered body over it; body (h, w) bool
    where the body covers the whole pixel and the actor's mask agrees (the compared region);
    psnr: PSNR [dB] of the re-rendered body against the frame over that region."""

    image: np.ndarray
    body: np.ndarray
    psnr: float


class RelightParams(TaskParams):
    frame: int = Field(ge=0)
    scale: float = Field(default=0.5, gt=0, le=1, description="render at this fraction of the frame's size")
    spp: int = Field(default=4, ge=1, description="samples per pixel (a square number)")


def light_list(lights: Lights) -> list[PointLight]:
    on = np.nonzero(lights.intensity.max(1) > 0)[0]
    return [PointLight(lights.positions[j], lights.intensity[j]) for j in on]


@task(version=1, libraries=("embreex", "opencv-python-headless"))
def relight_frame(frame: np.ndarray, mask: np.ndarray, body: PosedSurface, topology: MeshTopology, albedo: Albedo,
                  lights: Lights, samples: ColorSamples, camera: Camera, params: RelightParams) -> Relit:
    """Render the body with its albedo under `lights` (shadows, the per-vertex ambient occlusion
    of `samples`) and compare it with the frame (H, W, 3) uint8 inside the actor's mask (H, W)."""
    i = params.frame
    check_surface(body, topology.faces, f"frame {i} body")
    H, W = frame.shape[:2]
    if mask.shape != (H, W):
        raise InputError(f"frame {i}: mask must be {(H, W)} like the frame, got {mask.shape}")
    w, h = max(1, round(W * params.scale)), max(1, round(H * params.scale))
    K = camera.K[i].copy()
    K[:2] *= np.array([[w / W], [h / H]])
    view = View(K, camera.R[i], camera.t[i], w, h)
    mesh = Mesh(body.vertices, topology.faces, normals=body.normals, albedo=np.clip(albedo.rgb, 0, None), ao=samples.ao)
    amb = tuple(float(a) for a in lights.ambient)
    res = render([mesh], light_list(lights), view, RenderParams(spp=params.spp, ambient=amb, seed=i))
    small = cv2.resize(frame, (w, h), interpolation=cv2.INTER_AREA)
    actor = cv2.resize(mask.astype(np.uint8), (w, h), interpolation=cv2.INTER_AREA) > 0
    region = (res.alpha >= 0.999) & actor
    rgb = res.rgb
    a = res.alpha[..., None]
    image = np.clip(np.rint(rgb * a + small * (1 - a)), 0, 255).astype(np.uint8)
    value = psnr(rgb, small, region) if region.any() else 0.0
    return Relit(image=image, body=region, psnr=round(min(value, 99.0), 4))


def light_map(lights: Lights, R: np.ndarray, size: int = 160, truth: np.ndarray | None = None) -> np.ndarray:
    """(size, size, 3) uint8: the candidate hemisphere as the camera sees it (orthographic),
    each active light a dot in its colour, sized by the light it sheds on the body's centre
    (intensity / distance^2) (a ring when it lies behind
    the body's centre, seen from the camera); grey dots are the candidates;
    `truth` (K, 3) directions are drawn as white rings."""
    img = np.full((size, size, 3), 20, np.uint8)
    c, rad = size / 2, size / 2 - 6
    cv2.circle(img, (int(c), int(c)), int(rad), (70, 70, 70), 1, cv2.LINE_AA)
    def px(d: np.ndarray) -> tuple[int, int]:
        cam = R @ d
        return int(round(c + rad * cam[0])), int(round(c + rad * cam[1]))
    dirs = lights.directions().astype(np.float64)
    for d in dirs:
        cv2.circle(img, px(d), 1, (60, 60, 60), -1)
    lum = (lights.intensity @ LUMA) / np.maximum(((lights.positions - lights.centre[None]) ** 2).sum(1), 1e-12)
    if lum.max() > 0:
        for j in np.argsort(lum):
            if lum[j] <= 0:
                continue
            col = lights.intensity[j] / max(float(lights.intensity[j].max()), 1e-12)
            r = 2 + int(round(8 * np.sqrt(lum[j] / lum.max())))
            behind = (R @ dirs[j])[2] > 0  # farther from the camera than the body: a ring
            cv2.circle(img, px(dirs[j]), r, tuple(int(v) for v in linear_to_srgb8(col)), 2 if behind else -1, cv2.LINE_AA)
    for d in ([] if truth is None else truth):
        cv2.circle(img, px(np.asarray(d, np.float64) / np.linalg.norm(d)), 11, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def albedo_views(vertices: np.ndarray, faces: np.ndarray, albedo_rgb: np.ndarray, height: int = 400) -> np.ndarray:
    """(height, width, 3) uint8: the body with its albedo (no shading) from the front and the back."""
    v = np.asarray(vertices, np.float64)
    lo, hi = v.min(0), v.max(0)
    centre = (lo + hi) / 2
    extent = float(max(hi[2] - lo[2], hi[0] - lo[0], hi[1] - lo[1]))
    w = int(round(height * 0.55))
    out = []
    for side in (-1.0, 1.0):  # the front faces -y (toward the default camera)
        eye = centre + np.array([0.0, side * 4.0 * extent, 0.0])
        fwd = (centre - eye) / np.linalg.norm(centre - eye)
        right = np.cross(fwd, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        down = np.cross(fwd, right)
        R = np.stack([right, down, fwd])
        f = height / (1.1 * extent) * 4.0 * extent
        K = np.array([[f, 0, w / 2], [0, f, height / 2], [0, 0, 1.0]])
        res = render([Mesh(v.astype(np.float32), faces, albedo=np.clip(albedo_rgb, 0, 1))], [], View(K, R, -R @ eye, w, height),
                     RenderParams(spp=4, ambient=(1.0, 1.0, 1.0), background=(0.02, 0.02, 0.02)))
        out.append(res.rgb)
    return np.concatenate(out, axis=1)


def true_dominant(positions: np.ndarray, intensity: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """(3,) unit direction from `centre` to the light (K, 3 positions, K, 3 intensities) that
    gives it the most luminous irradiance (intensity / distance^2)."""
    d = np.asarray(positions, np.float64) - np.asarray(centre, np.float64)[None]
    dist2 = (d**2).sum(1)
    k = int(np.argmax((np.asarray(intensity, np.float64) @ LUMA) / np.maximum(dist2, 1e-12)))
    return (d[k] / np.sqrt(dist2[k])).astype(np.float32)


def matched_lights_error_deg(lights: Lights, positions: np.ndarray, intensity: np.ndarray, min_share: float = 0.1,
                             cone_deg: float = 25.0) -> float:
    """Angle [deg] between the recovered and the true lights as sets (beyond the dominant
    light, which is ill-posed where two lights shine about equally bright): the mean of
    (a) over the true lights (K, 3 positions, K, 3 intensities), weighted by the luminous
    irradiance each gives the body's centre, the angle to the nearest recovered light, and
    (b) over the recovered lights (light_groups within `cone_deg`) with at least `min_share`
    of the recovered luminance, weighted by it, the angle to the nearest true light. 180 when
    nothing was recovered."""
    rec, power = light_groups(lights, cone_deg)
    if len(rec) == 0:
        return 180.0
    rec, power = rec.astype(np.float64), power.astype(np.float64)
    strong = power >= min_share * power.sum()
    rec, u = rec[strong], power[strong] / power[strong].sum()
    d = np.asarray(positions, np.float64) - lights.centre.astype(np.float64)[None]
    dist2 = (d ** 2).sum(1)
    tru = d / np.sqrt(dist2)[:, None]
    w = (np.asarray(intensity, np.float64) @ LUMA) / np.maximum(dist2, 1e-12)
    w = w / w.sum()
    ang = np.degrees(np.arccos(np.clip(tru @ rec.T, -1.0, 1.0)))  # (K, strong)
    return float(0.5 * ((w * ang.min(1)).sum() + (u * ang.min(0)).sum()))


def unwrap_azimuth(directions: np.ndarray) -> np.ndarray:
    """(N,) unwrapped azimuth [rad] about the world's vertical of (N, 3) directions."""
    d = np.asarray(directions, np.float64)
    return np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
