"""Axis vocabulary and array aliases shared by the whole package.

Axis letters used in shapes, annotations and comments:
  B batch, V views/cameras, P persons/proposals (padded to P_max), J joints,
  H W heatmap rows/columns, X Y Z voxel-grid axes (x slowest, z fastest),
  L token sequence length, N buckets, C channels, D coordinate dims / head dim.

Units: world coordinates are millimetres (z up); image coordinates are pixels
of the original image unless a name says ``_hm`` (heatmap pixels).
"""

import jax

Array = jax.Array
PRNGKey = jax.Array
