"""BVH parser and forward kinematics: hand-computed chains, conventions, bad input, real files."""

import numpy as np
import pytest

from vtp_jax.data.mocap import bvh
from vtp_jax.data.mocap import layouts


CHAIN = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Knee
  {
    OFFSET 0 1 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0 2 0
    }
  }
}
MOTION
Frames: 3
Frame Time: 0.5
1 2 3 0 0 0 0 0 0
1 2 3 90 0 0 0 0 0
0 0 0 90 0 0 0 90 0
"""


def _rx(a):
    c, s = np.cos(np.radians(a)), np.sin(np.radians(a))
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a):
    c, s = np.cos(np.radians(a)), np.sin(np.radians(a))
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rz(a):
    c, s = np.cos(np.radians(a)), np.sin(np.radians(a))
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def test_two_bone_chain_known_answer():
    clip = bvh.parse_bvh(CHAIN)
    assert clip.names == ("Hips", "Knee", "Knee_End")
    assert clip.parents.tolist() == [-1, 0, 1]
    assert clip.num_frames == 3 and clip.fps == 2.0
    pos = bvh.forward_kinematics(clip)
    expected = np.array([
        [[1, 2, 3], [1, 3, 3], [1, 5, 3]],      # rest: straight up the y axis
        [[1, 2, 3], [0, 2, 3], [-2, 2, 3]],     # root Rz(90) turns +y into -x
        [[0, 0, 0], [-1, 0, 0], [-1, 0, 2]],    # then the knee's Rx(90) turns the shin to +z
    ], float)
    np.testing.assert_allclose(pos, expected, atol=1e-9)


def test_rotation_order_is_intrinsic_in_listed_order():
    rng = np.random.default_rng(0)
    angles = rng.uniform(-170, 170, size=(4, 3))
    offset = np.array([0.3, -1.2, 0.7])
    for order in ("ZXY", "ZYX", "XYZ", "YZX"):
        text = CHAIN.replace("Zrotation Xrotation Yrotation", " ".join(
            f"{a}rotation" for a in order)).replace("OFFSET 0 1 0", "OFFSET 0 0 0").replace(
            "OFFSET 0 2 0", "OFFSET " + " ".join(map(str, offset)))
        lines = text.splitlines()[:-3]
        lines[-1] = "Frame Time: 0.1"
        lines[-2] = "Frames: 4"
        lines += [" ".join(["0"] * 6 + [str(v) for v in a]) for a in angles]
        pos = bvh.forward_kinematics(bvh.parse_bvh("\n".join(lines)), joints=["Knee_End"])
        mats = {"X": _rx, "Y": _ry, "Z": _rz}
        for f, a in enumerate(angles):
            rot = mats[order[0]](a[0]) @ mats[order[1]](a[1]) @ mats[order[2]](a[2])
            np.testing.assert_allclose(pos[f, 0], rot @ offset, atol=1e-9)


def test_position_channels_replace_offset_and_subset_matches():
    text = CHAIN.replace("CHANNELS 3 Zrotation Xrotation Yrotation",
                         "CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation")
    lines = text.splitlines()[:-3] + ["0 0 0 0 0 0 0 5 0 0 0 0", "0 0 0 0 0 0 1 1 0 0 0 90",
                                      "0 0 0 0 0 0 0 1 0 0 0 0"]
    clip = bvh.parse_bvh("\n".join(lines))
    pos = bvh.forward_kinematics(clip)
    np.testing.assert_allclose(pos[0, 1], [0, 5, 0])  # channel value, not offset + value
    np.testing.assert_allclose(pos[1, 1:], [[1, 1, 0], [1, 3, 0]], atol=1e-9)  # Ry keeps +y
    np.testing.assert_allclose(bvh.forward_kinematics(clip, ["Knee_End", "Hips"], frames=[2, 0]),
                               pos[[2, 0]][:, [2, 0]])


@pytest.mark.parametrize("edit, message", [
    (lambda t: t.replace("0 0 0 90 0 0 0 90 0", "0 0 0 90 0 0 0 90"), "expected 3 frames"),
    (lambda t: t.replace("Zrotation Xrotation Yrotation\n", "Zrotation Xrotation Wrotation\n"),
     "unknown channel"),
    (lambda t: t.replace("MOTION", "MOTON"), "no MOTION"),
    (lambda t: t.replace("OFFSET 0 1 0", "OFFSET 0 one 0"), "OFFSET value"),
    (lambda t: t.replace("Frame Time: 0.5", "Frame Time: abc"), "Frame Time"),
    (lambda t: t.replace("1 2 3 0 0 0 0 0 0", "1 2 3 0 0 0 0 0 x"), "non-numeric"),
])
def test_bad_input_names_file_and_field(edit, message):
    with pytest.raises(bvh.BvhError, match=message) as info:
        bvh.parse_bvh(edit(CHAIN), source="bad.bvh")
    assert "bad.bvh" in str(info.value)


# One real file per BVH layout (first frames only).
REAL_FILES = {
    "cmu_cgspeed_bvh": "mocap/cmu_bvh/cgspeed/16_11.bvh",
    "cmu_scaled_bvh": "mocap/cmu_bvh/scaled_131_01.bvh",
    "iclone_rig": "mocap/cmu_bvh/iclone_rig/007/007_04.bvh",
    "bandai_namco": "mocap/bandai_namco_bvh/dataset-1/data/dataset-1_walk_normal_001.bvh",
}


@pytest.mark.parametrize("layout_name", sorted(REAL_FILES))
def test_real_file_parses_and_layout_is_detected(data_file, layout_name):
    clip = bvh.load_bvh(data_file(REAL_FILES[layout_name]))
    assert clip.num_frames > 100 and clip.motion.shape[1] == sum(map(len, clip.channels))
    assert layouts.detect_layout(clip.names).name == layout_name
    pos = bvh.forward_kinematics(clip, frames=slice(0, 20))
    assert pos.shape == (20, len(clip.names), 3) and np.isfinite(pos).all()
    # Bones keep their length under any rotation: FK distance == |OFFSET| for offset-only joints.
    plain = [j for j, ch in enumerate(clip.channels) if not any("position" in c for c in ch)
             and clip.parents[j] >= 0]
    bone = np.linalg.norm(pos[:, plain] - pos[:, clip.parents[plain]], axis=-1)  # [F, J']
    np.testing.assert_allclose(bone, np.broadcast_to(
        np.linalg.norm(clip.offsets[plain], axis=-1), bone.shape), rtol=1e-6, atol=1e-6)


def test_unknown_layout_is_reported():
    with pytest.raises(layouts.LayoutError, match="tiny.bvh.*no known layout"):
        layouts.detect_layout(bvh.parse_bvh(CHAIN).names, source="tiny.bvh")
