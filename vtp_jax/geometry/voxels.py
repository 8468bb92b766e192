"""Static voxel-grid specs and voxel <-> world conversions.

Convention (VoxelPose/VTP, PROTOCOLS.md 1.4 and 8 item 1): along each axis the
voxel *centres* are ``linspace(-S/2, +S/2, N) + C``, endpoints included, so the
pitch is ``S / (N - 1)``. Volumes are laid out ``[X, Y, Z]`` (x slowest, z
fastest when flattened C-order), matching the reference's 'ij' meshgrid.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np


@dataclasses.dataclass(frozen=True)
class VoxelGrid:
    """A static (hashable, jit-static) voxel-grid description.

    Attributes:
      center_mm: (cx, cy, cz) grid centre in world millimetres.
      size_mm: (Sx, Sy, Sz) distance between the first and last voxel centre
        along each axis, in millimetres.
      shape: (Nx, Ny, Nz) number of voxels per axis.
    """

    center_mm: tuple[float, float, float]
    size_mm: tuple[float, float, float]
    shape: tuple[int, int, int]

    def __post_init__(self):
        for name in ("center_mm", "size_mm", "shape"):
            value = tuple(getattr(self, name))
            if len(value) != 3:
                raise ValueError(f"VoxelGrid.{name}: expected 3 values (x, y, z), got {value}")
            object.__setattr__(self, name, value)
        object.__setattr__(self, "center_mm", tuple(float(v) for v in self.center_mm))
        object.__setattr__(self, "size_mm", tuple(float(v) for v in self.size_mm))
        if any(int(n) != n or n < 2 for n in self.shape):
            raise ValueError(f"VoxelGrid.shape: expected integers >= 2 per axis, got {self.shape}")
        object.__setattr__(self, "shape", tuple(int(n) for n in self.shape))
        if any(not np.isfinite(s) or s <= 0 for s in self.size_mm):
            raise ValueError(f"VoxelGrid.size_mm: expected positive finite sizes in mm, got {self.size_mm}")
        if any(not np.isfinite(c) for c in self.center_mm):
            raise ValueError(f"VoxelGrid.center_mm: expected finite values in mm, got {self.center_mm}")

    @property
    def num_voxels(self) -> int:
        return int(np.prod(self.shape))

    @property
    def pitch_mm(self) -> tuple[float, float, float]:
        """Distance between neighbouring voxel centres per axis (mm)."""
        return tuple(s / (n - 1) for s, n in zip(self.size_mm, self.shape))

    def axes_mm(self, center_mm=None) -> list[jax.Array]:
        """Per-axis voxel-centre coordinates (mm); ``center_mm`` may be traced."""
        center = jnp.asarray(self.center_mm if center_mm is None else center_mm, jnp.float32)
        return [
            jnp.linspace(-s / 2, s / 2, n, dtype=jnp.float32) + center[a]
            for a, (s, n) in enumerate(zip(self.size_mm, self.shape))
        ]

    def coordinates_mm(self, center_mm=None) -> jax.Array:
        """[X, Y, Z, 3] world coordinates of every voxel centre (mm).

        ``center_mm`` overrides the static centre with a (possibly traced)
        [3] array: this is how per-proposal cubes are built under jit.
        """
        ax, ay, az = self.axes_mm(center_mm)
        return jnp.stack(jnp.meshgrid(ax, ay, az, indexing="ij"), axis=-1)

    def _constants(self, center_mm, ndim: int):
        """(centre, size, N - 1) shaped [1, ..., 1, 3] for explicit broadcasting
        (the package runs with ``jax_numpy_rank_promotion="raise"``)."""
        shape = (1,) * (max(ndim, 1) - 1) + (3,)
        center = jnp.asarray(self.center_mm if center_mm is None else center_mm, jnp.float32)
        size = jnp.asarray(self.size_mm, jnp.float32)
        denom = jnp.asarray(self.shape, jnp.float32) - 1.0
        return center.reshape(shape), size.reshape(shape), denom.reshape(shape)

    def voxel_to_world(self, index, center_mm=None) -> jax.Array:
        """Continuous voxel indices [..., 3] -> world mm [..., 3].

        This is the reference proposal formula ``idx / (N - 1) * S + C - S / 2``.
        """
        index = jnp.asarray(index, jnp.float32)
        center, size, denom = self._constants(center_mm, index.ndim)
        return index / denom * size + center - size / 2

    def world_to_voxel(self, points_mm, center_mm=None) -> jax.Array:
        """World mm [..., 3] -> continuous voxel indices [..., 3] (inverse of above)."""
        points_mm = jnp.asarray(points_mm, jnp.float32)
        center, size, denom = self._constants(center_mm, points_mm.ndim)
        return (points_mm - center + size / 2) / size * denom

    def with_center(self, center_mm) -> "VoxelGrid":
        """The same grid moved to a new (static) centre."""
        return dataclasses.replace(self, center_mm=tuple(float(c) for c in center_mm))
