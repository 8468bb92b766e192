"""PyTorch reference of the VTP head and of the VoxelPose/VTP frame pipeline (benchmarks only).

Built from the description of the released code (PROTOCOLS.md 1.4-1.6, 2.1-2.2), with the
official attention package (``sinkhorn-transformer`` 0.11.4, ``SinkhornTransformer``
with every argument but dim/heads/depth/bucket_size left at its default), in PyTorch's
channels-first layout [P, C, X, Y, Z]:

  * ``TorchVTPHead``: 1x1x1 Conv3d embedding J -> E + zero-init position embedding
    [1, L, E] + dropout + SinkhornTransformer, parallel conv branch (Conv3d k3 J -> C1 BN
    ReLU, C1 -> C2 BN ReLU), decoder (Conv3d k3 (C2 + E) -> J BN ReLU, J -> J BN ReLU).
    The paper readings of ``vtp_jax.models.vtp_head`` (``convs_before_embedding``,
    ``paper_residual_block``) are mirrored so every preset has the same parameter count
    as the JAX head.
  * ``soft_argmax`` (beta 100) and ``pose_l1_loss``.
  * ``TorchV2V`` (the CPN root net), ``aggregate_views`` (project layer with
    ``F.grid_sample``), ``nms_topk`` and ``TorchFramePipeline``: the reference structure
    of one frame, proposals one at a time in eager mode (the reference calls the head
    once per proposal slot; batch 1 means one proposal per call).

Install: ``.venv/bin/pip install torch==2.13.0 sinkhorn-transformer==0.11.4`` (the
``bench-torch`` extra).
"""

import math
from collections.abc import Mapping

import torch
import torch.nn.functional as F
from sinkhorn_transformer import SinkhornTransformer
from torch import nn


def _conv3d(cin: int, cout: int, k: int) -> nn.Conv3d:
    return nn.Conv3d(cin, cout, k, stride=1, padding=k // 2)


class Conv3DBlock(nn.Sequential):
    """Conv3d(k, 'same') + BatchNorm3d + ReLU (``Basic3DBlock``)."""

    def __init__(self, cin: int, cout: int, k: int = 3):
        super().__init__(_conv3d(cin, cout, k), nn.BatchNorm3d(cout), nn.ReLU(inplace=True))


class Res3DBlock(nn.Module):
    """conv3-BN-ReLU-conv3-BN plus skip (identity or conv1 + BN), then ReLU."""

    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.res = nn.Sequential(_conv3d(cin, cout, 3), nn.BatchNorm3d(cout), nn.ReLU(True),
                                 _conv3d(cout, cout, 3), nn.BatchNorm3d(cout))
        self.skip = (nn.Identity() if cin == cout else
                     nn.Sequential(_conv3d(cin, cout, 1), nn.BatchNorm3d(cout)))

    def forward(self, x):
        return F.relu(self.res(x) + self.skip(x))


class Deconv3DBlock(nn.Sequential):
    """ConvTranspose3d(k2, s2) + BN + ReLU: doubles X, Y, Z."""

    def __init__(self, cin: int, cout: int):
        super().__init__(nn.ConvTranspose3d(cin, cout, 2, stride=2), nn.BatchNorm3d(cout),
                         nn.ReLU(True))


class TorchVTPHead(nn.Module):
    """The VTP head in PyTorch; same constructor options as ``vtp_jax``'s ``VTPHead``.

    ``forward(cubes [P, J, X, Y, Z]) -> [P, J, X, Y, Z]`` (non-negative joint volumes).
    """

    def __init__(self, num_joints: int, cube_shape=(30, 30, 30), embed_dim: int = 256,
                 heads: int = 4, depth: int = 1, bucket_size: int = 120,
                 conv_widths=(128, 256), dropout_rate: float = 0.1,
                 convs_before_embedding: bool = False, paper_residual_block: bool = False):
        super().__init__()
        self.cube_shape = tuple(cube_shape)
        self.convs_before_embedding = convs_before_embedding
        length = math.prod(self.cube_shape)
        c1, c2 = conv_widths
        if paper_residual_block:
            self.conv = Res3DBlock(num_joints, c2)
        else:
            self.conv = nn.Sequential(Conv3DBlock(num_joints, c1), Conv3DBlock(c1, c2))
        self.embedding = nn.Conv3d(c2 if convs_before_embedding else num_joints, embed_dim,
                                   kernel_size=1, stride=1)
        self.position_embedding = nn.Parameter(torch.zeros(1, length, embed_dim))
        self.dropout = nn.Dropout(dropout_rate)
        self.transformer = SinkhornTransformer(dim=embed_dim, heads=heads, depth=depth,
                                               bucket_size=bucket_size)
        self.decoder = nn.Sequential(Conv3DBlock(c2 + embed_dim, num_joints),
                                     Conv3DBlock(num_joints, num_joints))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        conv = self.conv(x)  # [P, C2, X, Y, Z]
        tokens = self.embedding(conv if self.convs_before_embedding else x)  # [P, E, X, Y, Z]
        p, e = tokens.shape[:2]
        tokens = tokens.flatten(2).transpose(1, 2)  # [P, L, E], x slowest, z fastest
        tokens = self.dropout(tokens + self.position_embedding)
        tokens = self.transformer(tokens)  # [P, L, E]
        trans = tokens.transpose(1, 2).reshape(p, e, *self.cube_shape)  # [P, E, X, Y, Z]
        return self.decoder(torch.cat([conv, trans], dim=1))  # [P, J, X, Y, Z]


# Keyword names of VTPHead that the torch head does not need (JAX-only switches).
_JAX_ONLY = ("attention", "attention_options", "stochastic_eval", "remat", "bn_axis_name",
             "branches")


def torch_head_preset(name: str, num_joints: int, **overrides) -> TorchVTPHead:
    """``TorchVTPHead`` from ``vtp_jax.models.vtp_head.VTP_HEAD_PRESETS[name]``.

    Raises:
      ValueError: unknown preset, or a preset option the torch head does not mirror.
    """
    from vtp_jax.models.vtp_head import VTP_HEAD_PRESETS

    if name not in VTP_HEAD_PRESETS:
        raise ValueError(f"torch_head_preset (benchmarks/torch_reference.py): unknown preset "
                         f"{name!r}; expected one of {sorted(VTP_HEAD_PRESETS)}")
    options = {**VTP_HEAD_PRESETS[name], **overrides}
    if options.get("branches", "both") != "both":
        raise ValueError("torch_head_preset (benchmarks/torch_reference.py): only "
                         f"branches='both' is mirrored, got {options['branches']!r}")
    options = {k: v for k, v in options.items() if k not in _JAX_ONLY}
    return TorchVTPHead(num_joints, **options)


def count_params(module: nn.Module) -> int:
    """Number of trainable scalars (BN running statistics are buffers, not counted)."""
    return sum(p.numel() for p in module.parameters())


def grid_coordinates(center_mm, size_mm, shape) -> torch.Tensor:
    """Voxel-centre world coordinates [X*Y*Z, 3] (mm), linspace with endpoints, x slowest."""
    axes = [torch.linspace(-s / 2, s / 2, n) + c for c, s, n in zip(center_mm, size_mm, shape)]
    grids = torch.meshgrid(*axes, indexing="ij")
    return torch.stack([g.reshape(-1) for g in grids], dim=-1)  # [N, 3]


def soft_argmax(volumes: torch.Tensor, coords_mm: torch.Tensor,
                beta: float = 100.0) -> torch.Tensor:
    """Soft-argmax of [P, J, X, Y, Z] volumes over coords [P, X*Y*Z, 3] -> [P, J, 3] mm."""
    p, j = volumes.shape[:2]
    weights = F.softmax(beta * volumes.reshape(p, j, -1), dim=-1)  # [P, J, L]
    return torch.bmm(weights, coords_mm)  # [P, J, 3]


def pose_l1_loss(pred: torch.Tensor, gt: torch.Tensor, vis: torch.Tensor) -> torch.Tensor:
    """VoxelPose/VTP weighted L1: mean |pred * vis - gt * vis| over all proposals."""
    w = vis.to(pred.dtype)[..., None]  # [P, J, 1]
    return F.l1_loss(pred * w, gt * w)


class TorchV2V(nn.Module):
    """V2V encoder-decoder (VoxelPose ``v2v_net.py``), same layout as ``vtp_jax`` V2VNet."""

    def __init__(self, cin: int, cout: int, widths=(16, 32, 64, 128), front_kernel: int = 7):
        super().__init__()
        w0, w1, w2, w3 = widths
        self.front = nn.Sequential(Conv3DBlock(cin, w0, front_kernel), Res3DBlock(w0, w1))
        self.skip1 = Res3DBlock(w1, w1)
        self.enc1 = Res3DBlock(w1, w2)
        self.skip2 = Res3DBlock(w2, w2)
        self.mid = nn.Sequential(Res3DBlock(w2, w3), Res3DBlock(w3, w3), Res3DBlock(w3, w3))
        self.up2 = Deconv3DBlock(w3, w2)
        self.dec2 = Res3DBlock(w2, w2)
        self.up1 = Deconv3DBlock(w2, w1)
        self.head = nn.Conv3d(w1, cout, 1)

    def forward(self, x):
        x = self.front(x)
        skip1 = self.skip1(x)
        x = self.enc1(F.max_pool3d(x, 2))
        skip2 = self.skip2(x)
        x = self.mid(F.max_pool3d(x, 2))
        x = self.dec2(self.up2(x) + skip2)
        return self.head(self.up1(x) + skip1)


def cameras_to_torch(cameras) -> dict[str, torch.Tensor]:
    """A V-stacked ``vtp_jax`` Camera (or a mapping of its fields) -> float32 tensors."""
    import numpy as np

    names = ("R", "T", "f", "c", "k", "p", "image_wh")
    get = (lambda n: cameras[n]) if isinstance(cameras, Mapping) else (
        lambda n: getattr(cameras, n))
    return {n: torch.as_tensor(np.asarray(get(n), np.float32)) for n in names}


def project_points(cams: Mapping[str, torch.Tensor], points_mm: torch.Tensor):
    """VoxelPose ``project_pose`` for V cameras: points [N, 3] -> uv [V, N, 2], in front [V, N]."""
    xc = torch.einsum("vij,vnj->vni", cams["R"], points_mm[None] - cams["T"][:, None])
    depth = xc[..., 2]
    in_front = depth > 1.0
    xy = xc[..., :2] / (torch.where(in_front, depth, torch.ones_like(depth)) + 1e-5)[..., None]
    x, y = xy[..., 0], xy[..., 1]
    k, p = cams["k"][:, None], cams["p"][:, None]
    r2 = x * x + y * y
    radial = 1 + r2 * (k[..., 0] + r2 * (k[..., 1] + r2 * k[..., 2]))
    xd = x * radial + 2 * p[..., 0] * x * y + p[..., 1] * (r2 + 2 * x * x)
    yd = y * radial + p[..., 0] * (r2 + 2 * y * y) + 2 * p[..., 1] * x * y
    uv = torch.stack([xd, yd], -1) * cams["f"][:, None] + cams["c"][:, None]  # [V, N, 2]
    return uv, in_front


def aggregate_views(heatmaps: torch.Tensor, cams: Mapping[str, torch.Tensor],
                    points_mm: torch.Tensor, grid_shape, *, input_wh,
                    align_corners: bool = True) -> torch.Tensor:
    """The project layer (PROTOCOLS 1.4) with ``F.grid_sample``.

    Args:
      heatmaps: [V, J, H, W].
      cams: ``cameras_to_torch`` output (V cameras).
      points_mm: [N, 3] voxel centres, N = prod(grid_shape).
      grid_shape: (X, Y, Z).
      input_wh: (W_in, H_in) network input px.
      align_corners: ``grid_sample`` convention.

    Returns:
      [J, X, Y, Z] cube in [0, 1].
    """
    v, j, hm_h, hm_w = heatmaps.shape
    uv, in_front = project_points(cams, points_mm)  # [V, N, 2], [V, N]
    wh = cams["image_wh"][:, None]  # [V, 1, 2]
    mask = (uv >= 0).all(-1) & (uv < wh).all(-1) & in_front  # [V, N]
    uv = torch.minimum(uv.clamp(min=-1.0), wh.max(dim=-1, keepdim=True).values)
    in_wh = torch.tensor(input_wh, dtype=uv.dtype)
    scale = torch.min(in_wh / wh, dim=-1, keepdim=True).values  # [V, 1, 1] letterbox
    uv_hm = (scale * (uv - wh / 2) + in_wh / 2) * (torch.tensor([hm_w, hm_h]) / in_wh)
    g = uv_hm / torch.tensor([hm_w - 1.0, hm_h - 1.0]) * 2 - 1
    g = g.clamp(-1.1, 1.1)[:, None]  # [V, 1, N, 2]
    samples = F.grid_sample(heatmaps, g, align_corners=align_corners)[:, :, 0]  # [V, J, N]
    m = mask[:, None].to(samples.dtype)  # [V, 1, N]
    cube = (samples * m).sum(0) / (m.sum(0) + 1e-6)  # [J, N]
    cube = torch.nan_to_num(cube, nan=0.0).clamp(0.0, 1.0)
    return cube.reshape(j, *grid_shape)


def nms_topk(root_volume: torch.Tensor, k: int = 10):
    """3x3x3 max-pool NMS + top-k of [X, Y, Z] -> (scores [k], flat indices [k])."""
    pooled = F.max_pool3d(root_volume[None, None], 3, stride=1, padding=1)[0, 0]
    kept = torch.where(root_volume == pooled, root_volume, torch.zeros_like(root_volume))
    return torch.topk(kept.reshape(-1), k)


class TorchFramePipeline(nn.Module):
    """One frame, reference structure: CPN on the capture grid, then K proposals one at a time.

    ``forward(heatmaps [V, J, H, W]) -> (joints [K, J, 3] mm, scores [K])``. The first
    ``valid_slots`` slots (default all K: the worst case) are processed, as the reference
    calls the head only for the proposals above its threshold, which are the
    top-scoring ones; the others' joints are zero. ``stage_times`` accumulates seconds
    per stage when given a dict.
    """

    def __init__(self, head: nn.Module, cams, *, num_joints: int, capture_center, capture_size,
                 capture_shape, cube_shape, cube_size=(2000.0, 2000.0, 2000.0), input_wh,
                 max_proposals: int = 10, cpn_widths=(16, 32, 64, 128), beta: float = 100.0,
                 align_corners: bool = True, valid_slots: int | None = None):
        super().__init__()
        self.head, self.cams = head, cams
        self.cpn = TorchV2V(num_joints, 1, cpn_widths)
        self.capture_shape, self.cube_shape = tuple(capture_shape), tuple(cube_shape)
        self.capture_points = grid_coordinates(capture_center, capture_size, capture_shape)
        self.cube_offsets = grid_coordinates((0.0, 0.0, 0.0), cube_size, cube_shape)
        self.input_wh, self.k, self.beta = tuple(input_wh), max_proposals, beta
        self.valid_slots = max_proposals if valid_slots is None else valid_slots
        if not 0 <= self.valid_slots <= max_proposals:
            raise ValueError(f"TorchFramePipeline (benchmarks/torch_reference.py): "
                             f"valid_slots must be in [0, {max_proposals}], got {valid_slots}")
        self.align_corners = align_corners

    def forward(self, heatmaps: torch.Tensor, stage_times: dict | None = None):
        import time

        def tick(name, start):
            now = time.perf_counter()
            if stage_times is not None:
                stage_times[name] = stage_times.get(name, 0.0) + now - start
            return now

        t = time.perf_counter()
        volume = aggregate_views(heatmaps, self.cams, self.capture_points, self.capture_shape,
                                 input_wh=self.input_wh, align_corners=self.align_corners)
        t = tick("aggregate_cpn", t)
        root = self.cpn(volume[None])[0, 0]  # [X, Y, Z]
        t = tick("cpn", t)
        scores, index = nms_topk(root, self.k)
        centers = self.capture_points[index]  # [K, 3]
        t = tick("nms", t)
        joints = [torch.zeros(heatmaps.shape[1], 3)] * self.k
        for n in range(self.valid_slots):  # the reference: one valid proposal per call
            points = self.cube_offsets + centers[n]
            cube = aggregate_views(heatmaps, self.cams, points, self.cube_shape,
                                   input_wh=self.input_wh, align_corners=self.align_corners)
            t = tick("aggregate_cubes", t)
            volumes = self.head(cube[None])  # [1, J, X, Y, Z]
            joints[n] = soft_argmax(volumes, points[None], self.beta)[0]
            t = tick("heads", t)
        return torch.stack(joints), scores
