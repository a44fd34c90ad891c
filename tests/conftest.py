from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"

if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


@pytest.fixture
def store(tmp_path):
    from store import Store

    s = Store(tmp_path / "store")
    s.check_writable()
    return s


@pytest.fixture
def runner(store):
    from flows.run import Runner

    with Runner(store, scheduler="sync") as r:
        yield r


def worker_env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    return env


def shared_path(*parts: str) -> Path:
    p = SHARED.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"{p} is absent (development data lives beside the repository)")
    return p


@pytest.fixture(scope="session")
def body():
    """One anny body model for the whole session (its first build on a machine takes ~45 s)."""
    from tasks.body.model import BodyModel

    return BodyModel()
