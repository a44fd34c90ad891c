"""The runner: key every node, skip what the store has, submit only the rest to dask.

Keys are computed in graph order as soon as a node's inputs have content digests. A node
whose key is in the store is a cache hit; otherwise it is submitted. When it completes its
outputs' digests are known and its dependents are keyed in turn, so an upstream node that
recomputes to identical bytes leaves its dependents cached (early cutoff).
"""

from __future__ import annotations

import logging
import os
import time
import heapq
import itertools
from collections import Counter, deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any, Protocol

from flows.graph import Graph, Node
from flows.recipe import build_recipe, recipe_key
from flows.worker import execute
from schemas.errors import ReclotheError
from schemas.manifest import Recipe
from store import Store

log = logging.getLogger(__name__)


class Cancelled(Exception):
    """A node dropped because another one failed first."""


class NodeFailed(ReclotheError):
    def __init__(self, node: str, error: BaseException):
        self.node = node
        self.error = error
        super().__init__(f"node {node} failed: {type(error).__name__}: {error}")


@dataclass
class RunResult:
    digests: dict[str, dict[str, str]] = field(default_factory=dict)
    keys: dict[str, str] = field(default_factory=dict)
    hits: int = 0
    computed: int = 0
    total: int = 0
    wall_s: float = 0.0
    task_s: float = 0.0
    exec_s: float = 0.0
    store_reads: int = 0
    failed: dict[str, str] = field(default_factory=dict)
    ran: list[str] = field(default_factory=list)


class Progress(Protocol):
    def start(self, total: int) -> None: ...
    def advance(self, node: Node, hit: bool) -> None: ...
    def stop(self) -> None: ...


class NoProgress:
    def start(self, total: int) -> None:
        pass

    def advance(self, node: Node, hit: bool) -> None:
        pass

    def stop(self) -> None:
        pass


# -- executors ---------------------------------------------------------------------------


class SyncExecutor:
    """Runs nodes in this process, one at a time (`--scheduler sync`: for debugging)."""

    dashboard: str | None = None

    def __init__(self, store_url: str) -> None:
        self.store_url = store_url
        self.queue: deque[tuple[str, dict[str, Any]]] = deque()

    def submit(self, node_id: str, payload: dict[str, Any], priority: int, near: str | None = None) -> None:
        self.queue.append((node_id, payload))

    def pending(self) -> int:
        return len(self.queue)

    def slots(self) -> int:
        return 1

    def cancel(self) -> None:
        self.queue.clear()

    def next_done(self) -> tuple[str, dict[str, Any] | None, BaseException | None]:
        node_id, payload = self.queue.popleft()
        try:
            return node_id, execute(self.store_url, payload), None
        except Exception as exc:  # reported by the runner with the node's id
            return node_id, None, exc

    def close(self) -> None:
        pass


def _execute_here(store_url: str, payload: dict[str, Any]) -> dict[str, Any]:
    """`execute` on a dask worker, reporting which worker holds the outputs in memory."""
    from distributed import get_worker

    out = execute(store_url, payload)
    out["worker"] = get_worker().address
    return out


def _warm_up(threads: int | None = None) -> bool:
    import importlib

    importlib.import_module("flows.worker")  # zarr, numpy, pydantic and the codec come with it
    if threads:
        import cv2

        cv2.setNumThreads(threads)
    return True


def thread_env(threads: int) -> dict[str, str]:
    """Environment that caps a worker process's native thread pools (BLAS, OpenMP, torch; and
    OpenCV through `_warm_up`) at `threads`: local workers split the machine instead of
    oversubscribing it."""
    n = str(threads)
    return {"OMP_NUM_THREADS": n, "OPENBLAS_NUM_THREADS": n, "MKL_NUM_THREADS": n}


class DaskExecutor:
    """Submits nodes as dask.distributed futures to a local or remote cluster."""

    def __init__(self, store_url: str, scheduler: str, workers: int | None) -> None:
        import dask
        from distributed import Client, LocalCluster, as_completed

        self.store_url = store_url
        self._cluster = None
        threads = None
        if not os.environ.get("RECLOTHE_LOG"):
            logging.getLogger("distributed").setLevel(logging.WARNING)
        if scheduler == "processes":
            # Ready nodes go to workers at once instead of queueing on the scheduler: nodes
            # are small and many, and a worker should not sit idle for a round trip.
            n = workers or max(1, min(os.cpu_count() or 1, 8))
            threads = max(1, (os.cpu_count() or 1) // n)
            # dask starts workers with MALLOC_TRIM_THRESHOLD_=65536, which also turns off
            # glibc's adaptive mmap threshold: every large temporary array is then mapped and
            # unmapped afresh, and a garment layer took 0.73 s instead of 0.49 s (a warp or a
            # composite alike). Workers here keep the allocator's defaults.
            pre = {k: v for k, v in dask.config.get("distributed.nanny.pre-spawn-environ", {}).items()
                   if k != "MALLOC_TRIM_THRESHOLD_"}
            with dask.config.set({"distributed.scheduler.worker-saturation": float("inf"),
                                  "distributed.nanny.pre-spawn-environ": pre}):
                self._cluster = LocalCluster(
                    n_workers=n,
                    threads_per_worker=1,
                    env=thread_env(threads),
                    processes=True,
                    host="127.0.0.1",
                    dashboard_address="127.0.0.1:0",
                    # failed nodes are reported by the runner, with their node id, once
                    silence_logs=logging.CRITICAL,
                )
            self.client = Client(self._cluster)
        else:
            self.client = Client(scheduler, timeout="20s")
        # Import the engine on every worker now, so worker start-up is paid (and measured)
        # here rather than inside the first nodes.
        self.client.run(_warm_up, threads)
        try:
            self.dashboard = self.client.dashboard_link
        except Exception:
            self.dashboard = None
        self._ac = as_completed()
        self._ids: dict[str, str] = {}
        self._n = 0
        self._load: Counter[str] = Counter()  # nodes in flight on each worker, as placed here
        self._on: dict[str, str] = {}  # future key -> the worker it was placed on
        self._pool: tuple[float, list[str]] = (-1e9, [])
        self._threads = 0

    def _workers(self) -> list[str]:
        """The cluster's worker addresses, asked again at most every 5 s (workers may join or leave)."""
        t, pool = self._pool
        if time.monotonic() - t > 5.0:
            info = self.client.scheduler_info().get("workers", {})
            pool = sorted(info)
            self._pool = (time.monotonic(), pool)
            self._threads = sum(int(w.get("nthreads", 1)) for w in info.values())
        return pool

    def slots(self) -> int:
        """Nodes the cluster runs at once: its worker threads (at least 1)."""
        self._workers()
        return max(1, self._threads)

    def place(self, near: str | None) -> str | None:
        """The worker for a node: `near`, the one holding its first input in memory, while no
        worker has fewer of this runner's nodes in flight, otherwise the least loaded. dask
        itself sends a node with a worker restriction to that worker whenever it is running
        (`allow_other_workers` only helps when it is gone), so a restriction to a busy worker
        serialised independent nodes: the return pass's two optimisations of a frame, both
        placed with the rig, ran one after the other on one of two workers."""
        pool = self._workers()
        if not pool:
            return near
        least = min(pool, key=lambda w: (self._load[w], w))
        if near in pool and self._load[near] <= self._load[least]:
            return near
        return least

    def submit(self, node_id: str, payload: dict[str, Any], priority: int, near: str | None = None) -> None:
        key = f"{node_id}-{payload['key'][:16]}"
        # placed with its first input where that worker is not busier than another (`place`);
        # any worker may still take the node when that one is gone
        on = self.place(near)
        where = {"workers": [on], "allow_other_workers": True} if on else {}
        fut = self.client.submit(_execute_here, self.store_url, payload, key=key, pure=False, priority=priority, **where)
        self._ids[fut.key] = node_id
        if on:
            self._load[on] += 1
            self._on[fut.key] = on
        self._ac.add(fut)
        self._n += 1

    def pending(self) -> int:
        return self._n

    def next_done(self) -> tuple[str, dict[str, Any] | None, BaseException | None]:
        fut = next(self._ac)
        self._n -= 1
        node_id = self._ids.pop(fut.key)
        on = self._on.pop(fut.key, None)
        if on is not None:
            self._load[on] -= 1
        try:
            if fut.cancelled():
                return node_id, None, Cancelled(node_id)
            return node_id, fut.result(), None
        except Exception as exc:
            return node_id, None, exc
        finally:
            fut.release()

    def cancel(self) -> None:
        """Drop every node not yet finished (after a failure: no point computing the rest)."""
        futs = list(self._ac.futures) if hasattr(self._ac, "futures") else []
        if futs:
            self.client.cancel(futs)

    def close(self) -> None:
        self.client.close()
        if self._cluster is not None:
            self._cluster.close()


def make_executor(store_url: str, scheduler: str, workers: int | None) -> SyncExecutor | DaskExecutor:
    if scheduler == "sync":
        return SyncExecutor(store_url)
    if scheduler == "processes" or scheduler.startswith(("tcp://", "tls://", "ws://", "wss://", "inproc://")):
        return DaskExecutor(store_url, scheduler, workers)
    raise ReclotheError(
        f"--scheduler must be 'processes' (default), 'sync' or a dask address like tcp://127.0.0.1:8786, got {scheduler!r}"
    )


# -- the runner ---------------------------------------------------------------------------


def lineage(node: Node, digests: dict[str, dict[str, str]], keys: dict[str, str]) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for name, ref in node.inputs.items():
        refs = ref if isinstance(ref, list) else [ref]
        for i, r in enumerate(refs):
            label = f"{name}[{i}]" if isinstance(ref, list) else name
            out[label] = {"node": r.node, "output": r.output, "digest": digests[r.node][r.output], "key": keys.get(r.node)}
    return out


def payload_for(node: Node, recipe: Recipe, key: str, digests: dict[str, dict[str, str]], keys: dict[str, str]) -> dict[str, Any]:
    return {
        "node": node.id,
        "key": key,
        "recipe": recipe.model_dump(mode="json"),
        "files": {k: f.path for k, f in node.files.items()},
        "outputs": list(node.outputs),
        "lineage": lineage(node, digests, keys),
    }


def critical_path_priority(graph: Graph, order: list[str]) -> dict[str, int]:
    """Longest chain of nodes from each node to the end of the graph (critical path first).

    Nodes with the most work still behind them run first, so parallel chains finish
    together instead of one long chain running alone at the end.
    """
    wanted = set(order)
    height = {nid: 1 for nid in order}
    for nid in reversed(order):
        for dep in graph[nid].deps():
            if dep.node in wanted:
                height[dep.node] = max(height[dep.node], height[nid] + 1)
    return height


class Runner:
    """Runs graphs against one store with one scheduler (started lazily, only if work is left)."""

    def __init__(
        self,
        store: Store,
        *,
        scheduler: str = "processes",
        workers: int | None = None,
        on_dashboard: Callable[[str], None] | None = None,
    ) -> None:
        self.store = store
        self.scheduler = scheduler
        self.workers = workers
        self.on_dashboard = on_dashboard
        self._executor: SyncExecutor | DaskExecutor | None = None
        self.recipes: dict[str, Recipe] = {}
        #: nodes submitted by a run that returned at its `until` node and not finished yet, and their graph
        self._flying: set[str] = set()
        self._flying_graph: Graph | None = None

    def executor(self) -> SyncExecutor | DaskExecutor:
        if self._executor is None:
            self._executor = make_executor(self.store.url, self.scheduler, self.workers)
            if self._executor.dashboard and self.on_dashboard:
                self.on_dashboard(self._executor.dashboard)
        return self._executor

    def close(self) -> None:
        if self._executor is not None:
            self._executor.close()
            self._executor = None

    def __enter__(self) -> "Runner":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def key_of(self, node: Node, digests: dict[str, dict[str, str]]) -> str:
        recipe = build_recipe(node, digests)
        self.recipes[node.id] = recipe
        return recipe_key(recipe, node.outputs)

    def run(
        self,
        graph: Graph,
        targets: Iterable[str] | None = None,
        *,
        progress: Progress | None = None,
        known: RunResult | None = None,
        until: str | None = None,
    ) -> RunResult:
        """Bring `targets` (default: every node) and their inputs into the store.

        `until`: return as soon as that node is done, leaving the nodes already submitted
        running; the next call (with the same `known` result, on the grown graph) takes their
        results as they come instead of submitting them again. What a stage must know to go on
        (the composite its keyframes) then no longer waits for unrelated work (the garment's
        simulation) to end before the stage's own nodes can join it."""
        t_start = time.perf_counter()
        if self._flying and self._flying_graph is not graph:  # left by a build given up on: not this graph's
            ex = self.executor()
            ex.cancel()
            while ex.pending():
                ex.next_done()
            self._flying.clear()
        self._flying_graph = graph
        progress = progress or NoProgress()
        order = graph.upstream(targets) if targets is not None else list(graph.nodes)
        res = known if known is not None else RunResult()
        todo = [nid for nid in order if nid not in res.digests and nid not in self._flying]
        res.total += len(todo)
        progress.start(len(todo))
        priority = critical_path_priority(graph, order)
        if until is not None:
            # what the caller waits for, and what it needs, goes before everything else: the
            # composite's keyframes are a leaf of the graph built so far, and at their own
            # priority they waited behind the garment's simulation (20 s of a 143-s edit)
            top = max(priority.values(), default=0) + 1
            for nid in graph.upstream([until]):
                if nid in priority:
                    priority[nid] += top
        waiting: dict[str, int] = {}
        dependents: dict[str, list[str]] = {}
        for nid in todo:
            ups = {d.node for d in graph[nid].deps() if d.node not in res.digests}
            waiting[nid] = len(ups)
            for u in ups:
                dependents.setdefault(u, []).append(nid)
        # ready nodes, most urgent (longest chain behind them) first, in graph order on a tie
        ready: list[tuple[int, int, str]] = []
        tie = itertools.count()

        def push(nid: str) -> None:
            heapq.heappush(ready, (-priority[nid], next(tie), nid))

        for nid in todo:
            if waiting[nid] == 0:
                push(nid)
        failure: NodeFailed | None = None
        in_flight = len(self._flying)
        where: dict[str, str] = {}

        def finish(nid: str, outputs: dict[str, str], hit: bool) -> None:
            res.digests[nid] = outputs
            if hit:
                res.hits += 1
            else:
                res.computed += 1
            progress.advance(graph[nid], hit)
            for dep in dependents.get(nid, ()):
                waiting[dep] -= 1
                if waiting[dep] == 0:
                    push(dep)

        def imminent(nid: str) -> int:
            """The most urgent of the nodes that wait for `nid` and otherwise only for nodes in
            flight (0: none): what will be ready as soon as the workers are done."""
            return max((priority[d] for d in dependents.get(nid, ())
                        if all(u.node in res.digests or u.node in self._flying for u in graph[d].deps())), default=0)

        try:
            while ready or in_flight:
                reserved: int | None = None
                while ready and failure is None:
                    nid = ready[0][2]
                    node = graph[nid]
                    key = res.keys.get(nid) or self.key_of(node, res.digests)
                    res.keys[nid] = key
                    ref = self.store.lookup(key)
                    if ref is not None:
                        heapq.heappop(ready)
                        finish(nid, ref.outputs, True)
                        continue
                    if in_flight and in_flight >= self.executor().slots():
                        # every worker is busy, so this node would queue on one; where the nodes
                        # in flight are all that a more urgent one waits for (the next link of a
                        # chain), that one takes the next free worker instead: queued behind the
                        # return pass's fits, yoga's outward chain of poses ran 1.4x slower
                        if reserved is None:
                            reserved = max((imminent(x) for x in self._flying), default=0)
                        if priority[nid] < reserved:
                            break
                    heapq.heappop(ready)
                    payload = payload_for(node, self.recipes[nid], key, res.digests, res.keys)
                    near = next((where[d.node] for d in node.deps() if d.node in where), None)
                    self.executor().submit(nid, payload, priority=priority[nid], near=near)
                    self._flying.add(nid)
                    in_flight += 1
                    if reserved is not None:
                        reserved = max(reserved, imminent(nid))
                if failure is not None:
                    ready.clear()
                if not in_flight or (until is not None and until in res.digests and failure is None):
                    break
                nid, out, err = self.executor().next_done()
                in_flight -= 1
                self._flying.discard(nid)
                if isinstance(err, Cancelled):
                    continue
                if err is not None:
                    res.failed[nid] = f"{type(err).__name__}: {err}"
                    if failure is None:
                        failure = NodeFailed(nid, err)
                        self.executor().cancel()
                        in_flight = self.executor().pending()
                        if not in_flight:
                            self._flying.clear()
                    continue
                res.task_s += float(out.get("wall_s", 0.0))
                res.exec_s += float(out.get("exec_s", 0.0))
                res.store_reads += int(out.get("store_reads", 0))
                if out.get("ran"):
                    res.ran.append(nid)
                if out.get("worker"):
                    where[nid] = out["worker"]
                finish(nid, out["outputs"], False)
        finally:
            progress.stop()
            res.wall_s += time.perf_counter() - t_start
        if failure is not None:
            raise failure
        return res
