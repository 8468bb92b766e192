"""Trains a config, resuming from the latest checkpoint in --workdir.

  python train.py --config configs/demo.py --workdir runs/demo
  python train.py --config configs/shelf.py:cpu --workdir runs/shelf_cpu \
      --config.train.steps=20000
"""

import json
import pathlib
import sys

from absl import app, flags, logging
from ml_collections import config_flags

FLAGS = flags.FLAGS
config_flags.DEFINE_config_file("config", None, "Config file (configs/NAME.py[:arg]).",
                                lock_config=True)
flags.DEFINE_string("workdir", None, "Run directory (checkpoints, config.json, metrics.jsonl).")
flags.mark_flags_as_required(["config", "workdir"])


def main(argv):
    del argv
    import jax

    from vtp_jax import cpu_threefry, host_memory
    from vtp_jax.training import parallel
    from vtp_jax.training.experiment import ConfigError, train_and_evaluate

    parallel.maybe_initialize_distributed()  # multi-host runs: before any other JAX call
    host_memory.keep_freed_host_memory()  # XLA's per-step buffers: no page faults anew
    cpu_threefry.unroll_cpu_threefry()  # dropout / Gumbel draws: same bits, one pass
    if not FLAGS["verbosity"].present:  # orbax logs every save at INFO
        logging.set_verbosity(logging.WARNING)

    logging.info("JAX devices: %s", jax.devices())
    try:
        result = train_and_evaluate(FLAGS.config, FLAGS.workdir)
    except ConfigError as e:
        sys.exit(f"train.py: invalid config: {e}")
    from vtp_jax.evaluation import format_table

    keys = [k for k in ("frames", "ap_25", "ap_50", "ap_100", "ap_150", "mpjpe_500_mm",
                        "recall_500", "pcp_pooled", "mpjpe_nearest_mm") if k in result]
    print(format_table("held-out synthetic validation (never the test set)",
                       {k: result[k] for k in keys}))
    out = pathlib.Path(FLAGS.workdir) / "final_eval.json"
    out.write_text(json.dumps(result, indent=2, sort_keys=True))
    print(f"wrote {out}")


if __name__ == "__main__":
    app.run(main)
