"""`reclothe status`: what is cached, stale or missing, from keys alone; and why a node is stale."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from typing import Any

from flows.graph import Node
from flows.pipeline import build
from flows.registry import upto
from flows.run import Runner
from flows.sequences import Sequence
from flows.stages import Context
from store import Store


@dataclass
class NodeStatus:
    id: str
    stage: str
    group: str
    state: str  # "cached" | "stale" | "missing"
    key: str | None


def plan(seq: Sequence, store: Store, stage: str | None = None) -> tuple[Context, list[NodeStatus]]:
    """Key every node whose inputs are cached; nothing is computed."""
    runner = Runner(store, scheduler="sync")
    ctx = Context(seq=seq, store=store, runner=runner, mode="plan")
    build(ctx, upto(stage))
    index = store.read_index(seq.index_id).get("nodes", {})
    out: list[NodeStatus] = []
    for node in ctx.graph:
        key = None
        if node.id in ctx.result.digests:
            key = ctx.result.keys.get(node.id)
            out.append(NodeStatus(node.id, node.stage, node.group, "cached", key))
            continue
        if all(d.node in ctx.result.digests for d in node.deps()):
            key = runner.key_of(node, ctx.result.digests)
            ref = store.lookup(key)
            if ref is not None:
                ctx.result.keys[node.id] = key
                ctx.result.digests[node.id] = ref.outputs
                out.append(NodeStatus(node.id, node.stage, node.group, "cached", key))
                continue
        state = "stale" if node.id in index else "missing"
        out.append(NodeStatus(node.id, node.stage, node.group, state, key))
    return ctx, out


def summarise(statuses: list[NodeStatus]) -> list[tuple[str, str, int, int, int]]:
    """(stage, task, cached, stale, missing) rows in graph order."""
    counts: dict[tuple[str, str], Counter[str]] = {}
    for s in statuses:
        counts.setdefault((s.stage, s.group), Counter())[s.state] += 1
    return [(st, g, c["cached"], c["stale"], c["missing"]) for (st, g), c in counts.items()]


def _diff_dict(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    lines = []
    for k in sorted(set(old) | set(new)):
        if k not in old:
            lines.append(f"{k}: added {new[k]!r}")
        elif k not in new:
            lines.append(f"{k}: removed (was {old[k]!r})")
        elif old[k] != new[k]:
            lines.append(f"{k}: {old[k]!r} -> {new[k]!r}")
    return lines


def _short(v: Any, limit: int = 160) -> str:
    text = v if isinstance(v, str) else repr(v)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def explain(seq: Sequence, store: Store, node_id: str, stage: str | None = None) -> list[str]:
    """Why `node_id` is not cached: which params, code, input, file, edit or library changed."""
    ctx, statuses = plan(seq, store, stage)
    by_id = {s.id: s for s in statuses}
    index = store.read_index(seq.index_id).get("nodes", {})
    if node_id not in by_id and node_id in index and ctx.blocked:
        lines = [f"{node_id}: stale - its stage builds it only after these nodes run ({'; '.join(ctx.blocked.values())}):"]
        for s in statuses:
            if s.state != "cached" and s.stage in ctx.blocked:
                lines += _explain(ctx, by_id, index, s.id, depth=1)
        return lines
    if node_id not in by_id:
        near = [s.id for s in statuses if node_id in s.id][:10]
        hint = f"; did you mean one of {near}" if near else ""
        raise KeyError(f"no node {node_id!r} in the graph of {seq.name!r}{hint} (see `reclothe status {seq.name}`)")
    return _explain(ctx, by_id, index, node_id, depth=0)


def _explain(ctx: Context, by_id: dict[str, NodeStatus], index: dict[str, Any], nid: str, depth: int) -> list[str]:
    st = by_id[nid]
    node: Node = ctx.graph[nid]
    pad = "  " * depth
    if st.state == "cached":
        return [f"{pad}{nid}: cached (key {st.key[:12] if st.key else '?'})"]
    rec = index.get(nid)
    if rec is None:
        return [f"{pad}{nid}: missing - never computed for this sequence"]
    if st.key is None:
        lines = [f"{pad}{nid}: stale - an input is not cached yet, so its key cannot be known:"]
        for d in sorted({d.node for d in node.deps() if d.node not in ctx.result.digests}):
            lines += _explain(ctx, by_id, index, d, depth + 1)
        lines.append(f"{pad}  (if those recompute to identical bytes, {nid} stays cached: early cutoff)")
        return lines
    if st.key == rec["key"]:
        return [f"{pad}{nid}: stale - same key as before ({st.key[:12]}) but its result is gone from the store (gc?)"]
    old, new = rec["recipe"], ctx.runner.recipes[nid].model_dump(mode="json")
    lines = [f"{pad}{nid}: stale - key {rec['key'][:12]} -> {st.key[:12]} because:"]
    if old["task"] != new["task"]:
        lines.append(f"{pad}  task: {old['task']} -> {new['task']}")
    if old["version"] != new["version"]:
        lines.append(f"{pad}  task version: {old['version']} -> {new['version']}")
    if old["code"] != new["code"]:
        changed = _diff_dict(old["code"], new["code"])
        mods = [c.split(":")[0] for c in changed]
        lines.append(f"{pad}  task code changed in: {', '.join(mods)}")
    if old["params_type"] != new["params_type"] or old["params"] != new["params"]:
        for c in _diff_dict(old["params"], new["params"]):
            lines.append(f"{pad}  params.{_short(c)}")
    for name in sorted(set(old["inputs"]) | set(new["inputs"])):
        if old["inputs"].get(name) != new["inputs"].get(name):
            ups = rec.get("upstream", {}).get(name) or [r.node for r in _as_list(node.inputs.get(name))]
            lines.append(f"{pad}  input {name!r} (from {', '.join(ups[:3])}{'...' if len(ups) > 3 else ''}) has new content")
    for name in sorted(set(old["files"]) | set(new["files"])):
        if old["files"].get(name) != new["files"].get(name):
            where = node.files[name].path if name in node.files else "?"
            lines.append(f"{pad}  file {name!r} ({where}) has new content")
    for name in sorted(set(old["edits"]) | set(new["edits"])):
        if old["edits"].get(name) != new["edits"].get(name):
            lines.append(f"{pad}  edit {name!r}: {_short(old['edits'].get(name))} -> {_short(new['edits'].get(name))}")
    for c in _diff_dict(old["libraries"], new["libraries"]):
        lines.append(f"{pad}  library {c}")
    if old["resources"] != new["resources"]:
        lines.append(f"{pad}  resource(s) changed: {', '.join(sorted(k for k in set(old['resources']) | set(new['resources']) if old['resources'].get(k) != new['resources'].get(k)))}")
    return lines


def _as_list(v: Any) -> list[Any]:
    if v is None:
        return []
    return v if isinstance(v, list) else [v]
