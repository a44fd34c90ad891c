"""The two-level store on a local directory or any fsspec URL.

Layout under the root (every path part below the root is a hex digest or fixed name)::

    FORMAT                  {"format": 1}
    refs/ab/<key>.json      recipe key -> {"outputs": {name: digest}, "manifest": {...}}
    cas/ab/<digest>/        content digest -> zarr v3 group (arrays + attributes)
    index/<id>.json         per sequence: the last recipe of every node (for `status`, `gc`)
    tmp/                    writes in progress; renamed into place when complete

Writes are atomic: data goes to `tmp/` and is renamed into `cas/`; the ref, written last
by an atomic replace, is the commit point. A killed writer leaves only `tmp/` litter
(removed by `gc`); two writers of the same key or digest both succeed with the same result.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import logging

import numpy as np
import zarr
import zarr.api.asynchronous
from zarr.core.sync import sync as zarr_sync

from schemas.errors import StoreError
from schemas.manifest import Manifest
from store.artifact import Artifact
from store.hashing import check_hex

log = logging.getLogger(__name__)

FORMAT = 1
#: Arrays above this size are chunked along their first axis.
CHUNK_BYTES = 64 * 2**20


@dataclass(frozen=True)
class Ref:
    key: str
    outputs: dict[str, str]


@dataclass
class GcReport:
    refs_removed: int = 0
    contents_removed: int = 0
    tmp_removed: int = 0
    bytes_freed: int = 0
    kept_refs: int = 0
    kept_contents: int = 0
    dry_run: bool = False
    removed: list[str] = field(default_factory=list)


def _chunks(a: np.ndarray) -> tuple[int, ...]:
    if a.ndim == 0 or a.nbytes <= CHUNK_BYTES:
        return tuple(max(1, s) for s in a.shape)
    per_row = max(1, a.nbytes // max(1, a.shape[0]))
    rows = max(1, CHUNK_BYTES // per_row)
    return (min(rows, a.shape[0]), *[max(1, s) for s in a.shape[1:]])


class Store:
    """A store root: a local directory path, `file://...`, or any fsspec URL (`s3://...`, `memory://...`)."""

    def __init__(self, root: str | os.PathLike[str]):
        root = os.fspath(root)
        if "://" in root and not root.startswith("file://"):
            import fsspec

            self._fs, path = fsspec.core.url_to_fs(root)
            self._local = False
            self._root = path.rstrip("/")
            self.url = root.rstrip("/")
        else:
            if root.startswith("file://"):
                root = root[len("file://"):]
            self._fs = None
            self._local = True
            self._root = str(Path(root).expanduser().resolve())
            self.url = self._root

    def __repr__(self) -> str:
        return f"Store({self.url!r})"

    # -- paths -------------------------------------------------------------------------
    def _p(self, *parts: str) -> str:
        return "/".join([self._root, *parts])

    def _ref_path(self, key: str) -> str:
        check_hex(key, "recipe key")
        return self._p("refs", key[:2], key + ".json")

    def _cas_path(self, digest: str) -> str:
        check_hex(digest, "content digest")
        return self._p("cas", digest[:2], digest)

    # -- small file primitives (local or fsspec) -----------------------------------------
    def _exists(self, path: str) -> bool:
        return os.path.exists(path) if self._local else self._fs.exists(path)

    def _read_bytes(self, path: str) -> bytes | None:
        try:
            if self._local:
                with open(path, "rb") as f:
                    return f.read()
            return self._fs.cat_file(path)
        except (FileNotFoundError, NotADirectoryError):
            return None

    def _write_atomic(self, path: str, data: bytes) -> None:
        tmp = self._p("tmp", f"{uuid.uuid4().hex}.part")
        if self._local:
            os.makedirs(os.path.dirname(path), exist_ok=True)
            os.makedirs(os.path.dirname(tmp), exist_ok=True)
            # No fsync: the rename is atomic against a killed process; after a power cut an
            # unreadable ref reads as missing (see lookup) and its node simply recomputes.
            with open(tmp, "wb") as f:
                f.write(data)
            os.replace(tmp, path)
        else:
            self._fs.pipe_file(tmp, data)
            self._fs.mv(tmp, path)

    def _listdir(self, path: str) -> list[str]:
        try:
            if self._local:
                return sorted(os.listdir(path))
            return sorted(p.rstrip("/").rsplit("/", 1)[-1] for p in self._fs.ls(path, detail=False))
        except (FileNotFoundError, NotADirectoryError):
            return []

    def _rmtree(self, path: str) -> None:
        if self._local:
            if os.path.isdir(path):
                shutil.rmtree(path, ignore_errors=True)
            elif os.path.exists(path):
                os.remove(path)
        elif self._fs.exists(path):
            self._fs.rm(path, recursive=True)

    def _mtime(self, path: str) -> float:
        if self._local:
            return os.stat(path).st_mtime
        info = self._fs.info(path)
        m = info.get("mtime") or info.get("LastModified") or info.get("created")
        if hasattr(m, "timestamp"):
            return float(m.timestamp())
        return float(m) if m else time.time()

    def _size(self, path: str) -> int:
        if self._local:
            if os.path.isfile(path):
                return os.path.getsize(path)
            return sum(
                os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(path) for f in fs
            )
        return int(self._fs.du(path))

    def _zarr_store(self, path: str, *, read_only: bool) -> Any:
        if self._local:
            return zarr.storage.LocalStore(path, read_only=read_only)
        return zarr.storage.FsspecStore(self._fs if self._fs.async_impl else _async(self._fs), path=path, read_only=read_only)

    # -- set-up ---------------------------------------------------------------------------
    def check_writable(self) -> None:
        """Create the root if needed and prove it can be written; StoreError if not."""
        probe = self._p("tmp", f"probe-{uuid.uuid4().hex}")
        try:
            fmt = self._read_bytes(self._p("FORMAT"))
            if fmt is not None and json.loads(fmt).get("format") != FORMAT:
                raise StoreError(f"store root {self.url} has format {json.loads(fmt)!r}; this reclothe reads format {FORMAT}")
            self._write_atomic(probe, b"ok")
            self._rmtree(probe)
            if fmt is None:
                self._write_atomic(self._p("FORMAT"), json.dumps({"format": FORMAT}).encode())
        except StoreError:
            raise
        except (OSError, PermissionError) as exc:
            raise StoreError(f"store root {self.url} is not writable: {exc.strerror or exc}") from None

    # -- refs ----------------------------------------------------------------------------
    def lookup(self, key: str) -> Ref | None:
        """The outputs recorded for a recipe key, or None when it was never completed."""
        raw = self._read_bytes(self._ref_path(key))
        if raw is None:
            return None
        try:
            doc = json.loads(raw)
            outputs = dict(doc["outputs"])
        except (ValueError, KeyError, TypeError):
            log.warning("ignoring the unreadable ref %s (it will be recomputed)", key)
            return None
        if not all(self.has_content(d) for d in outputs.values()):
            return None
        return Ref(key=key, outputs=outputs)

    def manifest(self, key: str) -> Manifest | None:
        raw = self._read_bytes(self._ref_path(key))
        if raw is None:
            return None
        return Manifest.model_validate(json.loads(raw)["manifest"])

    def put(self, manifest: Manifest, outputs: dict[str, Artifact]) -> Ref:
        """Write every output's content (if new), then the ref: the atomic commit of a node."""
        if set(outputs) != set(manifest.outputs):
            raise ValueError(f"outputs {sorted(outputs)} do not match the manifest's {sorted(manifest.outputs)}")
        for name, art in outputs.items():
            if art.digest != manifest.outputs[name].digest:
                raise ValueError(f"output {name!r}: manifest digest differs from the artifact's")
            self.write_content(art)
        doc = {"outputs": {n: o.digest for n, o in manifest.outputs.items()}, "manifest": manifest.model_dump(mode="json")}
        self._write_atomic(self._ref_path(manifest.key), json.dumps(doc, sort_keys=True).encode())
        return Ref(key=manifest.key, outputs=doc["outputs"])

    def forget(self, key: str) -> bool:
        """Drop the ref of `key` so the node runs again next time (its content stays until
        `gc`); True if there was one. Used to re-time a computation without losing its inputs."""
        path = self._ref_path(key)
        if not self._exists(path):
            return False
        self._rmtree(path)
        return True

    def iter_keys(self) -> Iterator[str]:
        for shard in self._listdir(self._p("refs")):
            for name in self._listdir(self._p("refs", shard)):
                if name.endswith(".json"):
                    yield name[: -len(".json")]

    # -- content -------------------------------------------------------------------------
    def has_content(self, digest: str) -> bool:
        return self._exists(self._cas_path(digest) + "/zarr.json")

    def write_content(self, art: Artifact) -> str:
        digest = art.digest
        final = self._cas_path(digest)
        if self.has_content(digest):
            return digest
        tmp = self._p("tmp", f"{digest}.{uuid.uuid4().hex}")
        # Encode small groups in memory (half the cost of writing through a LocalStore), then
        # lay their files out under tmp/; large ones stream to tmp/ so memory does not double.
        # Either way the finished folder is renamed into place.
        in_memory = art.nbytes <= CHUNK_BYTES
        files: dict[str, Any] = {}
        zstore = zarr.storage.MemoryStore(files) if in_memory else self._zarr_store(tmp, read_only=False)
        attrs = {"reclothe": {"format": FORMAT, "digest": digest, "attrs": art.attrs}}
        zarr_sync(_write_group(zstore, attrs, art.arrays))
        if in_memory and self._local:
            for rel, buf in files.items():
                p = os.path.join(tmp, rel)
                os.makedirs(os.path.dirname(p), exist_ok=True)
                with open(p, "wb") as f:
                    f.write(buf.to_bytes())
        elif in_memory:
            self._fs.pipe({f"{tmp}/{rel}": buf.to_bytes() for rel, buf in files.items()})
        if self._local:
            os.makedirs(os.path.dirname(final), exist_ok=True)
            try:
                os.rename(tmp, final)
            except OSError as exc:
                # Another writer renamed the same content into place first: same bytes, keep theirs.
                if exc.errno not in (errno.EEXIST, errno.ENOTEMPTY) or not self.has_content(digest):
                    raise
                shutil.rmtree(tmp, ignore_errors=True)
        else:
            if self.has_content(digest):
                self._rmtree(tmp)
            else:
                self._fs.mv(tmp, final, recursive=True)
        return digest

    def read(self, digest: str) -> Artifact:
        if not self.has_content(digest):
            raise StoreError(f"content {digest} is not in the store {self.url} (was it garbage-collected?)")
        attrs, arrays = zarr_sync(_read_group(self._read_store(self._cas_path(digest))))
        return Artifact(arrays=arrays, attrs=attrs.get("reclothe", {}).get("attrs", {}))

    def _read_store(self, path: str) -> Any:
        """A zarr store to read the group at `path` from: on a local disk its few files read at
        once into memory (a third less time per artifact than zarr's LocalStore, whose every
        file goes through a thread pool: ~2 ms instead of ~3 for a small group), elsewhere the
        filesystem's own store."""
        if not self._local:
            return self._zarr_store(path, read_only=True)
        from zarr.core.buffer import cpu

        files: dict[str, Any] = {}
        for folder, _dirs, names in os.walk(path):
            for name in names:
                full = os.path.join(folder, name)
                with open(full, "rb") as f:
                    files[os.path.relpath(full, path).replace(os.sep, "/")] = cpu.Buffer.from_bytes(f.read())
        return zarr.storage.MemoryStore(files, read_only=True)

    def read_attrs(self, digest: str) -> dict[str, Any]:
        """The JSON attributes of content `digest`, without reading its arrays (a 1080p warp
        field is ~16 MB; its scores are a few numbers)."""
        if not self.has_content(digest):
            raise StoreError(f"content {digest} is not in the store {self.url} (was it garbage-collected?)")
        attrs = zarr_sync(_read_attrs(self._zarr_store(self._cas_path(digest), read_only=True)))
        return attrs.get("reclothe", {}).get("attrs", {})

    def iter_contents(self) -> Iterator[str]:
        for shard in self._listdir(self._p("cas")):
            for name in self._listdir(self._p("cas", shard)):
                yield name

    def find(self, prefix: str) -> list[tuple[str, str]]:
        """Recipe keys and content digests starting with `prefix`, as (kind, hex) pairs."""
        prefix = prefix.lower()
        if not prefix or any(c not in "0123456789abcdef" for c in prefix):
            raise ValueError(f"a key or digest prefix is hex, got {prefix!r}")
        out: list[tuple[str, str]] = []
        shards = [prefix[:2]] if len(prefix) >= 2 else None
        for kind, top, strip in (("key", "refs", ".json"), ("digest", "cas", "")):
            for shard in shards or [s for s in self._listdir(self._p(top)) if s.startswith(prefix)]:
                for name in self._listdir(self._p(top, shard)):
                    h = name[: -len(strip)] if strip else name
                    if h.startswith(prefix) and (not strip or name.endswith(strip)):
                        out.append((kind, h))
        return out

    def producers(self, digest: str) -> list[str]:
        """Recipe keys whose outputs include `digest` (a full scan of the refs)."""
        check_hex(digest, "content digest")
        keys = []
        for key in self.iter_keys():
            ref = self.lookup(key)
            if ref and digest in ref.outputs.values():
                keys.append(key)
        return keys

    # -- per-sequence index --------------------------------------------------------------
    def read_index(self, index_id: str) -> dict[str, Any]:
        raw = self._read_bytes(self._p("index", check_hex(index_id, "index id") + ".json"))
        return json.loads(raw) if raw else {}

    def write_index(self, index_id: str, data: dict[str, Any]) -> None:
        self._write_atomic(
            self._p("index", check_hex(index_id, "index id") + ".json"), json.dumps(data, sort_keys=True).encode()
        )

    def iter_indexes(self) -> Iterator[str]:
        for name in self._listdir(self._p("index")):
            if name.endswith(".json"):
                yield name[: -len(".json")]

    # -- garbage collection --------------------------------------------------------------
    def gc(self, *, prune_refs: bool = False, grace_s: float = 3600.0, dry_run: bool = False) -> GcReport:
        """Remove content no ref points to and stale temporary writes.

        `prune_refs` also removes refs that no sequence index lists (results of old edits
        and old code), so their content goes too. Anything younger than `grace_s` seconds
        is kept, so a run writing right now is never disturbed.
        """
        rep = GcReport(dry_run=dry_run)
        now = time.time()

        def remove(path: str) -> int:
            size = self._size(path)
            rep.removed.append(path)
            if not dry_run:
                self._rmtree(path)
            return size

        live_keys: set[str] | None = None
        if prune_refs:
            live_keys = set()
            for idx in self.iter_indexes():
                for rec in self.read_index(idx).get("nodes", {}).values():
                    live_keys.add(rec["key"])
        referenced: set[str] = set()
        for key in list(self.iter_keys()):
            path = self._ref_path(key)
            if live_keys is not None and key not in live_keys and now - self._mtime(path) > grace_s:
                rep.bytes_freed += remove(path)
                rep.refs_removed += 1
                continue
            ref = self.lookup(key)
            if ref:
                referenced.update(ref.outputs.values())
                rep.kept_refs += 1
        for digest in list(self.iter_contents()):
            path = self._cas_path(digest)
            if digest in referenced or now - self._mtime(path) <= grace_s:
                rep.kept_contents += 1
                continue
            rep.bytes_freed += remove(path)
            rep.contents_removed += 1
        for name in self._listdir(self._p("tmp")):
            path = self._p("tmp", name)
            if now - self._mtime(path) > grace_s:
                rep.bytes_freed += remove(path)
                rep.tmp_removed += 1
        return rep


async def _write_group(zstore: Any, attrs: dict[str, Any], arrays: dict[str, np.ndarray]) -> None:
    # One trip to zarr's event loop per artifact: its synchronous API costs about 1 ms a call.
    group = await zarr.api.asynchronous.group(store=zstore, zarr_format=3, attributes=attrs, overwrite=True)
    for name, arr in arrays.items():
        z = await group.create_array(name, shape=arr.shape, dtype=arr.dtype, chunks=_chunks(arr), fill_value=None)
        await z.setitem(Ellipsis, arr)


async def _read_group(zstore: Any) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    group = await zarr.api.asynchronous.open_group(store=zstore, mode="r")
    arrays = {}
    async for name, arr in group.arrays():
        arrays[name] = np.asarray(await arr.getitem(Ellipsis))
    return dict(group.attrs), arrays


async def _read_attrs(zstore: Any) -> dict[str, Any]:
    group = await zarr.api.asynchronous.open_group(store=zstore, mode="r")
    return dict(group.attrs)


def _async(fs: Any) -> Any:
    from fsspec.implementations.asyn_wrapper import AsyncFileSystemWrapper

    return AsyncFileSystemWrapper(fs, asynchronous=True)
