"""Synthetic sequences through the engine: a plan, the room, clothing, then per frame the posed
body and its render, every one a cached node."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from pydantic import ValidationError

from flows.graph import FileInput, Node, Out, Resource
from flows.media import write_png
from flows.stages import Context
from schemas.errors import InputError, ReclotheError, SpecError
from store.hashing import file_digest
from schemas.sequence import SyntheticSource
from tasks.body.model import BodyConfig, load_body_model
from tasks.ingest.contact import ContactSheetParams, contact_sheet, sample_frames
from tasks.camera import Camera
from tasks.synth.frame import (
    BodyFrame,
    PlanCameraParams,
    PoseFrameParams,
    RenderFrameParams,
    ShapeParams,
    dress_rest,
    plan_camera,
    pose_frame,
    render_frame,
    rest_body,
)
from tasks.markers.pattern import PatternParams, generate_pattern
from tasks.markers.suit import SuitParams, make_suit, render_suit_frame
from tasks.synth.mocap import MocapParams, motion_from_bvh, plan_from_motion
from tasks.synth.preview import AnnotateParams, annotate
from tasks.synth.recipes import RECIPES, SynthParams, plan_sequence
from tasks.synth.stance import PlantParams, plant_feet
from tasks.synth.scene import ClothingParams, RoomParams, build_room

STAGE = "synth"
BODY = Resource(load_body_model, BodyConfig(), packages=("anny", "torch"))


def recipe_params(ctx: Context, src: SyntheticSource) -> SynthParams:
    maker = RECIPES.get(src.recipe)
    where = ctx.seq.spec_path or Path(f"<{ctx.seq.name}>")
    if maker is None:
        raise SpecError(where, [("source.recipe", f"unknown recipe; recipes are {', '.join(sorted(RECIPES))}", src.recipe)])
    try:
        return maker(**src.params)
    except ValidationError as err:
        problems = [(".".join(["source", "params", *map(str, e["loc"])]), e["msg"], e.get("input")) for e in err.errors(include_url=False)]
        raise SpecError(where, problems) from None
    except ReclotheError as err:
        raise SpecError(where, [("source.params", str(err), src.params)]) from None


def build(ctx: Context, src: SyntheticSource) -> dict[str, Any]:
    """Add the synthetic sequence's nodes; returns what ingest needs to finish (frames, camera...)."""
    p = recipe_params(ctx, src)
    # how many truth masks the segmentation gets changes nothing rendered: keep it out of the
    # rendering nodes' keys
    render_p = p.model_copy(update={"truth_keyframes": SynthParams.model_fields["truth_keyframes"].default})
    indices = ctx.seq.spec.frames.indices(p.frames)
    if not indices:
        raise ReclotheError(f"sequence {ctx.seq.name!r}: frames {ctx.seq.spec.frames} select nothing of {p.frames}")
    room = ctx.add(Node("synth/room", build_room, STAGE, params=RoomParams(seed=p.seed)))
    rest = ctx.add(Node("synth/rest", rest_body, STAGE, params=ShapeParams(shape=p.shape), resources={"body": BODY}))
    if p.bvh:
        path = ctx.seq.spec.resolve(p.bvh, ctx.seq.base_dir).resolve()
        if not path.is_file():
            raise InputError(f"sequence {ctx.seq.name!r}: the BVH capture {path} does not exist")
        motion = ctx.add(Node(
            "synth/mocap", motion_from_bvh, STAGE, inputs={"rest": Out(rest.id)},
            files={"bvh": FileInput(str(path), file_digest(path))},
            params=MocapParams(fps=p.fps, start=p.bvh_start, frames=p.frames),
        ))
        plan = ctx.add(Node("synth/plan", plan_from_motion, STAGE, inputs={"motion": Out(motion.id)}, params=render_p))
    else:
        plan = ctx.add(Node("synth/plan", plan_sequence, STAGE, params=render_p))
        if p.plant_feet:  # the root path that keeps a standing foot in place needs the body
            plan = ctx.add(Node("synth/stance", plant_feet, STAGE, inputs={"plan": Out(plan.id)},
                                params=PlantParams(synth=render_p), resources={"body": BODY}))
    clothing = ctx.add(Node(
        "synth/clothing", dress_rest, STAGE, inputs={"rest": Out(rest.id)},
        params=ClothingParams(loose_shirt=p.loose_shirt, seed=p.seed),
    ))
    camera = ctx.add(Node("synth/camera", plan_camera, STAGE, inputs={"plan": Out(plan.id)},
                          params=PlanCameraParams(width=p.width, height=p.height)))
    pattern = suit = None
    if p.suit:  # the marker suit of thesis ch. 3 instead of clothes
        # one printed suit for every sequence: the regressors learn *this* pattern, so a test
        # sequence's `seed` varies its noise, room and motion, never the suit
        pattern = ctx.add(Node("synth/pattern", generate_pattern, STAGE, params=PatternParams()))
        suit = ctx.add(Node("synth/suit", make_suit, STAGE, inputs={"rest": Out(rest.id), "pattern": Out(pattern.id)},
                            params=SuitParams(), resources={"body": BODY}))
    frames, masks, bodies, labels, renders = {}, {}, {}, {}, {}
    for i in indices:
        body = ctx.add(Node(
            f"synth/body/{i:06d}", pose_frame, STAGE, inputs={"plan": Out(plan.id)},
            params=PoseFrameParams(frame=i, shape=p.shape), resources={"body": BODY}, frame=i,
        ))
        rp = RenderFrameParams(frame=i, width=p.width, height=p.height, spp=p.spp, ambient=p.ambient,
                               noise_sigma=p.noise_sigma, seed=p.seed)
        common = {"body": Out(body.id), "rest": Out(rest.id), "room": Out(room.id), "plan": Out(plan.id)}
        if suit is None:
            shot = ctx.add(Node(f"synth/render/{i:06d}", render_frame, STAGE, inputs={**common, "clothing": Out(clothing.id)},
                                params=rp, outputs=("rgb", "mask", "alpha", "depth"), frame=i))
        else:
            shot = ctx.add(Node(f"synth/render/{i:06d}", render_suit_frame, STAGE, inputs={**common, "suit": Out(suit.id)},
                                params=rp, outputs=("rgb", "mask", "alpha", "depth", "labels"), frame=i))
            labels[i] = Out(shot.id, "labels")
        renders[i] = shot.id
        frames[i] = Out(shot.id, "rgb")
        masks[i] = Out(shot.id, "mask")
        bodies[i] = Out(body.id)
    shown = sample_frames(indices)
    annotated = []
    for i in shown:
        a = ctx.add(Node(
            f"synth/annotate/{i:06d}", annotate, STAGE,
            inputs={"frame": frames[i], "mask": masks[i], "body": bodies[i], "camera": Out(camera.id)},
            params=AnnotateParams(frame=i), frame=i,
        ))
        annotated.append(Out(a.id))
    sheet = ctx.add(Node("synth/truth_sheet", contact_sheet, STAGE, inputs={"frames": annotated},
                         params=ContactSheetParams(labels=tuple(shown))))
    ctx.outputs[STAGE] = {
        "params": p, "plan": Out(plan.id), "room": Out(room.id), "rest": Out(rest.id), "clothing": Out(clothing.id),
        "bodies": bodies, "masks": masks, "renders": renders, "sheet": Out(sheet.id),
        "labels": labels, "pattern": Out(pattern.id) if pattern else None,
    }
    return {"frames": frames, "indices": indices, "camera": Out(camera.id), "width": p.width, "height": p.height, "fps": p.fps}


def export(ctx: Context, out_dir: Path) -> list[Path]:
    """The truth sheet (masks and skeletons over frames) and the recipe that made the sequence."""
    if STAGE not in ctx.outputs:
        return []
    o = ctx.outputs[STAGE]
    d = out_dir / STAGE
    sheet = write_png(d / "truth_sheet.png", ctx.read(o["sheet"], np.ndarray))
    recipe = d / "recipe.json"
    recipe.write_text(json.dumps(o["params"].model_dump(mode="json"), indent=2))
    return [sheet, recipe]


def metrics(ctx: Context) -> dict[str, float] | None:
    """Sanity of the ground truth: how much of the frame the actor fills, whether the true
    joints project inside the true mask, how much the actor's shading changes over time."""
    if STAGE not in ctx.outputs:
        return None  # not a synthetic sequence
    o = ctx.outputs[STAGE]
    cam: Camera = ctx.read(ctx.outputs["ingest"]["camera"], Camera)
    area, inside, luma, render_s = [], [], [], []
    for i, ref in o["masks"].items():
        mask = ctx.read(ref, np.ndarray)
        rgb = ctx.read(ctx.outputs["ingest"]["frames"][i], np.ndarray)
        body: BodyFrame = ctx.read(o["bodies"][i], BodyFrame)
        uv, z = cam.project(body.joints.astype(np.float64), i)
        grown = cv2.dilate(mask.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        px = np.rint(uv).astype(int)
        ok = (z > 0) & (px[:, 0] >= 0) & (px[:, 0] < mask.shape[1]) & (px[:, 1] >= 0) & (px[:, 1] < mask.shape[0])
        inside.append(float(grown[px[ok, 1], px[ok, 0]].mean()) if ok.any() else 0.0)
        area.append(float(mask.mean()))
        luma.append(float(rgb[mask].mean()) if mask.any() else 0.0)
        m = ctx.store.manifest(ctx.result.keys[o["renders"][i]])
        render_s.append(m.wall_s if m else 0.0)
    return {
        "frames": len(area),
        "mask_area_frac_mean": round(float(np.mean(area)), 5),
        "mask_area_frac_min": round(float(np.min(area)), 5),
        "joints_in_mask_frac": round(float(np.mean(inside)), 5),
        "actor_luma_std": round(float(np.std(luma)), 4),
        "render_s_per_frame": round(float(np.mean(render_s)), 4),
    }
