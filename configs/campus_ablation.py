"""Ablations of the paper's head study at CPU scale on Campus (``scripts/ablations.py``
runs them all and writes ``results/ablations.json``; RESULTS.md tabulates it).

  python train.py --config configs/campus_ablation.py:variant=local,seed=1 \
      --workdir runs/ablations/local_s1

Protocol: every variant trains only its pose head, for the same number of steps on the
same synthetic Campus scenes (``campus.py:cpu``, detector-like noise on), on top of one
shared Cuboid Proposal Network taken from ``cpn_from`` (the shipped Campus model, itself
trained on synthetic scenes only) and frozen, so variants differ in the head alone.
``seed`` changes the head's initialisation and the synthetic scene stream together.
Variants change one thing of the ``cpu-small`` head (conv + transformer branches,
embedding 64, 2 heads, depth 2, bucket 64, Sinkhorn attention); ``prn`` swaps the whole
head for the VoxelPose V2V pose regression network at the same 16^3 cube.
"""

from configs import campus, common

# Overrides of the VTP head (vtp_jax.models.vtp_head.VTPHead fields) per variant.
VARIANTS = {
    "both": {},
    "cnn_only": {"branches": "conv"},
    "transformer_only": {"branches": "transformer"},
    "emb32": {"embed_dim": 32},
    "emb128": {"embed_dim": 128},
    "heads4": {"heads": 4},
    "bucket32": {"bucket_size": 32},
    "bucket128": {"bucket_size": 128},
    "local": {"attention": "local"},
    "dense": {"attention": "dense"},
    "prn": None,  # the VoxelPose PRN baseline
}


def get_config(arg=None):
    a = common.parse_arg(arg, variant="both", seed=0, steps=400,
                         cpn_from="pretrained/campus", pose_bank="runs/banks/mocap.npz")
    if a.variant not in VARIANTS:
        raise ValueError(f"configs/campus_ablation.py: variant={a.variant!r} unknown; expected "
                         f"one of {sorted(VARIANTS)}")
    prn = VARIANTS[a.variant] is None
    c = campus.get_config("cpu" + (",voxelpose" if prn else "")
                          + (f",pose_bank={a.pose_bank}" if a.pose_bank else ""))
    c.seed = a.seed
    # Campus shows 3 people: 1-3 per training scene and 3 head slots (every slot costs
    # a head evaluation) keep a 400-step run near 8 minutes on one core.
    c.data.num_people = (1, 3)
    c.data.max_people = 3
    if not prn:
        c.model.head_options = common.ml_collections.ConfigDict(VARIANTS[a.variant])
    c.train.init_from = a.cpn_from
    c.train.init_modules = ("cpn",)
    c.train.freeze = ("cpn",)
    c.train.steps = a.steps
    c.train.warmup_steps = max(a.steps // 20, 1)
    c.train.eval_every = 0  # the script evaluates once, at the end
    c.train.checkpoint_every = 250
    c.train.keep = 1
    return c
