"""The README's main job: train and evaluate on synthetic scenes with the built-in
4-camera rig and the built-in procedural pose source (no downloads), sized to
finish in under 10 minutes on a 2-core CPU.

  python train.py --config configs/demo.py --workdir runs/demo
"""

from configs import common


def get_config(arg=None):
    a = common.parse_arg(arg, steps=800, head="cpu-tiny")
    c = common.base_config()
    c.data.rig = "builtin"
    c.data.scene = "generic"
    c.data.input_wh = (512, 384)  # px
    c.data.heatmap_wh = (128, 96)  # px
    c.data.max_people = 5
    c.data.procedural_num_poses = 2000
    c.data.val_samples = 16
    c.data.noise.enabled = True
    c.space = common.ml_collections.ConfigDict(common.SPACES["builtin"])  # 8 x 8 x 2 m, 32x32x8
    c.cube.shape = (8, 8, 8)  # voxels over the 2000 mm cube (cpu-tiny head)
    c.model.head_preset = a.head
    # Smooth soft-argmax start (see configs/common.apply_cpu_scale and RESULTS.md).
    c.model.head_options = common.ml_collections.ConfigDict({"output_scale_init": 0.01})
    c.model.cpn_widths = (8, 16, 32, 32)
    c.model.cpn_front_kernel = 3
    c.model.max_proposals = 5
    c.model.threshold = 0.3
    c.train.steps = a.steps
    c.train.head_proposals = "gt_snapped"
    c.train.batch_size = 2
    c.train.learning_rate = 1e-3
    c.train.schedule = "warmup_cosine"
    c.train.warmup_steps = 50
    c.train.clip_norm = 1.0
    c.train.checkpoint_every = 200
    c.train.log_every = 50
    c.train.eval_every = 0  # evaluate at the end only
    c.eval.batch_size = 4
    return c
