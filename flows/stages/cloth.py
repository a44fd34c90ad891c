"""Cloth stage: the garment built on the body at rest -> settled hanging on the rest body ->
simulation windows, each a chain of per-frame simulation nodes that starts from that rest
drape carried into the pose of its first frame (`cloth.preroll` frames before the frames it
shows) and cross-fades into the next window over `cloth.overlap` frames -> per-frame garment
layers rendered under the recovered lights (parallel) -> a contact sheet of the layer over the
frames. A simulated frame depends on every frame before it in its window, and on none before
the window's start: windows run in parallel, and a pose edit re-simulates only the windows
whose frames it changes. Windows after the first are draped on the automatic track's body at
their (unshown) lead frame, the fit before per-joint edits, and their pre-roll carries the
garment onto the edited bodies: an edit there re-simulates the window, not its drape."""

from __future__ import annotations

import json
from types import SimpleNamespace
from pathlib import Path
from typing import Any

import numpy as np

from flows.graph import FileInput, Node, Out, Resource
from flows.media import write_png
from flows.stages import Context
from flows.stages.synth import BODY
from store.hashing import file_digest
from schemas.errors import InputError
from schemas.garment import Material
from tasks.cloth.garment import Garment, GarmentParams, TruthRigParams, make_garment, truth_rig
from tasks.cloth.render import (
    GarmentRenderParams,
    PreviewParams,
    TextureParams,
    TruthLightParams,
    layer_over,
    load_texture,
    render_garment,
    truth_lights,
)
from tasks.cloth.sim import (
    ClothState,
    CrossfadeParams,
    DrapeParams,
    EngineConfig,
    SimParams,
    crossfade,
    load_cloth_engine,
    pose_in,
    settle_at_rest,
    simulate_frame,
)

STAGE = "cloth"
ENGINE = Resource(load_cloth_engine, EngineConfig(), packages=("newton", "warp-lang"))
SHEET_FRAMES = 12


def sources(ctx: Context, which: str) -> tuple[dict[int, Out], Out, dict[int, Out]] | str:
    """(per-frame bodies, the rig, per-frame lights) of the `which` geometry, or why there are none."""
    ing = ctx.outputs["ingest"]
    if which == "truth":
        synth = ctx.outputs.get("synth")
        if synth is None:
            raise InputError(f"sequence {ctx.seq.name!r}: cloth.geometry 'truth' needs a synthetic sequence")
        p = synth["params"]
        rig = ctx.add(Node("cloth/truth/rig", truth_rig, STAGE, params=TruthRigParams(shape=p.shape), resources={"body": BODY}))
        lights = {}
        for f in ing["indices"]:
            n = ctx.add(Node(f"cloth/truth/lights/{f:06d}", truth_lights, STAGE, inputs={"plan": synth["plan"]},
                             params=TruthLightParams(frame=f, ambient=p.ambient), frame=f))
            lights[f] = Out(n.id)
        return synth["bodies"], Out(rig.id), lights
    body = ctx.outputs.get("body")
    if body is None:
        return f"the garment is simulated on the fitted body: {ctx.blocked.get('body', 'the body stage has not been built')}"
    light = ctx.outputs.get("light")
    if light is None:
        return f"the garment is lit by the recovered lights: {ctx.blocked.get('light', 'the light stage has not been built')}"
    return body["bodies"], body["rig"], light["lights"]


#: the material's fields only the renderer reads
LOOK = ("color", "texture", "texture_scale", "sheen", "roughness")


def mechanics(material: Material) -> Material:
    """The material with its look at the defaults: what the simulation depends on."""
    return material.model_copy(update={k: Material.model_fields[k].default for k in LOOK})


def garment_node(ctx: Context, rig: Out, tag: str) -> Node:
    spec = ctx.seq.spec.cloth.garment
    files: dict[str, FileInput] = {}
    if not spec.builtin:
        path = ctx.seq.spec.resolve(spec.source, ctx.seq.base_dir)
        if not path.is_file():
            raise InputError(f"sequence {ctx.seq.name!r}: cloth.garment.source {spec.source!r} is neither a built-in "
                             f"nor a file ({path} does not exist)")
        files["source"] = FileInput(path=str(path), digest=file_digest(path))
    # the look is the renderer's: a new colour re-renders, it does not re-simulate
    mech = spec.model_copy(update={"material": mechanics(spec.material)})
    return ctx.add(Node(f"cloth/{tag}garment", make_garment, STAGE, inputs={"rig": rig}, files=files,
                        params=GarmentParams(spec=mech)))


def texture_node(ctx: Context, tag: str) -> Out | None:
    tex = ctx.seq.spec.cloth.garment.material.texture
    if tex is None:
        return None
    path = ctx.seq.spec.resolve(tex, ctx.seq.base_dir)
    if not path.is_file():
        raise InputError(f"sequence {ctx.seq.name!r}: cloth.garment.material.texture {tex!r}: {path} does not exist")
    n = ctx.add(Node(f"cloth/{tag}texture", load_texture, STAGE, files={"image": FileInput(path=str(path), digest=file_digest(path))},
                     params=TextureParams()))
    return Out(n.id)


def build_variant(ctx: Context, which: str) -> dict[str, Any] | str:
    src = sources(ctx, which)
    if isinstance(src, str):
        return src
    bodies, rig, lights = src
    ing = ctx.outputs["ingest"]
    frames = [f for f in ing["indices"] if f in bodies and f in lights]
    if not frames:
        return f"no frame of {ctx.seq.name!r} has both a posed body and lights"
    tag = "" if which == ctx.seq.spec.cloth.geometry else f"{which}/"
    fps = float(ing.get("fps") or 25.0)
    garment = garment_node(ctx, rig, tag)
    g = Out(garment.id)
    spec = ctx.seq.spec.cloth
    sim = SimParams(fps=fps)
    drape_p = DrapeParams(sim=sim, settle_frames=spec.settle_frames)
    rest = ctx.add(Node(f"cloth/{tag}rest", settle_at_rest, STAGE, inputs={"garment": g, "rig": rig}, params=drape_p,
                        resources={"engine": ENGINE}))
    states: dict[int, Out] = {}  # what each frame shows
    chains: list[dict[int, Out]] = []  # every window's simulated frames
    plan = plan_windows(len(frames), spec.window, spec.preroll, spec.overlap)
    # a window after the first is draped on the automatic track's body at its lead frame (the
    # fit before any per-joint edit), which is not shown: its pre-roll carries the garment onto
    # the edited bodies, so an edit near a window's start re-simulates the window but not its
    # drape (28 frames of simulation)
    track = bodies if which == "truth" else ctx.outputs["body"].get("unsteered", bodies)
    for k, (show, lead, end) in enumerate(plan):
        f0 = frames[lead]
        base = bodies[f0] if k == 0 or lead == show else track[f0]
        name = f"cloth/{tag}drape" if k == 0 else f"cloth/{tag}drape/{f0:06d}"
        d = ctx.add(Node(name, pose_in, STAGE, inputs={"rest": Out(rest.id), "garment": g, "rig": rig, "first": base},
                         params=drape_p.model_copy(update={"sim": sim.model_copy(update={"frame": f0})}),
                         resources={"engine": ENGINE}, frame=f0))
        if k == 0:
            first_drape = Out(d.id)
        chain = {f0: Out(d.id)}
        prefix = f"cloth/{tag}sim/" if k == 0 else f"cloth/{tag}sim/w{frames[show]:06d}/"
        for prev, f in zip(frames[lead:end - 1], frames[lead + 1:end]):
            n = ctx.add(Node(f"{prefix}{f:06d}", simulate_frame, STAGE,
                             inputs={"state": chain[prev], "garment": g, "rig": rig, "before": base if prev == f0 else bodies[prev],
                                     "after": bodies[f]},
                             params=sim.model_copy(update={"frame": f}), resources={"engine": ENGINE}, frame=f))
            chain[f] = Out(n.id)
        chains.append(chain)
        upto = plan[k + 1][0] if k + 1 < len(plan) else len(frames)
        for i in range(show, upto):
            f = frames[i]
            if k and i - show < spec.overlap and f in chains[k - 1]:
                w = (i - show + 1) / (spec.overlap + 1)
                n = ctx.add(Node(f"cloth/{tag}blend/{f:06d}", crossfade, STAGE,
                                 inputs={"earlier": chains[k - 1][f], "later": chain[f], "garment": g, "rig": rig, "body": bodies[f]},
                                 params=CrossfadeParams(frame=f, weight=w, sim=sim), frame=f))
                states[f] = Out(n.id)
            else:
                states[f] = chain[f]
    layers: dict[int, Out] = {}
    camera = ing["camera"]
    texture = texture_node(ctx, tag)
    for k, f in enumerate(frames):
        inputs = {"state": states[f], "garment": g, "body": bodies[f], "rig": rig, "lights": lights[f], "camera": camera}
        if k:
            inputs["previous"] = states[frames[k - 1]]
        if texture is not None:
            inputs["texture"] = texture
        n = ctx.add(Node(f"cloth/{tag}layer/{f:06d}", render_garment, STAGE, inputs=inputs,
                         params=GarmentRenderParams(frame=f, material=spec.garment.material), frame=f))
        layers[f] = Out(n.id)
    from tasks.ingest.contact import ContactSheetParams, contact_sheet, sample_frames

    shown = sample_frames(frames, SHEET_FRAMES)
    previews = []
    for f in shown:
        n = ctx.add(Node(f"cloth/{tag}preview/{f:06d}", layer_over, STAGE, inputs={"frame": ing["frames"][f], "layer": layers[f]},
                         params=PreviewParams(frame=f), frame=f))
        previews.append(Out(n.id))
    sheet = ctx.add(Node(f"cloth/{tag}sheet", contact_sheet, STAGE, inputs={"frames": previews},
                         params=ContactSheetParams(labels=tuple(shown))))
    return {"geometry": which, "frames": frames, "garment": g, "rig": rig, "drape": first_drape, "states": states, "chains": chains,
            "windows": plan,
            "layers": layers, "sheet": Out(sheet.id), "bodies": bodies}


def plan_windows(n: int, window: int | None, preroll: int, overlap: int) -> list[tuple[int, int, int]]:
    """The simulation windows over `n` frames (positions 0..n-1): a list of (show, lead, end),
    window k showing positions show_k .. show_{k+1} - 1 (the last: .. n - 1) and simulating
    lead_k .. end_k - 1, where lead_k = show_k - `preroll` (0 for the first window, which
    starts at the first frame) and end_k = show_{k+1} + `overlap` (n for the last). Windows are
    `window` frames long; a last window no longer than the overlap joins the one before.
    `window` None, or no shorter than `n`: one window over everything."""
    if n < 1:
        raise InputError(f"plan_windows: {n} frames, expected at least 1")
    if preroll < 0 or overlap < 0 or (window is not None and not 0 <= overlap < window):
        raise InputError(f"plan_windows: window {window}, preroll {preroll}, overlap {overlap}: expected "
                         "preroll >= 0 and 0 <= overlap < window")
    if window is None or window >= n:
        return [(0, 0, n)]
    shows = list(range(0, n, window))
    if len(shows) > 1 and n - shows[-1] <= overlap:
        shows.pop()
    return [(s, 0 if k == 0 else max(0, s - preroll), min(n, shows[k + 1] + overlap) if k + 1 < len(shows) else n)
            for k, s in enumerate(shows)]


def build(ctx: Context) -> bool:
    if "ingest" not in ctx.outputs:
        return False
    main = build_variant(ctx, ctx.seq.spec.cloth.geometry)
    if isinstance(main, str):
        ctx.blocked[STAGE] = (f"{main}; or, on a synthetic sequence, simulate on the true body and lights with "
                              "`cloth: {geometry: truth}` in its spec")
        return False
    ctx.outputs[STAGE] = main
    # both: separates reconstruction errors from simulation errors (and gives the composite its reference)
    if (ctx.evaluates(STAGE) or ctx.evaluates("composite")) and "synth" in ctx.outputs:
        other = "truth" if main["geometry"] == "fitted" else "fitted"
        alt = build_variant(ctx, other)
        if not isinstance(alt, str):
            main["other"] = alt
    return True


def flags(ctx: Context) -> list[str]:
    """Frames that failed a quality check (penetration, stretch, energy spike), and which
    simulation windows will be recomputed (an edit at frame t invalidates the frames after it in
    the windows that simulate t)."""
    o = ctx.outputs[STAGE]
    notes = []
    frames = o["frames"]
    redo = [[f for f in frames[lead:end] if chain[f].node not in ctx.result.digests]
            for (_show, lead, end), chain in zip(o["windows"], o["chains"])]
    redo = [todo for todo in redo if todo]
    if redo and any(ref.node in ctx.result.digests for chain in o["chains"] for ref in chain.values()):
        spans = ", ".join(f"{todo[0]}-{todo[-1]}" for todo in redo)
        notes.append(f"cloth: {len(redo)} of {len(o['windows'])} simulation window(s) run again (frames {spans}): a "
                     "simulated frame depends on every frame before it in its window; the other windows are reused")
    bad = []
    for f, ref in sorted(o["states"].items()):
        if ref.node in ctx.result.digests:
            flagged = ctx.fields(ref)["flagged"]
            if flagged:
                bad.append(f"{f} ({flagged})")
    if bad:
        shown = ", ".join(bad[:6]) + (" ..." if len(bad) > 6 else "")
        notes.append(f"cloth: {len(bad)} frame(s) failed a quality check: {shown}")
    return notes


def export(ctx: Context, out_dir: Path) -> list[Path]:
    """out/SEQ/cloth/: garment.ply (the garment at rest on the body), garment_first.ply (draped
    on frame 0's body), cloth_sheet.png (the garment layer over sampled frames), quality.json
    (per frame: inside fraction, stretch, kinetic energy, flags)."""
    import trimesh

    o = ctx.outputs[STAGE]
    d = out_dir / STAGE
    d.mkdir(parents=True, exist_ok=True)
    g: Garment = ctx.read(o["garment"], Garment)
    colour = np.array([*np.clip(np.asarray(g.material.color) ** (1 / 2.2), 0, 1) * 255, 255], np.uint8)
    trimesh.Trimesh(g.vertices, g.faces, vertex_colors=np.tile(colour, (len(g.vertices), 1)), process=False).export(d / "garment.ply")
    s0: ClothState = ctx.read(o["drape"], ClothState)
    trimesh.Trimesh(s0.positions, g.faces, process=False).export(d / "garment_first.ply")
    quality = {}
    for f, ref in sorted(o["states"].items()):
        s = SimpleNamespace(**ctx.fields(ref))  # the quality checks, not the vertices
        quality[str(f)] = {"inside_frac": s.inside_frac, "stretch_max": s.stretch_max, "stretch_p99": s.stretch_p99,
                           "stretch_mean": s.stretch_mean,
                           "kinetic_j": round(s.kinetic, 6), "flagged": s.flagged}
    (d / "quality.json").write_text(json.dumps(quality, indent=1))
    sheet = write_png(d / "cloth_sheet.png", ctx.read(o["sheet"], np.ndarray))
    return [d / "garment.ply", d / "garment_first.ply", d / "quality.json", sheet]


def variant_metrics(ctx: Context, o: dict[str, Any]) -> dict[str, float]:
    frames = o["frames"]
    states = [SimpleNamespace(**ctx.fields(o["states"][f])) for f in frames]
    g: Garment = ctx.read(o["garment"], Garment)
    sims = [ref for chain in o["chains"] for ref in list(chain.values())[1:]]  # the simulated frames, not the drapes
    sim_s = ctx.wall_s(sims)
    render_s = ctx.wall_s([o["layers"][f] for f in frames])
    inside = np.array([s.inside_frac for s in states])
    stretch = np.array([s.stretch_max for s in states])
    return {
        "frames": len(frames),
        "windows": len(o["windows"]),
        "simulated_frames": sum(len(c) for c in o["chains"]),
        "garment_vertices": int(len(g.vertices)),
        "penetration_frac_max": round(float(inside.max()), 6),
        "penetration_frac_mean": round(float(inside.mean()), 6),
        "stretch_max": round(float(stretch.max()), 5),
        "stretch_max_median": round(float(np.median(stretch)), 5),
        "stretch_mean": round(float(np.mean([s.stretch_mean for s in states])), 5),
        "stretch_p99_max": round(float(max(s.stretch_p99 for s in states)), 5),
        "explosions": sum(1 for s in states if "spike" in s.flagged or "re-draped" in s.flagged),
        "recovered_frames": sum(1 for s in states if "re-draped" in s.flagged),
        "flagged_frames": sum(1 for s in states if s.flagged),
        "frames_over_1pct_inside": int((inside > 0.01).sum()),
        "frames_over_15pct_stretch": int((stretch > 0.15).sum()),
        "kinetic_max_j": round(float(max(s.kinetic for s in states)), 6),
        "drape_s": round(sum(ctx.wall_s([o["drape"]])), 3),
        "sim_s_per_frame": round(float(np.mean(sim_s)), 4) if sim_s else 0.0,
        "render_s_per_frame": round(float(np.mean(render_s)), 4) if render_s else 0.0,
    }


def metrics(ctx: Context) -> dict[str, float] | None:
    o = ctx.outputs[STAGE]
    out: dict[str, Any] = {"geometry_truth": o["geometry"] == "truth", **variant_metrics(ctx, o)}
    if "other" in o:
        other = variant_metrics(ctx, o["other"])
        out |= {f"{o['other']['geometry']}_geometry.{k}": v for k, v in other.items()}
    return out
