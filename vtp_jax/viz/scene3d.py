"""A 3D picture of a rig: capture box, camera frusta with names, and skeletons.

Note: V views, P persons, J joints. World frame: z up, mm (see geometry/cameras.py).
Drawn on a matplotlib ``FigureCanvasAgg`` (no window, no pyplot state).
"""

import pathlib

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from vtp_jax.geometry.space import as_stacked_cameras
from vtp_jax.geometry.voxels import VoxelGrid
from vtp_jax.viz.overlays import VizError, as_poses, person_colors_bgr, skeleton_bones


DPI = 100
# The 12 edges of a box, as corner indices (corner bits: x, y, z).
_BOX_EDGES = ((0, 1), (2, 3), (4, 5), (6, 7), (0, 2), (1, 3), (4, 6), (5, 7),
              (0, 4), (1, 5), (2, 6), (3, 7))


def _space_box(space) -> np.ndarray:
    """(center, size) or VoxelGrid -> [8, 3] box corners, mm."""
    if isinstance(space, VoxelGrid):
        center, size = space.center_mm, space.size_mm
    else:
        center, size = space
    center = np.asarray(center, np.float64).reshape(-1)
    size = np.asarray(size, np.float64).reshape(-1)
    if center.shape != (3,) or size.shape != (3,):
        raise VizError(f"space: expected (center_mm, size_mm) with 3 values each or a VoxelGrid, "
                       f"got {space!r}")
    bits = np.array([[(i >> 2) & 1, (i >> 1) & 1, i & 1] for i in range(8)], np.float64)
    return center + (bits - 0.5) * size  # [8, 3]


def frustum_corners(cameras, depth_mm: float = 1000.0) -> np.ndarray:
    """[V, 4, 3] world points of the image corners at ``depth_mm`` in front of each camera.

    Uses the pinhole model (distortion ignored): corner pixel (u, v) -> camera ray
    ((u - cx) / fx, (v - cy) / fy, 1) * depth -> world T + R^T ray.
    """
    cams, _ = as_stacked_cameras(cameras)
    w, h = cams.image_wh[:, 0], cams.image_wh[:, 1]
    zeros = np.zeros_like(w)
    uv = np.stack([np.stack([zeros, zeros], -1), np.stack([w, zeros], -1),
                   np.stack([w, h], -1), np.stack([zeros, h], -1)], 1)  # [V, 4, 2]
    xy = (uv - cams.c[:, None, :]) / cams.f[:, None, :]
    rays = np.concatenate([xy, np.ones_like(xy[..., :1])], -1) * depth_mm  # [V, 4, 3]
    return cams.T[:, None, :] + np.einsum("vji,vkj->vki", cams.R, rays)  # R^T ray


def _rgb(color_bgr) -> tuple[float, float, float]:
    return tuple(c / 255.0 for c in color_bgr[::-1])


def _draw_poses(ax, poses, colors, *, linewidth, linestyle, label):
    for p, pose in enumerate(poses):
        color = colors[p % len(colors)]
        for a, b in skeleton_bones(pose.shape[0]):
            seg = pose[[a, b]]
            if np.isfinite(seg).all():
                ax.plot(seg[:, 0], seg[:, 1], seg[:, 2], color=color, lw=linewidth,
                        ls=linestyle, label=label if (p == 0 and label) else None)
                label = None
        ok = np.isfinite(pose).all(-1)
        ax.scatter(pose[ok, 0], pose[ok, 1], pose[ok, 2], color=[color], s=4 * linewidth,
                   depthshade=False)


def plot_scene(path, cameras, *, space=None, poses_mm=None, gt_poses_mm=None,
               frustum_depth_mm: float = 1000.0, size_px=(1000, 800), title=None,
               elev_deg: float = 30.0, azim_deg: float = -60.0) -> pathlib.Path:
    """Renders the capture box, every camera frustum (with its name) and skeletons.

    Args:
      path: output PNG.
      cameras: ``{name: Camera}`` or a V-stacked ``Camera``.
      space: the capture box, (center_mm, size_mm) or a ``VoxelGrid``; None: not drawn.
      poses_mm: [P, J, 3] (or [J, 3]) predicted joints, mm, J = 17 (COCO) or 14; one colour
        per person.
      gt_poses_mm: [P', J', 3] ground-truth joints, mm, drawn dashed in black.
      frustum_depth_mm: how far in front of each camera its frustum is drawn, mm.
      size_px: (W, H) of the PNG, px.
      title: optional figure title.
      elev_deg, azim_deg: the 3D view direction, degrees.

    Returns:
      The written path.
    """
    cams, names = as_stacked_cameras(cameras)
    w_px, h_px = (int(s) for s in size_px)
    if w_px < 50 or h_px < 50:
        raise VizError(f"plot_scene: size_px must be at least 50x50, got {size_px}")
    fig = Figure(figsize=(w_px / DPI, h_px / DPI), dpi=DPI)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(projection="3d")
    extent = [cams.T]
    if space is not None:
        box = _space_box(space)
        for a, b in _BOX_EDGES:
            ax.plot(*box[[a, b]].T, color="tab:gray", lw=1.2)
        extent.append(box)
    corners = frustum_corners(cams, frustum_depth_mm)  # [V, 4, 3]
    for v, name in enumerate(names):
        centre, quad = cams.T[v], corners[v]
        for k in range(4):
            ax.plot(*np.stack([centre, quad[k]]).T, color="tab:blue", lw=0.8)
            ax.plot(*quad[[k, (k + 1) % 4]].T, color="tab:blue", lw=0.8)
        # The image's top edge (v = 0) in red, so upside-down cameras are obvious.
        ax.plot(*quad[[0, 1]].T, color="tab:red", lw=1.6)
        ax.text(*centre, f" {name}", color="tab:blue", fontsize=9)
    extent.append(corners.reshape(-1, 3))
    if poses_mm is not None:
        poses = as_poses(poses_mm)
        colors = [_rgb(c) for c in person_colors_bgr(max(len(poses), 1))]
        _draw_poses(ax, poses, colors, linewidth=2.0, linestyle="-", label="prediction")
        extent.append(poses.reshape(-1, 3))
    if gt_poses_mm is not None:
        gt = as_poses(gt_poses_mm, "gt_poses_mm")
        _draw_poses(ax, gt, [(0.0, 0.0, 0.0)], linewidth=1.2, linestyle="--",
                    label="ground truth")
        extent.append(gt.reshape(-1, 3))
    pts = np.concatenate(extent)
    pts = pts[np.isfinite(pts).all(-1)]
    lo, hi = pts.min(0), pts.max(0)
    mid, half = (lo + hi) / 2, max(float(np.max(hi - lo)) / 2, 1.0) * 1.05
    # Equal aspect: one cube around everything, so lengths read the same on every axis.
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_zlim(mid[2] - half, mid[2] + half)
    ax.set_box_aspect((1, 1, 1))
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_zlabel("z (mm)")
    ax.view_init(elev=elev_deg, azim=azim_deg)
    if poses_mm is not None or gt_poses_mm is not None:
        handles, labels = ax.get_legend_handles_labels()
        if handles:
            ax.legend(loc="upper right", fontsize=8)
    if title:
        ax.set_title(title)
    fig.subplots_adjust(left=0.0, right=1.0, bottom=0.0, top=0.95 if title else 1.0)
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI)
    return path
