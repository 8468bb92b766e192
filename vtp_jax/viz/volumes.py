"""Pictures of 3D volumes (CPN root likelihoods, PRN joint heatmaps, projected cubes).

Note: J joints, X Y Z voxel axes (x slowest, z fastest, as in ``VoxelGrid``).
Drawn on a matplotlib ``FigureCanvasAgg`` (no window, no pyplot state).
"""

import pathlib

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from vtp_jax.geometry.voxels import VoxelGrid
from vtp_jax.viz.overlays import VizError


DPI = 100
_AXES = "xyz"


def plot_volume_slices(path, volume, *, grid: VoxelGrid | None = None, joint: int | None = None,
                       axis: str = "z", num_slices: int = 4, size_px=None,
                       title=None) -> pathlib.Path:
    """Renders the max-projection of a volume along ``axis`` and a few slices across it.

    Panels share one colour scale (the volume's min..max) and a colourbar. With ``grid``
    the panel axes and slice positions are in world mm, otherwise in voxel indices.

    Args:
      path: output PNG.
      volume: [X, Y, Z] or [J, X, Y, Z] values; a [J, ...] volume shows ``joint`` or, when
        None, the max over joints.
      grid: the ``VoxelGrid`` the volume lives on (its shape must match), optional.
      joint: which joint of a [J, X, Y, Z] volume.
      axis: "x", "y" or "z": the projection / slicing direction.
      num_slices: slices at evenly spaced indices along ``axis`` (0 for none).
      size_px: (W, H) of the PNG, px; default (320 * panels, 320).
      title: optional figure title.

    Returns:
      The written path.
    """
    vol = np.asarray(volume, np.float64)
    label = "single volume"
    if vol.ndim == 4:
        if joint is not None:
            if not -vol.shape[0] <= joint < vol.shape[0]:
                raise VizError(f"plot_volume_slices: joint {joint} out of range for "
                               f"J = {vol.shape[0]}")
            vol, label = vol[joint], f"joint {joint}"
        else:
            vol, label = vol.max(axis=0), "max over joints"
    elif vol.ndim != 3:
        raise VizError(f"plot_volume_slices: volume must be [X, Y, Z] or [J, X, Y, Z], got shape "
                       f"{vol.shape}")
    elif joint is not None:
        raise VizError("plot_volume_slices: joint given but the volume has no J axis")
    if axis not in _AXES:
        raise VizError(f"plot_volume_slices: axis must be one of 'x', 'y', 'z', got {axis!r}")
    if grid is not None and tuple(grid.shape) != vol.shape:
        raise VizError(f"plot_volume_slices: grid shape {grid.shape} != volume shape {vol.shape}")
    if int(num_slices) < 0:
        raise VizError(f"plot_volume_slices: num_slices must be >= 0, got {num_slices}")
    vol = np.nan_to_num(vol)
    a = _AXES.index(axis)
    rest = [i for i in range(3) if i != a]  # the two axes shown: rows = rest[1], cols = rest[0]
    moved = np.moveaxis(vol, a, 0)  # [N_axis, N_r0, N_r1]
    count = min(int(num_slices), moved.shape[0])
    indices = np.unique(np.round(np.linspace(0, moved.shape[0] - 1, count + 2)[1:-1]).astype(
        int)) if count else np.zeros(0, int)
    panels = [("max projection", moved.max(axis=0))]
    if grid is not None:
        coords = [np.asarray(c) for c in grid.axes_mm()]
        extent = (coords[rest[0]][0], coords[rest[0]][-1], coords[rest[1]][0],
                  coords[rest[1]][-1])
        unit = " (mm)"
        panels += [(f"{axis} = {coords[a][i]:.0f} mm", moved[i]) for i in indices]
    else:
        extent = (0, vol.shape[rest[0]] - 1, 0, vol.shape[rest[1]] - 1)
        unit = " (voxel)"
        panels += [(f"{axis} index {i}", moved[i]) for i in indices]
    if size_px is None:
        size_px = (320 * len(panels) + 80, 340)
    w_px, h_px = (int(s) for s in size_px)
    fig = Figure(figsize=(w_px / DPI, h_px / DPI), dpi=DPI)
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(panels), squeeze=False)[0]
    vmin, vmax = float(vol.min()), float(vol.max())
    if vmax <= vmin:
        vmax = vmin + 1.0
    image = None
    ratio = (extent[1] - extent[0]) / max(extent[3] - extent[2], 1e-9)
    # True proportions unless one side is far longer (a 8 m x 2 m slice would be a sliver).
    aspect = "equal" if 1 / 3 <= ratio <= 3 else "auto"
    for i, (ax, (name, img)) in enumerate(zip(axes, panels)):
        # img is [N_r0, N_r1]: transpose so r0 runs left-right and r1 bottom-up.
        image = ax.imshow(img.T, origin="lower", extent=extent, vmin=vmin, vmax=vmax,
                          cmap="viridis", interpolation="nearest", aspect=aspect)
        ax.set_title(name, fontsize=9)
        ax.set_xlabel(_AXES[rest[0]] + unit, fontsize=8)
        if i == 0:
            ax.set_ylabel(_AXES[rest[1]] + unit, fontsize=8)
        ax.tick_params(labelsize=7)
        ax.xaxis.set_major_locator(MaxNLocator(4))
        ax.yaxis.set_major_locator(MaxNLocator(4))
    # Fixed margins (constrained layout would double the rendering time).
    fig.subplots_adjust(left=0.06, right=0.93, bottom=0.16, top=0.84, wspace=0.3)
    fig.colorbar(image, cax=fig.add_axes((0.945, 0.16, 0.012, 0.68)))
    fig.suptitle(title or f"volume {vol.shape}, {label}, along {axis}", fontsize=10)
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI)
    return path
