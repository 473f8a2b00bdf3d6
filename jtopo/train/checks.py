"""The checks of a training config, before any data is built or any network compiled.

`check_config(config)` raises `ConfigError` naming the first missing, mistyped or invalid
field (`[learning_rate]: must be positive, got -1`), so a bad value fails in a second with one
line instead of after minutes of rendering, building and compiling. It also resolves the two
structured fields the input pipeline takes: `pair_sampling` and `make_augmentation`.

The data library names a bad argument by its own name (`jtopo.errors.ArgumentError`);
`config_errors()` turns that into the `ConfigError` of the config key it came from.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import ml_collections

from jtopo import errors, models
from jtopo.data import augment, keyframes, pipeline
from jtopo.errors import ConfigError
from jtopo.models import checks as model_checks
from jtopo.train import optim, tasks

# The config key of a data-library argument, where the names differ.
_ARGUMENT_KEYS = {"source": "train_runs", "shard_index": "batch_size",
                  "intrinsics": "turn_deg",
                  **{k: f"keyframe_kwargs.{k}" for k in keyframes.SELECTION_DEFAULTS}}


def config_errors(**keys: str):
  """`errors.config_errors` with the config keys of the data library's arguments: a bad
  `pair_gaps`, `batch_size` or `augmentation.haze` becomes the `ConfigError` of that key;
  `keys` maps more argument names (`batch_size="eval_batch_size"`)."""
  return errors.config_errors(**{**_ARGUMENT_KEYS, **keys})


REQUIRED_FIELDS = {
    "model": str, "model_kwargs": ml_collections.ConfigDict, "method": str, "loss": str,
    "beta": float, "optimizer": str, "learning_rate": float, "lr_decay": float,
    "lr_decay_epochs": float, "momentum": float, "nesterov": bool, "grad_clip_norm": float,
    "batch_size": int, "eval_batch_size": int, "num_epochs": int, "num_steps": int,
    "image_hw": tuple, "augmentation": ml_collections.ConfigDict, "seed": int, "route": str,
    "route_kwargs": ml_collections.ConfigDict, "data_dir": str, "train_runs": tuple,
    "eval_run": str, "eval_lengths_m": tuple, "keyframe_kwargs": ml_collections.ConfigDict,
    "log_every_steps": int, "checkpoint_every_steps": int, "keep_checkpoints": int,
    "worker_count": int, "progress": bool, "lr_schedule": str, "async_checkpointing": bool,
    "pair_gaps": tuple, "pair_reverse": bool, "pair_mirror": bool, "turn_deg": float,
    "label_sigma_m": float,
}



def check_config(config: ml_collections.ConfigDict) -> None:
  """Raises `ConfigError` naming the first missing, mistyped or invalid field."""
  for key, typ in REQUIRED_FIELDS.items():
    if key not in config:
      raise ConfigError(None, "missing config field", key=key)
    v = config[key]
    ok = isinstance(v, typ) or (typ is float and isinstance(v, int) and not isinstance(v, bool))
    if typ is tuple:
      ok = isinstance(v, (tuple, list))
    if typ is int and isinstance(v, bool):
      ok = False
    if not ok:
      raise ConfigError(None, f"expected {typ.__name__}, got {type(v).__name__} {v!r}", key=key)
  if config.model not in models.MODELS:
    raise ConfigError(None, f"unknown model {config.model!r}; known: "
                      f"{', '.join(sorted(models.MODELS))}", key="model")
  task = tasks.for_model(config.model)
  try:
    task.loss_fn(config.loss, config.beta)
  except ValueError as e:
    raise ConfigError(None, str(e), key="loss") from None
  if config.optimizer not in optim.OPTIMIZERS:
    raise ConfigError(None, f"unknown optimizer {config.optimizer!r}; known: "
                      f"{', '.join(optim.OPTIMIZERS)}", key="optimizer")
  for key in ("batch_size", "eval_batch_size", "log_every_steps", "checkpoint_every_steps",
              "keep_checkpoints"):
    if config[key] <= 0:
      raise ConfigError(None, f"must be positive, got {config[key]}", key=key)
  for key in ("num_epochs", "num_steps", "worker_count"):
    if config[key] < 0:
      raise ConfigError(None, f"must be >= 0, got {config[key]}", key=key)
  if config.num_steps <= 0 and config.num_epochs <= 0:
    raise ConfigError(None, "set num_epochs or num_steps to a positive value", key="num_epochs")
  n = jax.device_count()
  for key in ("batch_size", "eval_batch_size"):
    if config[key] % n:
      raise ConfigError(None, f"{config[key]} is not a multiple of the {n} devices (the batch "
                        "is split evenly over them)", key=key)
  _check_ranges(config)
  check_train_runs(config)
  _check_model(config)
  make_augmentation(config)
  with config_errors():
    keyframes.check_selection_args(**dict(config.keyframe_kwargs))
  optim.check_schedule(config.lr_schedule)
  if config.label_sigma_m > 0 and task.name != "place":
    raise ConfigError(None, f"soft place targets are for place models; {config.model!r} "
                      "learns motion (set 0)", key="label_sigma_m")
  if pair_sampling(config) != DEFAULT_PAIRS and not task.takes_pairs:
    raise ConfigError(None, f"pair sampling is for VO models; {config.model!r} learns places",
                      key="pair_gaps")


# The loss and optimiser hyperparameters: (key, lowest, highest, whether each end is allowed).
# Out of range they train on silently: beta < 0 rewards rotation error, lr_decay > 1 grows the
# rate, momentum >= 1 never forgets a gradient.
RANGES = (
    ("beta", 0.0, math.inf, True, False),
    ("learning_rate", 0.0, math.inf, False, False),
    ("lr_decay", 0.0, 1.0, False, True),
    ("lr_decay_epochs", 0.0, math.inf, False, False),
    ("momentum", 0.0, 1.0, True, False),
    ("grad_clip_norm", 0.0, math.inf, True, False),
    ("label_sigma_m", 0.0, math.inf, True, False),
    ("turn_deg", 0.0, pipeline.MAX_TURN_DEG, True, True),
)


# Soft place targets narrower than this are one-hot targets, and far narrower ones underflow
# (exp(-d² / 2σ²) is 0 for every node, itself included: 0 / 0).
MIN_LABEL_SIGMA_M = 0.01


def _interval(lo, hi, lo_in, hi_in) -> str:
  if hi == math.inf:
    return f">= {lo:g}" if lo_in else f"> {lo:g}" if lo else "positive"
  return f"in {'[' if lo_in else '('}{lo:g}, {hi:g}{']' if hi_in else ')'}"


def _check_ranges(config) -> None:
  for key, lo, hi, lo_in, hi_in in RANGES:
    v = float(config[key])
    ok = (math.isfinite(v) and (v >= lo if lo_in else v > lo) and
          (v <= hi if hi_in else v < hi))
    if not ok:
      raise ConfigError(None, f"must be {_interval(lo, hi, lo_in, hi_in)}, got {config[key]}",
                        key=key)
  if 0 < config.label_sigma_m < MIN_LABEL_SIGMA_M:
    raise ConfigError(None, f"must be 0 (one-hot targets) or at least {MIN_LABEL_SIGMA_M:g} m "
                      f"(key-frames lie metres apart), got {config.label_sigma_m}",
                      key="label_sigma_m")
  for v in config.eval_lengths_m:
    if not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
            and v > 0):
      raise ConfigError(None, f"segment lengths must be positive metres, got "
                        f"{tuple(config.eval_lengths_m)}", key="eval_lengths_m")


def _check_model(config) -> None:
  """The model's arguments and the image size it can take (before any data is built)."""
  kwargs = dict(config.model_kwargs)
  try:
    model_checks.check_kwargs(config.model, kwargs)
  except model_checks.ModelArgError as e:
    raise ConfigError(None, e.reason, key=f"model_kwargs.{e.arg}") from None
  hw = tuple(config.image_hw)
  if len(hw) != 2 or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0
                             for v in hw):
    raise ConfigError(None, f"expected (height, width) in pixels, got {hw}", key="image_hw")
  smallest = model_checks.min_input_size(config.model, kwargs)
  if min(hw) < smallest:
    raise ConfigError(None, f"{config.model} needs images of at least {smallest} pixels a side "
                      f"(its downsampling leaves no pixel of a smaller one), got {hw}",
                      key="image_hw")


def check_train_runs(config) -> tuple[str, ...]:
  """`config.train_runs` as a tuple of distinct run names, else `ConfigError [train_runs]`.

  Whether the route has them is checked once it is open
  (`input_pipeline.training_source`).
  """
  runs = config.train_runs
  if (not isinstance(runs, (tuple, list)) or not runs
      or not all(isinstance(r, str) and r.strip() for r in runs)):
    raise ConfigError(None, f"expected run names like ('map_run', 'train_run_1'), got {runs!r}",
                      key="train_runs")
  if len(set(runs)) != len(runs):
    raise ConfigError(None, f"names a run twice: {tuple(runs)}", key="train_runs")
  if config.eval_run in runs:
    raise ConfigError(None, f"includes the evaluation run {config.eval_run!r}: the run a "
                      "network is evaluated on is never trained on", key="train_runs")
  return tuple(runs)


DEFAULT_PAIRS = ((1,), False, False)  # the training run's consecutive pairs, as in the paper


def pair_sampling(config) -> tuple[tuple[int, ...], bool, bool]:
  """`(config.pair_gaps, config.pair_reverse, config.pair_mirror)`: which training pairs a VO
  model sees (`jtopo.data.pipeline.VOPairs`); `DEFAULT_PAIRS` are the paper's."""
  with config_errors():
    gaps = pipeline.check_pair_gaps(config.pair_gaps)
  return (gaps, config.pair_reverse, config.pair_mirror)


def make_augmentation(config):
  """`config.augmentation`: `preset` ("none", "default", "places" or "conditions", the places
  ranges without the geometric crop, for VO) and field overrides; None for "none"."""
  spec = {k: v for k, v in dict(config["augmentation"]).items() if v is not None}
  preset = spec.pop("preset", "default")
  presets = {"none": None, "default": augment.Augmentation, "places": augment.Augmentation.places,
             "conditions": augment.Augmentation.conditions}
  if preset not in presets:
    raise ConfigError(None, f"unknown augmentation preset {preset!r}; known: "
                      f"{', '.join(presets)}", key="augmentation.preset")
  if preset == "none":
    if spec:
      raise ConfigError(None, "the preset 'none' (no augmentation) takes no field overrides",
                        key=f"augmentation.{next(iter(spec))}")
    return None
  fields = {f.name for f in dataclasses.fields(augment.Augmentation)}
  for k in spec:
    if k not in fields:
      raise ConfigError(None, f"unknown augmentation field; known: {', '.join(sorted(fields))}",
                        key=f"augmentation.{k}")
  with config_errors():
    return presets[preset](**spec)
