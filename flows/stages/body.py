"""Body stage: initial pose edits -> shape at the reference frame -> rig -> per-frame pose
chains from every initial pose, forward and backward, each walked again towards its initial pose
in windows that start from the way out just beyond them (tasks/body/track.py, `return_walks`,
BodySpec.return_pass, return_window_s) -> the track filtered over time (`smooth_pose`,
BodySpec.smooth_s) -> each filtered pose realigned with its frame, held near it (tasks/body/realign.py,
BodySpec.realign_evals) -> the frames near a per-joint keyframe refitted towards it
(tasks/body/retouch.py)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from flows.graph import Node, Out, Resource
from flows.media import write_png
from flows.stages import Context
from flows.stages.synth import BODY
from schemas.errors import InputError
from tasks.body.fit import (
    EnergyParams,
    FittedBody,
    InitialPoseParams,
    PosedBodyParams,
    PoseFit,
    PoseFitParams,
    ShapeFit,
    ShapeFitParams,
    SilhouetteParams,
    body_silhouette,
    estimate_shape,
    fit_pose,
    initial_pose,
    keyframe_rotvecs,
    make_rig,
    posed_body,
    ReferencePoseParams,
    TruthPoseParams,
    reference_pose,
    truth_initial_pose,
)
from tasks.body.detector import DetectorConfig, KeypointParams, detect_keypoints, load_pose_detector
from tasks.body.keypoints import Keypoints
from tasks.body.realign import RealignParams, realign_pose
from tasks.body.retouch import POLISH, RefitParams, refit_pose
from tasks.body.rig import Rig, RigParams
from tasks.body.track import ReturnParams, SearchParams, SmoothPoseParams, refine_outward, return_pose, smooth_pose
from tasks.camera import Camera

STAGE = "body"
from tasks.synth.poses import POSES

HOW = f"give one with `reclothe edit pose SEQ --frame N --preset NAME` (presets: {', '.join(sorted(POSES))})"
DETECTOR = Resource(load_pose_detector, DetectorConfig(), packages=("mediapipe",))
#: a frame whose fitted silhouette overlaps the actor's mask less than this is flagged
DIVERGED_IOU = 0.8


def floor_of(ctx: Context) -> bool:
    spec = ctx.seq.spec.body
    if spec.floor is not None:
        return spec.floor
    return ctx.outputs.get("synth") is not None  # a synthetic world has its floor at z = 0


def pose_chains(frames: list[int], anchors: list[int]) -> list[list[int]]:
    """Chains of frames from every initial pose, forward and backward, each reaching halfway
    to the next initial pose (the thesis tracks backwards before its initial frame), so two
    initial poses give up to four chains to run in parallel.

    >>> pose_chains([0, 1, 2, 3, 4, 5, 6], [1, 5])
    [[1, 0], [1, 2, 3], [5, 4], [5, 6]]
    """
    frames = sorted(frames)
    keys = sorted(set(anchors) & set(frames))
    chains = []
    for i, k in enumerate(keys):
        lo = (keys[i - 1] + k) // 2 + 1 if i else frames[0]
        hi = (k + keys[i + 1]) // 2 if i + 1 < len(keys) else frames[-1]
        back = [f for f in reversed(frames) if lo <= f < k]
        ahead = [f for f in frames if k < f <= hi]
        chains += [c for c in ([k, *back], [k, *ahead]) if len(c) > 1]
    return chains


def return_walks(tail: list[int], window: int, lead: int) -> list[tuple[int, list[int], list[int]]]:
    """The return pass over `tail` (a chain's frames after its initial pose, in outward order)
    as walks `(start, lead, own)`, in walk order: the frame whose outward fit a walk starts
    from, the frames it walks through first (fitted, then dropped) and its own frames (whose
    return it gives). window 0: one walk from the chain's far end, which keeps its outward fit.
    Otherwise a walk per `window` frames, starting from the outward fit `lead` frames beyond
    the window, so that it can run as soon as the way out has passed there instead of after
    the whole chain: the walks run beside the way out and beside each other.

    >>> return_walks([1, 2, 3, 4, 5, 6, 7], 0, 0)
    [(7, [], [6, 5, 4, 3, 2, 1])]
    >>> return_walks([1, 2, 3, 4, 5, 6, 7], 3, 1)
    [(5, [4], [3, 2, 1]), (7, [], [6, 5, 4])]
    """
    if window < 0 or lead < 0 or (window and lead > window):
        raise InputError(f"return pass: window {window} and lead {lead} frames; expected both >= 0 and lead <= window")
    n = len(tail)
    if n < 2:
        return []
    size = window or n
    walks = []
    for lo in range(0, n - 1, size):
        hi = lo + size  # the window's frames: tail[lo:hi]
        s = min(n - 1, hi + lead)  # where the walk starts
        walks.append((tail[s], tail[hi:s][::-1], tail[lo:min(hi, s)][::-1]))
    return walks


def steering(chain: list[int], keys: set[int], span: int) -> dict[int, int]:
    """{frame: the per-joint keyframe that steers it} along `chain`: every frame within `span`
    chain steps of a keyframe in `keys` (the keyframe included), taking the nearest one (the
    one further along the chain on a tie); the chain's first frame (its initial pose) never.

    >>> steering([5, 6, 7, 8, 9, 10, 11], {7, 10}, 1)
    {6: 7, 7: 7, 8: 7, 9: 10, 10: 10, 11: 10}
    """
    if span < 0:
        raise InputError(f"steering: span {span}, expected >= 0 frames")
    at = [i for i, f in enumerate(chain) if i > 0 and f in keys]
    out: dict[int, int] = {}
    for i in range(1, len(chain)):
        near = [(abs(k - i), -k) for k in at if abs(k - i) <= span]
        if near:
            out[chain[i]] = chain[-min(near)[1]]
    return out


def shape_frames(frames: list[int], ref: int, fps: float, views: int, gap_s: float, step_s: float) -> tuple[list[int], list[int]]:
    """(track, views): the frames the shape fit tracks the pose through from the reference
    frame `ref`, in order, every `step_s` seconds, and the `views - 1` of them `gap_s` seconds
    apart that join its energy; forward where the sequence is long enough, else backward
    (as far as it goes).

    >>> shape_frames(list(range(30)), 0, 2.5, 3, 2.0, 0.4)
    ([1, 2, 3, 4, 5, 6, 7, 8, 9, 10], [5, 10])
    >>> shape_frames(list(range(12)), 10, 2.5, 2, 2.0, 0.4)
    ([9, 8, 7, 6, 5], [5])
    """
    if views <= 1:
        return [], []
    step = max(1, round(step_s * fps))
    gap = step * max(1, round(gap_s / step_s))
    ahead = [f for f in sorted(frames) if f > ref]
    behind = [f for f in sorted(frames, reverse=True) if f < ref]
    way = ahead if len(ahead) >= gap * (views - 1) or len(ahead) >= len(behind) else behind
    way = way[: gap * (views - 1)]
    track = way[step - 1 :: step]
    picked = way[gap - 1 :: gap]
    return track, [f for f in picked if f in track]


def build(ctx: Context) -> bool:
    seg = ctx.outputs.get("segment")
    if seg is None:
        return False
    masks: dict[int, Out] = seg["masks"]
    ing = ctx.outputs["ingest"]
    indices: list[int] = ing["indices"]
    camera: Out = ing["camera"]
    seq = ctx.seq
    edits = list(seq.edits.pose_keyframes)
    for e in edits:  # every edit is checked before anything runs
        if e.frame not in masks:
            raise InputError(f"pose keyframe at frame {e.frame}: not a frame of {seq.name!r} with a mask "
                             f"(frames {indices[0]}..{indices[-1]})")
        keyframe_rotvecs(e)
    anchors = sorted((e for e in edits if e.preset is not None), key=lambda e: e.frame)
    if not anchors:
        ctx.blocked[STAGE] = f"sequence {seq.name!r} has no initial pose (a pose keyframe with a preset); {HOW}"
        return False
    guides = {e.frame: e for e in edits if e.preset is None}
    kps: dict[int, Out] = {}
    if seq.spec.body.keypoints:
        for f in indices:
            node = ctx.add(Node(f"body/keypoints/{f:06d}", detect_keypoints, STAGE, inputs={"frame": ing["frames"][f]},
                                params=KeypointParams(frame=f), resources={"detector": DETECTOR}, frame=f))
            kps[f] = Out(node.id)

    def kp(f: int) -> dict[str, Out]:
        return {"keypoints": kps[f]} if f in kps else {}
    energy = EnergyParams(floor=floor_of(ctx))
    method = seq.spec.body.method
    ref = anchors[0]
    inits: dict[int, Out] = {}
    synth = ctx.outputs.get("synth")
    truth_init = seq.spec.body.truth_init
    if truth_init and synth is None:
        raise InputError(f"sequence {seq.name!r}: body.truth_init needs a synthetic sequence (one with a true pose)")
    for a in anchors:
        if truth_init:  # the upper bound: the true pose where the user gave a preset
            node = ctx.add(Node(f"body/initial/{a.frame:06d}", truth_initial_pose, STAGE, inputs={"pose": synth["bodies"][a.frame]},
                                params=TruthPoseParams(frame=a.frame), frame=a.frame))
        else:
            node = ctx.add(Node(f"body/initial/{a.frame:06d}", initial_pose, STAGE,
                                inputs={"mask": masks[a.frame], "camera": camera, **kp(a.frame)}, edits={"edit": a},
                                params=InitialPoseParams(frame=a.frame, energy=energy), resources={"body": BODY}, frame=a.frame))
        inits[a.frame] = Out(node.id)
    spec = seq.spec.body
    fps = float(ing.get("fps") or 25.0)
    track, views = shape_frames(indices, ref.frame, fps, spec.shape_views, spec.shape_view_gap_s,
                                spec.shape_track_s)
    more: dict[str, Any] = {}
    if track:
        more["track_masks"] = [masks[f] for f in track]
        if all(f in kps for f in track):
            more["track_keypoints"] = [kps[f] for f in track]
    shape = ctx.add(Node("body/shape", estimate_shape, STAGE, inputs={"init": inits[ref.frame], "mask": masks[ref.frame], "camera": camera, **kp(ref.frame), **more},
                         params=ShapeFitParams(frame=ref.frame, energy=energy, track=tuple(track), views=tuple(views),
                                               keypoint_weight=spec.shape_keypoints if spec.keypoints else 0.0,
                                               **({} if spec.micro else {"micro_evals": 0})),
                         resources={"body": BODY}))
    rig = ctx.add(Node("body/rig", make_rig, STAGE, inputs={"fit": Out(shape.id)}, params=RigParams(), resources={"body": BODY}))
    ref_node = ctx.add(Node(f"body/pose/{ref.frame:06d}", reference_pose, STAGE, inputs={"fit": Out(shape.id)},
                             params=ReferencePoseParams(frame=ref.frame), frame=ref.frame))
    fits: dict[int, Out] = {ref.frame: Out(ref_node.id)}
    for a in anchors[1:]:  # a later initial pose: its preset pinned, its root refined on the fitted body
        node = ctx.add(Node(f"body/pose/{a.frame:06d}", fit_pose, STAGE,
                            inputs={"rig": Out(rig.id), "mask": masks[a.frame], "camera": camera, "prev": inits[a.frame], **kp(a.frame)},
                            edits={"guide": a}, params=PoseFitParams(frame=a.frame, energy=energy, method=method, guide_frame=a.frame), frame=a.frame))
        fits[a.frame] = Out(node.id)
    span = int(spec.guide_span_s * fps + 0.5)  # [frames]
    carried = {f for f, e in guides.items() if e.carry}

    def refit(f: int, track: Out, keyed: Out, g: int) -> Out:
        node = ctx.add(Node(
            f"body/refit/{f:06d}", refit_pose, STAGE,
            inputs={"rig": Out(rig.id), "mask": masks[f], "camera": camera, "track": track, "keyed": keyed, **kp(f)},
            edits={"guide": guides[g]},
            params=RefitParams(fit=PoseFitParams(frame=f, energy=energy, method=method, guide_frame=g, **POLISH), span=span), frame=f,
        ))
        return Out(node.id)

    tracked: dict[int, Out] = {}  # the automatic track's fits
    steers: dict[int, int] = {}  # {frame: the keyframe that steers it}
    for chain in pose_chains(indices, [a.frame for a in anchors]):
        steer = steering(chain, set(guides), span)
        steers.update(steer)
        prev = fits[chain[0]]
        for f in chain[1:]:
            node = ctx.add(Node(
                f"body/pose/{f:06d}", fit_pose, STAGE,
                inputs={"rig": Out(rig.id), "mask": masks[f], "camera": camera, "prev": prev, **kp(f)},
                params=PoseFitParams(frame=f, energy=energy, method=method), frame=f,
            ))
            fits[f] = prev = tracked[f] = Out(node.id)
            if f in carried:  # the tracking goes on from the corrected pose
                fits[f] = prev = refit(f, tracked[f], tracked[f], f)
        if spec.return_pass:
            # the way back, in walks from beyond each window towards the initial pose (one walk
            # from the chain's far end by default); a carried keyframe keeps its fit and the
            # frames before it go on from its outward fit, so that they do not depend on the
            # edit. Each frame's two optimisations, from the neighbour's return and from its own
            # outward fit, are two nodes, side by side; a walk's lead-in frames are fitted the
            # same way under their own names, and only carry the walk into its window
            outward = dict(tracked)
            window = int(round(spec.return_window_s * fps))
            lead = min(int(round(spec.return_lead_s * fps)), window)  # the spec keeps it within the window
            for start, lead_in, own in return_walks(chain[1:], window, lead):
                back = outward[start]
                for f in [*lead_in, *own]:
                    if f in carried:
                        back = outward[f]
                        continue
                    pre = "body/return/lead" if f in lead_in else "body/return"
                    common = {"rig": Out(rig.id), "mask": masks[f], "camera": camera, "prev": back, **kp(f)}
                    fp = PoseFitParams(frame=f, energy=energy, method=method)
                    first = ctx.add(Node(f"{pre}/neighbour/{f:06d}", fit_pose, STAGE, inputs=common, params=fp, frame=f))
                    second = ctx.add(Node(f"{pre}/outward/{f:06d}", refine_outward, STAGE,
                                          inputs={**common, "start": outward[f]}, params=fp, frame=f))
                    node = ctx.add(Node(f"{pre}/{f:06d}", return_pose, STAGE,
                                        inputs={**common, "neighbour": Out(first.id), "outward": Out(second.id)},
                                        params=ReturnParams(fit=fp, search=SearchParams(
                                            evals=spec.search_evals, below_iou=spec.search_below_iou)), frame=f))
                    back = Out(node.id)
                    if f not in lead_in:
                        fits[f] = tracked[f] = back
    reach = int(round(spec.smooth_s * fps))  # the triangle's half-width [frames]
    if reach >= 2:  # the automatic track filtered over time; initial poses and carried keyframes kept
        weights = tuple(float(reach - abs(k)) for k in range(1 - reach, reach))
        h = reach - 1
        base = dict(fits)
        keep = {a.frame for a in anchors} | carried
        for i, f in enumerate(indices):
            if f in keep:
                continue
            window = [base[indices[min(max(i + k, 0), len(indices) - 1)]] for k in range(-h, h + 1)]
            node = ctx.add(Node(
                f"body/smooth/{f:06d}", smooth_pose, STAGE,
                inputs={"rig": Out(rig.id), "mask": masks[f], "camera": camera, "window": window, **kp(f)},
                params=SmoothPoseParams(fit=PoseFitParams(frame=f, energy=energy, method=method), weights=weights,
                                        max_iou_loss=spec.smooth_iou_loss), frame=f,
            ))
            fits[f] = tracked[f] = Out(node.id)
            if spec.realign_evals > 0:  # the filtered pose refitted to the frame, held near it
                node = ctx.add(Node(
                    f"body/realign/{f:06d}", realign_pose, STAGE,
                    inputs={"rig": Out(rig.id), "mask": masks[f], "camera": camera, "fit": fits[f], **kp(f)},
                    params=RealignParams(fit=PoseFitParams(frame=f, energy=energy, method=method), evals=spec.realign_evals,
                                         move_m=spec.realign_move_m), frame=f,
                ))
                fits[f] = tracked[f] = Out(node.id)
    for f, g in sorted(steers.items()):  # every keyframe's frames are tracked by now
        if f not in carried:
            fits[f] = refit(f, tracked[f], tracked[g], g)
    tracked = {f: tracked[f] for f in steers}
    bodies: dict[int, Out] = {}
    sils: dict[int, Out] = {}
    for f in indices:
        b = ctx.add(Node(f"body/mesh/{f:06d}", posed_body, STAGE, inputs={"rig": Out(rig.id), "fit": fits[f]},
                         params=PosedBodyParams(frame=f), frame=f))
        bodies[f] = Out(b.id)
        s = ctx.add(Node(f"body/silhouette/{f:06d}", body_silhouette, STAGE,
                         inputs={"body": bodies[f], "rig": Out(rig.id), "camera": camera}, params=SilhouetteParams(frame=f), frame=f))
        sils[f] = Out(s.id)
    unsteered = dict(bodies)
    for f, track in sorted(tracked.items()):
        b = ctx.add(Node(f"body/mesh/unsteered/{f:06d}", posed_body, STAGE, inputs={"rig": Out(rig.id), "fit": track},
                         params=PosedBodyParams(frame=f), frame=f))
        unsteered[f] = Out(b.id)
    ctx.outputs[STAGE] = {"shape": Out(shape.id), "rig": Out(rig.id), "fits": fits, "bodies": bodies, "silhouettes": sils,
                          "unsteered": unsteered,
                          "anchors": [a.frame for a in anchors], "guides": sorted(guides), "reference": ref.frame, "keypoints": kps}
    return True


def flags(ctx: Context) -> list[str]:
    """Frames whose cached fit overlaps the actor's silhouette less than DIVERGED_IOU (at the
    fitting resolution): candidates for a pose edit."""
    o = ctx.outputs[STAGE]
    bad = []
    for f, ref in sorted(o["fits"].items()):
        if ref.node in ctx.result.digests:
            fit = ctx.read(ref, PoseFit)
            if fit.iou < DIVERGED_IOU:
                bad.append((f, fit.iou))
    if not bad:
        return []
    shown = ", ".join(f"{f} ({v:.2f})" for f, v in bad[:12]) + (" ..." if len(bad) > 12 else "")
    return [f"body: {len(bad)} frame(s) fit the silhouette with IoU below {DIVERGED_IOU}: {shown}; "
            f"correct one with `reclothe edit pose {ctx.seq.name} --frame N --joint NAME --rot x,y,z`"]


def export(ctx: Context, out_dir: Path) -> list[Path]:
    """out/SEQ/body/: motion.bvh, body.glb (animated), camera.json, shape.json, fits.json,
    keypoints.json (the detector's landmarks, when used) and fit_sheet.png, sampled frames
    with the fitted body tinted green and the actor's mask outlined red."""
    from tasks.body.export import camera_json, contact_sheet_overlay, motion_bvh, animated_gltf

    o = ctx.outputs[STAGE]
    d = out_dir / STAGE
    d.mkdir(parents=True, exist_ok=True)
    rig: Rig = ctx.read(o["rig"], Rig)
    cam: Camera = ctx.read(ctx.outputs["ingest"]["camera"], Camera)
    frames = sorted(o["fits"])

    def fit_row(f: int) -> dict[str, Any]:
        p: PoseFit = ctx.read(o["fits"][f], PoseFit)
        return {"rotvecs": np.asarray(p.rotvecs, np.float32).tolist(), "root": np.asarray(p.root_translation, np.float32).tolist(),
                "iou_fit": p.iou, "energy": round(p.energy, 2), "seconds": p.seconds, "evaluations": p.evaluations}

    # each frame's fit read once and remembered under its digest: a re-run after an edit reads the refitted frames
    fits = ctx.per_frame("body-export/fits", frames, lambda f: [o["fits"][f]], fit_row)
    fps = float(ctx.outputs["ingest"].get("fps") or 25.0)
    rot = np.asarray([fits[f]["rotvecs"] for f in frames], np.float32)
    trans = np.asarray([fits[f]["root"] for f in frames], np.float32)
    (d / "motion.bvh").write_text(motion_bvh(rig, trans, rot, fps))
    (d / "body.glb").write_bytes(animated_gltf(rig, trans, rot, fps))
    (d / "camera.json").write_text(json.dumps(camera_json(cam, frames), indent=1))
    shape: ShapeFit = ctx.read(o["shape"], ShapeFit)
    (d / "shape.json").write_text(json.dumps(shape.shape.model_dump(mode="json"), indent=2))
    (d / "fits.json").write_text(json.dumps({str(f): {k: fits[f][k] for k in ("iou_fit", "energy", "seconds", "evaluations")}
                                            for f in frames}, indent=1))
    files = [d / "motion.bvh", d / "body.glb", d / "camera.json", d / "shape.json", d / "fits.json"]
    if o["keypoints"]:  # the detector's landmarks, for checking the fit or feeding other tools
        from tasks.body.keypoints import LANDMARKS

        def kp_row(f: int) -> dict[str, Any]:
            k: Keypoints = ctx.read(o["keypoints"][f], Keypoints)
            return {"found": bool(k.found), "uv": np.round(k.uv, 2).tolist(), "visibility": np.round(k.visibility, 3).tolist(),
                    "world": np.round(k.world, 4).tolist()}

        kps = ctx.per_frame("body-export/keypoints", [f for f in frames if f in o["keypoints"]], lambda f: [o["keypoints"][f]], kp_row)
        (d / "keypoints.json").write_text(json.dumps({
            "landmarks": list(LANDMARKS), "units": "uv: source pixels from the top-left corner; world: metres, hip-centred, camera axes",
            "frames": {str(f): v for f, v in kps.items()}}))
        files.append(d / "keypoints.json")
    from tasks.ingest.contact import sample_frames

    shown = sample_frames(frames)
    sheet = contact_sheet_overlay([ctx.read(ctx.outputs["ingest"]["frames"][f], np.ndarray) for f in shown],
                                  [ctx.read(o["silhouettes"][f], np.ndarray) for f in shown], shown,
                                  [ctx.read(ctx.outputs["segment"]["masks"][f], np.ndarray) for f in shown])
    write_png(d / "fit_sheet.png", sheet)
    return [*files, d / "fit_sheet.png"]


def _keypoint_dists(cam: Camera, frame: int, k: Keypoints, joints: np.ndarray) -> list[float]:
    """Distances [px, source resolution] between a frame's detected landmarks (visibility
    >= 0.5) and the projections of the matching joints (J, 3) [m]."""
    from tasks.body.joints import INDEX
    from tasks.body.keypoints import JOINT_LANDMARKS, joint_uv
    from tasks.body.silhouette import fit_view

    idx = [INDEX[j] for j, _ in JOINT_LANDMARKS]
    uv, vis = joint_uv(k)
    proj, _ = fit_view(cam, frame, cam.height).project(np.asarray(joints, np.float64)[idx])
    return [float(d) for d in np.linalg.norm(proj - uv, axis=1)[vis >= 0.5]]


def _median(values: list[list[float]]) -> float | None:
    d = [x for v in values for x in v]
    return round(float(np.median(d)), 2) if d else None


def metrics(ctx: Context) -> dict[str, float] | None:
    """The body's scores over every frame. Each frame's own numbers (silhouette IoU against the
    masks and the truth, joint errors, landmark distances) are remembered under the digests of
    what they read (`Context.per_frame`), so a report after a pose edit reads only the frames
    the edit refitted."""
    from tasks.body.export import shape_errors
    from tasks.metrics import joint_angle_errors_deg, mask_iou, mpjpe, orientation_error_deg, pa_mpjpe
    from tasks.body.joints import MAJOR_JOINTS
    from tasks.synth.frame import BodyFrame, RestBody

    o = ctx.outputs[STAGE]
    seg = ctx.outputs["segment"]
    synth = ctx.outputs.get("synth")
    kp = o["keypoints"]
    frames = sorted(o["fits"])
    cam: Camera = ctx.read(ctx.outputs["ingest"]["camera"], Camera)

    def refs(f: int) -> list[Out]:
        r = [o["fits"][f], o["silhouettes"][f], seg["masks"][f], ctx.outputs["ingest"]["camera"]]
        if f in kp:
            r += [kp[f], o["bodies"][f]]
        if synth is not None:
            r += [synth["masks"][f], synth["bodies"][f], o["bodies"][f]]
        return r

    def frame(f: int) -> dict[str, Any]:
        fit: PoseFit = ctx.read(o["fits"][f], PoseFit)
        sil = ctx.read(o["silhouettes"][f], np.ndarray)
        v: dict[str, Any] = {"iou_seg": float(mask_iou(sil, ctx.read(seg["masks"][f], np.ndarray))), "seconds": fit.seconds,
                             "evaluations": fit.evaluations}
        body = ctx.read(o["bodies"][f], FittedBody) if (f in kp or synth is not None) else None
        gt = ctx.read(synth["bodies"][f], BodyFrame) if synth is not None else None
        if f in kp:
            k = ctx.read(kp[f], Keypoints)
            v["found"] = bool(k.found)
            v["fit_px"] = _keypoint_dists(cam, f, k, body.joints)
            if gt is not None:
                v["detector_px"] = _keypoint_dists(cam, f, k, gt.joints)
        if gt is not None:
            v["iou_gt"] = float(mask_iou(sil, ctx.read(synth["masks"][f], np.ndarray)))
            v["mpjpe"] = float(mpjpe(body.joints, gt.joints))
            v["pa_mpjpe"] = float(pa_mpjpe(body.joints, gt.joints))
            v["angles"] = [float(a) for a in joint_angle_errors_deg(body.rotvecs, gt.rotvecs)]
            if body.vertices.shape == gt.vertices.shape:  # the same mesh: which way the head faces
                v["head_deg"] = orientation_error_deg(body.vertices[head], gt.vertices[head])
        return v

    head = np.zeros(0, int)
    if synth is not None:
        head = np.flatnonzero(ctx.read(synth["rest"], RestBody).body_part == MAJOR_JOINTS.index("head"))

    per = ctx.per_frame("body-metrics", frames, refs, frame)
    iou_seg = [per[f]["iou_seg"] for f in frames]
    ran = [per[f] for f in frames if per[f]["evaluations"]]
    shape: ShapeFit = ctx.read(o["shape"], ShapeFit)
    out: dict[str, Any] = {
        "frames": len(frames),
        "iou_seg_mean": round(float(np.mean(iou_seg)), 5),
        "iou_seg_min": round(float(np.min(iou_seg)), 5),
        "diverged_frames": sum(1 for v in iou_seg if v < DIVERGED_IOU),  # which: `reclothe status`, out/SEQ/body/fits.json
        "diverged_iou": DIVERGED_IOU,
        "pose_s_per_frame": round(float(np.mean([v["seconds"] for v in ran])), 3) if ran else 0.0,
        "pose_evals_per_frame": round(float(np.mean([v["evaluations"] for v in ran] or [0])), 1),
        "shape_s": shape.seconds,
        "initial_pose_edits": len(o["anchors"]),
        "initial_pose_from_truth": ctx.seq.spec.body.truth_init,
        "thesis_optimiser": ctx.seq.spec.body.method == "nelder-mead",
        "pose_edits": len(o["guides"]),
        **{f"shape.{k}": v for k, v in shape.shape.macro.items()},
        "shape.micro_changes": len([v for v in shape.shape.micro.values() if v]),
        "keypoints": bool(kp),
    }
    with_kp = [f for f in frames if f in kp]
    if with_kp:
        out["keypoints.frames_found"] = sum(per[f]["found"] for f in with_kp)
        # median landmark distances [px]: the fitted joints' (how closely the fit follows them) and,
        # on synthetic sequences, the true joints' (how good the detector is); absent when none was found
        px = {"fit_px_median": _median([per[f]["fit_px"] for f in with_kp])}
        if synth is not None:
            px["detector_px_median"] = _median([per[f]["detector_px"] for f in with_kp])
        out |= {f"keypoints.{k}": v for k, v in px.items() if v is not None}
    if synth is None:
        return out
    mp = [per[f]["mpjpe"] for f in frames]
    ang = np.asarray([per[f]["angles"] for f in frames], np.float64)  # N x J
    rig: Rig = ctx.read(o["rig"], Rig)
    rest: RestBody = ctx.read(synth["rest"], RestBody)
    shp = shape_errors(rig, rest.vertices, rest.joints)
    out |= {
        "iou_gt_mean": round(float(np.mean([per[f]["iou_gt"] for f in frames])), 5),
        "iou_gt_min": round(float(np.min([per[f]["iou_gt"] for f in frames])), 5),
        "mpjpe_mm": round(float(np.mean(mp)), 2),
        "pa_mpjpe_mm": round(float(np.mean([per[f]["pa_mpjpe"] for f in frames])), 2),
        "mpjpe_mm_max": round(float(np.max(mp)), 2),
        "joint_angle_deg_mean": round(float(ang[:, 1:].mean()), 3),
        **({"head_orientation_deg": round(float(np.mean([per[f]["head_deg"] for f in frames])), 2)}
           if all("head_deg" in per[f] for f in frames) else {}),
        **{f"joint_angle_deg.{n}": round(float(ang[:, j].mean()), 3) for j, n in enumerate(MAJOR_JOINTS)},
        **shp,
    }
    return out
