"""The synthetic world: a procedural room, clothing drawn as albedo regions, a loose shirt.

Colours are given in sRGB (what a person picks) and stored as linear albedo.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from pydantic import Field

from schemas.params import TaskParams
from schemas.task import task
from tasks.body.joints import joint_index
from tasks.render.color import rgb_to_hsv, srgb_to_linear

#: Clothing region labels of a vertex.
REGIONS: tuple[str, ...] = ("skin", "hair", "shirt", "legs", "shoes")


@dataclass(frozen=True)
class Room:
    """A floor (z = 0) and two walls, textured. For each surface: vertices (4, 3) float32 [m],
    faces (2, 3) int32, uv (4, 2) float32, texture (h, w, 3) float32 linear albedo."""

    floor_vertices: np.ndarray
    floor_uv: np.ndarray
    floor_texture: np.ndarray
    wall_vertices: np.ndarray
    wall_uv: np.ndarray
    wall_texture: np.ndarray
    side_vertices: np.ndarray
    side_uv: np.ndarray
    faces: np.ndarray


class RoomParams(TaskParams):
    size: float = Field(default=8.0, gt=1, description="floor side [m]")
    back_wall_y: float = Field(default=2.5, description="the back wall's plane y [m] (the camera looks along +y)")
    side_wall_x: float = Field(default=-3.0, description="a side wall's plane x [m]")
    height: float = Field(default=3.0, gt=0)
    texture_px: int = Field(default=512, ge=32)
    floor_srgb: tuple[float, float, float] = (0.55, 0.38, 0.24)
    wall_srgb: tuple[float, float, float] = (0.78, 0.76, 0.70)
    seed: int = 0


def _noise(rng: np.random.Generator, n: int, scales: tuple[int, ...]) -> np.ndarray:
    """Smooth value noise in [-1, 1] on an (n, n) grid, summed over octaves."""
    out = np.zeros((n, n), np.float32)
    for i, s in enumerate(scales):
        g = rng.standard_normal((s, s)).astype(np.float32)
        out += cv2.resize(g, (n, n), interpolation=cv2.INTER_CUBIC) / (2**i)
    return out / max(1e-6, np.abs(out).max())


@task(version=1, libraries=("opencv-python-headless",))
def build_room(params: RoomParams) -> Room:
    """Wooden planks on the floor, plaster walls with a skirting board; seeded and deterministic."""
    rng = np.random.default_rng(params.seed)
    n = params.texture_px
    # floor: planks along x, each with its own tint, grain noise and dark seams
    planks = 8
    base = np.asarray(params.floor_srgb, np.float32)
    y = np.arange(n)
    plank = y * planks // n
    tint = 1.0 + 0.12 * rng.standard_normal(planks).astype(np.float32)
    grain = _noise(rng, n, (4, 16, 64))
    stretched = cv2.resize(_noise(rng, n, (8, 64)), (n, n))
    floor = base[None, None, :] * (tint[plank][:, None, None] * (1 + 0.08 * grain[..., None] + 0.05 * stretched.T[..., None]))
    seam = (y * planks) % n < max(1, n // 200 + 1)
    floor[seam] *= 0.45
    # walls: plaster with a skirting board at the bottom
    wall = np.asarray(params.wall_srgb, np.float32)[None, None, :] * (1 + 0.035 * _noise(rng, n, (3, 12, 48))[..., None])
    board = int(n * 0.12 / params.height)
    wall[n - board:] = np.asarray((0.92, 0.92, 0.90), np.float32)
    wall[n - board - 2:n - board] *= 0.6
    s, h = params.size / 2, params.height
    floor_v = np.array([[-s, -s, 0], [s, -s, 0], [s, s, 0], [-s, s, 0]], np.float32)
    wall_v = np.array([[-s, params.back_wall_y, 0], [s, params.back_wall_y, 0], [s, params.back_wall_y, h], [-s, params.back_wall_y, h]], np.float32)
    side_v = np.array([[params.side_wall_x, -s, 0], [params.side_wall_x, s, 0], [params.side_wall_x, s, h], [params.side_wall_x, -s, h]], np.float32)
    reps = params.size / 2.0  # the floor texture repeats every 2 m
    uv_floor = np.array([[0, 0], [reps, 0], [reps, reps], [0, reps]], np.float32)
    uv_wall = np.array([[0, 0], [params.size / h, 0], [params.size / h, 1], [0, 1]], np.float32)
    return Room(
        floor_vertices=floor_v, floor_uv=uv_floor, floor_texture=srgb_to_linear(np.clip(floor, 0, 1)),
        wall_vertices=wall_v, wall_uv=uv_wall, wall_texture=srgb_to_linear(np.clip(wall, 0, 1)),
        side_vertices=side_v, side_uv=uv_wall,
        faces=np.array([[0, 1, 2], [0, 2, 3]], np.int32),
    )


@dataclass(frozen=True)
class Clothing:
    """Per body vertex: albedo (V, 3) float32 linear and albedo_hsv (V, 3) float32 (H as a
    fraction of a turn) of the *visible* surface, region (V,) int8 (index into REGIONS);
    the loose shirt: shirt_faces (K, 3) int32 body faces it covers (K = 0: none) and
    shirt_offset (V,) float32 [m], how far it stands off the skin along the normal."""

    albedo: np.ndarray
    albedo_hsv: np.ndarray
    region: np.ndarray
    shirt_faces: np.ndarray
    shirt_offset: np.ndarray


class ClothingParams(TaskParams):
    skin_srgb: tuple[float, float, float] = (0.78, 0.57, 0.45)
    hair_srgb: tuple[float, float, float] = (0.20, 0.13, 0.08)
    shirt_srgb: tuple[float, float, float] = (0.10, 0.55, 0.60)
    legs_srgb: tuple[float, float, float] = (0.22, 0.16, 0.38)
    shoes_srgb: tuple[float, float, float] = (0.90, 0.90, 0.88)
    sleeve: float = Field(default=0.45, ge=0, le=1, description="sleeve length, fraction of the upper arm")
    waist_z: float = Field(default=-0.06, description="rest-pose height [m] of the shirt's hem / the legwear's top")
    loose_shirt: bool = Field(default=False, description="draw the shirt as an offset surface the body model cannot represent")
    shirt_ease: float = Field(default=0.012, ge=0, description="offset of a loose shirt at the chest [m]")
    shirt_flare: float = Field(default=0.06, ge=0, description="extra offset at the hem [m]")
    variation: float = Field(default=0.04, ge=0, le=0.3, description="per-vertex brightness variation (fabric, skin)")
    seed: int = 0


def assign_regions(rest_vertices: np.ndarray, rest_joints: np.ndarray, body_part: np.ndarray, params: ClothingParams) -> np.ndarray:
    """(V,) int8 region of each vertex from its body part and rest-pose position."""
    v = rest_vertices
    part = body_part
    region = np.zeros(len(v), np.int8)  # skin
    J = joint_index
    torso = np.isin(part, [J("spine05"), J("spine04"), J("spine03"), J("spine02"), J("spine01"), J("clavicle.L"), J("clavicle.R")])
    pelvis = part == J("root")
    region[torso | (pelvis & (v[:, 2] > params.waist_z))] = 2
    for side in ("L", "R"):
        sh, el = rest_joints[J(f"upperarm01.{side}")], rest_joints[J(f"lowerarm01.{side}")]
        arm = part == J(f"upperarm01.{side}")
        along = ((v - sh) @ (el - sh)) / max(float((el - sh) @ (el - sh)), 1e-9)
        region[arm & (along < params.sleeve)] = 2
    legs = np.isin(part, [J("upperleg01.L"), J("upperleg01.R"), J("lowerleg01.L"), J("lowerleg01.R")])
    region[legs | (pelvis & (v[:, 2] <= params.waist_z))] = 3
    region[np.isin(part, [J("foot.L"), J("foot.R")])] = 4
    head = rest_joints[J("head")]
    on_head = np.isin(part, [J("head")])
    crown = v[:, 2] > head[2] + 0.085
    back = (v[:, 1] > head[1] + 0.035) & (v[:, 2] > head[2] - 0.03)
    region[on_head & (crown | back)] = 1
    return region


@task(version=1)
def dress(rest_vertices: np.ndarray, rest_joints: np.ndarray, body_part: np.ndarray, faces: np.ndarray,
          params: ClothingParams) -> Clothing:
    """Clothing of the rest-pose body (V, 3), joints (J, 3), parts (V,), faces (F, 3)."""
    region = assign_regions(rest_vertices, rest_joints, body_part, params)
    palette = np.stack([np.asarray(getattr(params, f"{r}_srgb"), np.float32) for r in REGIONS])
    rng = np.random.default_rng(params.seed)
    srgb = palette[region] * (1 + params.variation * rng.standard_normal((len(region), 1)).astype(np.float32))
    srgb = np.clip(srgb, 0, 1)
    albedo = srgb_to_linear(srgb)
    if params.loose_shirt:
        in_shirt = region == 2
        shirt_faces = faces[in_shirt[faces].all(axis=1)].astype(np.int32)
        # looser toward the hem: the offset grows as the rest height drops below the chest
        chest_z = float(rest_joints[joint_index("spine02"), 2])
        drop = np.clip((chest_z - rest_vertices[:, 2]) / max(chest_z - params.waist_z, 1e-6), 0, 1)
        offset = np.where(in_shirt, params.shirt_ease + params.shirt_flare * drop**2, 0.0).astype(np.float32)
    else:
        shirt_faces = np.zeros((0, 3), np.int32)
        offset = np.zeros(len(region), np.float32)
    return Clothing(albedo=albedo, albedo_hsv=rgb_to_hsv(srgb), region=region, shirt_faces=shirt_faces, shirt_offset=offset)
