"""Campus: synthetic training scenes with the 3-camera Campus rig (PROTOCOLS.md 4),
tested on frames 350-470 and 650-750.

  python train.py --config configs/campus.py --workdir runs/campus
  python train.py --config configs/campus.py:cpu --workdir runs/campus_cpu
  python evaluate.py --checkpoint runs/campus_cpu --dataset campus \
      --data-dir ../shared/data/voxelpose_fixtures/campus

Variants as in configs/shelf.py (Campus uses 2 heads).
"""

from configs import common


def get_config(arg=None):
    a = common.parse_arg(arg, paper=False, cpu=False, voxelpose=False, pose_bank="",
                         noise=True)
    c = common.base_config()
    c.data.rig = "campus"
    c.data.scene = "campus"
    c.data.input_wh = (800, 640)  # px
    c.data.heatmap_wh = (200, 160)  # px
    c.data.pose_source = a.pose_bank or "procedural"
    c.data.noise.enabled = a.noise
    c.space = common.ml_collections.ConfigDict(common.SPACES["campus"])
    c.eval.dataset = "campus"
    c.model.head_options = common.ml_collections.ConfigDict({"heads": 2})
    if a.paper:
        c.model.head_preset = "paper"
        c.cube.shape = (32, 32, 32)
        c.model.head_options = common.ml_collections.ConfigDict()
    if a.voxelpose:
        c.model.name = "voxelpose"
        c.cube.shape = (64, 64, 64)
        c.model.head_options = common.ml_collections.ConfigDict()
    if a.cpu:
        common.apply_cpu_scale(c, voxelpose=a.voxelpose)
    return c
