"""Builds a run from a config: rig, pose source, grids, model, data, loss and predict fns.

This is the only place (with ``evaluation``) that reads a config; everything it
calls takes explicit keyword arguments. ``train_and_evaluate(config, workdir)`` is
what ``train.py`` runs.

Loss (one summed loss, the "summed" CPN schedule by default; PROTOCOLS.md 1.8):
``pose_l1 + w(step) * cpn_mse`` where ``w`` is 1 every step, or 1 every n-th step
with ``train.cpn_schedule="every_n"`` (VTP's schedule). The CPN parameters only see
the CPN loss (proposal centres carry no gradient) and the head only the pose loss,
so summing the two does not mix their gradients.

Batches: a frame is the unit of ``VTPNet``; a batch of B frames is vmapped with
``axis_name="batch"`` so masked BatchNorm statistics pool every valid proposal of
the batch (see ``vtp_jax.models.detector``).
"""

import dataclasses
import functools
import logging
import pathlib

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from vtp_jax import losses
from vtp_jax.data import pipeline, rigs, synthetic
from vtp_jax.data.body_shape import BodyShape, BodyShapeError
from vtp_jax.data.detector_noise import DetectorNoise
from vtp_jax.data.pose_bank import PoseBank
from vtp_jax.geometry.cameras import Camera, project_points, stack_cameras
from vtp_jax.geometry.voxels import VoxelGrid
from vtp_jax.models import kernel_cache
from vtp_jax.models.registry import get_model
from vtp_jax.training import loop, optim, warm_start


class ConfigError(ValueError):
    """A config that cannot produce a working run."""


# ----------------------------------------------------------------------------- building


def build_cameras(config) -> tuple[Camera, list[str]]:
    """The V-stacked cameras of ``config.data.rig`` and their names."""
    rig = config.data.rig
    if rig == "builtin":
        space = config.space
        cams = rigs.default_rig(int(config.data.builtin_num_cameras),
                                space_size_mm=tuple(space.size_mm[:2]),
                                center_mm=tuple(space.center_mm[:2]))
        names = [f"cam{i}" for i in range(cams.R.shape[0])]
        return cams, names
    from vtp_jax.data.calibration import load_calibration  # file formats: lazy import

    path = {"shelf": "calibration/calibration_shelf.json",
            "campus": "calibration/calibration_campus.json",
            "panoptic": "panoptic/160906_band1/calibration_160906_band1.json"}.get(rig)
    if path is not None:
        import os

        data_dir = pathlib.Path(os.environ.get("VTP_DATA_DIR", "../shared/data"))
        path = data_dir / path
    cams = load_calibration(path or rig)
    return stack_cameras(list(cams.values())), list(cams)


def build_pose_bank(config) -> PoseBank:
    source = config.data.pose_source
    if source == "procedural":
        from vtp_jax.data.procedural_poses import procedural_pose_bank

        return procedural_pose_bank(int(config.data.procedural_num_poses), seed=config.seed)
    if str(source).endswith(".pkl"):
        from vtp_jax.data.pose_sources import bank_from_voxelpose_pkl

        return bank_from_voxelpose_pkl(source)
    return PoseBank.load(source)


def build_grids(config) -> tuple[VoxelGrid, VoxelGrid]:
    """(capture grid of the CPN, per-proposal cube grid centred at the origin)."""
    s = config.space
    capture = VoxelGrid(tuple(s.center_mm), tuple(s.size_mm), tuple(s.cpn_shape))
    cube = VoxelGrid((0.0, 0.0, 0.0), tuple(config.cube.size_mm), tuple(config.cube.shape))
    return capture, cube


def build_model(config, *, batch_axis: bool = True):
    capture, cube = build_grids(config)
    m = config.model
    head_options = dict(m.head_options)
    if m.name == "vtp":
        head_options.setdefault("cube_shape", tuple(config.cube.shape))
    if batch_axis:
        head_options["bn_axis_name"] = "batch"
    kwargs = dict(num_joints=int(config.data.num_joints), head_options=head_options,
                  capture_grid=capture, cube_grid=cube, input_wh=tuple(config.data.input_wh),
                  max_proposals=int(m.max_proposals), threshold=float(m.threshold),
                  cpn_widths=tuple(m.cpn_widths),
                  cpn_front_kernel=int(m.cpn_front_kernel),
                  cpn_refine=str(m.get("cpn_refine", "none")),  # absent in older configs
                  use_gt_roots=bool(m.use_gt_roots),
                  align_corners=bool(m.align_corners), stop_gradient=bool(m.stop_gradient),
                  bn_axis_name="batch" if batch_axis else None)
    if m.name == "vtp":
        kwargs["head_preset"] = m.head_preset
    return get_model(m.name, **kwargs)


def build_noise(config, *, force: bool = False) -> DetectorNoise | None:
    """The configured detector noise (None when disabled, unless ``force``)."""
    n = config.data.noise
    if not (n.enabled or force):
        return None
    return DetectorNoise(jitter_std_px=n.jitter_std_px, missed_joint_prob=n.missed_joint_prob,
                         limb_swap_prob=n.limb_swap_prob,
                         partial_person_prob=n.partial_person_prob,
                         false_positive_prob=n.false_positive_prob)


def build_optimizer(config):
    t = config.train
    tx = optim.make_optimizer(t.learning_rate, t.schedule, total_steps=int(t.steps),
                              warmup_steps=int(t.warmup_steps),
                              clip_norm=float(t.clip_norm) or None,
                              cpn_schedule=t.cpn_schedule, cpn_every_n=int(t.cpn_every_n))
    return warm_start.freeze_optimizer(tx, tuple(t.get("freeze", ())))


def load_run_config(run_dir) -> ml_collections.ConfigDict:
    """The ``config.json`` a ``train.py`` run saved beside its checkpoints."""
    import json

    path = pathlib.Path(run_dir) / "config.json"
    if not path.is_file():
        raise ConfigError(f"{path} not found: expected a train.py run directory (checkpoints/ "
                          "and config.json) or a pretrained/ model directory")
    try:
        return ml_collections.ConfigDict(json.loads(path.read_text()))
    except json.JSONDecodeError as error:
        raise ConfigError(f"{path}: not valid JSON ({error})") from error


def warm_start_init(config, init_fn, workdir):
    """``init_fn``, or one taking ``config.train.init_modules`` from the run in
    ``config.train.init_from`` when ``workdir`` has no checkpoint of its own yet (a
    resumed run restores its own state and never rereads the source)."""
    from vtp_jax.training import checkpointing

    source = config.train.get("init_from", "")
    if not source or checkpointing.has_checkpoint(workdir):
        return init_fn
    variables, step = restore_variables(load_run_config(source), source)
    logging.warning("initialising %s from %s (step %d)",
                    ", ".join(config.train.get("init_modules", ())) or "all modules", source,
                    step)
    return warm_start.warm_start_init_fn(init_fn, variables, source=str(source),
                                         modules=tuple(config.train.get("init_modules", ())))


def build_scene(config, cameras, capture):
    """The scene preset; ``config.data.num_people`` (lo, hi), when set, overrides its
    people-per-scene range (CPU configs use fewer people: every padded slot costs a
    head evaluation); ``config.data.body_shape.enabled`` adds the body-shape
    augmentation."""
    scene = config.data.scene
    if scene == "shelf":
        preset = synthetic.SHELF_SCENE
    elif scene == "campus":
        preset = synthetic.CAMPUS_SCENE
    elif scene == "generic":
        preset = synthetic.generic_scene_config(
            cameras, capture, num_people=(1, min(5, int(config.data.max_people))))
    else:
        raise ConfigError(f"config.data.scene: expected 'shelf', 'campus' or 'generic', got "
                          f"{scene!r}")
    if config.data.get("num_people"):
        preset = dataclasses.replace(preset, num_people=tuple(config.data.num_people))
    shape = config.data.get("body_shape")  # absent in configs saved before the field
    if shape is not None and shape.enabled:
        try:
            body = BodyShape(height_scale=tuple(shape.height_scale),
                             torso_scale=tuple(shape.torso_scale),
                             neck_scale=tuple(shape.neck_scale),
                             leg_scale=tuple(shape.leg_scale))
        except BodyShapeError as error:
            raise ConfigError(f"config.data.body_shape: {error}") from error
        preset = dataclasses.replace(preset, body_shape=body)
    return preset


def build_dataset(config, cameras, bank, *, seed: int) -> pipeline.SyntheticDataset:
    """Synthetic scenes from the (COCO-17) ``bank`` in ``config.data.joint_layout``."""
    capture, _ = build_grids(config)
    return pipeline.SyntheticDataset(
        bank=bank, cameras=cameras, scene_config=build_scene(config, cameras, capture),
        capture_grid=capture, input_wh=tuple(config.data.input_wh),
        heatmap_wh=tuple(config.data.heatmap_wh), max_people=int(config.data.max_people),
        noise=build_noise(config), seed=int(seed),
        joint_layout=str(config.data.get("joint_layout", "coco17")))


# ----------------------------------------------------------------------------- validation


def validate_config(config, cameras: Camera | None = None) -> None:
    """Fails fast, with the field name, on configs that cannot run."""
    from vtp_jax.skeletons import JOINT_LAYOUTS

    s, c, m = config.space, config.cube, config.model
    layout = config.data.get("joint_layout", "coco17")  # configs saved before the field
    if layout not in JOINT_LAYOUTS:
        raise ConfigError(f"config.data.joint_layout={layout!r}: expected one of "
                          f"{sorted(JOINT_LAYOUTS)}")
    if int(config.data.num_joints) != JOINT_LAYOUTS[layout]:
        raise ConfigError(f"config.data.num_joints={int(config.data.num_joints)} does not match "
                          f"config.data.joint_layout={layout!r}, which has "
                          f"{JOINT_LAYOUTS[layout]} joints")
    for name, shape in (("space.cpn_shape", s.cpn_shape), ("cube.shape", c.shape)):
        if len(shape) != 3 or any(int(n) < 2 for n in shape):
            raise ConfigError(f"config.{name}: expected 3 voxel counts >= 2, got {tuple(shape)}")
    uses_v2v = [("space.cpn_shape", s.cpn_shape)] if not m.use_gt_roots else []
    if m.name == "voxelpose":
        uses_v2v.append(("cube.shape", c.shape))
    for name, shape in uses_v2v:
        if any(int(n) % 4 for n in shape):
            raise ConfigError(f"config.{name}={tuple(shape)}: the V2V network pools twice, so "
                              f"every axis must be divisible by 4")
    if m.name == "vtp":
        from vtp_jax.models.vtp_head import VTP_HEAD_PRESETS

        if m.head_preset not in VTP_HEAD_PRESETS:
            raise ConfigError(f"config.model.head_preset={m.head_preset!r}: expected one of "
                              f"{sorted(VTP_HEAD_PRESETS)}")
        head = {**VTP_HEAD_PRESETS[m.head_preset], **dict(m.head_options)}
        from vtp_jax.ops.mixed_matmul import MATMUL_DTYPES

        # A command-line override (--config.model.head_options.matmul_dtype=...) is the
        # documented way to pick the precision: a typo fails here, not at tracing.
        if head.get("matmul_dtype", "float32") not in MATMUL_DTYPES:
            raise ConfigError(f"config.model.head_options.matmul_dtype="
                              f"{head['matmul_dtype']!r}: expected one of {MATMUL_DTYPES}")
        tokens = int(np.prod(c.shape))
        bucket = int(head.get("bucket_size", 0))
        if head.get("attention", "sinkhorn") in ("sinkhorn", "local") and tokens % bucket:
            raise ConfigError(f"config.cube.shape={tuple(c.shape)} gives {tokens} tokens, not "
                              f"divisible by the bucket size {bucket} "
                              f"(config.model.head_options.bucket_size)")
    elif m.name != "voxelpose":
        raise ConfigError(f"config.model.name={m.name!r}: expected 'vtp' or 'voxelpose'")
    from vtp_jax.ops.nms3d import REFINE_MODES

    if m.get("cpn_refine", "none") not in REFINE_MODES:
        raise ConfigError(f"config.model.cpn_refine={m.cpn_refine!r}: expected one of "
                          f"{REFINE_MODES}")
    if any(v <= 0 for v in s.size_mm) or any(v <= 0 for v in c.size_mm):
        raise ConfigError("config.space.size_mm and config.cube.size_mm must be positive (mm)")
    if max(s.size_mm) < 100.0:
        raise ConfigError(f"config.space.size_mm={tuple(s.size_mm)} looks like metres; "
                          f"sizes are in mm (e.g. 8000 for 8 m)")
    if cameras is not None:
        _check_space_seen(config, cameras)


def _check_space_seen(config, cameras: Camera) -> None:
    """The capture-space centre must project inside at least two cameras."""
    centre = jnp.asarray(config.space.center_mm, jnp.float32)
    uv, in_front = jax.vmap(project_points, in_axes=(0, None))(cameras, centre)
    wh = jnp.asarray(cameras.image_wh)
    inside = in_front & jnp.all((uv >= 0) & (uv < wh), axis=-1)
    if int(inside.sum()) < min(2, int(inside.shape[0])):
        raise ConfigError(f"config.space.center_mm={tuple(config.space.center_mm)} is seen by "
                          f"{int(inside.sum())} of {inside.shape[0]} cameras; a capture space "
                          f"must be seen by at least 2 (check the space centre, the units (mm) "
                          f"and the world axes (z up))")


# ----------------------------------------------------------------------------- steps


HEAD_PROPOSALS = ("cpn", "gt_snapped")


def snap_to_grid(points_mm: jax.Array, grid: VoxelGrid) -> jax.Array:
    """The grid node nearest to each point [..., 3] (mm): where a perfect CPN proposes."""
    index = jnp.round(grid.world_to_voxel(points_mm))
    top = jnp.asarray(grid.shape, jnp.float32).reshape((1,) * (index.ndim - 1) + (3,)) - 1
    index = jnp.clip(index, 0, top)
    return grid.voxel_to_world(index)


def make_loss_fn(model, cameras: Camera, *, cpn_schedule="summed", cpn_every_n=4,
                 head_proposals="cpn", frozen=()):
    """``loss_fn(params, batch_stats, batch, key, step)`` for ``loop.train``.

    ``head_proposals``: "cpn" trains the head on the CPN's proposals matched to GT
    within 500 mm (the reference); "gt_snapped" trains it on every GT root snapped to
    the CPN grid (a departure that makes short CPU runs useful: the head learns from
    step one, on cubes centred as a converged CPN would centre them).

    ``frozen``: modules that do not train (``warm_start.freeze_loss_fn`` wraps the
    result). A frozen CPN with "gt_snapped" proposals has nothing to contribute to the
    loss, so it is not run at all (its parameters and statistics pass through).
    """
    if head_proposals not in HEAD_PROPOSALS:
        raise ConfigError(f"config.train.head_proposals={head_proposals!r}: expected one of "
                          f"{HEAD_PROPOSALS}")
    if "cpn" in frozen and head_proposals == "gt_snapped" and not model.use_gt_roots:
        model = model.clone(use_gt_roots=True)  # proposals = GT roots; no CPN call

    def per_frame(params, batch_stats, frame, key):
        dropout_key, gumbel_key = jax.random.split(key)
        extra = {}
        if head_proposals == "gt_snapped":
            extra = dict(head_centers_mm=snap_to_grid(frame["roots_mm"], model.capture_grid),
                         head_valid=frame["person_valid"])
        out, mutated = model.apply(
            {"params": params, "batch_stats": batch_stats}, frame["heatmaps"], cameras,
            train=True, gt_roots_mm=frame["roots_mm"], gt_valid=frame["person_valid"],
            rngs={"dropout": dropout_key, "gumbel": gumbel_key}, mutable=["batch_stats"],
            **extra)
        matched = jnp.maximum(out["gt_index"], 0)
        gt_joints = frame["joints_mm"][matched]  # [K, J, 3]
        gt_vis = frame["joints_vis"][matched]  # [K, J]
        pose = losses.pose_l1_loss(out["joints_mm"], gt_joints, gt_vis, out["valid"])
        cpn = (losses.cpn_loss(out["root_volume"], frame["cpn_target"])
               if out["root_volume"] is not None else jnp.zeros(()))
        return pose, cpn, jnp.sum(out["valid"]), mutated["batch_stats"]

    def loss_fn(params, batch_stats, batch, key, step):
        keys = jax.random.split(key, batch["heatmaps"].shape[0])
        pose, cpn, num_valid, new_stats = jax.vmap(
            per_frame, in_axes=(None, None, 0, 0), axis_name="batch")(
                params, batch_stats, batch, keys)
        # Running mean over all matched proposals of the batch (PROTOCOLS.md 1.6).
        weights = num_valid.astype(jnp.float32)
        pose_loss = jnp.sum(pose * weights) / jnp.maximum(jnp.sum(weights), 1.0)
        cpn_loss = jnp.mean(cpn)
        w = optim.cpn_loss_weight(step, cpn_schedule, cpn_every_n)
        loss = pose_loss + w * cpn_loss
        new_stats = jax.tree.map(lambda x: x[0], new_stats)  # identical copies per frame
        metrics = {"loss": loss, "pose_l1_mm": pose_loss, "cpn_mse": cpn_loss,
                   "matched_proposals": jnp.mean(weights)}
        return loss, (new_stats, metrics)

    return loss_fn


# Backends (``jax.default_backend()``) on which a batch's frames are predicted one after
# the other (``lax.map``) instead of vmapped: the head then really skips the proposals
# below the threshold (a vmapped ``cond`` runs both branches, ``VTPHead.eval_chunk``),
# and each frame's activations stay small. Demo model, 4 synthetic frames with 1-5 of
# 10 proposals valid, 2-core AMD EPYC Zen 4: 150 -> 100 ms, 1.49x (1.41-1.55;
# benchmarks/RESULTS.md, session 16). Elsewhere the frames stay vmapped (unmeasured).
SEQUENTIAL_FRAMES_BACKENDS = ("cpu",)


@functools.partial(jax.jit, static_argnums=0)
def _predict(model, variables, cameras: Camera, heatmaps, roots, valid):
    def one(frame):
        h, r, v = frame
        out = model.apply(variables, h, cameras, train=False, gt_roots_mm=r, gt_valid=v)
        out.pop("joint_volumes")
        return out

    if jax.default_backend() in SEQUENTIAL_FRAMES_BACKENDS:
        return jax.lax.map(one, (heatmaps, roots, valid))
    return jax.vmap(one)((heatmaps, roots, valid))


def make_predict_fn(model, cameras: Camera):
    """``predict(variables, heatmaps [B, V, J, H, W], roots=None, valid=None) -> outputs``.

    Evaluation is deterministic: no dropout, and no Gumbel noise unless the head was
    built with ``stochastic_eval=True`` (the released library's behaviour). On the CPU
    the frames of a batch run one after the other (``SEQUENTIAL_FRAMES_BACKENDS``).

    The cameras are an argument of one module-level jitted function whose static
    argument is the model (Flax modules compare by their fields), not constants of a
    closure: every evaluation in a process of an equal model on the same shapes (views,
    heatmap size, batch) reuses one trace and one compiled program, whatever the
    calibration. Settings read while tracing (``vtp_jax.ops.conv3d``'s dispatch
    constants) therefore take effect for a model's first evaluation in a process.

    The FFT and Winograd convolutions' transformed kernels (the CPN's k7 front conv and
    3x3x3 convs, the head's 3x3x3 convs; ``models.kernel_cache``) are computed once per
    set of weights and reused batch after batch; new weight arrays get new ones.
    """

    cache = {}  # the last parameters seen and their transformed kernels

    def predict(variables, heatmaps, roots=None, valid=None):
        variables = _with_kernel_cache(cache, model, variables, cameras, heatmaps, roots,
                                       valid)
        return _predict(model, variables, cameras, heatmaps, roots, valid)

    return predict


def _with_kernel_cache(cache: dict, model, variables, cameras, heatmaps, roots, valid):
    """``variables`` with the convs' transformed kernels (``models.kernel_cache``),
    computed once per set of weights: an evaluation calls ``predict`` batch after batch
    with the same arrays, so their identity tells whether the cached kernels still hold."""
    if kernel_cache.KERNEL_CACHE in variables:
        return variables
    leaves = jax.tree.leaves(variables)
    old = cache.get("leaves")
    if old is None or len(old) != len(leaves) or any(a is not b for a, b in zip(old, leaves)):
        first = lambda x: None if x is None else x[0]  # noqa: E731
        cached = kernel_cache.with_kernel_cache(
            model, variables, heatmaps[0], cameras, train=False, gt_roots_mm=first(roots),
            gt_valid=first(valid))
        cache["leaves"], cache["kernels"] = leaves, cached.get(kernel_cache.KERNEL_CACHE)
    kernels = cache["kernels"]
    return variables if kernels is None else {**variables, kernel_cache.KERNEL_CACHE: kernels}


def make_init_fn(model, cameras: Camera, example: dict):
    def init_fn(key):
        params_key, dropout_key, gumbel_key = jax.random.split(key, 3)
        variables = model.init({"params": params_key, "dropout": dropout_key,
                                "gumbel": gumbel_key}, example["heatmaps"][0], cameras,
                               train=False, gt_roots_mm=example["roots_mm"][0],
                               gt_valid=example["person_valid"][0])
        return {"params": variables["params"], "batch_stats": variables.get("batch_stats", {})}

    return init_fn


# ----------------------------------------------------------------------------- the run


def train_and_evaluate(config: ml_collections.ConfigDict, workdir) -> dict:
    """Trains ``config`` in ``workdir`` (resuming if possible), then evaluates.

    Returns the final evaluation results (a dict of numbers).
    """
    from vtp_jax import evaluation  # evaluation imports this module

    workdir = pathlib.Path(workdir)
    cameras, _ = build_cameras(config)
    validate_config(config, cameras)
    bank = build_pose_bank(config)
    dataset = build_dataset(config, cameras, bank, seed=config.seed)
    model = build_model(config)
    batch_size = int(config.train.batch_size)
    example = pipeline.stack_samples([dataset.sample(0)])
    t = config.train
    tx = build_optimizer(config)
    frozen = tuple(t.get("freeze", ()))
    loss_fn = make_loss_fn(model, cameras, cpn_schedule=t.cpn_schedule,
                           cpn_every_n=int(t.cpn_every_n), head_proposals=t.head_proposals,
                           frozen=frozen)
    loss_fn = warm_start.freeze_loss_fn(loss_fn, frozen)
    init_fn = warm_start_init(config, make_init_fn(model, cameras, example), workdir)
    batch_fn = _batch_fn(dataset, batch_size, int(config.data.num_workers))
    val = evaluation.SyntheticValidation(config, cameras, bank)
    eval_fn = functools.partial(val.evaluate_state, build_model(config, batch_axis=False))
    state = loop.train(
        workdir=workdir, init_fn=init_fn, loss_fn=loss_fn,
        batch_fn=batch_fn, tx=tx, num_steps=int(t.steps), batch_size=batch_size,
        seed=int(config.seed), checkpoint_every=int(t.checkpoint_every), keep=int(t.keep),
        max_consecutive_skips=int(t.max_consecutive_skips), eval_fn=eval_fn,
        eval_every=int(t.eval_every) or None, config=config, log_every=int(t.log_every))
    logging.info("finished at step %d", int(state.step))
    return eval_fn(state)


def _batch_fn(dataset, batch_size: int, num_workers: int):
    """``batch_fn(step)``: this process's rows of the global batch of ``step``.

    One process: made ahead by a background iterator, restarted whenever the requested
    step is not the next one (e.g. after a resume), so batches stay a pure function of
    the step. Several processes (multi-host): process p builds the samples
    ``step * B + p * B / P + b`` of the global batch B itself.
    """
    processes, index = jax.process_count(), jax.process_index()
    if batch_size % processes:
        raise ConfigError(f"config.train.batch_size={batch_size} is not divisible by the "
                          f"{processes} processes")
    if processes > 1:
        local = batch_size // processes

        def host_batch_fn(step):
            first = step * batch_size + index * local
            return pipeline.stack_samples([dataset.sample(first + b) for b in range(local)])

        return host_batch_fn
    state = {"next": None, "it": None}

    def batch_fn(step):
        if state["next"] != step:
            state["it"] = pipeline.batch_iterator(dataset, batch_size, step * batch_size,
                                                  num_workers=num_workers)
        state["next"] = step + 1
        return next(state["it"])

    return batch_fn


def example_batch(config, num_views: int) -> dict:
    """Zeros with the shapes of one batch item (enough for ``init`` / ``eval_shape``)."""
    w, h = config.data.heatmap_wh
    j, p = int(config.data.num_joints), int(config.data.max_people)
    return {"heatmaps": np.zeros((1, num_views, j, h, w), np.float32),
            "roots_mm": np.zeros((1, p, 3), np.float32),
            "person_valid": np.zeros((1, p), bool)}


def restore_variables(config, checkpoint_dir) -> tuple[dict, int]:
    """``({"params", "batch_stats"}, step)`` of the latest usable checkpoint in a workdir.

    Raises ``checkpointing.CheckpointError`` (naming the directory) when there is no
    usable checkpoint.
    """
    from vtp_jax.training import checkpointing
    from vtp_jax.training.state import abstract_train_state

    cameras, _ = build_cameras(config)
    model = build_model(config)
    init_fn = make_init_fn(model, cameras, example_batch(config, int(cameras.R.shape[0])))
    tx = build_optimizer(config)
    abstract = abstract_train_state(init_fn, tx, key=jax.random.key(0))
    restored = checkpointing.restore_latest(checkpoint_dir, abstract.to_dict(), quarantine=False)
    if restored is None:
        raise checkpointing.CheckpointError(
            f"{checkpointing.checkpoint_dir(checkpoint_dir)}: no checkpoint found (expected "
            f"step folders written by train.py --workdir {checkpoint_dir})")
    tree, step = restored
    return {"params": tree["params"], "batch_stats": tree["batch_stats"]}, int(step)
