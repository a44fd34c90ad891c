"""Markers stage (thesis ch. 3): for a sequence filmed in the marker suit, train the pose
regressors on its `markers.train` sequence (or on itself) and regress its poses.

Training sequence: colours learned from the suit labels of the segmentation's keyframes;
per frame: markers detected inside the graph-cut silhouette, their Feature Context and the
HOG histograms, the ground-truth pose target; codebooks over all frames; descriptors; an
RVM per basis size S. Beside it, the silhouette-only baseline (Shape Context + RVM).
A test sequence builds its training sequence's nodes into the same graph (under
"train/", cached once trained) and regresses its own frames with them.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from flows import sequences
from flows.graph import Node, Out
from flows.stages import Context
from schemas.errors import InputError
from tasks.markers.descriptors import CodebookParams, DescriptorParams
from tasks.markers.detect import DetectParams, LearnColourParams, detect_markers, learn_colours
from tasks.markers.pose import (
    LIMBS,
    CodebooksParams,
    PredictParams,
    Prediction,
    ShapeContextParams,
    TargetParams,
    VoteParams,
    frame_features,
    joint_errors_deg,
    learn_codebooks,
    learn_shape_codebook,
    pose_descriptor,
    pose_target,
    predict_poses,
    shape_context,
    shape_descriptor,
    train_regressor,
)
from tasks.markers.rvm import RvmParams
from tasks.body.joints import MAJOR_JOINTS

STAGE = "markers"
#: thesis §3.5: the basis sizes compared (a training set smaller than S uses all its frames)
BASIS_SIZES = (512, 768, 1024, 1500)


def _per_frame(ctx: Context, colours: Out) -> dict[str, dict[int, Out]]:
    """Detection, features, Shape Context and (with ground truth) targets for every frame."""
    ing, synth, seg = ctx.outputs["ingest"], ctx.outputs.get("synth"), ctx.outputs["segment"]
    out: dict[str, dict[int, Out]] = {"markers": {}, "features": {}, "targets": {}, "x": {}, "sc": {}, "xs": {}}
    for i in ing["indices"]:
        frame, mask = ing["frames"][i], seg["masks"][i]
        m = ctx.add(Node(f"markers/detect/{i:06d}", detect_markers, STAGE, inputs={"frame": frame, "mask": mask, "colours": colours},
                         params=DetectParams(), frame=i))
        f = ctx.add(Node(f"markers/features/{i:06d}", frame_features, STAGE,
                         inputs={"frame": frame, "mask": mask, "markers": Out(m.id)}, params=DescriptorParams(), frame=i))
        sc = ctx.add(Node(f"markers/shape_context/{i:06d}", shape_context, STAGE, inputs={"mask": mask},
                          params=ShapeContextParams(), frame=i))
        out["markers"][i], out["features"][i], out["sc"][i] = Out(m.id), Out(f.id), Out(sc.id)
        if synth is not None:
            t = ctx.add(Node(f"markers/target/{i:06d}", pose_target, STAGE, inputs={"body": synth["bodies"][i], "camera": ing["camera"]},
                             params=TargetParams(frame=i), frame=i))
            out["targets"][i] = Out(t.id)
    return out


def _descriptors(ctx: Context, per: dict[str, dict[int, Out]], codebooks: Out, shape_cb: Out) -> None:
    pattern = (ctx.outputs.get("synth") or {}).get("pattern")
    params = DescriptorParams()
    for i, f in per["features"].items():
        xs = ctx.add(Node(f"markers/shape_descriptor/{i:06d}", shape_descriptor, STAGE,
                          inputs={"histograms": per["sc"][i], "codebook": shape_cb}, params=VoteParams(), frame=i))
        inputs = {"features": f, "codebooks": codebooks} | ({"pattern": pattern} if pattern is not None else {})
        if params.silhouette:
            inputs["silhouette"] = Out(xs.id)
        x = ctx.add(Node(f"markers/descriptor/{i:06d}", pose_descriptor, STAGE, inputs=inputs, params=params, frame=i))
        per["x"][i], per["xs"][i] = Out(x.id), Out(xs.id)


def build_training(ctx: Context) -> dict[str, Any]:
    """The training nodes of ctx's sequence (it must be a synthetic marker-suit sequence)."""
    synth = ctx.outputs.get("synth")
    seg = ctx.outputs["segment"]
    if synth is None or not synth.get("labels"):
        raise InputError(f"sequence {ctx.seq.name!r} is not a marker-suit sequence with ground truth to train on "
                         "(a synthetic recipe with suit: true, e.g. sequences/markers_train.yaml)")
    keys = [k for k in seg["keyframes"] if k in synth["labels"]]
    frames = ctx.outputs["ingest"]["frames"]
    colours = ctx.add(Node("markers/colours", learn_colours, STAGE, inputs={"frames": [frames[k] for k in keys],
                                                                            "labels": [synth["labels"][k] for k in keys]},
                           params=LearnColourParams()))
    per = _per_frame(ctx, Out(colours.id))
    idx = sorted(per["features"])
    cb_inputs = {"features": [per["features"][i] for i in idx]} | ({"pattern": synth["pattern"]} if synth.get("pattern") else {})
    codebooks = ctx.add(Node("markers/codebooks", learn_codebooks, STAGE, inputs=cb_inputs, params=CodebooksParams()))
    shape_cb = ctx.add(Node("markers/shape_codebook", learn_shape_codebook, STAGE, inputs={"histograms": [per["sc"][i] for i in idx]},
                            params=CodebookParams(size=100)))
    _descriptors(ctx, per, Out(codebooks.id), Out(shape_cb.id))
    models: dict[str, dict[int, Out]] = {"markers": {}, "baseline": {}}
    sizes = sorted({min(s, len(idx)) for s in BASIS_SIZES})
    for s in sizes:
        for kind, xs in (("markers", per["x"]), ("baseline", per["xs"])):
            node = ctx.add(Node(f"markers/rvm/{kind}/S{s}", train_regressor, STAGE,
                                inputs={"descriptors": [xs[i] for i in idx], "targets": [per["targets"][i] for i in idx]},
                                params=RvmParams(basis=s)))
            models[kind][s] = Out(node.id)
    return {"colours": Out(colours.id), "codebooks": Out(codebooks.id), "shape_codebook": Out(shape_cb.id),
            "models": models, "sizes": sizes, "per_frame": per}


def build(ctx: Context) -> bool:
    spec = ctx.seq.spec.markers
    if spec is None:
        return True  # not a marker-suit sequence: nothing to do
    if spec.train is None:
        trained = build_training(ctx)
        own = trained
    else:
        train_seq = sequences.load(spec.train, ctx.seq.base_dir)
        sub = ctx.sub(train_seq, "train/")
        from flows.registry import upto

        for stage in upto("segment"):
            if not stage.build(sub):
                ctx.blocked.update(sub.blocked)
                return False
        trained = build_training(sub)
        per = _per_frame(ctx, trained["colours"])
        _descriptors(ctx, per, trained["codebooks"], trained["shape_codebook"])
        own = {"per_frame": per}
    per = own["per_frame"]
    idx = sorted(per["x"])
    preds: dict[str, dict[int, Out]] = {"markers": {}, "baseline": {}}
    for kind, xs in (("markers", per["x"]), ("baseline", per["xs"])):
        for s, model in trained["models"][kind].items():
            node = ctx.add(Node(f"markers/predict/{kind}/S{s}", predict_poses, STAGE,
                                inputs={"model": model, "descriptors": [xs[i] for i in idx]}, params=PredictParams()))
            preds[kind][s] = Out(node.id)
    ctx.outputs[STAGE] = {"trained": trained, "per_frame": per, "frames": idx, "predictions": preds,
                          "train": spec.train or ctx.seq.name}
    return True


def _errors(ctx: Context) -> dict[str, Any] | None:
    o = ctx.outputs.get(STAGE)
    if o is None or not o["per_frame"]["targets"]:
        return None
    truth = np.stack([ctx.read(o["per_frame"]["targets"][i], np.ndarray) for i in o["frames"]])
    res: dict[str, Any] = {}
    for kind, by_s in o["predictions"].items():
        for s, ref in by_s.items():
            p: Prediction = ctx.read(ref, Prediction)
            err = joint_errors_deg(p.y, truth)  # (n, J)
            res[(kind, s)] = {"per_joint": err.mean(axis=0), "per_frame": err, "valid": p.valid}
    return res


def limb_difference_interval(markers: np.ndarray, baseline: np.ndarray, block: int, draws: int = 2000,
                             seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """95 % bootstrap interval (lo, hi), each (len(LIMBS),) degrees, of the mean per-limb error
    difference markers - baseline, from per-frame errors (n, J), resampling blocks of `block`
    consecutive frames (seeded: the same numbers every run)."""
    k = [MAJOR_JOINTS.index(j) for j in LIMBS]
    diff = (markers - baseline)[:, k]
    starts = np.arange(0, len(diff), block)
    sums = np.stack([diff[a : a + block].sum(axis=0) for a in starts])
    sizes = np.array([len(diff[a : a + block]) for a in starts], float)
    pick = np.random.default_rng(seed).integers(0, len(starts), (draws, len(starts)))
    means = sums[pick].sum(axis=1) / sizes[pick].sum(axis=1)[:, None]
    return np.percentile(means, 2.5, axis=0), np.percentile(means, 97.5, axis=0)


def metrics(ctx: Context) -> dict[str, float] | None:
    errs = _errors(ctx)
    if errs is None:
        return None
    o = ctx.outputs[STAGE]
    out: dict[str, float] = {}
    best = min(o["trained"]["sizes"], key=lambda s: float(errs[("markers", s)]["per_joint"][1:].mean()))
    for (kind, s), e in errs.items():
        out[f"{kind}_err_deg_S{s}"] = round(float(e["per_joint"][1:].mean()), 3)  # joints, root orientation apart
        out[f"{kind}_root_err_deg_S{s}"] = round(float(e["per_joint"][0]), 3)
    out["best_S"] = best
    out["err_deg"] = out[f"markers_err_deg_S{best}"]
    out["baseline_err_deg"] = out[f"baseline_err_deg_S{best}"]
    for j in LIMBS:
        k = MAJOR_JOINTS.index(j)
        out[f"limb_{j}_deg"] = round(float(errs[("markers", best)]["per_joint"][k]), 3)
        out[f"limb_{j}_baseline_deg"] = round(float(errs[("baseline", best)]["per_joint"][k]), 3)
    out["limbs_better_than_baseline"] = int(sum(out[f"limb_{j}_deg"] < out[f"limb_{j}_baseline_deg"] for j in LIMBS))
    # how sure is each limb's verdict: a 95 % interval of (markers - baseline) from a bootstrap
    # over 1 s blocks of frames (neighbouring frames of a video are not independent samples)
    lo, hi = limb_difference_interval(errs[("markers", best)]["per_frame"], errs[("baseline", best)]["per_frame"],
                                      block=max(1, round(ctx.outputs["ingest"].get("fps") or 25)))
    for j, a, b in zip(LIMBS, lo, hi):
        out[f"limb_{j}_diff_ci95_lo"], out[f"limb_{j}_diff_ci95_hi"] = round(float(a), 3), round(float(b), 3)
    out["limbs_significantly_better"] = int((hi < 0).sum())
    out["limbs_significantly_worse"] = int((lo > 0).sum())
    out["no_pose_frames"] = int((~errs[("markers", best)]["valid"]).sum())
    out["frames"] = len(o["frames"])
    return out


def export(ctx: Context, out_dir: Path) -> list[Path]:
    """poses.json (per frame and S: the regressed joint rotations) and, with ground truth,
    errors.json and the plots of thesis Figs. 3.8 (error per joint for each S) and 3.9
    (marker method against the silhouette-only baseline)."""
    o = ctx.outputs.get(STAGE)
    if o is None:
        return []
    from tasks.markers.pose import decode

    d = out_dir / STAGE
    d.mkdir(parents=True, exist_ok=True)
    poses: dict[str, Any] = {"frames": o["frames"], "joints": list(MAJOR_JOINTS), "trained_on": o["train"]}
    for kind, by_s in o["predictions"].items():
        for s, ref in by_s.items():
            p: Prediction = ctx.read(ref, Prediction)
            rot, root = decode(p.y)
            poses[f"{kind}_S{s}"] = {"rotvecs": np.round(rot, 5).tolist(), "root_camera_m": np.round(root, 4).tolist(),
                                     "no_pose": [int(i) for i, v in zip(o["frames"], p.valid) if not v]}
    files = [d / "poses.json"]
    files[0].write_text(json.dumps(poses))
    errs = _errors(ctx)
    if errs is None:
        return files
    table = {f"{kind}_S{s}": dict(zip(MAJOR_JOINTS, np.round(e["per_joint"], 3).tolist())) for (kind, s), e in errs.items()}
    (d / "errors.json").write_text(json.dumps(table, indent=2))
    files.append(d / "errors.json")
    files += _plots(errs, o["trained"]["sizes"], d)
    return files


def _plots(errs: dict[Any, Any], sizes: list[int], d: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(MAJOR_JOINTS)
    x = np.arange(len(names))
    fig, ax = plt.subplots(figsize=(12, 4))
    w = 0.8 / len(sizes)
    for k, s in enumerate(sizes):
        ax.bar(x + k * w - 0.4 + w / 2, errs[("markers", s)]["per_joint"], w, label=f"S = {s}")
    ax.set_xticks(x, names, rotation=60, ha="right", fontsize=8)
    ax.set_ylabel("mean angular error [°]")
    ax.set_title("Marker suit + RVM: error per joint for each basis size S (cf. thesis Fig. 3.8)")
    ax.legend()
    fig.tight_layout()
    a = d / "error_per_joint.png"
    fig.savefig(a, dpi=110)
    plt.close(fig)
    best = min(sizes, key=lambda s: float(errs[("markers", s)]["per_joint"][1:].mean()))
    fig, ax = plt.subplots(figsize=(12, 4))
    ax.bar(x - 0.2, errs[("markers", best)]["per_joint"], 0.4, label="markers: Feature Context + HOG" + (" + silhouette" if DescriptorParams().silhouette else ""))
    ax.bar(x + 0.2, errs[("baseline", best)]["per_joint"], 0.4, label="baseline: silhouette Shape Context")
    ax.set_xticks(x, names, rotation=60, ha="right", fontsize=8)
    ax.set_ylabel("mean angular error [°]")
    ax.set_title(f"Marker method against the silhouette-only baseline, S = {best} (cf. thesis Fig. 3.9)")
    ax.legend()
    fig.tight_layout()
    b = d / "markers_vs_silhouette.png"
    fig.savefig(b, dpi=110)
    plt.close(fig)
    return [a, b]
