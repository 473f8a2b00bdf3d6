r"""Overfitting check of a VO recipe: can the network fit a few pairs of the training run?

  python -m experiments.overfit --config experiments/configs/vonet.py:quick [--pairs 32] \
      [--passes 60] [--config.model_kwargs.dropout=0] [--config.loss=l2] [--workdir W]

Prints training-mode, eval-mode and best-constant losses every 10 passes and writes
`<workdir>/overfit.json` (see `jtopo.train.diagnostics`).
"""

from absl import flags

from jtopo import launch

flags.DEFINE_integer("pairs", 32, "pairs of the training run to fit (a multiple of batch_size)")
flags.DEFINE_integer("passes", 60, "passes over those pairs")


def _main(config, workdir):
  from jtopo.train import diagnostics

  diagnostics.main(config, workdir, flags.FLAGS.pairs, flags.FLAGS.passes)


if __name__ == "__main__":
  launch.run("experiments/configs/vonet.py:quick", main=_main)
