"""Small building blocks shared by every jtopo network.

All tensors are NHWC (`[B, H, W, C]`) and float32. Convolution kernels are stored HWIO
(`[kh, kw, C_in, C_out]`) like `nnx.Conv`, so the weight import in `pretrained.py` treats every
convolution the same way.
"""

from __future__ import annotations

import warnings
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
from flax import nnx

# torchvision's ImageNet statistics; the grey values are their channel means, so an ImageNet
# RGB filter summed over its input channels sees a comparably scaled grey image.
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
GRAY_MEAN = (0.449,)
GRAY_STD = (0.226,)
# Float images may overshoot [0, 1] by rounding (resizing, colour jitter) without a warning.
IMAGE_RANGE_TOL = 1e-3

# BatchNorm as in PyTorch (running = 0.9 running + 0.1 batch, eps 1e-5), so imported ImageNet
# statistics and freshly trained ones mean the same thing.
BN_MOMENTUM = 0.9
BN_EPSILON = 1e-5

conv_init = nnx.initializers.variance_scaling(2.0, "fan_out", "normal")  # He, as torchvision

ACTIVATIONS: dict[str, Callable[[jax.Array], jax.Array]] = {
    "elu": jax.nn.elu,
    "relu": jax.nn.relu,
}


def activation(name: str) -> Callable[[jax.Array], jax.Array]:
  """Returns the activation function called `name` (`"elu"` or `"relu"`)."""
  if name not in ACTIVATIONS:
    raise ValueError(f"unknown activation {name!r}; known: {sorted(ACTIVATIONS)}")
  return ACTIVATIONS[name]


def check_image_batch(x, name: str = "images") -> None:
  """Raises a ValueError naming `name` unless `x` is a batch of images `[B, H, W, C]`."""
  if getattr(x, "ndim", None) != 4:
    shape = tuple(getattr(x, "shape", ()))
    hint = " (one image: add a batch axis, e.g. img[None])" if len(shape) == 3 else ""
    raise ValueError(f"{name} must be a batch [B, H, W, C], got shape {shape}{hint}")


def image_range_warning(lo, hi) -> str | None:
  """The warning for float images whose values span `[lo, hi]`, or None inside [0, 1]."""
  lo, hi = float(lo), float(hi)
  if lo >= -IMAGE_RANGE_TOL and hi <= 1.0 + IMAGE_RANGE_TOL:
    return None
  hint = "; 0..255 values: pass uint8 images or divide by 255" if hi > 1.5 else ""
  return (f"float images are expected in [0, 1], got values in [{lo:.3g}, {hi:.3g}]{hint}")


def warn_image_range(lo, hi) -> None:
  """Warns (`UserWarning`) when float images lie outside [0, 1]; usable as a host callback."""
  message = image_range_warning(lo, hi)
  if message:
    warnings.warn(message, UserWarning, stacklevel=3)


def to_float_image(x: jax.Array) -> jax.Array:
  """uint8 images (0..255) -> float32 in [0, 1]; floating images unchanged.

  Raises:
    TypeError: another dtype (e.g. uint16 or int32 images), which has no agreed scale.
  """
  dtype = jnp.dtype(x.dtype)
  if dtype == jnp.uint8:
    return jnp.asarray(x, jnp.float32) / 255.0
  if not jnp.issubdtype(dtype, jnp.floating):
    raise TypeError(f"images must be uint8 (0..255) or floating point in [0, 1], got {dtype}")
  return x


INPUT_NORMS = ("dataset", "image")
"""`normalize_image` modes: fixed dataset statistics, or each image's own."""
# Floor of an image's per-channel std in `"image"` mode (in [0, 1] units): a flat image is
# centred, not amplified.
IMAGE_STD_FLOOR = 0.02


def check_input_norm(mode: str) -> str:
  """`mode` if it is one of `INPUT_NORMS`, else a `ValueError` that lists them."""
  if mode not in INPUT_NORMS:
    raise ValueError(f"input_norm must be one of {INPUT_NORMS}, got {mode!r}")
  return mode


def normalize_image(x: jax.Array, mode: str = "dataset") -> jax.Array:
  """Standardises images `[B, H, W, C]`.

  `mode="dataset"`: with ImageNet (C=3) or grey (C=1) statistics; other channel counts are
  centred at 0.5 with unit scale 0.25 (a generic, documented choice). `mode="image"`: each
  image by its own per-channel mean and std over the pixels (the std floored at
  `IMAGE_STD_FLOOR`), so a global change of brightness, contrast or colour cast
  (`x -> a x + b` per channel, `a > 0`, the std staying above the floor) leaves the output
  unchanged, as HOG's block normalisation does for gradients.

  Images are uint8 (0..255, converted to float32 in [0, 1]) or floating point in [0, 1].
  Called outside a trace (an eager `model(x)`), float values outside [0, 1] give a
  `UserWarning`; inside `jit` the values are unknown here, and `jtopo.inference`'s prediction
  functions check them at run time instead.

  Raises:
    ValueError: `x` is not `[B, H, W, C]` (e.g. one unbatched image), or an unknown `mode`.
    TypeError: a dtype other than uint8 or floating point.
  """
  check_image_batch(x)
  x = to_float_image(x)
  if not isinstance(x, jax.core.Tracer) and x.size:
    lo, hi = jnp.min(x), jnp.max(x)  # tracers too when a constant image is traced by jit
    if not isinstance(lo, jax.core.Tracer):
      warn_image_range(lo, hi)
  if check_input_norm(mode) == "image":
    mean = jnp.mean(x, axis=(1, 2), keepdims=True)
    var = jnp.mean(jnp.square(x - mean), axis=(1, 2), keepdims=True)
    return (x - mean) * jax.lax.rsqrt(jnp.maximum(var, IMAGE_STD_FLOOR ** 2))
  c = x.shape[-1]
  if c == 3:
    mean, std = IMAGENET_MEAN, IMAGENET_STD
  elif c == 1:
    mean, std = GRAY_MEAN, GRAY_STD
  else:
    mean, std = (0.5,) * c, (0.25,) * c
  return (x - jnp.asarray(mean, x.dtype)) / jnp.asarray(std, x.dtype)


def batch_norm(features: int, rngs: nnx.Rngs) -> nnx.BatchNorm:
  """`nnx.BatchNorm` over the channel axis with PyTorch's momentum and epsilon."""
  return nnx.BatchNorm(features, momentum=BN_MOMENTUM, epsilon=BN_EPSILON, rngs=rngs)


def maybe_norm(norm, x: jax.Array) -> jax.Array:
  """`norm(x)`, or `x` when `norm` is None (an optional normalisation layer)."""
  return x if norm is None else norm(x)


def conv(in_features: int, out_features: int, kernel: int, stride: int = 1, *,
         padding: int | None = None, use_bias: bool = False, rngs: nnx.Rngs) -> nnx.Conv:
  """A square convolution with PyTorch's symmetric padding (`kernel // 2` by default).

  Explicit padding (not 'SAME') keeps strided convolutions aligned with PyTorch's, which pads
  both sides equally; 'SAME' would pad one more pixel on the right for even inputs.
  """
  p = kernel // 2 if padding is None else padding
  return Conv(in_features, out_features, (kernel, kernel), (stride, stride),
              padding=((p, p), (p, p)), use_bias=use_bias, kernel_init=conv_init, rngs=rngs)


def patch_conv(x: jax.Array, kernel: jax.Array, strides: tuple[int, int],
               padding: tuple[tuple[int, int], tuple[int, int]]) -> jax.Array:
  """A 2-D convolution as one matrix product over stacked shifted views (im2col).

  The same sum as `lax.conv_general_dilated(x, kernel, strides, padding)` (NHWC, HWIO), in
  another order. XLA's CPU convolution is pathologically slow when the image is smaller than
  the kernel: a 3x3 512->512 convolution at 2x2 pixels took 383 ms forward and 743 ms for its
  input gradient (batch 16; this form: about 1 ms), which made ResNet-34 at 48x64 train 8x
  slower per FLOP than LocNet-121.
  """
  kh, kw, cin, cout = kernel.shape
  (sh, sw), ((pt, pb), (pl, pr)) = strides, padding
  xp = jnp.pad(x, ((0, 0), (pt, pb), (pl, pr), (0, 0)))
  ho = (xp.shape[1] - kh) // sh + 1
  wo = (xp.shape[2] - kw) // sw + 1
  views = [xp[:, i:i + sh * (ho - 1) + 1:sh, j:j + sw * (wo - 1) + 1:sw, :]
           for i in range(kh) for j in range(kw)]
  patches = jnp.concatenate(views, axis=-1)  # [B, Ho, Wo, kh*kw*C_in], (i, j, c) order
  return jnp.einsum("bhwk,kd->bhwd", patches, kernel.reshape(kh * kw * cin, cout))


class Conv(nnx.Conv):
  """`nnx.Conv` (same parameters and results) that takes `patch_conv` for tiny images.

  Used when the input or output is smaller than the kernel in height or width (e.g. the last
  stage of a ResNet or DenseNet at 48x64 input, 2x2 or 1x2 pixels); everywhere else XLA's
  convolution is faster and is kept.
  """

  def __call__(self, inputs: jax.Array, out_sharding=None) -> jax.Array:
    k = tuple(self.kernel_size)
    plain = (inputs.ndim == 4 and len(k) == 2 and self.feature_group_count == 1
             and self.input_dilation in (None, 1, (1, 1))
             and self.kernel_dilation in (None, 1, (1, 1))
             and isinstance(self.padding, (tuple, list)) and out_sharding is None
             and self.mask is None)
    if plain:
      strides = self.strides if isinstance(self.strides, (tuple, list)) else (
          (self.strides or 1,) * 2)
      pad = tuple(tuple(p) for p in self.padding)
      h, w = inputs.shape[1:3]
      ho = (h + pad[0][0] + pad[0][1] - k[0]) // strides[0] + 1
      wo = (w + pad[1][0] + pad[1][1] - k[1]) // strides[1] + 1
      if max(k) > 1 and min(h, w, ho, wo) < max(k):
        y = patch_conv(inputs, self.kernel[...], tuple(strides), pad)
        if self.bias is not None:
          y = y + self.bias[...]
        return y
    return super().__call__(inputs, out_sharding=out_sharding)


class Conv1x1(nnx.Module):
  """A 1x1 convolution computed as a matrix product: `[B, H, W, C_in] -> [B, H, W, C_out]`.

  The same math as `nnx.Conv(kernel_size=(1, 1))` (kernel stored as `[1, 1, C_in, C_out]`), but
  XLA's CPU backend runs it as one GEMM, which is faster there than `conv_general_dilated`.
  """

  def __init__(self, in_features: int, out_features: int, *, use_bias: bool = False,
               rngs: nnx.Rngs):
    self.in_features = in_features
    self.out_features = out_features
    self.kernel = nnx.Param(conv_init(rngs.params(), (1, 1, in_features, out_features)))
    self.bias = nnx.Param(jnp.zeros((out_features,))) if use_bias else nnx.data(None)

  def __call__(self, x: jax.Array) -> jax.Array:
    y = jnp.einsum("bhwc,cd->bhwd", x, self.kernel[0, 0])
    if self.bias is not None:
      y = y + self.bias[...]
    return y


def max_pool(x: jax.Array, window: int, stride: int, padding: int = 0) -> jax.Array:
  """Max pooling `[B, H, W, C]` with -inf padding (PyTorch's `MaxPool2d`, floor mode)."""
  pad = ((0, 0), (padding, padding), (padding, padding), (0, 0))
  return jax.lax.reduce_window(x, -jnp.inf, jax.lax.max, (1, window, window, 1),
                               (1, stride, stride, 1), pad)


def avg_pool(x: jax.Array, window: int, stride: int) -> jax.Array:
  """Average pooling without padding (PyTorch's `AvgPool2d(window, stride)`, floor mode)."""
  s = jax.lax.reduce_window(x, 0.0, jax.lax.add, (1, window, window, 1), (1, stride, stride, 1),
                            "VALID")
  return s / (window * window)


class Dropout(nnx.Dropout):
  """`nnx.Dropout` whose masks come from XLA's RngBitGenerator instead of threefry.

  Same interface, statistics and train/eval behaviour as `nnx.Dropout` (keep with probability
  `1 - rate`, scale by `1 / (1 - rate)`, identity in eval mode), and still a deterministic
  function of the NNX "dropout" stream: its threefry key is spent on 4 words that seed an "rbg"
  key. Why: threefry's bit generation is expanded into large fused loops, and on XLA's CPU
  backend it tripled the compile time of the VONet train step (150 s against 52 s measured on
  the loaded 2-core machine, 13 dropout sites). Masks differ from `nnx.Dropout`'s for the same
  seed; nothing else does.
  """

  def __call__(self, inputs, *, deterministic: bool | None = None, rngs=None):
    deterministic = self.deterministic if deterministic is None else deterministic
    if self.rate == 0.0 or deterministic:
      return inputs
    if self.rate == 1.0:
      return jnp.zeros_like(inputs)
    stream = self.rngs if rngs is None else rngs
    if isinstance(stream, nnx.Rngs):
      key = stream[self.rng_collection]()
    elif isinstance(stream, nnx.RngStream):
      key = stream()
    elif stream is None:
      raise ValueError("Dropout in training mode needs rngs (pass rngs= at construction)")
    else:
      key = stream
    seed = jax.random.bits(key, (4,), jnp.uint32)
    rbg = jax.random.wrap_key_data(seed, impl="rbg")
    keep = 1.0 - self.rate
    mask = jax.random.bernoulli(rbg, keep, inputs.shape)
    return jax.lax.select(mask, inputs / keep, jnp.zeros_like(inputs))


class MLP(nnx.Module):
  """Fully connected layers with activation and dropout: `[B, D] -> [B, widths[-1]]`.

  The last layer is linear (no activation, no dropout) when `final_linear`.
  """

  def __init__(self, in_features: int, widths: Sequence[int], *, act: str = "elu",
               dropout: float = 0.0, final_linear: bool = True, rngs: nnx.Rngs):
    dims = [in_features, *widths]
    self.layers = nnx.List(
        [nnx.Linear(a, b, rngs=rngs) for a, b in zip(dims[:-1], dims[1:])])
    self.dropout = Dropout(dropout, rngs=rngs)
    self.act = act
    self.final_linear = final_linear

  def __call__(self, x: jax.Array) -> jax.Array:
    n = len(self.layers)
    for i, layer in enumerate(self.layers):
      x = layer(x)
      if i < n - 1 or not self.final_linear:
        x = self.dropout(activation(self.act)(x))
    return x
