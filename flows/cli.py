"""The `reclothe` command line. Parses, validates, hands over to flows; no algorithms here."""

from __future__ import annotations

import contextlib
import json
import logging
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, TypeVar

import typer
from rich.console import Console
from rich.table import Table

from flows import sequences as seqs
from flows.progress import RichProgress
from flows.registry import STAGES, stage_names
from flows.run import NodeFailed, Runner
from schemas.errors import ReclotheError
from store import Store

DEFAULT_STORE = ".reclothe/store"
DEFAULT_OUT = "out"

app = typer.Typer(
    name="reclothe",
    help=(
        "Re-dress actors in monocular video with simulated garments.\n\n"
        "Every stage is a graph of cached, content-addressed tasks: re-running after an edit "
        "recomputes only what the edit touches.\n\n"
        "Example: [bold]reclothe augment yoga[/]   or   [bold]reclothe augment --video clip.mp4[/]"
    ),
    no_args_is_help=True,
    rich_markup_mode="rich",
    add_completion=False,
    pretty_exceptions_show_locals=False,
)
out_console = Console()
err = Console(stderr=True)
F = TypeVar("F", bound=Callable[..., Any])

StoreOpt = Annotated[str, typer.Option("--store", envvar="RECLOTHE_STORE", help="store root: a folder or an fsspec URL")]
OutOpt = Annotated[Path, typer.Option("--out", envvar="RECLOTHE_OUT", help="results folder; <out>/<SEQ>/ per sequence")]
SchedOpt = Annotated[str, typer.Option(
    "--scheduler", envvar="RECLOTHE_SCHEDULER",
    help="'processes' (local worker processes), 'sync' (this process, for debugging) or a dask address tcp://HOST:PORT",
)]
WorkersOpt = Annotated[int | None, typer.Option("--workers", min=1, help="local worker processes (default: CPU count)")]
VideoOpt = Annotated[Path | None, typer.Option("--video", help="any video file OpenCV/FFmpeg reads, or a folder of frames")]
SeqDirOpt = Annotated[Path | None, typer.Option("--sequences", envvar="RECLOTHE_SEQUENCES", help="folder of sequence specs")]
SeqArg = Annotated[str | None, typer.Argument(help="sequence name: sequences/SEQ.yaml")]
QuietOpt = Annotated[bool, typer.Option("--quiet", "-q", help="no progress bar")]
StageOpt = Annotated[str | None, typer.Option("--stage", help=f"stop after this stage: {', '.join(stage_names())}")]


def _fail(message: str, code: int) -> None:
    err.print(f"[bold red]error:[/] {message}", highlight=False, markup=True, soft_wrap=True)
    raise typer.Exit(code)


def _sequence(name: str | None, video: Path | None, seq_dir: Path | None) -> seqs.Sequence:
    if (name is None) == (video is None):
        _fail("give a sequence name (see `reclothe sequences`) or --video PATH, not both or neither", 2)
    if video is not None:
        if not video.exists():
            _fail(f"--video {video}: no such file or folder", 2)
        return seqs.from_path(video, seq_dir)
    return seqs.load(name, seq_dir)


def _with_garment(sequence: seqs.Sequence, garment: str) -> seqs.Sequence:
    """The sequence with its garment replaced (a built-in name, or a mesh path from here)."""
    import dataclasses

    from schemas.garment import BUILTIN_GARMENTS

    spec = sequence.spec
    if garment not in BUILTIN_GARMENTS:
        path = Path(garment).expanduser()
        if not path.is_file():
            _fail(f"--garment {garment!r} is neither a built-in ({', '.join(BUILTIN_GARMENTS)}) nor a file", 2)
        garment = str(path.resolve())
    cloth = spec.cloth.model_copy(update={"garment": spec.cloth.garment.model_copy(update={"source": garment})})
    return dataclasses.replace(sequence, spec=spec.model_copy(update={"cloth": cloth}))


def _store(root: str, *, write: bool) -> Store:
    store = Store(root)
    if write:
        store.check_writable()
    return store


def _check_stage(stage: str | None) -> None:
    if stage is not None and stage not in stage_names():
        _fail(f"--stage {stage!r} is not a stage; stages are {', '.join(stage_names())}", 2)


@contextlib.contextmanager
def _stdout_to_stderr():
    """Everything written to stdout meanwhile goes to stderr: Python's sys.stdout and file
    descriptor 1, which the local dask workers started meanwhile inherit."""
    sys.stdout.flush()
    try:
        saved = os.dup(1)
    except OSError:  # no file descriptor 1 to move
        saved = None
    if saved is not None:
        os.dup2(2, 1)
    try:
        with contextlib.redirect_stdout(sys.stderr):
            yield
    finally:
        sys.stderr.flush()
        if saved is not None:
            os.dup2(saved, 1)
            os.close(saved)


def _guard(fn: Callable[[], Any]) -> Any:
    try:
        return fn()
    except NodeFailed as exc:
        _fail(f"node [bold]{exc.node}[/] failed: {type(exc.error).__name__}: {exc.error}", 1)
    except ReclotheError as exc:
        _fail(str(exc), exc.exit_code)
    except KeyboardInterrupt:
        err.print("interrupted: completed nodes are kept; run again to resume")
        raise typer.Exit(130) from None


def _runner(store: Store, scheduler: str, workers: int | None, quiet: bool) -> Runner:
    def show(link: str) -> None:
        if not quiet:
            err.print(f"dask dashboard: {link}")

    return Runner(store, scheduler=scheduler, workers=workers, on_dashboard=show)


@app.command()
def augment(
    seq: SeqArg = None,
    video: VideoOpt = None,
    stage: StageOpt = None,
    store: StoreOpt = DEFAULT_STORE,
    out: OutOpt = Path(DEFAULT_OUT),
    scheduler: SchedOpt = "processes",
    workers: WorkersOpt = None,
    sequences: SeqDirOpt = None,
    quiet: QuietOpt = False,
    garment: Annotated[str | None, typer.Option("--garment", help="the garment: a built-in (`reclothe garments`) or a mesh file; overrides the spec's")] = None,
) -> None:
    """Run the pipeline on a sequence; results go to OUT/SEQ/, intermediate arrays to the store.

    Example: [bold]reclothe augment yoga[/]  ·  [bold]reclothe augment --video clip.mp4 --garment tshirt --workers 2[/]
    ·  [bold]reclothe augment yoga --scheduler tcp://127.0.0.1:8786[/]
    """

    def go() -> None:
        _check_stage(stage)
        sequence = _sequence(seq, video, sequences)
        if garment is not None:
            sequence = _with_garment(sequence, garment)
        st = _store(store, write=True)
        progress = None if quiet else RichProgress(err, label=sequence.name)
        with _runner(st, scheduler, workers, quiet) as runner:
            from flows.pipeline import augment as run_augment

            try:
                _, summary = run_augment(sequence, st, runner, out_dir=out / sequence.name, stage=stage, progress=progress)
            finally:
                if progress is not None:
                    progress.close()
        out_console.print(
            f"[bold]{sequence.name}[/]: {summary['nodes']} nodes, {summary['cache_hits']} cached, "
            f"{summary['computed']} computed in {summary['wall_s']:.1f} s"
        )
        for f in summary["outputs"]:
            out_console.print(f"  wrote {f}")
        for name, why in summary["stopped"].items():
            err.print(f"[yellow]stopped before {name}:[/] {why}", highlight=False)

    _guard(go)


markers_app = typer.Typer(help="Marker-suit pose estimation (thesis ch. 3): train the regressors, regress a sequence.",
                          no_args_is_help=True)
app.add_typer(markers_app, name="markers")


def _markers(seq: str, want_train: bool, store: str, out: Path, scheduler: str, workers: int | None,
             sequences: Path | None, quiet: bool) -> None:
    def go() -> None:
        sequence = _sequence(seq, None, sequences)
        spec = sequence.spec.markers
        if spec is None:
            _fail(f"{seq!r} is not a marker-suit sequence (its spec has no `markers:` entry; see sequences/markers_test.yaml)", 2)
        if want_train and spec.train is not None:
            sequence = _sequence(spec.train, None, sequences)  # train what this sequence is regressed with
        st = _store(store, write=True)
        progress = None if quiet else RichProgress(err, label=sequence.name)
        with _runner(st, scheduler, workers, quiet) as runner:
            from flows.pipeline import augment as run_augment

            try:
                _, summary = run_augment(sequence, st, runner, out_dir=out / sequence.name, stage="markers", progress=progress)
            finally:
                if progress is not None:
                    progress.close()
        out_console.print(f"[bold]{sequence.name}[/]: {summary['nodes']} nodes, {summary['cache_hits']} cached, "
                          f"{summary['computed']} computed in {summary['wall_s']:.1f} s")
        for f in summary["outputs"]:
            if "/markers/" in f or f.endswith("run.json"):
                out_console.print(f"  wrote {f}")
        for name, why in summary["stopped"].items():
            err.print(f"[yellow]stopped before {name}:[/] {why}", highlight=False)

    _guard(go)


@markers_app.command("train")
def markers_train(seq: SeqArg = None, store: StoreOpt = DEFAULT_STORE, out: OutOpt = Path(DEFAULT_OUT),
                  scheduler: SchedOpt = "processes", workers: WorkersOpt = None, sequences: SeqDirOpt = None,
                  quiet: QuietOpt = False) -> None:
    """Train the marker regressors (one RVM per basis size S, and the silhouette baseline) on a
    marker-suit training sequence, or on the training sequence a test sequence names.

    Example: [bold]reclothe markers train markers_train[/]
    """
    _markers(seq or "", True, store, out, scheduler, workers, sequences, quiet)


@markers_app.command("run")
def markers_run(seq: SeqArg = None, store: StoreOpt = DEFAULT_STORE, out: OutOpt = Path(DEFAULT_OUT),
                scheduler: SchedOpt = "processes", workers: WorkersOpt = None, sequences: SeqDirOpt = None,
                quiet: QuietOpt = False) -> None:
    """Regress the poses of a marker-suit sequence (training first if needed): OUT/SEQ/markers/
    poses.json, and with ground truth errors.json and the plots of thesis Figs. 3.8 and 3.9.

    Example: [bold]reclothe markers run markers_test[/]  ·  then [bold]reclothe eval markers_test --stage markers --json[/]
    """
    _markers(seq or "", False, store, out, scheduler, workers, sequences, quiet)


edit_app = typer.Typer(help="Add or replace keyframe edits in sequences/SEQ.edits.yaml.", no_args_is_help=True)
app.add_typer(edit_app, name="edit")


def _write_edits(sequence, edits) -> None:
    """Write the sequence's edits file atomically (never a half-written file)."""
    from schemas.yamlio import dump_yaml

    path = sequence.edits_path
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".yaml.part")
    tmp.write_text(dump_yaml(edits))
    tmp.replace(path)


def _save_edit(sequence, kind: str, edit) -> None:
    """Add `edit` to the sequence's edits file (replacing one of its kind at its frame)."""
    _write_edits(sequence, sequence.edits.with_edit(kind, edit))
    out_console.print(f"{kind.split('_')[0]} keyframe at frame {edit.frame} saved in {sequence.edits_path}")


def _parse_rect(text: str) -> tuple[int, int, int, int]:
    try:
        x, y, w, h = (int(v) for v in text.split(","))
    except ValueError:
        _fail(f"--rect must be x,y,w,h in pixels, got {text!r}", 2)
    return x, y, w, h


@edit_app.command("mask")
def edit_mask(
    seq: Annotated[str, typer.Argument(help="sequence name")],
    frame: Annotated[int, typer.Option("--frame", min=0, help="source frame number")],
    rect: Annotated[str | None, typer.Option("--rect", help="x,y,w,h: GrabCut inside this rectangle")] = None,
    png: Annotated[Path | None, typer.Option("--png", help="a mask PNG (nonzero = actor) instead of GrabCut")] = None,
    fg: Annotated[Path | None, typer.Option("--fg", help="PNG of certain-foreground scribbles")] = None,
    bg: Annotated[Path | None, typer.Option("--bg", help="PNG of certain-background scribbles")] = None,
    sequences: SeqDirOpt = None,
) -> None:
    """Set the keyframe mask of one frame; the next run recomputes only the chains it bounds.

    Example: [bold]reclothe edit mask taiji --frame 0 --rect 420,60,300,640[/]  ·  [bold]reclothe edit mask taiji --frame 40 --png m40.png[/]
    """

    def go() -> None:
        from schemas.edits import MaskKeyframe

        if (rect is None) == (png is None):
            _fail("give --rect x,y,w,h (GrabCut) or --png PATH, one of them", 2)
        sequence = seqs.load(seq, sequences)
        rel = lambda p: os.path.relpath(p.resolve(), sequence.edits_path.parent.resolve()) if p else None  # noqa: E731
        for p in (png, fg, bg):
            if p is not None and not p.is_file():
                _fail(f"{p}: no such file", 2)
        try:
            edit = MaskKeyframe(frame=frame, mask=rel(png), rect=_parse_rect(rect) if rect else None, fg=rel(fg), bg=rel(bg))
        except ValueError as exc:
            _fail(str(exc), 2)
        _save_edit(sequence, "mask_keyframes", edit)

    _guard(go)


def _parse_vec(text: str, what: str) -> tuple[float, float, float]:
    try:
        x, y, z = (float(v) for v in text.split(","))
    except ValueError:
        _fail(f"{what} must be x,y,z (a rotation vector in radians), got {text!r}", 2)
    return x, y, z


@edit_app.command("pose")
def edit_pose(
    seq: Annotated[str, typer.Argument(help="sequence name")],
    frame: Annotated[int, typer.Option("--frame", min=0, help="source frame number")],
    preset: Annotated[str | None, typer.Option("--preset", help="a pose of the library (a_pose, t_pose, mountain, arms_up, forward_fold, warrior2, tree, walk_*, reach_left): an initial pose, aligned to the silhouette there")] = None,
    joint: Annotated[list[str] | None, typer.Option("--joint", help="a joint to pin at this frame (repeat with --rot for several)")] = None,
    rot: Annotated[list[str] | None, typer.Option("--rot", help="x,y,z rotation vector [rad] of the --joint before it (anny local-ref axes)")] = None,
    root_rotation: Annotated[str | None, typer.Option("--root-rotation", help="x,y,z: the body's global orientation, skipping the automatic turn search")] = None,
    carry: Annotated[bool | None, typer.Option("--carry/--local", help="per-joint corrections: the tracking goes on from the corrected pose (a failure that lasts), or only the frames near it change (the default)")] = None,
    sequences: SeqDirOpt = None,
) -> None:
    """Set a pose keyframe: an initial pose (--preset) or per-joint corrections (--joint/--rot)
    that pin those joints at this frame and steer the frames within the body's guide_span_s
    (0.5 s) on either side; with --carry the tracking also goes on from the corrected pose.

    Example: [bold]reclothe edit pose yoga --frame 0 --preset mountain[/]  ·  [bold]reclothe edit pose taiji --frame 80 --joint lowerarm01.L --rot 0,0,1.2[/]
    """

    def go() -> None:
        from schemas.edits import PoseKeyframe
        from tasks.body.fit import keyframe_rotvecs

        joints, rots = joint or [], rot or []
        if len(joints) != len(rots):
            _fail(f"give one --rot per --joint: got {len(joints)} joints and {len(rots)} rotations", 2)
        sequence = seqs.load(seq, sequences)
        old = next((k for k in sequence.edits.pose_keyframes if k.frame == frame), None)
        merged = dict(old.joints) if old else {}
        merged.update({j: _parse_vec(r, f"--rot for {j}") for j, r in zip(joints, rots)})
        try:
            edit = PoseKeyframe(frame=frame, preset=preset or (old.preset if old else None), joints=merged,
                                root_rotation=_parse_vec(root_rotation, "--root-rotation") if root_rotation else (old.root_rotation if old else None),
                                carry=carry if carry is not None else (old.carry if old else False))
            keyframe_rotvecs(edit)
        except ValueError as exc:
            _fail(str(exc), 2)
        _save_edit(sequence, "pose_keyframes", edit)

    _guard(go)


def _parse_points(text: str, what: str) -> tuple[tuple[float, float], tuple[float, float]]:
    try:
        x0, y0, x1, y1 = (float(v) for v in text.split(","))
    except ValueError:
        _fail(f"{what} must be x0,y0,x1,y1 (start and end points in pixels), got {text!r}", 2)
    return (x0, y0), (x1, y1)


@edit_app.command("fit")
def edit_fit(
    seq: Annotated[str, typer.Argument(help="sequence name")],
    frame: Annotated[int, typer.Option("--frame", min=0, help="source frame number")],
    remove: Annotated[bool, typer.Option("--remove", help="drop the fit keyframe at this frame instead")] = False,
    sequences: SeqDirOpt = None,
) -> None:
    """Mark a frame where the garment sits right on the actor: the motion correction tracks the
    actor from there (out/SEQ/composite/alignment_sheet.png shows the fit). Once any is given,
    the automatic choice is off.

    Example: [bold]reclothe edit fit yoga --frame 120[/]
    """

    def go() -> None:
        from schemas.edits import FitKeyframe

        sequence = seqs.load(seq, sequences)
        if remove:
            kept = [k for k in sequence.edits.fit_keyframes if k.frame != frame]
            if len(kept) == len(sequence.edits.fit_keyframes):
                _fail(f"{seq!r} has no fit keyframe at frame {frame}", 2)
            _write_edits(sequence, sequence.edits.model_copy(update={"fit_keyframes": kept}))
            out_console.print(f"fit keyframe at frame {frame} removed from {sequence.edits_path}")
            return
        _save_edit(sequence, "fit_keyframes", FitKeyframe(frame=frame))

    _guard(go)


@edit_app.command("contour")
def edit_contour(
    seq: Annotated[str, typer.Argument(help="sequence name")],
    frame: Annotated[int, typer.Option("--frame", min=0, help="source frame number")],
    garment: Annotated[str, typer.Option("--garment", help="x0,y0,x1,y1: start and end of the segment on the garment's outline [px]")],
    actor: Annotated[str, typer.Option("--actor", help="x0,y0,x1,y1: the matching start and end on the actor's outline [px]")],
    index: Annotated[int | None, typer.Option("--index", min=0, help="replace the frame's index-th pair (0-based) instead of adding one")] = None,
    sequences: SeqDirOpt = None,
) -> None:
    """Match a stretch of the garment's outline to the actor's (thesis §6.2.3). The i-th pair of
    a frame continues the i-th pair of the previous frame that has one: their points are
    interpolated in between and snapped to each frame's contours.

    Example: [bold]reclothe edit contour yoga --frame 40 --garment 900,420,910,560 --actor 890,418,896,562[/]
    """

    def go() -> None:
        from schemas.edits import ContourPair

        sequence = seqs.load(seq, sequences)
        try:
            pair = ContourPair(frame=frame, garment=_parse_points(garment, "--garment"), actor=_parse_points(actor, "--actor"))
        except ValueError as exc:
            _fail(str(exc), 2)
        pairs = list(sequence.edits.contour_pairs)
        here = [i for i, p in enumerate(pairs) if p.frame == frame]
        if index is not None:
            if index >= len(here):
                _fail(f"frame {frame} of {seq!r} has {len(here)} contour pair(s); --index {index} does not exist", 2)
            pairs[here[index]] = pair
        else:
            pairs.append(pair)
        _write_edits(sequence, sequence.edits.model_copy(update={"contour_pairs": pairs}))
        n = index if index is not None else len(here)
        out_console.print(f"contour pair {n} at frame {frame} saved in {sequence.edits_path}")

    _guard(go)


@app.command()
def preview(
    seq: SeqArg = None,
    video: VideoOpt = None,
    store: StoreOpt = DEFAULT_STORE,
    out: OutOpt = Path(DEFAULT_OUT),
    scheduler: SchedOpt = "processes",
    workers: WorkersOpt = None,
    sequences: SeqDirOpt = None,
    quiet: QuietOpt = False,
) -> None:
    """Decode (or render) a sequence and write OUT/SEQ/source.mp4 and its contact sheets, nothing more.

    Example: [bold]reclothe preview yoga-small[/]  ·  [bold]reclothe preview --video clip.mp4[/]
    """
    augment(seq=seq, video=video, stage="synth", store=store, out=out, scheduler=scheduler, workers=workers,
            sequences=sequences, quiet=quiet)


@app.command()
def status(
    seq: Annotated[str | None, typer.Argument(help="sequence name")] = None,
    video: VideoOpt = None,
    explain: Annotated[str | None, typer.Option("--explain", help="node id: say what changed since it was computed")] = None,
    stage: StageOpt = None,
    store: StoreOpt = DEFAULT_STORE,
    sequences: SeqDirOpt = None,
    as_json: Annotated[bool, typer.Option("--json", help="print the counts as JSON")] = False,
) -> None:
    """Per stage and task: how many nodes are cached, stale or missing. Computes keys only; runs nothing.

    Example: [bold]reclothe status yoga[/]  ·  [bold]reclothe status yoga --explain ingest/decode/000000-000023[/]
    """

    def go() -> None:
        from flows.status import explain as explain_node
        from flows.status import plan, summarise

        _check_stage(stage)
        sequence = _sequence(seq, video, sequences)
        st = _store(store, write=False)
        if explain:
            try:
                for line in explain_node(sequence, st, explain, stage):
                    out_console.print(line, highlight=False, markup=False)
            except KeyError as exc:
                _fail(str(exc.args[0]), 2)
            return
        ctx, statuses = plan(sequence, st, stage)
        rows = summarise(statuses)
        from flows.registry import flags

        warnings = flags(ctx)
        if as_json:
            out_console.print_json(json.dumps({
                "sequence": sequence.name,
                "tasks": [{"stage": s, "task": t, "cached": c, "stale": sl, "missing": m} for s, t, c, sl, m in rows],
                "blocked": ctx.blocked,
                "flags": warnings,
            }))
            return
        table = Table(title=f"{sequence.name} — store {st.url}")
        for col in ("stage", "task", "cached", "stale", "missing"):
            table.add_column(col, justify="right" if col in ("cached", "stale", "missing") else "left")
        for s, t, c, sl, m in rows:
            table.add_row(s, t, str(c), f"[yellow]{sl}[/]" if sl else "0", f"[red]{m}[/]" if m else "0")
        out_console.print(table)
        for s, why in ctx.blocked.items():
            out_console.print(f"[dim]{s}: more nodes follow once the listed ones run ({why})[/]")
        for w in warnings:
            out_console.print(f"[yellow]{w}[/]", highlight=False)
        stale = [x.id for x in statuses if x.state == "stale"][:1]
        if stale:
            out_console.print(f"[dim]why stale: reclothe status {sequence.name} --explain {stale[0]}[/]")

    _guard(go)


@app.command()
def show(
    key: Annotated[str, typer.Argument(help="a recipe key or content digest, or a unique prefix of one (6+ hex)")],
    store: StoreOpt = DEFAULT_STORE,
    depth: Annotated[int, typer.Option("--depth", min=0, help="levels of lineage to print")] = 3,
) -> None:
    """Print an artifact's manifest and lineage: task, params, inputs and where they came from.

    Example: [bold]reclothe show 3fa2c1[/]
    """

    def go() -> None:
        st = _store(store, write=False)
        if len(key) < 6:
            _fail(f"give at least 6 hex characters of a key or digest, got {key!r}", 2)
        try:
            found = st.find(key)
        except ValueError as exc:
            _fail(str(exc), 2)
        if not found:
            _fail(f"nothing in {st.url} starts with {key}", 1)
        if len(found) > 1:
            _fail(f"{key} is ambiguous: {', '.join(k[:16] for _, k in found[:8])}", 2)
        kind, full = found[0]
        keys = [full] if kind == "key" else st.producers(full)
        if kind == "digest":
            art = st.read(full)
            out_console.print(f"[bold]content {full}[/]")
            for name, a in art.arrays.items():
                out_console.print(f"  array {name}: shape {tuple(a.shape)} {a.dtype}")
            if not keys:
                out_console.print("  no recipe in this store produced it")
        for k in keys:
            _print_lineage(st, k, depth, 0)

    _guard(go)


def _print_lineage(st: Store, key: str, depth: int, level: int) -> None:
    m = st.manifest(key)
    pad = "  " * level
    if m is None:
        out_console.print(f"{pad}key {key[:16]}: not in this store")
        return
    out_console.print(f"{pad}[bold]{m.node}[/] key {key}", highlight=False)
    out_console.print(f"{pad}  task {m.recipe.task} v{m.recipe.version}  ({m.wall_s:.3f} s on {m.host}, {m.created})", highlight=False)
    if m.recipe.params:
        out_console.print(f"{pad}  params {json.dumps(m.recipe.params)[:300]}", highlight=False)
    for name, path in m.files.items():
        out_console.print(f"{pad}  file {name}: {path} ({m.recipe.files.get(name, '')[:12]})", highlight=False)
    if m.recipe.edits:
        out_console.print(f"{pad}  edits {json.dumps(m.recipe.edits)[:300]}", highlight=False)
    if m.recipe.libraries:
        out_console.print(f"{pad}  libraries {m.recipe.libraries}", highlight=False)
    for name, o in m.outputs.items():
        arrays = ", ".join(f"{a}{list(i.shape)} {i.dtype}" for a, i in o.arrays.items())
        out_console.print(f"{pad}  -> {name}: {o.digest[:16]}  {arrays}", highlight=False)
    for name, lin in m.inputs.items():
        out_console.print(f"{pad}  <- {name}: {lin.node}:{lin.output} {lin.digest[:16]}", highlight=False)
        if level + 1 < depth and lin.key:
            _print_lineage(st, lin.key, depth, level + 2)


@app.command()
def gc(
    store: StoreOpt = DEFAULT_STORE,
    prune: Annotated[bool, typer.Option("--prune", help="also drop results no sequence's latest run uses")] = False,
    grace: Annotated[float, typer.Option("--grace", min=0, help="keep anything younger than this many seconds")] = 3600.0,
    dry_run: Annotated[bool, typer.Option("--dry-run", help="report, delete nothing")] = False,
) -> None:
    """Delete store content that no result refers to (and, with --prune, results of old runs).

    Example: [bold]reclothe gc --prune --dry-run[/]
    """

    def go() -> None:
        st = _store(store, write=not dry_run)
        rep = st.gc(prune_refs=prune, grace_s=grace, dry_run=dry_run)
        verb = "would free" if dry_run else "freed"
        out_console.print(
            f"{verb} {rep.bytes_freed / 2**20:.1f} MiB: {rep.contents_removed} contents, {rep.refs_removed} refs, "
            f"{rep.tmp_removed} temporary writes; kept {rep.kept_refs} refs, {rep.kept_contents} contents"
        )

    _guard(go)


@app.command(name="eval")
def eval_(
    seq: Annotated[str | None, typer.Argument(help="sequence name")] = None,
    video: VideoOpt = None,
    stage: StageOpt = None,
    as_json: Annotated[bool, typer.Option("--json", help="print one flat JSON object of numbers")] = False,
    store: StoreOpt = DEFAULT_STORE,
    scheduler: SchedOpt = "processes",
    workers: WorkersOpt = None,
    sequences: SeqDirOpt = None,
) -> None:
    """Score a stage (or all) against ground truth; computes what is missing first.

    Example: [bold]reclothe eval yoga --stage segment --json[/]
    """

    def go() -> None:
        from flows.pipeline import evaluate

        _check_stage(stage)
        sequence = _sequence(seq, video, sequences)
        st = _store(store, write=True)
        progress = None if as_json else RichProgress(err, label=sequence.name)
        # with --json, stdout carries the JSON alone: what libraries print meanwhile (warp announces itself on
        # first use), here or in the worker processes, goes to stderr
        with _stdout_to_stderr() if as_json else contextlib.nullcontext():
            with _runner(st, scheduler, workers, as_json) as runner:
                try:
                    metrics = evaluate(sequence, st, runner, stage=stage, progress=progress)
                finally:
                    if progress is not None:
                        progress.close()
        if as_json:
            sys.stdout.write(json.dumps(metrics, sort_keys=True) + "\n")
        else:
            table = Table(title=f"{sequence.name}: {stage or 'all stages'}")
            table.add_column("metric")
            table.add_column("value", justify="right")
            for k, v in metrics.items():
                table.add_row(k, f"{v:.6g}" if isinstance(v, float) else str(v))
            out_console.print(table)

    _guard(go)


@app.command(name="sequences")
def list_sequences(sequences: SeqDirOpt = None) -> None:
    """List the sequence specs in sequences/ (or --sequences DIR).

    Example: [bold]reclothe sequences[/]
    """
    d = seqs.sequences_dir(sequences)
    names = seqs.known(d)
    if not names:
        out_console.print(f"no sequence specs in {d}")
    for n in names:
        try:
            s = seqs.load(n, d)
            out_console.print(f"{n}\t{s.spec.source.kind}\t{s.spec.description}", highlight=False)
        except ReclotheError as exc:
            out_console.print(f"{n}\t[red]invalid[/]: {str(exc).splitlines()[0]}")


@app.command()
def garments() -> None:
    """List the built-in garments (name a built-in, or a mesh file, as `cloth: {garment: ...}` in a sequence spec).

    Example: [bold]reclothe garments[/]
    """
    from schemas.garment import BUILTIN_GARMENTS, Material

    for name, what in BUILTIN_GARMENTS.items():
        out_console.print(f"{name}\t{what}", highlight=False)
    m = Material()
    out_console.print(f"default material: {m.density} kg/m^2, stretch {m.stretch_stiffness:g} N/m, bend {m.bend_stiffness:g}, "
                      f"friction {m.friction}, colour {m.color}; any mesh file trimesh reads (OBJ, PLY, glTF) in the "
                      "body's rest pose also works: `cloth: {garment: {source: coat.obj}}`", highlight=False)


@app.command()
def stages() -> None:
    """List the pipeline's stages in order.

    Example: [bold]reclothe stages[/]
    """
    for s in STAGES:
        out_console.print(f"{s.name}\t{s.description}")


def main() -> None:
    logging.basicConfig(level=os.environ.get("RECLOTHE_LOG", "WARNING").upper(), format="%(levelname)s %(name)s: %(message)s")
    app()


if __name__ == "__main__":
    main()
