"""DenseNet parts (Huang et al. 2017) as the paper uses them in VONet and LocNet.

A dense layer is BatchNorm, activation, 3x3 convolution, dropout (Section 3.1); LocNet's layers
add the standard 1x1 "bottleneck" in front (BN-act-1x1 conv to `bn_size * growth` channels). A
dense block concatenates every layer's `growth_rate` new channels to its input; a transition
layer is BatchNorm, activation, 1x1 convolution, dropout, 2x2 average pooling.

The block keeps its features in one preallocated buffer `[B, H, W, C_in + L * growth]` that each
layer reads a prefix of and writes its new channels into (`lax.dynamic_update_slice`, done in
place by XLA), instead of concatenating a growing tensor at every layer (quadratic copying). The
result is the same as the textbook `concat` form; `DenseBlock(..., impl="concat")` keeps that
form and `tests/test_models.py` checks that both give the same outputs and gradients.

Submodule names follow torchvision's DenseNet (`norm1`, `conv1`, `norm2`, `conv2`, `norm5`, ...)
so that `jtopo.models.pretrained` can import its ImageNet weights.
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
from flax import nnx

from jtopo.models import layers as L

# torchvision's configurations: (block sizes, growth rate, stem width).
DENSENET_CONFIGS = {
    121: ((6, 12, 24, 16), 32, 64),
    169: ((6, 12, 32, 32), 32, 64),
    201: ((6, 12, 48, 32), 32, 64),
    161: ((6, 12, 36, 24), 48, 96),
}


class DenseLayer(nnx.Module):
  """One dense layer: `[B, H, W, C_in] -> [B, H, W, growth_rate]` (the new features only).

  Without bottleneck (VONet): BN -> act -> 3x3 conv -> dropout, modules `norm`, `conv`.
  With `bn_size` (LocNet): BN -> act -> 1x1 conv (`bn_size * growth_rate`) -> BN -> act ->
  3x3 conv -> dropout, modules `norm1`, `conv1`, `norm2`, `conv2` as in torchvision.
  """

  def __init__(self, in_features: int, growth_rate: int, *, bn_size: int | None = None,
               dropout: float = 0.0, act: str = "elu", rngs: nnx.Rngs):
    self.in_features = in_features
    self.growth_rate = growth_rate
    self.bottleneck = bn_size is not None
    self.act = act
    if self.bottleneck:
      width = bn_size * growth_rate
      self.norm1 = L.batch_norm(in_features, rngs)
      self.conv1 = L.Conv1x1(in_features, width, rngs=rngs)
      self.norm2 = L.batch_norm(width, rngs)
      self.conv2 = L.conv(width, growth_rate, 3, rngs=rngs)
    else:
      self.norm = L.batch_norm(in_features, rngs)
      self.conv = L.conv(in_features, growth_rate, 3, rngs=rngs)
    self.dropout = L.Dropout(dropout, rngs=rngs)

  def __call__(self, x: jax.Array) -> jax.Array:
    act = L.activation(self.act)
    if self.bottleneck:
      y = self.conv1(act(self.norm1(x)))
      y = self.conv2(act(self.norm2(y)))
    else:
      y = self.conv(act(self.norm(x)))
    return self.dropout(y)


class DenseBlock(nnx.Module):
  """`num_layers` dense layers, each seeing all earlier features.

  `[B, H, W, C_in] -> [B, H, W, C_in + num_layers * growth_rate]` (`out_features`).

  Args:
    impl: `"buffer"` (default, preallocated feature buffer written in place) or `"concat"`
      (the textbook form). Both compute the same function.
  """

  def __init__(self, num_layers: int, in_features: int, growth_rate: int, *,
               bn_size: int | None = None, dropout: float = 0.0, act: str = "elu",
               impl: str = "buffer", rngs: nnx.Rngs):
    if impl not in ("buffer", "concat"):
      raise ValueError(f"DenseBlock impl must be 'buffer' or 'concat', got {impl!r}")
    self.in_features = in_features
    self.growth_rate = growth_rate
    self.out_features = in_features + num_layers * growth_rate
    self.impl = impl
    self.layers = nnx.List([
        DenseLayer(in_features + i * growth_rate, growth_rate, bn_size=bn_size,
                   dropout=dropout, act=act, rngs=rngs) for i in range(num_layers)
    ])

  def __call__(self, x: jax.Array) -> jax.Array:
    if self.impl == "concat":
      for layer in self.layers:
        x = jnp.concatenate([x, layer(x)], axis=-1)
      return x
    b, h, w, c = x.shape
    pad = jnp.zeros((b, h, w, self.out_features - c), x.dtype)
    buf = jnp.concatenate([x, pad], axis=-1)
    for layer in self.layers:
      new = layer(jax.lax.slice_in_dim(buf, 0, c, axis=3))
      buf = jax.lax.dynamic_update_slice_in_dim(buf, new.astype(buf.dtype), c, axis=3)
      c += self.growth_rate
    return buf


class TransitionLayer(nnx.Module):
  """BN -> act -> 1x1 conv -> dropout -> 2x2 average pooling (modules `norm`, `conv`).

  `[B, H, W, C_in] -> [B, H // 2, W // 2, out_features]`.
  """

  def __init__(self, in_features: int, out_features: int, *, dropout: float = 0.0,
               act: str = "elu", rngs: nnx.Rngs):
    self.out_features = out_features
    self.act = act
    self.norm = L.batch_norm(in_features, rngs)
    self.conv = L.Conv1x1(in_features, out_features, rngs=rngs)
    self.dropout = L.Dropout(dropout, rngs=rngs)

  def __call__(self, x: jax.Array) -> jax.Array:
    x = self.dropout(self.conv(L.activation(self.act)(self.norm(x))))
    return L.avg_pool(x, 2, 2)


class DenseNet(nnx.Module):
  """The DenseNet-BC backbone (torchvision layout), optionally with a linear classifier.

  Input: images `[B, H, W, in_channels]` in [0, 1], normalised inside (ImageNet statistics for
  RGB). Output: the final features after `norm5` and the activation, `[B, H/32, W/32, C]`, or
  logits `[B, num_classes]` (global average pooling + `classifier`) when `num_classes` is set.
  With `return_taps=True` it also returns the output of every transition layer
  (`[B, H/8, W/8, .]`, `[B, H/16, W/16, .]`, `[B, H/32, W/32, .]` for four blocks), which
  LocNet fuses into its head.

  Args:
    block_layers: dense layers per block (121: 6-12-24-16).
    growth_rate: new channels per dense layer (32).
    init_features: width of the 7x7 stem convolution (64).
    bn_size: bottleneck width factor (4), `None` for plain dense layers.
    compression: transition layers keep this fraction of the channels (0.5).
    act: `"relu"` (torchvision, needed for exact ImageNet outputs) or `"elu"` (the paper).
    input_norm: `"dataset"` (ImageNet statistics, as pretrained weights expect) or `"image"`
      (`jtopo.models.layers.normalize_image`).
  """

  def __init__(self, block_layers: Sequence[int] = (6, 12, 24, 16), growth_rate: int = 32, *,
               init_features: int = 64, bn_size: int | None = 4, compression: float = 0.5,
               dropout: float = 0.0, act: str = "relu", in_channels: int = 3,
               num_classes: int | None = None, impl: str = "buffer", input_norm: str = "dataset",
               rngs: nnx.Rngs):
    self.act = act
    self.in_channels = in_channels
    self.input_norm = L.check_input_norm(input_norm)
    self.conv0 = L.conv(in_channels, init_features, 7, 2, rngs=rngs)
    self.norm0 = L.batch_norm(init_features, rngs)
    blocks, transitions = [], []
    c = init_features
    for i, n in enumerate(block_layers):
      block = DenseBlock(n, c, growth_rate, bn_size=bn_size, dropout=dropout, act=act,
                         impl=impl, rngs=rngs)
      blocks.append(block)
      c = block.out_features
      if i < len(block_layers) - 1:
        out = int(c * compression)
        transitions.append(TransitionLayer(c, out, act=act, rngs=rngs))
        c = out
    self.blocks = nnx.List(blocks)
    self.transitions = nnx.List(transitions)
    self.norm5 = L.batch_norm(c, rngs)
    self.out_features = c
    self.tap_features = tuple(t.out_features for t in transitions)
    self.classifier = (nnx.Linear(c, num_classes, bias_init=nnx.initializers.zeros, rngs=rngs)
                       if num_classes else nnx.data(None))

  def __call__(self, x: jax.Array, *, return_taps: bool = False):
    act = L.activation(self.act)
    x = L.normalize_image(x, self.input_norm)
    x = act(self.norm0(self.conv0(x)))
    x = L.max_pool(x, 3, 2, padding=1)
    taps = []
    for i, block in enumerate(self.blocks):
      x = block(x)
      if i < len(self.transitions):
        x = self.transitions[i](x)
        taps.append(x)
    x = act(self.norm5(x))
    if self.classifier is not None:
      x = self.classifier(jnp.mean(x, axis=(1, 2)))
    return (x, taps) if return_taps else x
