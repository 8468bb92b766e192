"""Shared config pieces: ``base_config()`` with every field and its unit,
``parse_arg`` for ``get_config("a,b=1")`` variants, and the capture spaces.

Every geometric constant carries its unit in its name: millimetres (``_mm``) for
world lengths, voxels for grid shapes (``_shape``), pixels (``_wh``) for images.
``vtp_jax.training.experiment.validate_config`` checks a config before a run.
"""

import ml_collections

from vtp_jax.data import rigs


def parse_arg(arg, **defaults):
    """Parses ``"cpu,heads=4"`` into a ConfigDict over ``defaults``.

    Bare words set a boolean default to True; ``k=v`` casts v to the type of
    the default (``k=`` gives an empty string). Unknown keys are an error, so typos fail loudly.
    """
    out = ml_collections.ConfigDict(defaults)
    for item in filter(None, (arg or "").split(",")):
        name, sep, value = item.partition("=")
        if name not in defaults:
            raise ValueError(f"config arg {name!r} unknown; expected one of {sorted(defaults)}")
        default = defaults[name]
        if not sep:
            out[name] = True
        elif isinstance(default, bool):
            out[name] = value.lower() in ("1", "true", "yes")
        else:
            out[name] = type(default)(value)
    return out


def _space(grid) -> dict:
    return dict(center_mm=grid.center_mm, size_mm=grid.size_mm, cpn_shape=grid.shape)


# Capture spaces of PROTOCOLS.md 1.5 (centre and size in mm, CPN grid in voxels), from
# their one definition in vtp_jax.data.rigs.
SPACES = {
    "shelf": _space(rigs.SHELF_SPACE),
    "campus": _space(rigs.CAMPUS_SPACE),
    "panoptic": _space(rigs.PANOPTIC_SPACE),
    # The built-in demo rig (vtp_jax.data.rigs.default_rig): an 8 x 8 m room.
    "builtin": dict(center_mm=(0.0, 0.0, 1000.0), size_mm=(8000.0, 8000.0, 2000.0),
                    cpn_shape=(32, 32, 8)),
}


def base_config() -> ml_collections.ConfigDict:
    """Every field a run reads, at paper scale for Shelf; datasets override."""
    c = ml_collections.ConfigDict()
    c.seed = 0

    c.data = ml_collections.ConfigDict()
    c.data.rig = "shelf"  # "builtin" | "shelf" | "campus" | a calibration file path
    c.data.builtin_num_cameras = 4  # cameras of the built-in rig
    c.data.pose_source = "procedural"  # "procedural" | a pose-bank .npz | a VoxelPose .pkl
    c.data.procedural_num_poses = 2000
    c.data.scene = "shelf"  # "shelf" | "campus" | "generic"
    c.data.input_wh = (800, 608)  # network input, px
    c.data.heatmap_wh = (200, 152)  # heatmap, px (stride 4)
    c.data.num_joints = 17
    # Joints of the synthetic targets and heatmaps: "coco17" (the pose bank's) or
    # "panoptic15" (CMU Panoptic's 15, built from COCO-17 after placement; root = body
    # centre; vtp_jax/skeletons.py). num_joints must match (17 / 15).
    c.data.joint_layout = "coco17"
    c.data.max_people = 10  # P_max (padded persons)
    c.data.num_people = ()  # (lo, hi) people per synthetic scene; () = the preset's
    c.data.num_workers = 1  # data threads ahead of the train step
    c.data.val_seed = 10_000  # held-out synthetic validation (never the test set)
    c.data.val_samples = 32
    c.data.noise = ml_collections.ConfigDict(dict(
        enabled=False, jitter_std_px=2.0, missed_joint_prob=0.02, limb_swap_prob=0.02,
        partial_person_prob=0.03, false_positive_prob=0.05))
    # Per-person torso / neck / leg / height scale factors (lo, hi) drawn for synthetic scenes
    # (vtp_jax/data/body_shape.py; not in the reference): off by default, on for the
    # Shelf/Campus configs, whose test people are not shaped like the mocap skeletons.
    c.data.body_shape = ml_collections.ConfigDict(dict(
        enabled=False, height_scale=(0.9, 1.15), torso_scale=(0.95, 1.6),
        neck_scale=(1.0, 2.2), leg_scale=(0.9, 1.3)))

    c.space = ml_collections.ConfigDict(SPACES["shelf"])

    c.cube = ml_collections.ConfigDict()
    c.cube.size_mm = (2000.0, 2000.0, 2000.0)  # per-proposal cube edge, mm
    c.cube.shape = (30, 30, 30)  # voxels

    c.model = ml_collections.ConfigDict()
    c.model.name = "vtp"  # "vtp" | "voxelpose"
    c.model.head_preset = "released"  # see vtp_jax.models.vtp_head.VTP_HEAD_PRESETS
    c.model.head_options = ml_collections.ConfigDict()  # VTPHead keyword overrides
    c.model.cpn_widths = (16, 32, 64, 128)
    c.model.cpn_front_kernel = 7  # voxels; the reference V2V's k7 front conv
    # Proposal centres: "none" = CPN grid nodes (the reference); "gaussian" = sub-voxel
    # peaks of the root volume (vtp_jax/ops/nms3d.refine_peaks).
    c.model.cpn_refine = "none"
    c.model.max_proposals = 10
    c.model.threshold = 0.1
    c.model.align_corners = True  # VoxelPose sampling; False = the released VTP's
    c.model.stop_gradient = True  # VTP detaches the projected cubes
    c.model.use_gt_roots = False

    c.train = ml_collections.ConfigDict()
    c.train.steps = 90_000  # 30 epochs x 3000 samples at batch 1
    c.train.batch_size = 1
    c.train.learning_rate = 1e-4
    c.train.schedule = "constant"
    c.train.warmup_steps = 0
    c.train.clip_norm = 0.0  # 0: no clipping (the reference)
    c.train.cpn_schedule = "summed"  # "summed" | "every_n" (VTP: CPN loss every 4th step)
    c.train.cpn_every_n = 4
    # "cpn": the head trains on matched CPN proposals (reference); "gt_snapped": on GT
    # roots snapped to the CPN grid (faster start; see experiment.make_loss_fn).
    c.train.head_proposals = "cpn"
    c.train.checkpoint_every = 1000
    c.train.keep = 3
    c.train.log_every = 100
    c.train.eval_every = 5000
    c.train.max_consecutive_skips = 10
    # Warm start (vtp_jax/training/warm_start.py): a run directory whose latest checkpoint
    # initialises ``init_modules`` (top-level modules, e.g. ("cpn",); () = all) of a fresh
    # run; ``freeze`` modules get no gradient, no update and keep their BN statistics.
    c.train.init_from = ""
    c.train.init_modules = ()
    c.train.freeze = ()

    c.eval = ml_collections.ConfigDict()
    c.eval.dataset = "synthetic"  # "synthetic" | "shelf" | "campus"
    c.eval.data_dir = ""  # VoxelPose release layout folder
    c.eval.calibration = ""  # override of the calibration file
    c.eval.batch_size = 4
    c.eval.use_all_slots = True  # the released VTP protocol (PROTOCOLS.md 2.5 item 4)
    return c


def synthetic_dataset_config(arg, *, dataset: str, input_wh, heatmap_wh, heads: int):
    """Shelf / Campus: synthetic training scenes with the dataset's rig, evaluated on its
    test frames. ``arg`` variants: (default) the released VTP config; ``paper`` (32^3,
    2 heads, bucket 128, convs before the embedding); ``voxelpose`` (the V2V PRN
    baseline at 64^3); ``cpu`` (CPU scale); ``pose_bank=PATH``; ``noise=0`` (no
    detector-like 2D noise); ``body_shape=0`` (the bank's body proportions unchanged, as
    in the reference; default on, see ``vtp_jax.data.body_shape``); ``steps=N`` (override
    the schedule's length); ``freeze_cpn`` (with ``init_from``: keep the source's CPN
    as it is and fine-tune only the head; under ``gt_snapped`` proposals the frozen CPN
    is not run in training at all); ``init_from=RUN_DIR`` (fine-tune every module from another
    run, e.g. a model of another rig: fresh optimiser and a shorter fine-tuning schedule);
    ``cpn_from=RUN_DIR`` (take the trained CPN of another run of this rig, frozen, and
    train only a fresh pose head with the full schedule: a head variant without
    retraining the CPN it does not depend on under ``gt_snapped`` proposals)."""
    a = parse_arg(arg, paper=False, cpu=False, voxelpose=False, pose_bank="", noise=True,
                  body_shape=True, steps=0, init_from="", cpn_from="", freeze_cpn=False)
    if a.init_from and a.cpn_from:
        raise ValueError(f"config arg {arg!r}: init_from and cpn_from exclude each other "
                         "(init_from fine-tunes every module, cpn_from trains a new head)")
    c = base_config()
    c.data.rig = dataset
    c.data.scene = dataset
    c.data.input_wh = tuple(input_wh)  # px
    c.data.heatmap_wh = tuple(heatmap_wh)  # px
    c.data.pose_source = a.pose_bank or "procedural"
    c.data.noise.enabled = a.noise
    c.data.body_shape.enabled = a.body_shape
    c.space = ml_collections.ConfigDict(SPACES[dataset])
    c.eval.dataset = dataset
    c.model.head_options = ml_collections.ConfigDict({"heads": heads})
    if a.paper:
        c.model.head_preset = "paper"
        c.cube.shape = (32, 32, 32)
        c.model.head_options = ml_collections.ConfigDict()
    if a.voxelpose:
        c.model.name = "voxelpose"
        c.cube.shape = (64, 64, 64)
        c.model.head_options = ml_collections.ConfigDict()
    if a.cpu:
        apply_cpu_scale(c, voxelpose=a.voxelpose)
    if a.init_from:
        # Fine-tuning schedule: the source model already detects and localises people;
        # a lower peak and a short warm-up adapt it to the new rig without undoing that.
        c.train.init_from = a.init_from
        c.train.steps = 1200 if a.cpu else 30_000
        c.train.learning_rate = 2e-4 if a.cpu else 5e-5
        c.train.schedule = "warmup_cosine"
        c.train.warmup_steps = 50 if a.cpu else 500
    if a.freeze_cpn:
        if not a.init_from:
            raise ValueError(f"config arg {arg!r}: freeze_cpn needs init_from (the run whose "
                             "CPN is kept)")
        c.train.freeze = ("cpn",)
    if a.cpn_from:
        c.train.init_from = a.cpn_from
        c.train.init_modules = ("cpn",)
        c.train.freeze = ("cpn",)
    if a.steps:
        c.train.steps = a.steps
    return c


def apply_cpu_scale(c, *, voxelpose: bool = False) -> None:
    """Shrinks a paper-scale config to train in about an hour on 2 CPU cores: a
    40x40x12-voxel CPN grid (about 200 mm pitch on Shelf), 16^3 person cubes (133 mm
    pitch), the ``cpu-small`` head with a smooth soft-argmax start
    (``output_scale_init=0.01``) and bfloat16 Dense products (``matmul_dtype``, float32
    sums), narrower V2V widths with a k3 front conv, 1-5 people per scene and 5 proposal
    slots (every slot costs a head evaluation), batch 1."""
    c.space.cpn_shape = (40, 40, 12)  # voxels
    c.cube.shape = (16, 16, 16)  # voxels over the 2000 mm cube
    c.model.cpn_widths = (8, 16, 32, 64)
    c.model.cpn_front_kernel = 3
    if not voxelpose:
        c.model.head_preset = "cpu-small"
        # Start the beta = 100 soft-argmax smooth instead of as an argmax (the released
        # init): at 600 steps a head reaches Campus PCP ~77 instead of ~32
        # (RESULTS.md ablations).
        # Not in the reference, which runs float32: the embedding's and transformer's
        # Dense products take bfloat16 operands (float32 sums). At this scale it cost no
        # accuracy (RESULTS.md "Mixed precision": Campus PCP 93.2 against 92.5 at 16^3,
        # 77.6 against 76.7 at 12^3, two seeds each) and made the head's train step
        # ~1.14x faster on the project's Zen 4 (benchmarks/RESULTS.md, sessions 26-27).
        # A CPU without bfloat16 products (no AVX512-BF16 or AMX) may run it slower:
        # --config.model.head_options.matmul_dtype=float32 restores the reference's
        # precision (runs saved without the key, e.g. pretrained/, load as float32).
        c.model.head_options = ml_collections.ConfigDict(
            {"output_scale_init": 0.01, "matmul_dtype": "bfloat16"})
    c.data.num_people = (1, 5)
    c.data.max_people = 5
    c.model.max_proposals = 5
    c.train.head_proposals = "gt_snapped"
    c.train.steps = 4000
    c.train.batch_size = 1
    c.train.learning_rate = 5e-4
    c.train.schedule = "warmup_cosine"
    c.train.warmup_steps = 200
    c.train.clip_norm = 1.0
    c.train.checkpoint_every = 250
    c.train.eval_every = 1000
    c.train.log_every = 50
