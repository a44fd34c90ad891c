"""A local dask.distributed cluster for trying distributed runs: `make cluster`.

Starts `dask scheduler` on 127.0.0.1 only and N `dask worker` processes, each with one
thread, from this environment (so they import the same code). Ctrl-C stops them all.

    python -m flows.cluster --port 8786 --workers 2
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path


def _bin(name: str) -> str:
    here = Path(sys.executable).parent / name
    return str(here) if here.exists() else name


def wait_port(host: str, port: int, timeout: float = 30.0) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            with socket.create_connection((host, port), timeout=0.5):
                return
        except OSError:
            time.sleep(0.1)
    raise TimeoutError(f"nothing listens on {host}:{port} after {timeout:.0f} s")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class LocalCluster:
    port: int
    dashboard_port: int
    scheduler: subprocess.Popen[bytes]
    workers: list[subprocess.Popen[bytes]] = field(default_factory=list)

    @property
    def address(self) -> str:
        return f"tcp://127.0.0.1:{self.port}"

    def stop(self) -> None:
        for p in [*self.workers, self.scheduler]:
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
        for p in [*self.workers, self.scheduler]:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)


def start(port: int = 8786, workers: int = 2, dashboard_port: int = 8787, env: dict[str, str] | None = None,
          quiet: bool = True) -> LocalCluster:
    """Start the scheduler and workers; return once the scheduler accepts connections."""
    out = subprocess.DEVNULL if quiet else None
    sched = subprocess.Popen(
        [_bin("dask"), "scheduler", "--host", "127.0.0.1", "--port", str(port),
         "--dashboard-address", f"127.0.0.1:{dashboard_port}"],
        stdout=out, stderr=out, env=env, start_new_session=True,
    )
    cluster = LocalCluster(port=port, dashboard_port=dashboard_port, scheduler=sched)
    try:
        wait_port("127.0.0.1", port)
        for _ in range(workers):
            cluster.workers.append(subprocess.Popen(
                [_bin("dask"), "worker", cluster.address, "--host", "127.0.0.1", "--nthreads", "1",
                 "--nworkers", "1", "--dashboard-address", "127.0.0.1:0"],
                stdout=out, stderr=out, env=env, start_new_session=True,
            ))
    except BaseException:
        cluster.stop()
        raise
    return cluster


def wait_workers(address: str, n: int, timeout: float = 60.0) -> None:
    from distributed import Client

    with Client(address, timeout="20s") as c:
        c.wait_for_workers(n, timeout=timeout)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--port", type=int, default=8786)
    ap.add_argument("--dashboard-port", type=int, default=8787)
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args()
    cluster = start(a.port, a.workers, a.dashboard_port, quiet=False)
    try:
        wait_workers(cluster.address, a.workers)
        print(f"\nscheduler {cluster.address} (127.0.0.1 only), dashboard http://127.0.0.1:{a.dashboard_port}/status, "
              f"{a.workers} workers\nrun: reclothe augment SEQ --scheduler {cluster.address}\nCtrl-C stops the cluster.",
              flush=True)
        while cluster.scheduler.poll() is None:
            time.sleep(0.5)
    except KeyboardInterrupt:
        pass
    finally:
        cluster.stop()


if __name__ == "__main__":
    main()
