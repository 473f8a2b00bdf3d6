r"""Runs a grid of config overrides and prints one comparison table:

  python -m experiments.sweep --config experiments/configs/vonet.py:quick --sweep beta=1,10,100 \
      [--sweep other=v1,v2] [--config.field=value ...] [--workdir runs/sweep]
"""

import sys

from absl import app, flags, logging

from jtopo import configs
from jtopo.errors import JtopoError

flags.DEFINE_string("config", None, "config file and variant, e.g. experiments/configs/vonet.py:smoke")
flags.DEFINE_multi_string("sweep", [], "field=v1,v2,... (repeat for a grid)")
flags.DEFINE_string("workdir", None, "parent folder of the runs (default runs/sweep_<fields>)")
FLAGS = flags.FLAGS


def main(_):
  if not FLAGS["verbosity"].present:
    logging.set_verbosity(logging.WARNING)
  from jtopo import launch, sweep

  try:
    if not FLAGS.config:
      raise JtopoError("--config is required")
    if not FLAGS.sweep:
      raise JtopoError("give at least one --sweep field=v1,v2,...")
    workdir = FLAGS.workdir or "runs/sweep_" + sweep.run_name(
        [s.partition("=")[0] for s in FLAGS.sweep])
    launch.maybe_initialize_distributed()
    import jtopo
    jtopo.enable_compilation_cache()
    out = sweep.run_sweep(FLAGS.config, FLAGS.sweep, workdir, base_overrides=_OVERRIDES)
  except JtopoError as e:
    print(f"error: {e}", file=sys.stderr)
    sys.exit(2)
  sys.exit(1 if any("error" in r for r in out["runs"]) else 0)


_OVERRIDES: list[str] = []


def _parse(argv):
  rest, found = configs.split_argv(argv)
  _OVERRIDES.extend(found)
  return FLAGS(rest)


if __name__ == "__main__":
  app.run(main, flags_parser=_parse)
