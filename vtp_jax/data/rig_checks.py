"""Sanity checks for users' own camera rigs: catch the common calibration mistakes early.

Note: V = views/cameras, P persons, J joints.

The recurring "no detections with my cameras" reports (PROTOCOLS.md 7, item 3) come from a
handful of mistakes: a y-up / y-down world instead of z-up, metres or centimetres instead
of millimetres, cameras whose rotation is inverted or transposed (they face away from the
people), 2D detections in the wrong pixel frame (normalised, or of a resized image), and
too few cameras covering the space. ``check_rig`` runs every check and returns structured
``Finding``s; ``raise_on_errors`` turns the errors into one ``RigCheckError``.

Checks, each with a stable ``code``:
  * ``world_not_z_up``: most cameras' image-up direction R^T (0, -1, 0) lies along the
    world y axis (or camera centres vary least along y); suggests ``panoptic_axis_change``.
  * ``units_metres`` / ``units_centimetres``: the median camera distance to the camera
    centroid is < ``METRES_MAX_RADIUS`` (metres) or within ``CM_RADIUS_RANGE`` (cm).
  * ``camera_faces_away`` / ``space_outside_image``: the space centre is behind a camera,
    or in front of it but outside its image.
  * ``detections_normalised`` / ``detections_outside_image``: 2D keypoints all in [0, 1],
    or too many keypoints outside the image.
  * ``too_few_views``: fewer than 2 cameras see the space centre.
Checks that need a sane world (facing, coverage) are skipped when the frame or units
checks failed, so one mistake gives one clear message.
"""

import dataclasses
from collections.abc import Mapping, Sequence

import numpy as np

from vtp_jax.data.calibration import PANOPTIC_AXES
from vtp_jax.geometry.cameras import Camera
from vtp_jax.geometry.space import SpaceError, as_stacked_cameras, estimate_capture_space, visible
from vtp_jax.geometry.voxels import VoxelGrid


ERROR, WARNING, INFO = "error", "warning", "info"
# Median camera-to-centroid distance below this: the rig is in metres.
METRES_MAX_RADIUS = 50.0
# Median camera-to-centroid distance in this range: the rig is in centimetres.
CM_RADIUS_RANGE = (200.0, 1000.0)
# An upright camera in a z-up world has |up_z| well above |up_y|; this many must agree.
UP_AXIS_MIN_FRACTION = 0.5
UP_AXIS_MIN_COMPONENT = 0.7
# Camera centres this flat along y (relative to the widest axis), with z spread: y is up.
FLAT_AXIS_RATIO = 0.15
# More than this fraction of scored keypoints outside the image means a pixel-frame mistake.
OUTSIDE_FRACTION = 0.1
MIN_VIEWS = 2
# Panoptic's y-down world -> z-up world (PROTOCOLS.md 1.2): R' = R M, T' = M^T T.
PANOPTIC_M = PANOPTIC_AXES


class RigCheckError(ValueError):
    """A camera rig failed a sanity check (the message lists every error)."""


@dataclasses.dataclass(frozen=True)
class Finding:
    """One result of a rig check.

    Attributes:
      severity: "error" (the pipeline will not work), "warning" (suspicious) or "info".
      code: stable identifier of the check, e.g. "units_metres".
      message: what is wrong, naming the camera and what was expected, and the fix.
      camera: the camera name the finding is about, or None for the whole rig.
    """

    severity: str
    code: str
    message: str
    camera: str | None = None

    def __str__(self) -> str:
        return f"[{self.severity}] {self.code}: {self.message}"


def panoptic_axis_change(cameras, *, up: str = "-y", scale_to_mm: float = 1.0):
    """Re-expresses cameras given in a y-vertical world in the z-up world (and in mm).

    ``up="-y"`` (y points down, CMU Panoptic): new point = M^T X = (x, z, -y), so
    R' = R M and T' = M^T T with M = [[1, 0, 0], [0, 0, -1], [0, 1, 0]] (PROTOCOLS.md 1.2).
    ``up="+y"`` (y points up, e.g. OpenGL/Unity): new point = M X = (x, -z, y), so
    R' = R M^T and T' = M T. ``scale_to_mm`` multiplies T (10 for cm, 1000 for m).

    Args:
      cameras: ``{name: Camera}`` or a V-stacked ``Camera``.
      up: which world axis points up in the input, "-y" or "+y".
      scale_to_mm: factor from the input length unit to mm.

    Returns:
      The same container type with converted ``R`` and ``T``; intrinsics unchanged.
    """
    if up not in ("-y", "+y"):
        raise RigCheckError(f"panoptic_axis_change: up must be '-y' or '+y', got {up!r}")
    to_new = PANOPTIC_M.T if up == "-y" else PANOPTIC_M  # new = to_new @ old

    def convert(camera: Camera) -> Camera:
        R = np.asarray(camera.R, np.float64)
        T = np.asarray(camera.T, np.float64)
        new_R = np.einsum("...ij,kj->...ik", R, to_new)  # R' = R to_new^T
        new_T = np.einsum("ij,...j->...i", to_new, T) * scale_to_mm
        dtype = np.asarray(camera.R).dtype
        return dataclasses.replace(camera, R=new_R.astype(dtype), T=new_T.astype(dtype))

    if isinstance(cameras, Mapping):
        return {name: convert(cam) for name, cam in cameras.items()}
    return convert(cameras)


def _check_up_axis(cams: Camera, names: list[str]) -> list[Finding]:
    up = -cams.R[:, 1, :]  # [V, 3] R^T (0, -1, 0): the image-up direction in the world.
    along_y = (np.abs(up[:, 1]) >= UP_AXIS_MIN_COMPONENT) & (np.abs(up[:, 1]) > np.abs(up[:, 2]))
    findings = []
    if along_y.mean() > UP_AXIS_MIN_FRACTION:
        sign = float(np.sign(np.median(up[along_y, 1])))
        direction = "+y" if sign > 0 else "-y"
        which = ", ".join(n for n, a in zip(names, along_y) if a)
        fix = ("panoptic_axis_change(cameras)" if direction == "-y"
               else "panoptic_axis_change(cameras, up='+y')")
        findings.append(Finding(
            ERROR, "world_not_z_up",
            f"cameras {which} are upright with their image-up direction R^T (0, -1, 0) along "
            f"world {direction}, not +z: the world's up axis looks like {direction} "
            f"({'y down, like CMU Panoptic' if direction == '-y' else 'y up'}); vtp_jax "
            f"expects z up. Fix: {fix} (M = [[1,0,0],[0,0,-1],[0,1,0]])"))
        return findings
    if len(names) >= 3:
        spread = np.ptp(cams.T, axis=0)  # [3]
        if (spread[1] < FLAT_AXIS_RATIO * spread.max() and spread[2] > 0.5 * spread.max()
                and spread[2] > spread[1]):
            findings.append(Finding(
                WARNING, "world_not_z_up",
                f"camera centres spread {spread[2]:.0f} along z but only {spread[1]:.0f} along y"
                f" (x {spread[0]:.0f}): cameras are usually mounted at similar heights, so y may"
                " be the vertical axis; vtp_jax expects z up. If so, apply "
                "panoptic_axis_change(cameras) (y down) or up='+y' (y up)"))
    return findings


def _check_units(cams: Camera) -> list[Finding]:
    if cams.T.shape[0] < 2:
        return []
    radius = float(np.median(np.linalg.norm(cams.T - cams.T.mean(axis=0), axis=-1)))
    if radius < METRES_MAX_RADIUS:
        return [Finding(
            ERROR, "units_metres",
            f"the cameras lie a median {radius:.3g} units from their centroid; a rig in mm is "
            f"metres across (> {METRES_MAX_RADIUS:g}): T looks like metres. Multiply T by 1000 "
            "(or load an OpenCV file with units 'm')")]
    if CM_RADIUS_RANGE[0] <= radius <= CM_RADIUS_RANGE[1]:
        return [Finding(
            ERROR, "units_centimetres",
            f"the cameras lie a median {radius:.0f} units from their centroid; a room-size rig "
            f"in mm is {CM_RADIUS_RANGE[1]:.0f}+ mm: T looks like centimetres. Multiply T by 10 "
            "(or load an OpenCV file with units 'cm')")]
    if radius < CM_RADIUS_RANGE[0]:
        return [Finding(
            WARNING, "units_unclear",
            f"the cameras lie a median {radius:.0f} mm from their centroid, too small for a "
            "people-capture rig in mm and too large for metres: check the units of T")]
    return []


def _space_center(cams: Camera, space) -> tuple[np.ndarray | None, list[Finding]]:
    if space is None:
        # Two views when there are two, else whatever a single camera sees.
        for min_views in sorted({min(MIN_VIEWS, cams.R.shape[0]), 1}, reverse=True):
            try:
                center, _ = estimate_capture_space(cams, min_views=min_views)
                return np.asarray(center, np.float64), []
            except SpaceError as e:
                error = e
        return None, [Finding(ERROR, "too_few_views", f"no camera sees the floor: {error}")]
    if isinstance(space, VoxelGrid):
        return np.asarray(space.center_mm, np.float64), []
    center = np.asarray(space[0], np.float64).reshape(-1)
    if center.shape != (3,):
        raise RigCheckError(f"check_rig: space must be a VoxelGrid or (center_mm, size_mm) with "
                            f"3 values each, got center {space[0]!r}")
    return center, []


def _check_facing(cams: Camera, names: list[str], center: np.ndarray) -> list[Finding]:
    findings = []
    seen = visible(cams, center[None])[:, 0]  # [V]
    depth = np.einsum("vj,vj->v", cams.R[:, 2, :], center[None] - cams.T)  # [V]
    for v, name in enumerate(names):
        if depth[v] <= 0:
            findings.append(Finding(
                ERROR, "camera_faces_away",
                f"camera {name!r}: the capture-space centre {np.round(center).tolist()} mm is "
                f"behind it (depth {depth[v]:.0f} mm, expected > 0): R may be camera->world "
                "(transpose it) or T may be the OpenCV t (use T = -R^T t)", name))
        elif not seen[v]:
            findings.append(Finding(
                WARNING, "space_outside_image",
                f"camera {name!r}: the capture-space centre {np.round(center).tolist()} mm "
                f"projects outside its {cams.image_wh[v, 0]:g}x{cams.image_wh[v, 1]:g} image: "
                "check R, the image size and the space centre", name))
    count = int(seen.sum())
    if count < MIN_VIEWS:
        findings.append(Finding(
            ERROR, "too_few_views",
            f"only {count} camera(s) ({', '.join(n for n, s in zip(names, seen) if s) or 'none'}"
            f") see the capture-space centre {np.round(center).tolist()} mm; at least "
            f"{MIN_VIEWS} are needed to locate people in 3D"))
    return findings


def _detection_views(detections, names: list[str]) -> list[tuple[str, np.ndarray]]:
    """Detections -> [(camera name, [N, 2 or 3] keypoints)], padding dropped."""
    def one(frame):
        if hasattr(frame, "poses") and hasattr(frame, "count"):  # FrameDetections
            return [(names[v], np.asarray(frame.poses[v, : int(frame.count[v])]))
                    for v in range(len(names))]
        raise RigCheckError("check_rig: detections must be {camera name: keypoints}, a list of "
                            "per-view keypoints, FrameDetections or {frame: FrameDetections}")

    if hasattr(detections, "poses"):
        views = one(detections)
    elif isinstance(detections, Mapping) and detections and all(
            hasattr(d, "poses") for d in detections.values()):
        views = [item for frame in detections.values() for item in one(frame)]
    elif isinstance(detections, Mapping):
        unknown = [n for n in detections if str(n) not in names]
        if unknown:
            raise RigCheckError(f"check_rig: detections name unknown cameras {unknown}; "
                                f"expected names among {names}")
        views = [(str(n), np.asarray(d, np.float64)) for n, d in detections.items()]
    elif isinstance(detections, Sequence):
        if len(detections) != len(names):
            raise RigCheckError(f"check_rig: detections hold {len(detections)} views, expected "
                                f"one per camera ({len(names)})")
        views = [(n, np.asarray(d, np.float64)) for n, d in zip(names, detections)]
    else:
        raise RigCheckError(f"check_rig: unsupported detections type {type(detections).__name__}")
    out = []
    for name, kp in views:
        if kp.size == 0:
            continue
        if kp.shape[-1] not in (2, 3):
            raise RigCheckError(f"check_rig: camera {name!r}: detections must be [..., 2] "
                                f"(u, v) or [..., 3] (u, v, score) px, got shape {kp.shape}")
        flat = kp.reshape(-1, kp.shape[-1])
        if flat.shape[1] == 3:
            flat = flat[flat[:, 2] > 0]  # zero score: padding / undetected joint
        out.append((name, flat[:, :2]))
    return out


def _check_detections(cams: Camera, names: list[str], detections) -> list[Finding]:
    findings = []
    index = {n: i for i, n in enumerate(names)}
    per_camera: dict[str, list[np.ndarray]] = {}
    for name, uv in _detection_views(detections, names):
        per_camera.setdefault(name, []).append(uv)
    for name, chunks in per_camera.items():
        uv = np.concatenate(chunks)
        if len(uv) == 0:
            continue
        w, h = cams.image_wh[index[name]]
        if uv.min() >= 0.0 and uv.max() <= 1.0:
            findings.append(Finding(
                ERROR, "detections_normalised",
                f"camera {name!r}: all {len(uv)} keypoints lie in [0, 1]: they look normalised; "
                f"expected pixels of the {w:g}x{h:g} original image (multiply u by {w:g} and v by "
                f"{h:g})", name))
            continue
        outside = (uv[:, 0] < 0) | (uv[:, 0] >= w) | (uv[:, 1] < 0) | (uv[:, 1] >= h)
        fraction = float(outside.mean())
        if fraction > OUTSIDE_FRACTION:
            scale = np.max(uv, axis=0) / np.array([w, h])
            findings.append(Finding(
                ERROR, "detections_outside_image",
                f"camera {name!r}: {100 * fraction:.0f}% of {len(uv)} keypoints fall outside the "
                f"{w:g}x{h:g} image (expected <= {100 * OUTSIDE_FRACTION:.0f}%); the largest "
                f"(u, v) is {scale[0]:.2f} x W, {scale[1]:.2f} x H: detections may come from a "
                "resized or cropped image, the image size may be wrong, or views may be swapped",
                name))
    return findings


def check_rig(cameras, *, space=None, detections=None) -> list[Finding]:
    """Runs every rig sanity check.

    Args:
      cameras: ``{name: Camera}`` or a V-stacked ``Camera`` (names "0".."V-1").
      space: the capture space, a ``VoxelGrid`` or (center_mm, size_mm); default: estimated
        with ``estimate_capture_space`` (min_views=2, else 1).
      detections: optional 2D keypoints, original-image px: ``{camera name: [..., 2|3]}``,
        a per-camera list of such arrays, a ``FrameDetections`` or ``{frame:
        FrameDetections}`` (rows with score 0 are padding).

    Returns:
      The findings, errors first; empty for a sane rig.
    """
    cams, names = as_stacked_cameras(cameras)
    frame = _check_up_axis(cams, names)
    units = _check_units(cams)
    findings = frame + units
    if detections is not None:
        findings += _check_detections(cams, names, detections)
    if any(f.severity == ERROR for f in frame + units):
        findings.append(Finding(INFO, "checks_skipped",
                                "facing and coverage checks skipped until the world frame and "
                                "units are fixed"))
    else:
        center, extra = _space_center(cams, space)
        findings += extra
        if center is not None:
            findings += _check_facing(cams, names, center)
    order = {ERROR: 0, WARNING: 1, INFO: 2}
    return sorted(findings, key=lambda f: order[f.severity])


def raise_on_errors(findings: Sequence[Finding]) -> None:
    """Raises ``RigCheckError`` listing every error finding; does nothing otherwise."""
    errors = [f for f in findings if f.severity == ERROR]
    if errors:
        raise RigCheckError("camera rig check failed:\n" + "\n".join(f"  {f}" for f in errors))
