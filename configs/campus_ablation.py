"""Ablations of the paper's head study at CPU scale on Campus (``scripts/ablations.py``
runs them all and writes ``results/ablations.json``; RESULTS.md tabulates it).

  python train.py --config configs/campus_ablation.py:variant=local,seed=1 \
      --workdir runs/ablations/local_s1

Protocol: every variant trains only its pose head, for the same number of steps on the
same synthetic Campus scenes (``campus.py:cpu``, detector-like noise on), on top of one
shared Cuboid Proposal Network taken from ``cpn_from`` (the shipped Campus model, itself
trained on synthetic scenes only) and frozen, so variants differ in the head alone.
``seed`` changes the head's initialisation and the synthetic scene stream together.
The body-shape augmentation (``vtp_jax.data.body_shape``) stays off: the table's runs
predate it, and this keeps them reproducible.
Scale: a 12^3 cube over 2000 mm (182 mm voxels; the shipped models use 16^3) and 600
steps, so that 12 runs fit in about an hour and a half on 2 cores (the frozen CPN is
not even run in training: proposals are GT roots snapped to its grid). 400-step runs at
16^3 had not learnt enough to rank anything (PCP < 20); ``cube=16,steps=1500`` runs the
main comparison at the shipped models' scale (``scripts/ablations.py --cube 16``). The base head is ``cpu-small`` at
12^3 (conv + transformer branches, embedding 64, 2 heads, depth 2, bucket 48 = 36
buckets over 1728 tokens, Sinkhorn attention, last decoder BN scale initialised at 0.01;
``released_init`` restores the released 1.0); each variant changes one thing of it;
``prn`` swaps the whole head for the VoxelPose V2V pose regression network at the same
cube.
"""

from configs import campus, common

# Overrides of the VTP head (vtp_jax.models.vtp_head.VTPHead fields) per variant.
# The base head starts its soft-argmax smooth (output_scale_init, vtp_head.VTPHead):
# with the released init (BN scale 1, variant released_init) a 600-step head reaches
# PCP ~32, with 0.01 ~77, so every comparison below would measure the slow start.
# The base stays float32, the precision the recorded runs were trained in; the CPU
# configs' bfloat16 products (common.apply_cpu_scale) are the "bf16" variant.
BASE = {"bucket_size": 48, "output_scale_init": 0.01, "matmul_dtype": "float32"}
VARIANTS = {
    "both": {},
    "released_init": {"output_scale_init": 1.0},
    "cnn_only": {"branches": "conv"},
    "transformer_only": {"branches": "transformer"},
    "emb32": {"embed_dim": 32},
    "emb128": {"embed_dim": 128},
    "heads4": {"heads": 4},
    "bucket24": {"bucket_size": 24},
    "bucket96": {"bucket_size": 96},
    "local": {"attention": "local"},
    "dense": {"attention": "dense"},
    # Not in the paper: the transformer's Dense products in bfloat16 (float32 sums), a
    # speed option (benchmarks/RESULTS.md) whose accuracy cost this measures, and the
    # precision of the CPU configs (common.apply_cpu_scale).
    "bf16": {"matmul_dtype": "bfloat16"},
    "prn": None,  # the VoxelPose PRN baseline
}


def get_config(arg=None):
    a = common.parse_arg(arg, variant="both", seed=0, steps=600, cube=12,
                         cpn_from="pretrained/campus", pose_bank="runs/banks/mocap.npz")
    if a.variant not in VARIANTS:
        raise ValueError(f"configs/campus_ablation.py: variant={a.variant!r} unknown; expected "
                         f"one of {sorted(VARIANTS)}")
    prn = VARIANTS[a.variant] is None
    c = campus.get_config("cpu" + (",voxelpose" if prn else "")
                          + (f",pose_bank={a.pose_bank}" if a.pose_bank else "")
                          + f",cpn_from={a.cpn_from},body_shape=0")
    c.seed = a.seed
    # Campus shows 3 people: 1-3 per training scene and 3 head slots (every slot costs
    # a head evaluation).
    c.data.num_people = (1, 3)
    c.data.max_people = 3
    c.cube.shape = (a.cube,) * 3  # voxels over the 2000 mm cube
    if not prn:
        # Bucket 48 divides 12^3 = 1728 tokens; other cubes keep the preset's (64 at 16^3).
        base = BASE if a.cube == 12 else {k: v for k, v in BASE.items() if k != "bucket_size"}
        c.model.head_options = common.ml_collections.ConfigDict({**base, **VARIANTS[a.variant]})
    c.train.steps = a.steps
    c.train.warmup_steps = max(a.steps // 20, 1)
    c.train.eval_every = 0  # the script evaluates once, at the end
    c.train.checkpoint_every = 250
    c.train.keep = 1
    return c
