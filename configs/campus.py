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
    return common.synthetic_dataset_config(
        arg, dataset="campus", input_wh=(800, 640), heatmap_wh=(200, 160),  # px
        heads=2)  # released VTP: 2 heads on Campus
