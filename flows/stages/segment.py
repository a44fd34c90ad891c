"""Segment stage: keyframe masks -> per-chain priors -> graph-cut chains restarted at keyframes."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from flows.graph import FileInput, Node, Out, Resource, chain_order
from flows.stages import Context
from schemas.errors import InputError
from store.hashing import file_digest
from tasks.metrics import boundary_f, mask_iou
from tasks.segment.baseline import GrabCutParams, grabcut_propagate
from tasks.segment.graphcut import GraphCutParams, segment_frame
from tasks.body.detector import DetectorConfig, load_pose_detector
from tasks.segment.keyframes import HOW, KeyframeParams, ReadMaskParams, keyframe_mask, read_mask
from tasks.segment.person import PersonParams, person_prior
from tasks.segment.priors import PriorParams, learn_priors

STAGE = "segment"
#: BlazePose with its segmentation head, one per worker (the body stage's keypoint detector runs without it)
PERSON = Resource(load_pose_detector, DetectorConfig(segmentation=True), packages=("mediapipe",))


def uses_person(ctx: Context) -> bool:
    """The sequence's `segment.person`, or by default: yes for footage, no for a synthetic sequence."""
    spec = ctx.seq.spec.segment
    if spec.person is not None:
        return spec.person
    return ctx.outputs.get("synth") is None


def _file(path: Path, what: str) -> FileInput:
    if not path.is_file():
        raise InputError(f"{what} {path} does not exist")
    return FileInput(str(path), file_digest(path))


def truth_keyframes(indices: list[int], count: int) -> list[int]:
    """`count` frames evenly spread over `indices`, first and last included."""
    if count <= 0:
        return []
    if count >= len(indices):
        return list(indices)
    pick = np.linspace(0, len(indices) - 1, count).round().astype(int)
    return sorted({indices[i] for i in pick})


def build(ctx: Context) -> bool:
    ing = ctx.outputs["ingest"]
    frames: dict[int, Out] = ing["frames"]
    indices: list[int] = ing["indices"]
    seq = ctx.seq
    person: dict[int, Out] = {}
    if uses_person(ctx):
        for f in indices:
            node = ctx.add(Node(f"segment/person/{f:06d}", person_prior, STAGE, inputs={"frame": frames[f]},
                                params=PersonParams(frame=f), resources={"detector": PERSON}, frame=f))
            person[f] = Out(node.id)
    keys: dict[int, Out] = {}
    for edit in seq.edits.mask_keyframes:
        if edit.frame not in frames:
            raise InputError(f"mask keyframe at frame {edit.frame} is not a frame of {seq.name!r} (frames {indices[0]}..{indices[-1]})")
        files = {name: _file(seq.spec.resolve(p, seq.edits_path.parent), f"keyframe {edit.frame} {name}")
                 for name, p in (("mask", edit.mask), ("fg", edit.fg), ("bg", edit.bg)) if p is not None}
        inputs = {"frame": frames[edit.frame]} | ({"person": person[edit.frame]} if person and edit.mask is None else {})
        node = ctx.add(Node(f"segment/keyframe/{edit.frame:06d}", keyframe_mask, STAGE, inputs=inputs,
                            edits={"edit": edit}, files=files, params=KeyframeParams(frame=edit.frame), frame=edit.frame))
        keys[edit.frame] = Out(node.id)
    synth = ctx.outputs.get("synth")
    if synth is not None:  # ground-truth keyframes a recipe hands over as if a user had drawn them
        for f in truth_keyframes(indices, synth["params"].truth_keyframes):
            keys.setdefault(f, synth["masks"][f])
    if not keys:
        ctx.blocked[STAGE] = f"sequence {seq.name!r} has no keyframe mask to learn the segmentation from; {HOW}"
        return False
    order = sorted(keys)
    present = set(indices)
    spec = seq.spec.segment
    moving = spec.camera == "moving"
    gc_params = GraphCutParams(scale=spec.scale)

    def neighbour(k: int) -> int | None:  # the frame the residual-motion table learns against
        return k + 1 if k + 1 in present else (k - 1 if k - 1 in present else None)

    priors: dict[tuple[int, ...], Out] = {}
    masks: dict[int, Out] = dict(keys)
    for chain in chain_order(indices, order):
        k = chain[0]
        # a chain learns from the keyframes that bound it (its start, and the next keyframe for
        # a forward chain), so editing one keyframe recomputes only the chains it bounds
        forward = len(chain) < 2 or chain[1] > k
        later = [x for x in order if x > k]
        used = (k, later[0]) if forward and later else (k,)
        if used not in priors:
            consecutive = (False, *(b == a + 1 for a, b in zip(used, used[1:])))
            inputs = {"frames": [frames[u] for u in used], "masks": [keys[u] for u in used]}
            near = [neighbour(u) for u in used]
            if moving and all(n is not None for n in near):
                inputs["neighbours"] = [frames[n] for n in near]
            node = ctx.add(Node(
                f"segment/priors/{'-'.join(f'{u:06d}' for u in used)}", learn_priors, STAGE,
                inputs=inputs, params=PriorParams(consecutive=consecutive, scale=spec.scale),
            ))
            priors[used] = Out(node.id)
        prev2, prev = masks[k], masks[k]
        for before, f in zip(chain, chain[1:]):
            inputs = {"frame": frames[f], "priors": priors[used], "prev": prev, "prev2": prev2}
            if moving:
                inputs["prev_frame"] = frames[before]
            if person:
                inputs["person"] = person[f]
            node = ctx.add(Node(
                f"segment/mask/{f:06d}", segment_frame, STAGE, inputs=inputs, params=gc_params, frame=f,
            ))
            masks[f] = Out(node.id)
            prev2, prev = prev, masks[f]
    truth: dict[int, Out] = {}
    if synth is not None:
        truth = dict(synth["masks"])
    elif seq.spec.masks:
        folder = seq.spec.resolve(seq.spec.masks, seq.base_dir)
        if folder.is_dir():
            files = sorted(p for p in folder.iterdir() if p.suffix.lower() == ".png")
            w, h = ing["size"]
            for i in indices:
                if i < len(files):
                    node = ctx.add(Node(f"segment/truth/{i:06d}", read_mask, STAGE, files={"mask": _file(files[i], "mask")},
                                        params=ReadMaskParams(width=w, height=h, frame=i), frame=i))
                    truth[i] = Out(node.id)
    baseline: dict[int, Out] = {}
    if ctx.evaluates(STAGE) and truth:  # the standard tool on the same frames, from the same keyframes
        for chain in chain_order(indices, order):
            prev = keys[chain[0]]
            for f in chain[1:]:
                node = ctx.add(Node(f"segment/grabcut/{f:06d}", grabcut_propagate, STAGE,
                                    inputs={"frame": frames[f], "prev": prev}, params=GrabCutParams(), frame=f))
                baseline[f] = prev = Out(node.id)
    ctx.outputs[STAGE] = {"masks": masks, "keyframes": order, "truth": truth, "baseline": baseline, "person": person}
    return True


def export(ctx: Context, out_dir: Path) -> list[Path]:
    """Masks as PNGs (out/SEQ/segment/masks/NNNNNN.png) and a mask overlay of sampled frames."""
    from flows.media import write_pngs

    o = ctx.outputs[STAGE]
    d = out_dir / STAGE / "masks"

    def png(ref: Out) -> Callable[[], np.ndarray]:
        return lambda: ctx.read(ref, np.ndarray).astype(np.uint8) * 255

    write_pngs(d, [(f"{i:06d}.png", ctx.result.digests[ref.node][ref.output], png(ref)) for i, ref in o["masks"].items()])
    return [d]


def metrics(ctx: Context) -> dict[str, float] | None:
    o = ctx.outputs[STAGE]
    if not o["truth"]:
        return None
    frames = sorted(set(o["truth"]) & set(o["masks"]) - set(o["keyframes"]))
    if not frames:
        return None
    ious, bfs, pred_change, true_change = [], [], [], []
    prev_p = prev_t = None
    for i in frames:
        p, t = ctx.read(o["masks"][i], np.ndarray), ctx.read(o["truth"][i], np.ndarray)
        ious.append(mask_iou(p, t))
        bfs.append(boundary_f(p, t, 2.0))
        if prev_p is not None:
            pred_change.append(1 - mask_iou(p, prev_p))
            true_change.append(1 - mask_iou(t, prev_t))
        prev_p, prev_t = p, t
    secs = []
    for i in frames:
        key = ctx.result.keys.get(o["masks"][i].node)
        m = ctx.store.manifest(key) if key else None
        if m:
            secs.append(m.wall_s)
    out: dict[str, float] = {}
    if o.get("baseline"):
        pairs = [(ctx.read(o["baseline"][i], np.ndarray), ctx.read(o["truth"][i], np.ndarray)) for i in frames if i in o["baseline"]]
        b_iou = [mask_iou(b, t) for b, t in pairs]
        b_bf = [boundary_f(b, t, 2.0) for b, t in pairs]
        out = {"grabcut_iou_mean": round(float(np.mean(b_iou)), 5), "grabcut_iou_min": round(float(np.min(b_iou)), 5),
               "grabcut_boundary_f": round(float(np.mean(b_bf)), 5)}
    return out | {
        "iou_mean": round(float(np.mean(ious)), 5),
        "iou_min": round(float(np.min(ious)), 5),
        "boundary_f": round(float(np.mean(bfs)), 5),
        "flicker": round(float(np.mean(pred_change) - np.mean(true_change)) if pred_change else 0.0, 5),
        "s_per_frame": round(float(np.mean(secs)) if secs else 0.0, 4),
        "frames": len(frames),
        "keyframes": len(o["keyframes"]),
    }
