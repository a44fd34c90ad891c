"""Recipes: what happens in each synthetic sequence (motion, camera, lights), and the plan
they expand to, frame by frame."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator
from scipy.spatial.transform import Rotation

from schemas.params import TaskParams
from schemas.task import task
from tasks.body.joints import J, joint_index
from tasks.body.model import Shape
from tasks.synth.poses import interpolate, preset


class _M(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class MotionKey(_M):
    """At time `t` [s] the body holds pose `preset`, turned `yaw_deg` about the vertical."""

    t: float = Field(ge=0)
    preset: str
    yaw_deg: float = 0.0


class LightSpec(_M):
    """A point light: `position` [m], linear RGB `intensity` [W/sr]; with `orbit_radius` > 0 it
    circles the vertical axis through `orbit_center` at the position's height, `orbit_turns`
    times over the sequence, starting at the position's angle."""

    position: tuple[float, float, float]
    intensity: tuple[float, float, float]
    orbit_radius: float = Field(default=0.0, ge=0)
    orbit_center: tuple[float, float] = (0.0, 0.0)
    orbit_turns: float = 1.0


class RandomMotion(_M):
    """Varied poses for training: every `every_s` seconds a random preset of the library
    (or of `presets`), turned by a random yaw in `yaw_deg`, each joint rotated further by a
    random rotation of up to `jitter_deg` (root excluded), all clamped to the joint limits;
    seeded by `seed`. Replaces `motion`.

    With `spine: shared` the five spine joints get one random rotation (of up to
    `jitter_deg`, about one axis) split evenly between them, so the torso bends as a whole as
    a real spine does; independent 20° rotations of every vertebra twisted the torso by up to
    ~100° against the pelvis in poses no one makes, which no image can tell apart."""

    every_s: float = Field(default=0.4, gt=0)
    presets: tuple[str, ...] = ()
    yaw_deg: tuple[float, float] = (-180.0, 180.0)
    jitter_deg: float = Field(default=10.0, ge=0)
    spine: Literal["shared", "independent"] = "shared"
    seed: int = 0


class CameraSpec(_M):
    position: tuple[float, float, float] = (0.0, -5.6, 1.1)
    target: tuple[float, float, float] = (0.0, 0.0, 1.0)
    hfov_deg: float = Field(default=45.0, gt=1, lt=170)
    follow: bool = Field(default=False, description="pan to keep the actor centred (a slowly panning camera)")
    follow_lag: float = Field(default=0.6, ge=0, le=1, description="how far the pan lags behind the actor, 0 none")


class SynthParams(TaskParams):
    """A synthetic sequence's full recipe (defaults: `yoga`, which also sets `plant_feet` and `balance`)."""

    frames: int = Field(default=299, ge=1)
    width: int = Field(default=1920, ge=16)
    height: int = Field(default=1080, ge=16)
    fps: float = Field(default=25.0, gt=0)
    shape: Shape = Shape(macro={"gender": 0.35, "age": 0.62, "height": 0.55, "weight": 0.45, "muscle": 0.55})
    # a routine an actor can hold: up from the fold and into warrior 2, and out of it into the
    # tree, through the standing pose - no one lifts a foot out of a 1.2 m stance or steps
    # out of a fold with the weight far ahead of the feet
    motion: tuple[MotionKey, ...] = (
        MotionKey(t=0.0, preset="mountain", yaw_deg=-35),
        MotionKey(t=1.4, preset="mountain", yaw_deg=-35),
        MotionKey(t=2.8, preset="arms_up", yaw_deg=-10),
        MotionKey(t=3.8, preset="arms_up", yaw_deg=5),
        MotionKey(t=5.2, preset="forward_fold", yaw_deg=25),
        MotionKey(t=6.0, preset="forward_fold", yaw_deg=30),
        MotionKey(t=7.0, preset="mountain", yaw_deg=35),
        MotionKey(t=8.2, preset="warrior2", yaw_deg=50),
        MotionKey(t=9.0, preset="warrior2", yaw_deg=45),
        MotionKey(t=10.0, preset="mountain", yaw_deg=25),
        MotionKey(t=11.0, preset="tree", yaw_deg=10),
        MotionKey(t=12.0, preset="tree", yaw_deg=-20),
    )
    walk_path: tuple[tuple[float, float], ...] = Field(
        default=(), description="root (x, y) [m] waypoints walked at constant speed; empty: stand at the origin"
    )
    camera: CameraSpec = CameraSpec()
    lights: tuple[LightSpec, ...] = (
        LightSpec(position=(-2.2, -2.6, 2.6), intensity=(34.0, 22.0, 12.0)),
        LightSpec(position=(2.4, -1.8, 2.0), intensity=(8.0, 16.0, 30.0)),
    )
    ambient: float = Field(default=0.05, ge=0, description="ambient radiance factor (white)")
    loose_shirt: bool = False
    random_motion: RandomMotion | None = Field(default=None, description="seeded random poses instead of `motion` (training data)")
    suit: bool = Field(default=False, description="the actor wears the marker suit (thesis ch. 3) instead of clothes")
    noise_sigma: float = Field(default=1.5, ge=0, description="sensor noise, std. dev. in 8-bit sRGB levels")
    spp: int = Field(default=4, ge=1)
    truth_keyframes: int = Field(
        default=20, ge=0, description="ground-truth masks handed to the segmentation as user keyframes, evenly spread (thesis: ~20)"
    )
    plant_feet: bool = Field(
        default=False,
        description="move the root so that a foot on the floor stays where it stands while the body turns and "
                    "changes pose (keyframed `motion` only); otherwise the body turns about its pelvis and a standing foot slides",
    )
    balance: bool = Field(
        default=False,
        description="with `plant_feet`: swing the legs about the hips so that the body's centre of mass stays over its "
                    "feet, moving onto the standing foot before the other lifts (tasks/synth/stance.py); otherwise the "
                    "interpolated key poses may lean 20-50 cm beyond the feet, as no actor can",
    )
    bvh: str | None = Field(default=None, description="a BVH capture driving the body instead of `motion` (path relative to the spec)")
    bvh_start: int = Field(default=0, ge=0, description="first BVH frame used")
    seed: int = 0

    @model_validator(mode="after")
    def _check(self) -> "SynthParams":
        times = [k.t for k in self.motion]
        if not self.motion or any(b <= a for a, b in zip(times, times[1:])):
            raise ValueError(f"motion keys need increasing times, got {times}")
        for k in self.motion:
            preset(k.preset)  # raises with the library's names
        if self.plant_feet and (self.walk_path or self.random_motion is not None or self.bvh):
            raise ValueError("plant_feet works on keyframed `motion` standing in place; walk_path, random_motion and bvh "
                             "set the root path themselves")
        if self.balance and not self.plant_feet:
            raise ValueError("balance moves the pelvis over planted feet: it needs plant_feet")
        return self


def yoga(**overrides: object) -> SynthParams:
    """The defaults, with the feet planted and the body balanced over them: a yoga routine turns
    about the standing foot and holds its weight over its feet."""
    planted = overrides.get("plant_feet", True)  # balancing moves the pelvis over planted feet: off with them
    return SynthParams.model_validate({"plant_feet": True, "balance": planted, **overrides})


def dynamic_light(**overrides: object) -> SynthParams:
    base = {
        "frames": 240,
        "motion": [
            {"t": 0.0, "preset": "mountain", "yaw_deg": 0}, {"t": 3.0, "preset": "t_pose", "yaw_deg": 0},
            {"t": 6.0, "preset": "reach_left", "yaw_deg": 10}, {"t": 9.6, "preset": "mountain", "yaw_deg": 0},
        ],
        "lights": [
            {"position": (1.7, 0.0, 2.2), "intensity": (45.0, 42.0, 36.0), "orbit_radius": 1.7, "orbit_turns": 1.0},
            {"position": (0.0, -3.0, 2.5), "intensity": (4.0, 4.0, 5.0)},
        ],
        "ambient": 0.03,
    }
    return SynthParams.model_validate({**base, **overrides})


def walk(**overrides: object) -> SynthParams:
    cycle = ["walk_contact_l", "walk_pass_l", "walk_contact_r", "walk_pass_r"]
    step = 0.28  # s per phase: a stride of ~1.1 s
    keys = [{"t": round(i * step, 4), "preset": cycle[i % 4]} for i in range(int(6.0 / step) + 2)]
    base = {
        "frames": 150,
        "motion": keys,
        "walk_path": [(-1.6, 0.6), (-0.6, -0.1), (0.6, -0.2), (1.6, 0.5)],
        "camera": {"position": (0.0, -6.0, 1.2), "target": (-1.0, 0.3, 1.0), "hfov_deg": 45.0, "follow": True},
        "loose_shirt": True,
    }
    return SynthParams.model_validate({**base, **overrides})


def mocap(**overrides: object) -> SynthParams:
    """A BVH capture (`bvh`, required) performed in the room, the camera following."""
    if "bvh" not in overrides:
        raise ValueError("the mocap recipe needs `bvh`: a BVH file, relative to the spec")
    base = {
        "frames": 150,
        "camera": {"position": (0.0, -6.5, 1.2), "target": (0.0, 0.0, 1.0), "hfov_deg": 50.0, "follow": True, "follow_lag": 0.3},
    }
    return SynthParams.model_validate({**base, **overrides})


def markers(**overrides: object) -> SynthParams:
    """The actor in the marker suit, 640x360 (a marker spans ~5-10 px, as in the thesis),
    filmed from the front by a static camera under soft light; random poses by default."""
    base = {
        "frames": 3000,
        "width": 640,
        "height": 360,
        "suit": True,
        "random_motion": {"every_s": 0.4, "seed": 0, "yaw_deg": (-60.0, 60.0)},
        "camera": {"position": (0.0, -4.8, 1.0), "target": (0.0, 0.0, 0.95), "hfov_deg": 44.0},
        "lights": [
            {"position": (-1.5, -3.0, 2.8), "intensity": (26.0, 26.0, 26.0)},
            {"position": (2.0, -2.5, 1.6), "intensity": (12.0, 12.0, 12.0)},
        ],
        "ambient": 0.12,
        "spp": 4,
        "truth_keyframes": 20,
    }
    return SynthParams.model_validate({**base, **overrides})


RECIPES = {"yoga": yoga, "dynamic_light": dynamic_light, "walk": walk, "mocap": mocap, "markers": markers}


def motion_keys(params: SynthParams, duration: float) -> tuple[list[tuple[float, np.ndarray]], np.ndarray, np.ndarray]:
    """Keyframes [(t, (J, 3) rotvecs)] and the yaw keys (times, degrees) of a recipe."""
    rm = params.random_motion
    if rm is None:
        return ([(k.t, preset(k.preset)) for k in params.motion], np.array([k.t for k in params.motion]),
                np.array([k.yaw_deg for k in params.motion]))
    from tasks.body.joints import MAJOR_JOINTS, clamp_to_limits
    from tasks.synth.poses import POSES

    names = list(rm.presets or sorted(POSES))
    rng = np.random.default_rng([rm.seed, 11])
    n = int(np.ceil(duration / rm.every_s)) + 2
    times = np.arange(n) * rm.every_s
    keys = []
    for t in times:
        r = preset(names[int(rng.integers(len(names)))]).astype(np.float64)
        if rm.jitter_deg > 0:
            axis = rng.normal(size=(J - 1, 3))
            axis /= np.linalg.norm(axis, axis=1, keepdims=True)
            ang = np.radians(rng.uniform(0, rm.jitter_deg, (J - 1, 1)))
            if rm.spine == "shared":
                sp = np.array([MAJOR_JOINTS.index(n) for n in MAJOR_JOINTS if n.startswith("spine")]) - 1
                axis[sp], ang[sp] = axis[sp[0]], ang[sp[0]] / len(sp)
            jit = Rotation.from_rotvec(axis * ang)
            r[1:] = (jit * Rotation.from_rotvec(r[1:])).as_rotvec()
        keys.append((float(t), clamp_to_limits(r.astype(np.float32))))
    return keys, times, rng.uniform(rm.yaw_deg[0], rm.yaw_deg[1], n)


@dataclass(frozen=True)
class SequencePlan:
    """Per frame (N frames): rotvecs (N, J, 3) float32 [rad] (root rotation included);
    root_xy (N, 2) float32 [m] (the height comes from grounding the feet);
    K (N, 3, 3), R (N, 3, 3), t (N, 3) float64 cameras; light_pos (N, L, 3) float32 [m];
    light_rgb (N, L, 3) float32 [W/sr]; times (N,) float64 [s]."""

    rotvecs: np.ndarray
    root_xy: np.ndarray
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    light_pos: np.ndarray
    light_rgb: np.ndarray
    times: np.ndarray


def look_at(position: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World->camera R, t (OpenCV: x right, y down, z forward) for a camera at `position`
    looking at `target`, with world Z up."""
    f = target - position
    f = f / np.linalg.norm(f)
    r = np.cross(f, [0.0, 0.0, 1.0])
    r = r / np.linalg.norm(r)
    d = np.cross(f, r)
    R = np.stack([r, d, f])
    return R, -R @ position


def _walk(times: np.ndarray, path: np.ndarray, duration: float) -> tuple[np.ndarray, np.ndarray]:
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    pos_s = np.clip(times / max(duration, 1e-9), 0, 1) * s[-1]
    xy = np.stack([np.interp(pos_s, s, path[:, 0]), np.interp(pos_s, s, path[:, 1])], axis=1)
    ahead = np.stack([np.interp(np.minimum(pos_s + 0.1, s[-1]), s, path[:, k]) for k in (0, 1)], axis=1)
    heading = ahead - xy
    heading[np.linalg.norm(heading, axis=1) < 1e-9] = path[-1] - path[-2]
    # the body faces -Y at rest; turning (0, -1) by yaw about Z gives (sin yaw, -cos yaw)
    yaw = np.arctan2(heading[:, 0], -heading[:, 1])
    return xy, yaw


def motion_at(params: SynthParams, times: np.ndarray, duration: float) -> tuple[np.ndarray, np.ndarray]:
    """The recipe's body motion at `times` (N,) [s] of a sequence lasting `duration` [s]:
    rotvecs (N, J, 3) float32 [rad] with the global turn in the root's, root_xy (N, 2) float64 [m]."""
    n = len(times)
    keys, key_t, key_yaw = motion_keys(params, duration)
    rot = interpolate(times, keys)
    yaw = np.radians(np.interp(times, key_t, key_yaw))
    if params.walk_path:
        xy, path_yaw = _walk(times, np.asarray(params.walk_path, float), duration if n > 1 else 1.0)
        yaw = yaw + path_yaw
    else:
        xy = np.zeros((n, 2))
    # the global turn is applied on top of the preset's own root rotation
    root = Rotation.from_rotvec(rot[:, joint_index("root")])
    turn = Rotation.from_rotvec(np.stack([np.zeros(n), np.zeros(n), yaw], axis=1))
    rot[:, joint_index("root")] = (turn * root).as_rotvec().astype(np.float32)
    return rot.astype(np.float32), xy


@task(version=1)
def plan_sequence(params: SynthParams) -> SequencePlan:
    """Expand a recipe into per-frame poses, cameras and lights (the root path before any
    `plant_feet` correction, which needs the body: tasks/synth/stance.py)."""
    n = params.frames
    times = np.arange(n, dtype=np.float64) / params.fps
    rot, xy = motion_at(params, times, float(times[-1]) if n else 0.0)
    K, R, t, lp, lr = cameras_and_lights(params, xy, times)
    return SequencePlan(rotvecs=rot, root_xy=xy.astype(np.float32), K=K, R=R, t=t,
                        light_pos=lp, light_rgb=lr, times=times)


def cameras_and_lights(params: SynthParams, xy: np.ndarray, times: np.ndarray):
    """Per-frame K (N, 3, 3), R (N, 3, 3), t (N, 3) and light positions / intensities (N, L, 3),
    the camera following the actor's root path `xy` (N, 2) when the recipe asks for it."""
    n = len(times)
    cam = params.camera
    f = (params.width / 2) / np.tan(np.radians(cam.hfov_deg) / 2)
    K = np.array([[f, 0, params.width / 2], [0, f, params.height / 2], [0, 0, 1.0]])
    Rs, ts = [], []
    pos = np.asarray(cam.position, float)
    target = np.asarray(cam.target, float)
    for i in range(n):
        tgt = target
        if cam.follow:
            tgt = target * cam.follow_lag + np.array([xy[i, 0], xy[i, 1], target[2]]) * (1 - cam.follow_lag)
        R, t = look_at(pos, tgt)
        Rs.append(R)
        ts.append(t)
    L = len(params.lights)
    lp = np.zeros((n, L, 3), np.float32)
    lr = np.zeros((n, L, 3), np.float32)
    frac = times / max(times[-1], 1e-9) if n > 1 else np.zeros(1)
    for j, light in enumerate(params.lights):
        p = np.asarray(light.position, float)
        if light.orbit_radius > 0:
            c = np.asarray(light.orbit_center, float)
            a0 = np.arctan2(p[1] - c[1], p[0] - c[0])
            a = a0 + 2 * np.pi * light.orbit_turns * frac
            lp[:, j] = np.stack([c[0] + light.orbit_radius * np.cos(a), c[1] + light.orbit_radius * np.sin(a), np.full(n, p[2])], 1)
        else:
            lp[:, j] = p
        lr[:, j] = light.intensity
    return np.repeat(K[None], n, axis=0), np.stack(Rs), np.stack(ts), lp, lr


__all__ = ["J", "RECIPES", "SequencePlan", "SynthParams", "cameras_and_lights", "motion_at", "plan_sequence"]
