"""Composite stage (thesis §6.2.2–6.3): the garment layer aligned to the actor in image space
and composited into the video.

Per frame: DIS flow with the previous frame (parallel) -> fit keyframes (the user's, or one per
window where the body's silhouette fits best) -> tracks seeded over the actor at each
keyframe and moved along the flow, forward to the next keyframe and backward to the previous
(short chains, parallel; they depend on the video alone), and each keyframe's anchors, the
garment points its seeds see there -> one warp per frame (motion correction from the two
keyframes' tracks, silhouette warp) -> the silhouette warp averaged over the neighbouring
frames and composed with the motion correction -> the composite. An edit touches: a fit
keyframe, the chains on both sides of it; a contour segment, the warps of its frames; a pose
edit, the garment from the frames it changes on (the simulation runs on from there), the
anchors of the keyframes there and the warps that use them, but no track unless it moves an
automatic keyframe.

Outputs in out/SEQ/: augmented.mp4, side_by_side.mp4, layers/ (garment RGBA and actor mask
PNGs per frame), composite/ (contact sheet, alignment sheet), report.json and report.md
(thesis Table 6.1's columns, every stage's metrics); .pieces/ keeps the videos' encoded
pieces of 30 frames, so that the next run re-encodes only the pieces whose frames changed.
"""

from __future__ import annotations

import functools
import json
from types import SimpleNamespace
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from flows.codec import decode
from store.hashing import hash_struct
from flows.graph import Node, Out
from flows.media import write_mp4s, write_png, write_pngs
from flows.stages import Context
from schemas.errors import InputError
from tasks.cloth.render import GarmentLayer
from tasks.composite.composite import CompositeFrame, CompositeParams, composite, side_by_side
from tasks.composite.score import AlignmentParams, JitterParams, ScoreParams, alignment_picture, garment_jitter, score_composite
from tasks.warp.field import SmoothParams, WarpField, WarpParams, smooth_warp, warp_field
from tasks.warp.flow import FlowParams, pair_flow
from tasks.warp.keys import AgreementParams, KeyframeChoice, KeyframeParams, choose_keyframes, silhouette_agreement
from tasks.warp.silhouette import interpolate_segments
from tasks.warp.track import AnchorParams, SeedParams, TrackParams, advance_tracks, anchor_tracks, seed_tracks

STAGE = "composite"
SHEET_FRAMES = 12
SMOOTH = 3  # the silhouette warp is averaged over this many frames on either side
HOW = ("fit keyframes: `reclothe edit fit SEQ --frame N` (where the garment sits right); contour segments: "
       "`reclothe edit contour SEQ --frame N --garment x0,y0,x1,y1 --actor x0,y0,x1,y1`")


def check_edits(ctx: Context, frames: list[int]) -> None:
    """Every warp edit names a frame with a garment (errors name the edit)."""
    have = set(frames)
    span = f"frames {frames[0]}..{frames[-1]}"
    for e in ctx.seq.edits.fit_keyframes:
        if e.frame not in have:
            raise InputError(f"fit keyframe at frame {e.frame}: frame {e.frame} of {ctx.seq.name!r} has no simulated garment ({span})")
    for c in ctx.seq.edits.contour_pairs:
        if c.frame not in have:
            raise InputError(f"contour pair at frame {c.frame}: frame {c.frame} of {ctx.seq.name!r} has no "
                             f"simulated garment ({span})")


def body_masks(ctx: Context, cloth: dict[str, Any]) -> dict[int, Out]:
    if cloth["geometry"] == "truth":
        return ctx.outputs["synth"]["masks"]
    return ctx.outputs["body"]["silhouettes"]


def build(ctx: Context) -> bool:
    cl = ctx.outputs.get("cloth")
    if cl is None:
        ctx.blocked[STAGE] = f"the garment layers come from the cloth stage: {ctx.blocked.get('cloth', 'it has not been built')}"
        return False
    ing = ctx.outputs["ingest"]
    masks: dict[int, Out] = ctx.outputs["segment"]["masks"]
    frames: list[int] = [f for f in cl["frames"] if f in masks]
    check_edits(ctx, frames)
    bmask = body_masks(ctx, cl)
    camera = ing["camera"]
    user = tuple(sorted(e.frame for e in ctx.seq.edits.fit_keyframes))
    # flow between consecutive frames (before the keyframes: the flow does not need them, so it
    # runs beside the body's pose chain while the keyframes wait for it)
    flows: dict[int, Out] = {}
    for prev, f in zip(frames[:-1], frames[1:]):
        n = ctx.add(Node(f"{STAGE}/flow/{f:06d}", pair_flow, STAGE,
                         inputs={"before": ing["frames"][prev], "after": ing["frames"][f], "mask_before": masks[prev], "mask_after": masks[f]},
                         params=FlowParams(frame=f, previous=prev), frame=f))
        flows[f] = Out(n.id)
    scores = []
    if not user:
        for f in frames:
            n = ctx.add(Node(f"{STAGE}/agreement/{f:06d}", silhouette_agreement, STAGE, inputs={"body_mask": bmask[f], "mask": masks[f]},
                             params=AgreementParams(frame=f), frame=f))
            scores.append(Out(n.id))
    kn = ctx.add(Node(f"{STAGE}/keyframes", choose_keyframes, STAGE, inputs={"scores": scores},
                      params=KeyframeParams(frames=tuple(frames), user=user)))
    choice: KeyframeChoice | None = ctx.value(kn.id)
    if choice is None:  # plan mode: the keyframes are not known yet
        return False
    keys = list(choice.frames)
    # tracks: seeded over the actor at each keyframe, forward to the next keyframe and backward
    # to the previous; they follow the video alone, so a re-simulated garment changes only the
    # keyframe's anchors (the garment points its seeds see), not the tracks
    pos = {f: i for i, f in enumerate(frames)}
    fw: dict[int, Out] = {}
    bw: dict[int, Out] = {}
    anchors: dict[int, Out] = {}
    key_of: dict[tuple[str, int], int] = {}  # ("fw" | "bw", frame) -> the keyframe its tracks start from
    for i, k in enumerate(keys):
        seed = ctx.add(Node(f"{STAGE}/seed/{k:06d}", seed_tracks, STAGE, inputs={"mask": masks[k]},
                            params=SeedParams(frame=k), frame=k))
        an = ctx.add(Node(f"{STAGE}/anchor/{k:06d}", anchor_tracks, STAGE,
                          inputs={"tracks": Out(seed.id), "layer": cl["layers"][k], "state": cl["states"][k],
                                  "garment": cl["garment"], "camera": camera},
                          params=AnchorParams(frame=k), frame=k))
        anchors[k] = Out(an.id)
        fw[k] = bw[k] = Out(seed.id)
        key_of["fw", k] = key_of["bw", k] = k
        hi = pos[keys[i + 1]] if i + 1 < len(keys) else len(frames)
        lo = pos[keys[i - 1]] if i else -1
        prev = Out(seed.id)
        for f in frames[pos[k] + 1:hi]:
            n = ctx.add(Node(f"{STAGE}/track/{k:06d}/fw/{f:06d}", advance_tracks, STAGE,
                             inputs={"tracks": prev, "flow": flows[f], "mask": masks[f]},
                             params=TrackParams(frame=f, direction="forward"), frame=f))
            prev = Out(n.id)
            fw[f] = prev
            key_of["fw", f] = k
        prev = Out(seed.id)
        for f in reversed(frames[lo + 1:pos[k]]):
            nxt = frames[pos[f] + 1]
            n = ctx.add(Node(f"{STAGE}/track/{k:06d}/bw/{f:06d}", advance_tracks, STAGE,
                             inputs={"tracks": prev, "flow": flows[nxt], "mask": masks[f]},
                             params=TrackParams(frame=f, direction="backward"), frame=f))
            prev = Out(n.id)
            bw[f] = prev
            key_of["bw", f] = k
    raw: dict[int, Out] = {}
    warps: dict[int, Out] = {}
    comps: dict[int, Out] = {}
    pairs = list(ctx.seq.edits.contour_pairs)
    for f in frames:
        inputs = {"layer": cl["layers"][f], "state": cl["states"][f], "garment": cl["garment"], "camera": camera,
                  "frame": ing["frames"][f], "mask": masks[f], "body_mask": bmask[f]}
        if f in fw:
            inputs["before"], inputs["before_anchors"] = fw[f], anchors[key_of["fw", f]]
        if f in bw and f not in keys:
            inputs["after"], inputs["after_anchors"] = bw[f], anchors[key_of["bw", f]]
        w = ctx.add(Node(f"{STAGE}/warp/{f:06d}", warp_field, STAGE, inputs=inputs,
                         params=WarpParams(frame=f, segments=tuple(interpolate_segments(pairs, f))), frame=f))
        raw[f] = Out(w.id)
    for f in frames:
        near = [raw[g] for g in frames[max(0, pos[f] - SMOOTH):pos[f] + SMOOTH + 1]]
        s = ctx.add(Node(f"{STAGE}/warp/smooth/{f:06d}", smooth_warp, STAGE,
                         inputs={"warps": near, "layer": cl["layers"][f], "mask": masks[f]}, params=SmoothParams(frame=f), frame=f))
        warps[f] = Out(s.id)
        c = ctx.add(Node(f"{STAGE}/frame/{f:06d}", composite, STAGE,
                         inputs={"frame": ing["frames"][f], "layer": cl["layers"][f], "mask": masks[f], "warp": warps[f]},
                         params=CompositeParams(frame=f), frame=f))
        comps[f] = Out(c.id)
    out: dict[str, Any] = {"frames": frames, "keyframes": keys, "automatic": not user, "keyframe_node": Out(kn.id),
                           "anchors": anchors, "flows": flows, "raw": raw, "warps": warps, "composites": comps}
    if ctx.evaluates(STAGE):
        add_eval(ctx, cl, out)
    ctx.outputs[STAGE] = out
    return True


def add_eval(ctx: Context, cl: dict[str, Any], out: dict[str, Any]) -> None:
    """Scores of the composite: against the reference composite of the garment simulated on
    the true body under the true lights (synthetic sequences), and the garment's jitter."""
    ing = ctx.outputs["ingest"]
    masks = ctx.outputs["segment"]["masks"]
    frames = out["frames"]
    truth = cl if cl["geometry"] == "truth" else cl.get("other")
    scores: dict[int, Out] = {}
    if truth is not None and truth["geometry"] == "truth":
        tmasks = ctx.outputs["synth"]["masks"]
        for f in frames:
            if f not in truth["layers"]:
                continue
            r = ctx.add(Node(f"{STAGE}/reference/{f:06d}", composite, STAGE,
                             inputs={"frame": ing["frames"][f], "layer": truth["layers"][f], "mask": tmasks[f]},
                             params=CompositeParams(frame=f), frame=f))
            s = ctx.add(Node(f"{STAGE}/score/{f:06d}", score_composite, STAGE,
                             inputs={"result": out["composites"][f], "reference": Out(r.id)}, params=ScoreParams(frame=f), frame=f))
            scores[f] = Out(s.id)
    jitter: dict[int, Out] = {}
    layers = cl["layers"]
    for prev, f in zip(frames[:-1], frames[1:]):
        j = ctx.add(Node(f"{STAGE}/jitter/{f:06d}", garment_jitter, STAGE,
                         inputs={"layer": layers[f], "warp": out["warps"][f], "previous": out["warps"][prev], "flow": out["flows"][f],
                                 "mask": masks[f]},
                         params=JitterParams(frame=f), frame=f))
        jitter[f] = Out(j.id)
    out["scores"], out["jitter"] = scores, jitter


def _warps(ctx: Context, o: dict[str, Any]) -> list[SimpleNamespace]:
    # their scores only: the fields themselves are ~16 MB a 1080p frame
    return [SimpleNamespace(**ctx.fields(o["warps"][f])) for f in o["frames"]]


def metrics(ctx: Context) -> dict[str, float] | None:
    o = ctx.outputs[STAGE]
    ws = _warps(ctx, o)

    def mean(name: str) -> float:
        return float(np.mean([getattr(w, name) for w in ws]))

    ob, om, oa = mean("outside_before"), mean("outside_motion"), mean("outside_after")
    bb, bm, ba = mean("boundary_before"), mean("boundary_motion"), mean("boundary_after")
    comps = [SimpleNamespace(**ctx.fields(o["composites"][f])) for f in o["frames"]]
    m: dict[str, float] = {
        "frames": len(o["frames"]),
        "fit_keyframes": len(o["keyframes"]),
        "outside_frac_before": round(ob, 5), "outside_frac_motion": round(om, 5), "outside_frac_after": round(oa, 5),
        "boundary_px_before": round(bb, 3), "boundary_px_motion": round(bm, 3), "boundary_px_after": round(ba, 3),
        "misalignment_after_over_before": round(oa / ob, 4) if ob > 0 else 0.0,
        "boundary_after_over_before": round(ba / bb, 4) if bb > 0 else 0.0,
        "tracks_per_frame": round(float(np.mean([w.tracks for w in ws])), 1),
        "uncovered_frac_mean": round(float(np.mean([c.uncovered_frac for c in comps])), 5),
        "warp_s_per_frame": round(float(np.mean(ctx.wall_s(list(o["raw"].values())))
                                        + np.mean(ctx.wall_s(list(o["warps"].values())))), 4),
        "composite_s_per_frame": round(float(np.mean(ctx.wall_s(list(o["composites"].values())))), 4),
        "flow_s_per_frame": round(float(np.mean(ctx.wall_s(list(o["flows"].values())) or [0.0])), 4),
    }
    if o.get("jitter"):
        js = [ctx.read(r) for r in o["jitter"].values()]
        m["jitter_px_before"] = round(float(np.mean([j["before"] for j in js])), 4)
        m["jitter_px_after"] = round(float(np.mean([j["after"] for j in js])), 4)
    if o.get("scores"):
        ss = [ctx.read(r) for r in o["scores"].values()]
        m["psnr_db"] = round(float(np.mean([s["psnr_db"] for s in ss])), 3)
        m["psnr_db_min"] = round(float(np.min([s["psnr_db"] for s in ss])), 3)
        m["ssim"] = round(float(np.mean([s["ssim"] for s in ss])), 5)
        m["ssim_min"] = round(float(np.min([s["ssim"] for s in ss])), 5)
        m["garment_iou_vs_reference"] = round(float(np.mean([s["garment_iou"] for s in ss])), 5)
    return m


def flags(ctx: Context) -> list[str]:
    o = ctx.outputs[STAGE]
    kind = "chosen automatically" if o["automatic"] else "from edits"
    notes = [f"composite: fit keyframes {kind}: {', '.join(map(str, o['keyframes']))}"]
    worse = []
    for f, ref in o["warps"].items():
        if ref.node in ctx.result.digests:
            w = ctx.fields(ref)
            if w["outside_after"] > w["outside_before"] + 0.02:
                worse.append(f)
    if worse:
        notes.append(f"composite: the warp made the fit worse at {len(worse)} frame(s) ({', '.join(map(str, worse[:8]))}"
                     f"{' ...' if len(worse) > 8 else ''}); add a fit keyframe or a contour segment there ({HOW})")
    return notes


# --------------------------------------------------------------------------------------
def stage_minutes(ctx: Context) -> dict[str, float]:
    """CPU minutes per stage: the seconds every node of the graph took when it was computed."""
    per: dict[str, float] = defaultdict(float)
    for nid, key in ctx.result.keys.items():
        node = ctx.graph.nodes.get(nid)
        m = ctx.store.manifest(key)
        if node is not None and m is not None:
            per[node.stage] += m.wall_s
    return {k: round(v / 60.0, 2) for k, v in per.items()}


def all_metrics(ctx: Context, stages: Any) -> dict[str, dict[str, Any]]:
    """Every built stage's metrics, each remembered in the store under a key of its code, the
    sequence's spec and the results it can read (the stage's nodes, everything upstream of them
    and the synthetic truth): a re-run after an edit recomputes only the metrics of the stages the
    edit reached (a segmentation's boundary F over every frame takes ~10 s)."""
    from flows.recipe import code_of
    from flows.codehash import code_digest

    memo_id = hash_struct("stage-metrics", ctx.seq.index_id)
    memo = ctx.store.read_index(memo_id).get("stages", {})
    truth = [nid for nid, n in ctx.graph.nodes.items() if n.stage == "synth"]
    out: dict[str, dict[str, Any]] = {}
    changed = False
    for s in stages:
        if s.metrics is None or s.name not in ctx.outputs:
            continue
        need = ctx.graph.upstream([nid for nid, n in ctx.graph.nodes.items() if n.stage == s.name] + truth)
        key = None
        if all(nid in ctx.result.digests for nid in need):
            key = hash_struct("stage-metrics", s.name, code_digest(code_of(s.metrics)), ctx.seq.spec.model_dump(mode="json"),
                              [(nid, ctx.result.keys.get(nid), ctx.result.digests[nid]) for nid in need])
            hit = memo.get(s.name)
            if hit is not None and hit.get("key") == key:
                if hit["metrics"]:
                    out[s.name] = hit["metrics"]
                continue
        try:
            got = s.metrics(ctx)
        except LookupError:  # a metric that needs nodes only `reclothe eval` builds
            continue
        if got:
            out[s.name] = got
        if key is not None:
            memo[s.name] = {"key": key, "metrics": json.loads(json.dumps(got or {}))}
            changed = True
    if changed:
        ctx.store.write_index(memo_id, {"sequence": ctx.seq.name, "stages": memo})
    return out


def report(ctx: Context, out_dir: Path) -> list[Path]:
    from flows.registry import STAGES

    o = ctx.outputs[STAGE]
    edits = ctx.seq.edits
    warp_frames = sorted({e.frame for e in edits.fit_keyframes} | {c.frame for c in edits.contour_pairs})
    minutes = stage_minutes(ctx)
    stage_metrics = all_metrics(ctx, STAGES)
    rep = {
        "sequence": ctx.seq.name,
        "frames": len(o["frames"]),
        "edited_frames": {"pose": len({e.frame for e in edits.pose_keyframes}), "warp": len(warp_frames),
                          "mask": len({e.frame for e in edits.mask_keyframes})},
        "fit_keyframes": {"frames": o["keyframes"], "automatic": o["automatic"]},
        "processing_cpu_min": {**minutes, "total": round(sum(minutes.values()), 2)},
        "this_run": {"nodes": len(ctx.graph), "reused": ctx.result.hits, "recomputed": ctx.result.computed,
                     "wall_min": round(ctx.result.wall_s / 60.0, 2)},
        "metrics": stage_metrics,
        "thesis_table_6_1": {"note": "the thesis' numbers for its own footage (Intel Core i7, 3.2 GHz)",
                             "yoga": {"frames": 299, "edited_pose": 12, "edited_warp": 139, "processing_min": 1380}},
    }
    jp = out_dir / "report.json"
    jp.write_text(json.dumps(rep, indent=2))
    lines = [
        f"# {ctx.seq.name}: augmentation report",
        "",
        "| Scene | Frames | Edited frames (pose) | Edited frames (warp) | Processing time (CPU min) |",
        "|---|---|---|---|---|",
        f"| {ctx.seq.name} | {rep['frames']} | {rep['edited_frames']['pose']} | {rep['edited_frames']['warp']} | "
        f"{rep['processing_cpu_min']['total']} |",
        "| Yoga (thesis Table 6.1) | 299 | 12 | 139 | 1380 |",
        "",
        f"Fit keyframes ({'chosen automatically' if o['automatic'] else 'from edits'}): {', '.join(map(str, o['keyframes']))}",
        "",
        f"This run: {rep['this_run']['nodes']} nodes, {rep['this_run']['reused']} reused, "
        f"{rep['this_run']['recomputed']} recomputed, {rep['this_run']['wall_min']} min wall-clock.",
        "",
        "## CPU minutes per stage",
        "",
        "| stage | min |", "|---|---|",
        *[f"| {k} | {v} |" for k, v in minutes.items()],
        "",
        "## Metrics",
        "",
    ]
    for name, ms in stage_metrics.items():
        lines += [f"### {name}", "", "| metric | value |", "|---|---|", *[f"| {k} | {v} |" for k, v in ms.items()], ""]
    mp = out_dir / "report.md"
    mp.write_text("\n".join(lines))
    return [jp, mp]


def export(ctx: Context, out_dir: Path) -> list[Path]:
    """augmented.mp4, side_by_side.mp4, layers/garment/*.png (full-frame RGBA), layers/mask/*.png,
    composite/{composite_sheet,alignment_sheet}.png, report.json, report.md."""
    from tasks.ingest.contact import contact_sheet, ContactSheetParams, sample_frames

    o = ctx.outputs[STAGE]
    ing = ctx.outputs["ingest"]
    frames = o["frames"]
    fps = float(ing.get("fps") or 25.0)
    digest = {f: ctx.result.digests[o["composites"][f].node]["out"] for f in frames}
    src = {f: ctx.result.digests[ing["frames"][f].node][ing["frames"][f].output] for f in frames}

    @functools.lru_cache(maxsize=4)  # the two videos are encoded in step: each composite is decoded once
    def load(d: str) -> np.ndarray:
        return decode(ctx.store.read(d), CompositeFrame).rgb

    def load_pair(d: str) -> np.ndarray:
        a, b = d.split("|")
        left = decode(ctx.store.read(a), np.ndarray)
        return side_by_side(left, load(b), width=min(960, left.shape[1]))

    files = write_mp4s([(out_dir / "augmented.mp4", [digest[f] for f in frames], load),
                        (out_dir / "side_by_side.mp4", [f"{src[f]}|{digest[f]}" for f in frames], load_pair)], fps)
    masks = ctx.outputs["segment"]["masks"]

    def garment_png(f: int):
        def make() -> np.ndarray:
            c = decode(ctx.store.read(digest[f]), CompositeFrame)
            out = np.zeros(c.rgb.shape[:2] + (4,), np.uint8)
            x0, y0, x1, y1 = c.box
            out[y0:y1, x0:x1] = c.garment
            return out
        return make

    def mask_png(f: int):
        return lambda: ctx.read(masks[f], np.ndarray).astype(np.uint8) * 255

    layers = out_dir / "layers"
    write_pngs(layers / "garment", [(f"{f:06d}.png", digest[f], garment_png(f)) for f in frames])
    mdig = {f: ctx.result.digests[masks[f].node][masks[f].output] for f in frames}
    write_pngs(layers / "mask", [(f"{f:06d}.png", mdig[f], mask_png(f)) for f in frames])
    files += [layers / "garment", layers / "mask"]
    shown = sample_frames(frames, SHEET_FRAMES)
    sheet = contact_sheet([load(digest[f]) for f in shown], ContactSheetParams(labels=tuple(shown)))
    d = out_dir / STAGE
    files.append(write_png(d / "composite_sheet.png", sheet))
    cl = ctx.outputs["cloth"]
    pics = []
    for f in shown:
        pics.append(alignment_picture(ctx.read(ing["frames"][f], np.ndarray), ctx.read(cl["layers"][f], GarmentLayer),
                                      ctx.read(o["warps"][f], WarpField), ctx.read(masks[f], np.ndarray), AlignmentParams(frame=f)))
    files.append(write_png(d / "alignment_sheet.png", contact_sheet(pics, ContactSheetParams(labels=tuple(shown)))))
    warps = {str(f): {k: getattr(w, k) for k in ("outside_before", "outside_motion", "outside_after", "boundary_before",
                                                  "boundary_motion", "boundary_after", "tracks", "contour_points", "user_points")}
             | {"keys": list(w.keys)} for f, w in zip(frames, _warps(ctx, o))}
    (d / "alignment.json").write_text(json.dumps(warps, indent=1))
    files.append(d / "alignment.json")
    files += report(ctx, out_dir)
    return files
