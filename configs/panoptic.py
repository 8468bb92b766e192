"""CMU Panoptic: 5 HD cameras, the 15-joint layout, AP_K / MPJPE evaluation.

  python train.py --config configs/panoptic.py --workdir runs/panoptic

The released VTP config evaluates with ground-truth roots (``USE_GT: True``,
PROTOCOLS.md 2.3): the default here. ``proposals`` uses CPN proposals with
VoxelPose's Panoptic CPN settings (threshold 0.3). Training on Panoptic needs the
2D backbone heatmaps of the images, which this project does not ship: the config
is provided for the architecture and protocol; ``cpu`` shrinks it.
"""

from configs import common


def get_config(arg=None):
    a = common.parse_arg(arg, cpu=False, proposals=False)
    c = common.base_config()
    c.data.rig = "panoptic"
    c.data.num_joints = 15
    c.data.input_wh = (960, 512)  # px
    c.data.heatmap_wh = (240, 128)  # px
    c.space = common.ml_collections.ConfigDict(common.SPACES["panoptic"])
    c.model.head_options = common.ml_collections.ConfigDict({"heads": 2})
    c.model.use_gt_roots = not a.proposals
    c.model.threshold = 0.3
    c.train.steps = 15 * 25_600  # 15 epochs of ~25.6k samples (PROTOCOLS.md 5.4)
    c.eval.dataset = "panoptic"
    if a.cpu:
        apply = common.apply_cpu_scale
        apply(c)
    return c
