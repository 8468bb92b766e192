"""3D soft-argmax (integral regression) of joint volumes to world coordinates.

References: VoxelPose/VTP ``SoftArgmaxLayer`` (PROTOCOLS.md 1.6): the softmax runs over
all voxels of ``beta * H`` and the expectation is taken over the voxel-centre world
coordinates of the cube grid; ``beta = 100`` (``NETWORK.BETA``). Sun et al. 2018,
"Integral human pose regression".
"""

import jax
import jax.numpy as jnp

from vtp_jax.geometry.voxels import VoxelGrid


def soft_argmax(volume: jax.Array, grid: VoxelGrid, *, center_mm=None,
                beta: float = 100.0) -> jax.Array:
    """Soft-argmax of per-joint volumes in world millimetres.

    Note: J = joints, X Y Z = voxel axes (x slowest, z fastest).

    Args:
      volume: [J, X, Y, Z] joint volumes; ``[X, Y, Z]`` must equal ``grid.shape``.
      grid: the cube's voxel grid (static spec).
      center_mm: optional [3] grid centre in mm overriding ``grid.center_mm``
        (may be traced, e.g. a per-proposal centre).
      beta: softmax inverse temperature applied to the volume values.

    Returns:
      [J, 3] expected world coordinates (mm), float32.
    """
    volume = jnp.asarray(volume)
    if volume.ndim != 4 or tuple(volume.shape[1:]) != tuple(grid.shape):
        raise ValueError(
            f"soft_argmax (vtp_jax/ops/soft_argmax.py): volume must be [J, X, Y, Z] with "
            f"[X, Y, Z] == grid.shape {grid.shape}, got shape {volume.shape}")
    num_joints = volume.shape[0]
    logits = beta * volume.reshape(num_joints, -1)  # [J, X*Y*Z]
    weights = jax.nn.softmax(logits, axis=-1)  # [J, X*Y*Z]
    coords = grid.coordinates_mm(center_mm).reshape(-1, 3).astype(weights.dtype)  # [X*Y*Z, 3]
    return jnp.einsum("jl,ld->jd", weights, coords)  # [J, 3]
