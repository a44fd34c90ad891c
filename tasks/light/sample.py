"""Per-frame colour samples of the body's visible vertices (thesis §5.2.1).

For every vertex of the posed body: is it visible from the camera (an Embree ray from the
vertex to the camera centre meets nothing: the thesis' depth test against the rendered
depth, without rasterising), does its normal face the camera by more than alpha_min = 10°
(grazing vertices sit on the silhouette, where a slightly wrong body samples the
background), does it project inside the image and inside the actor's segmentation mask
(beyond the thesis: a fitted body that overhangs the actor would otherwise sample the
background). Its colour is the frame's bilinearly interpolated *linear* RGB at its
projection, unless a channel is near white (the sensor clipped it: under dynamic_light's
bright back light the rim of the body saturates). Every vertex also gets its ambient-occlusion ratio [PG04] in this frame:
hemisphere rays against the body (and the floor, where the world has one).

Where the pose detector's landmarks are given and `hand_px` is set (beyond the thesis; off by
default, see it), a hand the fitted body holds far from where the detector sees it is not
sampled in that frame: the silhouette cannot see a hand in front of the body, and on yoga the
fitted right wrist drifts 50-100 deg in the second half, its hand lying over the trousers
(34-75 px from the detected hand, the true hand 12-17 px), and that hand's samples were two
fifths of the fitted albedo's hue error.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from pydantic import Field

from schemas.errors import InputError
from schemas.params import TaskParams
from schemas.task import task
from tasks.body.joints import MAJOR_JOINTS
from tasks.body.keypoints import HAND_LANDMARKS, Keypoints, hand_uv
from tasks.camera import Camera
from tasks.render.color import srgb_to_linear
from tasks.render.embree import EPS, AOParams, Mesh, Scene, ambient_occlusion

#: linear value of each 8-bit sRGB level
_LINEAR8 = srgb_to_linear(np.arange(256, dtype=np.uint8)[:, None].repeat(3, 1))[:, 0].astype(np.float32)


@dataclass(frozen=True)
class PosedSurface:
    """A posed body surface: vertices, normals (V, 3) float32 [m] world, unit normals. Any
    artifact with these fields reads as one (the synthetic truth's BodyFrame, the fitted body)."""

    vertices: np.ndarray
    normals: np.ndarray


@dataclass(frozen=True)
class MeshTopology:
    """faces (F, 3) int32 of the body mesh (read from the synthetic RestBody or the fitting Rig)."""

    faces: np.ndarray


@dataclass(frozen=True)
class BodyParts:
    """body_part (V,) int8: each vertex's dominant major joint (index into MAJOR_JOINTS); read
    from the fitting Rig or the synthetic RestBody."""

    body_part: np.ndarray


@dataclass(frozen=True)
class ColorSamples:
    """One frame's samples over the body's V vertices.

    rgb (V, 3) float32 linear colour at the vertex's projection (0 where not valid);
    valid (V,) bool visible, not grazing, inside the image and the actor's mask;
    ao (V,) float32 ambient-occlusion ratio in [0, 1] of every vertex (valid or not);
    cos_view (V,) float32 cosine between the normal and the direction to the camera;
    frame: the frame index."""

    rgb: np.ndarray
    valid: np.ndarray
    ao: np.ndarray
    cos_view: np.ndarray
    frame: int


class SampleParams(TaskParams):
    frame: int = Field(ge=0)
    alpha_min_deg: float = Field(default=10.0, ge=0, lt=90, description="thesis §5.2.1: drop normals within this angle of perpendicular to the view")
    inside_mask: bool = Field(default=True, description="only sample where the actor's mask (eroded by mask_erode_px) covers the projection")
    mask_erode_px: int = Field(default=2, ge=0, description="erosion of the actor's mask at 1080p, scaled with the frame height [px]")
    ao: AOParams = Field(default=AOParams(rays=32, max_dist=0.4), description="ambient occlusion: cosine-weighted rays, occluders within max_dist [m]")
    floor: bool = Field(default=False, description="the world has a floor at z = 0 (it occludes ambient light too)")
    hand_px: float = Field(default=0.0, ge=0, description=(
        "with the detector's landmarks: a hand whose vertices' centre projects farther than this [px at 1080p, scaled "
        "with the frame height] from the detected hand (the mean of its index and pinky landmarks, both seen) is not "
        "sampled in that frame (0: off, the default). On yoga the true hands lie 12-17 px from the detected ones "
        "(median). At 30, on the fitted body: yoga hue 4.8 -> 3.2 %, saturation 9.5 -> 8.1 %, the lights as before; "
        "dynamic_light hue 6.2 -> 3.9 %, but its circling light is then no longer followed (direction 21 -> 39 deg, "
        "azimuth correlation 0.91 -> -0.47), so it stays off until that is understood"))
    saturated: float = Field(default=0.95, gt=0, le=1, description=(
        "drop samples with a linear channel at or above this (sRGB ~250 of 255): a clipped pixel's colour is not the surface's"))


def check_surface(surface: PosedSurface, faces: np.ndarray, what: str = "body") -> None:
    v, n, f = surface.vertices, surface.normals, faces
    if v.ndim != 2 or v.shape[1] != 3 or n.shape != v.shape:
        raise InputError(f"{what}: vertices and normals must both be (V, 3), got {v.shape} and {n.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or (f.size and (f.min() < 0 or f.max() >= len(v))):
        raise InputError(f"{what}: faces must be (F, 3) indices into {len(v)} vertices, got {f.shape} (max {f.max() if f.size else None})")
    if not np.isfinite(v).all():
        raise InputError(f"{what}: vertices must be finite, got {int((~np.isfinite(v)).any(1).sum())} non-finite rows")


def floor_mesh(vertices: np.ndarray, margin: float = 4.0) -> Mesh:
    """A square of the plane z = 0 under the body, `margin` [m] beyond it on every side."""
    lo, hi = vertices[:, :2].min(0) - margin, vertices[:, :2].max(0) + margin
    v = np.array([[lo[0], lo[1], 0], [hi[0], lo[1], 0], [hi[0], hi[1], 0], [lo[0], hi[1], 0]], np.float32)
    return Mesh(v, np.array([[0, 1, 2], [0, 2, 3]], np.int32), albedo=np.full((4, 3), 0.5, np.float32))


def camera_centre(camera: Camera, frame: int) -> np.ndarray:
    """(3,) float64 world position of the camera of `frame`."""
    return -camera.R[frame].T @ camera.t[frame]


def visible_vertices(vertices: np.ndarray, normals: np.ndarray, faces: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """(V,) bool: nothing of the mesh lies between each vertex and the camera centre (3,)."""
    to_cam = centre[None].astype(np.float32) - vertices
    dist = np.linalg.norm(to_cam, axis=1)
    d = to_cam / np.maximum(dist, 1e-12)[:, None]
    scene = Scene([Mesh(vertices, faces, albedo=np.zeros_like(vertices))], threads=1)
    try:
        start = vertices + normals * np.float32(EPS * 10)
        blocked = scene.occluded(start, d, np.maximum(dist - EPS * 20, 0).astype(np.float32))
    finally:
        scene.close()
    return ~blocked


def bilinear_linear(frame: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Linear RGB (P, 3) float32 of an (H, W, 3) uint8 sRGB frame at pixel positions xy (P, 2)
    (pixel (0, 0)'s centre at (0.5, 0.5)); positions are clamped to the image."""
    H, W = frame.shape[:2]
    x = np.clip(xy[:, 0] - 0.5, 0, W - 1)
    y = np.clip(xy[:, 1] - 0.5, 0, H - 1)
    x0, y0 = np.minimum(np.floor(x).astype(int), W - 2), np.minimum(np.floor(y).astype(int), H - 2)
    x0, y0 = np.maximum(x0, 0), np.maximum(y0, 0)
    fx, fy = (x - x0)[:, None].astype(np.float32), (y - y0)[:, None].astype(np.float32)
    x1, y1 = np.minimum(x0 + 1, W - 1), np.minimum(y0 + 1, H - 1)
    c = lambda yy, xx: _LINEAR8[frame[yy, xx]]  # noqa: E731
    return ((c(y0, x0) * (1 - fx) + c(y0, x1) * fx) * (1 - fy) + (c(y1, x0) * (1 - fx) + c(y1, x1) * fx) * fy).astype(np.float32)


def misplaced_hands(vertices: np.ndarray, parts: np.ndarray, keypoints: Keypoints, camera: Camera, frame: int,
                    tolerance_px: float) -> np.ndarray:
    """(V,) bool: the vertices of each hand (body part wrist.L / wrist.R of `parts` (V,)) whose
    centre, vertices (V, 3) [m] projected by the camera of `frame`, lies farther than
    tolerance_px [px] from the detector's hand: the mean of the hand's index and pinky
    landmarks (source-resolution pixels, like the camera's), both with visibility >= 0.5.
    A hand the detector does not see is kept."""
    out = np.zeros(len(vertices), bool)
    seen, conf = hand_uv(keypoints, 0.5)
    for (joint, _), at, c in zip(HAND_LANDMARKS, seen, conf):
        hand = parts == MAJOR_JOINTS.index(joint)
        if not hand.any() or c == 0:
            continue
        uv, z = camera.project(vertices[hand].astype(np.float64).mean(axis=0, keepdims=True), frame)
        if z[0] > 0 and np.linalg.norm(uv[0] - at) > tolerance_px:
            out |= hand
    return out


@task(version=1, libraries=("embreex", "opencv-python-headless"))
def sample_colors(frame: np.ndarray, mask: np.ndarray, body: PosedSurface, topology: MeshTopology, camera: Camera,
                  params: SampleParams, keypoints: Keypoints | None = None, parts: BodyParts | None = None) -> ColorSamples:
    """Colour samples of the body's vertices in one frame.

    frame (H, W, 3) uint8 sRGB; mask (H, W) bool the actor's silhouette; body: the posed
    surface of this frame; topology: its faces; camera: the sequence's cameras; keypoints
    (the detector's landmarks of this frame) and parts (the body's vertex parts), both or
    neither: a hand held far from the detected one is not sampled (`misplaced_hands`)."""
    i = params.frame
    if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
        raise InputError(f"frame {i}: must be (H, W, 3) uint8, got {frame.shape} {frame.dtype}")
    if mask.shape != frame.shape[:2]:
        raise InputError(f"frame {i}: mask must be {frame.shape[:2]} like the frame, got {mask.shape}")
    if (camera.height, camera.width) != frame.shape[:2]:
        raise InputError(f"frame {i}: the camera is {camera.width}x{camera.height}, the frame {frame.shape[1]}x{frame.shape[0]}")
    check_surface(body, topology.faces, f"frame {i} body")
    v = body.vertices.astype(np.float32)
    n = body.normals.astype(np.float32)
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    centre = camera_centre(camera, i)
    to_cam = centre[None] - v.astype(np.float64)
    cos_view = (np.einsum("ij,ij->i", n, to_cam) / np.maximum(np.linalg.norm(to_cam, axis=1), 1e-12)).astype(np.float32)
    uv, z = camera.project(v, i)
    H, W = frame.shape[:2]
    inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    facing = cos_view > np.sin(np.radians(params.alpha_min_deg))
    valid = inside & facing
    if valid.any():
        cand = np.nonzero(valid)[0]
        vis = visible_vertices(v, n, topology.faces, centre)
        valid[cand] = vis[cand]
    if (keypoints is None) != (parts is None):
        raise InputError(f"frame {i}: the hands are checked with both the landmarks and the body parts, got only "
                         f"{'the landmarks' if parts is None else 'the body parts'}")
    if keypoints is not None and params.hand_px > 0 and valid.any():
        if parts.body_part.shape != (len(v),):
            raise InputError(f"frame {i}: the body parts cover {parts.body_part.shape}, the body has {len(v)} vertices")
        valid &= ~misplaced_hands(v, parts.body_part, keypoints, camera, i, params.hand_px * H / 1080)
    if params.inside_mask and valid.any():
        r = int(round(params.mask_erode_px * H / 1080))
        m = mask.astype(np.uint8)
        if r > 0:
            m = cv2.erode(m, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1)))
        cand = np.nonzero(valid)[0]
        px = np.clip(np.floor(uv[cand]).astype(int), 0, [W - 1, H - 1])
        valid[cand] = m[px[:, 1], px[:, 0]] > 0
    rgb = np.zeros((len(v), 3), np.float32)
    if valid.any():
        cand = np.nonzero(valid)[0]
        rgb[cand] = bilinear_linear(frame, uv[cand])
        clipped = rgb[cand].max(1) >= params.saturated  # the sensor clipped: the true colour is unknown
        valid[cand[clipped]] = False
        rgb[cand[clipped]] = 0.0
    occluders = [Mesh(v, topology.faces, albedo=np.zeros_like(v))] + ([floor_mesh(v)] if params.floor else [])
    ao = ambient_occlusion(v, n, occluders, params.ao.model_copy(update={"seed": params.ao.seed + i}))
    return ColorSamples(rgb=rgb, valid=valid, ao=ao, cos_view=cos_view, frame=i)
