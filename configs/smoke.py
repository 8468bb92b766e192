"""A tiny CPU config for tests: 2 built-in cameras, a 16x16x8 capture grid, an
8^3 cube, P_max 3, two steps.

  python train.py --config configs/smoke.py --workdir /tmp/smoke
"""

from configs import common


def get_config(arg=None):
    a = common.parse_arg(arg, steps=2)
    c = common.base_config()
    c.data.rig = "builtin"
    c.data.builtin_num_cameras = 2
    c.data.scene = "generic"
    c.data.input_wh = (256, 192)  # px
    c.data.heatmap_wh = (64, 48)  # px
    c.data.max_people = 3
    c.data.procedural_num_poses = 50
    c.data.num_workers = 0
    c.data.val_samples = 2
    c.space = common.ml_collections.ConfigDict(dict(
        center_mm=(0.0, 0.0, 1000.0), size_mm=(8000.0, 8000.0, 2000.0), cpn_shape=(16, 16, 8)))
    c.cube.shape = (8, 8, 8)
    c.model.head_preset = "cpu-tiny"
    c.model.cpn_widths = (4, 8, 8, 8)
    c.model.cpn_front_kernel = 3
    c.model.max_proposals = 3
    c.train.steps = a.steps
    c.train.head_proposals = "gt_snapped"
    c.train.batch_size = 1
    c.train.checkpoint_every = 1
    c.train.log_every = 1
    c.train.eval_every = 0
    c.eval.batch_size = 2
    return c
