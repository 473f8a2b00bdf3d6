r"""Overfitting check of a recipe: can the network fit a few examples of the training run?

  python -m experiments.overfit --config experiments/configs/vonet.py:quick [--pairs 32] \
      [--passes 60] [--spread] [--config.model_kwargs.dropout=0] [--config.loss=l2] [--workdir W]

VO networks fit consecutive pairs, place classifiers (e.g.
`--config experiments/configs/locnet.py:quick --spread`) images of the mapping run.
Prints training-mode, eval-mode and best-constant losses every 10 passes and writes
`<workdir>/overfit.json` (see `jtopo.train.diagnostics`).
"""

from absl import flags

from jtopo import launch

flags.DEFINE_integer("pairs", 32, "examples (VO pairs, place images) of the training run to "
                     "fit (a multiple of batch_size)")
flags.DEFINE_integer("passes", 60, "passes over those examples")
flags.DEFINE_bool("spread", False, "take the examples spread evenly over the training run "
                  "instead of its first ones")


def _main(config, workdir):
  from jtopo.train import diagnostics

  diagnostics.main(config, workdir, flags.FLAGS.pairs, flags.FLAGS.passes,
                   spread=flags.FLAGS.spread)


if __name__ == "__main__":
  launch.run("experiments/configs/vonet.py:quick", main=_main)
