"""Recipe keys, invalidation, early cutoff, chains, failures: the engine's promises."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from flows.codec import decode, encode
from flows.graph import Graph, GraphError, Node, Out, chain_order
from flows.run import NodeFailed, Runner
from schemas.edits import Edits, PoseKeyframe
from tests import toytasks as t
from tests.conftest import ROOT, worker_env
from tests.graphs import chain_graph, fan_graph, sign_only


def value(store, res, node, output="out"):
    return decode(store.read(res.digests[node][output]))


def test_first_run_computes_everything_second_is_all_hits(store, runner):
    g = fan_graph(3)
    first = runner.run(g)
    assert first.computed == len(g) and first.hits == 0
    second = Runner(store, scheduler="sync").run(fan_graph(3))
    assert second.hits == len(g) and second.computed == 0
    assert second.keys == first.keys and second.digests == first.digests
    np.testing.assert_array_equal(value(store, first, "toy/add/1"), t.source(t.SourceParams(frame=1)) + 1)


def test_keys_are_stable_across_processes(store, runner):
    res = runner.run(fan_graph(2))
    script = (
        "import json; from flows.run import Runner; from store import Store; from tests.graphs import fan_graph;"
        f"r = Runner(Store({str(store.url)!r}), scheduler='sync');"
        "g = fan_graph(2); print(json.dumps({n.id: r.key_of(n, {k: v for k, v in res.digests.items()}) for n in g}))"
    )
    digests = json.dumps(res.digests)
    outs = []
    for _ in range(2):
        p = subprocess.run([sys.executable, "-c", f"import json; res = type('R', (), {{'digests': json.loads({digests!r})}}); " + script],
                           cwd=ROOT, env=worker_env(), capture_output=True, text=True, check=True)
        outs.append(json.loads(p.stdout))
    assert outs[0] == outs[1] == res.keys


def test_params_invalidate_the_node_and_what_reads_it(store, runner):
    runner.run(fan_graph(2, k=1.0))
    res = runner.run(fan_graph(2, k=10.0))
    assert res.hits == 2  # the sources did not change
    assert set(res.ran) == {"toy/add/0", "toy/add/1", "toy/sign/0", "toy/sign/1", "toy/total"}


def test_input_content_invalidates_dependents(store, runner):
    runner.run(fan_graph(2, value=1.0))
    res = runner.run(fan_graph(2, value=3.0))
    assert {"toy/source/0", "toy/add/0", "toy/total"} <= set(res.ran)


def test_early_cutoff_identical_bytes_stop_invalidation(store, runner):
    runner.run(sign_only(1.0))
    res = runner.run(sign_only(5.0))
    assert res.ran == ["toy/source/0", "toy/add/0", "toy/sign/0"]  # the sign is identical: total stays cached
    assert res.hits == 1


def test_edits_invalidate_only_the_nodes_that_read_them(store, runner):
    e0 = Edits(pose_keyframes=[PoseKeyframe(frame=0, root_translation=(0, 0, 0)), PoseKeyframe(frame=5, root_translation=(1, 0, 0))])
    first = runner.run(chain_graph(10, e0))
    assert first.computed == 20
    # change the keyframe at frame 5: frames 5..9 recompute, frames 0..4 do not
    e1 = Edits(pose_keyframes=[PoseKeyframe(frame=0, root_translation=(0, 0, 0)), PoseKeyframe(frame=5, root_translation=(2, 0, 0))])
    res = runner.run(chain_graph(10, e1))
    assert sorted(res.ran) == sorted(f"toy/state/{f}" for f in range(5, 10))
    # an edit no node reads (a mask keyframe) changes nothing
    e2 = Edits.model_validate({**e1.model_dump(), "fit_keyframes": [{"frame": 3}]})
    assert runner.run(chain_graph(10, e2)).ran == []


def test_adding_a_keyframe_restarts_the_chain_there(store, runner):
    e0 = Edits(pose_keyframes=[PoseKeyframe(frame=0, root_translation=(0, 0, 0))])
    runner.run(chain_graph(8, e0))
    e1 = e0.with_edit("pose_keyframes", PoseKeyframe(frame=4, root_translation=(0, 0, 0)))
    res = runner.run(chain_graph(8, e1))
    assert sorted(res.ran) == sorted(f"toy/state/{f}" for f in range(4, 8))
    # the restarted chain is independent: frame 4 no longer depends on frame 3
    assert "toy/state/3" not in {d.node for d in chain_graph(8, e1)["toy/state/4"].deps()}


def test_a_run_until_a_node_returns_early_and_the_next_run_takes_over_what_is_in_flight(store, tmp_path):
    from flows.run import RunResult
    from store import Store

    g = chain_graph(6, Edits())
    runner = Runner(store, scheduler="sync")
    res = RunResult()
    runner.run(g, known=res, until="toy/source/5")
    assert "toy/source/5" in res.digests and "toy/state/5" not in res.digests  # the chain is still going
    g.add(Node("toy/add/5", t.add, "toy", params=t.AddParams(k=1.0), inputs={"x": Out("toy/source/5")}, frame=5))
    runner.run(g, known=res)
    assert set(res.digests) == set(g.nodes) and res.computed == len(g) and sorted(res.ran) == sorted(g.nodes)  # each once
    fresh = Runner(Store(tmp_path / "other"), scheduler="sync").run(g)
    assert fresh.digests == res.digests
    # a graph given up on while its nodes were in flight: the next graph's nodes of the same names are its own
    half = RunResult()
    runner.run(chain_graph(6, Edits(), decay=0.25), known=half, until="toy/source/5")
    other = runner.run(chain_graph(6, Edits(), decay=0.75))
    assert other.digests == Runner(Store(tmp_path / "third"), scheduler="sync").run(chain_graph(6, Edits(), decay=0.75)).digests


def test_a_run_until_a_node_submits_it_and_what_it_needs_first(store):
    """The node a stage waits for outranks the long chains beside it (at its own critical-path
    priority, a leaf, it would run after them)."""
    g = chain_graph(6, Edits())
    g.add(Node("toy/add/5", t.add, "toy", params=t.AddParams(k=1.0), inputs={"x": Out("toy/source/5")}, frame=5))
    runner = Runner(store, scheduler="sync")
    ex = runner.executor()
    seen: dict[str, int] = {}
    submit = ex.submit

    def recording(node_id, payload, priority, near=None):
        seen[node_id] = priority
        submit(node_id, payload, priority, near)

    ex.submit = recording
    res = runner.run(g, until="toy/add/5")
    first = {"toy/source/5", "toy/add/5"}
    assert first <= set(seen) and min(seen[n] for n in first) > max((p for n, p in seen.items() if n not in first), default=0)
    runner.run(g, known=res)  # the rest, as the next call takes them
    order = list(seen)
    assert set(order) == set(g.nodes) and order[:2] == ["toy/source/5", "toy/add/5"]
    assert order.index("toy/source/0") < order.index("toy/source/4")  # otherwise the critical path leads


def test_chain_order():
    assert chain_order([0, 1, 2, 3, 4, 5], [2, 4]) == [[2, 1, 0], [2, 3], [4, 5]]
    assert chain_order([0, 1, 2], []) == [[0, 1, 2]]
    assert chain_order([3, 4, 5], [0, 4]) == [[4, 3], [4, 5]]
    assert chain_order([], [1]) == []


def test_version_and_output_names_are_part_of_the_key(store, runner, monkeypatch):
    g = fan_graph(1)
    k1 = runner.key_of(g["toy/source/0"], {})
    monkeypatch.setattr(t.source, "__reclothe_version__", 2)
    assert runner.key_of(g["toy/source/0"], {}) != k1


def test_multi_output_nodes(store, runner):
    g = fan_graph(1)
    g.add(Node("toy/pair", t.pair, "toy", inputs={"x": Out("toy/source/0")}, outputs=("lo", "hi")))
    g.add(Node("toy/hi+1", t.add, "toy", inputs={"x": Out("toy/pair", "hi")}))
    res = runner.run(g)
    assert value(store, res, "toy/pair", "lo").item() == 0.0
    assert value(store, res, "toy/hi+1").item() == 64.0


def test_failure_names_the_node_and_keeps_completed_work(store, runner):
    g = fan_graph(2)
    g.add(Node("toy/fails", t.fails, "toy", inputs={"x": Out("toy/add/0")}))
    with pytest.raises(NodeFailed, match="toy/fails.*expected nothing, got shape"):
        runner.run(g)
    committed = {store.manifest(k).node for k in store.iter_keys()}
    assert "toy/add/0" in committed and "toy/fails" not in committed
    res = Runner(store, scheduler="sync").run(fan_graph(2))
    assert not set(res.ran) & committed  # what completed before the failure is kept
    assert res.hits + res.computed == len(fan_graph(2))


def test_graph_rejects_unknown_inputs_and_duplicates():
    g = Graph()
    g.add(Node("a", t.source, "toy", params=t.SourceParams()))
    with pytest.raises(GraphError, match="already in the graph"):
        g.add(Node("a", t.source, "toy", params=t.SourceParams()))
    with pytest.raises(GraphError, match="not in the graph"):
        g.add(Node("b", t.add, "toy", inputs={"x": Out("zzz")}))
    with pytest.raises(GraphError, match="output 'nope'"):
        g.add(Node("b", t.add, "toy", inputs={"x": Out("a", "nope")}))


def test_codec_round_trips_task_values():
    from tasks.camera import Camera

    cam = Camera(K=np.eye(3)[None], R=np.eye(3)[None], t=np.zeros((1, 3)), width=4, height=3)
    back = decode(encode(cam), Camera)
    assert isinstance(back, Camera) and back.width == 4
    np.testing.assert_array_equal(back.K, cam.K)
    kf = PoseKeyframe(frame=3, preset="a_pose")
    assert decode(encode(kf), PoseKeyframe) == kf
    assert decode(encode({"a": np.ones(2), "n": 3})) ["n"] == 3
    assert decode(encode([1, 2.5]), list[float]) == [1, 2.5]
    with pytest.raises(TypeError, match="cannot store"):
        encode({"x": object()})


def _allocator_env() -> tuple[str | None, str | None]:
    return os.environ.get("MALLOC_TRIM_THRESHOLD_"), os.environ.get("OMP_NUM_THREADS")


def test_local_processes_match_sync(tmp_path):
    """The default embedded scheduler (local worker processes) stores the same bytes as sync."""
    from store import Store

    a, b = Store(tmp_path / "a"), Store(tmp_path / "b")
    with Runner(a, scheduler="sync") as r:
        ra = r.run(fan_graph(3))
    with Runner(b, scheduler="processes", workers=2) as r:
        rb = r.run(fan_graph(3))
        # the workers keep glibc's adaptive allocator (dask's MALLOC_TRIM_THRESHOLD_ made
        # numpy-heavy nodes ~1.5x slower) and a share of the cores for their native threads
        env = r.executor().client.run(_allocator_env)
    assert ra.digests == rb.digests and ra.keys == rb.keys
    assert rb.computed == len(fan_graph(3))
    assert len(env) == 2 and all(v == (None, str(max(1, (os.cpu_count() or 1) // 2))) for v in env.values()), env


def test_a_failure_on_local_workers_stops_the_run_and_names_the_node(tmp_path):
    from store import Store

    st = Store(tmp_path / "s")
    g = fan_graph(2)
    g.add(Node("toy/fails", t.fails, "toy", inputs={"x": Out("toy/add/0")}))
    for f in range(20):  # plenty of slow work that should not all run after the failure
        g.add(Node(f"toy/slow/{f}", t.add, "toy", params=t.AddParams(k=f, sleep_s=0.3), inputs={"x": Out("toy/add/1")}))
    with Runner(st, scheduler="processes", workers=2) as r:
        with pytest.raises(NodeFailed, match="toy/fails"):
            r.run(g)
    done = sum(1 for k in st.iter_keys() if st.manifest(k).node.startswith("toy/slow/"))
    assert done < 20


def test_optional_inputs_decode_to_their_declared_type():
    from dataclasses import dataclass

    from flows.worker import _hint

    @dataclass(frozen=True)
    class Thing:
        a: np.ndarray

    def fn(x: Thing | None = None, y: list[Thing] | None = None, z: np.ndarray | None = None, w: int = 0) -> None: ...

    import typing

    hints = typing.get_type_hints(fn, localns={"Thing": Thing})
    assert _hint(hints, "x") is Thing and _hint(hints, "y") == list[Thing] and _hint(hints, "w") is int
    art = encode(Thing(np.arange(3)))
    assert isinstance(decode(art, _hint(hints, "x")), Thing)  # not a bare dict of fields


def test_per_frame_values_are_remembered_under_the_digests_they_read(tmp_path):
    """`Context.per_frame`: a frame whose inputs kept their digests is not computed again
    (a report after an edit reads only the changed frames); a changed input is."""
    from flows.graph import Out
    from flows.sequences import Sequence
    from flows.stages import Context
    from schemas.sequence import SequenceSpec, VideoSource
    from store import Store

    store = Store(tmp_path / "store")
    store.check_writable()
    seq = Sequence(SequenceSpec(name="memo", source=VideoSource(path="clip.mp4")), tmp_path, Edits(), tmp_path / "e.yaml")
    calls: list[int] = []

    def square(f: int) -> dict:
        calls.append(f)
        return {"sq": float(f * f), "f": f}

    def run(digests: dict[int, str]) -> dict:
        with Runner(store, scheduler="sync") as r:
            ctx = Context(seq=seq, store=store, runner=r)
            ctx.result.digests.update({f"n/{f}": {"out": d} for f, d in digests.items()})
            return ctx.per_frame("squares", sorted(digests), lambda f: [Out(f"n/{f}")], square)

    first = run({0: "a" * 64, 1: "b" * 64, 2: "c" * 64})
    assert first == {0: {"f": 0, "sq": 0.0}, 1: {"f": 1, "sq": 1.0}, 2: {"f": 2, "sq": 4.0}} and calls == [0, 1, 2]
    assert all(list(v) == ["f", "sq"] for v in first.values())  # keys sorted, as a remembered value comes back
    assert run({0: "a" * 64, 1: "b" * 64, 2: "c" * 64}) == first and calls == [0, 1, 2]  # all remembered
    assert run({0: "a" * 64, 1: "d" * 64, 2: "c" * 64}) == first and calls == [0, 1, 2, 1]  # frame 1's input changed


def test_the_next_link_of_a_chain_takes_the_next_free_worker(store):
    """While every worker is busy, a ready node does not queue on one when a node in flight is
    the last input of a more urgent node (the next link of a chain): that one takes the next
    free worker. Two slots, nodes finishing in the order submitted: a 6-frame chain and 8
    independent nodes that would otherwise all queue ahead of its links."""
    from flows.run import SyncExecutor

    class TwoSlots(SyncExecutor):
        def __init__(self, url: str) -> None:
            super().__init__(url)
            self.events: list[tuple[str, str]] = []

        def slots(self) -> int:
            return 2

        def submit(self, node_id, payload, priority, near=None):
            self.events.append(("submit", node_id))
            super().submit(node_id, payload, priority, near)

        def next_done(self):
            out = super().next_done()
            self.events.append(("done", out[0]))
            return out

    g = chain_graph(6, Edits())
    for i in range(8):
        g.add(Node(f"toy/extra/{i}", t.source, "toy", params=t.SourceParams(frame=100 + i)))
    runner = Runner(store, scheduler="sync")
    runner._executor = ex = TwoSlots(store.url)
    res = runner.run(g)
    assert res.computed == len(g)
    ev = ex.events
    for f in range(5):  # the last link is a leaf, no more urgent than the independent nodes
        nid = f"toy/state/{f}"
        a, b = ev.index(("submit", nid)), ev.index(("done", nid))
        ahead = [n for kind, n in ev[a:b] if kind == "done"]
        assert len(ahead) <= 1, (nid, ahead)  # at most the one other worker's node finished first
    assert all(("done", f"toy/extra/{i}") in ev for i in range(8))  # and the rest still ran


def test_a_node_goes_with_its_input_unless_that_worker_is_busier():
    """DaskExecutor.place: a node goes to the worker that holds its first input while no other
    worker has fewer of the runner's nodes in flight; otherwise to the least loaded (dask sends
    a node restricted to a running worker there however busy it is, which serialised a frame's
    two independent return-pass fits on one of two workers)."""
    from collections import Counter

    from flows.run import DaskExecutor

    ex = DaskExecutor.__new__(DaskExecutor)
    ex._load, pool = Counter(), ["tcp://a", "tcp://b"]
    ex._workers = lambda: pool
    assert ex.place("tcp://b") == "tcp://b"  # both idle: with its input
    ex._load["tcp://b"] += 1
    assert ex.place("tcp://b") == "tcp://a"  # its input's worker is busy, the other idle
    ex._load["tcp://a"] += 1
    assert ex.place("tcp://b") == "tcp://b"  # as busy as each other: with its input again
    assert ex.place(None) == "tcp://a" and ex.place("tcp://gone") == "tcp://a"  # no input held, or its worker left: the least loaded
    pool = []
    assert ex.place("tcp://b") == "tcp://b" and ex.place(None) is None  # no worker known yet: as dask decides
