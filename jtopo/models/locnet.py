"""LocNet: the paper's DenseNet place classifier (Section 3.2).

A DenseNet-121/169/201 (standard blocks, growth 32) with ELU instead of ReLU, extra connections
that bring earlier blocks' features to the head, and an extra fully connected layer before the
softmax over the route's places (its key-frames, `jtopo.data` node ids).

The extra connections here: the outputs of the three transition layers (after blocks 1-3) and
the final features are each global-average-pooled and concatenated, so the classifier sees
low-level texture and layout cues beside the deep features. With the extra 1024-wide layer this
puts the parameter counts (for 100 places) at 9.0M / 15.3M / 21.5M, near the paper's 9M / 15M /
20M. The backbone keeps torchvision's layout, so ImageNet DenseNet weights import into it
(`jtopo.models.load_torch_weights(model, path)` fills `model.backbone`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from jtopo.models import layers as L
from jtopo.models.densenet import DENSENET_CONFIGS, DenseNet


class LocNet(nnx.Module):
  """`LocNet(img) -> logits [B, num_places]` for images `[B, H, W, in_channels]` in [0, 1].

  Softmax of the logits is the place distribution the topometric fusion thresholds with delta.
  Any `H, W >= 32` work (global pooling).

  Args:
    num_places: number of key-frames (classes).
    depth: 121, 169 or 201.
    hidden: width of the extra fully connected layer.
    fuse: concatenate pooled earlier-block features before the head (the paper's extra
      connections); `False` gives a plain DenseNet head plus the extra layer.
    dropout: rate in the dense layers (`dense_dropout`) and before the classifier (`dropout`).
    input_norm: `"dataset"` (ImageNet statistics) or `"image"` (each image's own; a global
      change of light leaves the input unchanged), `jtopo.models.layers.normalize_image`.
  """

  def __init__(self, num_places: int, depth: int = 121, *, in_channels: int = 3,
               hidden: int = 1024, fuse: bool = True, dropout: float = 0.2,
               dense_dropout: float = 0.0, act: str = "elu", growth_rate: int | None = None,
               block_layers=None, init_features: int | None = None, impl: str = "buffer",
               input_norm: str = "dataset", rngs: nnx.Rngs):
    if depth not in DENSENET_CONFIGS and block_layers is None:
      raise ValueError(f"LocNet depth must be one of {sorted(DENSENET_CONFIGS)}, got {depth}")
    std_blocks, std_growth, std_init = DENSENET_CONFIGS.get(depth, (None, 32, 64))
    self.num_places = num_places
    self.fuse = fuse
    self.act = act
    self.backbone = DenseNet(block_layers or std_blocks, growth_rate or std_growth,
                             init_features=init_features or std_init, bn_size=4,
                             dropout=dense_dropout, act=act, in_channels=in_channels,
                             impl=impl, input_norm=input_norm, rngs=rngs)
    width = self.backbone.out_features
    if fuse:
      width += sum(self.backbone.tap_features)
    self.fc = nnx.Linear(width, hidden, rngs=rngs)
    self.dropout = L.Dropout(dropout, rngs=rngs)
    self.classifier = nnx.Linear(hidden, num_places, rngs=rngs)

  def __call__(self, img: jax.Array) -> jax.Array:
    x, taps = self.backbone(img, return_taps=True)
    pooled = [jnp.mean(x, axis=(1, 2))]
    if self.fuse:
      pooled += [jnp.mean(t, axis=(1, 2)) for t in taps]
    h = L.activation(self.act)(self.fc(jnp.concatenate(pooled, axis=-1)))
    return self.classifier(self.dropout(h))
