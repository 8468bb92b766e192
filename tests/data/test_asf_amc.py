"""ASF/AMC parser and forward kinematics: hand-computed chain, units, bad input, a real clip."""

import numpy as np
import pytest

from vtp_jax.data.mocap import asf_amc


ASF = """# tiny skeleton
:version 1.10
:name TEST
:units
  mass 1.0
  length 0.45
  angle deg
:root
   order TX TY TZ RX RY RZ
   axis XYZ
   position 0 0 0
   orientation 0 0 0
:bonedata
  begin
     id 1
     name a
     direction 0 1 0
     length 2
     axis 0 0 90 XYZ
    dof rx
    limits (-180.0 180.0)
  end
  begin
     id 2
     name b
     direction 2 0 0
     length 1
     axis 0 0 0 XYZ
    dof rz
    limits (-180.0 180.0)
  end
:hierarchy
  begin
    root a
    a b
  end
"""

AMC = """#!OML:ASF tiny.asf
:FULLY-SPECIFIED
:DEGREES
1
root 1 2 3 0 0 0
a 0
b 0
2
root 1 2 3 0 0 0
a 90
b 90
3
root 0 0 0 0 0 90
a 0
b 0
"""


def test_chain_known_answer_uses_the_bone_axis():
    skeleton = asf_amc.parse_asf(ASF)
    assert skeleton.names == ("a", "b") and skeleton.bones[1].parent == 0
    np.testing.assert_allclose(skeleton.metres_per_unit, 0.0254 / 0.45)
    motion = asf_amc.parse_amc(AMC, skeleton)
    pos = asf_amc.forward_kinematics(skeleton, motion)
    expected = np.array([
        [[1, 2, 3], [1, 4, 3], [2, 4, 3]],
        # a's rx is about its own x axis, which its axis (Rz 90) turns into global y: the
        # y-directed bone a does not move (a plain global Rx would tip it to +z); b's rz is
        # about a's frame, so b's +x goes to +y and then a's Ry(90) keeps +y.
        [[1, 2, 3], [1, 4, 3], [1, 5, 3]],
        [[0, 0, 0], [-2, 0, 0], [-2, 1, 0]],  # root Rz(90) turns +y into -x and +x into +y
    ])
    np.testing.assert_allclose(pos, expected, atol=1e-9)
    np.testing.assert_allclose(asf_amc.forward_kinematics(skeleton, motion, frames=[2]),
                               pos[[2]])


def test_radians_and_missing_bones_default_to_zero():
    skeleton = asf_amc.parse_asf(ASF.replace("angle deg", "angle rad"))
    motion = asf_amc.parse_amc("1\nroot 0 0 0 0 0 0\n2\nroot 0 0 0 0 0 %r\n" % (np.pi / 2),
                               skeleton)
    pos = asf_amc.forward_kinematics(skeleton, motion)
    np.testing.assert_allclose(pos[1, 2], [-2, 1, 0], atol=1e-9)


@pytest.mark.parametrize("asf_edit, amc_edit, message", [
    (lambda t: t.replace("axis 0 0 90 XYZ", "axis 0 0 90 XYW"), None, "axis order"),
    (lambda t: t.replace("dof rz", "dof rz l"), None, "dof 'l' not supported"),
    (lambda t: t.replace("    a b\n", "    a c\n"), None, "unknown bone 'c'"),
    (None, lambda t: t.replace("b 90", "b 90 1"), "expected 1 numbers"),
    (None, lambda t: t.replace("b 90", "q 90"), "bone 'q'"),
    (None, lambda t: t.replace("a 90", "a ninety"), "expected numbers"),
])
def test_bad_input_names_file_and_field(asf_edit, amc_edit, message):
    asf_text = asf_edit(ASF) if asf_edit else ASF
    with pytest.raises(asf_amc.AsfAmcError, match=message) as info:
        skeleton = asf_amc.parse_asf(asf_text, source="bad.asf")
        asf_amc.parse_amc(amc_edit(AMC) if amc_edit else AMC, skeleton, source="bad.amc")
    assert "bad.as" in str(info.value) or "bad.amc" in str(info.value)


def test_real_cmu_clip(data_file):
    skeleton = asf_amc.load_asf(data_file("mocap/cmu_asfamc/02/02.asf"))
    motion = asf_amc.load_amc(data_file("mocap/cmu_asfamc/02/02_01.amc"), skeleton)
    assert len(skeleton.bones) == 30 and motion.num_frames > 300
    pos = asf_amc.forward_kinematics(skeleton, motion, frames=slice(0, 60))
    pos = pos * skeleton.metres_per_unit  # [F, 31, 3] m, y up
    names = ("root",) + skeleton.names
    femur = np.linalg.norm(pos[:, names.index("lfemur")] - pos[:, names.index("lhipjoint")],
                           axis=-1)
    np.testing.assert_allclose(femur, skeleton.bones[skeleton.index("lfemur")].length
                               * skeleton.metres_per_unit, rtol=1e-9)
    assert 0.35 < femur[0] < 0.5
    # Upright: head end well above the toes, root about 1 m up.
    assert (pos[:, names.index("head"), 1] - pos[:, names.index("ltoes"), 1] > 1.3).all()
    assert 0.8 < np.median(pos[:, 0, 1]) < 1.1
