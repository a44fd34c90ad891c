"""Benchmarks. `python -m bench.run [--quick]` updates bench/results.json (other keys kept).

engine.*: a graph of FRAMES x 15 trivial per-frame tasks (a chain of 15 per frame).
- engine.graph_build_s: building the 4,500-node graph.
- engine.keys_first_run_s: a first (uncached) run with instant tasks, in this process: the
  engine's whole per-node cost (keys, store writes), sequential.
- engine.cached_rerun_s: a fresh runner (code hashes recomputed) building the graph,
  computing every key and finding every one in the store.
- engine.lookup_ms_median: one store lookup.
- engine.overhead_worker_frac: of that, the time workers spend around the tasks
  (reading inputs, writing outputs); the rest is scheduling.
- engine.overhead_frac: (wall - ideal) / ideal for OVERHEAD_FRAMES x 15 tasks of 50 ms on
  2 local worker processes, ideal = sum of the tasks' own times / 2; worker start-up is
  reported apart as engine.cluster_start_s.
body.*, render.*: see bench_body_render; synth.*: see bench_synth; segment.*: see
bench_segment and bench_segment_sequence; markers.*: see bench_markers; augment.*: see bench_augment.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.tasks import TickParams, tick, tick_source
from flows import codehash
from flows.graph import Graph, Node, Out
from flows.run import Runner
from store import Store

STAGES = 15
RESULTS = Path(__file__).with_name("results.json")


def engine_graph(frames: int, ms: float = 0.0) -> Graph:
    g = Graph()
    for f in range(frames):
        g.add(Node(f"bench/s00/{f:04d}", tick_source, "bench", params=TickParams(frame=f, ms=ms), frame=f, label="s00"))
        for s in range(1, STAGES):
            g.add(Node(f"bench/s{s:02d}/{f:04d}", tick, "bench", params=TickParams(frame=f, stage=s, ms=ms),
                       inputs={"x": Out(f"bench/s{s - 1:02d}/{f:04d}")}, frame=f, label=f"s{s:02d}"))
    return g


def bench_engine(frames: int, overhead_frames: int, workers: int) -> dict[str, float]:
    out: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as tmp:
        store = Store(Path(tmp) / "store")
        store.check_writable()
        t0 = time.perf_counter()
        g = engine_graph(frames)
        out["engine.graph_build_s"] = round(time.perf_counter() - t0, 4)
        out["engine.nodes"] = len(g)

        t0 = time.perf_counter()
        with Runner(store, scheduler="sync") as r:
            res = r.run(g)
        out["engine.keys_first_run_s"] = round(time.perf_counter() - t0, 3)
        out["engine.per_node_ms_uncached"] = round(1e3 * out["engine.keys_first_run_s"] / len(g), 3)
        assert res.computed == len(g)

        codehash.clear_caches()
        t0 = time.perf_counter()
        g2 = engine_graph(frames)
        with Runner(store, scheduler="processes") as r:
            res2 = r.run(g2)
        out["engine.cached_rerun_s"] = round(time.perf_counter() - t0, 3)
        assert res2.hits == len(g2), "the re-run was not fully cached"

        keys = list(res2.keys.values())
        samples = []
        for k in keys[:: max(1, len(keys) // 500)]:
            t = time.perf_counter()
            store.lookup(k)
            samples.append(1e3 * (time.perf_counter() - t))
        out["engine.lookup_ms_median"] = round(statistics.median(samples), 4)

    with tempfile.TemporaryDirectory() as tmp:
        store = Store(Path(tmp) / "store")
        store.check_writable()
        g = engine_graph(overhead_frames, ms=50.0)
        t0 = time.perf_counter()
        with Runner(store, scheduler="processes", workers=workers) as r:
            r.executor()
            out["engine.cluster_start_s"] = round(time.perf_counter() - t0, 3)
            t1 = time.perf_counter()
            res = r.run(g)
            wall = time.perf_counter() - t1
        ideal = res.task_s / workers
        out["engine.overhead_nodes"] = len(g)
        out["engine.overhead_wall_s"] = round(wall, 3)
        out["engine.overhead_task_s"] = round(res.task_s, 3)
        out["engine.overhead_frac"] = round((wall - ideal) / ideal, 4)
        # the part spent inside workers around the tasks (loading inputs, storing outputs)
        out["engine.overhead_store_reads_per_node"] = round(res.store_reads / len(g), 3)
        out["engine.overhead_worker_frac"] = round((res.exec_s - res.task_s) / res.task_s, 4)
    return out


def bench_body_render() -> dict[str, float]:
    """body.forward_ms (one pose, shape fixed), body.model_build_s (warm cache), and the
    1080p render of the yoga actor (2 lights, shadows, AO, 4 spp, noise): render.frame_1080p_s."""
    from tasks.body.model import BodyModel, Pose, Shape
    from tasks.synth.frame import PoseFrameParams, RenderFrameParams, ShapeParams, dress_rest, pose_frame, render_frame, rest_body
    from tasks.synth.recipes import plan_sequence, yoga
    from tasks.synth.scene import ClothingParams, RoomParams, build_room

    out: dict[str, float] = {}
    t0 = time.perf_counter()
    body = BodyModel()
    out["body.model_build_s"] = round(time.perf_counter() - t0, 3)
    shape = Shape(macro={"height": 0.6})
    body.forward(shape, [Pose.rest()])
    times = []
    for a in np.linspace(0, 1.5, 20):
        pose = Pose.from_joints({"upperarm01.L": [0, -a, 0], "lowerleg01.R": [a, 0, 0]})
        t = time.perf_counter()
        body.forward(shape, [pose])
        times.append(time.perf_counter() - t)
    out["body.forward_ms"] = round(1e3 * statistics.median(times), 3)
    p = yoga()
    plan = plan_sequence(p)
    room = build_room(RoomParams())
    rest = rest_body(body, ShapeParams(shape=p.shape))
    clothing = dress_rest(rest, ClothingParams())
    frame = pose_frame(plan, body, PoseFrameParams(frame=100, shape=p.shape))
    params = RenderFrameParams(frame=100, width=p.width, height=p.height, spp=4)
    render_frame(frame, rest, clothing, room, plan, params.model_copy(update={"width": 64, "height": 36}))  # warm-up
    t = time.perf_counter()
    shot = render_frame(frame, rest, clothing, room, plan, params)
    out["render.frame_1080p_s"] = round(time.perf_counter() - t, 3)
    out.update(bench_segment(shot.rgb, shot.mask))
    return out


def bench_segment(rgb: np.ndarray, mask: np.ndarray) -> dict[str, float]:
    """One graph-cut frame (priors learned from the same frame, previous mask and a previous
    frame panned by 4 px given) at 1920x1080 and 480x270, on one core (OpenCV limited to one
    thread): segment.s_per_frame_1080p / _270p."""
    import cv2

    from tasks.segment.graphcut import GraphCutParams, segment_frame
    from tasks.segment.priors import PriorParams, learn_priors

    out: dict[str, float] = {}
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        for label, (w, h) in (("1080p", (1920, 1080)), ("270p", (480, 270))):
            f = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)
            m = cv2.resize(mask.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST) > 0
            before = np.roll(f, 4, axis=1)
            pri = learn_priors([f], [m], PriorParams(), [before])
            segment_frame(f, pri, GraphCutParams(), m, m, before)
            times = []
            for _ in range(3):
                t = time.perf_counter()
                segment_frame(f, pri, GraphCutParams(), m, m, before)
                times.append(time.perf_counter() - t)
            out[f"segment.s_per_frame_{label}"] = round(min(times), 4)
    finally:
        cv2.setNumThreads(threads)
    return out


def bench_sequence(name: str):
    """The spec `sequences/<name>.yaml` of this checkout, and `name` as a results-key part."""
    from flows import sequences

    return sequences.load(name, Path(__file__).resolve().parents[1] / "sequences"), name.replace("-", "_")


def time_stage(seq, store: Store, stage: str, workers: int) -> float:
    """Wall seconds of `stage` of `seq` with every node of that stage computed, on `workers`
    local workers (started beforehand); the stage's refs are dropped afterwards so the next
    call computes it again. Earlier stages must already be in `store`."""
    from flows.pipeline import augment

    with Runner(store, scheduler="processes", workers=workers) as r:
        r.executor()  # worker start-up is not the stage's time
        for _ in range(2):  # a second time if the stage was cached from an earlier run
            t0 = time.perf_counter()
            ctx, _ = augment(seq, store, r, out_dir=None, stage=stage)
            wall = time.perf_counter() - t0
            nodes = [n.id for n in ctx.graph.nodes.values() if n.stage == stage]
            ran = set(ctx.result.ran)
            fresh = sum(1 for nid in nodes if nid in ran)
            for nid in nodes:  # the next run computes the stage again
                store.forget(ctx.result.keys[nid])
            if fresh == len(nodes):
                break
    return round(wall, 2)


def bench_segment_sequence(name: str, store_root: Path | None) -> dict[str, float]:
    """The segment stage of a whole sequence (its frames already rendered or decoded) on 1
    local worker, then again on 2: segment.<name>_1worker_s, _2workers_s, speedup_2workers.
    The stage's refs are dropped between runs so both compute every segment node; the
    sequence's earlier stages come from `store_root` (kept, so a re-run skips rendering) or
    are computed first in a temporary store."""
    from flows.pipeline import augment

    seq, key = bench_sequence(name)
    out: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as tmp:
        store = Store(store_root or Path(tmp) / "store")
        store.check_writable()
        t0 = time.perf_counter()
        with Runner(store, scheduler="processes", workers=2) as r:
            ctx, _ = augment(seq, store, r, out_dir=None, stage="synth" if seq.spec.source.kind == "synthetic" else "ingest")
        print(f"  {name} earlier stages ready: {time.perf_counter() - t0:.1f} s", flush=True)
        for workers, label in ((1, "1worker"), (2, "2workers")):
            out[f"segment.{key}_{label}_s"] = time_stage(seq, store, "segment", workers)
            print(f"  {name} segment on {workers} worker(s): {out[f'segment.{key}_{label}_s']} s", flush=True)
        out[f"segment.{key}_speedup_2workers"] = round(out[f"segment.{key}_1worker_s"] / out[f"segment.{key}_2workers_s"], 3)
    return out


def bench_markers_training(name: str, store_root: Path | None) -> dict[str, float]:
    """Training the marker regressors on a whole training sequence, its frames already
    rendered: the graph cut of every frame, detection, features, codebooks, descriptors and
    the RVMs for every S and the baseline, on 2 local workers (started before the clock):
    markers.<name>_train_s. Every segment and markers node cached in `store_root` is dropped
    first, so all of them are computed; without `store_root` the frames are rendered first in
    a temporary store (markers_train: ~45 min on 2 cores, not counted)."""
    from flows.pipeline import augment
    from flows.status import plan

    seq, key = bench_sequence(name)
    with tempfile.TemporaryDirectory() as tmp:
        store = Store(store_root or Path(tmp) / "store")
        store.check_writable()
        t0 = time.perf_counter()
        with Runner(store, scheduler="processes", workers=2) as r:
            augment(seq, store, r, out_dir=None, stage="synth")
        print(f"  {name} frames ready: {time.perf_counter() - t0:.1f} s", flush=True)
        _, statuses = plan(seq, store, "markers")
        dropped = [st for st in statuses if st.stage in ("segment", "markers") and st.state == "cached"]
        for st in dropped:
            store.forget(st.key)
        with Runner(store, scheduler="processes", workers=2) as r:
            r.executor()
            t0 = time.perf_counter()
            ctx, _ = augment(seq, store, r, out_dir=None, stage="markers")
            wall = time.perf_counter() - t0
        fresh = sum(1 for n in ctx.graph.nodes.values() if n.stage in ("segment", "markers") and n.id in set(ctx.result.ran))
    print(f"  {name} training: {wall:.1f} s ({fresh} nodes computed)", flush=True)
    return {f"markers.{key}_train_s": round(wall, 1), f"markers.{key}_train_nodes": fresh}


def bench_markers() -> dict[str, float]:
    """The per-frame marker pipeline once trained, on one core (OpenCV one thread), on a
    640x360 marker-suit frame: graph cut as markers_test configures it (static camera: no
    flow; the cut at half resolution), detection, Feature
    Context + HOG, the silhouette's Shape Context, descriptor (the default layout, U = 704), RVM
    prediction with 1500 relevance vectors:
    markers.fps_640x360 (and the parts in ms)."""
    import cv2

    from tasks.body.model import BodyModel
    from tasks.markers.descriptors import Codebooks, DescriptorParams
    from tasks.markers.detect import DetectParams, LearnColourParams, detect_markers, learn_colours
    from tasks.markers.pattern import PatternParams, generate_pattern
    from tasks.markers.pose import (PredictParams, ShapeContextParams, VoteParams, V, frame_features, pose_descriptor,
                                    predict_poses, shape_context, shape_descriptor)
    from tasks.markers.rvm import RvmModel
    from tasks.markers.suit import SuitParams, make_suit, render_suit_frame
    from tasks.segment.graphcut import GraphCutParams, segment_frame
    from tasks.segment.priors import PriorParams, learn_priors
    from tasks.synth.frame import PoseFrameParams, RenderFrameParams, ShapeParams, pose_frame, rest_body
    from tasks.synth.recipes import markers, plan_sequence
    from tasks.synth.scene import RoomParams, build_room

    body = BodyModel()
    p = markers(frames=3)
    plan = plan_sequence(p)
    rest = rest_body(body, ShapeParams(shape=p.shape))
    suit = make_suit(body, rest, generate_pattern(PatternParams()), SuitParams())
    room = build_room(RoomParams())
    shots = [render_suit_frame(pose_frame(plan, body, PoseFrameParams(frame=i, shape=p.shape)), rest, suit, room, plan,
                               RenderFrameParams(frame=i, width=p.width, height=p.height, spp=p.spp, ambient=p.ambient))
             for i in (1, 2)]
    a, b = shots
    colours = learn_colours([a.rgb], [a.labels], LearnColourParams())
    from flows import sequences

    seg = sequences.load("markers_test", Path(__file__).resolve().parents[1] / "sequences").spec.segment
    pri = learn_priors([a.rgb], [a.mask], PriorParams(scale=seg.scale), [b.rgb] if seg.camera == "moving" else None)
    rng = np.random.default_rng(0)
    cbs = Codebooks(fc=rng.random((200, 180)).astype(np.float32) / 90, hog=rng.random((100, 36)).astype(np.float32) / 6)
    R = 1500  # the largest basis (every candidate kept: the slowest prediction)
    shape_cb = rng.random((100, 60)).astype(np.float32) / 30
    xs_a = shape_descriptor(shape_context(a.mask, ShapeContextParams()), shape_cb, VoteParams())
    U = len(pose_descriptor(frame_features(a.rgb, a.mask, detect_markers(a.rgb, a.mask, colours, DetectParams()), DescriptorParams()),
                            cbs, DescriptorParams(), silhouette=xs_a))  # the default layout's size
    model = RvmModel(basis=rng.random((R, U)).astype(np.float32) / 50, weights=rng.normal(size=(R + 1, V)).astype(np.float32),
                     width=0.2, y_mean=np.zeros(V, np.float32), y_scale=np.ones(V, np.float32), alpha=np.ones(R + 1, np.float32),
                     beta=1.0, candidates=R, iterations=1)
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    parts: dict[str, list[float]] = {k: [] for k in ("segment", "detect", "features", "silhouette", "descriptor", "regress")}
    try:
        for _ in range(5):
            t0 = time.perf_counter()
            mask = segment_frame(b.rgb, pri, GraphCutParams(scale=seg.scale), a.mask, a.mask,
                                 a.rgb if seg.camera == "moving" else None)
            t1 = time.perf_counter()
            mk = detect_markers(b.rgb, mask, colours, DetectParams())
            t2 = time.perf_counter()
            ft = frame_features(b.rgb, mask, mk, DescriptorParams())
            t3 = time.perf_counter()
            xs = shape_descriptor(shape_context(mask, ShapeContextParams()), shape_cb, VoteParams())
            t4 = time.perf_counter()
            x = pose_descriptor(ft, cbs, DescriptorParams(), silhouette=xs)
            t5 = time.perf_counter()
            predict_poses(model, [x], PredictParams(smooth_frames=0))
            t6 = time.perf_counter()
            for k, v in zip(parts, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4, t6 - t5)):
                parts[k].append(v)
    finally:
        cv2.setNumThreads(threads)
    out = {f"markers.{k}_ms": round(1e3 * min(v), 2) for k, v in parts.items()}
    out["markers.markers_detected"] = int(len(mk.xy))
    out["markers.fps_640x360"] = round(1e3 / sum(out[f"markers.{k}_ms"] for k in parts), 1)
    return out


def bench_synth(names: list[str], workers: int) -> dict[str, float]:
    """Generating whole synthetic sequences through the engine on local workers, then a
    fully cached re-run: synth.<name>_generate_s, synth.<name>_cached_rerun_s."""
    from flows import sequences
    from flows.pipeline import augment

    out: dict[str, float] = {}
    seq_dir = Path(__file__).resolve().parents[1] / "sequences"
    for name in names:
        seq = sequences.load(name, seq_dir)
        key = name.replace("-", "_")
        with tempfile.TemporaryDirectory() as tmp:
            store = Store(Path(tmp) / "store")
            store.check_writable()
            for label in ("generate", "cached_rerun"):
                t0 = time.perf_counter()
                with Runner(store, scheduler="processes", workers=workers) as r:
                    augment(seq, store, r, out_dir=Path(tmp) / "out")
                out[f"synth.{key}_{label}_s"] = round(time.perf_counter() - t0, 2)
                print(f"  {name} {label}: {out[f'synth.{key}_{label}_s']} s", flush=True)
    return out


def bench_fit(frames: int = 20) -> dict[str, float]:
    """Body fitting on one core, on yoga's camera at 1080p against silhouettes of the true
    body (so the numbers are the optimiser's, not the segmentation's): fit.initial_pose_s,
    fit.shape_s (MACRO + MICRO, thesis §4.2), and per frame fit.pose_s_per_frame and the
    errors over `frames` consecutive frames tracked from frame 40 (arms rising), for our
    block method and the thesis' joint Nelder-Mead side by side."""
    from schemas.edits import PoseKeyframe
    from tasks.body.fit import InitialPoseParams, PoseFit, PoseFitParams, ShapeFitParams, estimate_shape, fit_pose, initial_pose
    from tasks.body.model import BodyModel
    from tasks.body.rig import Poser, RigParams, build_rig
    from tasks.body.silhouette import fit_view, rasterise
    from tasks.body.space import make_space
    from tasks.camera import Camera
    from tasks.metrics import mpjpe, pa_mpjpe
    from tasks.synth.recipes import plan_sequence, yoga

    import cv2
    import torch

    torch.set_num_threads(1)  # one core: anny's forward pass in the shape fit, OpenCV's fills
    cv2.setNumThreads(1)
    body = BodyModel()
    p = yoga()
    plan = plan_sequence(p)
    cam = Camera(K=plan.K, R=plan.R, t=plan.t, width=p.width, height=p.height)
    rig = build_rig(body, p.shape, RigParams())
    poser = Poser(rig)

    def truth(f: int):
        t = np.array([*plan.root_xy[f], 0.0])
        r = plan.rotvecs[f].astype(np.float64)
        v = poser.full(t, r).astype(np.float64)
        t[2] -= v[:, 2].min()
        v[:, 2] -= v[:, 2].min()
        uv, _ = fit_view(cam, f, p.height).project(v)
        return rasterise(uv, rig.faces, p.width, p.height).astype(bool), t, r

    out: dict[str, float] = {}
    m0, _, _ = truth(0)
    t0 = time.perf_counter()
    init = initial_pose(m0, cam, body, PoseKeyframe(frame=0, preset="mountain"), InitialPoseParams(frame=0))
    out["fit.initial_pose_s"] = round(time.perf_counter() - t0, 2)
    t0 = time.perf_counter()
    shape = estimate_shape(init, m0, cam, body, ShapeFitParams(frame=0))
    out["fit.shape_s"] = round(time.perf_counter() - t0, 2)
    fitted = build_rig(body, shape.shape, RigParams())
    out["fit.shape_stature_error_cm"] = round((fitted.stature - rig.stature) * 100, 2)
    print(f"  initial pose {out['fit.initial_pose_s']} s, shape {out['fit.shape_s']} s", flush=True)
    space = make_space(rig.heads, True)
    for method in ("blocks", "nelder-mead"):
        _, t, r = truth(40)
        tp, rp = space.to_pose(space.from_pose(t, r), t[2])
        prev = PoseFit(root_translation=tp.astype(np.float32), rotvecs=rp.astype(np.float32), frame=40, energy=0, e_s=0,
                       e_t=0, e_i=0, iou=1.0, evaluations=0, seconds=0.0)
        secs, mp, pa = [], [], []
        for f in range(41, 41 + frames):
            m, t, r = truth(f)
            t0 = time.perf_counter()
            prev = fit_pose(rig, m, cam, prev, PoseFitParams(frame=f, method=method))
            secs.append(time.perf_counter() - t0)
            pj = poser.pose(prev.root_translation, prev.rotvecs).joints
            tj = poser.pose(t, r).joints
            mp.append(mpjpe(pj, tj))
            pa.append(pa_mpjpe(pj, tj))
        key = method.replace("-", "_")
        out[f"fit.{key}.pose_s_per_frame"] = round(float(np.mean(secs)), 3)
        out[f"fit.{key}.mpjpe_mm"] = round(float(np.mean(mp)), 1)
        out[f"fit.{key}.pa_mpjpe_mm"] = round(float(np.mean(pa)), 1)
        print(f"  pose ({method}): {out[f'fit.{key}.pose_s_per_frame']} s/frame, MPJPE {out[f'fit.{key}.mpjpe_mm']} mm, "
              f"PA-MPJPE {out[f'fit.{key}.pa_mpjpe_mm']} mm over {frames} frames", flush=True)
    return out


def _yoga_renders(picked: list[int]):
    """yoga's camera, rest body and the `picked` frames posed and rendered at 1080p from the
    true body: (Camera, RestBody, {frame: (BodyFrame, SynthFrame)})."""
    from tasks.body.model import BodyModel
    from tasks.camera import Camera
    from tasks.synth.frame import PoseFrameParams, RenderFrameParams, ShapeParams, dress_rest, pose_frame, render_frame, rest_body
    from tasks.synth.recipes import plan_sequence, yoga
    from tasks.synth.scene import ClothingParams, RoomParams, build_room

    body = BodyModel()
    p = yoga()
    plan = plan_sequence(p)
    cam = Camera(K=plan.K, R=plan.R, t=plan.t, width=p.width, height=p.height)
    rest = rest_body(body, ShapeParams(shape=p.shape))
    clothing = dress_rest(rest, ClothingParams())
    room = build_room(RoomParams())
    shots = {}
    for f in picked:
        b = pose_frame(plan, body, PoseFrameParams(frame=f, shape=p.shape))
        shots[f] = (b, render_frame(b, rest, clothing, room, plan, RenderFrameParams(frame=f, width=p.width, height=p.height)))
    return cam, rest, shots


def bench_keypoints(frames: int = 3) -> dict[str, float]:
    """The keypoint detector on one core, on yoga frames rendered at 1080p: keypoints.first_use_s
    (MediaPipe's start: TFLite and its delegate) and keypoints.frame_s per frame; also
    keypoints.px_median, the detected landmarks' median distance to the true joints [px]."""
    import os

    from tasks.body.detector import DetectorConfig, KeypointParams, detect_keypoints, load_pose_detector
    from tasks.body.joints import INDEX
    from tasks.body.keypoints import JOINT_LANDMARKS, joint_uv
    from tasks.body.silhouette import fit_view

    cam, _, renders = _yoga_renders([40 + 90 * k for k in range(frames)])
    shots = {f: (shot.rgb, b.joints) for f, (b, shot) in renders.items()}
    affinity = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {min(affinity)})
    try:
        t0 = time.perf_counter()
        det = load_pose_detector(DetectorConfig())
        first = time.perf_counter() - t0
        secs, dist = [], []
        idx = [INDEX[j] for j, _ in JOINT_LANDMARKS]
        for f, (rgb, joints) in shots.items():
            t0 = time.perf_counter()
            k = detect_keypoints(rgb, det, KeypointParams(frame=f))
            secs.append(time.perf_counter() - t0)
            uv, vis = joint_uv(k)
            proj, _ = fit_view(cam, f, cam.height).project(joints[idx].astype(np.float64))
            dist += list(np.linalg.norm(proj - uv, axis=1)[vis >= 0.5])
    finally:
        os.sched_setaffinity(0, affinity)
    out = {"keypoints.first_use_s": round(first, 2), "keypoints.frame_s": round(float(np.median(secs)), 3),
           "keypoints.px_median": round(float(np.median(dist)), 1) if dist else -1.0}
    print(f"  keypoints: first use {out['keypoints.first_use_s']} s, {out['keypoints.frame_s']} s per 1080p frame, "
          f"{out['keypoints.px_median']} px from the true joints", flush=True)
    return out


def bench_body_sequence(name: str, store_root: Path | None) -> dict[str, float]:
    """The body stage of a whole sequence (segmented first) on 1 local worker, then on 2:
    body.<name>_1worker_s, _2workers_s, speedup_2workers (the chains from each initial pose
    run in parallel; one initial pose at the first frame is a single chain)."""
    from flows.pipeline import augment

    seq, key = bench_sequence(name)
    out: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as tmp:
        store = Store(store_root or Path(tmp) / "store")
        with Runner(store, scheduler="processes", workers=2) as r:
            augment(seq, store, r, out_dir=None, stage="segment")
        for workers, label in ((1, "1worker"), (2, "2workers")):
            out[f"body.{key}_{label}_s"] = time_stage(seq, store, "body", workers)
            print(f"  {name} body on {workers} worker(s): {out[f'body.{key}_{label}_s']} s", flush=True)
        out[f"body.{key}_speedup_2workers"] = round(out[f"body.{key}_1worker_s"] / out[f"body.{key}_2workers_s"], 3)
    return out


def bench_light(frames: int = 3, sequence_frames: int = 299) -> dict[str, float]:
    """The lighting stage on one core (the process pinned to one CPU, so Embree and OpenCV use
    one thread), on yoga frames rendered at 1080p from the true body, per frame:
    light.sample_s (colour sampling), light.system_s (the candidates' light transport, once),
    light.solve_s (one light solve on the candidates' grid: NNLS and the shading),
    light.place_s (the final solve: the grid solve with LightSpec().place lights then placed
    off the grid, tasks/light/place.py), and light.frame_s = sampling + system + the final
    solve + the frame's share of the albedo rounds' grid solves (the thesis' round and
    LightSpec().refine rounds of least squares, each on LightSpec().refine_frames frames of the
    sequence). Per sequence: light.albedo_s, the clustering of a `sequence_frames`-frame
    sequence's samples (the rendered frames' samples repeated, each copy with its own sensor
    noise: the real count and spread of samples), and light.refine_s, one least-squares
    albedo round over the refine_frames of them a round uses."""
    import os

    from schemas.sequence import LightSpec
    from tasks.light.albedo import AlbedoParams, RefineParams, estimate_albedo, refine_albedo
    from tasks.light.illum import LightParams, light_system, solve_frame_lights
    from tasks.light.place import PlaceParams, place_lights
    from tasks.light.sample import ColorSamples, MeshTopology, PosedSurface, SampleParams, sample_colors

    import cv2

    picked = [40 + 60 * k for k in range(frames)]
    cam, rest, renders = _yoga_renders(picked)
    shots = {f: (shot, PosedSurface(b.vertices, b.normals)) for f, (b, shot) in renders.items()}
    affinity = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {min(affinity)})
    cv2.setNumThreads(1)
    topo = MeshTopology(rest.faces)
    out: dict[str, float] = {}
    try:
        samples, t_sample = {}, []
        for f, (shot, surf) in shots.items():
            t0 = time.perf_counter()
            samples[f] = sample_colors(shot.rgb, shot.mask, surf, topo, cam, SampleParams(frame=f, floor=True))
            t_sample.append(time.perf_counter() - t0)
        rng = np.random.default_rng(0)
        many = []
        for k in range(sequence_frames):
            s = samples[picked[k % len(picked)]]
            noisy = np.clip(s.rgb * (1 + 0.02 * rng.standard_normal(s.rgb.shape, dtype=np.float32)), 0, None)
            many.append(ColorSamples(rgb=noisy, valid=s.valid, ao=s.ao, cos_view=s.cos_view, frame=k))
        t0 = time.perf_counter()
        albedo = estimate_albedo(many, topo, shots[picked[0]][1], AlbedoParams())
        out["light.albedo_s"] = round(time.perf_counter() - t0, 3)
        t_system, t_solve, t_place, shading = [], [], [], {}
        for f, (shot, surf) in shots.items():
            p = LightParams(frame=f, floor=True)
            t0 = time.perf_counter()
            system = light_system(samples[f], surf, topo, cam, p)
            t_system.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            shading[f] = solve_frame_lights(system, samples[f], albedo, surf, topo, p)[1]
            t_solve.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            if LightSpec().place:
                place_lights(system, samples[f], albedo, surf, topo, PlaceParams(frame=f, light=p, count=LightSpec().place))
            else:
                solve_frame_lights(system, samples[f], albedo, surf, topo, p)
            t_place.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        spread = min(sequence_frames, LightSpec().refine_frames or sequence_frames)  # the rounds' frames
        refine_albedo(many[:spread], [shading[picked[k % len(picked)]] for k in range(spread)], albedo, albedo, topo,
                      shots[picked[0]][1], RefineParams())
        out["light.refine_s"] = round(time.perf_counter() - t0, 3)
    finally:
        os.sched_setaffinity(0, affinity)
    rounds = 1 + LightSpec().refine
    share = min(sequence_frames, LightSpec().refine_frames or sequence_frames) / sequence_frames  # of the frames a round solves
    out["light.sample_s"] = round(float(np.mean(t_sample)), 3)
    out["light.system_s"] = round(float(np.mean(t_system)), 3)
    out["light.solve_s"] = round(float(np.mean(t_solve)), 3)
    out["light.place_s"] = round(float(np.mean(t_place)), 3)
    out["light.frame_s"] = round(out["light.sample_s"] + out["light.system_s"] + out["light.place_s"]
                                 + rounds * share * out["light.solve_s"], 3)
    out["light.samples_per_frame"] = int(np.mean([s.valid.sum() for s in samples.values()]))
    print(f"  light: sampling {out['light.sample_s']} s + system {out['light.system_s']} s + final solve {out['light.place_s']} s + "
          f"{rounds * share:.2f} x grid solve {out['light.solve_s']} s = {out['light.frame_s']} s per 1080p frame; albedo of {sequence_frames} frames "
          f"{out['light.albedo_s']} s, a least-squares round {out['light.refine_s']} s", flush=True)
    return out


def bench_cloth(frames: int = 10, start: int = 60) -> dict[str, float]:
    """The cloth stage on one core (warp's CPU kernels use one thread anyway; Embree pinned too):
    each built-in procedural garment draped on yoga's true body and simulated over `frames`
    frames from `start` (the arms rising), then its garment layer rendered at 1080p under the
    true lights. cloth.sim_s_per_frame is the dress (the largest of the 5,000-10,000-vertex
    garments); the first simulator's build, which includes warp's kernel compilation when
    ~/.cache/warp is cold, is reported apart as cloth.first_build_s."""
    import os

    from tasks.body.model import BodyModel
    from tasks.camera import Camera
    from tasks.cloth.garment import GarmentParams, TruthRigParams, make_garment, truth_rig
    from tasks.cloth.render import GarmentRenderParams, TruthLightParams, render_garment, truth_lights
    from tasks.cloth.sim import DrapeParams, EngineConfig, PosedBody, SimParams, drape, edge_stretch, load_cloth_engine, simulate_frame
    from tasks.synth.frame import PoseFrameParams, pose_frame
    from tasks.synth.recipes import plan_sequence, yoga
    from schemas.garment import GarmentSpec

    body = BodyModel()
    p = yoga()
    plan = plan_sequence(p)
    cam = Camera(K=plan.K, R=plan.R, t=plan.t, width=p.width, height=p.height)
    rig = truth_rig(body, TruthRigParams(shape=p.shape))
    poses = {f: pose_frame(plan, body, PoseFrameParams(frame=f, shape=p.shape)) for f in range(start, start + frames + 1)}
    bodies = {f: PosedBody(b.vertices, b.root_translation, b.rotvecs) for f, b in poses.items()}
    affinity = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {min(affinity)})
    out: dict[str, float] = {}
    try:
        engine = load_cloth_engine(EngineConfig())
        for k, kind in enumerate(("dress", "tshirt", "longsleeve")):
            g = make_garment(rig, GarmentParams(spec=GarmentSpec(source=kind)))
            sp = SimParams(fps=p.fps)
            t0 = time.perf_counter()
            engine.sim(g, rig, sp)
            if k == 0:
                out["cloth.first_build_s"] = round(time.perf_counter() - t0, 3)
            t0 = time.perf_counter()
            state = drape(g, rig, bodies[start], engine, DrapeParams(sim=sp, settle_frames=5))
            drape_s = time.perf_counter() - t0
            t0 = time.perf_counter()
            states = [state]
            for f in range(start + 1, start + frames + 1):
                states.append(simulate_frame(states[-1], g, rig, bodies[f - 1], bodies[f], engine, SimParams(frame=f, fps=p.fps)))
            per = (time.perf_counter() - t0) / frames
            out[f"cloth.sim_s_per_frame.{kind}"] = round(per, 3)
            out[f"cloth.vertices.{kind}"] = int(len(g.vertices))
            out[f"cloth.stretch_p99_max.{kind}"] = round(max(s.stretch_p99 for s in states), 4)
            # the 99th percentile hides a region torn open: the worst edge and the share over the 15 % bar too
            out[f"cloth.stretch_max.{kind}"] = round(max(s.stretch_max for s in states), 4)
            out[f"cloth.over15_frac_max.{kind}"] = round(max(float((edge_stretch(g.vertices, s.positions, g.faces) > 0.15).mean())
                                                             for s in states), 4)
            out[f"cloth.inside_frac_max.{kind}"] = round(max(s.inside_frac for s in states), 5)
            if kind == "dress":
                out["cloth.sim_s_per_frame"] = round(per, 3)
                out["cloth.drape_s"] = round(drape_s, 3)
                t_r = []
                for f, st in zip(range(start, start + frames + 1), states):
                    L = truth_lights(plan, TruthLightParams(frame=f, ambient=p.ambient))
                    t0 = time.perf_counter()
                    render_garment(st, g, bodies[f], rig, L, cam, GarmentRenderParams(frame=f))
                    t_r.append(time.perf_counter() - t0)
                out["cloth.render_s_per_frame"] = round(float(np.mean(t_r)), 3)
            print(f"  cloth {kind}: {len(g.vertices)} vertices, {per:.3f} s per simulated frame", flush=True)
    finally:
        os.sched_setaffinity(0, affinity)
    print(f"  cloth: render {out['cloth.render_s_per_frame']} s per 1080p layer; first simulator build {out['cloth.first_build_s']} s",
          flush=True)
    return out


def pose_edit(seq, ctx, frame: int, joint: str = "lowerarm01.L", delta: float = 0.1):
    """`seq` with one per-joint pose edit at `frame`: `joint` pinned `delta` rad off its fit."""
    import dataclasses

    from schemas.edits import PoseKeyframe
    from tasks.body.fit import PoseFit
    from tasks.body.joints import INDEX

    fit = ctx.read(ctx.outputs["body"]["fits"][frame], PoseFit)
    rot = np.asarray(fit.rotvecs, np.float64)[INDEX[joint]] + (0.0, 0.0, delta)
    edit = PoseKeyframe(frame=frame, joints={joint: tuple(float(v) for v in rot)})
    return dataclasses.replace(seq, edits=seq.edits.with_edit("pose_keyframes", edit))


def bench_augment(name: str, store_root: Path | None, workers: int) -> dict[str, float]:
    """The whole pipeline on `name` on `workers` local workers (worker start-up included, as a
    user sees it). A synthetic sequence's source video is rendered first, into an empty store
    (augment.<name>_source_s: the stand-in for a camera, not processing); then the processing
    of that video, every stage: augment.<name>_total_s (augment.yoga_total_s for yoga, and
    augment.thesis_speedup against the thesis' 1380 min of processing), and
    augment.<name>_from_empty_s, the two together; then one per-joint pose
    edit on the middle frame and `augment` again: augment.edit_node_frac (nodes recomputed /
    nodes of the full run) and augment.edit_time_frac (its wall time / the full run's), also
    as augment.<name>_edit_*, and augment.<name>_edit_nodes.<stage>, what it recomputed per stage."""
    from flows.pipeline import augment

    seq, key = bench_sequence(name)
    out: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as tmp:
        store = Store(store_root or Path(tmp) / "store")
        store.check_writable()
        source = 0.0
        if seq.spec.source.kind == "synthetic":
            t0 = time.perf_counter()
            with Runner(store, scheduler="processes", workers=workers) as r:
                augment(seq, store, r, out_dir=None, stage="synth")
            source = time.perf_counter() - t0
            out[f"augment.{key}_source_s"] = round(source, 1)
        t0 = time.perf_counter()
        with Runner(store, scheduler="processes", workers=workers) as r:
            ctx, summary = augment(seq, store, r, out_dir=Path(tmp) / "out")
        total = time.perf_counter() - t0
        out[f"augment.{key}_total_s"] = round(total, 1)
        out[f"augment.{key}_from_empty_s"] = round(source + total, 1)
        out[f"augment.{key}_nodes"] = summary["nodes"]
        out[f"augment.{key}_computed"] = summary["computed"]
        if name == "yoga":
            out["augment.yoga_total_s"] = round(total, 1)
            out["augment.thesis_speedup"] = round(1380 * 60 / total, 1)
        frames = ctx.outputs["ingest"]["indices"]
        edited = pose_edit(seq, ctx, frames[len(frames) // 2])
        t0 = time.perf_counter()
        with Runner(store, scheduler="processes", workers=workers) as r:
            ctx2, again = augment(edited, store, r, out_dir=Path(tmp) / "out")
        out[f"augment.{key}_edit_node_frac"] = round(again["computed"] / summary["nodes"], 4)
        out[f"augment.{key}_edit_time_frac"] = round((time.perf_counter() - t0) / total, 4)
        for nid in ctx2.result.ran:  # what the edit recomputed, per stage
            k = f"augment.{key}_edit_nodes.{ctx2.graph.nodes[nid].stage}"
            out[k] = out.get(k, 0) + 1
        if name == "yoga":
            out["augment.edit_node_frac"] = out["augment.yoga_edit_node_frac"]
            out["augment.edit_time_frac"] = out["augment.yoga_edit_time_frac"]
        print(f"  {name}: source {source:.0f} s, processing {total:.0f} s for {summary['nodes']} nodes; a pose edit recomputes {again['computed']} nodes "
              f"({out[f'augment.{key}_edit_node_frac']:.1%}) in {out[f'augment.{key}_edit_time_frac']:.1%} of the time", flush=True)
    return out


def machine() -> dict[str, object]:
    return {
        "machine.cpus": os.cpu_count() or 0,
        "machine.platform": platform.platform(),
        "machine.python": platform.python_version(),
        "machine.processor": platform.processor() or platform.machine(),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="smaller graphs (a smoke run; numbers not comparable)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--output", type=Path, default=RESULTS)
    ap.add_argument("--only", default="engine,body,synth,segment,markers,markers_train,fit,keypoints,body_sequence,light,cloth,augment",
                    help="comma-separated: engine, body (body + render + one segmented frame), synth, segment (a whole "
                         "sequence), markers (the per-frame marker pipeline), markers_train (training on markers_train), fit (initial "
                         "pose, shape and pose fitting on one core), keypoints (the pose detector on one core), body_sequence (the body stage of a whole sequence on 1 and 2 workers), "
                         "light (colour sampling, lights and albedo clustering on one core), cloth (garments simulated and "
                         "rendered on one core), augment (the whole pipeline from an empty store, then one pose edit)")
    ap.add_argument("--store", type=Path, default=None,
                    help="store for the whole-sequence segment and marker-training benches (kept, so its renders are "
                         "reused; default: a temporary one, rendering first); for augment it must be empty or new, "
                         "and is kept afterwards for `reclothe eval --store`")
    a = ap.parse_args()
    only = set(a.only.split(","))
    if "augment" in only and a.store is not None:  # checked before any bench runs, not after hours of them
        fillers = sorted(only & {"segment", "markers_train", "body_sequence"})
        if fillers:
            raise SystemExit(f"bench: --store {a.store} cannot serve augment (timed from an empty store) and {', '.join(fillers)} "
                             f"(which fill it first) in one run; run augment with --only augment")
        if a.store.exists() and any(a.store.iterdir()):
            raise SystemExit(f"bench augment: --store {a.store} must be empty or new (the run is timed from an empty store); "
                             f"it holds {sum(1 for _ in a.store.iterdir())} entries")
    frames, overhead_frames = (30, 4) if a.quick else (300, 40)
    results = json.loads(a.output.read_text()) if a.output.exists() else {}
    if "engine" in only:
        results.update(bench_engine(frames, overhead_frames, a.workers))
    if "body" in only:
        results.update(bench_body_render())
    if "synth" in only:
        small = ["yoga-small", "dynamic_light-small", "walk-small"]
        results.update(bench_synth(small if a.quick else [*small, "yoga"], a.workers))
    if "segment" in only:
        results.update(bench_segment_sequence("yoga-small" if a.quick else "yoga", a.store))
    if "markers" in only:
        results.update(bench_markers())
    if "markers_train" in only:
        results.update(bench_markers_training("markers_train-small" if a.quick else "markers_train", a.store))
    if "fit" in only:
        results.update(bench_fit(5 if a.quick else 20))
    if "keypoints" in only:
        results.update(bench_keypoints(2 if a.quick else 3))
    if "body_sequence" in only:
        results.update(bench_body_sequence("yoga-small" if a.quick else "yoga", a.store))
    if "light" in only:
        results.update(bench_light(2 if a.quick else 3, 30 if a.quick else 299))
    if "cloth" in only:
        results.update(bench_cloth(4 if a.quick else 10))
    if "augment" in only:
        results.update(bench_augment("yoga-small" if a.quick else "yoga", a.store, a.workers))
    results.update(machine())
    results["date"] = time.strftime("%Y-%m-%d")
    a.output.write_text(json.dumps(dict(sorted(results.items())), indent=2) + "\n")
    print(json.dumps({k: v for k, v in results.items() if not k.startswith("machine.")}, indent=2))


if __name__ == "__main__":
    main()
