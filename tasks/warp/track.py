"""Pixel trajectories from a fit keyframe (thesis §6.2.2, Fig. 6.4).

At a keyframe k, tracks are seeded on a regular grid over the pixels where the garment is
visible (layer alpha > 0.5) and the actor is (segmentation mask). Each seed remembers the
garment surface point it sees (triangle and barycentric coordinates, by casting its ray
against the garment at frame k), so the body model's trajectory T_B(x, y, t) is that surface
point projected at frame t: exact, no accumulation. The actor's trajectory T_I(x, y, t) is
the seed moved along the video's flow frame by frame (forward for t > k, backward for t < k);
a track dies the first time the forward-backward check fails (occlusion, a flow error) or
it leaves the actor's silhouette, and stays dead.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import Field

from schemas.errors import InputError
from schemas.params import TaskParams
from schemas.task import task
from tasks.camera import Camera
from tasks.cloth.garment import Garment
from tasks.cloth.render import GarmentLayer
from tasks.cloth.sim import ClothState
from tasks.warp.flow import FlowPair, sample

__all__ = ["SeedParams", "TrackParams", "Tracks", "advance_tracks", "body_trajectory", "seed_tracks"]


@dataclass(frozen=True)
class Tracks:
    """N trajectories seeded at keyframe `key`, at frame `frame`.

    origin (N, 2) float32: the seed pixel centres [full-size px] at the keyframe; position
    (N, 2) float32: where the actor's point is at `frame` (T_I); alive (N,) bool; prim (N,)
    int32 and bary (N, 3) float32: the garment surface point each seed saw at the keyframe."""

    key: int
    frame: int
    origin: np.ndarray
    position: np.ndarray
    alive: np.ndarray
    prim: np.ndarray
    bary: np.ndarray


class SeedParams(TaskParams):
    frame: int = Field(ge=0, description="the keyframe")
    spacing: int = Field(default=4, ge=1, description="seed grid step [px]")
    min_alpha: float = Field(default=0.5, gt=0, le=1, description="seeds where the garment covers at least this much of the pixel")
    depth_tol: float = Field(default=0.01, gt=0, description="a seed's garment hit must lie this close [m] to the layer's depth")


class TrackParams(TaskParams):
    frame: int = Field(ge=0, description="the frame the tracks move to")
    direction: str = Field(pattern="^(forward|backward)$")
    fb_tol: float = Field(default=1.0, gt=0, description="forward-backward check: allowed round-trip error [px] ...")
    fb_rel: float = Field(default=0.05, ge=0, description="... plus this fraction of the displacement")
    mask_margin: int = Field(default=3, ge=0, description="a track may stray this far [px] outside the actor's silhouette")


@task(version=1, libraries=("embreex",))
def seed_tracks(layer: GarmentLayer, state: ClothState, garment: Garment, mask: np.ndarray, camera: Camera,
                params: SeedParams) -> Tracks:
    """Tracks seeded at keyframe `params.frame` (layer: its garment layer; state: the garment
    there; mask (H, W) bool: the actor's silhouette)."""
    from tasks.cloth.render import _view
    from tasks.render.embree import Mesh, Scene, camera_rays

    k = params.frame
    if layer.frame != k or state.frame not in (k, -1):  # -1: the drape, the state of the first frame
        raise InputError(f"seed_tracks: keyframe {k} got the layer of frame {layer.frame} and the state of frame {state.frame}")
    if mask.shape != (layer.height, layer.width):
        raise InputError(f"seed_tracks: the mask is {mask.shape}, the frame {(layer.height, layer.width)}")
    x0, y0, x1, y1 = layer.box
    alpha = layer.linear[..., 3].astype(np.float32)
    ys, xs = np.mgrid[y0:y1:params.spacing, x0:x1:params.spacing]
    ys, xs = ys.ravel(), xs.ravel()
    ok = (alpha[ys - y0, xs - x0] >= params.min_alpha) & mask[ys, xs]
    ys, xs = ys[ok], xs[ok]
    xy = np.stack([xs + 0.5, ys + 0.5], axis=1).astype(np.float32)
    prim = np.zeros(0, np.int32)
    bary = np.zeros((0, 3), np.float32)
    if len(xy):
        x = np.asarray(state.positions, np.float32)
        scene = Scene([Mesh(x, garment.faces, albedo=np.zeros_like(x))])
        try:
            o, d = camera_rays(_view(camera, k, 1.0), xy)
            hit = scene.intersect(o, d)
        finally:
            scene.close()
        z = layer.depth[ys - y0, xs - x0]
        keep = (hit["prim"] >= 0) & (np.abs(hit["t"] - z) < params.depth_tol)
        xy = xy[keep]
        prim = hit["prim"][keep].astype(np.int32)
        bary = np.stack([1 - hit["u"][keep] - hit["v"][keep], hit["u"][keep], hit["v"][keep]], axis=1).astype(np.float32)
    return Tracks(key=k, frame=k, origin=xy, position=xy.copy(), alive=np.ones(len(xy), bool), prim=prim, bary=bary)


@task(version=1, libraries=("opencv-python-headless",))
def advance_tracks(tracks: Tracks, flow: FlowPair, mask: np.ndarray, params: TrackParams) -> Tracks:
    """The tracks one frame on (forward: from the previous frame to t with the pair ending at
    t; backward: from the next frame to t with the pair ending there); mask (H, W) bool: the
    actor at frame t."""
    t = params.frame
    fwd = params.direction == "forward"
    want = (flow.previous, flow.frame) if fwd else (flow.frame, flow.previous)
    if (tracks.frame, t) != want:
        raise InputError(f"advance_tracks ({params.direction} to frame {t}): the tracks are at frame {tracks.frame}, "
                         f"the flow pair runs {flow.previous} -> {flow.frame}")
    p = np.asarray(tracks.position, np.float32)
    alive = np.asarray(tracks.alive, bool).copy()
    go, back = (flow.forward, flow.backward) if fwd else (flow.backward, flow.forward)
    d, inside = sample(go, flow.box, p)
    q = p + d
    r, inside2 = sample(back, flow.box, q)
    err = np.linalg.norm(d + r, axis=1)
    alive &= inside & inside2 & (err <= params.fb_tol + params.fb_rel * np.linalg.norm(d, axis=1))
    H, W = mask.shape
    if params.mask_margin:
        import cv2

        k = 2 * params.mask_margin + 1
        grown = cv2.dilate(mask.astype(np.uint8), np.ones((k, k), np.uint8)).astype(bool)
    else:
        grown = mask
    ix = np.clip(np.floor(q[:, 0]).astype(int), 0, W - 1)
    iy = np.clip(np.floor(q[:, 1]).astype(int), 0, H - 1)
    alive &= (q[:, 0] >= 0) & (q[:, 0] < W) & (q[:, 1] >= 0) & (q[:, 1] < H) & grown[iy, ix]
    pos = np.where(alive[:, None], q, p).astype(np.float32)
    return Tracks(key=tracks.key, frame=t, origin=tracks.origin, position=pos, alive=alive, prim=tracks.prim, bary=tracks.bary)


def body_trajectory(tracks: Tracks, state: ClothState, garment: Garment, camera: Camera, layer: GarmentLayer,
                    depth_tol: float = 0.02, min_alpha: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """T_B at the layer's frame: where each track's garment surface point projects (N, 2) [px],
    and whether it is visible there (N,) bool (in front, in the frame, covered by the garment)."""
    if state.frame not in (layer.frame, -1):
        raise InputError(f"body_trajectory: the state is of frame {state.frame}, the layer of frame {layer.frame}")
    x = np.asarray(state.positions, np.float64)
    f = garment.faces[tracks.prim]
    b = tracks.bary.astype(np.float64)
    pts = x[f[:, 0]] * b[:, :1] + x[f[:, 1]] * b[:, 1:2] + x[f[:, 2]] * b[:, 2:3]
    if not len(pts):
        return np.zeros((0, 2), np.float32), np.zeros(0, bool)
    uv, z = camera.project(pts, layer.frame)
    x0, y0, x1, y1 = layer.box
    ix, iy = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
    ok = (ix >= x0) & (ix < x1) & (iy >= y0) & (iy < y1)
    vis = np.zeros(len(pts), bool)
    j = np.nonzero(ok)[0]
    if j.size:
        li, lj = iy[j] - y0, ix[j] - x0
        vis[j] = (layer.linear[li, lj, 3].astype(np.float32) >= min_alpha) & (np.abs(layer.depth[li, lj] - z[j]) < depth_tol)
    return uv.astype(np.float32), vis
