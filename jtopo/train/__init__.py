"""Training of jtopo's networks: losses, the pure jitted steps and the training loop.

>>> from jtopo.train import train_and_evaluate          # doctest: +SKIP
>>> results = train_and_evaluate(config, "runs/vonet")  # doctest: +SKIP
"""

from jtopo.train import evaluation, losses, steps
from jtopo.train.loop import Interrupted, make_optimizer, train_and_evaluate
from jtopo.train.steps import Trainer, TrainState, make_loss_fn, make_mesh

__all__ = ["evaluation", "losses", "steps", "Interrupted", "make_optimizer",
           "train_and_evaluate", "Trainer", "TrainState", "make_loss_fn", "make_mesh"]
