"""Training losses of the paper's networks.

All losses take batched predictions and targets and return `(loss, terms)`: the scalar that is
minimised and a dict of named scalar parts that the train step reports.

>>> import jax.numpy as jnp
>>> pred = jnp.array([[3.0, 4.0, 0.0, 1.0]])     # dx, dy, sin, cos
>>> target = jnp.array([[0.0, 0.0, 0.0, 1.0]])
>>> loss, terms = vo_loss(pred, target, beta=10.0)
>>> float(loss), float(terms["loss_translation"]), float(terms["loss_rotation"])
(5.0, 5.0, 0.0)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

DEFAULT_BETA = 10.0  # the paper's weight of the rotation term in Eq. (1)


def safe_norm(x: jax.Array, axis: int = -1) -> jax.Array:
  """Euclidean norm along `axis` with a zero (not NaN) gradient where `x` is exactly zero.

  `jnp.linalg.norm` differentiates to 0/0 at the origin, which a perfect prediction reaches.
  """
  sq = jnp.sum(jnp.square(x), axis=axis)
  nonzero = sq > 0
  return jnp.where(nonzero, jnp.sqrt(jnp.where(nonzero, sq, 1.0)), 0.0)


def vo_loss(pred: jax.Array, target: jax.Array, beta: float = DEFAULT_BETA):
  """Eq. (1) of the paper: `||dx_hat - dx||_2 + beta ||dr_hat - dr||_2`, mean over the batch.

  Args:
    pred, target: `[B, 4]` Euler6 vectors `[dx, dy, sin dθ, cos dθ]`
      (`jtopo.geometry.euler6_encode`): translation `dx = [dx, dy]` in metres and rotation
      `dr = [sin dθ, cos dθ]`.
    beta: weight of the rotation term (10 in the paper; VONet and cnnBspp).

  Returns:
    `(loss, {"loss_translation", "loss_rotation"})`, each the batch mean of the unweighted
    per-pair norm.
  """
  _check(pred, target)
  t = jnp.mean(safe_norm(pred[:, :2] - target[:, :2]))
  r = jnp.mean(safe_norm(pred[:, 2:] - target[:, 2:]))
  return t + beta * r, {"loss_translation": t, "loss_rotation": r}


def l2_loss(pred: jax.Array, target: jax.Array):
  """DeepVO's plain L2 loss (Mohanty et al.): all four outputs weighted equally.

  `mean_b ||v_hat - v||_2^2` over the Euler6 vector `[dx, dy, sin dθ, cos dθ]` (a sum of squares,
  as in Caffe's Euclidean loss without its factor 1/2).

  >>> float(l2_loss(jnp.array([[1.0, 2.0, 0.0, 1.0]]), jnp.array([[0.0, 0.0, 0.0, 1.0]]))[0])
  5.0
  """
  _check(pred, target)
  t = jnp.mean(jnp.sum(jnp.square(pred[:, :2] - target[:, :2]), axis=-1))
  r = jnp.mean(jnp.sum(jnp.square(pred[:, 2:] - target[:, 2:]), axis=-1))
  return t + r, {"loss_translation": t, "loss_rotation": r}


def place_loss(logits: jax.Array, labels: jax.Array):
  """Cross-entropy of the softmax over the route's places (LocNet, ResNet).

  Args:
    logits: `[B, K]`.
    labels: `[B]` integer place (key-frame) ids in `[0, K)`.

  Returns:
    `(loss, {"accuracy"})`, accuracy being the top-1 fraction of the batch.

  >>> loss, t = place_loss(jnp.array([[0.0, 0.0]]), jnp.array([1]))
  >>> round(float(loss), 4), float(t["accuracy"])  # log 2
  (0.6931, 0.0)
  """
  if logits.ndim != 2 or labels.shape != logits.shape[:1]:
    raise ValueError(f"place_loss expects logits [B, K] and labels [B], got {logits.shape} "
                     f"and {labels.shape}")
  labels = labels.astype(jnp.int32)
  loss = jnp.mean(optax.softmax_cross_entropy_with_integer_labels(logits, labels))
  acc = jnp.mean((jnp.argmax(logits, axis=-1) == labels).astype(jnp.float32))
  return loss, {"accuracy": acc}


def _check(pred, target):
  if pred.ndim != 2 or pred.shape[-1] != 4 or pred.shape != target.shape:
    raise ValueError(f"VO losses expect pred and target of shape [B, 4], got {pred.shape} and "
                     f"{target.shape}")


LOSSES = {"eq1": vo_loss, "l2": l2_loss, "xent": place_loss}
