"""Tests for the CPN (vtp_jax.models.cpn), the full VTPNet and the model registry."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vtp_jax.geometry.cameras import Camera, project_points, stack_cameras
from vtp_jax.geometry.transforms import image_to_heatmap
from vtp_jax.geometry.voxels import VoxelGrid
from vtp_jax.models.cpn import CuboidProposalNet
from vtp_jax.models.detector import VTPNet
from vtp_jax.models.prn import PoseRegressionNet
from vtp_jax.models.registry import get_model
from vtp_jax.models.vtp_head import vtp_head_preset


pytestmark = pytest.mark.usefixtures("fast_compiles")


J = 3
IMAGE_WH, INPUT_WH, HEATMAP_WH = (160, 128), (80, 64), (20, 16)
CAPTURE = VoxelGrid(center_mm=(0.0, 0.0, 800.0), size_mm=(4000.0, 4000.0, 2000.0),
                    shape=(16, 16, 8))
CUBE = VoxelGrid(center_mm=(0.0, 0.0, 0.0), size_mm=(2000.0, 2000.0, 2000.0), shape=(8, 8, 8))
TINY_V2V = (4, 4, 8, 8)


def _camera(angle):
    pos = np.array([5000.0 * np.cos(angle), 5000.0 * np.sin(angle), 1500.0])
    forward = np.array([0.0, 0.0, 800.0]) - pos
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    return Camera.create(R=np.stack([right, down, forward]), T=pos, fx=120.0, fy=120.0,
                         cx=80.0, cy=64.0, image_wh=IMAGE_WH)


CAMERAS = stack_cameras([_camera(0.3), _camera(1.9)])


def _heatmaps(people_mm):
    """[V, J, H, W] Gaussian heatmaps (sigma 1 heatmap px) of [P, J, 3] joints."""
    ys, xs = np.mgrid[:HEATMAP_WH[1], :HEATMAP_WH[0]]
    maps = np.zeros((2, J, HEATMAP_WH[1], HEATMAP_WH[0]), np.float32)
    for v in range(2):
        cam = jax.tree.map(lambda a: a[v], CAMERAS)
        with jax.numpy_rank_promotion("allow"):
            uv, _ = project_points(cam, jnp.asarray(people_mm.reshape(-1, 3)))
        uv_hm = np.asarray(image_to_heatmap(uv, cam.image_wh, INPUT_WH, HEATMAP_WH))
        for (u, w), j in zip(uv_hm, np.tile(np.arange(J), len(people_mm))):
            maps[v, j] = np.maximum(maps[v, j], np.exp(-((xs - u) ** 2 + (ys - w) ** 2) / 2))
    return jnp.asarray(maps)


PEOPLE = np.array([[[0.0, 0.0, 900.0], [100.0, 0.0, 1400.0], [0.0, 100.0, 300.0]],
                   [[1200.0, -800.0, 900.0], [1300.0, -800.0, 1400.0], [1200, -700, 300]]])
GT_ROOTS = jnp.asarray(np.concatenate([PEOPLE[:, 0], np.zeros((1, 3))]), jnp.float32)
GT_VALID = jnp.asarray([True, True, False])


def _net(**kw):
    head = vtp_head_preset("cpu-tiny", J, attention="dense")
    return VTPNet(head=head, capture_grid=CAPTURE, cube_grid=CUBE, input_wh=INPUT_WH,
                  max_proposals=4, cpn_widths=TINY_V2V, **kw)


def test_cpn_shapes_and_single_compile(getkey):
    cpn = CuboidProposalNet(grid=CAPTURE, input_wh=INPUT_WH, max_proposals=5, widths=TINY_V2V)
    heatmaps = _heatmaps(PEOPLE)
    variables = jax.jit(lambda k: cpn.init(k, heatmaps, CAMERAS, train=False))(getkey())
    traces = []

    @jax.jit
    def fn(v, h):
        traces.append(1)
        return cpn.apply(v, h, CAMERAS, train=False)

    out = fn(variables, heatmaps)
    out2 = fn(variables, heatmaps * 0.5)
    assert len(traces) == 1
    assert out.root_volume.shape == CAPTURE.shape
    assert out.centers_mm.shape == (5, 3) and out.scores.shape == (5,)
    assert out.valid.dtype == jnp.bool_ and out.index.shape == (5, 3)
    assert not np.allclose(out.root_volume, out2.root_volume)
    # Proposals are grid nodes of the capture grid.
    nodes = CAPTURE.coordinates_mm()[tuple(np.asarray(out.index).T)]
    np.testing.assert_allclose(out.centers_mm, nodes, atol=1e-2)


def test_cpn_refined_centres_are_the_refined_peaks_of_its_root_volume(getkey):
    from vtp_jax.ops.nms3d import refine_peaks

    heatmaps = _heatmaps(PEOPLE)
    plain = CuboidProposalNet(grid=CAPTURE, input_wh=INPUT_WH, max_proposals=5,
                              widths=TINY_V2V)
    refined = plain.clone(refine="gaussian")
    variables = jax.jit(lambda k: plain.init(k, heatmaps, CAMERAS, train=False))(
        getkey())  # the same parameters for both
    a = jax.jit(lambda v: plain.apply(v, heatmaps, CAMERAS, train=False))(variables)
    b = jax.jit(lambda v: refined.apply(v, heatmaps, CAMERAS, train=False))(variables)
    np.testing.assert_array_equal(a.index, b.index)
    np.testing.assert_array_equal(a.scores, b.scores)
    expected = jax.vmap(CAPTURE.voxel_to_world)(refine_peaks(a.root_volume, a.index))
    np.testing.assert_allclose(b.centers_mm, expected, atol=1e-3)
    pitch = np.asarray(CAPTURE.pitch_mm)
    assert np.all(np.abs(np.asarray(b.centers_mm - a.centers_mm)) <= pitch / 2 + 1e-3)
    net = _net(cpn_refine="gaussian")
    # jit: op-by-op execution of the whole net costs ~30 s of per-op compiles.
    out = jax.jit(lambda k: net.apply(net.init(k, heatmaps, CAMERAS, train=False), heatmaps,
                                      CAMERAS, train=False))(getkey())
    assert out["centers_mm"].shape == (4, 3)


def test_full_net_jit_train_and_eval(getkey):
    net = _net()
    heatmaps = _heatmaps(PEOPLE)
    variables = jax.jit(lambda k: net.init(k, heatmaps, CAMERAS, train=False))(getkey())
    traces = []

    @jax.jit
    def train_fn(v, h, key):
        traces.append(1)
        gumbel, dropout = jax.random.split(key)
        return net.apply(v, h, CAMERAS, train=True, gt_roots_mm=GT_ROOTS, gt_valid=GT_VALID,
                         rngs={"dropout": dropout, "gumbel": gumbel},
                         mutable=["batch_stats"])

    out, state = train_fn(variables, heatmaps, getkey())
    train_fn(variables, heatmaps, getkey())
    assert len(traces) == 1
    assert out["joints_mm"].shape == (4, J, 3)
    assert out["joint_volumes"].shape == (4, 8, 8, 8, J)
    assert out["root_volume"].shape == CAPTURE.shape
    # Training validity == matching within 500 mm of a GT root.
    d = np.linalg.norm(np.asarray(out["centers_mm"])[:, None] - PEOPLE[None, :, 0], axis=-1)
    np.testing.assert_array_equal(out["valid"], d.min(1) <= 500.0)
    np.testing.assert_array_equal(out["gt_index"], np.where(d.min(1) <= 500, d.argmin(1), -1))
    np.testing.assert_array_equal(np.asarray(out["joints_mm"])[~np.asarray(out["valid"])], 0.0)
    assert bool(jnp.all(jnp.isfinite(out["joints_mm"])))
    evaluated = jax.jit(lambda v, h: net.apply(v, h, CAMERAS, train=False))(
        {**variables, **state}, heatmaps)
    np.testing.assert_array_equal(evaluated["valid"], evaluated["scores"] > 0.1)
    assert "gt_index" not in evaluated


def test_gt_roots_as_proposals(getkey):
    net = _net(use_gt_roots=True)
    heatmaps = _heatmaps(PEOPLE)
    kw = dict(gt_roots_mm=GT_ROOTS, gt_valid=GT_VALID)
    variables = jax.jit(lambda k: net.init(k, heatmaps, CAMERAS, train=False, **kw))(getkey())
    assert "cpn" not in variables["params"]
    out = jax.jit(lambda v: net.apply(v, heatmaps, CAMERAS, train=False, **kw))(variables)
    assert out["root_volume"] is None
    np.testing.assert_array_equal(out["valid"], GT_VALID)
    np.testing.assert_allclose(out["centers_mm"], GT_ROOTS)
    np.testing.assert_array_equal(out["joints_mm"][2], 0.0)
    # The soft-argmax of a proposal lies inside its 2 m cube.
    offset = np.abs(np.asarray(out["joints_mm"])[:2] - np.asarray(GT_ROOTS)[:2, None])
    assert offset.max() <= 1000.0 + 1e-3
    with pytest.raises(ValueError, match="use_gt_roots"):
        net.init(getkey(), heatmaps, CAMERAS, train=False)


def test_registry():
    vtp = get_model("vtp", num_joints=J, head_preset="cpu-tiny", capture_grid=CAPTURE,
                    cube_grid=CUBE, input_wh=INPUT_WH)
    assert isinstance(vtp, VTPNet) and vtp.head.embed_dim == 32
    voxelpose = get_model("voxelpose", num_joints=J, capture_grid=CAPTURE, cube_grid=CUBE,
                          input_wh=INPUT_WH)
    assert isinstance(voxelpose.head, PoseRegressionNet)
    with pytest.raises(ValueError, match="unknown model"):
        get_model("resnet")
