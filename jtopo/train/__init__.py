"""Training of jtopo's networks: the tasks, losses, the pure jitted step and the training loop.

>>> from jtopo.train import train_and_evaluate          # doctest: +SKIP
>>> results = train_and_evaluate(config, "runs/vonet")  # doctest: +SKIP
"""

from jtopo.train import evaluation, losses, steps, tasks
from jtopo.train.loop import train_and_evaluate
from jtopo.train.optim import make_optimizer
from jtopo.train.reevaluation import evaluate_workdir
from jtopo.train.steps import Trainer, TrainState, make_loss_fn, make_mesh
from jtopo.train.stopping import Interrupted

__all__ = ["evaluation", "losses", "steps", "tasks", "Interrupted", "evaluate_workdir",
           "make_optimizer", "train_and_evaluate", "Trainer", "TrainState", "make_loss_fn",
           "make_mesh"]
