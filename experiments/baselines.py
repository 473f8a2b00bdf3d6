r"""Trains and evaluates one of the paper's baselines:
python -m experiments.baselines --config experiments/configs/baselines.py:deepvo,quick \
    [--config.field=value ...] [--workdir runs/deepvo]
Methods: deepvo, cnnbspp, depthvo, resnet34, resnet50, resnet101, resnet152."""

from jtopo import launch

if __name__ == "__main__":
  launch.run("experiments/configs/baselines.py:deepvo,quick")
