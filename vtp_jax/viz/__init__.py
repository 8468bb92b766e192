"""Figures and videos for rigs, poses and volumes (matplotlib Agg canvases + OpenCV).

Nothing here opens a window: figures are drawn on ``FigureCanvasAgg`` canvases, never
through ``pyplot``, so the module works on headless machines and does not change the
global matplotlib backend. Every function returns the written path or the image array.

* ``plot_scene``: 3D view of the capture box, camera frusta and skeletons.
* ``draw_overlays`` / ``save_overlay_grid``: 3D poses reprojected onto every view.
* ``plot_volume_slices``: max-projection and slices of a [X, Y, Z] / [J, X, Y, Z] volume.
* ``write_video``: BGR frames -> mp4 (mp4v).
"""

from vtp_jax.viz.overlays import draw_overlays, save_overlay_grid, skeleton_bones, write_video
from vtp_jax.viz.scene3d import plot_scene
from vtp_jax.viz.volumes import plot_volume_slices

__all__ = ["draw_overlays", "plot_scene", "plot_volume_slices", "save_overlay_grid",
           "skeleton_bones", "write_video"]
