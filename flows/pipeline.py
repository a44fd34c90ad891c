"""The augment flow: build every stage's nodes, run what is missing, record, export."""

from __future__ import annotations

import json
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from flows.registry import Stage, upto
from flows.run import Runner
from flows.sequences import Sequence
from flows.stages import Context
from schemas.errors import ReclotheError
from store import Store


def build(ctx: Context, stages: tuple[Stage, ...]) -> list[Stage]:
    """Run the builders in order and return the stages built. Once the frames are known, a
    stage that cannot go on (it says why in ctx.blocked: an edit it lacks) is skipped and
    later stages that do not need it still build (lighting from a synthetic sequence's true
    body needs no fitted body); otherwise (plan mode: a node must run first) the build stops."""
    built = []
    for stage in stages:
        if not stage.build(ctx):
            if stage.name in ctx.blocked and "ingest" in ctx.outputs:
                continue
            break
        built.append(stage)
    return built


def record(ctx: Context) -> None:
    """Remember the recipe of every keyed node, for `status --explain` and `gc --prune`."""
    index = ctx.store.read_index(ctx.seq.index_id)
    nodes: dict[str, Any] = index.get("nodes", {})
    for nid, key in ctx.result.keys.items():
        node = ctx.graph.nodes.get(nid)
        recipe = ctx.runner.recipes.get(nid)
        if node is None or recipe is None or nid not in ctx.result.digests:
            continue
        nodes[nid] = {
            "key": key,
            "stage": node.stage,
            "recipe": recipe.model_dump(mode="json"),
            "upstream": {name: [r.node for r in (v if isinstance(v, list) else [v])] for name, v in node.inputs.items()},
        }
    ctx.store.write_index(ctx.seq.index_id, {
        "sequence": ctx.seq.name,
        "updated": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "nodes": nodes,
    })


def augment(
    seq: Sequence,
    store: Store,
    runner: Runner,
    *,
    out_dir: Path | None,
    stage: str | None = None,
    progress: Any = None,
    evaluating: bool | str = False,
) -> tuple[Context, dict[str, Any]]:
    """Run the pipeline (up to `stage`) for `seq`; export results to `out_dir`; return a summary."""
    ctx = Context(seq=seq, store=store, runner=runner, mode="run", progress=progress, evaluating=evaluating)
    try:
        stages = build(ctx, upto(stage))
        runner.run(ctx.graph, known=ctx.result, progress=progress)
    finally:
        record(ctx)
    files: list[str] = []
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        for s in stages:
            if s.export is not None:
                files += [str(p) for p in s.export(ctx, out_dir)]
    summary = {
        "sequence": seq.name,
        "stages": [s.name for s in stages],
        "nodes": len(ctx.graph),
        "cache_hits": ctx.result.hits,
        "computed": ctx.result.computed,
        "wall_s": round(ctx.result.wall_s, 3),
        "task_s": round(ctx.result.task_s, 3),
        "store": store.url,
        "outputs": files,
        "stopped": dict(ctx.blocked),
    }
    if out_dir is not None:
        (out_dir / "run.json").write_text(json.dumps(summary, indent=2))
    return ctx, summary


def evaluate(seq: Sequence, store: Store, runner: Runner, *, stage: str | None, progress: Any = None) -> dict[str, float]:
    """Metrics of `stage` (or of every stage, prefixed `stage.`), computing what is missing first."""
    ctx, summary = augment(seq, store, runner, out_dir=None, stage=stage, progress=progress, evaluating=stage or True)
    stages = [s for s in upto(stage) if s.name in summary["stages"]]
    if stage is not None and stage not in summary["stages"]:
        raise ReclotheError(f"stage {stage!r} cannot run for {seq.name!r}: {ctx.blocked.get(stage, 'an earlier stage stopped')}")
    metrics: dict[str, float] = {}
    for s in stages:
        if s.metrics is None or (stage is not None and s.name != stage):
            continue
        got = s.metrics(ctx)
        if got is None:
            if stage is not None:
                raise ReclotheError(f"stage {stage!r} does not apply to sequence {seq.name!r} (is it synthetic?)")
            continue
        for k, v in got.items():
            metrics[k if stage else f"{s.name}.{k}"] = v
    return metrics
