"""Shape, pose and the forward pass of the body model.

Shape: anny's six phenotype parameters (the thesis' MACRO parameters, §4.2.2), each in
[0, 1], plus a documented subset of its local changes (MICRO), each in [-1, 1].
Pose: root translation [m] plus rotation vectors [rad] of the MAJOR_JOINTS.
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from schemas.errors import InputError
from schemas.params import TaskParams
from tasks.body.joints import INDEX, MAJOR_JOINTS, J, joint_index

log = logging.getLogger(__name__)

#: anny's phenotype parameters (MACRO), all in [0, 1], 0.5 the average.
PHENOTYPES: tuple[str, ...] = ("gender", "age", "muscle", "weight", "height", "proportions")
PHENOTYPE_RANGE = (0.0, 1.0)
LOCAL_CHANGE_RANGE = (-1.0, 1.0)

#: The MICRO parameters: anny local changes that act on a clothed silhouette's outline
#: (lengths, circumferences, torso/hip/head proportions). 40 of anny's 254; the thesis used 50.
MICRO_CHANGES: tuple[str, ...] = (
    "measure-upperarm-length-incr", "measure-upperarm-circ-incr", "measure-lowerarm-length-incr",
    "measure-wrist-circ-incr", "measure-ankle-circ-incr", "measure-calf-circ-incr",
    "measure-lowerleg-height-incr", "measure-upperleg-height-incr", "measure-knee-circ-incr",
    "measure-thigh-circ-incr", "measure-neck-circ-incr", "measure-neck-height-incr",
    "measure-underbust-circ-incr", "measure-napetowaist-dist-incr", "measure-waisttohip-dist-incr",
    "measure-shoulder-dist-incr", "measure-hips-circ-incr", "measure-waist-circ-incr",
    "measure-frontchest-dist-incr", "measure-bust-circ-incr",
    "torso-scale-horiz-incr", "torso-scale-depth-incr", "torso-scale-vert-incr", "torso-vshape-incr",
    "hip-scale-horiz-incr", "hip-scale-depth-incr", "hip-scale-vert-incr", "buttocks-volume-incr",
    "stomach-pregnant-incr", "head-scale-vert-incr", "head-scale-horiz-incr", "head-scale-depth-incr",
    "neck-scale-horiz-incr", "neck-scale-depth-incr",
    "l-upperarm-fat-incr", "r-upperarm-fat-incr", "l-upperleg-fat-incr", "r-upperleg-fat-incr",
    "l-lowerleg-fat-incr", "r-lowerleg-fat-incr",
)


class Shape(BaseModel):
    """Body shape: MACRO phenotypes in [0, 1] (missing ones 0.5) and MICRO local changes in [-1, 1] (missing 0)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    macro: dict[str, float] = Field(default_factory=dict)
    micro: dict[str, float] = Field(default_factory=dict)

    @field_validator("macro")
    @classmethod
    def _macro(cls, v: dict[str, float]) -> dict[str, float]:
        return _checked(v, PHENOTYPES, PHENOTYPE_RANGE, "phenotype", "outside anny's range")

    @field_validator("micro")
    @classmethod
    def _micro(cls, v: dict[str, float]) -> dict[str, float]:
        return _checked(v, MICRO_CHANGES, LOCAL_CHANGE_RANGE, "local change", "outside")

    def macro_vector(self) -> np.ndarray:
        return np.asarray([self.macro.get(k, 0.5) for k in PHENOTYPES], dtype=np.float32)


def _checked(v: dict[str, float], valid: tuple[str, ...], bounds: tuple[float, float], what: str, outside: str) -> dict[str, float]:
    lo, hi = bounds
    for k, x in v.items():
        if k not in valid:
            raise ValueError(f"unknown {what} {k!r}; valid: {', '.join(valid)}")
        if not lo <= x <= hi:
            raise ValueError(f"{what} {k}={x} is {outside} [{lo:g}, {hi:g}]")
    return dict(sorted(v.items()))


@dataclass(frozen=True)
class Pose:
    """root_translation: (3,) float32 [m]; rotvecs: (J, 3) float32 [rad], rows in MAJOR_JOINTS order."""

    root_translation: np.ndarray
    rotvecs: np.ndarray

    def __post_init__(self) -> None:
        t = np.asarray(self.root_translation, dtype=np.float32)
        r = np.asarray(self.rotvecs, dtype=np.float32)
        if t.shape != (3,):
            raise InputError(f"Pose.root_translation must have shape (3,), got {t.shape}")
        if r.shape != (J, 3):
            raise InputError(f"Pose.rotvecs must have shape ({J}, 3) for {J} major joints, got {r.shape}")
        if not (np.isfinite(t).all() and np.isfinite(r).all()):
            raise InputError("Pose values must be finite")
        object.__setattr__(self, "root_translation", t)
        object.__setattr__(self, "rotvecs", r)

    @classmethod
    def rest(cls) -> "Pose":
        return cls(np.zeros(3, np.float32), np.zeros((J, 3), np.float32))

    @classmethod
    def from_joints(cls, joints: dict[str, Any], root_translation: Any = (0.0, 0.0, 0.0)) -> "Pose":
        """A pose from `{joint name: rotation vector}`; unknown names raise, listing the valid ones."""
        r = np.zeros((J, 3), np.float32)
        for name, vec in joints.items():
            v = np.asarray(vec, dtype=np.float32)
            if v.shape != (3,):
                raise InputError(f"joint {name!r}: a rotation vector has 3 components, got shape {v.shape}")
            r[joint_index(name)] = v
        return cls(np.asarray(root_translation, np.float32), r)

    def joint(self, name: str) -> np.ndarray:
        return self.rotvecs[joint_index(name)]


class BodyConfig(TaskParams):
    """How the model is built (part of the key of every node that uses it)."""

    micro: tuple[str, ...] = MICRO_CHANGES
    dtype: str = Field(default="float32", pattern="^(float32|float64)$")


@dataclass(frozen=True)
class BodyOutput:
    """Batched forward pass. vertices, normals: (B, V, 3) float32 [m]; joints: (B, J, 3) float32
    [m], the heads of MAJOR_JOINTS; bone_poses: (B, 104, 4, 4) float32 world transforms."""

    vertices: np.ndarray
    normals: np.ndarray
    joints: np.ndarray
    bone_poses: np.ndarray


class BodyModel:
    """anny, built once per worker process (its first creation takes ~45 s: cache and kernel
    builds; later ~0.3 s). Not a task: flows build it through `load_body_model` and pass it in."""

    def __init__(self, config: BodyConfig | None = None) -> None:
        import logging

        import warp

        # warp announces itself and every kernel load on stdout, which would corrupt the
        # output of `reclothe eval --json`; its warnings still go to stderr
        warp.config.log_level = max(warp.config.log_level, logging.WARNING)
        import anny
        import torch

        self.config = config or BodyConfig()
        t0 = time.perf_counter()
        self._torch = torch
        self._dtype = torch.float32 if self.config.dtype == "float32" else torch.float64
        model = anny.Anny(local_changes=list(self.config.micro))  # anny consumes the list
        self.model = model.to(self._dtype)
        self.build_s = time.perf_counter() - t0
        log.info("anny model built in %.1f s", self.build_s)
        labels = list(self.model.bone_labels)
        missing = [n for n in MAJOR_JOINTS if n not in labels]
        if missing:
            raise RuntimeError(f"this anny rig lacks the major joints {missing}")
        self.bone_labels = labels
        self._major_bones = torch.as_tensor([labels.index(n) for n in MAJOR_JOINTS])
        unknown = set(self.config.micro) - set(self.model.local_change_labels)
        if unknown:
            raise InputError(f"local changes {sorted(unknown)} are not in this anny model")
        self._micro_cols = [list(self.model.local_change_labels).index(k) for k in self.config.micro]
        self.faces: np.ndarray = self.model.get_triangular_faces().cpu().numpy().astype(np.int32)
        self.V = int(self.model.template_vertices.shape[0])

    # -- static data ---------------------------------------------------------------------
    @cached_property
    def uv(self) -> tuple[np.ndarray, np.ndarray]:
        """(T, 2) float32 texture coordinates and (F, 3) int32 their indices per face corner."""
        uv = self.model.texture_coordinates.cpu().numpy().astype(np.float32)
        idx = self.model.face_texture_coordinate_indices.cpu().numpy().astype(np.int32)
        return uv, idx

    @cached_property
    def skin_bone(self) -> np.ndarray:
        """(V,) int16: for each vertex, the anny bone with the largest skinning weight."""
        w = self.model.vertex_bone_weights.cpu().numpy()
        i = self.model.vertex_bone_indices.cpu().numpy()
        return i[np.arange(len(i)), np.argmax(w, axis=1)].astype(np.int16)

    @cached_property
    def body_part(self) -> np.ndarray:
        """(V,) int8: index into MAJOR_JOINTS of the major joint each vertex moves with
        (its dominant bone, or that bone's nearest major ancestor)."""
        parents = list(self.model.bone_parents)
        major = {self.bone_labels.index(n): i for i, n in enumerate(MAJOR_JOINTS)}

        def to_major(b: int) -> int:
            while b not in major and b >= 0:
                b = parents[b] if parents[b] is not None else -1
            return major.get(b, 0)

        table = np.asarray([to_major(b) for b in range(len(self.bone_labels))], dtype=np.int8)
        return table[self.skin_bone]

    @cached_property
    def vertex_groups(self) -> dict[str, np.ndarray]:
        """MakeHuman's vertex groups that touch this mesh, as (V,) bool masks."""
        import anny

        path = os.path.join(os.path.dirname(anny.__file__), "data", "mpfb2", "mesh_metadata", "basemesh_vertex_groups.json")
        with open(path, encoding="utf-8") as f:
            groups = json.load(f)
        base = self.model.base_mesh_vertex_indices.cpu().numpy()
        out = {}
        for name, ranges in groups.items():
            member = np.zeros(int(base.max()) + 1, bool)
            for a, b in ranges:
                member[a:min(b, len(member))] = True
            m = member[base]
            if m.any():
                out[name] = m
        return out

    # -- forward -------------------------------------------------------------------------
    def identity(self) -> dict[str, Any]:
        import anny
        import torch

        return {"anny": anny.__version__, "torch": torch.__version__, "config": self.config.model_dump(mode="json")}

    def forward(self, shape: Shape, poses: list[Pose]) -> BodyOutput:
        """Pose `poses` (B of them) on one `shape`."""
        import roma

        torch = self._torch
        if not poses:
            raise InputError("forward needs at least one pose, got none")
        B = len(poses)
        rot = torch.as_tensor(np.stack([p.rotvecs for p in poses]), dtype=self._dtype)  # B x J x 3
        trans = torch.as_tensor(np.stack([p.root_translation for p in poses]), dtype=self._dtype)
        deltas = torch.eye(4, dtype=self._dtype).repeat(B, len(self.bone_labels), 1, 1)  # B x 104 x 4 x 4
        deltas[:, self._major_bones, :3, :3] = roma.rotvec_to_rotmat(rot)
        deltas[:, 0, :3, 3] = trans
        pheno = {k: torch.full((B,), float(v), dtype=self._dtype) for k, v in zip(PHENOTYPES, shape.macro_vector())}
        micro = torch.zeros((B, len(self.model.local_change_labels)), dtype=self._dtype)
        if self._micro_cols:
            micro[:, self._micro_cols] = torch.as_tensor(_micro(shape, self.config.micro), dtype=self._dtype)
        with torch.no_grad():
            out = self.model(pose_parameters=deltas, phenotype_kwargs=pheno, local_changes_kwargs=micro)
        verts = out["vertices"]
        normals = _vertex_normals(torch, verts, torch.as_tensor(self.faces, dtype=torch.int64))
        bone_poses = out["bone_poses"]
        joints = bone_poses[:, self._major_bones, :3, 3]
        f32 = lambda x: x.to(torch.float32).cpu().numpy()  # noqa: E731
        return BodyOutput(vertices=f32(verts), normals=f32(normals), joints=f32(joints), bone_poses=f32(bone_poses))


def _micro(shape: Shape, labels: tuple[str, ...]) -> np.ndarray:
    return np.asarray([shape.micro.get(k, 0.0) for k in labels], dtype=np.float32)


def _vertex_normals(torch: Any, verts: Any, faces: Any) -> Any:
    """Area-weighted per-vertex unit normals, (B, V, 3)."""
    v0, v1, v2 = (verts[:, faces[:, k]] for k in range(3))
    fn = torch.cross(v1 - v0, v2 - v0, dim=-1)  # B x F x 3, length = 2 x area
    n = torch.zeros_like(verts)
    for k in range(3):
        n.index_add_(1, faces[:, k], fn)
    return torch.nn.functional.normalize(n, dim=-1, eps=1e-12)


def load_body_model(config: BodyConfig) -> BodyModel:
    """The resource factory flows use (they keep one per worker process and config)."""
    return BodyModel(config)


__all__ = ["BodyConfig", "BodyModel", "BodyOutput", "INDEX", "MICRO_CHANGES", "PHENOTYPES", "Pose", "Shape", "load_body_model"]
