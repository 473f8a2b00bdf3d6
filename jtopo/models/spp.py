"""Spatial pyramid pooling (He et al. 2014), the layer that lets VONet take any resolution.

VONet (Section 3.1) ends its convolutional part with SPP: the feature map is max-pooled over an
`n x n` grid for every pyramid level `n`, and the results are concatenated into one vector whose
length depends only on the channels and the levels, never on the input size.
"""

from __future__ import annotations

import math
from typing import Sequence

import jax
import jax.numpy as jnp
from flax import nnx


def _bins(size: int, n: int) -> list[tuple[int, int]]:
  # Adaptive-pooling bin edges (as PyTorch's AdaptiveMaxPool2d): bins cover the axis, overlap
  # where size % n != 0, and repeat cells when size < n.
  return [(math.floor(i * size / n), math.ceil((i + 1) * size / n)) for i in range(n)]


def adaptive_pool(x: jax.Array, out_size: tuple[int, int], mode: str = "max") -> jax.Array:
  """Adaptive max or average pooling `[B, H, W, C] -> [B, out_h, out_w, C]`.

  Same bins as PyTorch's `AdaptiveMaxPool2d` / `AdaptiveAvgPool2d`; shapes are static, so the
  bins are Python slices (a reshape when the size divides evenly).
  """
  reduce = {"max": jnp.max, "avg": jnp.mean}[mode]

  def pool_axis(x, axis, n):
    size = x.shape[axis]
    if size % n == 0:
      shape = x.shape[:axis] + (n, size // n) + x.shape[axis + 1:]
      return reduce(x.reshape(shape), axis=axis + 1)
    parts = [reduce(jax.lax.slice_in_dim(x, a, b, axis=axis), axis=axis, keepdims=True)
             for a, b in _bins(size, n)]
    return jnp.concatenate(parts, axis=axis)

  # Pooling rows, then columns, equals pooling each 2-D bin: a bin is a row bin x a column bin,
  # and max / mean over a rectangle separate that way.
  x = pool_axis(x, 1, out_size[0])
  return pool_axis(x, 2, out_size[1])


class SpatialPyramidPooling(nnx.Module):
  """`[B, H, W, C] -> [B, C * sum(n * n for n in levels)]` for any `H, W >= 1`.

  Level `n` pools an `n x n` grid (adaptive bins); the vector holds level after level, each
  flattened row-major as `[n, n, C]`.

  Args:
    levels: grid sizes of the pyramid, e.g. `(1, 2, 4)`.
    mode: `"max"` (SPP as in He et al. and the paper) or `"avg"`.
  """

  def __init__(self, levels: Sequence[int] = (1, 2, 4), mode: str = "max"):
    if not levels or any(int(n) < 1 for n in levels):
      raise ValueError(f"pyramid levels must be positive integers, got {levels}")
    if mode not in ("max", "avg"):
      raise ValueError(f"SPP mode must be 'max' or 'avg', got {mode!r}")
    self.levels = tuple(int(n) for n in levels)
    self.mode = mode

  def output_features(self, channels: int) -> int:
    """Length of the pooled vector for a `channels`-deep feature map."""
    return channels * sum(n * n for n in self.levels)

  def __call__(self, x: jax.Array) -> jax.Array:
    b = x.shape[0]
    return jnp.concatenate(
        [adaptive_pool(x, (n, n), self.mode).reshape(b, -1) for n in self.levels], axis=-1)
