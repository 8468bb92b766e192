"""Pure camera and voxel geometry (jax.numpy only, no Flax, no file I/O)."""
