"""The body model wrapper: shapes, poses, limits, monotone phenotypes, errors that name the input."""

from __future__ import annotations

import numpy as np
import pytest

from schemas.errors import InputError
from tasks.body.joints import JOINT_LIMITS, MAJOR_JOINTS, clamp_to_limits, joint_index, within_limits
from tasks.body.model import Pose, Shape

pytestmark = pytest.mark.body


def stature(body, shape):
    v = body.forward(shape, [Pose.rest()]).vertices[0]
    return float(v[:, 2].max() - v[:, 2].min())


def volume(body, shape):
    v = body.forward(shape, [Pose.rest()]).vertices[0].astype(np.float64)
    a, b, c = (v[body.faces[:, k]] for k in range(3))
    return abs(float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum()) / 6.0)


def test_forward_shapes_units_and_determinism(body):
    out = body.forward(Shape(), [Pose.rest(), Pose.rest()])
    V = body.V
    assert out.vertices.shape == (2, V, 3) and out.vertices.dtype == np.float32
    assert out.normals.shape == (2, V, 3) and out.joints.shape == (2, len(MAJOR_JOINTS), 3)
    assert body.faces.shape[1] == 3 and body.faces.dtype == np.int32 and body.faces.max() < V
    np.testing.assert_allclose(np.linalg.norm(out.normals[0], axis=1), 1.0, atol=1e-4)
    assert 1.5 < stature(body, Shape()) < 1.8  # the default teen is ~1.62 m
    np.testing.assert_allclose(out.joints[0, 0], 0.0, atol=1e-5)  # pelvis at the origin
    once = body.forward(Shape(), [Pose.rest()])
    again = body.forward(Shape(), [Pose.rest()])
    assert again.vertices.tobytes() == once.vertices.tobytes()  # same call, same bytes
    # normals point outward: the top of the head's normal points up
    top = int(np.argmax(out.vertices[0, :, 2]))
    assert out.normals[0, top, 2] > 0.8


def test_height_and_weight_change_stature_and_volume_monotonically(body):
    heights = [stature(body, Shape(macro={"height": h})) for h in (0.1, 0.5, 0.9)]
    assert heights[0] < heights[1] < heights[2] and heights[2] - heights[0] > 0.5
    vols = [volume(body, Shape(macro={"weight": w})) for w in (0.1, 0.5, 0.9)]
    assert vols[0] < vols[1] < vols[2]
    # a MICRO change acts locally: wider hips, same stature
    wide = Shape(micro={"hip-scale-horiz-incr": 1.0})
    assert abs(stature(body, wide) - stature(body, Shape())) < 0.01
    vw = body.forward(wide, [Pose.rest()]).vertices[0]
    v0 = body.forward(Shape(), [Pose.rest()]).vertices[0]
    hips = np.isin(body.body_part, [joint_index("root"), joint_index("spine05")])
    assert np.ptp(vw[hips, 0]) > np.ptp(v0[hips, 0]) + 0.01


def test_root_translation_and_rotation(body):
    base = body.forward(Shape(), [Pose.rest()]).vertices[0]
    moved = body.forward(Shape(), [Pose(np.array([0.5, -1.0, 2.0]), np.zeros((len(MAJOR_JOINTS), 3)))]).vertices[0]
    np.testing.assert_allclose(moved - base, np.broadcast_to([0.5, -1.0, 2.0], base.shape), atol=1e-4)
    turned = body.forward(Shape(), [Pose.from_joints({"root": [0, 0, np.pi / 2]})]).vertices[0]
    np.testing.assert_allclose(turned[:, 0], -base[:, 1], atol=1e-4)  # +90 deg about Z: x' = -y
    np.testing.assert_allclose(turned[:, 2], base[:, 2], atol=1e-4)


def test_knee_flexion_moves_the_foot_back_and_up(body):
    rest = body.forward(Shape(), [Pose.rest()]).joints[0]
    bent = body.forward(Shape(), [Pose.from_joints({"lowerleg01.L": [1.2, 0, 0]})]).joints[0]
    f = joint_index("foot.L")
    assert bent[f, 1] > rest[f, 1] + 0.2 and bent[f, 2] > rest[f, 2] + 0.1
    np.testing.assert_allclose(bent[joint_index("foot.R")], rest[joint_index("foot.R")], atol=1e-5)


def test_batched_equals_one_by_one(body):
    poses = [Pose.from_joints({"upperarm01.L": [0, -a, 0]}) for a in (0.0, 0.7, 1.4)]
    batch = body.forward(Shape(), poses).vertices
    for i, p in enumerate(poses):
        np.testing.assert_allclose(body.forward(Shape(), [p]).vertices[0], batch[i], atol=1e-5)


def test_body_parts_and_vertex_groups(body):
    parts = body.body_part
    assert parts.shape == (body.V,)
    assert set(np.unique(parts)) == set(range(len(MAJOR_JOINTS)))
    v = body.forward(Shape(), [Pose.rest()]).vertices[0]
    assert v[parts == joint_index("head"), 2].mean() > 0.5
    assert v[parts == joint_index("foot.L"), 2].mean() < -0.7 and v[parts == joint_index("foot.L"), 0].mean() > 0
    groups = body.vertex_groups
    assert groups["body"].sum() > 0.9 * body.V
    assert (v[groups["Left"], 0] > -0.01).mean() > 0.95  # MakeHuman's "Left" is +X


def test_bad_input_names_what_is_valid():
    with pytest.raises(InputError, match=r"unknown joint 'elbow.L'; valid joints are root, spine05"):
        Pose.from_joints({"elbow.L": [0, 0, 0]})
    with pytest.raises(ValueError, match=r"height=1.5 is outside anny's range \[0, 1\]"):
        Shape(macro={"height": 1.5})
    with pytest.raises(ValueError, match="unknown phenotype 'size'"):
        Shape(macro={"size": 0.5})
    with pytest.raises(ValueError, match=r"outside \[-1, 1\]"):
        Shape(micro={"measure-waist-circ-incr": 2.0})
    with pytest.raises(InputError, match=r"rotvecs must have shape \(22, 3\)"):
        Pose(np.zeros(3), np.zeros((21, 3)))


def test_joint_limits_mirror_and_clamp():
    L, R = joint_index("upperarm01.L"), joint_index("upperarm01.R")
    np.testing.assert_array_equal(JOINT_LIMITS[L, 0], JOINT_LIMITS[R, 0])
    np.testing.assert_array_equal(JOINT_LIMITS[L, 1], -JOINT_LIMITS[R, 1, ::-1])
    r = np.zeros((len(MAJOR_JOINTS), 3), np.float32)
    r[joint_index("lowerleg01.L"), 0] = -2.0  # a knee bent backwards
    assert not within_limits(r)[joint_index("lowerleg01.L")]
    c = clamp_to_limits(r)
    assert within_limits(c).all() and c[joint_index("lowerleg01.L"), 0] == JOINT_LIMITS[joint_index("lowerleg01.L"), 0, 0]
