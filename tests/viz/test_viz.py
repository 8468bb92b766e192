"""Tests for vtp_jax.viz: figures have the requested size and content, videos read back."""

import cv2
import numpy as np
import pytest

from vtp_jax.data.calibration import load_calibration
from vtp_jax.data.rigs import SHELF_SPACE, default_rig, project_points_np
from vtp_jax.geometry.space import grid_for_space
from vtp_jax.viz import (draw_overlays, plot_scene, plot_volume_slices, save_overlay_grid,
                         skeleton_bones, write_video)
from vtp_jax.viz.overlays import CANVAS_GREY, VizError
from vtp_jax.viz.scene3d import frustum_corners


def _person(num_joints, center=(0.0, 0.0)):
    """A crude upright [J, 3] person (mm): joints spread over a 400 x 1700 mm box."""
    t = np.linspace(0.0, 1.0, num_joints)
    return np.stack([center[0] + 200 * np.cos(7 * t), center[1] + 200 * np.sin(7 * t),
                     100 + 1600 * t], -1)


def _small_rig(num=3):
    return default_rig(num, image_wh=(320, 240), focal_px=310.0)


def _read(path):
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert img is not None, path
    return img


@pytest.mark.parametrize("num_joints", [17, 14])
def test_plot_scene_size_and_content(tmp_path, num_joints):
    poses = np.stack([_person(num_joints), _person(num_joints, (1500.0, -800.0))])
    path = plot_scene(tmp_path / "scene.png", _small_rig(), space=SHELF_SPACE, poses_mm=poses,
                      gt_poses_mm=poses + 50.0, size_px=(640, 480), title="t")
    img = _read(path)
    assert img.shape == (480, 640, 3)
    assert img.std() > 0
    # Saturated colours come only from cameras (blue/red) and skeletons.
    hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
    assert (hsv[..., 1] > 150).mean() > 0.002


def test_plot_scene_real_calibration_and_dict(tmp_path, data_file):
    cams = load_calibration(data_file("calibration/calibration_shelf.json"))
    path = plot_scene(tmp_path / "shelf.png", cams, space=(SHELF_SPACE.center_mm,
                                                           SHELF_SPACE.size_mm),
                      size_px=(500, 400))
    img = _read(path)
    assert img.shape == (400, 500, 3) and img.std() > 0


def test_frustum_corners_project_to_image_corners():
    cams = _small_rig(2)
    corners = frustum_corners(cams, depth_mm=1234.0)  # [V, 4, 3]
    for v in range(2):
        uv, in_front = project_points_np(cams, corners[v])
        np.testing.assert_allclose(uv[v], [[0, 0], [320, 0], [320, 240], [0, 240]], atol=1e-3)
        depth = np.einsum("j,nj->n", np.asarray(cams.R)[v, 2], corners[v] - cams.T[v])
        np.testing.assert_allclose(depth, 1234.0, rtol=1e-5)


def test_draw_overlays_blank_canvas_marks_projected_joints():
    cams = _small_rig(3)
    pose = _person(17)
    overlays = draw_overlays(cams, pose)
    assert len(overlays) == 3
    uv, in_front = project_points_np(cams, pose)
    for v, img in enumerate(overlays):
        assert img.shape == (240, 320, 3) and img.dtype == np.uint8 and img.std() > 0
        # Every visible joint is covered by a coloured (non-grey) dot.
        for j in np.flatnonzero(in_front[v]):
            u, w = np.round(uv[v, j]).astype(int)
            if 2 <= u < 318 and 2 <= w < 238:
                px = img[w, u].astype(int)
                assert np.ptp(px) > 60, (v, j, px)
        # Far from any joint the canvas stays plain grey.
        corner = img[-20:, -20:]
        assert np.all(corner == CANVAS_GREY)


def test_draw_overlays_on_images_with_gt(tmp_path):
    cams = _small_rig(2)
    base = np.full((240, 320, 3), 200, np.uint8)
    cv2.imwrite(str(tmp_path / "v1.png"), base)
    pose = _person(14)
    out = draw_overlays(cams, pose[None], images=[base, tmp_path / "v1.png"], gt=pose + 30.0)
    assert all(o.shape == (240, 320, 3) for o in out)
    assert np.any(np.all(out[0] == 255, axis=-1))  # white GT strokes / camera label
    assert np.all(base == 200)  # input image not modified
    # A person entirely behind the cameras draws nothing but the label.
    behind = draw_overlays(cams, pose + np.array([0.0, 0.0, 1e6]))
    assert all((b != CANVAS_GREY).mean() < 0.02 for b in behind)


def test_save_overlay_grid(tmp_path):
    tiles = [np.full((60, 80, 3), 40 * i, np.uint8) for i in range(1, 6)]
    tiles[1] = np.full((30, 40, 3), 90, np.uint8)  # scaled to 80 x 60
    path = save_overlay_grid(tmp_path / "grid.png", tiles, cols=2)
    img = _read(path)
    assert img.shape == (3 * 60, 2 * 80, 3)
    assert np.all(img[0:60, 0:80] == 40) and np.all(img[60:120, 80:160] == 160)
    assert np.all(img[0:60, 80:160] == 90)
    assert np.all(img[120:, 80:] == 0)  # empty cell


def test_plot_volume_slices(tmp_path):
    grid = grid_for_space((0.0, 0.0, 1000.0), (4000.0, 3000.0, 2000.0), 250.0)
    pts = np.asarray(grid.coordinates_mm())
    vol = np.exp(-np.sum((pts - np.array([500.0, -300.0, 900.0])) ** 2, -1) / (2 * 300.0 ** 2))
    path = plot_volume_slices(tmp_path / "v.png", vol, grid=grid, num_slices=3)
    img = _read(path)
    assert img.shape == (340, 320 * 4 + 80, 3) and img.std() > 0
    joints = np.stack([vol, vol[::-1]])  # [J, X, Y, Z]
    for kwargs in ({"joint": 1, "axis": "x"}, {"axis": "y", "num_slices": 0}):
        p = plot_volume_slices(tmp_path / "j.png", joints, size_px=(600, 300), **kwargs)
        img = _read(p)
        assert img.shape == (300, 600, 3) and img.std() > 0


def test_write_video_round_trip(tmp_path):
    frames = [np.full((64, 96, 3), 10 * i, np.uint8) for i in range(7)]
    frames[3] = cv2.cvtColor(frames[3], cv2.COLOR_BGR2GRAY)
    path = write_video(tmp_path / "out.mp4", frames, fps=5)
    cap = cv2.VideoCapture(str(path))
    assert cap.isOpened()
    read = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        read.append(frame)
    cap.release()
    assert len(read) == 7
    assert read[0].shape == (64, 96, 3)
    # mp4v is lossy: the brightness ramp survives within a few levels.
    np.testing.assert_allclose([f.mean() for f in read], [10.0 * i for i in range(7)], atol=4)


def test_bad_inputs_raise(tmp_path):
    cams = _small_rig(2)
    with pytest.raises(VizError, match="J = 15"):
        draw_overlays(cams, np.zeros((1, 15, 3)))
    with pytest.raises(VizError, match="one image per camera"):
        draw_overlays(cams, _person(17), images=[np.zeros((240, 320, 3), np.uint8)])
    with pytest.raises(VizError, match="image_wh"):
        draw_overlays(cams, _person(17), images=[np.zeros((10, 10, 3), np.uint8)] * 2)
    with pytest.raises(VizError, match="cannot read"):
        draw_overlays(cams, _person(17), images=[tmp_path / "missing.png"] * 2)
    with pytest.raises(VizError, match="volume"):
        plot_volume_slices(tmp_path / "x.png", np.zeros((4, 4)))
    with pytest.raises(VizError, match="axis"):
        plot_volume_slices(tmp_path / "x.png", np.zeros((4, 4, 4)), axis="w")
    with pytest.raises(VizError, match="frame 1"):
        write_video(tmp_path / "x.mp4", [np.zeros((8, 8, 3), np.uint8),
                                         np.zeros((9, 8, 3), np.uint8)])
    with pytest.raises(VizError, match="space"):
        plot_scene(tmp_path / "s.png", cams, space=((0, 0), (1, 1)))
    assert len(skeleton_bones(17)) > len(skeleton_bones(14)) > 9
