"""VONet: the paper's Siamese DenseNet for visual odometry (Section 3.1).

Each image of a pair (I_{t-1}, I_t) goes through the same stream: a 7x7 and a 5x5 convolution,
then three dense blocks with transition layers between them. The two streams' feature maps are
concatenated along the channels, passed through one more dense block and a spatial pyramid
pooling layer (so any input resolution gives the same vector), then fully connected layers that
split into a translation head (dx, dy) and a rotation head (sin dθ, cos dθ).

With `correlation=(ry, rx)` (a jtopo option, off in the paper's network) the two frames' stem
features, at a quarter of the input resolution, are also compared pixel by pixel over every
shift of up to `ry` rows and `rx` columns (a cost volume, as FlowNetC's correlation layer). A
turn moves the whole image sideways, by `fx * tan(dθ)` pixels; the cost volume shows that shift
where the Siamese streams have already pooled it below a pixel. Two small convolutions bring it
to the streams' resolution and it joins their concatenation.

Where the camera has depth (the paper's RGB-D Seq-1), `VONet(with_depth=True)` (registered as
`vonet_rgbd`) reads each frame's depth image as a fourth channel of the same stream.
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
from flax import nnx

from jtopo.models import layers as L
from jtopo.models.densenet import DenseBlock, TransitionLayer
from jtopo.models.spp import SpatialPyramidPooling


class VONetStream(nnx.Module):
  """One stream of VONet: `[B, H, W, C] -> [B, H/16, W/16, out_features]`.

  7x7 conv (stride 2) -> BN -> act -> 5x5 conv (stride 2) -> dense block -> transition ->
  dense block -> transition -> dense block. Input is already normalised.
  """

  def __init__(self, in_channels: int, *, stem_features: Sequence[int] = (32, 64),
               block_layers: Sequence[int] = (4, 4, 4), growth_rate: int = 16,
               bn_size: int | None = None, compression: float = 0.5, dropout: float = 0.0,
               act: str = "elu", impl: str = "buffer", rngs: nnx.Rngs):
    if len(stem_features) != 2:
      raise ValueError(f"stem_features holds the widths of the 7x7 and 5x5 convs, got "
                       f"{stem_features}")
    self.act = act
    self.conv7 = L.conv(in_channels, stem_features[0], 7, 2, rngs=rngs)
    self.norm7 = L.batch_norm(stem_features[0], rngs)
    self.conv5 = L.conv(stem_features[0], stem_features[1], 5, 2, rngs=rngs)
    blocks, transitions = [], []
    c = stem_features[1]
    for i, n in enumerate(block_layers):
      block = DenseBlock(n, c, growth_rate, bn_size=bn_size, dropout=dropout, act=act,
                         impl=impl, rngs=rngs)
      blocks.append(block)
      c = block.out_features
      if i < len(block_layers) - 1:
        out = max(1, int(c * compression))
        transitions.append(TransitionLayer(c, out, dropout=dropout, act=act, rngs=rngs))
        c = out
    self.blocks = nnx.List(blocks)
    self.transitions = nnx.List(transitions)
    self.out_features = c

  def __call__(self, x: jax.Array) -> jax.Array:
    return self.body(self.stem(x))

  def stem(self, x: jax.Array) -> jax.Array:
    """The two stem convolutions: `[B, H, W, C] -> [B, H/4, W/4, stem_features[1]]`."""
    x = self.conv7(x)
    return self.conv5(L.activation(self.act)(self.norm7(x)))

  def body(self, x: jax.Array) -> jax.Array:
    """The dense blocks and transitions after the stem: `/4 -> /16`."""
    for i, block in enumerate(self.blocks):
      x = block(x)
      if i < len(self.transitions):
        x = self.transitions[i](x)
    return x


def cost_volume(a: jax.Array, b: jax.Array, radius: Sequence[int]) -> jax.Array:
  """The correlation of two feature maps over shifts: `[B, H, W, (2ry+1)(2rx+1)]`.

  Channel `(dy + ry) * (2rx + 1) + (dx + rx)` at pixel (y, x) holds the cosine similarity of
  `a[y, x]` and `b[y + dy, x + dx]` (0 where the shifted pixel lies outside `b`).
  """
  ry, rx = (int(r) for r in radius)
  if ry < 0 or rx < 0:
    raise ValueError(f"the correlation's radius must be >= 0 rows and columns, got {radius}")
  eps = 1e-6
  a = a * jax.lax.rsqrt(jnp.sum(a * a, axis=-1, keepdims=True) + eps)
  b = b * jax.lax.rsqrt(jnp.sum(b * b, axis=-1, keepdims=True) + eps)
  h, w = a.shape[1:3]
  bp = jnp.pad(b, ((0, 0), (ry, ry), (rx, rx), (0, 0)))
  shifts = [jnp.sum(a * bp[:, dy:dy + h, dx:dx + w], axis=-1)
            for dy in range(2 * ry + 1) for dx in range(2 * rx + 1)]
  return jnp.stack(shifts, axis=-1)


class CorrelationBranch(nnx.Module):
  """The cost volume of two stem feature maps, brought to the streams' resolution.

  `cost_volume` -> (3x3 conv -> BN -> act -> 2x2 average pooling) per stream transition, so
  that its output lines up with the streams' `/16` maps whatever the input size.
  """

  def __init__(self, radius: Sequence[int], features: int, downsamplings: int, *,
               act: str = "elu", rngs: nnx.Rngs):
    if len(radius) != 2:
      raise ValueError(f"correlation holds the radius in rows and columns, got {radius}")
    self.radius = tuple(int(r) for r in radius)
    self.act = act
    c = (2 * self.radius[0] + 1) * (2 * self.radius[1] + 1)
    convs, norms = [], []
    for _ in range(downsamplings):
      convs.append(L.conv(c, features, 3, rngs=rngs))
      norms.append(L.batch_norm(features, rngs))
      c = features
    self.convs = nnx.List(convs)
    self.norms = nnx.List(norms)
    self.out_features = c

  def __call__(self, a: jax.Array, b: jax.Array) -> jax.Array:
    x = cost_volume(a, b, self.radius)
    for conv, norm in zip(self.convs, self.norms):
      x = L.avg_pool(L.activation(self.act)(norm(conv(x))), 2, 2)
    return x


class VONet(nnx.Module):
  """Siamese DenseNet regressing the relative pose between two frames.

  `VONet(img_prev, img_cur) -> [B, 4] = [dx, dy, sin dθ, cos dθ]` (the Euler6 target of
  `jtopo.geometry.euler6_encode`; the rotation head is not normalised, decode with atan2).
  Images are float32 `[B, H, W, in_channels]` in [0, 1], normalised inside; any `H, W` that
  survive the /16 downsampling (>= 16 px) work.

  Weight sharing is by construction: there is one `stream` module. Both images go through it
  in one call, stacked along the batch axis (`[2B, H, W, C]`): one convolution per layer
  instead of two, and in training mode BatchNorm's batch statistics cover both images.

  With `with_depth=True`, `VONet(img_prev, img_cur, depth_prev, depth_cur)` also takes the two
  frames' depth images `[B, H, W, 1]` (or `[B, H, W]`) in metres along the optical axis, 0
  where there is none. Each is scaled to `clip(d / max_depth_m, 0, 1)`, centred (0.5) and
  scaled (0.25) as a generic image channel, and joins its image as one more input channel of
  the shared stream (early fusion): the stream sees the depth of the very pixels whose motion
  it compares, which is what gives the translation its metric scale.

  Args:
    in_channels: 3 (RGB) or 1 (grey).
    stem_features: widths of the 7x7 and 5x5 convolutions.
    block_layers: dense layers of the three stream blocks.
    fusion_layers: dense layers of the block after the concatenation.
    growth_rate: channels added per dense layer.
    bn_size: `None` for the paper's plain dense layers, or a bottleneck factor.
    spp_levels: pyramid levels of the SPP layer.
    hidden: width of the shared fully connected layer; `head_hidden` of each head's hidden one.
    dropout: rate in dense, transition and fully connected layers.
    fc_norm: BatchNorm on the SPP vector before the first fully connected layer (a jtopo
      option, off by default). The SPP vector is max-pooled ELU output, so all its ~2,600
      features have a positive mean; Adam then moves every weight of a hidden unit the same
      way, shifting its pre-activation by about `lr * fan_in * mean` per step (1.7 at 1e-3),
      and many units end in the ELU's flat negative range for every input. The BatchNorm
      centres the features and keeps the units alive, at the price of batch-statistics noise
      at small batches.
    input_norm: how the input images are standardised (`jtopo.models.layers.normalize_image`):
      `"dataset"` (ImageNet statistics, the default) or `"image"` (each image by its own
      per-channel mean and std: invariant to a global change of brightness and colour cast).
      The depth channel is scaled by `max_depth_m` whatever the mode: its scale is the cue.
    correlation: `None` (the paper's network), or the radius `(rows, columns)` of the cost
      volume of the two frames' stem features (a jtopo option, e.g. `(2, 6)`).
    correlation_features: the width of the cost volume's convolutions.
    with_depth: read a depth image beside each image (`vonet_rgbd` sets it).
    max_depth_m: the depth that the depth channel's scale saturates at.
  """

  def __init__(self, in_channels: int = 3, *, stem_features: Sequence[int] = (32, 64),
               block_layers: Sequence[int] = (4, 4, 4), fusion_layers: int = 4,
               growth_rate: int = 16, bn_size: int | None = None, compression: float = 0.5,
               spp_levels: Sequence[int] = (1, 2, 4), hidden: int = 256, head_hidden: int = 128,
               dropout: float = 0.2, act: str = "elu", impl: str = "buffer",
               fc_norm: bool = False, input_norm: str = "dataset",
               correlation: Sequence[int] | None = None, correlation_features: int = 32,
               with_depth: bool = False, max_depth_m: float = 10.0, rngs: nnx.Rngs):
    self.act = act
    self.input_norm = L.check_input_norm(input_norm)
    self.with_depth = bool(with_depth)
    self.max_depth_m = float(max_depth_m)
    self.stream = VONetStream(in_channels + int(self.with_depth), stem_features=stem_features,
                              block_layers=block_layers, growth_rate=growth_rate,
                              bn_size=bn_size, compression=compression, dropout=dropout, act=act,
                              impl=impl, rngs=rngs)
    c = 2 * self.stream.out_features
    self.correlation = None if correlation is None else CorrelationBranch(
        correlation, correlation_features, len(self.stream.transitions), act=act, rngs=rngs)
    if self.correlation is not None:
      c += self.correlation.out_features
    self.fusion = DenseBlock(fusion_layers, c, growth_rate, bn_size=bn_size, dropout=dropout,
                             act=act, impl=impl, rngs=rngs)
    c = self.fusion.out_features
    self.norm = L.batch_norm(c, rngs)
    self.spp = SpatialPyramidPooling(spp_levels)
    d = self.spp.output_features(c)
    self.fc_norm = L.batch_norm(d, rngs) if fc_norm else None
    self.fc = L.MLP(d, (hidden,), act=act, dropout=dropout, final_linear=False, rngs=rngs)
    self.translation_head = L.MLP(hidden, (head_hidden, 2), act=act, dropout=dropout,
                                  rngs=rngs)
    self.rotation_head = L.MLP(hidden, (head_hidden, 2), act=act, dropout=dropout, rngs=rngs)

  def features(self, img_prev: jax.Array, img_cur: jax.Array,
               depth_prev: jax.Array | None = None,
               depth_cur: jax.Array | None = None) -> jax.Array:
    """The SPP vector of a pair, `[B, spp.output_features(C)]`."""
    b = img_prev.shape[0]
    x = L.normalize_image(jnp.concatenate([img_prev, img_cur], axis=0), self.input_norm)
    if self.with_depth:
      d = jnp.concatenate([_depth_channel(depth_prev), _depth_channel(depth_cur)], axis=0)
      d = jnp.clip(d.astype(x.dtype) / self.max_depth_m, 0.0, 1.0)
      x = jnp.concatenate([x, (d - 0.5) / 0.25], axis=-1)
    s = self.stream.stem(x)
    f = self.stream.body(s)
    parts = [f[:b], f[b:]]  # I_{t-1}'s channels first: order matters
    if self.correlation is not None:
      parts.append(self.correlation(s[:b], s[b:]))
    f = jnp.concatenate(parts, axis=-1)
    f = L.activation(self.act)(self.norm(self.fusion(f)))
    return self.spp(f)

  def __call__(self, img_prev: jax.Array, img_cur: jax.Array,
               depth_prev: jax.Array | None = None,
               depth_cur: jax.Array | None = None) -> jax.Array:
    L.check_image_batch(img_prev, "VONet's img_prev")
    L.check_image_batch(img_cur, "VONet's img_cur")
    if img_prev.shape != img_cur.shape:
      raise ValueError(f"VONet needs two images of one shape, got {img_prev.shape} and "
                       f"{img_cur.shape}")
    depths = (depth_prev, depth_cur)
    if self.with_depth:
      for name, d in zip(("depth_prev", "depth_cur"), depths):
        if d is None:
          raise ValueError(f"VONet with depth needs {name} beside the images")
        if tuple(_depth_channel(d).shape) != img_prev.shape[:3] + (1,):
          raise ValueError(f"VONet's {name} must be [B, H, W, 1] (or [B, H, W]) of the images' "
                           f"{tuple(img_prev.shape[:3])}, got shape {tuple(d.shape)}")
    elif any(d is not None for d in depths):
      raise ValueError("this VONet reads images only; build it with_depth=True (vonet_rgbd) "
                       "for depth")
    h = self.fc(L.maybe_norm(self.fc_norm, self.features(img_prev, img_cur, *depths)))
    return jnp.concatenate([self.translation_head(h), self.rotation_head(h)], axis=-1)


def _depth_channel(d: jax.Array) -> jax.Array:
  """A depth batch `[B, H, W]` or `[B, H, W, 1]` as `[B, H, W, 1]`."""
  d = jnp.asarray(d)
  return d[..., None] if d.ndim == 3 else d
