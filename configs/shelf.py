"""Shelf: synthetic training scenes (PROTOCOLS.md 4) with the Shelf rig, tested on
real 2D detections (frames 300-600).

  python train.py --config configs/shelf.py --workdir runs/shelf             # released VTP
  python train.py --config configs/shelf.py:paper --workdir runs/shelf_paper # paper's text
  python train.py --config configs/shelf.py:cpu --workdir runs/shelf_cpu     # ~1.5 h on 2 cores
  python evaluate.py --checkpoint runs/shelf_cpu --dataset shelf \
      --data-dir ../shared/data/voxelpose_fixtures/shelf

Variants: (default) the released config (vtp30_emb256: 30^3 cube, 4 heads, bucket 120);
``paper`` (32^3, 2 heads, bucket 128, convs before the embedding); ``cpu`` (CPU scale);
``voxelpose`` (the V2V PRN baseline head); ``pose_bank=PATH`` (a pose bank .npz).
"""

from configs import common


def get_config(arg=None):
    a = common.parse_arg(arg, paper=False, cpu=False, voxelpose=False, pose_bank="",
                         noise=True)
    c = common.base_config()
    c.data.rig = "shelf"
    c.data.scene = "shelf"
    c.data.input_wh = (800, 608)  # px
    c.data.heatmap_wh = (200, 152)  # px
    c.data.pose_source = a.pose_bank or "procedural"
    c.data.noise.enabled = a.noise
    c.space = common.ml_collections.ConfigDict(common.SPACES["shelf"])
    c.eval.dataset = "shelf"
    c.model.head_options = common.ml_collections.ConfigDict({"heads": 4})  # Shelf: 4 heads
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
