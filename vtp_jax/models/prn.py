"""VoxelPose Pose Regression Network: V2V(J -> J) on per-proposal cubes (baseline head).

References: VoxelPose ``pose_regression_net.py`` with ``ORIGINAL: True`` (PROTOCOLS.md
1.6, 2.5): the raw V2V output (no activation) goes to the soft-argmax.
"""

import flax.linen as nn
import jax
import jax.numpy as jnp

from vtp_jax.models.v2v import V2VNet


class PoseRegressionNet(nn.Module):
    """V2V pose head with the same call signature as ``VTPHead``.

    Attributes:
      num_joints: J (input and output channels).
      widths: V2V widths (reference (16, 32, 64, 128)).
      bn_axis_name: forwarded to the masked BatchNorms.
    """

    num_joints: int
    widths: tuple[int, int, int, int] = (16, 32, 64, 128)
    bn_axis_name: str | None = None

    @nn.compact
    def __call__(self, cubes: jax.Array, valid: jax.Array, *, train: bool) -> jax.Array:
        """Maps cubes [P, X, Y, Z, J] and valid [P] to joint volumes [P, X, Y, Z, J].

        BatchNorm statistics use valid proposals only; invalid proposals output zeros.
        """
        if cubes.ndim != 5 or cubes.shape[-1] != self.num_joints:
            raise ValueError(f"PoseRegressionNet (vtp_jax/models/prn.py): cubes must be "
                             f"[P, X, Y, Z, {self.num_joints}], got {cubes.shape}")
        out = V2VNet(self.num_joints, self.widths, bn_axis_name=self.bn_axis_name)(
            cubes, valid, train=train)
        return jnp.where(valid[:, None, None, None, None], out, 0.0)
