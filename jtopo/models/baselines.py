"""The learned baselines of the paper's tables (Section 4).

* `DeepVO` after Mohanty et al. 2016: a Siamese AlexNet whose two conv5 maps are concatenated
  and regressed by fully connected layers with one output (trained with the plain L2 loss, equal
  weights; the loss lives in `jtopo.train`).
* `CnnBspp` after Melekhov et al. 2017: a Siamese AlexNet with a spatial pyramid pooling layer
  on each stream, concatenated, then a translation and a rotation head (beta-weighted loss).
* `DepthVONet` after Nicolai et al. 2016: odometry from two depth images stacked as channels
  (early fusion), a small CNN and fully connected layers.
* `ResNet` 34/50/101/152 (He et al. 2016, torchvision layout) for the place comparison.

The VO baselines output `[B, 4] = [dx, dy, sin dθ, cos dθ]` like VONet, so one training loop and
one metric serve them all. The original papers regress other rotation parameterisations
(Mohanty: dθ; Melekhov: a quaternion); for planar routes [sin, cos] carries the same
information.
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
from flax import nnx

from jtopo.models import layers as L
from jtopo.models.spp import SpatialPyramidPooling

# torchvision's AlexNet feature extractor: (out channels, kernel, stride, padding, pool after).
ALEXNET_FEATURES = ((64, 11, 4, 2, True), (192, 5, 1, 2, True), (384, 3, 1, 1, False),
                    (256, 3, 1, 1, False), (256, 3, 1, 1, True))
ALEXNET_MIN_SIZE = 63  # the smallest side that leaves a 1x1 map after conv5's pooling


class AlexNetStream(nnx.Module):
  """AlexNet's five convolutions with ReLU and 3x3/2 max pooling (torchvision layout).

  `[B, H, W, C] -> [B, h, w, 256]` with `h ~ H / 32`; `H, W >= 63`. Input already normalised.
  """

  def __init__(self, in_channels: int = 3, *, widths: Sequence[int] | None = None,
               rngs: nnx.Rngs):
    spec = ALEXNET_FEATURES
    if widths is not None:
      spec = tuple((w,) + s[1:] for w, s in zip(widths, spec))
    convs, pools, c = [], [], in_channels
    for out, k, s, p, pool in spec:
      convs.append(L.conv(c, out, k, s, padding=p, use_bias=True, rngs=rngs))
      pools.append(pool)
      c = out
    self.convs = nnx.List(convs)
    self.pools = tuple(pools)
    self.out_features = c

  def __call__(self, x: jax.Array) -> jax.Array:
    if min(x.shape[1:3]) < ALEXNET_MIN_SIZE:
      raise ValueError(f"AlexNet streams need images of at least {ALEXNET_MIN_SIZE} px a side, "
                       f"got {x.shape[1:3]}")
    for conv, pool in zip(self.convs, self.pools):
      x = jax.nn.relu(conv(x))
      if pool:
        x = L.max_pool(x, 3, 2)
    return x


def _check_pair(a, b, name, images: bool = True):
  if images:
    L.check_image_batch(a, f"{name}'s img_prev")
    L.check_image_batch(b, f"{name}'s img_cur")
  if a.shape != b.shape:
    raise ValueError(f"{name} needs two inputs of one shape, got {a.shape} and {b.shape}")


class DeepVO(nnx.Module):
  """DeepVO (Mohanty et al.): Siamese AlexNet, concatenated conv5 maps, fully connected layers.

  `DeepVO(img_prev, img_cur) -> [B, 4]`; images `[B, H, W, in_channels]` in [0, 1], sides >= 63.
  The concatenated maps are adaptively average-pooled to `pool_size x pool_size` (6, AlexNet's
  own conv5 size at 227 px), so any resolution works. Mohanty et al. used 4096-wide layers;
  `hidden` defaults narrower for CPU training. `fc_norm`: BatchNorm on the pooled vector before
  the first fully connected layer (as `VONet`'s). `input_norm`: `"dataset"` or `"image"`
  (`jtopo.models.layers.normalize_image`).
  """

  def __init__(self, in_channels: int = 3, *, hidden: Sequence[int] = (1024, 128),
               pool_size: int = 6, widths: Sequence[int] | None = None, dropout: float = 0.5,
               fc_norm: bool = False, input_norm: str = "dataset", rngs: nnx.Rngs):
    self.input_norm = L.check_input_norm(input_norm)
    self.stream = AlexNetStream(in_channels, widths=widths, rngs=rngs)
    self.pool = SpatialPyramidPooling((pool_size,), mode="avg")
    d = self.pool.output_features(2 * self.stream.out_features)
    self.fc_norm = L.batch_norm(d, rngs) if fc_norm else None
    self.fc = L.MLP(d, (*hidden, 4), act="relu", dropout=dropout, rngs=rngs)

  def __call__(self, img_prev: jax.Array, img_cur: jax.Array) -> jax.Array:
    _check_pair(img_prev, img_cur, "DeepVO")
    b = img_prev.shape[0]
    x = L.normalize_image(jnp.concatenate([img_prev, img_cur], axis=0), self.input_norm)
    f = self.stream(x)
    v = self.pool(jnp.concatenate([f[:b], f[b:]], axis=-1))
    return self.fc(L.maybe_norm(self.fc_norm, v))


class CnnBspp(nnx.Module):
  """cnnBspp (Melekhov et al.): Siamese AlexNet + SPP per stream, translation and rotation heads.

  `CnnBspp(img_prev, img_cur) -> [B, 4] = [dx, dy, sin, cos]`; images in [0, 1], sides >= 63.
  `fc_norm`: BatchNorm on the SPP vector before the first fully connected layer (as `VONet`'s).
  `input_norm`: `"dataset"` or `"image"` (`jtopo.models.layers.normalize_image`).
  """

  def __init__(self, in_channels: int = 3, *, spp_levels: Sequence[int] = (1, 2, 4),
               hidden: int = 1024, head_hidden: int = 128, widths: Sequence[int] | None = None,
               dropout: float = 0.5, fc_norm: bool = False, input_norm: str = "dataset",
               rngs: nnx.Rngs):
    self.input_norm = L.check_input_norm(input_norm)
    self.stream = AlexNetStream(in_channels, widths=widths, rngs=rngs)
    self.spp = SpatialPyramidPooling(spp_levels)
    d = 2 * self.spp.output_features(self.stream.out_features)
    self.fc_norm = L.batch_norm(d, rngs) if fc_norm else None
    self.fc = L.MLP(d, (hidden,), act="relu", dropout=dropout, final_linear=False, rngs=rngs)
    self.translation_head = L.MLP(hidden, (head_hidden, 2), act="relu", dropout=dropout,
                                  rngs=rngs)
    self.rotation_head = L.MLP(hidden, (head_hidden, 2), act="relu", dropout=dropout, rngs=rngs)

  def __call__(self, img_prev: jax.Array, img_cur: jax.Array) -> jax.Array:
    _check_pair(img_prev, img_cur, "CnnBspp")
    b = img_prev.shape[0]
    x = L.normalize_image(jnp.concatenate([img_prev, img_cur], axis=0), self.input_norm)
    v = self.spp(self.stream(x))
    h = self.fc(L.maybe_norm(self.fc_norm, jnp.concatenate([v[:b], v[b:]], axis=-1)))
    return jnp.concatenate([self.translation_head(h), self.rotation_head(h)], axis=-1)


class DepthVONet(nnx.Module):
  """Depth-image odometry after Nicolai et al.: both depth images stacked, a CNN, FC layers.

  `DepthVONet(depth_prev, depth_cur) -> [B, 4]`. Depths are float32 `[B, H, W, 1]` (or
  `[B, H, W]`) in metres, 0 where invalid; they are scaled by `1 / max_depth_m` and clipped to
  [0, 1] inside. Any `H, W >= 8` (SPP head). `fc_norm`: BatchNorm on the SPP vector before
  the first fully connected layer (as `VONet`'s).
  """

  def __init__(self, *, widths: Sequence[int] = (32, 64, 128), spp_levels=(1, 2, 4),
               hidden: int = 256, max_depth_m: float = 10.0, dropout: float = 0.3,
               fc_norm: bool = False, rngs: nnx.Rngs):
    self.max_depth_m = float(max_depth_m)
    convs, c = [], 2
    for i, w in enumerate(widths):
      convs.append(L.conv(c, w, 5 if i == 0 else 3, use_bias=True, rngs=rngs))
      c = w
    self.convs = nnx.List(convs)
    self.spp = SpatialPyramidPooling(spp_levels)
    d = self.spp.output_features(c)
    self.fc_norm = L.batch_norm(d, rngs) if fc_norm else None
    self.fc = L.MLP(d, (hidden, 4), act="relu", dropout=dropout, rngs=rngs)

  def __call__(self, depth_prev: jax.Array, depth_cur: jax.Array) -> jax.Array:
    _check_pair(depth_prev, depth_cur, "DepthVONet", images=False)
    if depth_prev.ndim == 3:
      depth_prev, depth_cur = depth_prev[..., None], depth_cur[..., None]
    x = jnp.concatenate([depth_prev, depth_cur], axis=-1)
    x = jnp.clip(x / self.max_depth_m, 0.0, 1.0)
    for conv in self.convs:
      x = L.max_pool(jax.nn.relu(conv(x)), 2, 2)
    return self.fc(L.maybe_norm(self.fc_norm, self.spp(x)))


# --- ResNet (torchvision layout: conv1, bn1, layer1..4, downsample.0/1, fc) -------------------

RESNET_CONFIGS = {
    18: ("basic", (2, 2, 2, 2)),
    34: ("basic", (3, 4, 6, 3)),
    50: ("bottleneck", (3, 4, 6, 3)),
    101: ("bottleneck", (3, 4, 23, 3)),
    152: ("bottleneck", (3, 8, 36, 3)),
}


class BasicBlock(nnx.Module):
  """ResNet-18/34 block: two 3x3 convs with BN, identity or 1x1 projection shortcut."""
  expansion = 1

  def __init__(self, in_features: int, width: int, stride: int = 1, *, rngs: nnx.Rngs):
    out = width * self.expansion
    self.conv1 = L.conv(in_features, width, 3, stride, rngs=rngs)
    self.bn1 = L.batch_norm(width, rngs)
    self.conv2 = L.conv(width, width, 3, rngs=rngs)
    self.bn2 = L.batch_norm(width, rngs)
    self.downsample = _shortcut(in_features, out, stride, rngs)

  def __call__(self, x: jax.Array) -> jax.Array:
    y = jax.nn.relu(self.bn1(self.conv1(x)))
    y = self.bn2(self.conv2(y))
    return jax.nn.relu(y + _apply_shortcut(self.downsample, x))


class Bottleneck(nnx.Module):
  """ResNet-50+ block: 1x1 -> 3x3 (stride here, torchvision's v1.5) -> 1x1 (x4), BN each."""
  expansion = 4

  def __init__(self, in_features: int, width: int, stride: int = 1, *, rngs: nnx.Rngs):
    out = width * self.expansion
    self.conv1 = L.Conv1x1(in_features, width, rngs=rngs)
    self.bn1 = L.batch_norm(width, rngs)
    self.conv2 = L.conv(width, width, 3, stride, rngs=rngs)
    self.bn2 = L.batch_norm(width, rngs)
    self.conv3 = L.Conv1x1(width, out, rngs=rngs)
    self.bn3 = L.batch_norm(out, rngs)
    self.downsample = _shortcut(in_features, out, stride, rngs)

  def __call__(self, x: jax.Array) -> jax.Array:
    y = jax.nn.relu(self.bn1(self.conv1(x)))
    y = jax.nn.relu(self.bn2(self.conv2(y)))
    y = self.bn3(self.conv3(y))
    return jax.nn.relu(y + _apply_shortcut(self.downsample, x))


def _shortcut(in_features, out, stride, rngs):
  if stride == 1 and in_features == out:
    return nnx.data(None)
  return nnx.List([L.conv(in_features, out, 1, stride, padding=0, rngs=rngs),
                   L.batch_norm(out, rngs)])


def _apply_shortcut(downsample, x):
  if downsample is None:
    return x
  return downsample[1](downsample[0](x))


class ResNet(nnx.Module):
  """ResNet classifier: `ResNet(img) -> logits [B, num_classes]`.

  Images `[B, H, W, in_channels]` in [0, 1] (ImageNet-normalised inside), any `H, W >= 32`.
  With `num_classes=1000` the parameter counts are torchvision's: 21.8M (34), 25.6M (50),
  44.5M (101), 60.2M (152).

  Args:
    num_classes: number of places (or 1000 for ImageNet).
    depth: 18, 34, 50, 101 or 152.
    widths: stage widths (64, 128, 256, 512); smaller for tests.
    input_norm: `"dataset"` or `"image"` (`jtopo.models.layers.normalize_image`).
  """

  def __init__(self, num_classes: int, depth: int = 34, *, in_channels: int = 3,
               widths: Sequence[int] = (64, 128, 256, 512), stage_blocks=None,
               input_norm: str = "dataset", rngs: nnx.Rngs):
    self.input_norm = L.check_input_norm(input_norm)
    if depth not in RESNET_CONFIGS:
      raise ValueError(f"ResNet depth must be one of {sorted(RESNET_CONFIGS)}, got {depth}")
    kind, std_blocks = RESNET_CONFIGS[depth]
    block_cls = BasicBlock if kind == "basic" else Bottleneck
    stem = widths[0]
    self.conv1 = L.conv(in_channels, stem, 7, 2, rngs=rngs)
    self.bn1 = L.batch_norm(stem, rngs)
    c = stem
    for i, (width, n) in enumerate(zip(widths, stage_blocks or std_blocks)):
      blocks = []
      for j in range(n):
        blocks.append(block_cls(c, width, 2 if (j == 0 and i > 0) else 1, rngs=rngs))
        c = width * block_cls.expansion
      setattr(self, f"layer{i + 1}", nnx.List(blocks))
    self.num_stages = len(widths)
    self.out_features = c
    self.fc = nnx.Linear(c, num_classes, rngs=rngs)

  def __call__(self, img: jax.Array) -> jax.Array:
    x = jax.nn.relu(self.bn1(self.conv1(L.normalize_image(img, self.input_norm))))
    x = L.max_pool(x, 3, 2, padding=1)
    for i in range(self.num_stages):
      for block in getattr(self, f"layer{i + 1}"):
        x = block(x)
    return self.fc(jnp.mean(x, axis=(1, 2)))
