"""Lighting stage: per-frame colour samples of the posed body -> one albedo node (on the
automatic track's bodies where a per-joint pose keyframe refits some), refined in rounds of
light solves on `light.refine_frames` frames spread over the sequence -> per-frame lights ->
temporally smoothed lights (a chain of cheap nodes: a frame whose window has no valid samples
takes the previous frame's lights) -> re-rendered check frames."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from flows.graph import Node, Out
from flows.media import write_png
from flows.stages import Context
from flows.stages.body import floor_of
from schemas.errors import InputError
from tasks.light.albedo import Albedo, AlbedoParams, PatchParams, RefineParams, balance_albedo, estimate_albedo, refine_albedo
from tasks.light.illum import ChooseParams, LightParams, Lights, RadiusParams, choose_albedo, light_radius, light_system, solve_frame_lights
from tasks.light.place import PlaceParams, place_lights
from tasks.light.relight import Relit, RelightParams, relight_frame
from tasks.light.sample import SampleParams, sample_colors
from tasks.light.smooth import SmoothParams, smooth_lights

STAGE = "light"


def geometry(ctx: Context, which: str) -> tuple[dict[int, Out], Out, dict[int, Out]] | str:
    """(per-frame posed surfaces, the node whose `faces` is the topology, the surfaces the
    albedo is estimated on) or why there are none. The albedo's are the fitted ones except in
    the frames a per-joint pose keyframe steers, where they are the automatic track's: a local
    correction then leaves the albedo, and so every other frame's lights, as they were."""
    if which == "truth":
        synth = ctx.outputs.get("synth")
        if synth is None:
            raise InputError(f"sequence {ctx.seq.name!r}: light.geometry 'truth' needs a synthetic sequence")
        return synth["bodies"], synth["rest"], synth["bodies"]
    body = ctx.outputs.get("body")
    if body is None:
        why = ctx.blocked.get("body", "the body stage has not been built")
        return f"the lighting needs the fitted body: {why}"
    return body["bodies"], body["rig"], body["unsteered"]


def build_variant(ctx: Context, which: str) -> dict[str, Any] | str:
    """Add the stage's nodes on the `which` geometry; returns its outputs (or why it cannot)."""
    geo = geometry(ctx, which)
    if isinstance(geo, str):
        return geo
    bodies, topo, unsteered = geo
    ing = ctx.outputs["ingest"]
    masks: dict[int, Out] = ctx.outputs["segment"]["masks"]
    indices = [f for f in ing["indices"] if f in bodies and f in masks]
    if not indices:
        return f"no frame of {ctx.seq.name!r} has both a posed body and a mask"
    camera: Out = ing["camera"]
    floor = floor_of(ctx)
    tag = "" if which == ctx.seq.spec.light.geometry else f"{which}/"
    # with light.hand_px set, the fitted body's hands are checked against the detector's (a hand in front of the
    # body is invisible to the silhouette fit); the true body's need no check. Off, the samples do not read the
    # landmarks, so a new detection does not resample the frames
    check_hands = which == "fitted" and ctx.seq.spec.light.hand_px > 0
    kps: dict[int, Out] = (ctx.outputs["body"].get("keypoints") or {}) if check_hands else {}
    samples: dict[int, Out] = {}
    systems: dict[int, Out] = {}
    # the albedo rounds' own: the same nodes except where a per-joint pose keyframe steers the body
    a_samples: dict[int, Out] = {}
    a_systems: dict[int, Out] = {}
    for f in indices:
        for name, body, smp in (("", bodies[f], samples), ("unsteered/", unsteered[f], a_samples)):
            if name and unsteered[f] == bodies[f]:
                a_samples[f] = samples[f]
                continue
            hands = {"keypoints": kps[f], "parts": topo} if f in kps else {}
            n = ctx.add(Node(f"light/{tag}samples/{name}{f:06d}", sample_colors, STAGE,
                             inputs={"frame": ing["frames"][f], "mask": masks[f], "body": body, "topology": topo, "camera": camera,
                                     **hands},
                             params=SampleParams(frame=f, floor=floor, hand_px=ctx.seq.spec.light.hand_px), frame=f))
            smp[f] = Out(n.id)

    from tasks.ingest.contact import sample_frames

    spec = ctx.seq.spec.light
    # round 0's albedo, the thesis' statistical one: from the samples alone
    first = ctx.add(Node(f"light/{tag}albedo/0", estimate_albedo, STAGE,
                         inputs={"samples": [a_samples[f] for f in indices], "topology": topo, "reference": unsteered[indices[0]]},
                         params=AlbedoParams()))
    # how far the lights are: from a spread of frames (the automatic track's, so that a pose edit leaves it)
    radius: dict[str, Out] = {}
    if spec.radius is None:
        scored = sample_frames(indices, spec.radius_frames)
        n = ctx.add(Node(f"light/{tag}radius", light_radius, STAGE,
                         inputs={"samples": [a_samples[f] for f in scored], "bodies": [unsteered[f] for f in scored],
                                 "topology": topo, "camera": camera, "albedo": Out(first.id)},
                         params=RadiusParams(floor=floor)))
        radius["radius"] = Out(n.id)
    lp = {"floor": floor} if spec.radius is None else {"floor": floor, "radius": spec.radius}
    for f in indices:
        for name, body, smp, sys_ in (("", bodies[f], samples, systems), ("unsteered/", unsteered[f], a_samples, a_systems)):
            if name and unsteered[f] == bodies[f]:
                a_systems[f] = systems[f]
                continue
            n = ctx.add(Node(f"light/{tag}system/{name}{f:06d}", light_system, STAGE,
                             inputs={"samples": smp[f], "body": body, "topology": topo, "camera": camera, **radius},
                             params=LightParams(frame=f, **lp), frame=f))
            sys_[f] = Out(n.id)
    # the refinement rounds' frames: a spread of the sequence (the albedo is one for all frames)
    rounds_at = sample_frames(indices, spec.refine_frames) if spec.refine_frames else list(indices)

    def solve(tag_r: str, albedo: Out, final: bool = False) -> dict[int, Out]:
        """The rounds' solves on the candidates' grid; the final ones with the brightest lights placed off it."""
        raw: dict[int, Out] = {}
        smp, sys_, geo_ = (samples, systems, bodies) if final else (a_samples, a_systems, unsteered)
        for f in indices if final else rounds_at:
            inputs = {"system": sys_[f], "samples": smp[f], "albedo": albedo, "body": geo_[f], "topology": topo}
            if final and spec.place > 0:
                n = ctx.add(Node(f"light/{tag}raw/{tag_r}{f:06d}", place_lights, STAGE, inputs=inputs,
                                 params=PlaceParams(frame=f, light=LightParams(frame=f, **lp), count=spec.place),
                                 outputs=("lights", "shading"), frame=f))
            else:
                n = ctx.add(Node(f"light/{tag}raw/{tag_r}{f:06d}", solve_frame_lights, STAGE, inputs=inputs,
                                 params=LightParams(frame=f, **lp), outputs=("lights", "shading"), frame=f))
            raw[f] = Out(n.id, "lights")
        return raw

    # round 0: the statistical albedo; then rounds of alternating least squares
    albedos: list[Out] = [Out(first.id)]
    rounds_raw: list[dict[int, Out]] = [solve("0/", albedos[0])]
    for r in range(1, spec.refine + 1):
        shading = [Out(rounds_raw[-1][f].node, "shading") for f in rounds_at]
        albedo = ctx.add(Node(f"light/{tag}albedo/{r}", refine_albedo, STAGE,
                              inputs={"samples": [a_samples[f] for f in rounds_at], "shading": shading, "previous": albedos[-1],
                                      "initial": albedos[0], "topology": topo, "reference": unsteered[indices[0]]},
                              params=RefineParams(white="light" if spec.white == "light" else "albedo")))
        albedos.append(Out(albedo.id))
        rounds_raw.append(solve(f"{r}/", albedos[-1]))
    fitted = [raw[f] for raw in rounds_raw for f in rounds_at]
    # the round whose lights fit best; with light.place 0 its lights solved again are the cached ones of that round
    # (unless the white balance below changes it); placing the lights solves every frame again (~0.08 s each)
    albedo = ctx.add(Node(f"light/{tag}albedo", choose_albedo, STAGE, inputs={"albedos": albedos, "lights": fitted},
                          params=ChooseParams(frames=len(rounds_at))))
    if spec.white == "patch":  # the actor's palest clothing taken for grey, once the rounds are done
        albedo = ctx.add(Node(f"light/{tag}albedo/balanced", balance_albedo, STAGE, inputs={"albedo": Out(albedo.id)},
                              params=PatchParams()))
    raw = solve("", Out(albedo.id), final=True)
    fps = float(ing.get("fps") or 25.0)
    reach = math.ceil(3 * SmoothParams.model_fields["sigma_s"].default * fps)  # the window: 3 sigma [frames]
    lights: dict[int, Out] = {}
    prev = None
    for k, f in enumerate(indices):
        window = [raw[g] for g in indices[max(0, k - reach): k + reach + 1]]
        n = ctx.add(Node(f"light/{tag}lights/{f:06d}", smooth_lights, STAGE,
                         inputs={"window": window, **({"previous": prev} if prev is not None else {})},
                         params=SmoothParams(frame=f, fps=fps), frame=f))
        lights[f] = prev = Out(n.id)
    shown = sample_frames(indices)
    relit: dict[int, Out] = {}
    for f in shown:
        n = ctx.add(Node(f"light/{tag}relit/{f:06d}", relight_frame, STAGE,
                         inputs={"frame": ing["frames"][f], "mask": masks[f], "body": bodies[f], "topology": topo,
                                 "albedo": Out(albedo.id), "lights": lights[f], "samples": samples[f], "camera": camera},
                         params=RelightParams(frame=f), frame=f))
        relit[f] = Out(n.id)
    return {"geometry": which, "frames": indices, "samples": samples, "albedo": Out(albedo.id), "rounds": albedos,
            "rounds_raw": rounds_raw, "rounds_at": rounds_at, "systems": systems, "radius": radius.get("radius"), "raw": raw, "lights": lights, "relit": relit, "bodies": bodies, "topology": topo}


def build(ctx: Context) -> bool:
    if "segment" not in ctx.outputs:
        return False
    main = build_variant(ctx, ctx.seq.spec.light.geometry)
    if isinstance(main, str):
        ctx.blocked[STAGE] = (f"{main}; or, on a synthetic sequence, light from the true body with "
                              "`light: {geometry: truth}` in its spec")
        return False
    ctx.outputs[STAGE] = main
    if ctx.evaluates(STAGE) and "synth" in ctx.outputs:  # both geometries, to separate fit errors from lighting errors
        other = "truth" if main["geometry"] == "fitted" else "fitted"
        alt = build_variant(ctx, other)
        if not isinstance(alt, str):
            main["other"] = alt
    return True


def flags(ctx: Context) -> list[str]:
    """Frames whose raw lights had no valid colour sample (they borrow their neighbours')."""
    o = ctx.outputs[STAGE]
    bad = [f for f, ref in sorted(o["raw"].items()) if ref.node in ctx.result.digests and not ctx.read(ref, Lights).valid]
    if not bad:
        return []
    shown = ", ".join(map(str, bad[:15])) + (" ..." if len(bad) > 15 else "")
    return [f"light: {len(bad)} frame(s) had no valid colour sample of the body and take their neighbours' lights: {shown}"]


def export(ctx: Context, out_dir: Path) -> list[Path]:
    """out/SEQ/light/: albedo.ply (the first frame's body coloured with the albedo), albedo.png
    (front and back; the truth below on synthetic sequences), lights.json (per frame: active
    lights, ambient), light_sheet.png (sampled frames: the frame beside the body re-rendered
    under its lights, the lights as the camera sees them inset)."""
    import cv2
    import trimesh

    from tasks.ingest.contact import ContactSheetParams, contact_sheet
    from tasks.light.relight import albedo_views, light_map
    from tasks.light.sample import PosedSurface
    from tasks.render.color import linear_to_srgb8

    o = ctx.outputs[STAGE]
    d = out_dir / STAGE
    d.mkdir(parents=True, exist_ok=True)
    alb: Albedo = ctx.read(o["albedo"], Albedo)
    faces = ctx.read(o["topology"])["faces"]
    first: PosedSurface = ctx.read(o["bodies"][o["frames"][0]], PosedSurface)
    # the albedo's scale is free (the lights carry it): show it with the 95th percentile of V at 0.9
    display = np.clip(alb.rgb * (0.9 / max(float(np.percentile(alb.rgb.max(1), 95)), 1e-6)), 0, 1)
    colours = np.concatenate([linear_to_srgb8(display), np.full((len(display), 1), 255, np.uint8)], 1)
    trimesh.Trimesh(first.vertices, faces, vertex_colors=colours, process=False).export(d / "albedo.ply")
    views = albedo_views(first.vertices, faces, display)
    synth = ctx.outputs.get("synth")
    if synth is not None:
        truth = ctx.read(synth["clothing"])["albedo"]
        views = np.concatenate([views, albedo_views(first.vertices, faces, truth)], 0)
    write_png(d / "albedo.png", views)
    cam = ctx.read(ctx.outputs["ingest"]["camera"])

    def lights_row(f: int) -> dict[str, Any]:
        L: Lights = ctx.read(o["lights"][f], Lights)
        on = np.nonzero(L.intensity.max(1) > 0)[0]
        return {"valid": bool(L.valid), "ambient": [round(float(a), 5) for a in L.ambient],
                "lights": [{"position": [round(float(x), 4) for x in L.positions[j]],
                            "intensity": [round(float(x), 4) for x in L.intensity[j]]} for j in on]}

    # remembered per frame under each lights' digest: a re-run after an edit reads the frames it changed
    rows = ctx.per_frame(f"light-export/{o['geometry']}", o["frames"], lambda f: [o["lights"][f]], lights_row)
    (d / "lights.json").write_text(json.dumps({str(f): {"valid": rows[f]["valid"], "ambient": rows[f]["ambient"],  # (the memo sorts keys)
                                                        "lights": [{"position": li["position"], "intensity": li["intensity"]}
                                                                   for li in rows[f]["lights"]]} for f in o["frames"]}, indent=1))
    tiles, labels = [], []
    for f, ref in sorted(o["relit"].items()):
        r: Relit = ctx.read(ref, Relit)
        L = ctx.read(o["lights"][f], Lights)
        h, w = r.image.shape[:2]
        src = cv2.resize(ctx.read(ctx.outputs["ingest"]["frames"][f], np.ndarray), (w, h), interpolation=cv2.INTER_AREA)
        pair = np.concatenate([src, r.image], 1)
        m = light_map(L, cam["R"][f], size=min(h, w, max(64, h // 3)))
        pair[: m.shape[0], -m.shape[1]:] = m
        tiles.append(pair)
        labels.append(f)
    paths = [d / "albedo.ply", d / "albedo.png", d / "lights.json"]
    if tiles:
        write_png(d / "light_sheet.png", contact_sheet(tiles, ContactSheetParams(labels=tuple(labels), columns=2, tile_width=640)))
        paths.append(d / "light_sheet.png")
    return paths


def variant_metrics(ctx: Context, o: dict[str, Any]) -> dict[str, float]:
    from tasks.light.illum import dominant_direction
    from tasks.light.relight import matched_lights_error_deg, true_dominant, unwrap_azimuth
    from tasks.metrics import hsv_errors, light_direction_error_deg, white_balanced
    from tasks.render.color import linear_to_srgb

    frames = o["frames"]
    alb: Albedo = ctx.read(o["albedo"], Albedo)
    synth = ctx.outputs.get("synth")
    plan: dict[str, Any] = {}

    def refs(f: int) -> list[Out]:
        return [o["lights"][f], o["raw"][f]] + ([synth["bodies"][f], synth["plan"]] if synth is not None else [])

    def frame(f: int) -> dict[str, Any]:
        # one frame's numbers, remembered under the digests of what they read (`Context.per_frame`)
        lights, raw = ctx.read(o["lights"][f], Lights), ctx.read(o["raw"][f], Lights)
        v: dict[str, Any] = {"active": float(lights.active), "raw_active": float(raw.active), "valid": bool(raw.valid),
                             "residual": float(raw.residual)}
        if synth is not None:
            from tasks.light.sample import PosedSurface

            if not plan:
                plan.update(ctx.read(synth["plan"]))
            centre = ctx.read(synth["bodies"][f], PosedSurface).vertices.mean(0)
            v["true_dir"] = [float(x) for x in true_dominant(plan["light_pos"][f], plan["light_rgb"][f], centre)]
            v["matched"] = float(matched_lights_error_deg(lights, plan["light_pos"][f], plan["light_rgb"][f]))
            v["est_dir"] = [float(x) for x in dominant_direction(lights)]
            d2 = ((plan["light_pos"][f] - centre[None]) ** 2).sum(1)
            true_col = (plan["light_rgb"][f] / d2[:, None]).sum(0)
            est_col = lights.intensity.sum(0).astype(np.float64)
            v["chroma"] = float(np.abs(est_col / est_col.sum() - true_col / true_col.sum()).sum()) if est_col.sum() > 0 else None
        return v

    per = ctx.per_frame(f"light-metrics/{o['geometry']}", frames, refs, frame)
    relit = [ctx.read(r, Relit).psnr for r in o["relit"].values()]
    # a frame's work: its samples, its light system, its final light solve (a cached one where a round solved
    # the frame and the lights stay on the grid), and its share of the rounds' solves
    rounds_at = set(o["rounds_at"]) if ctx.seq.spec.light.place == 0 else set()
    final = [0.0 if f in rounds_at else w for f, w in zip(frames, ctx.wall_s([o["raw"][f] for f in frames]))]
    shared = sum(sum(ctx.wall_s(list(r.values()))) for r in o["rounds_raw"]) / max(1, len(frames))
    per_frame = np.sum([ctx.wall_s([o["samples"][f] for f in frames]), ctx.wall_s([o["systems"][f] for f in frames]), final],
                       axis=0) + shared
    chosen = ctx.result.digests[o["albedo"].node]["out"]
    out: dict[str, float] = {
        "frames": len(frames),
        "albedo_round": next((r for r, a in enumerate(o["rounds"]) if ctx.result.digests[a.node]["out"] == chosen), -1),
        "albedo_seen_frac": round(float(alb.seen.mean()), 5),
        "albedo_labels_used": int(len(np.unique(alb.label))),
        "samples_per_frame": round(alb.samples / max(1, len(frames)), 1),
        "lights_active_mean": round(float(np.mean([per[f]["active"] for f in frames])), 3),
        "raw_lights_active_mean": round(float(np.mean([per[f]["raw_active"] for f in frames])), 3),
        "frames_without_samples": sum(1 for f in frames if not per[f]["valid"]),
        "residual_mean": round(float(np.mean([per[f]["residual"] for f in frames if per[f]["valid"]] or [0.0])), 6),
        "relit_psnr_db": round(float(np.mean(relit)), 3) if relit else 0.0,
        "relit_frames": len(relit),
        "s_per_frame": round(float(np.mean(per_frame)), 4) if len(per_frame) else 0.0,
        "albedo_s": round(sum(ctx.wall_s(o["rounds"])), 3),
    }
    if o.get("radius") is not None:  # the lights' distance, where the stage chose it
        out["lights_radius_m"] = round(float(ctx.fields(o["radius"])["radius"]), 3)
        out["lights_radius_s"] = round(sum(ctx.wall_s([o["radius"]])), 3)
    if synth is None:
        return out
    truth_rgb = ctx.read(synth["clothing"])["albedo"]
    est = np.clip(alb.rgb, 0, 1)  # raw: at the brightness the frames show it (val_err_scaled fits the scale)
    errs = hsv_errors(linear_to_srgb(est), linear_to_srgb(truth_rgb))
    seen = alb.seen
    errs_seen = hsv_errors(linear_to_srgb(est[seen]), linear_to_srgb(truth_rgb[seen])) if seen.any() else errs
    # coloured lights leave one scale per channel open (an albedo k_c rho under lights x / k_c renders the same
    # frames): the errors once that white balance is set right are what the frames could tell
    errs_wb = hsv_errors(linear_to_srgb(np.clip(white_balanced(est, truth_rgb), 0, 1)), linear_to_srgb(truth_rgb))
    est_dir = [per[f]["est_dir"] for f in frames]
    true_dir = [per[f]["true_dir"] for f in frames]
    matched = [per[f]["matched"] for f in frames]
    chroma = [per[f]["chroma"] for f in frames if per[f]["chroma"] is not None]
    est_dir, true_dir = np.array(est_dir), np.array(true_dir)
    lit = np.linalg.norm(est_dir, axis=1) > 0
    ang = light_direction_error_deg(est_dir[lit], true_dir[lit]) if lit.any() else np.array([180.0])
    out |= {
        **{k: round(v, 5) for k, v in errs.items()},
        **{f"seen.{k}": round(v, 5) for k, v in errs_seen.items()},
        "white_balanced.hue_err": round(errs_wb["hue_err"], 5),
        "white_balanced.sat_err": round(errs_wb["sat_err"], 5),
        "light_dir_err_deg_median": round(float(np.median(ang)), 3),
        "light_dir_err_deg_mean": round(float(np.mean(ang)), 3),
        "light_color_err": round(float(np.mean(chroma)), 5) if chroma else 1.0,
        "lights_matched_err_deg_median": round(float(np.median(matched)), 3),
    }
    az_t = unwrap_azimuth(true_dir)
    if np.ptp(az_t) > np.radians(30) and lit.all():  # the true light moves: does the recovered one follow?
        out["light_azimuth_corr"] = round(float(np.corrcoef(unwrap_azimuth(est_dir), az_t)[0, 1]), 5)
    return out


COMPARED = ("hue_err", "sat_err", "val_err_scaled", "light_dir_err_deg_median", "light_color_err", "lights_matched_err_deg_median")


def metrics(ctx: Context) -> dict[str, float] | None:
    o = ctx.outputs[STAGE]
    out: dict[str, Any] = {"geometry_truth": o["geometry"] == "truth", **variant_metrics(ctx, o)}
    if "other" in o:
        other = variant_metrics(ctx, o["other"])
        name = o["other"]["geometry"]
        out |= {f"{name}_geometry.{k}": v for k, v in other.items()}
        truth, fitted = (other, out) if name == "truth" else (out, other)
        for k in COMPARED:
            if k in truth and k in fitted and truth[k] > 0:
                out[f"fitted_over_truth.{k}"] = round(fitted[k] / truth[k], 4)
    return out
