"""Specs and edits: YAML loading and errors that name file, field and value."""

from __future__ import annotations

import pytest

from schemas.edits import Edits, MaskKeyframe, PoseKeyframe
from schemas.errors import SpecError
from schemas.sequence import FrameRange, Intrinsics, SequenceSpec, SyntheticSource, VideoSource
from schemas.yamlio import dump_yaml, load_yaml, parse_yaml


def test_sequence_spec_kinds():
    v = parse_yaml("name: a\nsource: {kind: video, path: clip.mp4}\nframes: {start: 2, stop: 10}\n", SequenceSpec)
    assert isinstance(v.source, VideoSource) and v.frames.indices(8) == [2, 3, 4, 5, 6, 7]
    s = parse_yaml("name: yoga\nsource: {kind: synthetic, recipe: yoga, params: {frames: 30}}\n", SequenceSpec)
    assert isinstance(s.source, SyntheticSource) and s.source.params == {"frames": 30}
    assert parse_yaml(dump_yaml(s), SequenceSpec) == s


def test_spec_error_names_file_field_and_value(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("name: bad\nsource: {kind: video, path: x.mp4}\nframes: {start: -3}\nfps: 0\n")
    with pytest.raises(SpecError) as e:
        load_yaml(p, SequenceSpec)
    msg = str(e.value)
    assert str(p) in msg and "frames.start" in msg and "-3" in msg and "fps" in msg
    assert e.value.exit_code == 2


def test_unknown_fields_and_kinds_are_refused():
    with pytest.raises(SpecError, match="sourse"):
        parse_yaml("name: a\nsourse: {}\nsource: {kind: video, path: x}\n", SequenceSpec)
    with pytest.raises(SpecError, match="source"):
        parse_yaml("name: a\nsource: {kind: webcam, path: x}\n", SequenceSpec)


def test_yaml_syntax_error_says_where(tmp_path):
    with pytest.raises(SpecError, match=r"line \d+, column \d+: not valid YAML"):
        parse_yaml("name: a\nsource: {kind: [\n", SequenceSpec, source="x.yaml")


def test_frame_range_and_intrinsics_validation():
    with pytest.raises(ValueError, match="greater than start"):
        FrameRange(start=5, stop=5)
    assert Intrinsics.default_for(100, 50).cx == 50.0


def test_edits_round_trip_and_validation(tmp_path):
    text = (
        "pose_keyframes:\n  - {frame: 0, preset: a_pose, joints: {upperarm01.L: [0, -1.05, 0]}}\n"
        "mask_keyframes:\n  - {frame: 0, mask: m.png}\n  - {frame: 40, rect: [1, 2, 30, 40]}\n"
        "contour_pairs:\n  - {frame: 3, garment: [[1, 2], [3, 4]], actor: [[1, 2], [3, 5]]}\n"
        "fit_keyframes: [{frame: 3}]\n"
    )
    e = parse_yaml(text, Edits)
    assert e.keyframes("mask_keyframes") == [0, 40] and e.at("pose_keyframes", 0)[0].preset == "a_pose"
    assert parse_yaml(dump_yaml(e), Edits) == e
    e2 = e.with_edit("mask_keyframes", MaskKeyframe(frame=40, mask="n.png"))
    assert [k.mask for k in e2.mask_keyframes] == ["m.png", "n.png"]
    with pytest.raises(SpecError, match=r"mask_keyframes.*frame\(s\) \[0\] given more than once"):
        parse_yaml("mask_keyframes: [{frame: 0, mask: a.png}, {frame: 0, mask: b.png}]", Edits)
    with pytest.raises(SpecError, match="rect must have"):
        parse_yaml("mask_keyframes: [{frame: 0, rect: [0, 0, 0, 5]}]", Edits)
    with pytest.raises(SpecError, match="needs `mask`"):
        parse_yaml("mask_keyframes: [{frame: 1}]", Edits)
    with pytest.raises(ValueError, match="needs a preset"):
        PoseKeyframe(frame=1)
    with pytest.raises(ValueError, match="unknown edit kind"):
        e.keyframes("poses")
