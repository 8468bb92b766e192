"""CMU Panoptic: 5 HD cameras, the 15-joint layout, AP_K / MPJPE evaluation.

  python train.py --config configs/panoptic.py:cpu --workdir runs/panoptic_cpu
  python train.py --config configs/panoptic.py:cpu,pose_bank=runs/banks/mocap.npz \\
      --workdir runs/panoptic_cpu
  python evaluate.py --checkpoint runs/panoptic_cpu --dataset panoptic \\
      --data_dir ../shared/data/panoptic

The released VTP config evaluates with ground-truth roots (``USE_GT: True``,
PROTOCOLS.md 2.3): the default here. ``proposals`` uses CPN proposals with
VoxelPose's Panoptic CPN settings (threshold 0.3).

Variants: (default) the paper-scale released config; the paper trains it on the 2D
backbone heatmaps of the Panoptic images, which this project does not ship. ``cpu``
(CPU scale) trains on synthetic scenes instead (PROTOCOLS.md 4): people from a COCO-17
pose bank placed by the "generic" preset in the Panoptic capture space, converted to
the 15 Panoptic joints (``data.joint_layout="panoptic15"``, root = body centre, as
``evaluation.evaluate_panoptic`` uses) and rendered with detector-like 2D noise.
``pose_bank=PATH`` (a pose bank .npz, default the procedural poses; never the
Panoptic sample, which is the test set); ``noise=0`` (``cpu``: no detector noise).
"""

from configs import common


def get_config(arg=None):
    a = common.parse_arg(arg, cpu=False, proposals=False, pose_bank="", noise=True)
    c = common.base_config()
    c.data.rig = "panoptic"
    c.data.num_joints = 15
    c.data.joint_layout = "panoptic15"
    c.data.input_wh = (960, 512)  # px
    c.data.heatmap_wh = (240, 128)  # px
    c.data.pose_source = a.pose_bank or c.data.pose_source
    c.space = common.ml_collections.ConfigDict(common.SPACES["panoptic"])
    c.model.head_options = common.ml_collections.ConfigDict({"heads": 2})
    c.model.use_gt_roots = not a.proposals
    c.model.threshold = 0.3
    c.train.steps = 15 * 25_600  # 15 epochs of ~25.6k samples (PROTOCOLS.md 5.4)
    c.eval.dataset = "panoptic"
    if a.cpu:
        common.apply_cpu_scale(c)
        c.data.scene = "generic"  # box = the Panoptic capture space less 500 mm
        c.data.noise.enabled = a.noise
        # GT roots: no CPN to train, so fewer steps reach a useful head (~30 min).
        c.train.steps = 1200
        # The model's own proposals, i.e. the exact GT roots it is evaluated with (not
        # snapped to a CPN grid, which this model does not have).
        c.train.head_proposals = "cpn"
        c.train.eval_every = 400
    return c
