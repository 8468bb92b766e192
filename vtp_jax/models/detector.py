"""The full two-stage network for ONE frame: CPN proposals -> per-proposal cubes -> head.

References: VoxelPose ``multi_person_posenet.py`` as used by VTP (PROTOCOLS.md 1.4-1.6,
2.3): the CPN proposes K = 10 roots; for each proposal the heatmaps are projected into
a 2000 mm cube centred on the (quantised, never refined) proposal; the pose head
(``VTPHead`` or the VoxelPose ``PoseRegressionNet``) gives J joint volumes whose
soft-argmax (beta 100) is the pose. With ``use_gt_roots=True`` the CPN is not built or
run and the GT roots are the proposals (the released VTP Panoptic config, ``USE_GT``).

Static shapes: the head always runs on all K slots; invalid slots get zero cubes, are
excluded from BN statistics (``MaskedBatchNorm``), and return zero joints.

Batches of frames: build every submodule with ``bn_axis_name="batch"`` and vmap the
apply, ``jax.vmap(lambda h, c, k: net.apply(variables, h, c, train=True, rngs=...(k),
mutable=["batch_stats"]), axis_name="batch")``; masked BN sums are then pooled over the
batch (the updated ``batch_stats`` come back stacked and identical: take item 0), so BN
statistics cover all valid proposals (head) / all frames (CPN) of the batch. Deviation:
the reference calls the head once per proposal slot n over the batch items valid in
that slot (batch 1: statistics of a single proposal, and one running-stat update per
valid slot); we compute one set of statistics over all valid proposals of the batch and
update the running statistics once per step.
"""

import flax.linen as nn
import jax
import jax.numpy as jnp

from vtp_jax.geometry.cameras import Camera
from vtp_jax.geometry.projection import aggregate_views
from vtp_jax.geometry.voxels import VoxelGrid
from vtp_jax.models.cpn import CuboidProposalNet
from vtp_jax.ops.matching import match_proposals
from vtp_jax.ops.soft_argmax import soft_argmax


class VTPNet(nn.Module):
    """Two-stage multi-person 3D pose network (one frame).

    Attributes:
      head: the pose head module (``VTPHead`` / ``PoseRegressionNet``), called as
        ``head(cubes [K, X, Y, Z, J], valid [K], train=...)``.
      capture_grid: CPN grid over the capture space.
      cube_grid: per-proposal grid (2000 mm cube; its centre is replaced per proposal).
      input_wh: (W_in, H_in) network input size (px).
      max_proposals: K.
      threshold: test-time proposal threshold.
      cpn_widths: V2V widths of the CPN.
      cpn_front_kernel: front conv kernel of the CPN's V2V (7 in the reference).
      cpn_refine: proposal centres, "none" (grid nodes, the reference) or "gaussian"
        (sub-voxel peaks; ``vtp_jax.ops.nms3d.refine_peaks``).
      use_gt_roots: use ``gt_roots_mm``/``gt_valid`` as the proposals (K = P).
      match_dist_mm: training-time matching distance (500 mm).
      beta: soft-argmax inverse temperature (100).
      align_corners: heatmap sampling convention for both projections.
      stop_gradient: detach both projections (released VTP).
      bn_axis_name: forwarded to the CPN BatchNorms.
    """

    head: nn.Module
    capture_grid: VoxelGrid
    cube_grid: VoxelGrid
    input_wh: tuple[int, int]
    max_proposals: int = 10
    threshold: float = 0.1
    cpn_widths: tuple[int, int, int, int] = (16, 32, 64, 128)
    cpn_front_kernel: int = 7
    cpn_refine: str = "none"
    use_gt_roots: bool = False
    match_dist_mm: float = 500.0
    beta: float = 100.0
    align_corners: bool = True
    stop_gradient: bool = False
    bn_axis_name: str | None = None

    @nn.compact
    def __call__(self, heatmaps: jax.Array, cameras: Camera, *, train: bool,
                 gt_roots_mm: jax.Array | None = None, gt_valid: jax.Array | None = None,
                 view_valid: jax.Array | None = None,
                 head_centers_mm: jax.Array | None = None,
                 head_valid: jax.Array | None = None) -> dict[str, jax.Array]:
        """Runs both stages on one frame.

        Note: V = views, J = joints, H W = heatmap size, K = proposals, P = GT persons.

        Args:
          heatmaps: [V, J, H, W] 2D heatmaps.
          cameras: V-stacked ``Camera``.
          train: training mode. With GT given, proposals are then valid iff matched to
            a GT root within ``match_dist_mm``; otherwise iff score > threshold.
          gt_roots_mm: optional [P, 3] GT roots (mm), padded.
          gt_valid: optional [P] bool.
          view_valid: optional [V] bool (padded views).
          head_centers_mm, head_valid: optional [K', 3] / [K'] cube centres for the
            second stage instead of the proposals (the CPN still runs and its outputs
            are returned). Training with GT roots snapped to the CPN grid (what a
            perfect CPN would propose) trains the head from the first step instead of
            waiting for the CPN to converge; ``gt_index`` is then ``arange(K')``.

        Returns:
          dict with ``root_volume`` [X, Y, Z] (None with ``use_gt_roots``),
          ``centers_mm`` [K, 3], ``scores`` [K], ``valid`` [K] bool, ``gt_index`` [K]
          int32 (-1 unmatched; only when GT is given), ``joint_volumes``
          [K, X', Y', Z', J] on the cube grid and ``joints_mm`` [K, J, 3] (zero where
          not valid).
        """
        if (gt_roots_mm is None) != (gt_valid is None):
            raise ValueError("VTPNet (vtp_jax/models/detector.py): pass both gt_roots_mm "
                             "and gt_valid, or neither")
        out = {}
        if self.use_gt_roots:
            if gt_roots_mm is None:
                raise ValueError("VTPNet (vtp_jax/models/detector.py): use_gt_roots=True "
                                 "needs gt_roots_mm [P, 3] and gt_valid [P]")
            centers, valid = jnp.asarray(gt_roots_mm, jnp.float32), jnp.asarray(gt_valid)
            out.update(root_volume=None, scores=valid.astype(jnp.float32),
                       gt_index=jnp.where(valid, jnp.arange(valid.shape[0]), -1))
        else:
            cpn = CuboidProposalNet(
                grid=self.capture_grid, input_wh=self.input_wh, max_proposals=self.max_proposals,
                threshold=self.threshold, widths=self.cpn_widths,
                front_kernel=self.cpn_front_kernel, refine=self.cpn_refine,
                align_corners=self.align_corners, stop_gradient=self.stop_gradient,
                bn_axis_name=self.bn_axis_name, name="cpn")(
                    heatmaps, cameras, train=train, view_valid=view_valid)
            centers, valid = cpn.centers_mm, cpn.valid
            out.update(root_volume=cpn.root_volume, scores=cpn.scores)
            if gt_roots_mm is not None:
                gt_index, matched = match_proposals(centers, gt_roots_mm, gt_valid,
                                                    max_dist_mm=self.match_dist_mm)
                out["gt_index"] = gt_index
                if train:
                    valid = matched
        if (head_centers_mm is None) != (head_valid is None):
            raise ValueError("VTPNet (vtp_jax/models/detector.py): pass both head_centers_mm "
                             "and head_valid, or neither")
        if head_centers_mm is not None:
            centers, valid = jnp.asarray(head_centers_mm, jnp.float32), jnp.asarray(head_valid)
            out["gt_index"] = jnp.where(valid, jnp.arange(valid.shape[0]), -1)
        centers = jax.lax.stop_gradient(centers)  # proposals are grid nodes: no gradient

        def cube(center):
            return aggregate_views(heatmaps, cameras, self.cube_grid, input_wh=self.input_wh,
                                   center_mm=center, view_valid=view_valid,
                                   align_corners=self.align_corners,
                                   stop_gradient=self.stop_gradient,
                                   channels_last=True)  # [X, Y, Z, J]

        cubes = jax.vmap(cube)(centers)  # [K, X, Y, Z, J]
        mask5 = valid[:, None, None, None, None]
        cubes = jnp.where(mask5, cubes, 0.0)  # the reference leaves invalid cubes at zero
        volumes = self.head(cubes, valid, train=train)  # [K, X, Y, Z, J]
        joints = jax.vmap(lambda v, c: soft_argmax(
            v.transpose(3, 0, 1, 2), self.cube_grid, center_mm=c, beta=self.beta))(
                volumes, centers)  # [K, J, 3]
        out.update(centers_mm=centers, valid=valid, joint_volumes=volumes,
                   joints_mm=jnp.where(valid[:, None, None], joints, 0.0))
        return out
