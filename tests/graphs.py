"""Toy graphs shared by the engine tests (also run in subprocesses and on dask workers)."""

from __future__ import annotations

from flows.graph import Graph, Node, Out, chain_order
from schemas.edits import Edits
from schemas.params import NoParams
from tests import toytasks as t


def fan_graph(frames: int = 4, value: float = 1.0, k: float = 1.0, sleep_s: float = 0.0) -> Graph:
    """Per frame: source -> add -> sign; plus one aggregation over all `add` outputs."""
    g = Graph()
    for f in range(frames):
        g.add(Node(f"toy/source/{f}", t.source, "toy", params=t.SourceParams(frame=f, value=value, sleep_s=sleep_s), frame=f))
        g.add(Node(f"toy/add/{f}", t.add, "toy", params=t.AddParams(k=k, sleep_s=sleep_s), inputs={"x": Out(f"toy/source/{f}")}, frame=f))
        g.add(Node(f"toy/sign/{f}", t.sign, "toy", inputs={"x": Out(f"toy/add/{f}")}, frame=f))
    g.add(Node("toy/total", t.total, "toy", inputs={"xs": [Out(f"toy/add/{f}") for f in range(frames)]}))
    return g


def chain_graph(frames: int, edits: Edits, decay: float = 0.5) -> Graph:
    """A sequential chain over frames, restarted at every pose keyframe."""
    g = Graph()
    for f in range(frames):
        g.add(Node(f"toy/source/{f}", t.source, "toy", params=t.SourceParams(frame=f, size=2), frame=f))
    keys = edits.keyframes("pose_keyframes") or [0]
    params = t.StepParams(decay=decay)
    for chain in chain_order(list(range(frames)), keys):
        k = chain[0]
        if f"toy/state/{k}" not in g.nodes:
            g.add(Node(f"toy/state/{k}", t.chain_start, "toy", params=params, inputs={"x": Out(f"toy/source/{k}")},
                       edits={"keyframe": edits.at("pose_keyframes", k)}, frame=k))
        prev = k
        for f in chain[1:]:
            g.add(Node(f"toy/state/{f}", t.chain_step, "toy", params=params,
                       inputs={"x": Out(f"toy/source/{f}"), "prev": Out(f"toy/state/{prev}")}, frame=f))
            prev = f
    return g


def sign_only(value: float) -> Graph:
    g = Graph()
    g.add(Node("toy/source/0", t.source, "toy", params=t.SourceParams(value=value)))
    g.add(Node("toy/add/0", t.add, "toy", inputs={"x": Out("toy/source/0")}))
    g.add(Node("toy/sign/0", t.sign, "toy", params=NoParams(), inputs={"x": Out("toy/add/0")}))
    g.add(Node("toy/total", t.total, "toy", inputs={"xs": [Out("toy/sign/0")]}))
    return g
