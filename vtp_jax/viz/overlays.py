"""3D poses reprojected onto every camera view, overlay grids, and mp4 videos (OpenCV).

Note: V views, P persons, J joints (COCO-17 or the 14-joint Shelf/Campus skeleton).
Images are OpenCV BGR uint8 arrays [H, W, 3]; pixel (0, 0) is the centre of the top-left
pixel, as in ``vtp_jax.geometry.cameras``.
"""

import os
import pathlib

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from vtp_jax.geometry.cameras import project_points
from vtp_jax.geometry.space import as_stacked_cameras
from vtp_jax.metrics.joints14 import LIMBS as JOINTS14_LIMBS
from vtp_jax.skeletons import COCO17_BONES, NUM_COCO_JOINTS, NUM_JOINTS14


# The 14-joint PCP limbs plus the torso outline and the neck, for drawing.
JOINTS14_BONES = JOINTS14_LIMBS + ((2, 3), (8, 9), (2, 8), (3, 9), (8, 12), (9, 12))
# COCO-17 bones plus ear-shoulder links (as in the COCO skeleton) so the head joins the body.
COCO17_DRAW_BONES = COCO17_BONES + ((3, 5), (4, 6))
# Blank canvas grey level: dark, so skeletons stand out and the image is never uniform.
CANVAS_GREY = 48
GT_COLOR_BGR = (255, 255, 255)


# Every camera x every pose: [V] cameras, [P, J, 3] mm -> [V, P, J, 2] px, [V, P, J].
_project_views = jax.jit(jax.vmap(project_points, in_axes=(0, None)))


class VizError(ValueError):
    """Bad input to a visualisation function."""


def skeleton_bones(num_joints: int) -> tuple[tuple[int, int], ...]:
    """The bones (joint index pairs) to draw for a COCO-17 or 14-joint skeleton."""
    if num_joints == NUM_COCO_JOINTS:
        return COCO17_DRAW_BONES
    if num_joints == NUM_JOINTS14:
        return JOINTS14_BONES
    raise VizError(f"poses: expected {NUM_COCO_JOINTS} (COCO-17) or {NUM_JOINTS14} (Shelf/Campus)"
                   f" joints, got J = {num_joints}")


def as_poses(poses_mm, name: str = "poses_mm") -> np.ndarray:
    """[J, 3] or [P, J, 3] mm -> float64 [P, J, 3]; persons with no finite joint dropped."""
    arr = np.asarray(poses_mm, np.float64)
    if arr.ndim == 2:
        arr = arr[None]
    if arr.ndim != 3 or arr.shape[-1] != 3:
        raise VizError(f"{name}: expected [P, J, 3] (or [J, 3]) joints in mm, got shape "
                       f"{arr.shape}")
    if arr.shape[0]:
        skeleton_bones(arr.shape[1])
    return arr[np.isfinite(arr).all(axis=-1).any(axis=-1)]


def person_colors_bgr(count: int) -> list[tuple[int, int, int]]:
    """``count`` well-separated saturated BGR colours (golden-ratio hues)."""
    hues = (np.arange(count) * 0.618034 % 1.0 * 180).astype(np.uint8)  # OpenCV hue 0..179
    hsv = np.stack([hues, np.full(count, 230, np.uint8), np.full(count, 255, np.uint8)], -1)
    bgr = cv2.cvtColor(hsv[None], cv2.COLOR_HSV2BGR)[0]
    return [tuple(int(c) for c in color) for color in bgr]


def _load_image(image, view: str, wh: tuple[int, int]) -> np.ndarray:
    if isinstance(image, (str, os.PathLike)):
        arr = cv2.imread(str(image), cv2.IMREAD_COLOR)
        if arr is None:
            raise VizError(f"images: view {view!r}: cannot read image file {image}")
    else:
        arr = np.asarray(image)
        if arr.ndim == 2:
            arr = cv2.cvtColor(arr.astype(np.uint8), cv2.COLOR_GRAY2BGR)
        if arr.ndim != 3 or arr.shape[2] not in (3, 4):
            raise VizError(f"images: view {view!r}: expected an [H, W, 3] BGR array, got shape "
                           f"{arr.shape}")
        if arr.dtype != np.uint8:
            arr = np.clip(arr * (255.0 if arr.max() <= 1.0 else 1.0), 0, 255).astype(np.uint8)
        arr = np.ascontiguousarray(arr[..., :3])
    if (arr.shape[1], arr.shape[0]) != wh:
        raise VizError(f"images: view {view!r}: image is {arr.shape[1]}x{arr.shape[0]} px but the "
                       f"camera's image_wh is {wh[0]}x{wh[1]}: projections would be misplaced")
    return arr.copy()


def _draw_skeletons(canvas, uv, ok, colors, thickness, radius):
    """Draws [P, J, 2] pixel skeletons (ok [P, J] marks drawable joints) in place."""
    bones = skeleton_bones(uv.shape[1]) if uv.shape[0] else ()
    shift = 4  # sub-pixel precision for cv2 drawing (coordinates * 2^shift)
    pts = np.round(np.clip(uv, -1e5, 1e5) * (1 << shift)).astype(np.int64)
    for p in range(uv.shape[0]):
        color = colors[p % len(colors)]
        for a, b in bones:
            if ok[p, a] and ok[p, b]:
                cv2.line(canvas, tuple(pts[p, a]), tuple(pts[p, b]), color, thickness,
                         cv2.LINE_AA, shift)
        for j in np.flatnonzero(ok[p]):
            cv2.circle(canvas, tuple(pts[p, j]), radius * (1 << shift), color, -1, cv2.LINE_AA,
                       shift)


def draw_overlays(cameras, poses_mm, *, images=None, gt=None) -> list[np.ndarray]:
    """Reprojects 3D poses onto every view.

    Each pose is projected with ``project_points``; joints behind a camera or non-finite
    are not drawn. Predictions get one colour per person, ground truth is drawn thinner in
    white on top. The camera name is written in the top-left corner.

    Args:
      cameras: ``{name: Camera}`` or a V-stacked ``Camera``.
      poses_mm: [P, J, 3] (or [J, 3]) world joints, mm; J = 17 (COCO) or 14.
      images: optional list of V images (paths or BGR uint8 arrays [H, W, 3] of each
        camera's image size); default: a dark canvas of each camera's image size.
      gt: optional [P', J', 3] ground-truth joints, mm.

    Returns:
      V BGR uint8 arrays [H, W, 3].
    """
    cams, names = as_stacked_cameras(cameras)
    poses = as_poses(poses_mm)
    gt_poses = as_poses(gt, "gt") if gt is not None else None
    if images is not None and len(images) != len(names):
        raise VizError(f"images: expected one image per camera ({len(names)}), got {len(images)}")
    cams32 = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), cams)

    def to_pixels(p):
        if p is None or p.shape[0] == 0:
            return None
        uv, in_front = _project_views(cams32, jnp.asarray(np.nan_to_num(p), jnp.float32))
        ok = np.asarray(in_front) & np.isfinite(p).all(-1)[None]
        return np.asarray(uv, np.float64), ok  # [V, P, J, 2], [V, P, J]

    pred_px, gt_px = to_pixels(poses), to_pixels(gt_poses)
    colors = person_colors_bgr(max(poses.shape[0], 1))
    out = []
    for v, name in enumerate(names):
        wh = (int(cams.image_wh[v, 0]), int(cams.image_wh[v, 1]))
        if images is None:
            canvas = np.full((wh[1], wh[0], 3), CANVAS_GREY, np.uint8)
        else:
            canvas = _load_image(images[v], name, wh)
        scale = max(wh) / 1000.0
        thickness, radius = max(1, round(3 * scale)), max(2, round(4 * scale))
        if pred_px is not None:
            _draw_skeletons(canvas, pred_px[0][v], pred_px[1][v], colors, thickness, radius)
        if gt_px is not None:
            _draw_skeletons(canvas, gt_px[0][v], gt_px[1][v], [GT_COLOR_BGR],
                            max(1, thickness // 2), max(1, radius // 2))
        font = max(0.4, 0.8 * scale)
        cv2.putText(canvas, f"cam {name}", (int(8 * scale) + 4, int(30 * scale) + 12),
                    cv2.FONT_HERSHEY_SIMPLEX, font, (255, 255, 255), max(1, round(2 * scale)),
                    cv2.LINE_AA)
        out.append(canvas)
    return out


def save_overlay_grid(path, overlays, cols: int = 3) -> pathlib.Path:
    """Tiles BGR images row by row into one PNG/JPEG.

    Images of different sizes are scaled to the height of the first one (aspect kept) and
    padded to the widest; empty cells are black.

    Args:
      path: output file; the extension picks the format (cv2.imwrite).
      overlays: list of BGR uint8 [H, W, 3] arrays.
      cols: images per row.

    Returns:
      The written path.
    """
    if not overlays:
        raise VizError("save_overlay_grid: overlays is empty")
    if int(cols) < 1:
        raise VizError(f"save_overlay_grid: cols must be >= 1, got {cols}")
    height = overlays[0].shape[0]
    tiles = [img if img.shape[0] == height else
             cv2.resize(img, (round(img.shape[1] * height / img.shape[0]), height),
                        interpolation=cv2.INTER_AREA) for img in overlays]
    width = max(t.shape[1] for t in tiles)
    cols = min(int(cols), len(tiles))
    rows = -(-len(tiles) // cols)
    grid = np.zeros((rows * height, cols * width, 3), np.uint8)
    for i, tile in enumerate(tiles):
        r, c = divmod(i, cols)
        grid[r * height:(r + 1) * height, c * width:c * width + tile.shape[1]] = tile[..., :3]
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), grid):
        raise VizError(f"save_overlay_grid: OpenCV could not write {path} (unknown extension?)")
    return path


def write_video(path, frames, fps: float = 10) -> pathlib.Path:
    """Writes BGR frames to a video with ``cv2.VideoWriter`` (mp4v fourcc).

    Args:
      path: output file, normally ``.mp4``.
      frames: list of BGR uint8 [H, W, 3] (or grey [H, W]) arrays, all the same size.
      fps: frames per second.

    Returns:
      The written path.
    """
    if len(frames) == 0:
        raise VizError("write_video: frames is empty")
    first = np.asarray(frames[0])
    h, w = first.shape[:2]
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (w, h))
    if not writer.isOpened():
        raise VizError(f"write_video: OpenCV cannot open a mp4v writer for {path}")
    try:
        for i, frame in enumerate(frames):
            frame = np.asarray(frame)
            if frame.shape[:2] != (h, w):
                raise VizError(f"write_video: frame {i} is {frame.shape[1]}x{frame.shape[0]}, "
                               f"expected {w}x{h} like frame 0")
            if frame.ndim == 2:
                frame = cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
            writer.write(np.ascontiguousarray(frame[..., :3].astype(np.uint8)))
    finally:
        writer.release()
    return path
