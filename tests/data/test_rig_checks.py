"""Tests for vtp_jax.data.rig_checks: each check fires on its broken rig, real rigs pass."""

import dataclasses

import numpy as np
import pytest

from vtp_jax.data.calibration import load_calibration
from vtp_jax.data.detections import FrameDetections
from vtp_jax.data.rig_checks import (PANOPTIC_M, Finding, RigCheckError, check_rig,
                                     panoptic_axis_change, raise_on_errors)
from vtp_jax.data.rigs import CAMPUS_SPACE, SHELF_SPACE, default_rig, project_points_np
from vtp_jax.data.shelf_campus import read_detections
from vtp_jax.geometry.cameras import stack_cameras


SPACES = {"shelf": SHELF_SPACE, "campus": CAMPUS_SPACE}


@pytest.fixture(params=["shelf", "campus"])
def rig(request, data_file):
    name = request.param
    return name, load_calibration(data_file(f"calibration/calibration_{name}.json"))


def _codes(findings, severity="error"):
    return {f.code for f in findings if f.severity == severity}


def _map(cams, **fields):
    return {n: dataclasses.replace(c, **{k: f(c) for k, f in fields.items()})
            for n, c in cams.items()}


def test_real_rigs_are_silent(rig):
    name, cams = rig
    assert check_rig(cams) == []
    assert check_rig(cams, space=SPACES[name]) == []
    assert check_rig(cams, space=(SPACES[name].center_mm, SPACES[name].size_mm)) == []
    assert check_rig(stack_cameras(list(cams.values()))) == []
    raise_on_errors(check_rig(cams))  # no error: returns quietly


def test_builtin_rig_is_silent():
    assert check_rig(default_rig(4)) == []


def test_real_shelf_detections_are_silent(data_file):
    cams = load_calibration(data_file("calibration/calibration_shelf.json"))
    dets = read_detections(data_file("voxelpose_fixtures/shelf/pred_shelf_maskrcnn_hrnet_coco.pkl"),
                           num_cameras=5)
    assert dets, "fixture holds no frames"
    assert check_rig(cams, detections=dets) == []
    assert check_rig(cams, detections=next(iter(dets.values()))) == []


@pytest.mark.parametrize("factor,code,hint", [(1e-3, "units_metres", "1000"),
                                               (0.1, "units_centimetres", "10")])
def test_units(rig, factor, code, hint):
    _, cams = rig
    findings = check_rig(_map(cams, T=lambda c: np.asarray(c.T) * factor))
    assert _codes(findings) == {code}
    message = next(f.message for f in findings if f.code == code)
    assert f"Multiply T by {hint}" in message
    with pytest.raises(RigCheckError, match=code):
        raise_on_errors(findings)


def _to_other_world(cams, to_new):
    """Re-expresses z-up cameras in a world with new = to_new @ old coordinates."""
    return _map(cams, R=lambda c: (np.asarray(c.R, np.float64) @ to_new.T).astype(np.float32),
                T=lambda c: (to_new @ np.asarray(c.T, np.float64)).astype(np.float32))


@pytest.mark.parametrize("to_world,up", [(PANOPTIC_M, "-y"), (PANOPTIC_M.T, "+y")])
def test_world_not_z_up_and_fix(rig, to_world, up):
    _, cams = rig
    broken = _to_other_world(cams, to_world)
    findings = check_rig(broken)
    assert _codes(findings) == {"world_not_z_up"}
    message = next(f.message for f in findings if f.code == "world_not_z_up")
    assert f"along world {up}" in message and "panoptic_axis_change" in message
    fixed = panoptic_axis_change(broken, up=up)
    assert check_rig(fixed) == []
    for name in cams:
        np.testing.assert_allclose(fixed[name].R, cams[name].R, atol=1e-6)
        np.testing.assert_allclose(fixed[name].T, cams[name].T, atol=1e-2)


def test_panoptic_axis_change_preserves_projections():
    # Independent of the z-up detector: a point and its image must not move.
    rng = np.random.default_rng(0)
    cams = default_rig(3)
    pts_old = rng.uniform(-3000, 3000, (50, 3))
    for up in ("-y", "+y"):
        new = panoptic_axis_change(cams, up=up, scale_to_mm=10.0)
        to_new = PANOPTIC_M.T if up == "-y" else PANOPTIC_M
        uv_old, front_old = project_points_np(cams, pts_old)
        # Lengths are scaled to mm too, so the same scene point is 10x farther in new units.
        uv_new, front_new = project_points_np(new, 10.0 * pts_old @ to_new.T)
        np.testing.assert_allclose(uv_new, uv_old, rtol=1e-4, atol=1e-2)
        np.testing.assert_array_equal(front_new, front_old)
    with pytest.raises(RigCheckError, match="up"):
        panoptic_axis_change(cams, up="z")


def test_camera_turned_around(rig):
    name, cams = rig
    turned = dict(cams)
    cam = cams["1"]
    # 180 degrees about the camera's own y axis: it now looks away from the space.
    turned["1"] = dataclasses.replace(
        cam, R=(np.diag([-1.0, 1.0, -1.0]) @ np.asarray(cam.R, np.float64)).astype(np.float32))
    for space in (None, SPACES[name]):
        findings = check_rig(turned, space=space)
        faces = [f for f in findings if f.code == "camera_faces_away"]
        assert [f.camera for f in faces] == ["1"], findings
        assert "'1'" in faces[0].message and "behind" in faces[0].message


def test_one_camera_only(rig):
    _, cams = rig
    findings = check_rig({"0": cams["0"]})
    assert _codes(findings) == {"too_few_views"}


@pytest.mark.parametrize("kind", ["normalised", "outside"])
def test_detections(rig, kind):
    name, cams = rig
    stacked = stack_cameras(list(cams.values()))
    # Good detections: a person at the space centre projected into every view.
    person = np.asarray(SPACES[name].center_mm) + np.stack(
        [np.zeros(17), np.zeros(17), np.linspace(-800, 800, 17)], -1)
    uv, _ = project_points_np(stacked, person)  # [V, 17, 2]
    names = list(cams)
    good = {n: np.concatenate([uv[v], np.ones((17, 1))], -1) for v, n in enumerate(names)}
    assert "detections" not in " ".join(_codes(check_rig(cams, detections=good)))
    bad = dict(good)
    w, h = np.asarray(cams["0"].image_wh)
    if kind == "normalised":
        bad["0"] = good["0"] / np.array([w, h, 1.0])
        code = "detections_normalised"
    else:
        bad["0"] = good["0"] * np.array([2.5, 2.5, 1.0]) + np.array([w, h, 0.0])
        code = "detections_outside_image"
    findings = check_rig(cams, detections=bad)
    hits = [f for f in findings if f.code == code]
    assert len(hits) == 1 and hits[0].camera == "0" and "'0'" in hits[0].message
    # The same through FrameDetections, with zero-score padding rows that must be ignored.
    poses = np.zeros((len(names), 2, 17, 3), np.float32)
    for v, n in enumerate(names):
        poses[v, 0] = bad[n]
    frame = FrameDetections(poses=poses, scores=np.ones((len(names), 2), np.float32),
                            count=np.full(len(names), 2, np.int32),
                            missing=np.zeros(len(names), bool))
    assert [f.camera for f in check_rig(cams, detections=frame) if f.code == code] == ["0"]


def test_bad_inputs_raise(rig):
    _, cams = rig
    with pytest.raises(RigCheckError, match="unknown cameras"):
        check_rig(cams, detections={"nope": np.zeros((17, 3))})
    with pytest.raises(RigCheckError, match="one per camera"):
        check_rig(cams, detections=[np.zeros((17, 3))])
    with pytest.raises(RigCheckError, match=r"\[\.\.\., 2\]"):
        check_rig(cams, detections={"0": np.ones((17, 4))})


def test_finding_str_and_raise_lists_all_errors():
    findings = [Finding("error", "a", "first"), Finding("warning", "b", "second"),
                Finding("error", "c", "third", camera="x")]
    assert str(findings[0]) == "[error] a: first"
    with pytest.raises(RigCheckError) as info:
        raise_on_errors(findings)
    assert "first" in str(info.value) and "third" in str(info.value)
    assert "second" not in str(info.value)
    raise_on_errors(findings[1:2])
