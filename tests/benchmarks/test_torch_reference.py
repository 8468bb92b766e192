"""The PyTorch reference of benchmarks/torch_reference.py agrees with the JAX modules.

Skipped cleanly when the optional ``bench-torch`` extra (torch, sinkhorn-transformer) is
not installed. The head checks need ``vtp_jax.models.vtp_head`` (and its attention).
"""

import pathlib
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("sinkhorn_transformer")

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2] / "benchmarks"))
import torch_reference as tr  # noqa: E402

from vtp_jax.geometry.voxels import VoxelGrid  # noqa: E402
from vtp_jax.models.layers import count_params  # noqa: E402
from vtp_jax.models.v2v import V2VNet  # noqa: E402
from vtp_jax.ops.nms3d import nms_topk  # noqa: E402
from vtp_jax.ops.soft_argmax import soft_argmax  # noqa: E402

J = 17
# The paper readings (convs before the embedding, residual conv block) at cpu-tiny size.
PAPER_TINY = dict(cube_shape=(8, 8, 8), embed_dim=32, bucket_size=32, conv_widths=(16, 32))


def _jax_head_params(preset):
    from vtp_jax.models.vtp_head import VTP_HEAD_PRESETS, vtp_head_preset

    head = vtp_head_preset(preset, J)
    shape = VTP_HEAD_PRESETS[preset]["cube_shape"]
    variables = jax.eval_shape(lambda k: head.init(k, jnp.zeros((1, *shape, J)),
                                                   jnp.ones(1, bool), train=False),
                               jax.random.key(0))
    return count_params(variables["params"])


@pytest.mark.parametrize("preset", ["cpu-tiny", "cpu-small", "released", "paper"])
def test_head_parameter_counts_agree(preset):
    torch_count = tr.count_params(tr.torch_head_preset(preset, J))
    jax_count = _jax_head_params(preset)
    print(f"{preset}: jax {jax_count} torch {torch_count}")
    assert jax_count == torch_count


def test_paper_readings_parameter_counts_agree_at_tiny_size():
    from vtp_jax.models.vtp_head import vtp_head_preset

    head = vtp_head_preset("paper", J, **PAPER_TINY)
    variables = jax.eval_shape(lambda k: head.init(k, jnp.zeros((1, 8, 8, 8, J)),
                                                   jnp.ones(1, bool), train=False),
                               jax.random.key(0))
    assert count_params(variables["params"]) == tr.count_params(
        tr.torch_head_preset("paper", J, **PAPER_TINY))


def test_released_head_size_matches_protocols():
    # PROTOCOLS 2.6: about 8.89 M parameters for J = 17, 6.912 M of them the position embedding.
    head = tr.torch_head_preset("released", J)
    assert head.position_embedding.numel() == 27000 * 256
    assert abs(tr.count_params(head) - 8.89e6) < 0.01e6


@pytest.mark.parametrize("preset,overrides", [("cpu-tiny", {}), ("paper", PAPER_TINY)])
def test_torch_head_forward_shape(preset, overrides):
    torch.manual_seed(0)
    head = tr.torch_head_preset(preset, J, **overrides)
    cubes = torch.rand(2, J, 8, 8, 8)
    head.train()
    out = head(cubes)
    assert out.shape == (2, J, 8, 8, 8)
    assert bool((out >= 0).all())  # ReLU decoder
    out.sum().backward()
    assert head.position_embedding.grad is not None
    head.eval()
    with torch.inference_mode():
        assert head(cubes[:1]).shape == (1, J, 8, 8, 8)


def test_torch_head_preset_bad_name():
    with pytest.raises(ValueError, match="unknown preset"):
        tr.torch_head_preset("nope", J)


def test_soft_argmax_matches_jax():
    rng = np.random.default_rng(0)
    vol = rng.uniform(size=(2, 3, 4, 5, 6)).astype(np.float32) * 0.05
    grid = VoxelGrid((100.0, -50.0, 800.0), (2000.0, 1500.0, 1000.0), (4, 5, 6))
    coords = tr.grid_coordinates(grid.center_mm, grid.size_mm, grid.shape)
    np.testing.assert_allclose(coords.numpy(), np.asarray(grid.coordinates_mm()).reshape(-1, 3),
                               rtol=1e-6, atol=1e-3)
    got = tr.soft_argmax(torch.from_numpy(vol), coords[None].expand(2, -1, -1).contiguous())
    want = jax.vmap(lambda v: soft_argmax(v, grid))(jnp.asarray(vol))
    np.testing.assert_allclose(got.numpy(), np.asarray(want), rtol=1e-5, atol=1e-2)


def test_v2v_parameter_count_and_shape():
    widths = (4, 8, 8, 16)
    net = tr.TorchV2V(3, 1, widths)
    jax_vars = jax.eval_shape(lambda k: V2VNet(1, widths).init(
        k, jnp.zeros((1, 8, 8, 4, 3)), train=False), jax.random.key(0))
    assert tr.count_params(net) == count_params(jax_vars["params"])
    assert net.eval()(torch.rand(1, 3, 8, 8, 4)).shape == (1, 1, 8, 8, 4)


def test_nms_topk_matches_jax():
    rng = np.random.default_rng(1)
    vol = rng.uniform(size=(6, 7, 5)).astype(np.float32)
    grid = VoxelGrid((0.0, 0.0, 0.0), (600.0, 700.0, 500.0), (6, 7, 5))
    scores, index = tr.nms_topk(torch.from_numpy(vol), 4)
    want = nms_topk(jnp.asarray(vol), grid, k=4)
    np.testing.assert_allclose(scores.numpy(), np.asarray(want[1]), rtol=1e-6)
    np.testing.assert_array_equal(np.stack(np.unravel_index(index.numpy(), vol.shape), -1),
                                  np.asarray(want[3]))


@pytest.mark.parametrize("align_corners", [True, False])
def test_aggregate_views_matches_jax(data_file, align_corners):
    from vtp_jax.data.calibration import load_calibration
    from vtp_jax.geometry.cameras import stack_cameras
    from vtp_jax.geometry.projection import aggregate_views

    cams = stack_cameras(list(load_calibration(data_file(
        "calibration/calibration_shelf.json")).values()))
    rng = np.random.default_rng(2)
    heatmaps = rng.uniform(size=(5, 2, 19, 25)).astype(np.float32)  # [V, J, H, W]
    grid = VoxelGrid((450.0, -320.0, 800.0), (8000.0, 8000.0, 2000.0), (9, 8, 5))
    want = aggregate_views(jnp.asarray(heatmaps), cams, grid, input_wh=(100, 76),
                           align_corners=align_corners)
    points = tr.grid_coordinates(grid.center_mm, grid.size_mm, grid.shape)
    got = tr.aggregate_views(torch.from_numpy(heatmaps), tr.cameras_to_torch(cams), points,
                             grid.shape, input_wh=(100, 76), align_corners=align_corners)
    assert got.shape == (2, 9, 8, 5)
    assert float(np.asarray(want).max()) > 0.1  # the grid is seen by the cameras
    np.testing.assert_allclose(got.numpy(), np.asarray(want), atol=2e-4)


def _jax_variables_from_torch(head, variables):
    """Copies a cpu-tiny-layout ``TorchVTPHead``'s weights into the JAX head's variables."""
    sd = {k: v.detach().numpy() for k, v in head.state_dict().items()}
    params = jax.tree.map(np.asarray, variables["params"])
    stats = jax.tree.map(np.asarray, variables["batch_stats"])
    torch_blocks = ["conv.0", "conv.1", "decoder.0", "decoder.1"]
    for i, prefix in enumerate(torch_blocks):
        p, s = params[f"Conv3DBlock_{i}"], stats[f"Conv3DBlock_{i}"]["MaskedBatchNorm_0"]
        p["Conv_0"]["kernel"] = sd[f"{prefix}.0.weight"].transpose(2, 3, 4, 1, 0)
        p["Conv_0"]["bias"] = sd[f"{prefix}.0.bias"]
        p["MaskedBatchNorm_0"]["scale"] = sd[f"{prefix}.1.weight"]
        p["MaskedBatchNorm_0"]["bias"] = sd[f"{prefix}.1.bias"]
        s["mean"], s["var"] = sd[f"{prefix}.1.running_mean"], sd[f"{prefix}.1.running_var"]
    params["embedding"]["kernel"] = sd["embedding.weight"][:, :, 0, 0, 0].T
    params["embedding"]["bias"] = sd["embedding.bias"]
    params["position_embedding"] = sd["position_embedding"][0]
    block, t = params["transformer"]["block_0"], "transformer.layers.layers.0"
    block["attn_norm"] = {"scale": sd[f"{t}.0.norm.weight"], "bias": sd[f"{t}.0.norm.bias"]}
    block["ff_norm"] = {"scale": sd[f"{t}.1.norm.weight"], "bias": sd[f"{t}.1.norm.bias"]}
    block["attn"]["to_q"]["kernel"] = sd[f"{t}.0.fn.to_q.weight"].T
    block["attn"]["to_kv"]["kernel"] = sd[f"{t}.0.fn.to_kv.weight"].T
    block["attn"]["to_out"] = {"kernel": sd[f"{t}.0.fn.to_out.weight"].T,
                               "bias": sd[f"{t}.0.fn.to_out.bias"]}
    for name, w in (("ff_in", "w1"), ("ff_out", "w2")):
        block[name] = {"kernel": sd[f"{t}.1.fn.fn.{w}.weight"].T,
                       "bias": sd[f"{t}.1.fn.fn.{w}.bias"]}
    return {"params": params, "batch_stats": stats}


def test_jax_head_matches_torch_head_without_noise(monkeypatch):
    """Same weights, Gumbel noise off in both: the JAX head reproduces the library's head."""
    import sinkhorn_transformer.sinkhorn_transformer as st

    from vtp_jax.models.vtp_head import vtp_head_preset

    monkeypatch.setattr(st, "sample_gumbel",
                        lambda shape, device, dtype, eps=1e-6: torch.zeros(shape, dtype=dtype))
    torch.manual_seed(0)
    head = tr.torch_head_preset("cpu-tiny", J).eval()
    with torch.no_grad():  # non-trivial position embedding and running statistics
        head.position_embedding.normal_(0.0, 0.5)
        for m in head.modules():
            if isinstance(m, torch.nn.BatchNorm3d):
                m.running_mean.uniform_(-0.1, 0.1)
                m.running_var.uniform_(0.5, 2.0)
    cubes = torch.rand(2, J, 8, 8, 8)
    with torch.no_grad():
        want = head(cubes).numpy().transpose(0, 2, 3, 4, 1)  # [P, X, Y, Z, J]
    jax_head = vtp_head_preset("cpu-tiny", J)
    x = jnp.asarray(cubes.numpy().transpose(0, 2, 3, 4, 1))
    variables = jax_head.init(jax.random.key(0), x, jnp.ones(2, bool), train=False)
    got = jax_head.apply(_jax_variables_from_torch(head, variables), x, jnp.ones(2, bool),
                         train=False)
    assert float(np.abs(want).max()) > 0.1
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("valid_slots", [3, 0])
def test_frame_pipeline_runs_the_valid_slots_only(data_file, valid_slots):
    """The reference frame calls the head for the first ``valid_slots`` proposals (the
    ones above its threshold) and leaves the other slots' joints at zero."""
    from vtp_jax.data.calibration import load_calibration
    from vtp_jax.geometry.cameras import stack_cameras

    cams = stack_cameras(list(load_calibration(data_file(
        "calibration/calibration_shelf.json")).values()))
    head = tr.torch_head_preset("cpu-tiny", 2)
    calls = []
    head.register_forward_hook(lambda *_: calls.append(1))
    pipe = tr.TorchFramePipeline(
        head, tr.cameras_to_torch(cams), num_joints=2, capture_center=(450.0, -320.0, 800.0),
        capture_size=(8000.0, 8000.0, 2000.0), capture_shape=(16, 16, 8),
        cube_shape=(8, 8, 8), input_wh=(100, 76), max_proposals=5,
        cpn_widths=(4, 8, 8, 8), valid_slots=valid_slots).eval()
    heatmaps = torch.from_numpy(np.random.default_rng(0).uniform(
        size=(5, 2, 19, 25)).astype(np.float32))
    with torch.inference_mode():
        joints, scores = pipe(heatmaps)
    assert len(calls) == valid_slots
    assert joints.shape == (5, 2, 3) and scores.shape == (5,)
    assert bool(torch.all(joints[valid_slots:] == 0))
    assert bool(torch.all(joints[:valid_slots].abs().sum(-1) > 0))
    with pytest.raises(ValueError, match=r"valid_slots must be in \[0, 5\], got 6"):
        tr.TorchFramePipeline(head, tr.cameras_to_torch(cams), num_joints=2,
                              capture_center=(0.0, 0.0, 0.0), capture_size=(1.0, 1.0, 1.0),
                              capture_shape=(4, 4, 4), cube_shape=(8, 8, 8),
                              input_wh=(100, 76), max_proposals=5, valid_slots=6)
