r"""Trains and evaluates LocNet: python -m experiments.locnet --config experiments/configs/locnet.py:quick \
    [--config.field=value ...] [--workdir runs/locnet]"""

from jtopo import launch

if __name__ == "__main__":
  launch.run("experiments/configs/locnet.py:quick")
