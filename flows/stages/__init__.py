"""Stage builders: each adds its nodes to the graph and names the outputs later stages read."""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field
from typing import Any, Callable

from flows.codec import decode, decode_fields
from flows.graph import Graph, Node, Out
from flows.run import Runner, RunResult
from flows.sequences import Sequence
from store import Store


@dataclass
class Context:
    """What a stage builder sees.

    `mode` is "run" (augment: `value()` computes what it needs) or "plan" (status: nothing
    runs; `value()` returns None when the node is not cached, and the builder stops there).
    """

    seq: Sequence
    store: Store
    runner: Runner
    mode: str = "run"
    graph: Graph = field(default_factory=Graph)
    result: RunResult = field(default_factory=RunResult)
    outputs: dict[str, Any] = field(default_factory=dict)
    blocked: dict[str, str] = field(default_factory=dict)
    progress: Any = None
    #: under `reclothe eval`: True (every stage) or the name of the stage evaluated; stages
    #: add the nodes only their own evaluation needs (baselines) when it names them
    evaluating: bool | str = False
    #: prepended to every node id this context adds: another sequence's stages built into
    #: the same graph (keys do not depend on ids, so its cached results are found)
    prefix: str = ""

    def evaluates(self, stage: str) -> bool:
        """Whether `reclothe eval` scores `stage` in this run."""
        return self.evaluating is True or self.evaluating == stage

    def add(self, node: Node) -> Node:
        if self.prefix:
            node = dataclasses.replace(node, id=self.prefix + node.id)
        return self.graph.add(node)

    def sub(self, seq: Sequence, prefix: str) -> "Context":
        """A context for `seq` that adds to this graph, under `prefix`, and shares its results."""
        return Context(seq=seq, store=self.store, runner=self.runner, mode=self.mode, graph=self.graph,
                       result=self.result, progress=self.progress, prefix=self.prefix + prefix)

    def value(self, node_id: str, output: str = "out") -> Any:
        """The decoded output of a node the graph needs to know to go on (e.g. a frame count).
        In run mode every node built so far runs with it, not only its ancestors: what does not
        lead to it (a garment's simulation while the composite waits for its keyframes, which
        need the whole pose track) works beside its chain instead of after it, and goes on
        running once the value is known, while the builder adds the nodes that needed it."""
        node = self.graph[node_id]
        if node_id not in self.result.digests:
            if self.mode == "run":
                self.runner.run(self.graph, known=self.result, progress=self.progress, until=node_id)
            elif not self._key_cached(node_id):
                return None
        hint = typing.get_type_hints(node.task).get("return", Any)
        return decode(self.store.read(self.result.digests[node_id][output]), hint)

    def _key_cached(self, node_id: str) -> bool:
        """Plan mode: key `node_id` and its ancestors (those not keyed yet) from the store's
        cache, upstream first; False when one of them is not cached."""
        order: list[str] = []
        seen: set[str] = set()
        stack = [(node_id, False)]
        while stack:  # iterative post-order: simulation chains are hundreds of nodes deep
            nid, done = stack.pop()
            if done:
                order.append(nid)
                continue
            if nid in seen or nid in self.result.digests:
                continue
            seen.add(nid)
            stack.append((nid, True))
            stack.extend((d.node, False) for d in self.graph[nid].deps() if d.node not in self.result.digests)
        for nid in order:
            key = self.runner.key_of(self.graph[nid], self.result.digests)
            ref = self.store.lookup(key)
            if ref is None:
                return False
            self.result.keys[nid] = key
            self.result.digests[nid] = ref.outputs
        return True

    def per_frame(self, name: str, frames: list[int], refs: Callable[[int], list[Out]],
                  compute: Callable[[int], Any]) -> dict[int, Any]:
        """`{f: compute(f)}` for every frame, each value remembered in the store under the code of
        `compute`'s module (and what it imports) and the digests of the results `refs(f)` names:
        what the report reads per frame (a stage's metrics read a few 1080p masks for each) is
        read again after an edit only for the frames the edit changed. Values must be JSON
        (numbers, strings, lists, dicts; they come back with their keys sorted, computed or
        remembered alike); a changed `compute` module recomputes every frame."""
        import json

        from flows.codehash import code_digest, module_closure
        from store.hashing import hash_struct

        memo_id = hash_struct("frame-memo", self.seq.index_id, name)
        code = code_digest(module_closure(compute.__module__))
        old = self.store.read_index(memo_id)
        had: dict[str, Any] = old.get("values", {}) if old.get("code") == code else {}
        keep: dict[str, Any] = {}
        out: dict[int, Any] = {}
        for f in frames:
            k = hash_struct("frame-memo", name, int(f), [self.result.digests[r.node][r.output] for r in refs(f)])
            v = had.get(k)
            if v is None:
                v = json.loads(json.dumps(compute(f), sort_keys=True))  # as the memo gives it back: keys sorted
            keep[k] = out[f] = v
        if keep != had:
            self.store.write_index(memo_id, {"sequence": self.seq.name, "memo": name, "code": code, "values": keep})
        return out

    def wall_s(self, refs: list[Out]) -> list[float]:
        """Seconds each node took when it was computed (0 where its manifest is unknown)."""
        out = []
        for r in refs:
            key = self.result.keys.get(r.node)
            m = self.store.manifest(key) if key else None
            out.append(m.wall_s if m is not None else 0.0)
        return out

    def read(self, ref: Out, target: Any = Any) -> Any:
        return decode(self.store.read(self.result.digests[ref.node][ref.output]), target)

    def fields(self, ref: Out) -> dict[str, Any]:
        """The JSON fields (scores, counts, flags) of a dataclass or dict output, without
        reading its arrays."""
        return decode_fields(self.store.read_attrs(self.result.digests[ref.node][ref.output]))
