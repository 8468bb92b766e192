"""Cuboid Proposal Network: multi-view heatmaps -> root volume -> fixed-K proposals.

References: VoxelPose ``cuboid_proposal_net.py`` (PROTOCOLS.md 1.4, 1.5): the heatmaps
are projected onto the capture-space grid (one shared grid), V2V(J -> 1) gives the raw
root volume, and 3x3x3 max-pool NMS + top-k (k = 10) gives the proposals; at test time a
proposal is valid iff its score > threshold (0.1 Shelf/Campus, 0.3 Panoptic).
"""

from typing import NamedTuple

import flax.linen as nn
import jax

from vtp_jax.geometry.cameras import Camera
from vtp_jax.geometry.projection import aggregate_views
from vtp_jax.geometry.voxels import VoxelGrid
from vtp_jax.models.v2v import V2VNet
from vtp_jax.ops.nms3d import nms_topk


class CPNOutput(NamedTuple):
    """CPN outputs for one frame (K = max proposals)."""

    root_volume: jax.Array  # [X, Y, Z] raw V2V output on the capture grid
    centers_mm: jax.Array  # [K, 3] proposal grid nodes, or refined peaks (mm)
    scores: jax.Array  # [K] NMS scores, descending
    valid: jax.Array  # [K] bool, scores > threshold
    index: jax.Array  # [K, 3] int32 voxel indices


class CuboidProposalNet(nn.Module):
    """CPN for ONE frame.

    Attributes:
      grid: capture-space grid (e.g. 8000x8000x2000 mm, 80x80x20 voxels for Shelf).
      input_wh: (W_in, H_in) network input size in px (static).
      max_proposals: K.
      threshold: test-time validity threshold on the NMS score.
      widths: V2V widths.
      front_kernel: kernel of the V2V front conv (7 in the reference; 3 makes CPU
        configs much cheaper: a k7 conv on 17 channels runs at a few GFLOP/s on CPU).
      align_corners: heatmap sampling convention (True: VoxelPose; False: released VTP).
      stop_gradient: detach the projected volume (released VTP).
      bn_axis_name: forwarded to BatchNorm (pool statistics over a vmapped frame axis).
      refine: proposal centres: "none" (grid nodes, the reference) or "gaussian"
        (sub-voxel peaks, ``vtp_jax.ops.nms3d.refine_peaks``).
    """

    grid: VoxelGrid
    input_wh: tuple[int, int]
    max_proposals: int = 10
    threshold: float = 0.1
    widths: tuple[int, int, int, int] = (16, 32, 64, 128)
    front_kernel: int = 7
    align_corners: bool = True
    stop_gradient: bool = False
    bn_axis_name: str | None = None
    refine: str = "none"

    @nn.compact
    def __call__(self, heatmaps: jax.Array, cameras: Camera, *, train: bool,
                 view_valid: jax.Array | None = None) -> CPNOutput:
        """Heatmaps [V, J, H, W] + V-stacked cameras -> ``CPNOutput``."""
        volume = aggregate_views(heatmaps, cameras, self.grid, input_wh=self.input_wh,
                                 view_valid=view_valid, align_corners=self.align_corners,
                                 stop_gradient=self.stop_gradient,
                                 channels_last=True)  # [X, Y, Z, J]
        x = volume[None]  # [1, X, Y, Z, J]
        root = V2VNet(1, self.widths, front_kernel=self.front_kernel,
                      bn_axis_name=self.bn_axis_name)(x, train=train)
        root_volume = root[0, ..., 0]  # [X, Y, Z]
        centers, scores, valid, index = nms_topk(root_volume, self.grid, k=self.max_proposals,
                                                 threshold=self.threshold, refine=self.refine)
        return CPNOutput(root_volume, centers, scores, valid, index)
