"""The store: round trips, atomic commits under a killed writer, concurrent writers, gc."""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from schemas.errors import StoreError
from schemas.manifest import Manifest, OutputInfo, Recipe
from store import Artifact, Store
from tests.conftest import ROOT, worker_env


def _manifest(key: str, art: Artifact) -> Manifest:
    recipe = Recipe(task="t:t", version=1, code={}, params_type="p:P", params={})
    return Manifest(key=key, node="n", recipe=recipe, outputs={"out": OutputInfo(digest=art.digest, arrays=art.info())})


def test_round_trip_keeps_dtype_shape_values_and_attrs(store):
    arrays = {
        "rgb": np.random.default_rng(0).integers(0, 255, (5, 7, 3), dtype=np.uint8),
        "mask": np.zeros((5, 7), bool),
        "depth": np.full((5, 7), np.inf, np.float32),
        "scalar": np.array(3.5),
        "empty": np.zeros((0, 3), np.int64),
    }
    art = Artifact(arrays, {"kind": "dict", "fields": {"n": 1}})
    key = "a" * 64
    store.put(_manifest(key, art), {"out": art})
    ref = store.lookup(key)
    assert ref.outputs == {"out": art.digest}
    back = store.read(art.digest)
    assert back.digest == art.digest and back.attrs == art.attrs
    for k, v in arrays.items():
        assert back.arrays[k].dtype == v.dtype and back.arrays[k].shape == v.shape
        np.testing.assert_array_equal(back.arrays[k], v)
    assert store.manifest(key).outputs["out"].arrays["rgb"].shape == (5, 7, 3)
    assert store.find(key[:8]) == [("key", key)]
    assert store.producers(art.digest) == [key]


def test_fields_read_without_the_arrays(store):
    """A dataclass output's scores come back from its attributes alone, equal to those of the
    full read; its arrays' chunks are not opened (they are deleted here first)."""
    import dataclasses
    import shutil

    from flows.codec import decode, decode_fields, encode

    @dataclasses.dataclass
    class Scored:
        field: np.ndarray
        outside: float
        frame: int
        flagged: str

    art = encode(Scored(field=np.random.default_rng(1).normal(size=(64, 64, 2)).astype(np.float32), outside=0.25, frame=7, flagged=""))
    key = "b" * 64
    store.put(_manifest(key, art), {"out": art})
    full = decode(store.read(art.digest), Scored)
    fields = decode_fields(store.read_attrs(art.digest))
    assert fields == {"outside": full.outside, "frame": full.frame, "flagged": full.flagged}
    shutil.rmtree(os.path.join(store._cas_path(art.digest), "field"))
    assert decode_fields(store.read_attrs(art.digest)) == fields
    with pytest.raises(ValueError, match="ndarray"):
        decode_fields(encode(np.zeros(3)).attrs)
    with pytest.raises(StoreError, match="not in the store"):
        store.read_attrs("0" * 64)


def test_lookup_of_unknown_key_is_none_and_bad_keys_are_refused(store):
    assert store.lookup("b" * 64) is None
    with pytest.raises(ValueError, match="64 lowercase hex"):
        store.lookup("../../etc/passwd")
    with pytest.raises(StoreError, match="not in the store"):
        store.read("c" * 64)


def test_forget_drops_a_ref_but_keeps_its_content(store):
    art = Artifact({"x": np.arange(3)}, {"kind": "dict", "fields": {}})
    key = "c" * 64
    store.put(_manifest(key, art), {"out": art})
    assert store.forget(key) is True
    assert store.lookup(key) is None and store.has_content(art.digest)
    assert store.forget(key) is False


def test_unwritable_root_is_reported_before_work(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(StoreError, match="not writable"):
        Store(blocker / "store").check_writable()


def test_fsspec_url_root(tmp_path):
    s = Store(f"memory://reclothe-test-{os.getpid()}")
    s.check_writable()
    art = Artifact({"data": np.arange(4, dtype=np.int16)}, {"kind": "ndarray"})
    s.put(_manifest("d" * 64, art), {"out": art})
    assert s.lookup("d" * 64).outputs["out"] == art.digest
    np.testing.assert_array_equal(s.read(art.digest).arrays["data"], np.arange(4))
    assert list(s.iter_keys()) == ["d" * 64]


WRITER = textwrap.dedent(
    """
    import sys, numpy as np
    from store import Artifact, Store
    from tests.test_store import _manifest
    s = Store(sys.argv[1])
    arrays = {f"a{i:03d}": np.full((256, 1024), i, np.float32) for i in range(400)}  # 400 MiB, written slowly
    art = Artifact(arrays, {"kind": "dict", "fields": {}})
    print(art.digest, flush=True)
    s.put(_manifest("e" * 64, art), {"out": art})
    """
)


def test_a_writer_killed_mid_write_leaves_nothing_visible(store):
    p = subprocess.Popen([sys.executable, "-c", WRITER, store.url], cwd=ROOT, env=worker_env(), stdout=subprocess.PIPE, text=True)
    digest = p.stdout.readline().strip()
    tmp = os.path.join(store.url, "tmp")
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:  # wait until some arrays are on disk
        parts = [d for d in os.listdir(tmp) if d.startswith(digest)] if os.path.isdir(tmp) else []
        if parts and len(os.listdir(os.path.join(tmp, parts[0]))) > 20:
            break
        time.sleep(0.02)
    p.send_signal(signal.SIGKILL)
    p.wait()
    assert store.lookup("e" * 64) is None
    assert not store.has_content(digest)
    assert list(store.iter_contents()) == []
    rep = store.gc(grace_s=0)
    assert rep.tmp_removed >= 1 and os.listdir(tmp) == []
    # the next writer completes
    art = Artifact({"data": np.ones(3)}, {"kind": "ndarray"})
    store.put(_manifest("e" * 64, art), {"out": art})
    assert store.lookup("e" * 64).outputs["out"] == art.digest


def _concurrent_put(root: str, barrier, seed: int) -> str:
    s = Store(root)
    rng = np.random.default_rng(0)  # same content in every process
    art = Artifact({"data": rng.normal(size=(300, 300))}, {"kind": "ndarray"})
    barrier.wait()
    for _ in range(5):
        s.put(_manifest("f" * 64, art), {"out": art})
    return art.digest


def test_concurrent_writers_of_one_key(store):
    ctx = mp.get_context("spawn")
    with ctx.Manager() as m:
        barrier = m.Barrier(4)
        with ctx.Pool(4) as pool:
            digests = pool.starmap(_concurrent_put, [(store.url, barrier, i) for i in range(4)])
    assert len(set(digests)) == 1
    assert store.lookup("f" * 64).outputs["out"] == digests[0]
    assert store.read(digests[0]).digest == digests[0]
    assert list(store.iter_contents()) == [digests[0]]
    assert not [n for n in os.listdir(os.path.join(store.url, "tmp")) if not n.startswith("probe")]


def test_gc_removes_unreferenced_content_and_pruned_refs(store):
    kept = Artifact({"data": np.ones(2)}, {"kind": "ndarray"})
    old = Artifact({"data": np.zeros(2)}, {"kind": "ndarray"})
    orphan = Artifact({"data": np.full(2, 7.0)}, {"kind": "ndarray"})
    store.put(_manifest("1" * 64, kept), {"out": kept})
    store.put(_manifest("2" * 64, old), {"out": old})
    store.write_content(orphan)
    store.write_index("9" * 64, {"nodes": {"n": {"key": "1" * 64}}})
    assert store.gc(grace_s=3600).contents_removed == 0  # everything is young
    rep = store.gc(grace_s=0, dry_run=True)
    assert rep.contents_removed == 1 and store.has_content(orphan.digest)
    rep = store.gc(grace_s=0)
    assert rep.contents_removed == 1 and not store.has_content(orphan.digest)
    assert store.has_content(old.digest)  # still referenced by its ref
    rep = store.gc(grace_s=0, prune_refs=True)
    assert rep.refs_removed == 1 and store.lookup("2" * 64) is None and not store.has_content(old.digest)
    assert store.lookup("1" * 64) is not None and store.has_content(kept.digest)
