"""LOESS (Cleveland's locally weighted regression) as a linear smoother, in JAX.

The smoothness term S of the topometric cost (Section 3.3 of the paper) is the residual of a
LOESS fit of the window's translations. A LOESS fit with fixed abscissae is linear in the
ordinates, `y_hat = H y`, so S(x) = ||x - H x||^2 is a quadratic form and differentiable.

Row i of H is the local quadratic fit at x_i: the q = floor(n * span) nearest points get tricube
weights `(1 - (d / h_i)^3)^3`, h_i being the distance to the q-th nearest, and the value of the
weighted least-squares quadratic at x_i is `e_0ᵀ (Xᵀ W X)⁻¹ Xᵀ W y`. This is what Cleveland's
`loess` computes with `degree=2, surface="direct", family="gaussian"` (tested against
`skmisc.loess` to 1e-6 in tests/test_topometric.py).

>>> import jax.numpy as jnp
>>> H = smoother_matrix(jnp.arange(9.0), span=0.75)  # or a numpy array: numpy float64 out
>>> y = 2.0 + 0.5 * jnp.arange(9.0) - 0.1 * jnp.arange(9.0) ** 2  # a quadratic is kept as is
>>> bool(jnp.allclose(H @ y, y, atol=1e-4))
True
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array


def _xp(x):
  """numpy for numpy inputs (float64 on the host, no compilation), jax.numpy otherwise."""
  return np if isinstance(x, (np.ndarray, list, tuple)) else jnp


def tricube(u):
  """Tricube kernel `(1 - |u|^3)^3` for |u| < 1, else 0."""
  xp = _xp(u)
  u = xp.abs(xp.asarray(u))
  return xp.where(u < 1.0, (1.0 - u**3) ** 3, 0.0)


def num_neighbours(n: int, span: float, degree: int = 2) -> int:
  """q = floor(n * span), the points each local fit uses.

  At least degree + 2 are required: the q-th nearest point gets weight 0, and on evenly spaced
  abscissae a tie at that distance leaves fewer than degree + 1 points with weight (Cleveland's
  loess then reports a singular fit too).
  """
  if not 0.0 < span <= 1.0:
    raise ValueError(f"LOESS span must be in (0, 1], got {span}")
  q = int(n * span)
  if q < degree + 2:
    raise ValueError(f"LOESS with span {span} over {n} points uses {q} < {degree + 2} points "
                     f"per local fit of degree {degree}; use a larger span or window")
  return q


def smoother_matrix(x, span: float = 0.75, degree: int = 2):
  """The LOESS hat matrix `H` `[n, n]` with `y_hat = H @ y` for abscissae `x` `[n]`.

  numpy inputs give a numpy float64 matrix (no compilation: the solver's constant); jax inputs
  a jax matrix (jit/vmap/grad-safe in `x`).

  Args:
    x: `[n]` abscissae (distinct, any order; the window index in the topometric cost).
    span: fraction of the points each local fit uses, in (0, 1].
    degree: local polynomial degree (the paper's LOESS, and the default, is 2).

  Returns:
    `[n, n]` matrix in `x`'s dtype; each row sums to 1 and reproduces polynomials of `degree`.

  >>> H = smoother_matrix(jnp.arange(5.0), span=1.0, degree=1)
  >>> [round(float(v), 6) for v in H.sum(axis=1)]
  [1.0, 1.0, 1.0, 1.0, 1.0]
  """
  xp = _xp(x)
  x = xp.asarray(x, np.float64) if xp is np else x
  if x.ndim != 1:
    raise ValueError(f"LOESS abscissae must be [n], got shape {x.shape}")
  n = x.shape[0]
  q = num_neighbours(n, span, degree)
  offsets = x[None, :] - x[:, None]  # [i, j]: x_j - x_i, the local coordinate of fit i
  dist = xp.abs(offsets)
  h = xp.sort(dist, axis=1)[:, q - 1]  # distance to the q-th nearest point (itself included)
  w = tricube(dist / h[:, None])  # [n, n]
  powers = xp.arange(degree + 1)
  basis = offsets[..., None] ** powers  # [i, j, p]
  xtw = xp.swapaxes(basis, 1, 2) * w[:, None, :]  # [i, p, j]
  gram = xtw @ basis  # [i, p, p]
  # Row i of H is the first row of (Xᵀ W X)⁻¹ Xᵀ W: the local polynomial's value at offset 0.
  coef = xp.linalg.solve(gram, xtw)  # [i, p, j]
  return coef[:, 0, :]


def loess_smooth(y, span: float = 0.75, x=None):
  """Smooths `y` `[n]` or `[n, d]` (each column separately) with LOESS over `x` (default 0..n-1)."""
  y = jnp.asarray(y)
  if x is None:
    x = jnp.arange(y.shape[0], dtype=y.dtype)
  return smoother_matrix(x, span) @ y
