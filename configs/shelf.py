"""Shelf: synthetic training scenes (PROTOCOLS.md 4) with the Shelf rig, tested on
real 2D detections (frames 300-600).

  python train.py --config configs/shelf.py --workdir runs/shelf             # released VTP
  python train.py --config configs/shelf.py:paper --workdir runs/shelf_paper # paper's text
  python train.py --config configs/shelf.py:cpu --workdir runs/shelf_cpu     # ~1.5 h on 2 cores
  python train.py --config configs/shelf.py:cpu,init_from=pretrained/campus \
      --workdir runs/shelf_ft                      # fine-tune the Campus model, ~30 min
  python evaluate.py --checkpoint runs/shelf_cpu --dataset shelf \
      --data-dir ../shared/data/voxelpose_fixtures/shelf

Variants: (default) the released config (vtp30_emb256: 30^3 cube, 4 heads, bucket 120);
``paper`` (32^3, 2 heads, bucket 128, convs before the embedding); ``cpu`` (CPU scale);
``voxelpose`` (the V2V PRN baseline head); ``pose_bank=PATH`` (a pose bank .npz);
``init_from=RUN_DIR`` (fine-tune a model trained on another rig: the networks see
heatmap volumes, not images, so what they learnt carries over between rigs).
"""

from configs import common


def get_config(arg=None):
    return common.synthetic_dataset_config(
        arg, dataset="shelf", input_wh=(800, 608), heatmap_wh=(200, 152),  # px
        heads=4)  # released VTP: 4 heads on Shelf
