"""Camera calibration files -> ordered ``{name: Camera}`` dicts (and back).

``load_calibration(path)`` detects one of three formats:

1. **VoxelPose JSON** (Shelf/Campus ``calibration_*.json``): a dict keyed by camera name
   ("0", "1", ...), each ``{"R": 3x3 world->camera, "T": 3x1 camera centre (mm),
   "fx", "fy", "cx", "cy", "k": 3x1 (k1, k2, k3), "p": 2x1 (p1, p2)}``. These files hold
   no image size: it comes from ``image_wh=``, an optional per-camera ``"image_wh"``
   field (written by ``save_calibration_voxelpose``), or the known table
   ``KNOWN_IMAGE_WH`` (Shelf 1032x776, Campus 360x288) matched by file name, else by
   camera count (with a warning). Otherwise a ``CalibrationError`` asks for ``image_wh``.
2. **CMU Panoptic** ``calibration_<seq>.json``: ``{"cameras": [{"panel", "node", "K",
   "distCoef": [k1, k2, p1, p2, k3], "R", "t" (cm, x_cam = R X + t), "resolution"?}]}``.
   The y-down cm world becomes z-up mm (PROTOCOLS.md 1.2): with
   M = [[1, 0, 0], [0, 0, -1], [0, 1, 0]], R' = R M and T = -R'^T t * 10.
   ``cameras=[(panel, node), ...]`` picks views (default ``PANOPTIC_VOXELPOSE_CAMERAS``,
   in that order); names are "PP_NN" (e.g. "00_12"). Image size: ``resolution``, else
   1920x1080 for HD (panel 0) and 640x480 for VGA.
3. **Plain OpenCV** (JSON, or YAML when PyYAML is installed)::

       {"units": "mm",                   # optional: "mm" (default) | "cm" | "m"
        "cameras": {
          "<name>": {
            "K": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]],   # px, no skew
            "dist": [k1, k2, p1, p2] or [k1, k2, p1, p2, k3],  # optional, default 0
            "R": 3x3 world->camera rotation  OR  "rvec": [3] Rodrigues vector,
            "t": [3],                      # x_cam = R X + t, in `units`
            "image_size": [W, H]}}}        # px

   The world must be z up (VoxelPose's convention); translations are converted to mm.

Every bad input raises ``CalibrationError`` naming the file, the camera, the field and
what was expected. Plausibility checks (``check_units=True``) reject rigs whose camera
centres look like metres or centimetres.
"""

import json
import pathlib
import warnings
from collections.abc import Mapping, Sequence

import cv2
import numpy as np

from vtp_jax.geometry.cameras import Camera


class CalibrationError(ValueError):
    """A calibration file is malformed, inconsistent or implausible."""


# Original image sizes (W, H) px of the datasets whose calibration files omit them.
KNOWN_IMAGE_WH = {"shelf": ((1032, 776), 5), "campus": ((360, 288), 3)}
# The five HD cameras (panel, node) VoxelPose uses on CMU Panoptic, in its order.
PANOPTIC_VOXELPOSE_CAMERAS = ((0, 12), (0, 6), (0, 23), (0, 13), (0, 3))
# Panoptic's y-down world -> z-up world (PROTOCOLS.md 1.2).
PANOPTIC_AXES = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
PANOPTIC_DEFAULT_WH = {"hd": (1920, 1080), "vga": (640, 480)}
UNITS_TO_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0}
ORTHONORMAL_TOL = 1e-3
# A multi-camera rig spread (max distance between centres) below this looks like m or cm.
MIN_RIG_SPREAD_MM = 100.0
# All centres within this distance of the origin suggests metres.
METRES_RADIUS = 20.0
SMALL_RIG_SPREAD_MM = 500.0


class _Where:
    """Formats 'file, camera, field' prefixes for error messages."""

    def __init__(self, path, camera=None):
        self.path, self.camera = str(path), camera

    def error(self, field, expected, got=None) -> CalibrationError:
        where = f"{self.path}" + (f": camera {self.camera!r}" if self.camera is not None else "")
        got_text = "" if got is None else f", got {_short(got)}"
        return CalibrationError(f"{where}: field {field!r}: expected {expected}{got_text}")

    def camera_(self, camera) -> "_Where":
        return _Where(self.path, camera)


def _short(value, limit=120) -> str:
    text = repr(value.tolist() if isinstance(value, np.ndarray) else value)
    return text if len(text) <= limit else text[:limit] + "..."


def _array(where: _Where, entry: Mapping, field: str, shapes, expected: str) -> np.ndarray:
    """entry[field] as finite float64 reshaped to the first matching shape."""
    if field not in entry:
        raise where.error(field, f"{expected} (missing; keys present: {sorted(entry)})")
    try:
        value = np.asarray(entry[field], dtype=np.float64)
    except (TypeError, ValueError):
        raise where.error(field, f"numbers forming {expected}", entry[field]) from None
    for shape in shapes:
        # Vectors may also be written as columns (VoxelPose's 3x1) or rows.
        accepted = {shape} if len(shape) != 1 else {shape, (shape[0], 1), (1, shape[0])}
        if shape == (1,):
            accepted.add(())
        if value.shape in accepted:
            value = value.reshape(shape)
            break
    else:
        raise where.error(field, expected, f"shape {value.shape}")
    if not np.all(np.isfinite(value)):
        raise where.error(field, f"finite values ({expected})", value)
    return value


def _check_rotation(where: _Where, R: np.ndarray, field: str = "R") -> np.ndarray:
    err = np.max(np.abs(R @ R.T - np.eye(3)))
    if err > ORTHONORMAL_TOL:
        raise where.error(field, f"an orthonormal 3x3 rotation (|R R^T - I| <= {ORTHONORMAL_TOL})",
                          f"|R R^T - I| = {err:.3g}")
    det = np.linalg.det(R)
    if abs(det - 1.0) > ORTHONORMAL_TOL:
        raise where.error(field, "a proper rotation with det(R) = +1 (not a reflection)",
                          f"det = {det:.6g}")
    return R


def _check_focal(where: _Where, fx: float, fy: float, field: str):
    if not (fx > 0 and fy > 0):
        raise where.error(field, "positive focal lengths fx, fy (px)", (fx, fy))


def _check_image_wh(where: _Where, wh, field: str) -> tuple[int, int]:
    value = np.asarray(wh, dtype=np.float64).reshape(-1)
    if value.shape != (2,) or not np.all(np.isfinite(value)) or np.any(value <= 0):
        raise where.error(field, "a positive image size [W, H] px", wh)
    return float(value[0]), float(value[1])


def _scalar(where: _Where, entry: Mapping, field: str) -> float:
    return float(_array(where, entry, field, [(1,)], "a number")[0])


def _read(path: pathlib.Path):
    where = _Where(path)
    if not path.is_file():
        raise CalibrationError(f"{path}: calibration file not found")
    text = path.read_text()
    if path.suffix.lower() in (".yaml", ".yml"):
        try:
            import yaml
        except ImportError:
            raise CalibrationError(
                f"{path}: YAML calibration needs PyYAML (pip install pyyaml), or convert the "
                "file to JSON") from None
        try:
            return yaml.safe_load(text)
        except yaml.YAMLError as e:
            raise CalibrationError(f"{path}: not valid YAML: {e}") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise where.error("<file>", f"valid JSON ({e})") from None


def _detect(path: pathlib.Path, content) -> str:
    if isinstance(content, Mapping):
        cams = content.get("cameras")
        if isinstance(cams, list):
            return "panoptic"
        if isinstance(cams, Mapping):
            return "opencv"
        if content and all(isinstance(v, Mapping) for v in content.values()) and any(
                "T" in v or "fx" in v for v in content.values()):
            return "voxelpose"
    raise CalibrationError(
        f"{path}: unknown calibration format: expected a VoxelPose dict of cameras "
        "{name: {R, T, fx, fy, cx, cy, k, p}}, a CMU Panoptic {'cameras': [...]} list, or an "
        "OpenCV {'cameras': {name: {K, dist, R|rvec, t, image_size}}, 'units'} description; "
        f"got top-level {type(content).__name__}"
        + (f" with keys {sorted(content)[:8]}" if isinstance(content, Mapping) else ""))


def _select(where: _Where, available: dict, cameras) -> list:
    if cameras is None:
        return list(available)
    names = [str(c) for c in cameras]
    missing = [n for n in names if n not in available]
    if missing:
        raise where.error("cameras", f"camera names among {list(available)}", missing)
    return names


def _check_rig(where: _Where, centres_mm: dict[str, np.ndarray], units_hint: str):
    if len(centres_mm) < 2:
        return
    pts = np.stack(list(centres_mm.values()))  # [V, 3]
    spread = float(np.max(np.linalg.norm(pts[:, None] - pts[None], axis=-1)))
    if np.all(np.linalg.norm(pts, axis=-1) < METRES_RADIUS):
        raise where.error(
            units_hint, "camera centres in millimetres: all centres are within "
            f"{METRES_RADIUS} of the origin, which looks like metres (multiply by 1000, or set "
            "units 'm' / 'cm'); pass check_units=False to accept", f"spread {spread:.3g} mm")
    if spread < MIN_RIG_SPREAD_MM:
        raise where.error(
            units_hint, f"camera centres in millimetres spread over >= {MIN_RIG_SPREAD_MM} mm; "
            "this rig looks like it is in metres or cm (convert to mm); pass check_units=False "
            "to accept", f"spread {spread:.3g} mm")
    if spread < SMALL_RIG_SPREAD_MM:
        warnings.warn(f"{where.path}: camera centres span only {spread:.0f} mm; check the units "
                      "(mm expected, not cm or m)", stacklevel=3)


def _make(R, T_mm, fx, fy, cx, cy, k, p, image_wh, dtype) -> Camera:
    return Camera.create(R=R, T=T_mm, fx=fx, fy=fy, cx=cx, cy=cy, k=k, p=p, image_wh=image_wh,
                         dtype=dtype)


def _known_wh(path: pathlib.Path, count: int):
    stem = path.name.lower()
    for name, (wh, n) in KNOWN_IMAGE_WH.items():
        if name in stem:
            return wh
    for name, (wh, n) in KNOWN_IMAGE_WH.items():
        if n == count:
            warnings.warn(f"{path}: no image size in the file; assuming the {name} size {wh} "
                          f"from the camera count {count}. Pass image_wh=(W, H) to be explicit.",
                          stacklevel=4)
            return wh
    return None


def _load_voxelpose(where, path, content, cameras, image_wh, dtype, check_units):
    names = list(content)
    if all(str(n).isdigit() for n in names):
        names = sorted(names, key=int)
    names = _select(where, {n: None for n in names}, cameras)
    default_wh = None
    if image_wh is None and not all("image_wh" in content[n] for n in names):
        default_wh = _known_wh(path, len(content))
    out, centres = {}, {}
    for name in names:
        w = where.camera_(name)
        entry = content[name]
        if not isinstance(entry, Mapping):
            raise w.error("<camera>", "a dict with R, T, fx, fy, cx, cy, k, p", entry)
        R = _check_rotation(w, _array(w, entry, "R", [(3, 3)], "a 3x3 rotation"))
        T = _array(w, entry, "T", [(3,)], "a 3x1 camera centre (mm)")
        fx, fy = _scalar(w, entry, "fx"), _scalar(w, entry, "fy")
        _check_focal(w, fx, fy, "fx/fy")
        cx, cy = _scalar(w, entry, "cx"), _scalar(w, entry, "cy")
        k = _array(w, entry, "k", [(3,)], "3x1 radial distortion (k1, k2, k3)")
        p = _array(w, entry, "p", [(2,)], "2x1 tangential distortion (p1, p2)")
        if image_wh is not None:
            wh = image_wh[name] if isinstance(image_wh, Mapping) else image_wh
            wh = _check_image_wh(w, wh, "image_wh (argument)")
        elif "image_wh" in entry:
            wh = _check_image_wh(w, entry["image_wh"], "image_wh")
        elif default_wh is not None:
            wh = default_wh
        else:
            raise w.error("image_wh", "an image size: VoxelPose calibration files carry none and "
                          "this file matches no known dataset; pass "
                          "load_calibration(path, image_wh=(W, H))")
        out[name] = _make(R, T, fx, fy, cx, cy, k, p, wh, dtype)
        centres[name] = T
    if check_units:
        _check_rig(where, centres, "T")
    return out


def _panoptic_name(panel: int, node: int) -> str:
    return f"{panel:02d}_{node:02d}"


def _load_panoptic(where, path, content, cameras, image_wh, dtype, check_units):
    by_id = {}
    for i, entry in enumerate(content["cameras"]):
        if not isinstance(entry, Mapping) or "panel" not in entry or "node" not in entry:
            raise where.camera_(f"#{i}").error("panel/node", "integers in every camera entry",
                                               entry if not isinstance(entry, Mapping)
                                               else sorted(entry))
        by_id[(int(entry["panel"]), int(entry["node"]))] = entry
    if cameras is None:
        cameras = PANOPTIC_VOXELPOSE_CAMERAS
    ids = []
    for cam in cameras:
        if isinstance(cam, str):
            try:
                panel, node = (int(x) for x in cam.split("_"))
            except ValueError:
                raise where.error("cameras", "(panel, node) pairs or 'PP_NN' names",
                                  cam) from None
        else:
            panel, node = (int(x) for x in cam)
        if (panel, node) not in by_id:
            raise where.error("cameras", f"(panel, node) present in the file (e.g. "
                              f"{sorted(by_id)[:6]}...)", (panel, node))
        ids.append((panel, node))
    out, centres = {}, {}
    for panel, node in ids:
        name = _panoptic_name(panel, node)
        w = where.camera_(name)
        entry = by_id[(panel, node)]
        K = _array(w, entry, "K", [(3, 3)], "a 3x3 intrinsic matrix (px)")
        _check_focal(w, K[0, 0], K[1, 1], "K")
        dist = _array(w, entry, "distCoef", [(5,)], "5 coefficients [k1, k2, p1, p2, k3]")
        R = _check_rotation(w, _array(w, entry, "R", [(3, 3)], "a 3x3 rotation"))
        t = _array(w, entry, "t", [(3,)], "a 3x1 translation (cm)")
        R_up = R @ PANOPTIC_AXES
        T_mm = -R_up.T @ t * 10.0
        if image_wh is not None:
            wh = image_wh[name] if isinstance(image_wh, Mapping) else image_wh
            wh = _check_image_wh(w, wh, "image_wh (argument)")
        elif "resolution" in entry:
            wh = _check_image_wh(w, entry["resolution"], "resolution")
        else:
            kind = str(entry.get("type", "hd" if panel == 0 else "vga")).lower()
            if kind not in PANOPTIC_DEFAULT_WH:
                raise w.error("resolution", "[W, H] px (type is neither 'hd' nor 'vga')", kind)
            wh = PANOPTIC_DEFAULT_WH[kind]
        out[name] = _make(R_up, T_mm, K[0, 0], K[1, 1], K[0, 2], K[1, 2], dist[[0, 1, 4]],
                          dist[[2, 3]], wh, dtype)
        centres[name] = T_mm
    if check_units:
        _check_rig(where, centres, "t")
    return out


def _load_opencv(where, path, content, cameras, image_wh, dtype, check_units):
    units = content.get("units", "mm")
    if units not in UNITS_TO_MM:
        raise where.error("units", f"one of {list(UNITS_TO_MM)}", units)
    to_mm = UNITS_TO_MM[units]
    entries = content["cameras"]
    out, centres = {}, {}
    for name in _select(where, {str(n): None for n in entries}, cameras):
        w = where.camera_(name)
        entry = entries[name]
        if not isinstance(entry, Mapping):
            raise w.error("<camera>", "a dict with K, dist, R or rvec, t, image_size", entry)
        K = _array(w, entry, "K", [(3, 3)], "a 3x3 intrinsic matrix [[fx,0,cx],[0,fy,cy],[0,0,1]]")
        _check_focal(w, K[0, 0], K[1, 1], "K")
        if abs(K[0, 1]) > 1e-9 * abs(K[0, 0]) or np.any(np.abs(K[2] - [0, 0, 1]) > 1e-9) or \
                abs(K[1, 0]) > 0:
            raise w.error("K", "[[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew)", K)
        if "dist" in entry:
            dist = _array(w, entry, "dist", [(5,), (4,)],
                          "[k1, k2, p1, p2] or [k1, k2, p1, p2, k3]")
        else:
            dist = np.zeros(5)
        dist = np.concatenate([dist, np.zeros(5 - dist.size)])
        if "R" in entry:
            R = _array(w, entry, "R", [(3, 3)], "a 3x3 rotation (world -> camera)")
        elif "rvec" in entry:
            rvec = _array(w, entry, "rvec", [(3,)], "a Rodrigues vector [3]")
            R = cv2.Rodrigues(rvec.reshape(3, 1))[0]
        else:
            raise w.error("R", f"a 3x3 rotation 'R' or a Rodrigues 'rvec' (missing; keys "
                          f"present: {sorted(entry)})")
        R = _check_rotation(w, R, "R" if "R" in entry else "rvec")
        t = _array(w, entry, "t", [(3,)], f"a translation [3] ({units}, x_cam = R X + t)")
        # R^-1 rather than R^T: identical for a rotation, and keeps x_cam = R X + t exact
        # for rounded (slightly non-orthonormal) R, so save/load round-trips.
        T_mm = -np.linalg.solve(R, t) * to_mm
        if image_wh is not None:
            wh = image_wh[name] if isinstance(image_wh, Mapping) else image_wh
            wh = _check_image_wh(w, wh, "image_wh (argument)")
        else:
            if "image_size" not in entry:
                raise w.error("image_size", f"[W, H] px (missing; keys present: {sorted(entry)})")
            wh = _check_image_wh(w, entry["image_size"], "image_size")
        out[name] = _make(R, T_mm, K[0, 0], K[1, 1], K[0, 2], K[1, 2], dist[[0, 1, 4]],
                          dist[[2, 3]], wh, dtype)
        centres[name] = T_mm
    if check_units:
        _check_rig(where, centres, "t")
    return out


_LOADERS = {"voxelpose": _load_voxelpose, "panoptic": _load_panoptic, "opencv": _load_opencv}


def load_calibration(path, *, cameras: Sequence | None = None,
                     image_wh: Sequence[float] | Mapping | None = None,
                     dtype=np.float32, check_units: bool = True) -> dict[str, Camera]:
    """Loads a calibration file (VoxelPose, CMU Panoptic or OpenCV; see the module docstring).

    Args:
      path: file path (.json, or .yaml/.yml for the OpenCV format).
      cameras: which cameras, in order. Panoptic: (panel, node) pairs or "PP_NN" names
        (default ``PANOPTIC_VOXELPOSE_CAMERAS``); other formats: camera names (default all,
        in file order; all-numeric VoxelPose keys in numeric order).
      image_wh: (W, H) px for every camera, or {name: (W, H)}; overrides the file.
      dtype: numpy dtype of the camera arrays.
      check_units: reject/warn on rigs whose centres look like metres or cm.

    Returns:
      An ordered {name: Camera} (world z up, mm); ``stack_cameras(list(d.values()))``
      gives the V-stacked camera for ``aggregate_views``.

    Raises:
      CalibrationError: naming the file, camera, field and what was expected.
    """
    path = pathlib.Path(path)
    content = _read(path)
    fmt = _detect(path, content)
    return _LOADERS[fmt](_Where(path), path, content, cameras, image_wh, dtype, check_units)


def camera_to_opencv(camera: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One camera -> OpenCV (rvec [3], tvec [3] mm, K [3, 3], dist [5] = k1 k2 p1 p2 k3).

    All float64; ``cv2.projectPoints(X, rvec, tvec, K, dist)`` then matches
    ``project_points`` for points in front of the camera. ``cv2.Rodrigues`` projects R
    onto a rotation: for files whose R is rounded (Shelf: |R R^T - I| ~ 1e-6) pass the
    3x3 ``camera.R`` in place of ``rvec`` (cv2 accepts it) for sub-1e-3 px agreement.
    """
    R = np.asarray(camera.R, np.float64)
    T = np.asarray(camera.T, np.float64)
    if R.shape != (3, 3):
        raise ValueError(f"camera_to_opencv: expected one camera (R [3, 3]), got R {R.shape}")
    f, c = np.asarray(camera.f, np.float64), np.asarray(camera.c, np.float64)
    k, p = np.asarray(camera.k, np.float64), np.asarray(camera.p, np.float64)
    rvec = cv2.Rodrigues(R)[0].reshape(3)
    tvec = -R @ T
    K = np.array([[f[0], 0.0, c[0]], [0.0, f[1], c[1]], [0.0, 0.0, 1.0]])
    dist = np.array([k[0], k[1], p[0], p[1], k[2]])
    return rvec, tvec, K, dist


def _write(content, path: pathlib.Path):
    if path.suffix.lower() in (".yaml", ".yml"):
        try:
            import yaml
        except ImportError:
            raise CalibrationError(f"{path}: writing YAML needs PyYAML; use a .json path") from None
        path.write_text(yaml.safe_dump(content, sort_keys=False))
    else:
        path.write_text(json.dumps(content, indent=1))


def save_calibration_opencv(cameras: Mapping[str, Camera], path) -> None:
    """Writes {name: Camera} as the OpenCV description (mm) that ``load_calibration`` reads."""
    out = {}
    for name, cam in cameras.items():
        R = np.asarray(cam.R, np.float64)
        _, tvec, K, dist = camera_to_opencv(cam)
        out[str(name)] = {"K": K.tolist(), "dist": dist.tolist(), "R": R.tolist(),
                          "t": tvec.tolist(),
                          "image_size": np.asarray(cam.image_wh, np.float64).tolist()}
    _write({"units": "mm", "cameras": out}, pathlib.Path(path))


def save_calibration_voxelpose(cameras: Mapping[str, Camera], path) -> None:
    """Writes {name: Camera} as VoxelPose JSON, plus a per-camera ``image_wh`` field.

    VoxelPose's readers copy unknown fields and ignore them, so the file stays usable
    by the reference code while keeping the image size for ``load_calibration``.
    """
    out = {}
    for name, cam in cameras.items():
        f, c = np.asarray(cam.f, np.float64), np.asarray(cam.c, np.float64)
        out[str(name)] = {
            "R": np.asarray(cam.R, np.float64).tolist(),
            "T": np.asarray(cam.T, np.float64).reshape(3, 1).tolist(),
            "fx": float(f[0]), "fy": float(f[1]), "cx": float(c[0]), "cy": float(c[1]),
            "k": np.asarray(cam.k, np.float64).reshape(3, 1).tolist(),
            "p": np.asarray(cam.p, np.float64).reshape(2, 1).tolist(),
            "image_wh": np.asarray(cam.image_wh, np.float64).tolist(),
        }
    _write(out, pathlib.Path(path))
