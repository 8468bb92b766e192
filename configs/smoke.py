"""A tiny CPU config for tests: a 16x16x8 capture grid, an 8^3 cube, P_max 3, two
steps. ``dataset`` picks the rig and image sizes: ``builtin`` (2 built-in cameras,
synthetic only), ``shelf``, ``campus`` or ``panoptic`` (15 joints, GT roots, synthetic
scenes in the Panoptic layout), so the evaluation paths on the real data can be run end
to end.

  python train.py --config configs/smoke.py --workdir /tmp/smoke
  python train.py --config configs/smoke.py:dataset=shelf --workdir /tmp/smoke_shelf
"""

from configs import common


_DATASETS = {
    # rig, scene, input px, heatmap px, space
    "builtin": ("builtin", "generic", (256, 192), (64, 48), None),
    "shelf": ("shelf", "shelf", (800, 608), (200, 152), "shelf"),
    "campus": ("campus", "campus", (800, 640), (200, 160), "campus"),
    "panoptic": ("panoptic", "generic", (960, 512), (240, 128), "panoptic"),
}


def get_config(arg=None):
    a = common.parse_arg(arg, steps=2, dataset="builtin")
    if a.dataset not in _DATASETS:
        raise ValueError(f"configs/smoke.py: dataset={a.dataset!r}; expected one of "
                         f"{sorted(_DATASETS)}")
    rig, scene, input_wh, heatmap_wh, space = _DATASETS[a.dataset]
    c = common.base_config()
    c.data.rig = rig
    c.data.builtin_num_cameras = 2
    c.data.scene = scene
    c.data.input_wh = input_wh  # px
    c.data.heatmap_wh = heatmap_wh  # px
    c.data.max_people = 3 if scene == "generic" else 10
    c.data.procedural_num_poses = 50
    c.data.num_workers = 0
    c.data.val_samples = 2
    if space is None:
        space = dict(center_mm=(0.0, 0.0, 1000.0), size_mm=(8000.0, 8000.0, 2000.0))
    else:
        space = dict(common.SPACES[space])
    space["cpn_shape"] = (16, 16, 8)  # voxels
    c.space = common.ml_collections.ConfigDict(space)
    c.cube.shape = (8, 8, 8)  # voxels
    c.model.head_preset = "cpu-tiny"
    c.model.cpn_widths = (4, 8, 8, 8)
    c.model.cpn_front_kernel = 3
    c.model.max_proposals = 3
    if a.dataset == "panoptic":
        c.data.num_joints = 15
        c.data.joint_layout = "panoptic15"  # trains on 15-joint synthetic scenes
        c.model.use_gt_roots = True
    c.train.steps = a.steps
    c.train.head_proposals = "gt_snapped"
    c.train.batch_size = 1
    c.train.checkpoint_every = 1
    c.train.log_every = 1
    c.train.eval_every = 0
    c.eval.dataset = "synthetic" if a.dataset == "builtin" else a.dataset
    c.eval.batch_size = 2
    return c
