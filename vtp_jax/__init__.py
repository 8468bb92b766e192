"""vtp_jax: a JAX/Flax implementation of VTP, the Volumetric Transformer for
multi-view multi-person 3D pose estimation (and the VoxelPose pipeline it
builds on).

Layers (imports go one way): ``geometry`` and ``ops`` are pure jax.numpy;
``models`` holds thin Flax Linen modules over them; ``data``, ``metrics`` and
``training`` tie things together.
"""

__version__ = "0.1.0"
