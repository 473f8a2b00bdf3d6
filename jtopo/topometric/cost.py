"""The topometric cost C = F + B + lambda * S + O of Section 3.3, as differentiable JAX functions.

At time t the window holds the poses x_{t-t_w} .. x_t. x_{t-t_w} is the *anchor*, the last pose
that already left the optimisation (fixed); the t_w poses after it are free. A pose tau whose
frame LocNet matched with confidence (probability >= delta, not ambiguous, inside the gate; see
`jtopo.topometric.matching`) has a target node n_tau.

* F (forward): the newest pose to its node, `||x_t^tr - n_t^tr||^2 + |x_t^theta - n_t^theta|^2`.
* B (backward): every earlier window pose to its node, with weights `exp(-lambda_tr (t - tau))`
  and `exp(-lambda_theta (t - tau))`.
* S (smoothness): `||P - H P||^2` over the window's translations P (anchor included), H the LOESS
  smoother of `jtopo.topometric.loess` (tricube, local quadratic). S is quadratic.
* O (odometry, our addition; the paper "propagates" the correction through the VO instead):
  `sum_tau w_tr ||between(x_{tau-1}, x_tau)^tr - u_tau^tr||^2
   + w_theta |between(x_{tau-1}, x_tau)^theta - u_tau^theta|^2` over the window's increments,
  u_tau being the VO increments. Without it C is minimised by snapping every matched pose onto
  its node and leaving the others where they are; with it the correction of a match spreads over
  the window in proportion to the odometry's uncertainty (w = 1 / sigma^2 relative to F's unit
  weight on a node's error). It is the negative log-likelihood of Gaussian VO errors.

Angles enter only through `geometry.angle_diff`, so no term jumps where a yaw crosses +-pi.

>>> import jax.numpy as jnp
>>> params = FusionParams(window=8, stride=4)
>>> w = Window.empty(jnp.zeros(3), params.window)
>>> poses = chain(w.anchor, jnp.array([[1.0, 0, 0]] * 8))
>>> float(odometry_term(w.anchor, poses, jnp.array([[1.0, 0, 0]] * 8), 20.0, 4e3))
0.0
"""

from __future__ import annotations

import functools

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from jtopo import geometry
from jtopo.topometric import loess

Array = jax.Array


@flax.struct.dataclass
class FusionParams:
  """Parameters of the topometric fusion (floats are traced: changing them does not recompile).

  Paper parameters (Section 3.3):
    delta: LocNet probability above which a match is confident.
    window: t_w, the free poses in the sliding window (static).
    lambda_tr, lambda_theta: decay per frame of B's translation and yaw weights.
    lambda_smooth: lambda, the weight of the LOESS smoothness term S.
    span: LOESS span over the t_w + 1 window points (static).

  Our odometry term O:
    odo_weight_tr: w_tr [1 / m^2], one VO step's translation error weight relative to F's.
    odo_weight_theta: w_theta [1 / rad^2], the same for the yaw.

  Robustness (beyond the paper; unused by `mode="paper"`):
    gate_m, gate_per_m: a match is accepted if its node lies within
      `gate_m + gate_per_m * d` metres of the odometry prediction, d being the VO distance
      travelled since the last accepted match (the drift the gate must allow).
    gate_yaw_rad, gate_yaw_per_m: the same for the yaw, in radians (and radians per metre).
    ambiguity_ratio, ambiguity_radius_m: a frame is ambiguous, hence unmatched, if another node
      farther than `ambiguity_radius_m` from the best one has at least `ambiguity_ratio` times
      its probability.

  Solver (static):
    stride: frames the window slides between two solves (1 = every frame; must divide window).
    iterations: fixed gradient-descent budget per solve.
    method: "sgd" (heavy-ball gradient descent, default) or "lbfgs" (static), see `solver`.
    memory_size, linesearch_steps: of `optax.lbfgs` and its zoom line search (static).
    learning_rate: a factor on the sgd rate the solver derives from the window's curvature.
  """
  delta: float = 0.5
  lambda_tr: float = 0.02
  lambda_theta: float = 0.02
  lambda_smooth: float = 0.1
  odo_weight_tr: float = 20.0
  odo_weight_theta: float = 4.0e3
  gate_m: float = 3.0
  gate_per_m: float = 0.1
  gate_yaw_rad: float = 0.35
  gate_yaw_per_m: float = 0.005
  ambiguity_ratio: float = 0.8
  ambiguity_radius_m: float = 5.0
  learning_rate: float = 1.0
  window: int = flax.struct.field(pytree_node=False, default=64)
  stride: int = flax.struct.field(pytree_node=False, default=16)
  iterations: int = flax.struct.field(pytree_node=False, default=3)
  method: str = flax.struct.field(pytree_node=False, default="sgd")
  memory_size: int = flax.struct.field(pytree_node=False, default=8)
  linesearch_steps: int = flax.struct.field(pytree_node=False, default=8)
  span: float = flax.struct.field(pytree_node=False, default=0.75)

  def validate(self) -> "FusionParams":
    """Raises ValueError for settings the solver cannot run with; returns self."""
    if self.window < 2:
      raise ValueError(f"window (t_w) must be >= 2, got {self.window}")
    if self.stride < 1 or self.window % self.stride:
      raise ValueError(f"stride must be >= 1 and divide window {self.window}, got {self.stride}")
    if self.iterations < 0:
      raise ValueError(f"iterations must be >= 0, got {self.iterations}")
    loess.num_neighbours(self.window + 1, self.span)
    return self


@flax.struct.dataclass
class Window:
  """The data of one sliding window of t_w free poses after a fixed anchor.

  Attributes:
    anchor: `[3]` the fixed pose x_{t-t_w} before the window.
    increments: `[t_w, 3]` VO increments u_tau; row k links window pose k-1 (the anchor for
      k = 0) to pose k.
    targets: `[t_w, 3]` node poses n_tau of matched frames (anything where unmatched).
    weights: `[t_w]` 1 where the frame has an accepted match, else 0.
    valid: `[t_w]` 1 for real frames, 0 for the slots before the first frame.
  """
  anchor: Array
  increments: Array
  targets: Array
  weights: Array
  valid: Array

  @classmethod
  def empty(cls, origin, window: int) -> "Window":
    """A window of `window` virtual slots sitting at `origin` (the start of a trajectory)."""
    origin = jnp.asarray(origin)
    zeros = jnp.zeros((window, 3), origin.dtype)
    return cls(origin, zeros, zeros, jnp.zeros((window,), origin.dtype),
               jnp.zeros((window,), origin.dtype))


def _cumsum(x):
  """Cumulative sum over axis 0 (`jnp.cumsum`; a matrix product is slower on XLA:CPU)."""
  return jnp.cumsum(x, axis=0)


def chain(anchor, increments):
  """Composes `anchor ⊕ u_0 ⊕ u_1 ⊕ ...`: `[3]`, `[W, 3]` -> the `W` poses after the anchor.

  Vectorised (cumulative sums, no scan), so it is cheap to differentiate inside the solver.
  Equal to `geometry.accumulate(increments, anchor)[1:]` up to the yaw wrap.
  """
  yaw = anchor[2] + _cumsum(increments[:, 2])
  yaw_before = jnp.concatenate([anchor[2:3], yaw[:-1]])
  c, s = jnp.cos(yaw_before), jnp.sin(yaw_before)
  step = jnp.stack([c * increments[:, 0] - s * increments[:, 1],
                    s * increments[:, 0] + c * increments[:, 1]], axis=-1)
  xy = anchor[:2] + _cumsum(step)
  return jnp.concatenate([xy, geometry.wrap_angle(yaw)[:, None]], axis=-1)


def _node_errors(poses, targets):
  sq_tr = jnp.sum((poses[..., :2] - targets[..., :2]) ** 2, axis=-1)
  sq_theta = geometry.angle_diff(poses[..., 2], targets[..., 2]) ** 2
  return sq_tr, sq_theta


def decay_weights(weights, lambda_tr, lambda_theta):
  """Per-pose weights of F and B: `weights * exp(-lambda (t - tau))`, `[W]` -> two `[W]`.

  The last row (tau = t) has age 0: its weights are F's; the others are B's.
  """
  age = jnp.arange(weights.shape[0] - 1, -1, -1, dtype=weights.dtype)
  return weights * jnp.exp(-lambda_tr * age), weights * jnp.exp(-lambda_theta * age)


def match_terms(poses, targets, weight_tr, weight_theta):
  """F + B with precomputed per-pose weights (`decay_weights`): `[W, 3]`, `[W, 3]`, `[W]`, `[W]`."""
  sq_tr, sq_theta = _node_errors(poses, targets)
  return jnp.sum(weight_tr * sq_tr + weight_theta * sq_theta)


def forward_term(pose, target, weight):
  """F = weight * (||x_t^tr - n_t^tr||^2 + |x_t^theta - n_t^theta|^2), pose/target `[3]`."""
  sq_tr, sq_theta = _node_errors(pose, target)
  return weight * (sq_tr + sq_theta)


def backward_term(poses, targets, weights, lambda_tr, lambda_theta):
  """B over earlier window poses `[M, 3]` (the last row is t - 1, the first t - M).

  Eq. (B): `sum_tau weight_tau (exp(-lambda_tr (t - tau)) ||x_tau^tr - n_tau^tr||^2
  + exp(-lambda_theta (t - tau)) |x_tau^theta - n_tau^theta|^2)`.
  """
  m = poses.shape[0]
  age = jnp.arange(m, 0, -1, dtype=poses.dtype)  # t - tau for rows 0..M-1
  sq_tr, sq_theta = _node_errors(poses, targets)
  return jnp.sum(weights * (jnp.exp(-lambda_tr * age) * sq_tr
                            + jnp.exp(-lambda_theta * age) * sq_theta))


def smoothness_term(translations, H, mask=None):
  """S = sum_k mask_k ||p_k - (H p)_k||^2 over translations `[n, 2]`, `H` `[n, n]`."""
  resid = translations - H @ translations
  sq = jnp.sum(resid**2, axis=-1)
  return jnp.sum(sq if mask is None else mask * sq)


def odometry_term(anchor, poses, increments, weight_tr, weight_theta, mask=None):
  """O = sum_tau w_tr ||between(x_{tau-1}, x_tau)^tr - u_tau^tr||^2 + w_theta |...^theta|^2.

  Args:
    anchor: `[3]` the pose before `poses[0]`.
    poses: `[W, 3]`; increments: `[W, 3]` the VO increments u; mask: optional `[W]`.
  """
  before = jnp.concatenate([anchor[None], poses[:-1]], axis=0)
  rel = geometry.between(before, poses)
  sq = (weight_tr * jnp.sum((rel[:, :2] - increments[:, :2]) ** 2, axis=-1)
        + weight_theta * geometry.angle_diff(rel[:, 2], increments[:, 2]) ** 2)
  return jnp.sum(sq if mask is None else mask * sq)


@functools.lru_cache(maxsize=32)
def _window_smoother_np(window: int, span: float) -> np.ndarray:
  return loess.smoother_matrix(np.arange(window + 1, dtype=np.float64), span)


def window_smoother(params: FusionParams, dtype=jnp.float32):
  """The LOESS matrix `[t_w + 1, t_w + 1]` over the window indices (anchor first), a constant."""
  return jnp.asarray(_window_smoother_np(params.window, params.span), dtype)


def cost_terms(poses, window: Window, params: FusionParams, H=None):
  """The terms of C for window poses `[t_w, 3]`: a dict with F, B, S, O and total.

  total = F + B + lambda_smooth * S + O.
  """
  if H is None:
    H = window_smoother(params, poses.dtype)
  f = forward_term(poses[-1], window.targets[-1], window.weights[-1])
  b = backward_term(poses[:-1], window.targets[:-1], window.weights[:-1], params.lambda_tr,
                    params.lambda_theta)
  translations = jnp.concatenate([window.anchor[None, :2], poses[:, :2]], axis=0)
  s_mask = jnp.concatenate([jnp.ones((1,), poses.dtype), window.valid])
  s = smoothness_term(translations, H, s_mask)
  o = odometry_term(window.anchor, poses, window.increments, params.odo_weight_tr,
                    params.odo_weight_theta, window.valid)
  return {"F": f, "B": b, "S": s, "O": o, "total": f + b + params.lambda_smooth * s + o}


def topometric_cost(poses, window: Window, params: FusionParams, H=None):
  """C = F + B + lambda * S + O for window poses `[t_w, 3]` (a scalar, differentiable).

  >>> import jax
  >>> params = FusionParams(window=8, stride=1)
  >>> w = Window.empty(jnp.zeros(3), 8).replace(valid=jnp.ones(8))
  >>> g = jax.grad(topometric_cost)(jnp.zeros((8, 3)), w, params)
  >>> g.shape
  (8, 3)
  """
  return cost_terms(poses, window, params, H)["total"]
