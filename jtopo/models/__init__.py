"""Flax NNX networks of jtopo: VONet, LocNet, the paper's baselines and their building blocks.

Conventions every model keeps:
  * constructed as `Model(..., rngs=nnx.Rngs(seed))`; dropout and BatchNorm follow
    `model.train()` / `model.eval()`;
  * images enter as `[B, H, W, C]`, uint8 (0..255) or float in [0, 1], and are normalised
    inside (ImageNet statistics for RGB); depth images (DepthVONet) in metres;
  * "vo" models map two images to `[B, 4] = [dx, dy, sin dθ, cos dθ]`, "place" models one
    image to logits `[B, num_places]`;
  * no Python-side state: `graphdef, state = nnx.split(model)` and a pure `jax.jit` function of
    `state` see everything.

>>> from flax import nnx
>>> import jax.numpy as jnp
>>> net = build_model("vonet", block_layers=(1, 1, 1), fusion_layers=1, growth_rate=4,
...                   stem_features=(8, 8), hidden=16, head_hidden=8, rngs=nnx.Rngs(0))
>>> net(jnp.zeros((2, 32, 32, 3)), jnp.zeros((2, 32, 32, 3))).shape
(2, 4)
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Callable

import jax
from flax import nnx

from jtopo import pure
from jtopo.models import checks, classical, pretrained
from jtopo.models.baselines import (AlexNetStream, BasicBlock, Bottleneck, CnnBspp, DeepVO,
                                    DepthVONet, ResNet)
from jtopo.models.densenet import DenseBlock, DenseLayer, DenseNet, TransitionLayer
from jtopo.models.layers import Conv1x1, normalize_image
from jtopo.models.locnet import LocNet
from jtopo.models.pretrained import load_torch_weights, read_state_dict, to_torch_state_dict
from jtopo.models.spp import SpatialPyramidPooling, adaptive_pool
from jtopo.models.vonet import VONet, VONetStream

@dataclasses.dataclass(frozen=True)
class ModelSpec:
  """A network jtopo trains: its task, what it reads and how it is built.

  Attributes:
    task: `"vo"` (`model(img_prev, img_cur) -> [B, 4]`) or `"place"`
      (`model(img) -> [B, num_places]` logits).
    inputs: `"image"` (`[B, H, W, C]` in [0, 1]), `"depth"` (`[B, H, W, 1]` in metres) or
      `"rgbd"` (each image with its depth image).
    build: `build(**kwargs) -> nnx.Module`, the constructor with the model's fixed arguments.
  """
  task: str
  inputs: str
  build: Callable[..., nnx.Module]

  @property
  def reads_depth(self) -> bool:
    """Whether the network reads the route's depth images."""
    return self.inputs in pure.DEPTH_INPUTS


def _resnet(depth: int) -> Callable[..., nnx.Module]:
  return lambda **kw: ResNet(depth=depth, **_places_as_classes(kw))


# The one table of the networks, by the name a config gives (`config.model`).
MODELS = {
    "vonet": ModelSpec("vo", "image", VONet),
    "vonet_rgbd": ModelSpec("vo", "rgbd", functools.partial(VONet, with_depth=True)),
    "deepvo": ModelSpec("vo", "image", DeepVO),
    "cnnbspp": ModelSpec("vo", "image", CnnBspp),
    "depthvo": ModelSpec("vo", "depth", DepthVONet),
    "locnet121": ModelSpec("place", "image", functools.partial(LocNet, depth=121)),
    "locnet169": ModelSpec("place", "image", functools.partial(LocNet, depth=169)),
    "locnet201": ModelSpec("place", "image", functools.partial(LocNet, depth=201)),
    "resnet34": ModelSpec("place", "image", _resnet(34)),
    "resnet50": ModelSpec("place", "image", _resnet(50)),
    "resnet101": ModelSpec("place", "image", _resnet(101)),
    "resnet152": ModelSpec("place", "image", _resnet(152)),
}


def spec(name: str) -> ModelSpec:
  """The `ModelSpec` of the model called `name` (any case); `ValueError` for an unknown one."""
  key = name.lower()
  if key not in MODELS:
    raise ValueError(f"unknown model {name!r}; known: {sorted(MODELS)}")
  return MODELS[key]


def _places_as_classes(kw):
  kw = dict(kw)
  if "num_places" in kw:
    kw["num_classes"] = kw.pop("num_places")
  return kw


def build_model(name: str, *, rngs: nnx.Rngs | None = None, seed: int = 0, **kwargs):
  """Builds the model called `name` (a key of `MODELS`) with constructor `kwargs`.

  Place models take `num_places` (ResNets accept it for `num_classes`). `rngs` defaults to
  `nnx.Rngs(seed)`. An argument the model does not take or a value out of its range raises
  `checks.ModelArgError` (a `ValueError`) naming the argument.
  """
  model = spec(name)
  checks.check_kwargs(name.lower(), kwargs)  # ModelArgError (a ValueError) naming the argument
  kwargs["rngs"] = rngs if rngs is not None else nnx.Rngs(seed)
  return model.build(**kwargs)


def init_model(name: str, *, key=None, seed: int = 0, **kwargs):
  """`build_model` with all the initialisers run as one compiled XLA program.

  Built eagerly, every initialiser (one per layer shape) is its own small XLA compile: about
  50 of them, tens of seconds for a DenseNet on a 2-core CPU before the first step. Under
  `nnx.jit` the whole construction is one program (and one entry of the persistent cache).
  The values equal the eager build's (the same keys drive the same random functions).

  Args:
    name: a key of `MODELS`.
    key: the `jax.random` key of `nnx.Rngs(key)`; default `jax.random.key(seed)`.
    **kwargs: constructor arguments, as for `build_model`.
  """
  key = jax.random.key(seed) if key is None else key

  @nnx.jit
  def make(k):
    return build_model(name, rngs=nnx.Rngs(k), **kwargs)

  return make(key)


def abstract_model(name: str, **kwargs):
  """The model's structure with `jax.ShapeDtypeStruct` leaves (no initialiser runs)."""
  return nnx.eval_shape(lambda: build_model(name, rngs=nnx.Rngs(0), **kwargs))


__all__ = [
    "MODELS", "ModelSpec", "spec", "build_model", "init_model", "abstract_model",
    "VONet", "VONetStream", "LocNet", "DeepVO", "CnnBspp", "DepthVONet", "ResNet",
    "DenseNet", "DenseBlock", "DenseLayer", "TransitionLayer", "SpatialPyramidPooling",
    "AlexNetStream", "BasicBlock", "Bottleneck", "Conv1x1", "adaptive_pool", "normalize_image",
    "load_torch_weights", "read_state_dict", "to_torch_state_dict", "checks", "classical",
    "pretrained",
]
