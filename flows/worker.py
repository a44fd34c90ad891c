"""What runs on a worker: load a node's inputs, call its task, store its outputs.

Everything a worker needs travels in a small JSON-able payload; the task is imported by
name, so workers must run the same code as the client (checked: a worker whose code hashes
differently refuses to run rather than store results under the wrong key).
"""

from __future__ import annotations

import dataclasses
import logging
import platform
import socket
import time
import typing
from collections import OrderedDict
from datetime import datetime, timezone
from functools import lru_cache
from pathlib import Path
from typing import Any

from pydantic import TypeAdapter

from flows.codec import decode, encode
from flows.recipe import code_of, resolve_callable
from schemas.manifest import InputLineage, Manifest, OutputInfo, Recipe
from schemas.params import canonical_json
from store import Artifact, Store

log = logging.getLogger(__name__)

#: Decoded inputs kept per worker process, so a chain on one worker reads its own
#: previous output from memory instead of the store.
_CACHE_BYTES = 512 * 2**20


class CodeMismatch(RuntimeError):
    pass


@lru_cache(maxsize=8)
def open_store(url: str) -> Store:
    return Store(url)


class _ArtifactCache:
    def __init__(self, limit: int) -> None:
        self.limit = limit
        self.items: OrderedDict[str, Artifact] = OrderedDict()
        self.size = 0
        self.misses = 0

    def get(self, store: Store, digest: str) -> Artifact:
        art = self.items.get(digest)
        if art is not None:
            self.items.move_to_end(digest)
            return art
        art = store.read(digest)
        self.misses += 1
        self.put(art)
        return art

    def put(self, art: Artifact) -> None:
        if art.nbytes > self.limit or art.digest in self.items:
            return
        self.items[art.digest] = art
        self.size += art.nbytes
        while self.size > self.limit:
            _, old = self.items.popitem(last=False)
            self.size -= old.nbytes


_artifacts = _ArtifactCache(_CACHE_BYTES)
_resources: dict[str, Any] = {}


def _resource(spec: dict[str, Any]) -> Any:
    key = canonical_json([spec["factory"], spec["config_type"], spec["config"]])
    if key not in _resources:
        factory = resolve_callable(spec["factory"])
        config = resolve_callable(spec["config_type"]).model_validate(spec["config"])
        t0 = time.perf_counter()
        _resources[key] = factory(config)
        log.info("built resource %s in %.2f s (once per worker process)", spec["factory"], time.perf_counter() - t0)
    return _resources[key]


def _hint(hints: dict[str, Any], name: str) -> Any:
    """The type an input decodes to; for an optional input (`X | None`), X."""
    tp = hints.get(name, Any)
    args = typing.get_args(tp)
    if type(None) in args:
        rest = [a for a in args if a is not type(None)]
        if len(rest) == 1:
            return rest[0]
    return tp


def _element(tp: Any) -> Any:
    args = typing.get_args(tp)
    return args[0] if args else Any


def execute(store_url: str, payload: dict[str, Any]) -> dict[str, Any]:
    """Run one node and commit its outputs; returns `{"outputs": {name: digest}, "wall_s", "ran"}`."""
    t_exec = time.perf_counter()
    store = open_store(store_url)
    key = payload["key"]
    ref = store.lookup(key)
    if ref is not None:  # another run or worker committed it meanwhile
        return {"outputs": ref.outputs, "wall_s": 0.0, "ran": False}
    recipe = Recipe.model_validate(payload["recipe"])
    fn = resolve_callable(recipe.task)
    if code_of(fn) != recipe.code:
        raise CodeMismatch(
            f"{recipe.task}: this worker ({socket.gethostname()}) runs different code than the client; "
            "restart the workers from the same checkout"
        )
    hints = typing.get_type_hints(fn)
    kwargs: dict[str, Any] = {}
    misses = _artifacts.misses
    for name, digest in recipe.inputs.items():
        tp = _hint(hints, name)
        if isinstance(digest, list):
            kwargs[name] = [decode(_artifacts.get(store, d), _element(tp)) for d in digest]
        else:
            kwargs[name] = decode(_artifacts.get(store, digest), tp)
    for name, path in payload["files"].items():
        kwargs[name] = Path(path) if _hint(hints, name) is Path else path
    for name, value in recipe.edits.items():
        tp = _hint(hints, name)
        kwargs[name] = value if tp is Any else TypeAdapter(tp).validate_python(value)
    for name, spec in recipe.resources.items():
        kwargs[name] = _resource(spec)
    params_type = resolve_callable(recipe.params_type)
    kwargs["params"] = params_type.model_validate(recipe.params)

    t0 = time.perf_counter()
    value = fn(**kwargs)
    wall = time.perf_counter() - t0

    names = payload["outputs"]
    if len(names) == 1:
        values = {names[0]: value}
    elif dataclasses.is_dataclass(value) and set(names) <= {f.name for f in dataclasses.fields(value)}:
        values = {n: getattr(value, n) for n in names}
    elif isinstance(value, dict) and set(value) == set(names):
        values = value
    elif isinstance(value, (list, tuple)) and len(value) == len(names):
        values = dict(zip(names, value))
    else:
        raise ValueError(
            f"{recipe.task} for node {payload['node']!r} must return {len(names)} outputs "
            f"(a sequence or a dict with keys {names[:3]}...), got {type(value).__name__}"
        )
    arts = {n: encode(v, f"{payload['node']}:{n}") for n, v in values.items()}
    manifest = Manifest(
        key=key,
        node=payload["node"],
        recipe=recipe,
        outputs={n: OutputInfo(digest=a.digest, arrays=a.info()) for n, a in arts.items()},
        inputs={k: InputLineage.model_validate(v) for k, v in payload["lineage"].items()},
        files=payload["files"],
        wall_s=wall,
        created=datetime.now(timezone.utc).isoformat(timespec="seconds"),
        host=socket.gethostname(),
        python=platform.python_version(),
    )
    store.put(manifest, arts)
    for a in arts.values():
        _artifacts.put(a)
    return {"outputs": {n: a.digest for n, a in arts.items()}, "wall_s": wall, "ran": True,
            "exec_s": time.perf_counter() - t_exec, "store_reads": _artifacts.misses - misses}
