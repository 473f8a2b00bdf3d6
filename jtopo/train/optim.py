"""The paper's optimisers and learning-rate schedules.

>>> import ml_collections
>>> config = ml_collections.ConfigDict(dict(optimizer="adam", learning_rate=1e-3, lr_decay=0.5,
...     lr_decay_epochs=1.0, momentum=0.9, nesterov=True, grad_clip_norm=0.0,
...     lr_schedule="staircase"))
>>> tx, schedule = make_optimizer(config, steps_per_epoch=10)
>>> [round(float(schedule(step)), 6) for step in (0, 9, 10, 25)]
[0.001, 0.001, 0.0005, 0.00025]
"""

from __future__ import annotations

import optax

from jtopo.errors import ConfigError


def _adam(config, schedule):
  return optax.adam(schedule)


def _sgd(config, schedule):
  return optax.sgd(schedule, momentum=config.momentum or None, nesterov=config.nesterov)


# `config.optimizer` -> `(config, learning rate or schedule) -> optax.GradientTransformation`.
OPTIMIZERS = {"adam": _adam, "sgd": _sgd}

LR_SCHEDULES = ("staircase", "cosine")


def check_schedule(kind) -> None:
  """`ConfigError [lr_schedule]` unless `kind` is one of `LR_SCHEDULES`."""
  if kind not in LR_SCHEDULES:
    raise ConfigError(None, f"unknown schedule {kind!r}; known: {', '.join(LR_SCHEDULES)}",
                      key="lr_schedule")


def make_optimizer(config, steps_per_epoch: int, total_steps: int = 0):
  """The paper's optimisers: `(tx, schedule)`.

  VONet: Adam at `learning_rate` (1e-3) multiplied by `lr_decay` (0.99) every `lr_decay_epochs`
  (2) epochs (a staircase). LocNet: SGD with Nesterov momentum (`momentum`) at 0.01.
  `lr_decay = 1` keeps the rate constant. `config.lr_schedule = "cosine"` decays from
  `learning_rate` to zero over `total_steps` instead.
  """
  kind = config.lr_schedule
  check_schedule(kind)
  if kind == "cosine":  # to zero over the run (`total_steps`)
    if not total_steps:
      raise ConfigError(None, "a cosine schedule needs the run's length", key="lr_schedule")
    schedule = optax.cosine_decay_schedule(config.learning_rate, decay_steps=total_steps)
  else:
    every = max(1, int(round(config.lr_decay_epochs * steps_per_epoch)))
    schedule = optax.exponential_decay(config.learning_rate, transition_steps=every,
                                       decay_rate=config.lr_decay, staircase=True)
  tx = OPTIMIZERS[config.optimizer](config, schedule)
  if config.grad_clip_norm > 0:
    tx = optax.chain(optax.clip_by_global_norm(config.grad_clip_norm), tx)
  return tx, schedule
