"""Evaluates a checkpoint and writes every number to JSON.

  python evaluate.py --checkpoint runs/demo                       # synthetic validation
  python evaluate.py --checkpoint pretrained/shelf --dataset shelf \
      --data-dir ../shared/data/voxelpose_fixtures/shelf --out shelf.json
  python evaluate.py --checkpoint DIR --dataset shelf --data-dir DIR --pred-2d other.pkl

--checkpoint is a run directory of train.py (or a shipped model folder); its
config.json is used unless --config is given. Evaluation is deterministic (no
dropout, no Gumbel noise).
"""

import json
import pathlib
import sys

from absl import app, flags
from ml_collections import config_flags

FLAGS = flags.FLAGS
config_flags.DEFINE_config_file("config", None, "Config file; default: the checkpoint's.")
flags.DEFINE_string("checkpoint", None, "Run directory holding checkpoints/ and config.json.")
flags.DEFINE_enum("dataset", None, ["synthetic", "shelf", "campus"], "What to evaluate on "
                  "(default: config.eval.dataset).")
flags.DEFINE_string("data_dir", None, "Folder in the VoxelPose release layout.")
flags.DEFINE_string("pred_2d", None, "2D detection file replacing the folder's pickle.")
flags.DEFINE_string("calibration", None, "Calibration file replacing the folder's.")
flags.DEFINE_bool("use_gt_roots", False, "Use ground-truth roots as proposals.")
flags.DEFINE_string("out", None, "Write the results JSON here.")
flags.mark_flags_as_required(["checkpoint"])


def main(argv):
    del argv
    import ml_collections

    from vtp_jax import evaluation
    from vtp_jax.training import checkpointing, experiment

    ckpt = pathlib.Path(FLAGS.checkpoint)
    config = FLAGS.config
    if config is None:
        path = ckpt / "config.json"
        if not path.is_file():
            sys.exit(f"evaluate.py: {path} not found; pass --config")
        config = ml_collections.ConfigDict(json.loads(path.read_text()))
    try:
        variables, step = experiment.restore_variables(config, ckpt)
    except checkpointing.CheckpointError as e:
        sys.exit(f"evaluate.py: {e}")
    dataset = FLAGS.dataset or config.eval.dataset
    if dataset == "synthetic":
        cameras, _ = experiment.build_cameras(config)
        val = evaluation.SyntheticValidation(config, cameras, experiment.build_pose_bank(config))
        result = val.evaluate_variables(experiment.build_model(config, batch_axis=False),
                                        variables)
        result["input_2d"] = "synthetic scenes (held-out seed), projected GT + noise" \
            if config.data.noise.enabled else "synthetic scenes (held-out seed), projected GT"
        keys = ["frames", "ap_25", "ap_50", "ap_100", "ap_150", "mpjpe_500_mm", "recall_500",
                "pcp_pooled"]
    else:
        data_dir = FLAGS.data_dir or config.eval.data_dir
        if not data_dir:
            sys.exit(f"evaluate.py: --data-dir is required for --dataset {dataset}")
        result = evaluation.evaluate_release(
            config, variables, data_dir=data_dir, dataset=dataset, pred_2d=FLAGS.pred_2d,
            calibration=FLAGS.calibration or config.eval.calibration or None,
            use_gt_roots=FLAGS.use_gt_roots)
        keys = ["pcp_average", "mpjpe_mm", "recall_500"]
    result.update(checkpoint=str(ckpt), checkpoint_step=step, config=config.to_dict())
    print(evaluation.format_table(f"{dataset} evaluation, step {step}",
                                  {k: result[k] for k in keys}))
    if FLAGS.out:
        pathlib.Path(FLAGS.out).write_text(json.dumps(result, indent=2, default=str))
        print(f"wrote {FLAGS.out}")


if __name__ == "__main__":
    app.run(main)
