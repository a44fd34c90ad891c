"""Per-frame work of a synthetic sequence: pose the body, render the frame with its truth."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import Field

from schemas.errors import InputError
from schemas.params import TaskParams
from schemas.task import task
from tasks.body.model import BodyModel, Pose, Shape
from tasks.render.color import linear_to_srgb_fast
from tasks.render.embree import AOParams, Mesh, PointLight, RenderParams, View, ambient_occlusion, render
from tasks.synth.recipes import SequencePlan
from tasks.camera import Camera
from tasks.synth.scene import Clothing, ClothingParams, Room, dress


@dataclass(frozen=True)
class RestBody:
    """The shaped body at rest: vertices (V, 3) float32 [m], joints (J, 3) float32 [m],
    body_part (V,) int8 (major-joint index), faces (F, 3) int32."""

    vertices: np.ndarray
    joints: np.ndarray
    body_part: np.ndarray
    faces: np.ndarray


class ShapeParams(TaskParams):
    shape: Shape = Shape()


@task(version=1)
def rest_body(body: BodyModel, params: ShapeParams) -> RestBody:
    out = body.forward(params.shape, [Pose.rest()])
    return RestBody(vertices=out.vertices[0], joints=out.joints[0], body_part=body.body_part, faces=body.faces)


@dataclass(frozen=True)
class BodyFrame:
    """The posed body of one frame, grounded (lowest vertex on the floor z = 0):
    vertices, normals (V, 3) float32; joints (J, 3) float32 [m]; the pose that produced them:
    root_translation (3,) float32 [m], rotvecs (J, 3) float32 [rad]."""

    vertices: np.ndarray
    normals: np.ndarray
    joints: np.ndarray
    root_translation: np.ndarray
    rotvecs: np.ndarray


class PoseFrameParams(TaskParams):
    frame: int = Field(ge=0, description="index into the plan")
    shape: Shape = Shape()


@task(version=1)
def pose_frame(plan: SequencePlan, body: BodyModel, params: PoseFrameParams) -> BodyFrame:
    """Pose frame `params.frame` of `plan` on `params.shape` and stand it on the floor."""
    i = params.frame
    if not 0 <= i < len(plan.rotvecs):
        raise InputError(f"params.frame must be in [0, {len(plan.rotvecs)}), got {i}")
    xy = plan.root_xy[i]
    pose = Pose(np.array([xy[0], xy[1], 0.0], np.float32), plan.rotvecs[i])
    out = body.forward(params.shape, [pose])
    lift = -float(out.vertices[0, :, 2].min())
    shift = np.array([0.0, 0.0, lift], np.float32)
    return BodyFrame(
        vertices=out.vertices[0] + shift, normals=out.normals[0], joints=out.joints[0] + shift,
        root_translation=pose.root_translation + shift, rotvecs=pose.rotvecs,
    )


@dataclass(frozen=True)
class SynthFrame:
    """One rendered frame and its truth: rgb (H, W, 3) uint8 sRGB with sensor noise;
    mask (H, W) bool, the actor (body and clothes) covering >= half the pixel; alpha (H, W)
    float32 actor coverage; depth (H, W) float32 camera z [m] of the scene, +inf where empty."""

    rgb: np.ndarray
    mask: np.ndarray
    alpha: np.ndarray
    depth: np.ndarray


class RenderFrameParams(TaskParams):
    frame: int = Field(ge=0)
    width: int = Field(gt=0)
    height: int = Field(gt=0)
    spp: int = 4
    ambient: float = 0.05
    noise_sigma: float = Field(default=1.5, ge=0, description="std. dev. in 8-bit sRGB levels")
    ao: AOParams = AOParams(rays=32, max_dist=0.4)
    seed: int = 0


def actor_meshes(body: BodyFrame, rest: RestBody, clothing: Clothing, ao: np.ndarray | None) -> list[Mesh]:
    meshes = [Mesh(body.vertices, rest.faces, normals=body.normals, albedo=clothing.albedo, ao=ao)]
    if len(clothing.shirt_faces):
        v = body.vertices + body.normals * clothing.shirt_offset[:, None]
        meshes.append(Mesh(v, clothing.shirt_faces, normals=body.normals, albedo=clothing.albedo, ao=ao))
    return meshes


def room_meshes(room: Room) -> list[Mesh]:
    return [
        Mesh(room.floor_vertices, room.faces, uv=room.floor_uv, uv_faces=room.faces, texture=room.floor_texture),
        Mesh(room.wall_vertices, room.faces, uv=room.wall_uv, uv_faces=room.faces, texture=room.wall_texture),
        Mesh(room.side_vertices, room.faces, uv=room.side_uv, uv_faces=room.faces, texture=room.wall_texture),
    ]


def shoot(actor: list[Mesh], rooms: list[Mesh], plan: SequencePlan, params: RenderFrameParams):
    """Render `actor` meshes in `rooms` under the frame's lights and camera, with sensor noise:
    (rgb (H, W, 3) uint8, actor alpha (H, W) float32, the RenderResult)."""
    i = params.frame
    lights = [PointLight(plan.light_pos[i, j], plan.light_rgb[i, j]) for j in range(plan.light_pos.shape[1])]
    view = View(plan.K[i], plan.R[i], plan.t[i], params.width, params.height)
    res = render(actor + rooms, lights, view, RenderParams(spp=params.spp, ambient=(params.ambient,) * 3, seed=params.seed + i))
    srgb = linear_to_srgb_fast(res.linear) * np.float32(255.0)
    if params.noise_sigma > 0:
        rng = np.random.default_rng([params.seed, i, 7])
        srgb = srgb + rng.standard_normal(srgb.shape, dtype=np.float32) * np.float32(params.noise_sigma)
    rgb = np.clip(np.rint(srgb), 0, 255).astype(np.uint8)
    alpha = res.coverage[: len(actor)].sum(axis=0).clip(0, 1).astype(np.float32)
    return rgb, alpha, res


@task(version=1)
def render_frame(body: BodyFrame, rest: RestBody, clothing: Clothing, room: Room, plan: SequencePlan,
                 params: RenderFrameParams) -> SynthFrame:
    """Render the actor in the room under the frame's lights, with ambient occlusion, 4x AA and noise."""
    rooms = room_meshes(room)
    ao = ambient_occlusion(body.vertices, body.normals, [Mesh(body.vertices, rest.faces, albedo=clothing.albedo), rooms[0]], params.ao)
    rgb, alpha, res = shoot(actor_meshes(body, rest, clothing, ao), rooms, plan, params)
    return SynthFrame(rgb=rgb, mask=alpha >= 0.5, alpha=alpha, depth=res.depth)


@task(version=1)
def dress_rest(rest: RestBody, params: ClothingParams) -> Clothing:
    """Clothing regions and colours for the rest-pose body."""
    return dress(rest.vertices, rest.joints, rest.body_part, rest.faces, params)


class PlanCameraParams(TaskParams):
    width: int = Field(gt=0)
    height: int = Field(gt=0)


@task(version=1)
def plan_camera(plan: SequencePlan, params: PlanCameraParams) -> Camera:
    """The sequence camera of a plan, in the form every stage reads."""
    return Camera(K=plan.K, R=plan.R, t=plan.t, width=params.width, height=params.height)
