"""3D poses from a trained checkpoint on your own camera rig (the ``vtp-predict`` CLI).

  python -m vtp_jax.predict --checkpoint runs/shelf \
      --calibration ../shared/data/calibration/calibration_shelf.json \
      --detections ../shared/data/voxelpose_fixtures/shelf/pred_shelf_maskrcnn_hrnet_coco.pkl \
      --out poses.json --npz poses.npz --viz viz/ --video

Inputs:
  * ``--checkpoint``: a ``train.py`` run directory (``checkpoints/`` + ``config.json``).
  * ``--calibration``: any file ``vtp_jax.data.calibration.load_calibration`` reads
    (VoxelPose, CMU Panoptic or OpenCV JSON/YAML), two or more cameras, world z up, mm.
  * ``--detections``: COCO-17 keypoints in original-image px, one of
    - the generic ``vtp-detections-v1`` JSON (``vtp_jax.data.detections``), camera names
      as in the calibration;
    - a folder of generic JSON files, one per camera, named ``<camera>.json`` (merged);
    - COCO keypoint results (a JSON list) with ``--image-map`` ``{image_id: [frame,
      camera]}``;
    - a VoxelPose ``pred_*.pkl`` (keys ``"{camera index}_{frame}"``).

The capture space is estimated from the camera frusta
(``vtp_jax.geometry.space.estimate_capture_space``) unless ``--space-center`` /
``--space-size`` are given, and gridded at the voxel pitch the checkpoint was trained
with (``adapt_grid``; a warning is printed if the pitch has to change). The rig checks
of ``vtp_jax.data.rig_checks.check_rig`` run first: errors (units, a world that is not z
up, fewer than 2 cameras seeing the space) stop with exit code 2 and a hint.

Output JSON (``--out``), units mm, world frame of the calibration::

    {"format": "vtp-poses-v1", "units": "mm",
     "checkpoint": "<run dir>", "checkpoint_step": int,
     "cameras": ["<name>", ...],
     "space": {"center_mm": [x, y, z], "size_mm": [sx, sy, sz], "shape": [X, Y, Z],
               "voxel_mm": [px, py, pz]},
     "frames": [{"frame": int,
                 "people": [{"score": float,               # CPN root confidence
                             "joints_coco17": [[x, y, z], ... 17 rows],
                             "joints14": [[x, y, z], ... 14 rows]}, ...]}, ...]}

Only valid proposals (root confidence above the model's threshold) are listed.
``joints14`` is the Shelf/Campus 14-joint skeleton (``coco17_to_joints14``, the
``--head-rule`` head heuristic). ``--npz`` stores every proposal slot: ``frames`` [F],
``joints_coco17`` [F, K, 17, 3], ``joints14`` [F, K, 14, 3], ``scores`` [F, K],
``valid`` [F, K] (K = the model's ``max_proposals``).

``--viz DIR`` writes, for the first ``--viz-frames`` frames, ``scene_<frame>.png`` (the
3D box, cameras and poses), ``views_<frame>.png`` (poses reprojected onto every view,
over ``--images`` when given) and ``cpn_<frame>.png`` (the CPN root volume);
``--video`` adds ``views.mp4`` over every frame.

Note: F frames, V views, K proposal slots, P persons, J joints, X Y Z voxels.
"""

import argparse
import dataclasses
import json
import os
import pathlib
import sys
import tempfile
import warnings
from collections.abc import Mapping, Sequence

import numpy as np

from vtp_jax import host_memory
from vtp_jax.data import detections as det_lib
from vtp_jax.data import rig_checks
from vtp_jax.data.calibration import CalibrationError
from vtp_jax.geometry import space as space_lib
from vtp_jax.geometry.cameras import Camera
from vtp_jax.geometry.voxels import VoxelGrid
from vtp_jax.viz.overlays import VizError


FORMAT_NAME = "vtp-poses-v1"
NUM_COCO_JOINTS = 17
MIN_CAMERAS = 2
# Findings that do not stop a run: a few keypoints off-image still give useful poses.
NON_FATAL_CODES = ("detections_outside_image",)
# Extra advice for errors whose finding names the problem but not the whole way out.
HINTS = {
    "world_not_z_up": "vtp_jax expects a z-up world. A CMU Panoptic calibration is converted "
                      "by load_calibration; for your own file convert it with "
                      "vtp_jax.data.rig_checks.panoptic_axis_change(cameras) (the Panoptic-style"
                      " axis change, y down -> z up; up='+y' for y-up) and save it with "
                      "vtp_jax.data.calibration.save_calibration_opencv",
    "too_few_views": "at least 2 cameras must see the capture space: check --space-center / "
                     "--space-size, R and T",
}


class PredictError(ValueError):
    """Bad input to ``predict_poses`` (the CLI exits with code 2)."""


@dataclasses.dataclass
class Prediction:
    """Everything one ``run_prediction`` call produced.

    Attributes:
      checkpoint: the run directory; step: its checkpoint step.
      cameras: ``{name: Camera}`` in view order.
      grid: the capture ``VoxelGrid`` the CPN ran on.
      findings: the rig-check findings (no fatal errors, else it would have raised).
      frames: [F] frame numbers.
      joints_coco17: [F, K, 17, 3] mm; joints14: [F, K, 14, 3] mm.
      scores: [F, K] root confidences; valid: [F, K] bool.
      root_volumes: {frame: [X, Y, Z]} CPN root volumes of the first ``keep_volumes`` frames.
    """

    checkpoint: str
    step: int
    cameras: dict
    grid: VoxelGrid
    findings: list
    frames: np.ndarray
    joints_coco17: np.ndarray
    joints14: np.ndarray
    scores: np.ndarray
    valid: np.ndarray
    root_volumes: dict

    def frame_dicts(self) -> list[dict]:
        """The ``"frames"`` list of the output JSON (valid proposals only)."""
        out = []
        for f, frame in enumerate(self.frames):
            people = [{"score": float(self.scores[f, k]),
                       "joints_coco17": self.joints_coco17[f, k].tolist(),
                       "joints14": self.joints14[f, k].tolist()}
                      for k in np.flatnonzero(self.valid[f])]
            out.append({"frame": int(frame), "people": people})
        return out

    def to_json(self) -> dict:
        """The ``vtp-poses-v1`` document (module docstring)."""
        g = self.grid
        return {"format": FORMAT_NAME, "units": "mm", "checkpoint": self.checkpoint,
                "checkpoint_step": int(self.step), "cameras": list(self.cameras),
                "space": {"center_mm": [float(v) for v in g.center_mm],
                          "size_mm": [float(v) for v in g.size_mm],
                          "shape": [int(v) for v in g.shape],
                          "voxel_mm": [float(v) for v in g.pitch_mm]},
                "frames": self.frame_dicts()}

    def save_npz(self, path) -> None:
        np.savez(path, frames=np.asarray(self.frames, np.int64),
                 joints_coco17=self.joints_coco17.astype(np.float32),
                 joints14=self.joints14.astype(np.float32),
                 scores=self.scores.astype(np.float32), valid=self.valid.astype(bool))


# ----------------------------------------------------------------------------- inputs


def load_run_config(checkpoint):
    """The ``config.json`` of a ``train.py`` run directory, as a ConfigDict."""
    from vtp_jax.training import experiment

    try:
        return experiment.load_run_config(checkpoint)
    except experiment.ConfigError as error:  # same message, this module's error type
        raise PredictError(f"--checkpoint: {error}") from error


def load_cameras(calibration) -> dict[str, Camera]:
    """``{name: Camera}`` from a calibration file (or an already loaded dict)."""
    from vtp_jax.data.calibration import load_calibration

    if isinstance(calibration, Mapping):
        cameras = dict(calibration)
    else:
        # Units are judged by check_rig below, which also explains the fix.
        cameras = load_calibration(calibration, check_units=False)
    if len(cameras) < MIN_CAMERAS:
        raise PredictError(f"{calibration if not isinstance(calibration, Mapping) else 'cameras'}"
                           f": {len(cameras)} camera(s) ({', '.join(cameras) or 'none'}); at "
                           f"least {MIN_CAMERAS} are needed to locate people in 3D")
    return cameras


def _image_wh(cameras: Mapping[str, Camera]) -> dict[str, tuple[float, float]]:
    return {n: tuple(float(v) for v in np.asarray(c.image_wh)) for n, c in cameras.items()}


def _read_image_map(path) -> dict:
    with open(path, encoding="utf-8") as f:
        raw = json.load(f)
    if not isinstance(raw, dict):
        raise PredictError(f"{path}: expected a JSON object {{image_id: [frame, camera]}}")
    out = {}
    for key, value in raw.items():
        if not (isinstance(value, list) and len(value) == 2):
            raise PredictError(f"{path}: image_id {key!r}: expected [frame, camera], got {value!r}")
        out[int(key) if str(key).lstrip("-").isdigit() else key] = (int(value[0]), str(value[1]))
    return out


def _read_folder(folder: pathlib.Path, cameras: Mapping[str, Camera], max_people):
    """Merges per-camera ``<camera>.json`` generic files into one detections dict."""
    names = list(cameras)
    files = sorted(folder.glob("*.json"))
    unknown = [p.name for p in files if p.stem not in cameras]
    if unknown:
        raise PredictError(f"{folder}: files {unknown} match no camera; expected "
                           f"<camera>.json with camera names {names}")
    if not files:
        raise PredictError(f"{folder}: no <camera>.json files (camera names {names})")
    wh = _image_wh(cameras)
    per_camera = {p.stem: det_lib.read_detections_json(p, cameras=[p.stem],
                                                       image_wh=wh[p.stem]) for p in files}
    frames = sorted({f for dets in per_camera.values() for f in dets})
    per_frame = {}
    for frame in frames:
        views = []
        for name in names:
            det = per_camera.get(name, {}).get(frame)
            if det is None or det.missing[0]:
                views.append(None)
            else:
                views.append([(det.poses[0, i], float(det.scores[0, i]))
                              for i in range(int(det.count[0]))])
        per_frame[frame] = views
    return det_lib.assemble_frames(per_frame, num_views=len(names), max_people=max_people,
                                   source=str(folder))


def load_detections(detections, cameras: Mapping[str, Camera], *, image_map=None,
                    max_people=None) -> dict[int, det_lib.FrameDetections]:
    """Reads detections in any supported format (module docstring), views in camera order.

    Args:
      detections: a file or folder path, or an already read ``{frame: FrameDetections}``.
      cameras: ``{name: Camera}``; names must match the detections' camera names
        (VoxelPose pickles use camera indices in calibration order).
      image_map: COCO results only: ``{image_id: (frame, camera)}`` or a JSON file of it.
      max_people: P; default the largest per-view count.

    Returns:
      dict frame -> FrameDetections with V = len(cameras).
    """
    if isinstance(detections, Mapping):
        return dict(detections)
    path = pathlib.Path(detections)
    if path.is_dir():
        return _read_folder(path, cameras, max_people)
    if not path.is_file():
        raise PredictError(f"{path}: detections file or folder not found")
    names, wh = list(cameras), _image_wh(cameras)
    if path.suffix in (".pkl", ".pickle"):
        from vtp_jax.data.shelf_campus import read_detections

        sizes = set(wh.values())
        return read_detections(path, num_cameras=len(names), max_people=max_people,
                               image_wh=sizes.pop() if len(sizes) == 1 else None)
    with open(path, encoding="utf-8") as f:
        try:
            content = json.load(f)
        except json.JSONDecodeError as e:
            raise PredictError(f"{path}: not valid JSON: {e}") from e
    if isinstance(content, list):
        if image_map is None:
            raise PredictError(f"{path}: COCO keypoint results need --image-map, a JSON "
                               "{image_id: [frame, camera]}")
        if not isinstance(image_map, Mapping):
            image_map = _read_image_map(image_map)
        return det_lib.read_coco_keypoints(path, image_map=image_map, cameras=names,
                                           image_wh=wh, max_people=max_people)
    return det_lib.read_detections_json(path, cameras=names, image_wh=wh,
                                        max_people=max_people)


# ----------------------------------------------------------------------------- space, checks


def resolve_space(cameras, trained: VoxelGrid, *, center_mm=None, size_mm=None,
                  max_voxels: int = space_lib.MAX_VOXELS) -> tuple[VoxelGrid, str | None]:
    """The capture grid to run on and the adapt_grid warning (None: trained pitch kept).

    Missing ``center_mm`` / ``size_mm`` come from ``estimate_capture_space`` (2 views).
    """
    if center_mm is None or size_mm is None:
        try:
            est_center, est_size = space_lib.estimate_capture_space(cameras, min_views=2)
        except space_lib.SpaceError as e:
            raise PredictError(f"{e}; or give the space with --space-center X Y Z "
                               "--space-size SX SY SZ (mm)") from e
        center_mm = est_center if center_mm is None else center_mm
        size_mm = est_size if size_mm is None else size_mm
    for name, value in (("space center", center_mm), ("space size", size_mm)):
        if np.shape(value) != (3,) or not np.all(np.isfinite(value)):
            raise PredictError(f"{name}: expected 3 finite values in mm, got {value!r}")
    if min(size_mm) <= 0:
        raise PredictError(f"space size: expected positive mm, got {tuple(size_mm)}")
    return space_lib.adapt_grid(trained, tuple(float(v) for v in center_mm),
                                tuple(float(v) for v in size_mm), max_voxels=int(max_voxels))


def run_checks(cameras, grid: VoxelGrid | None, detections) -> list[rig_checks.Finding]:
    """``check_rig`` findings, with ``NON_FATAL_CODES`` errors turned into warnings.

    Raises:
      RigCheckError: listing every remaining error, each with a fix hint.
    """
    findings = []
    for f in rig_checks.check_rig(cameras, space=grid, detections=detections):
        if f.severity == rig_checks.ERROR and f.code in NON_FATAL_CODES:
            f = dataclasses.replace(f, severity=rig_checks.WARNING)
        findings.append(f)
    errors = [f for f in findings if f.severity == rig_checks.ERROR]
    if errors:
        lines = []
        for f in errors:
            lines.append(f"  {f}")
            if f.code in HINTS:
                lines.append(f"    hint: {HINTS[f.code]}")
        raise rig_checks.RigCheckError("camera rig check failed:\n" + "\n".join(lines))
    return findings


# ----------------------------------------------------------------------------- prediction


def _config_for_grid(config, grid: VoxelGrid):
    import ml_collections

    config = ml_collections.ConfigDict(config.to_dict())
    config.space.center_mm = tuple(float(v) for v in grid.center_mm)
    config.space.size_mm = tuple(float(v) for v in grid.size_mm)
    config.space.cpn_shape = tuple(int(v) for v in grid.shape)
    return config


def run_prediction(checkpoint, calibration, detections, *, space_center_mm=None,
                   space_size_mm=None, use_score: bool = True, batch_size: int = 4,
                   progress: bool = True, image_map=None, max_frames: int | None = None,
                   max_voxels: int = space_lib.MAX_VOXELS, head_rule: str = "campus",
                   keep_volumes: int = 0, log=None) -> Prediction:
    """Checks the rig, then predicts 3D poses for every frame (see ``predict_poses``).

    Extra args: ``image_map`` (COCO results), ``max_frames`` (first frames only),
    ``max_voxels`` (grid budget of ``adapt_grid``), ``head_rule`` ("shelf" or "campus",
    for ``joints14``), ``keep_volumes`` (CPN root volumes kept for the first frames),
    ``log`` (a ``print``-like function for the warnings and findings; default stderr).
    """
    from tqdm.auto import tqdm

    from vtp_jax.data.pipeline import render_real_sample
    from vtp_jax.evaluation import predict_batches
    from vtp_jax.geometry.cameras import stack_cameras
    from vtp_jax.metrics.joints14 import coco17_to_joints14
    from vtp_jax.training import experiment

    log = log or (lambda msg: print(msg, file=sys.stderr))
    if int(batch_size) < 1:
        raise PredictError(f"batch_size must be >= 1, got {batch_size}")
    config = load_run_config(checkpoint)
    if int(config.data.num_joints) != NUM_COCO_JOINTS:
        raise PredictError(f"{checkpoint}: the model predicts {config.data.num_joints} joints; "
                           f"2D detections are COCO-{NUM_COCO_JOINTS}, so a COCO-17 model is "
                           "needed")
    cameras = load_cameras(calibration)
    dets = load_detections(detections, cameras, image_map=image_map)
    frames = sorted(dets)
    if max_frames is not None:
        frames = frames[:int(max_frames)]
    if not frames:
        raise PredictError(f"{detections}: no frames with detections")
    dets = {f: dets[f] for f in frames}
    trained, _ = experiment.build_grids(config)
    try:
        grid, grid_warning = resolve_space(cameras, trained, center_mm=space_center_mm,
                                           size_mm=space_size_mm, max_voxels=max_voxels)
    except PredictError:
        # No space could be estimated: the rig checks name the cause (units, axes) if any.
        run_checks(cameras, None, dets)
        raise
    if grid_warning:
        log(f"warning: voxel size changed: {grid_warning}")
    findings = run_checks(cameras, grid, dets)
    for f in findings:
        log(f"rig check: {f}")
    log(f"capture space: center {np.round(grid.center_mm).tolist()} mm, size "
        f"{np.round(grid.size_mm).tolist()} mm, {grid.shape} voxels of "
        f"{np.round(grid.pitch_mm, 1).tolist()} mm (trained: {trained.shape} of "
        f"{np.round(trained.pitch_mm, 1).tolist()} mm)")

    variables, step = experiment.restore_variables(config, checkpoint)
    run_config = _config_for_grid(config, grid)
    model = experiment.build_model(run_config, batch_axis=False)
    stacked = stack_cameras(list(cameras.values()))
    predict = experiment.make_predict_fn(model, stacked)
    input_wh, heatmap_wh = tuple(config.data.input_wh), tuple(config.data.heatmap_wh)

    outputs, volumes = [], {}
    bar = tqdm(total=len(frames), unit="frame", disable=not progress, file=sys.stderr)
    for start in range(0, len(frames), int(batch_size)):
        chunk = frames[start:start + int(batch_size)]
        heatmaps = np.stack([render_real_sample(dets[f], stacked, input_wh, heatmap_wh,
                                                use_score=use_score)["heatmaps"]
                             for f in chunk])  # [B, V, J, H, W]
        out = predict_batches(predict, variables, heatmaps, int(batch_size))
        for i, f in enumerate(chunk):
            if start + i < keep_volumes:
                volumes[f] = out["root_volume"][i]  # [X, Y, Z]
        outputs.append({k: out[k] for k in ("joints_mm", "scores", "valid")})
        bar.update(len(chunk))
    bar.close()
    joints = np.concatenate([o["joints_mm"] for o in outputs]).astype(np.float64)
    return Prediction(
        checkpoint=str(checkpoint), step=int(step), cameras=cameras, grid=grid,
        findings=findings, frames=np.asarray(frames, np.int64), joints_coco17=joints,
        joints14=coco17_to_joints14(joints, head_rule),  # [F, K, 14, 3]
        scores=np.concatenate([o["scores"] for o in outputs]),
        valid=np.concatenate([o["valid"] for o in outputs]).astype(bool),
        root_volumes=volumes)


def predict_poses(checkpoint, calibration, detections, *, space_center_mm=None,
                  space_size_mm=None, use_score: bool = True, batch_size: int = 4,
                  progress: bool = True, **kwargs) -> list[dict]:
    """3D poses (mm) of every frame of ``detections`` seen by the cameras of ``calibration``.

    Args:
      checkpoint: a ``train.py`` run directory (``checkpoints/`` + ``config.json``).
      calibration: a calibration file (any ``load_calibration`` format) or ``{name:
        Camera}``; >= 2 cameras, world z up, mm.
      detections: a detections file / folder (module docstring) or ``{frame:
        FrameDetections}``.
      space_center_mm, space_size_mm: (x, y, z) capture box, mm; default estimated.
      use_score: heatmap amplitude = the keypoint score (else 1).
      batch_size: frames per jitted call.
      progress: show a tqdm bar.
      **kwargs: see ``run_prediction``.

    Returns:
      One dict per frame, ``{"frame": int, "people": [{"score", "joints_coco17" 17x3,
      "joints14" 14x3}]}`` (valid proposals only; the ``"frames"`` of the JSON output).

    Raises:
      PredictError, RigCheckError, CalibrationError, DetectionsError: bad input, with
      the file, field and fix.
    """
    return run_prediction(checkpoint, calibration, detections, space_center_mm=space_center_mm,
                          space_size_mm=space_size_mm, use_score=use_score,
                          batch_size=batch_size, progress=progress, **kwargs).frame_dicts()


# ----------------------------------------------------------------------------- figures


def _valid_people(joints_mm, valid) -> np.ndarray | None:
    people = np.asarray(joints_mm)[np.asarray(valid, bool)]
    return people if len(people) else None


def write_frame_figures(out_dir, frame: int, cameras, *, poses_mm=None, grid=None,
                        root_volume=None, gt_poses_mm=None, images=None) -> list[pathlib.Path]:
    """``scene_<frame>.png``, ``views_<frame>.png`` and (with a volume) ``cpn_<frame>.png``.

    Args:
      out_dir: output folder.
      frame: the frame number (file names).
      cameras: ``{name: Camera}`` or a V-stacked ``Camera``.
      poses_mm: [P, J, 3] predicted joints, mm (J = 17 or 14), or None.
      grid: the capture ``VoxelGrid`` (box in the scene, axes of the volume figure).
      root_volume: [X, Y, Z] CPN root volume on ``grid``, or None.
      gt_poses_mm: [P', J', 3] ground truth, mm, drawn in another colour.
      images: V image paths or BGR arrays under the overlays; default blank canvases.

    Returns:
      The written paths.
    """
    from vtp_jax import viz

    out_dir = pathlib.Path(out_dir)
    paths = [viz.plot_scene(out_dir / f"scene_{frame}.png", cameras, space=grid,
                            poses_mm=poses_mm, gt_poses_mm=gt_poses_mm, title=f"frame {frame}")]
    overlays = draw_views(cameras, poses_mm, images=images, gt=gt_poses_mm)
    paths.append(viz.save_overlay_grid(out_dir / f"views_{frame}.png", overlays))
    if root_volume is not None:
        paths.append(viz.plot_volume_slices(out_dir / f"cpn_{frame}.png", root_volume, grid=grid,
                                            title=f"CPN root volume, frame {frame}"))
    return paths


def draw_views(cameras, poses_mm, *, images=None, gt=None) -> list[np.ndarray]:
    """``draw_overlays`` that accepts ``poses_mm=None`` (nobody found)."""
    from vtp_jax import viz

    if poses_mm is None:
        poses_mm = np.zeros((0, NUM_COCO_JOINTS, 3))
    return viz.draw_overlays(cameras, poses_mm, images=images, gt=gt)


def frame_images(pattern: str | None, cameras: Sequence[str], frame: int):
    """V image paths from a ``{camera}`` / ``{frame}`` pattern, or None without one."""
    if not pattern:
        return None
    paths = [pattern.format(camera=name, frame=frame) for name in cameras]
    missing = [p for p in paths if not os.path.isfile(p)]
    if missing:
        raise PredictError(f"--images {pattern!r}: frame {frame}: files not found: {missing}")
    return paths


def _grid_image(overlays) -> np.ndarray:
    """The tiled image ``save_overlay_grid`` writes (read back, so the layout is its own)."""
    import cv2

    from vtp_jax import viz

    with tempfile.TemporaryDirectory() as tmp:
        path = viz.save_overlay_grid(pathlib.Path(tmp) / "grid.png", overlays)
        return cv2.imread(str(path), cv2.IMREAD_COLOR)


def write_figures(pred: Prediction, out_dir, *, num_frames: int = 3, video: bool = False,
                  images: str | None = None, fps: float = 10.0) -> list[pathlib.Path]:
    """The ``--viz`` figures of the first ``num_frames`` frames (+ ``views.mp4``)."""
    from vtp_jax import viz

    names = list(pred.cameras)
    paths = []
    for f, frame in enumerate(pred.frames[:num_frames]):
        paths += write_frame_figures(
            out_dir, int(frame), pred.cameras,
            poses_mm=_valid_people(pred.joints_coco17[f], pred.valid[f]), grid=pred.grid,
            root_volume=pred.root_volumes.get(int(frame)),
            images=frame_images(images, names, int(frame)))
    if video:
        tiles = [_grid_image(draw_views(pred.cameras,
                                        _valid_people(pred.joints_coco17[f], pred.valid[f]),
                                        images=frame_images(images, names, int(frame))))
                 for f, frame in enumerate(pred.frames)]
        paths.append(viz.write_video(pathlib.Path(out_dir) / "views.mp4", tiles, fps=fps))
    return paths


def write_eval_figures(out_dir, predictions: dict, *, num_frames: int = 3
                       ) -> list[pathlib.Path]:
    """``evaluate.py --viz``: scene (GT dashed), overlays (GT in white) and CPN volume.

    Args:
      out_dir: output folder.
      predictions: from ``evaluate_release`` / ``evaluate_campus_projected`` with
        ``return_predictions=True``: ``frames`` [F], ``cameras`` {name: Camera},
        ``grid``, ``joints_mm`` [F, K, 17, 3], ``valid`` [F, K], ``root_volume``
        [F, X, Y, Z] (optional), ``gt_joints_mm`` [F, A, 14, 3], ``gt_present`` [F, A].
    """
    paths = []
    volumes = predictions.get("root_volume")
    for f, frame in enumerate(list(predictions["frames"])[:num_frames]):
        gt = _valid_people(predictions["gt_joints_mm"][f], predictions["gt_present"][f])
        paths += write_frame_figures(
            out_dir, int(frame), predictions["cameras"],
            poses_mm=_valid_people(predictions["joints_mm"][f], predictions["valid"][f]),
            grid=predictions["grid"], root_volume=None if volumes is None else volumes[f],
            gt_poses_mm=gt)
    return paths


# ----------------------------------------------------------------------------- CLI


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="vtp-predict", description="3D poses from 2D detections on your own cameras "
        "(output schema: python -c 'import vtp_jax.predict; help(vtp_jax.predict)').")
    p.add_argument("--checkpoint", required=True, help="train.py run directory")
    p.add_argument("--calibration", required=True,
                   help="calibration file (VoxelPose / Panoptic / OpenCV JSON), >= 2 cameras")
    p.add_argument("--detections", required=True,
                   help="generic JSON, folder of <camera>.json, COCO results, or VoxelPose pkl")
    p.add_argument("--image-map", help="COCO results: JSON {image_id: [frame, camera]}")
    p.add_argument("--out", required=True, help="output poses JSON (vtp-poses-v1)")
    p.add_argument("--npz", help="also write the arrays to this .npz")
    p.add_argument("--space-center", type=float, nargs=3, metavar=("X", "Y", "Z"),
                   help="capture box centre, mm (default: estimated from the cameras)")
    p.add_argument("--space-size", type=float, nargs=3, metavar=("SX", "SY", "SZ"),
                   help="capture box size, mm (default: estimated from the cameras)")
    p.add_argument("--max-voxels", type=int, default=space_lib.MAX_VOXELS,
                   help="largest capture grid at the trained voxel size (memory)")
    p.add_argument("--no-score", action="store_true",
                   help="heatmap amplitude 1 instead of the keypoint score (Campus style)")
    p.add_argument("--head-rule", choices=("campus", "shelf"), default="campus",
                   help="head-joint rule of the 14-joint output")
    p.add_argument("--batch-size", type=int, default=4)
    p.add_argument("--max-frames", type=int, help="only the first N frames")
    p.add_argument("--viz", metavar="DIR", help="write figures here")
    p.add_argument("--viz-frames", type=int, default=3, metavar="N",
                   help="figures for the first N frames")
    p.add_argument("--video", action="store_true", help="with --viz: views.mp4 over all frames")
    p.add_argument("--images", metavar="PATTERN",
                   help="images under the overlays, e.g. 'img/{camera}/{frame:06d}.jpg'")
    p.add_argument("--no-progress", action="store_true")
    return p


INPUT_ERRORS = (PredictError, rig_checks.RigCheckError, CalibrationError,
                det_lib.DetectionsError, space_lib.SpaceError, FileNotFoundError, VizError)


def main(argv=None) -> int:
    """``vtp-predict``: exit code 0, or 2 on bad input (message on stderr)."""
    from vtp_jax.training.checkpointing import CheckpointError

    parser = _parser()
    args = parser.parse_args(argv)
    if args.video and not args.viz:
        parser.error("--video needs --viz DIR")
    warnings.simplefilter("default", det_lib.DetectionsWarning)
    host_memory.keep_freed_host_memory()  # XLA's per-frame buffers: no page faults anew
    try:
        pred = run_prediction(
            args.checkpoint, args.calibration, args.detections,
            space_center_mm=args.space_center, space_size_mm=args.space_size,
            use_score=not args.no_score, batch_size=args.batch_size,
            progress=not args.no_progress, image_map=args.image_map,
            max_frames=args.max_frames, max_voxels=args.max_voxels, head_rule=args.head_rule,
            keep_volumes=args.viz_frames if args.viz else 0)
        out = pathlib.Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(pred.to_json()))
        people = int(pred.valid.sum())
        print(f"wrote {out}: {len(pred.frames)} frames, {people} people")
        if args.npz:
            pred.save_npz(args.npz)
            print(f"wrote {args.npz}")
        if args.viz:
            paths = write_figures(pred, args.viz, num_frames=args.viz_frames, video=args.video,
                                  images=args.images)
            print(f"wrote {len(paths)} figures to {args.viz}")
    except INPUT_ERRORS + (CheckpointError,) as e:
        print(f"vtp-predict: error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    return 0


if __name__ == "__main__":
    sys.exit(main())
