r"""Trains and evaluates VONet: python -m experiments.vonet --config experiments/configs/vonet.py:quick \
    [--config.field=value ...] [--workdir runs/vonet]"""

from jtopo import launch

if __name__ == "__main__":
  launch.run("experiments/configs/vonet.py:quick")
