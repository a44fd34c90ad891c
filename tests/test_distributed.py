"""A real `dask scheduler` and two `dask worker` processes on 127.0.0.1."""

from __future__ import annotations

import os
import signal

import pytest

from flows import cluster as local_cluster
from flows.run import Runner
from store import Store
from tests.conftest import worker_env
from tests.graphs import fan_graph

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def dask_cluster():
    c = local_cluster.start(port=local_cluster.free_port(), workers=2, dashboard_port=local_cluster.free_port(), env=worker_env())
    try:
        local_cluster.wait_workers(c.address, 2, timeout=90)
        yield c
    finally:
        c.stop()


def test_scheduler_listens_on_loopback_only(dask_cluster):
    import psutil

    conns = [k for k in psutil.Process(dask_cluster.scheduler.pid).net_connections(kind="inet") if k.status == psutil.CONN_LISTEN]
    ports = {k.laddr.port: k.laddr.ip for k in conns}
    assert ports.get(dask_cluster.port) == "127.0.0.1"
    assert all(ip.startswith("127.") for ip in ports.values()), ports


def test_cluster_run_is_byte_identical_to_local(tmp_path, dask_cluster):
    local, remote = Store(tmp_path / "local"), Store(tmp_path / "remote")
    with Runner(local, scheduler="sync") as r:
        a = r.run(fan_graph(6))
    with Runner(remote, scheduler=dask_cluster.address) as r:
        b = r.run(fan_graph(6))
    assert b.computed == len(fan_graph(6))
    assert a.keys == b.keys and a.digests == b.digests
    for nid, outs in a.digests.items():
        for d in outs.values():
            x, y = local.read(d), remote.read(d)
            assert x.digest == y.digest == d


class KillOneWorker:
    """Progress hook that SIGKILLs one worker (and its nanny) after `after` nodes completed."""

    def __init__(self, proc, after: int):
        self.proc, self.after, self.done, self.killed = proc, after, 0, False

    def start(self, total):
        pass

    def advance(self, node, hit):
        self.done += 1
        if self.done == self.after and not self.killed:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.killed = True

    def stop(self):
        pass


def test_run_survives_a_killed_worker(tmp_path, dask_cluster):
    local, remote = Store(tmp_path / "local"), Store(tmp_path / "remote")
    g = fan_graph(12, sleep_s=0.15)
    with Runner(local, scheduler="sync") as r:
        a = r.run(g)
    hook = KillOneWorker(dask_cluster.workers[0], after=6)
    with Runner(remote, scheduler=dask_cluster.address) as r:
        b = r.run(fan_graph(12, sleep_s=0.15), progress=hook)
    assert hook.killed and dask_cluster.workers[0].wait(timeout=10) is not None
    assert b.digests == a.digests
    assert all(remote.lookup(k) is not None for k in b.keys.values())
