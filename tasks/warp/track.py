"""Pixel trajectories from a fit keyframe (thesis §6.2.2, Fig. 6.4).

At a keyframe k, tracks are seeded on a regular grid over the actor's silhouette
(segmentation mask). The actor's trajectory T_I(x, y, t) is the seed moved along the video's
flow frame by frame (forward for t > k, backward for t < k); a track dies the first time the
forward-backward check fails (occlusion, a flow error) or it leaves the actor's silhouette,
and stays dead. None of this depends on the garment, so re-simulating the garment (a pose
edit) leaves the tracks as they were. `anchor_tracks` then finds, for every seed where the
garment is visible at the keyframe (layer alpha > 0.5), the garment surface point it sees
(triangle and barycentric coordinates, by casting its ray against the garment at frame k), so
the body model's trajectory T_B(x, y, t) is that surface point projected at frame t: exact,
no accumulation. Seeds off the garment are carried along but never used.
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

__all__ = ["AnchorParams", "Anchors", "SeedParams", "TrackParams", "Tracks", "advance_tracks", "anchor_tracks", "body_trajectory",
           "seed_tracks"]


@dataclass(frozen=True)
class Tracks:
    """N trajectories seeded at keyframe `key`, at frame `frame`.

    origin (N, 2) float32: the seed pixel centres [full-size px] at the keyframe; position
    (N, 2) float32: where the actor's point is at `frame` (T_I); alive (N,) bool."""

    key: int
    frame: int
    origin: np.ndarray
    position: np.ndarray
    alive: np.ndarray


@dataclass(frozen=True)
class Anchors:
    """The garment surface point each of a keyframe's N seeds sees there: prim (N,) int32 the
    garment triangle (-1: the seed does not see the garment), bary (N, 3) float32 its
    barycentric coordinates."""

    key: int
    prim: np.ndarray
    bary: np.ndarray


class SeedParams(TaskParams):
    frame: int = Field(ge=0, description="the keyframe")
    spacing: int = Field(default=4, ge=1, description="seed grid step [px] (the grid is aligned to the frame's corner)")


class AnchorParams(TaskParams):
    frame: int = Field(ge=0, description="the keyframe")
    min_alpha: float = Field(default=0.5, gt=0, le=1, description="a seed anchors where the garment covers at least this much of its pixel")
    depth_tol: float = Field(default=0.01, gt=0, description="a seed's garment hit must lie this close [m] to the layer's depth")


class TrackParams(TaskParams):
    frame: int = Field(ge=0, description="the frame the tracks move to")
    direction: str = Field(pattern="^(forward|backward)$")
    fb_tol: float = Field(default=1.0, gt=0, description="forward-backward check: allowed round-trip error [px] ...")
    fb_rel: float = Field(default=0.05, ge=0, description="... plus this fraction of the displacement")
    mask_margin: int = Field(default=3, ge=0, description="a track may stray this far [px] outside the actor's silhouette")


@task(version=2)
def seed_tracks(mask: np.ndarray, params: SeedParams) -> Tracks:
    """Tracks seeded at keyframe `params.frame` on every `spacing`-th pixel of the actor's
    silhouette there (mask (H, W) bool)."""
    mask = np.asarray(mask)
    if mask.ndim != 2 or mask.dtype != bool:
        raise InputError(f"seed_tracks at keyframe {params.frame}: the mask must be (H, W) bool, got {mask.shape} {mask.dtype}")
    c = params.spacing
    ys, xs = np.nonzero(mask[::c, ::c])
    xy = np.stack([xs * c + 0.5, ys * c + 0.5], axis=1).astype(np.float32)
    return Tracks(key=params.frame, frame=params.frame, origin=xy, position=xy.copy(), alive=np.ones(len(xy), bool))


@task(version=1, libraries=("embreex",))
def anchor_tracks(tracks: Tracks, layer: GarmentLayer, state: ClothState, garment: Garment, camera: Camera,
                  params: AnchorParams) -> Anchors:
    """The garment surface point each seed of keyframe `params.frame` sees there (tracks: the
    seeds, at the keyframe; layer: its garment layer; state: the garment there): a ray through
    the seed's pixel centre cast against the garment, kept where the layer shows the garment at
    that pixel (alpha >= min_alpha) and the hit lies at the layer's depth."""
    from tasks.cloth.render import _view
    from tasks.render.embree import Mesh, Scene, camera_rays

    k = params.frame
    if tracks.key != k or tracks.frame != k:
        raise InputError(f"anchor_tracks: keyframe {k} got the tracks of keyframe {tracks.key} at frame {tracks.frame}")
    if layer.frame != k or state.frame not in (k, -1):  # -1: the drape, the state of the first frame
        raise InputError(f"anchor_tracks: keyframe {k} got the layer of frame {layer.frame} and the state of frame {state.frame}")
    n = len(tracks.origin)
    prim = np.full(n, -1, np.int32)
    bary = np.zeros((n, 3), np.float32)
    x0, y0, x1, y1 = layer.box
    xy = np.asarray(tracks.origin, np.float32)
    ix, iy = np.floor(xy[:, 0]).astype(int), np.floor(xy[:, 1]).astype(int)
    inb = (ix >= x0) & (ix < x1) & (iy >= y0) & (iy < y1)
    j = np.flatnonzero(inb)
    j = j[layer.linear[iy[j] - y0, ix[j] - x0, 3].astype(np.float32) >= params.min_alpha]
    if len(j):
        x = np.asarray(state.positions, np.float32)
        scene = Scene([Mesh(x, garment.faces, albedo=np.zeros_like(x))])
        try:
            o, d = camera_rays(_view(camera, k, 1.0), xy[j])
            hit = scene.intersect(o, d)
        finally:
            scene.close()
        z = layer.depth[iy[j] - y0, ix[j] - x0]
        keep = (hit["prim"] >= 0) & (np.abs(hit["t"] - z) < params.depth_tol)
        jj = j[keep]
        prim[jj] = hit["prim"][keep].astype(np.int32)
        bary[jj] = np.stack([1 - hit["u"][keep] - hit["v"][keep], hit["u"][keep], hit["v"][keep]], axis=1)
    return Anchors(key=k, prim=prim, bary=bary)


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
    return Tracks(key=tracks.key, frame=t, origin=tracks.origin, position=pos, alive=alive)


def body_trajectory(anchors: Anchors, state: ClothState, garment: Garment, camera: Camera, layer: GarmentLayer,
                    depth_tol: float = 0.02, min_alpha: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """T_B at the layer's frame: where each seed's garment surface point projects (N, 2) [px],
    and whether it is visible there (N,) bool (anchored, in front, in the frame, covered by the
    garment; seeds without an anchor get NaN positions and False)."""
    if state.frame not in (layer.frame, -1):
        raise InputError(f"body_trajectory: the state is of frame {state.frame}, the layer of frame {layer.frame}")
    n = len(anchors.prim)
    uv_all = np.full((n, 2), np.nan, np.float32)
    vis = np.zeros(n, bool)
    a = np.flatnonzero(anchors.prim >= 0)
    if not len(a):
        return uv_all, vis
    x = np.asarray(state.positions, np.float64)
    f = garment.faces[anchors.prim[a]]
    b = anchors.bary[a].astype(np.float64)
    pts = x[f[:, 0]] * b[:, :1] + x[f[:, 1]] * b[:, 1:2] + x[f[:, 2]] * b[:, 2:3]
    uv, z = camera.project(pts, layer.frame)
    x0, y0, x1, y1 = layer.box
    ix, iy = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
    ok = (ix >= x0) & (ix < x1) & (iy >= y0) & (iy < y1)
    j = np.nonzero(ok)[0]
    if j.size:
        li, lj = iy[j] - y0, ix[j] - x0
        vis[a[j]] = (layer.linear[li, lj, 3].astype(np.float32) >= min_alpha) & (np.abs(layer.depth[li, lj] - z[j]) < depth_tol)
    uv_all[a] = uv
    return uv_all, vis
