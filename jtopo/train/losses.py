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
import numpy as np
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


def place_loss(logits: jax.Array, labels: jax.Array, soft_targets: jax.Array | None = None):
  """Cross-entropy of the softmax over the route's places (LocNet, ResNet).

  Args:
    logits: `[B, K]`.
    labels: `[B]` integer place (key-frame) ids in `[0, K)`.
    soft_targets: optional `[K, K]` target distributions, row `k` the target of a frame
      labelled `k` (`soft_place_targets`); None for one-hot targets (the paper).

  Returns:
    `(loss, {"accuracy"})`, accuracy being the top-1 fraction of the batch.

  >>> loss, t = place_loss(jnp.array([[0.0, 0.0]]), jnp.array([1]))
  >>> round(float(loss), 4), float(t["accuracy"])  # log 2
  (0.6931, 0.0)
  >>> soft = jnp.array([[0.5, 0.5], [0.5, 0.5]])
  >>> round(float(place_loss(jnp.array([[0.0, 0.0]]), jnp.array([1]), soft)[0]), 4)
  0.6931
  """
  if logits.ndim != 2 or labels.shape != logits.shape[:1]:
    raise ValueError(f"place_loss expects logits [B, K] and labels [B], got {logits.shape} "
                     f"and {labels.shape}")
  labels = labels.astype(jnp.int32)
  if soft_targets is None:
    loss = jnp.mean(optax.softmax_cross_entropy_with_integer_labels(logits, labels))
  else:
    loss = jnp.mean(optax.softmax_cross_entropy(logits, jnp.asarray(soft_targets)[labels]))
  acc = jnp.mean((jnp.argmax(logits, axis=-1) == labels).astype(jnp.float32))
  return loss, {"accuracy": acc}


def soft_place_targets(node_poses, sigma_m: float) -> np.ndarray:
  """`[K, K]` target distributions over the places that know neighbouring key-frames are near.

  Row `k` weights node `j` by `exp(-d_kj² / (2 sigma_m²))`, `d_kj` the distance between the
  two nodes' positions, among the nodes facing within 90° of node `k`'s heading (a corridor
  walked the other way is another place), normalised to sum to 1. Most of a one-hot
  classifier's misses are the neighbouring key-frame, 1-2 m away, which a fusion reads as
  nearly right: these targets make that neighbour the second choice rather than a wrong class.

  >>> nodes = np.array([[0.0, 0, 0], [1, 0, 0], [5, 0, 0], [0, 0, np.pi]])
  >>> [round(float(w), 3) for w in soft_place_targets(nodes, 1.0)[0]]  # the node facing back: 0
  [0.622, 0.378, 0.0, 0.0]
  """
  nodes = np.asarray(node_poses, np.float64)
  if not sigma_m > 0:
    raise ValueError(f"sigma_m must be positive, got {sigma_m}")
  d2 = np.sum(np.square(nodes[:, None, :2] - nodes[None, :, :2]), axis=-1)
  facing = np.cos(nodes[:, None, 2] - nodes[None, :, 2]) > 0
  w = np.where(facing, np.exp(-0.5 * d2 / sigma_m ** 2), 0.0)
  return (w / np.sum(w, axis=1, keepdims=True)).astype(np.float32)


def _check(pred, target):
  if pred.ndim != 2 or pred.shape[-1] != 4 or pred.shape != target.shape:
    raise ValueError(f"VO losses expect pred and target of shape [B, 4], got {pred.shape} and "
                     f"{target.shape}")


LOSSES = {"eq1": vo_loss, "l2": l2_loss, "xent": place_loss}
