"""The node graph a stage builds: tasks, their params, inputs, files, edits and resources.

Nodes are added in dependency order. A node's recipe key is computed later by the runner,
once its inputs' content digests are known.
"""

from __future__ import annotations

import typing
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

from schemas.params import NoParams, TaskParams


@dataclass(frozen=True)
class Out:
    """One named output of a node (most nodes have the single output "out")."""

    node: str
    output: str = "out"


@dataclass(frozen=True)
class FileInput:
    """A file a node reads: hashed by content, passed to the task as its path."""

    path: str
    digest: str


@dataclass(frozen=True)
class Resource:
    """A heavy object (a body model, a simulator) built once per worker process.

    `factory(config)` builds it; the factory's qualified name, code, config and the listed
    packages' versions are the resource's identity and so part of every key that uses it.
    """

    factory: Callable[[Any], Any]
    config: TaskParams = NoParams()
    packages: tuple[str, ...] = ()


@dataclass
class Node:
    id: str
    task: Callable[..., Any]
    stage: str
    params: TaskParams | None = None
    inputs: dict[str, Out | list[Out]] = field(default_factory=dict)
    files: dict[str, FileInput] = field(default_factory=dict)
    edits: dict[str, Any] = field(default_factory=dict)
    resources: dict[str, Resource] = field(default_factory=dict)
    outputs: tuple[str, ...] = ("out",)
    frame: int | None = None
    label: str | None = None

    @property
    def group(self) -> str:
        """The task label `status` counts under (e.g. "decode_video_frames")."""
        return self.label or self.task.__name__

    def deps(self) -> Iterator[Out]:
        for v in self.inputs.values():
            yield from (v if isinstance(v, list) else [v])


class GraphError(ValueError):
    pass


def _params_type(node: Node) -> type[TaskParams]:
    try:
        hint = typing.get_type_hints(node.task).get("params")
    except Exception as exc:  # unresolvable annotations are the task author's bug
        raise GraphError(f"node {node.id!r}: cannot read the type hints of {node.task!r}: {exc}") from None
    if not (isinstance(hint, type) and issubclass(hint, TaskParams)):
        raise GraphError(
            f"node {node.id!r}: task {node.task.__name__} must take `params: <a TaskParams subclass>`, got {hint!r}"
        )
    return hint


class Graph:
    def __init__(self) -> None:
        self.nodes: dict[str, Node] = {}

    def add(self, node: Node) -> Node:
        if node.id in self.nodes:
            raise GraphError(f"node id {node.id!r} is already in the graph")
        if not node.outputs or len(set(node.outputs)) != len(node.outputs):
            raise GraphError(f"node {node.id!r}: outputs must be distinct names, got {node.outputs}")
        wanted = _params_type(node)
        if node.params is None:
            node.params = wanted()
        if not isinstance(node.params, wanted):
            raise GraphError(
                f"node {node.id!r}: {node.task.__name__} takes params of type {wanted.__name__}, "
                f"got {type(node.params).__name__}"
            )
        clash = set(node.inputs) & set(node.files) | set(node.inputs) & set(node.edits) | set(node.files) & set(node.edits)
        if clash:
            raise GraphError(f"node {node.id!r}: argument(s) {sorted(clash)} given twice")
        for dep in node.deps():
            up = self.nodes.get(dep.node)
            if up is None:
                raise GraphError(f"node {node.id!r} reads {dep.node!r}, which is not in the graph (add it first)")
            if dep.output not in up.outputs:
                raise GraphError(f"node {node.id!r} reads output {dep.output!r} of {dep.node!r}, which has {up.outputs}")
        self.nodes[node.id] = node
        return node

    def __len__(self) -> int:
        return len(self.nodes)

    def __iter__(self) -> Iterator[Node]:
        return iter(self.nodes.values())

    def __getitem__(self, node_id: str) -> Node:
        return self.nodes[node_id]

    def upstream(self, targets: Iterable[str]) -> list[str]:
        """`targets` and everything they depend on, in graph (dependency) order."""
        need: set[str] = set()
        todo = list(targets)
        while todo:
            nid = todo.pop()
            if nid in need:
                continue
            if nid not in self.nodes:
                raise GraphError(f"unknown node {nid!r}")
            need.add(nid)
            todo.extend(d.node for d in self.nodes[nid].deps())
        return [nid for nid in self.nodes if nid in need]


def chain_order(frames: list[int], keyframes: Iterable[int]) -> list[list[int]]:
    """Split `frames` into independent sequential chains restarted at every keyframe.

    Each chain starts at a keyframe and runs forward until the next one; frames before the
    first keyframe run backward from it. Without keyframes the whole sequence is one
    forward chain from its first frame. Keyframes outside `frames` are ignored.

    >>> chain_order([0, 1, 2, 3, 4, 5], [2, 4])
    [[2, 1, 0], [2, 3], [4, 5]]
    """
    frames = sorted(frames)
    keys = sorted(set(keyframes) & set(frames))
    if not frames:
        return []
    if not keys:
        return [frames]
    chains: list[list[int]] = []
    before = [f for f in frames if f < keys[0]]
    if before:
        chains.append([keys[0], *reversed(before)])
    for i, k in enumerate(keys):
        end = keys[i + 1] if i + 1 < len(keys) else None
        chains.append([f for f in frames if f >= k and (end is None or f < end)])
    return chains
