"""Checks of the networks' constructor arguments, done before anything is built.

`check_kwargs(name, kwargs)` refuses an argument the model does not take and a value outside its
range (a dropout rate of 1.5, a growth rate of 0, a pyramid level of -1) with `ModelArgError`
naming the argument; the training loop reports it as the config key `model_kwargs.<arg>`.
`min_input_size(name, kwargs)` is the smallest image side that the network's downsampling
leaves at least one pixel of.

>>> check_kwargs("vonet", {"dropout": 0.2, "growth_rate": 4})
>>> check_kwargs("vonet", {"dropout": 1.5})
Traceback (most recent call last):
...
jtopo.models.checks.ModelArgError: dropout: must be a rate in [0, 1), got 1.5
>>> min_input_size("vonet", {"block_layers": (1, 1, 1)}), min_input_size("locnet121", {})
(13, 29)
"""

from __future__ import annotations

import inspect
import math
from typing import Any, Callable

from jtopo.models import layers as L


class ModelArgError(ValueError):
  """A constructor argument the model does not take or cannot use; `arg` names it."""

  def __init__(self, arg: str, message: str):
    super().__init__(f"{arg}: {message}")
    self.arg = arg
    self.reason = message


def _is_int(v) -> bool:
  return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v) -> bool:
  return isinstance(v, (int, float)) and not isinstance(v, bool)


def _rate(v):
  if not (_is_number(v) and 0.0 <= v < 1.0):
    return f"must be a rate in [0, 1), got {v!r}"


def _positive_int(v):
  if not (_is_int(v) and v >= 1):
    return f"must be a positive integer, got {v!r}"


def _non_negative_int(v):
  if not (_is_int(v) and v >= 0):
    return f"must be an integer >= 0, got {v!r}"


def _positive_ints(v):
  if not (isinstance(v, (tuple, list)) and v and all(_is_int(x) and x >= 1 for x in v)):
    return f"must be a non-empty sequence of positive integers, got {v!r}"


def _positive_int_or_ints(v):
  if _positive_int(v) and _positive_ints(v):
    return f"must be a positive integer or a sequence of them, got {v!r}"


def _optional_radius(v):
  if v is not None and not (isinstance(v, (tuple, list)) and len(v) == 2
                            and all(_is_int(x) and x >= 0 for x in v)):
    return f"must be None or two integers >= 0 (rows, columns), got {v!r}"


def _fraction(v):
  if not (_is_number(v) and 0.0 < v <= 1.0):
    return f"must be in (0, 1], got {v!r}"


def _optional_positive_int(v):
  if v is not None and _positive_int(v):
    return f"must be None or a positive integer, got {v!r}"


def _positive(v):
  if not (_is_number(v) and math.isfinite(v) and v > 0):
    return f"must be a positive number, got {v!r}"


def _boolean(v):
  if not isinstance(v, bool):
    return f"must be True or False, got {v!r}"


def _choice(options) -> Callable[[Any], str | None]:
  def check(v):
    if v not in options:
      return f"must be one of {', '.join(map(repr, options))}, got {v!r}"
  return check


# The ranges of every constructor argument of the models in `jtopo.models.MODELS`.
RULES: dict[str, Callable[[Any], str | None]] = {
    "dropout": _rate, "dense_dropout": _rate, "growth_rate": _positive_int,
    "block_layers": _positive_ints, "fusion_layers": _non_negative_int,
    "stem_features": _positive_ints, "hidden": _positive_int_or_ints,
    "head_hidden": _positive_int, "spp_levels": _positive_ints, "compression": _fraction,
    "bn_size": _optional_positive_int, "init_features": _positive_int, "widths": _positive_ints,
    "pool_size": _positive_int, "stage_blocks": _positive_ints, "in_channels": _positive_int,
    "num_places": _positive_int, "num_classes": _positive_int, "max_depth_m": _positive,
    "act": _choice(tuple(sorted(L.ACTIVATIONS))), "impl": _choice(("buffer", "concat")),
    "fuse": _boolean, "fc_norm": _boolean, "input_norm": _choice(L.INPUT_NORMS),
    "correlation": _optional_radius, "correlation_features": _positive_int,
}

# Arguments that `jtopo.models.build_model` sets itself from the name (a DenseNet's or ResNet's
# depth, VONet's depth input).
_SET_BY_NAME = ("self", "rngs", "depth", "with_depth")


def _model_class(name: str):
  from jtopo import models

  key = name.lower()
  classes = {"vonet": models.VONet, "vonet_rgbd": models.VONet, "deepvo": models.DeepVO,
             "cnnbspp": models.CnnBspp, "depthvo": models.DepthVONet}
  if key.startswith("locnet"):
    return models.LocNet
  if key.startswith("resnet"):
    return models.ResNet
  return classes[key]


def check_kwargs(name: str, kwargs: dict) -> None:
  """Raises `ModelArgError` for an argument model `name` does not take or a value out of range.

  Args:
    name: a key of `jtopo.models.MODELS`.
    kwargs: constructor arguments as `build_model` takes them (place models may leave out
      `num_places`, which the training loop sets from the route).
  """
  cls = _model_class(name)
  params = inspect.signature(cls.__init__).parameters
  known = {p for p in params if p not in _SET_BY_NAME}
  if cls.__name__ == "ResNet":
    known.add("num_places")  # build_model's name for num_classes
  for arg, value in kwargs.items():
    if arg not in known:
      raise ModelArgError(arg, f"{name} takes no such argument; known: "
                          f"{', '.join(sorted(known))}")
    rule = RULES.get(arg)
    problem = rule(value) if rule is not None else None
    if problem:
      raise ModelArgError(arg, problem)
  if cls.__name__ == "VONet" and len(kwargs.get("stem_features", (32, 64))) != 2:
    raise ModelArgError("stem_features", f"holds the widths of the 7x7 and 5x5 convolutions "
                        f"(two numbers), got {kwargs['stem_features']!r}")
  if cls.__name__ == "DeepVO" and not isinstance(kwargs.get("hidden", ()), (tuple, list)):
    raise ModelArgError("hidden", f"holds the widths of DeepVO's hidden layers (a sequence), "
                        f"got {kwargs['hidden']!r}")
  if cls.__name__ in ("DeepVO", "CnnBspp") and "widths" in kwargs and len(kwargs["widths"]) != 5:
    raise ModelArgError("widths", f"holds the widths of AlexNet's five convolutions, got "
                        f"{kwargs['widths']!r}")
  if cls.__name__ == "ResNet":
    from jtopo.models.baselines import RESNET_CONFIGS

    blocks = kwargs.get("stage_blocks") or RESNET_CONFIGS[_depth(name, 34)][1]
    widths = kwargs.get("widths", (64, 128, 256, 512))
    if len(widths) != len(blocks):
      raise ModelArgError("widths", f"has {len(widths)} stages, stage_blocks "
                          f"{tuple(blocks)} has {len(blocks)}")


def _depth(name: str, default: int) -> int:
  digits = "".join(c for c in name if c.isdigit())
  return int(digits) if digits else default


def min_input_size(name: str, kwargs: dict) -> int:
  """The smallest image side (pixels) that model `name` with `kwargs` turns into features.

  Each stride-2 stage (convolution or pooling with padding) maps a side `s` to `ceil(s / 2)`
  and each transition layer's 2x2 pooling to `floor(s / 2)`; below the returned size some
  feature map has no pixel left.
  """
  from jtopo.models.baselines import ALEXNET_MIN_SIZE
  from jtopo.models.densenet import DENSENET_CONFIGS

  cls = _model_class(name).__name__
  if cls in ("VONet", "LocNet"):
    # Two stride-2 stem stages (ceil), then one 2x2 pooling per transition (floor).
    default = (4, 4, 4) if cls == "VONet" else DENSENET_CONFIGS[_depth(name, 121)][0]
    transitions = len(kwargs.get("block_layers") or default) - 1
    return 2 ** (transitions + 2) - 3
  if cls in ("DeepVO", "CnnBspp"):
    return ALEXNET_MIN_SIZE
  if cls == "DepthVONet":
    return 2 ** len(kwargs.get("widths", (32, 64, 128)))  # a 2x2 max pooling after each conv
  return 1  # ResNet: every stride-2 stage pads, so a side never falls to zero
