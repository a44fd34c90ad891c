"""Task code identity: a changed helper or constant invalidates; a reformat does not."""

from __future__ import annotations

import importlib
import sys
import textwrap
import uuid

import pytest

from flows import codehash
from flows.graph import Node
from flows.run import Runner


@pytest.fixture
def toypkg(tmp_path, monkeypatch):
    name = f"toypkg_{uuid.uuid4().hex[:8]}"
    pkg = tmp_path / name
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    monkeypatch.syspath_prepend(str(tmp_path))

    def write(module: str, source: str) -> None:
        (pkg / f"{module}.py").write_text(textwrap.dedent(source))
        codehash.clear_caches()
        for m in [m for m in sys.modules if m.startswith(name)]:
            del sys.modules[m]
        importlib.invalidate_caches()

    yield name, write
    for m in [m for m in sys.modules if m.startswith(name)]:
        del sys.modules[m]


HELPER = """
SCALE = 2.0

def scale(x):
    return x * SCALE
"""

TASK = """
import numpy as np
from schemas.params import NoParams
from schemas.task import task
from .helper import scale


@task(version=1)
def double(params: NoParams) -> np.ndarray:
    '''Docstring.'''
    return scale(np.ones(3))
"""


def closure(name):
    return codehash.module_closure(f"{name}.tasks")


def test_closure_covers_first_party_imports_only(toypkg):
    name, write = toypkg
    write("helper", HELPER)
    write("tasks", TASK)
    mods = closure(name)
    assert f"{name}.tasks" in mods and f"{name}.helper" in mods and name in mods
    assert "schemas.params" in mods and "schemas.task" in mods  # project modules count
    assert not any(m.startswith(("numpy", "pydantic")) for m in mods)  # installed libraries do not


def test_comments_docstrings_and_formatting_do_not_count(toypkg):
    name, write = toypkg
    write("helper", HELPER)
    write("tasks", TASK)
    before = closure(name)
    write("helper", '"""A helper module."""\n# a comment\nSCALE = (2.0)\n\n\ndef scale(x):\n    """Scale x."""\n    return (x *\n            SCALE)  # trailing\n')
    assert closure(name) == before


def test_a_changed_constant_in_an_imported_helper_invalidates(toypkg):
    name, write = toypkg
    write("helper", HELPER)
    write("tasks", TASK)
    before = closure(name)
    write("helper", HELPER.replace("2.0", "3.0"))
    after = closure(name)
    assert after != before
    assert after[f"{name}.tasks"] == before[f"{name}.tasks"]
    assert after[f"{name}.helper"] != before[f"{name}.helper"]


def test_code_change_reruns_the_task_and_version_bump_too(toypkg, store):
    name, write = toypkg
    write("helper", HELPER)
    write("tasks", TASK)

    def run():
        mod = importlib.import_module(f"{name}.tasks")
        from flows.graph import Graph

        g = Graph()
        g.add(Node("t/double", mod.double, "t"))
        with Runner(store, scheduler="sync") as r:
            res = r.run(g)
        return res

    assert run().ran == ["t/double"]
    assert run().ran == []
    write("helper", HELPER.replace("2.0", "3.0"))
    assert run().ran == ["t/double"]
    write("tasks", TASK.replace("version=1", "version=2"))
    assert run().ran == ["t/double"]
    write("tasks", TASK.replace("version=1", "version=2") + "\n# only a comment\n")
    assert run().ran == []


def test_tasks_must_be_module_level():
    def local(params):
        return None

    with pytest.raises(ValueError, match="module-level function"):
        codehash.qualified_name(local)
