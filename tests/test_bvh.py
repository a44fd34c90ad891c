"""BVH: parsing, errors with line numbers, forward kinematics, retargeting onto the body."""

from __future__ import annotations

import numpy as np
import pytest

from schemas.errors import InputError
from tasks.body.joints import INDEX
from tasks.synth.bvh import BVHError, forward_kinematics, joint_map, parse_bvh, read_bvh, retarget
from tests.conftest import SHARED

# a T-posed Y-up skeleton facing +Z: hips, a spine, a left arm along +X
TPOSE = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation
  JOINT Spine
  {
    OFFSET 0 10 0
    CHANNELS 3 Zrotation Yrotation Xrotation
    JOINT LeftArm
    {
      OFFSET 5 5 0
      CHANNELS 3 Zrotation Yrotation Xrotation
      JOINT LeftForeArm
      {
        OFFSET 10 0 0
        CHANNELS 3 Zrotation Yrotation Xrotation
        End Site
        {
          OFFSET 10 0 0
        }
      }
    }
  }
  JOINT LeftUpLeg
  {
    OFFSET 3 0 0
    CHANNELS 3 Zrotation Yrotation Xrotation
    JOINT LeftLeg
    {
      OFFSET 0 -20 0
      CHANNELS 3 Zrotation Yrotation Xrotation
      JOINT LeftFoot
      {
        OFFSET 0 -20 0
        CHANNELS 3 Zrotation Yrotation Xrotation
      }
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.04
0 40 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0
5 40 0 0 0 0 0 0 0 90 0 0 0 0 0 0 0 0 0 0 0 0 0 0
"""


def test_parse_and_forward_kinematics():
    b = parse_bvh(TPOSE)
    assert b.names == ("Hips", "Spine", "LeftArm", "LeftForeArm", "LeftUpLeg", "LeftLeg", "LeftFoot")
    assert b.parents == (-1, 0, 1, 2, 0, 4, 5) and b.frames == 2 and b.frame_time == 0.04
    rot, pos = forward_kinematics(b)
    np.testing.assert_allclose(pos[0, 3], [15, 55, 0])  # the forearm: hips 40 up + spine 10 + arm (5, 5) + 10
    # frame 1: the arm is rotated +90 deg about Z at the shoulder: the forearm now points up (+Y)
    np.testing.assert_allclose(pos[1, 3] - pos[1, 2], [0, 10, 0], atol=1e-9)
    np.testing.assert_allclose(pos[1, 0], [5, 40, 0])


def line_of(text: str, needle: str) -> int:
    return next(i + 1 for i, l in enumerate(text.splitlines()) if needle in l)


BAD_CHANNELS = TPOSE.replace("CHANNELS 3 Zrotation Yrotation Xrotation\n    JOINT LeftArm", "CHANNELS 2 Zrotation\n    JOINT LeftArm")


@pytest.mark.parametrize("text,needle,msg", [
    ("HIER\n", "HIER", "expected HIERARCHY"),
    (TPOSE.replace("OFFSET 0 10 0", "OFFSET 0 ten 0"), "OFFSET 0 ten 0", "OFFSET needs 3 numbers"),
    (BAD_CHANNELS, "CHANNELS 2 Zrotation", "CHANNELS 2"),
    (TPOSE.replace("5 40 0 0", "5 40 0 x"), "5 40 0 x", "must be numbers"),
    (TPOSE.replace("0 40 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0", "0 40 0"), "0 40 0", "expected 24 channel values, got 3"),
])
def test_parse_errors_name_the_line(text, needle, msg):
    with pytest.raises(BVHError, match=msg) as e:
        parse_bvh(text, "t.bvh")
    line = line_of(text, needle)
    assert e.value.line == line and str(e.value).startswith(f"t.bvh:{line}:")
    assert isinstance(e.value, InputError)


def test_frame_count_mismatch():
    with pytest.raises(BVHError, match="header says 3 frames, the file has 2"):
        parse_bvh(TPOSE.replace("Frames: 2", "Frames: 3"), "t.bvh")


def test_retarget_raises_the_arm_like_the_capture(body):
    from tasks.body.model import Pose, Shape

    rest = body.forward(Shape(), [Pose.rest()]).joints[0]
    b = parse_bvh(TPOSE)
    assert set(joint_map(b)) == {"root", "spine03", "upperarm01.L", "lowerarm01.L", "upperleg01.L", "lowerleg01.L", "foot.L"}
    m = retarget(b, rest)
    assert m.rotvecs.shape == (2, len(INDEX), 3) and m.fps == pytest.approx(25)
    out = body.forward(Shape(), [Pose(np.zeros(3), m.rotvecs[0]), Pose(np.zeros(3), m.rotvecs[1])])
    sh, el, wr = (INDEX[n] for n in ("upperarm01.L", "lowerarm01.L", "wrist.L"))
    arm0 = out.joints[0, wr] - out.joints[0, el]
    arm1 = out.joints[1, wr] - out.joints[1, el]
    # frame 0: T-pose, the forearm horizontal to the body's left; frame 1: pointing up
    assert arm0[0] > 0.15 and abs(arm0[2]) < 0.05
    assert arm1[2] > 0.15 and abs(arm1[0]) < 0.05
    # the root moved 5 file units along +X: scaled by leg length to metres, along +X
    assert m.root[1, 0] > 0 and abs(m.root[1, 1]) < 1e-6


def test_real_captures_parse_and_retarget(body):
    from tasks.body.model import Pose, Shape

    folder = SHARED / "data" / "mocap"
    if not folder.exists():
        pytest.skip(f"{folder} is absent (development data lives beside the repository)")
    rest = body.forward(Shape(), [Pose.rest()]).joints[0]
    for path in sorted(folder.glob("*.bvh")):
        b = read_bvh(path)
        assert b.frames > 100
        m = retarget(b, rest, frames=np.arange(0, b.frames, max(1, b.frames // 20)))
        assert np.isfinite(m.rotvecs).all() and np.isfinite(m.root).all()
        assert {"root", "upperarm01.L", "upperleg01.R"} <= set(joint_map(b)), path.name
