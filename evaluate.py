"""Evaluates a checkpoint and writes every number to JSON.

  python evaluate.py --checkpoint runs/demo                       # synthetic validation
  python evaluate.py --checkpoint pretrained/shelf --dataset shelf \
      --data-dir ../shared/data/voxelpose_fixtures/shelf --out shelf.json
  python evaluate.py --checkpoint DIR --dataset shelf --data-dir DIR --pred-2d other.pkl
  python evaluate.py --checkpoint pretrained/campus --dataset campus_projected \
      --data-dir ../shared/data/campus_seq1 \
      --calibration ../shared/data/calibration/calibration_campus.json --noise
  python evaluate.py --checkpoint DIR --dataset shelf --data-dir DIR --viz figures/

--checkpoint is a run directory of train.py (or a shipped model folder); its
config.json is used unless --config is given. Evaluation is deterministic (no
dropout, no Gumbel noise).
"""

import json
import pathlib
import sys

from absl import app, flags, logging
from ml_collections import config_flags

FLAGS = flags.FLAGS
config_flags.DEFINE_config_file("config", None, "Config file; default: the checkpoint's.")
flags.DEFINE_string("checkpoint", None, "Run directory holding checkpoints/ and config.json.")
flags.DEFINE_enum("dataset", None, ["synthetic", "shelf", "campus", "campus_projected",
                                    "panoptic"], "What to evaluate on (default: "
                  "config.eval.dataset).")
flags.DEFINE_string("data_dir", None, "Release folder (shelf/campus), campus_seq1 folder, or "
                    "Panoptic sequence folder(s).")
flags.DEFINE_string("pred_2d", None, "2D detection file replacing the folder's pickle.")
flags.DEFINE_string("calibration", None, "Calibration file replacing the folder's.")
flags.DEFINE_bool("use_gt_roots", False, "Use ground-truth roots as proposals (shelf/campus).")
flags.DEFINE_bool("noise", False, "campus_projected: add the config's detector-like noise.")
flags.DEFINE_enum("cpn_refine", None, ["none", "gaussian"], "Proposal centres: CPN grid "
                  "nodes (the reference) or sub-voxel peaks (default: config.model.cpn_refine).")
flags.DEFINE_string("out", None, "Write the results JSON here.")
flags.DEFINE_string("viz", None, "shelf/campus/campus_projected: write the scene (GT dashed), "
                    "overlay and CPN-volume figures of the first 3 frames to this folder.")
flags.mark_flags_as_required(["checkpoint"])
# absl matches flag names exactly, while the docs and the project's argparse CLIs spell
# them with dashes: each underscored flag also answers to its dashed name.
for _name in ("data_dir", "pred_2d", "use_gt_roots", "cpn_refine"):
    flags.DEFINE_alias(_name.replace("_", "-"), _name)


def main(argv):
    del argv

    from vtp_jax import evaluation, host_memory
    from vtp_jax.training import checkpointing, experiment

    host_memory.keep_freed_host_memory()  # XLA's per-frame buffers: no page faults anew
    if not FLAGS["verbosity"].present:  # orbax logs every restore at INFO
        logging.set_verbosity(logging.WARNING)

    ckpt = pathlib.Path(FLAGS.checkpoint)
    config = FLAGS.config
    if config is None:
        try:
            config = experiment.load_run_config(ckpt)
        except experiment.ConfigError as e:
            sys.exit(f"evaluate.py: {e}; or pass --config")
    try:
        variables, step = experiment.restore_variables(config, ckpt)
    except checkpointing.CheckpointError as e:
        sys.exit(f"evaluate.py: {e}")
    if FLAGS.cpn_refine is not None:
        config.model.cpn_refine = FLAGS.cpn_refine
    dataset = FLAGS.dataset or config.eval.dataset
    noise = experiment.build_noise(config, force=True) if FLAGS.noise else None
    kwargs = dict(data_dir=FLAGS.data_dir or config.eval.data_dir, pred_2d=FLAGS.pred_2d,
                  calibration=FLAGS.calibration or config.eval.calibration or None,
                  use_gt_roots=FLAGS.use_gt_roots, noise=noise)
    try:
        if FLAGS.viz:
            result = _evaluate_with_figures(config, variables, dataset, FLAGS.viz, **kwargs)
        else:
            result = evaluation.run(config, variables, dataset, **kwargs)
    except (ValueError, FileNotFoundError) as e:
        sys.exit(f"evaluate.py: {e}")
    result.update(checkpoint=str(ckpt), checkpoint_step=step, config=config.to_dict())
    keys = evaluation.SUMMARY_KEYS[dataset]
    print(evaluation.format_table(f"{dataset} evaluation, step {step} ({result['input_2d']})",
                                  {k: result[k] for k in keys}))
    if FLAGS.out:
        pathlib.Path(FLAGS.out).write_text(json.dumps(result, indent=2, default=str))
        print(f"wrote {FLAGS.out}")


def _evaluate_with_figures(config, variables, dataset, viz_dir, *, data_dir, pred_2d,
                           calibration, use_gt_roots, noise):
    """``evaluation.run`` for shelf/campus/campus_projected, plus the --viz figures."""
    from vtp_jax import evaluation
    from vtp_jax.predict import write_eval_figures

    if dataset not in ("shelf", "campus", "campus_projected"):
        raise ValueError(f"--viz: supported for shelf, campus and campus_projected, not {dataset}")
    if not data_dir or (dataset == "campus_projected" and not calibration):  # its error
        return evaluation.run(config, variables, dataset, data_dir=data_dir, pred_2d=pred_2d,
                              calibration=calibration, use_gt_roots=use_gt_roots, noise=noise)
    if dataset == "campus_projected":
        result, predictions = evaluation.evaluate_campus_projected(
            config, variables, seq_dir=data_dir, calibration=calibration, noise=noise,
            return_predictions=True)
    else:
        result, predictions = evaluation.evaluate_release(
            config, variables, data_dir=pathlib.Path(data_dir), dataset=dataset,
            pred_2d=pred_2d, calibration=calibration, use_gt_roots=use_gt_roots,
            return_predictions=True)
    paths = write_eval_figures(viz_dir, predictions, num_frames=3)
    print(f"wrote {len(paths)} figures to {viz_dir}")
    return result


if __name__ == "__main__":
    app.run(main)
