r"""End to end: python -m experiments.topometric --config experiments/configs/topometric.py:quick \
    [--config.fusion.delta=0.6 ...] [--workdir runs/topometric]

Renders (or reuses) the default route, trains (or reuses) VONet, LocNet and the VO baselines,
fuses their query-run predictions, prints the paper's Table 5 and writes results.json and the
trajectory and error figures into the workdir (see `jtopo.localization.run_topometric`).
"""

from jtopo import launch


def _main(config, workdir):
  from jtopo import localization
  localization.run_topometric(config, workdir)


if __name__ == "__main__":
  launch.run("experiments/configs/topometric.py:quick", main=_main)
