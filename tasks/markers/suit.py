"""The marker suit on the body model (thesis Fig. 3.4) and its renders.

The pattern texture is laid over anny's (MakeHuman's) UV atlas, so every body face whose
texture coordinates fall on it wears markers; the head, hands and feet (their own UV
islands, and their own major joints) stay skin. The renderer's one-ray-per-pixel G-buffer
(which face, where on it) looks the class texture up, so each frame also gets its exact
per-pixel marker labels: the truth marker colours are learned from.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import Field

from schemas.params import TaskParams
from schemas.task import task
from tasks.body.joints import MAJOR_JOINTS
from tasks.body.model import BodyModel
from tasks.render.color import srgb_to_linear
from tasks.render.embree import Mesh, ambient_occlusion
from tasks.markers.pattern import Pattern, TextureParams, pattern_texture
from tasks.synth.frame import BodyFrame, RenderFrameParams, RestBody, room_meshes, shoot
from tasks.synth.recipes import SequencePlan
from tasks.synth.scene import Room

BARE = ("head", "neck01", "wrist.L", "wrist.R", "foot.L", "foot.R")


@dataclass(frozen=True)
class Suit:
    """texture (h, w, 3) float32 linear albedo; classes (h, w) int8 (-1 base, k marker);
    uv (T, 2) float32; uv_faces (F, 3) int32; suit_faces (F,) bool, the faces it covers;
    skin (3,) float32 linear albedo of the rest."""

    texture: np.ndarray
    classes: np.ndarray
    uv: np.ndarray
    uv_faces: np.ndarray
    suit_faces: np.ndarray
    skin: np.ndarray


class SuitParams(TaskParams):
    texture: TextureParams = TextureParams()
    skin_srgb: tuple[float, float, float] = (0.78, 0.57, 0.45)
    bare: tuple[str, ...] = Field(default=BARE, description="major joints whose body parts stay uncovered")


@task(version=1)
def make_suit(body: BodyModel, rest: RestBody, pattern: Pattern, params: SuitParams) -> Suit:
    """The suit for the rest body `rest`, on the body model's texture coordinates."""
    uv, uv_faces = body.uv
    tex = pattern_texture(pattern, params.texture)
    bare = np.isin(rest.body_part, [MAJOR_JOINTS.index(b) for b in params.bare])
    suit_faces = ~bare[rest.faces].any(axis=1)
    return Suit(texture=srgb_to_linear(tex["rgb"]).astype(np.float32), classes=tex["classes"], uv=uv.astype(np.float32),
                uv_faces=uv_faces.astype(np.int32), suit_faces=suit_faces, skin=srgb_to_linear(np.array(params.skin_srgb, np.float32)))


@dataclass(frozen=True)
class SuitFrame:
    """rgb (H, W, 3) uint8; mask (H, W) bool; alpha (H, W) float32; depth (H, W) float32 [m];
    labels (H, W) int8: the marker class at each pixel centre, -1 on the suit's base, -2 on
    skin and everything else."""

    rgb: np.ndarray
    mask: np.ndarray
    alpha: np.ndarray
    depth: np.ndarray
    labels: np.ndarray


def suit_meshes(body: BodyFrame, rest: RestBody, suit: Suit, ao: np.ndarray | None) -> list[Mesh]:
    f = rest.faces
    on, off = f[suit.suit_faces], f[~suit.suit_faces]
    skin = np.broadcast_to(suit.skin, body.vertices.shape).astype(np.float32)
    return [
        Mesh(body.vertices, on, normals=body.normals, uv=suit.uv, uv_faces=suit.uv_faces[suit.suit_faces], texture=suit.texture, ao=ao),
        Mesh(body.vertices, off, normals=body.normals, albedo=skin, ao=ao),
    ]


@task(version=1)
def render_suit_frame(body: BodyFrame, rest: RestBody, suit: Suit, room: Room, plan: SequencePlan,
                      params: RenderFrameParams) -> SuitFrame:
    """Render the actor in the marker suit in the room under the frame's lights."""
    rooms = room_meshes(room)
    skin = np.broadcast_to(suit.skin, body.vertices.shape).astype(np.float32)
    ao = ambient_occlusion(body.vertices, body.normals, [Mesh(body.vertices, rest.faces, albedo=skin), rooms[0]], params.ao)
    rgb, alpha, res = shoot(suit_meshes(body, rest, suit, ao), rooms, plan, params)
    labels = np.full(res.object.shape, -2, np.int8)
    hit = res.object == 0
    if hit.any():
        prim = res.prim[hit]
        uvf = suit.uv_faces[suit.suit_faces][prim]
        u, v = res.bary[hit, 0], res.bary[hit, 1]
        uv = suit.uv[uvf[:, 0]] * (1 - u - v)[:, None] + suit.uv[uvf[:, 1]] * u[:, None] + suit.uv[uvf[:, 2]] * v[:, None]
        h, w = suit.classes.shape
        x = np.clip(((uv[:, 0] % 1.0) * w).astype(np.int64), 0, w - 1)
        y = np.clip(((1.0 - uv[:, 1] % 1.0) * h).astype(np.int64), 0, h - 1)
        labels[hit] = suit.classes[y, x]
    return SuitFrame(rgb=rgb, mask=alpha >= 0.5, alpha=alpha, depth=res.depth, labels=labels)
