"""The command line as a user meets it: help, runs, status, show, gc, eval, and bad input."""

from __future__ import annotations

import json
import re

import pytest
from typer.testing import CliRunner

from flows.cli import app
from tests.test_ingest import write_video

cli = CliRunner()


@pytest.fixture
def project(tmp_path, monkeypatch):
    """A user's project folder with one valid spec."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "sequences").mkdir()
    write_video(tmp_path / "clip.avi", 30)
    (tmp_path / "sequences" / "clip.yaml").write_text("name: clip\nsource: {kind: video, path: ../clip.avi}\n")
    return tmp_path


def run(*args):
    res = cli.invoke(app, list(args), catch_exceptions=False)
    return res.exit_code, res.output


def test_help_documents_every_command_with_an_example():
    code, out = run("--help")
    assert code == 0
    for cmd in ("augment", "preview", "status", "show", "gc", "eval", "sequences"):
        assert cmd in out
        c, text = run(cmd, "--help")
        assert c == 0 and "Example" in text, cmd


def test_augment_twice_second_is_all_cached_and_status_agrees(project):
    code, out = run("augment", "clip", "--scheduler", "sync", "-q")
    assert code == 0, out
    n = int(re.search(r"(\d+) nodes, 0 cached", out).group(1))
    code, out = run("augment", "clip", "--scheduler", "sync", "-q")
    assert code == 0 and f"{n} nodes, {n} cached, 0 computed" in out
    assert (project / "out" / "clip" / "ingest" / "contact_sheet.png").exists()
    assert json.loads((project / "out" / "clip" / "run.json").read_text())["cache_hits"] == n
    code, out = run("status", "clip", "--json")
    rows = json.loads(out)["tasks"]
    assert sum(r["cached"] for r in rows) == n and sum(r["stale"] + r["missing"] for r in rows) == 0


def test_status_before_any_run_and_explain_after_a_change(project):
    code, out = run("status", "clip", "--json")
    doc = json.loads(out)
    assert doc["tasks"][0]["missing"] == 1 and "ingest" in doc["blocked"]
    run("augment", "clip", "--scheduler", "sync", "-q")
    (project / "sequences" / "clip.yaml").write_text(
        "name: clip\nsource: {kind: video, path: ../clip.avi}\nintrinsics: {fx: 50, fy: 50, cx: 32, cy: 24}\n"
    )
    code, out = run("status", "clip", "--json")
    rows = {r["task"]: r for r in json.loads(out)["tasks"]}
    assert rows["make_camera"]["stale"] == 1 and rows["decode_video_frames"]["stale"] == 0
    code, out = run("status", "clip", "--explain", "ingest/camera")
    assert code == 0 and "params.intrinsics: None ->" in out and "'fx': 50.0" in out
    (project / "sequences" / "clip.yaml").write_text("name: clip\nsource: {kind: video, path: ../clip.avi}\nframes: {stop: 20}\n")
    code, out = run("status", "clip", "--explain", "ingest/contact_sheet")
    assert "stale - an input is not cached yet" in out and "ingest/decode/000000-000019: missing" in out
    assert "early cutoff" in out
    write_video(project / "clip.avi", 31)
    code, out = run("status", "clip", "--explain", "ingest/decode/000000-000023")
    assert "stale - its stage builds it only after" in out and "ingest/probe: stale" in out and "file 'video'" in out
    code, out = run("status", "clip", "--explain", "ingest/contact_sheet")
    assert "ingest/probe: stale" in out
    code, out = run("status", "clip", "--explain", "nope")
    assert code == 2 and "no node 'nope'" in out


def test_show_prints_manifest_and_lineage(project):
    run("augment", "clip", "--scheduler", "sync", "-q")
    from store import Store

    st = Store(project / ".reclothe" / "store")
    sheet_key = next(k for k in st.iter_keys() if st.manifest(k).node == "ingest/contact_sheet")
    code, out = run("show", sheet_key[:10])
    assert code == 0 and "tasks.ingest.contact:contact_sheet" in out and "<- frames[0]: ingest/decode/" in out
    assert "tasks.ingest.video:decode_video_frames" in out  # lineage goes upstream
    digest = st.lookup(sheet_key).outputs["out"]
    code, out = run("show", digest[:12])
    assert code == 0 and "array data: shape" in out
    assert run("show", "zz")[0] == 2
    assert run("show", "0123456789")[0] == 1


def test_gc_keeps_what_is_used(project):
    run("augment", "clip", "--scheduler", "sync", "-q")
    code, out = run("gc", "--grace", "0", "--prune")
    assert code == 0 and "0 contents" in out
    code, out = run("augment", "clip", "--scheduler", "sync", "-q")
    assert "0 computed" in out


def test_eval_json_is_one_flat_object(project):
    code, out = run("eval", "clip", "--stage", "ingest", "--json", "--scheduler", "sync")
    assert code == 0
    m = json.loads(out)
    assert m["frames"] == 30 and m["width"] == 64 and m["height"] == 48
    assert all(isinstance(v, (int, float)) for v in m.values())
    code, out = run("eval", "clip", "--json", "--scheduler", "sync")
    assert json.loads(out)["ingest.frames"] == 30


def test_eval_json_keeps_what_libraries_print_off_stdout(project, monkeypatch):
    import flows.pipeline

    real = flows.pipeline.evaluate

    def chatty(*args, **kwargs):
        print("Warp 1.20.1 initialized:")  # as warp announces itself on first use
        return real(*args, **kwargs)

    monkeypatch.setattr(flows.pipeline, "evaluate", chatty)
    res = cli.invoke(app, ["eval", "clip", "--stage", "ingest", "--json", "--scheduler", "sync"], catch_exceptions=False)
    assert res.exit_code == 0 and json.loads(res.stdout)["frames"] == 30
    assert "Warp" in res.stderr


def test_unknown_sequence_lists_known_ones(project):
    code, out = run("augment", "nosuch", "--scheduler", "sync")
    assert code == 2 and "unknown sequence 'nosuch'" in out and "Known sequences: clip" in out


def test_invalid_spec_exits_2_and_leaves_the_store_untouched(project):
    (project / "sequences" / "bad.yaml").write_text("name: bad\nsource: {kind: video, path: 7}\nframes: {step: 0}\n")
    code, out = run("augment", "bad", "--scheduler", "sync")
    assert code == 2 and "bad.yaml" in out and "frames.step" in out and "(got 0)" in out
    assert not (project / ".reclothe").exists()


def test_invalid_edits_exit_2_and_keep_the_store_as_it_was(project):
    run("augment", "clip", "--scheduler", "sync", "-q")
    store = project / ".reclothe" / "store"
    before = sorted(p.relative_to(store) for p in store.rglob("*"))
    (project / "sequences" / "clip.edits.yaml").write_text("mask_keyframes: [{frame: 0, rect: [0, 0, -1, 4]}]\n")
    code, out = run("augment", "clip", "--scheduler", "sync")
    assert code == 2 and "clip.edits.yaml" in out and "mask_keyframes.0" in out
    assert sorted(p.relative_to(store) for p in store.rglob("*")) == before


def test_bad_video_and_unwritable_store(project):
    (project / "junk.mp4").write_bytes(b"\x00" * 1000)
    code, out = run("augment", "--video", "junk.mp4", "--scheduler", "sync")
    assert code == 1 and "junk.mp4" in out and "OpenCV could not open it" in out
    code, out = run("augment", "--video", "missing.mp4")
    assert code == 2 and "missing.mp4" in out
    (project / "afile").write_text("")
    code, out = run("augment", "clip", "--store", "afile/store", "--scheduler", "sync")
    assert code == 2 and "not writable" in out
    code, out = run("augment", "clip", "--stage", "nope")
    assert code == 2 and "not a stage" in out


def test_warp_edits_are_written_replaced_and_removed(project):
    from flows import sequences as seqs

    assert run("edit", "fit", "clip", "--frame", "12")[0] == 0
    assert run("edit", "contour", "clip", "--frame", "12", "--garment", "10,20,10,60", "--actor", "8,20,8,61")[0] == 0
    assert run("edit", "contour", "clip", "--frame", "12", "--garment", "30,20,30,60", "--actor", "28,20,28,61")[0] == 0
    code, out = run("edit", "contour", "clip", "--frame", "12", "--garment", "11,20,11,60", "--actor", "9,20,9,61", "--index", "0")
    assert code == 0 and "contour pair 0 at frame 12" in out
    e = seqs.load("clip", project / "sequences").edits
    assert [k.frame for k in e.fit_keyframes] == [12]
    assert [p.garment[0][0] for p in e.contour_pairs] == [11.0, 30.0]
    code, out = run("edit", "contour", "clip", "--frame", "12", "--garment", "1,2,3", "--actor", "1,2,3,4")
    assert code == 2 and "--garment must be x0,y0,x1,y1" in out
    code, out = run("edit", "contour", "clip", "--frame", "12", "--garment", "1,2,3,4", "--actor", "1,2,3,4", "--index", "5")
    assert code == 2 and "has 2 contour pair(s)" in out
    assert run("edit", "fit", "clip", "--frame", "12", "--remove")[0] == 0
    code, out = run("edit", "fit", "clip", "--frame", "12", "--remove")
    assert code == 2 and "no fit keyframe at frame 12" in out
    assert seqs.load("clip", project / "sequences").edits.fit_keyframes == []
    code, out = run("augment", "clip", "--garment", "poncho", "--scheduler", "sync")
    assert code == 2 and "neither a built-in" in out
