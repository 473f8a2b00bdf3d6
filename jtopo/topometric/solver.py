"""The sliding-window topometric solver: offline over a sequence, vmapped over many.

Default mode (`mode="default"`): every `stride` frames the window slides by `stride` poses, the
poses leaving it are final, the new matches are gated against the odometry prediction, and
`iterations` steps of `optax.sgd` minimise C = F + B + lambda * S + O (`jtopo.topometric.cost`)
over the window, warm-started from the previous window's solution.

The unknowns are the whitened corrections z of the VO increments: window pose k is
`anchor ⊕ (u_0 + d_0) ⊕ ... ⊕ (u_k + d_k)` with `d = z * (1/sqrt(w_tr), 1/sqrt(w_tr),
1/sqrt(w_theta))`. Then O is exactly `||z||^2` and the Hessian of C is close to 2 I (a match's
pull on one pose is spread over many increments), so plain gradient descent with a fixed budget
converges in a few steps whatever the window's length. Sliding the window only drops the first
`stride` rows of z and appends zeros (pure VO prediction): the warm start keeps the poses.

Paper mode (`mode="paper"`, Section 3.3 taken literally): every frame the pose is predicted by
VO; at a confident match (probability >= delta) the pose is snapped onto the node (F), the
correction is added to the earlier window poses with weights exp(-lambda_tr (t - tau)) and
exp(-lambda_theta (t - tau)) (B), and the window's translations are blended with their LOESS fit,
`(P + lambda H P) / (1 + lambda)` (S). The following VO increments propagate from the corrected
pose. No gate, no ambiguity test.

>>> import jax.numpy as jnp
>>> from jtopo import geometry
>>> truth = geometry.accumulate(jnp.tile(jnp.array([[1.0, 0.0, 0.01]]), (99, 1)))
>>> vo = truth.at[:, 0].multiply(1.05)  # a 5 % scale drift
>>> has = (jnp.arange(100) % 10) == 0
>>> out = fuse_matches(geometry.increments(vo), truth, has, truth[0], FusionParams())
>>> bool(jnp.abs(out.poses - truth)[:, :2].max() < jnp.abs(vo - truth)[:, :2].max() / 5)
True
"""

from __future__ import annotations

import functools

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax

from jtopo import geometry
from jtopo.errors import FusionInputError, NumericalError
from jtopo.topometric import cost, inputs, matching
from jtopo.topometric.cost import FusionParams, Window

Array = jax.Array
MODES = ("default", "paper")


@flax.struct.dataclass
class SolverState:
  """The carried state of the default-mode solver between two window solves.

  Attributes:
    window: the current `cost.Window`.
    z: `[t_w, 3]` whitened increment corrections (the warm start of the next solve).
    since_accept_m: VO metres travelled since the last accepted match (widens the gate).
    poses: `[t_w, 3]` the window's poses for `z` (`window_poses(window, z, params)`).
  """
  window: Window
  z: Array
  since_accept_m: Array
  poses: Array


@flax.struct.dataclass
class PaperState:
  """The carried state of the paper-mode procedure.

  Attributes:
    poses: `[t_w + 1, 3]` x_{t-t_w} .. x_t, the poses still open to back-correction.
    valid: `[t_w + 1]` 1 for real frames, 0 for slots before the first frame.
  """
  poses: Array
  valid: Array


@flax.struct.dataclass
class FusionResult:
  """Output of the offline fusion of an `N`-frame sequence.

  Attributes:
    poses: `[N, 3]` the fused trajectory (each pose as it left the window: fixed-lag smoothed).
    filtered: `[N, 3]` the pose the streaming localizer returns at each frame (causal).
    accepted: `[N]` bool, frames whose match was used (after delta, ambiguity and gate).
  """
  poses: Array
  filtered: Array
  accepted: Array


def _scale(params: FusionParams, dtype):
  s_tr = 1.0 / jnp.sqrt(params.odo_weight_tr)
  return jnp.stack([s_tr, s_tr, 1.0 / jnp.sqrt(params.odo_weight_theta)]).astype(dtype)


def window_poses(window: Window, z, params: FusionParams):
  """The window's poses `[t_w, 3]` for whitened corrections `z` `[t_w, 3]`."""
  d = z * _scale(params, z.dtype) * window.valid[:, None]
  return cost.chain(window.anchor, window.increments + d)


def objective(z, window: Window, params: FusionParams, H, match_weights=None):
  """C(z) = ||z||^2 (= O) + F + B + lambda * S, C of `cost.topometric_cost` in the unknowns z.

  `match_weights` are `cost.decay_weights(window.weights, ...)`, computed once per solve.
  """
  if match_weights is None:
    match_weights = cost.decay_weights(window.weights, params.lambda_tr, params.lambda_theta)
  poses = window_poses(window, z, params)
  fb = cost.match_terms(poses, window.targets, *match_weights)
  translations = jnp.concatenate([window.anchor[None, :2], poses[:, :2]], axis=0)
  s_mask = jnp.concatenate([jnp.ones((1,), poses.dtype), window.valid])
  s = cost.smoothness_term(translations, H, s_mask)
  o = jnp.sum((z * window.valid[:, None]) ** 2)
  return fb + params.lambda_smooth * s + o


def _smoother_gain(params: FusionParams) -> float:
  """||(I - H) C||^2, C `[t_w + 1, t_w]` the increment-to-translation map (a static constant).

  With the window's increment corrections rotated into the world frame, the translations are
  `C e`, so this bounds the curvature S adds per unit of translation variance, whatever the yaws.
  """
  H = cost._window_smoother_np(params.window, params.span)
  C = np.tril(np.ones((params.window + 1, params.window)), -1)
  return float(np.linalg.norm((np.eye(params.window + 1) - H) @ C, 2) ** 2)


def curvature_bound(window: Window, z, params: FusionParams, poses=None):
  """An upper bound L of the Hessian of C(z) (Gauss-Newton part); C's lower bound is 2 (O).

  A match of weight a at window pose k pulls k + 1 increments: its Hessian has norm
  2 a (sigma_tr^2 (k + 1) + sigma_theta^2 sum_j ||p_k - p_{j-1}||^2) for the translation and
  2 b sigma_theta^2 (k + 1) for the yaw (b its yaw weight); S adds at most
  2 lambda ||(I - H) C||^2 (sigma_tr^2 + sigma_theta^2 D^2), D the window's extent.
  `poses` may pass `window_poses(window, z, params)` when the caller has them.
  """
  W = params.window
  var_tr = 1.0 / params.odo_weight_tr
  var_theta = 1.0 / params.odo_weight_theta
  if poses is None:
    poses = window_poses(window, z, params)
  dtype = poses.dtype
  a, b = cost.decay_weights(window.weights, params.lambda_tr, params.lambda_theta)
  # sum_{j <= k} ||p_k - p_{j-1}||^2 by prefix sums (O(t_w), no [t_w, t_w] array), positions
  # taken relative to the anchor.
  rel = poses[:, :2] - window.anchor[:2]
  before = jnp.concatenate([jnp.zeros((1, 2), dtype), rel[:-1]], axis=0)  # p_{j-1}
  count = jnp.arange(1, W + 1, dtype=dtype)
  sum_q = cost._cumsum(before)
  sum_q_sq = cost._cumsum(jnp.sum(before**2, axis=-1))
  lever_sq = count * jnp.sum(rel**2, axis=-1) - 2.0 * jnp.sum(rel * sum_q, axis=-1) + sum_q_sq
  lever_sq = jnp.maximum(lever_sq, 0.0)
  l_match = 2.0 * jnp.sum(a * (var_tr * count + var_theta * lever_sq) + b * var_theta * count)
  pts = jnp.concatenate([window.anchor[None, :2], poses[:, :2]], axis=0)
  extent_sq = jnp.sum((pts.max(axis=0) - pts.min(axis=0)) ** 2)
  l_smooth = 2.0 * params.lambda_smooth * _smoother_gain(params) * (
      var_tr + var_theta * extent_sq)
  return 2.0 + l_match + l_smooth


def solve_window(window: Window, z0, params: FusionParams, H, poses0=None):
  """`params.iterations` steps of optax on C(z) from the warm start `z0` `[t_w, 3]`.

  `params.method` "sgd" (default): `optax.sgd` with heavy-ball momentum, the rate and momentum
  being the optimal ones for a quadratic with curvature in [2, L], L from `curvature_bound`:
  `lr = 4 / (sqrt(L) + sqrt(2))^2`, `momentum = ((sqrt(L) - sqrt(2)) / (sqrt(L) + sqrt(2)))^2`.
  "lbfgs": `optax.lbfgs` with a zoom line search (fewer iterations, each several times dearer).
  `poses0` may pass the warm start's poses (saves recomputing them for the bound).
  """
  match_weights = cost.decay_weights(window.weights, params.lambda_tr, params.lambda_theta)
  fun = lambda z: objective(z, window, params, H, match_weights)
  if params.method == "sgd":
    root_l = jnp.sqrt(curvature_bound(window, z0, params, poses0))
    root_mu = jnp.sqrt(2.0)
    lr = params.learning_rate * 4.0 / (root_l + root_mu) ** 2
    momentum = ((root_l - root_mu) / (root_l + root_mu)) ** 2
    opt = optax.sgd(lr, momentum=momentum)
    grad_fn = jax.grad(fun)

    def body(_, carry):
      z, opt_state = carry
      updates, opt_state = opt.update(grad_fn(z), opt_state, z)
      return optax.apply_updates(z, updates), opt_state
  else:
    opt = optax.lbfgs(memory_size=params.memory_size,
                      linesearch=optax.scale_by_zoom_linesearch(
                          max_linesearch_steps=params.linesearch_steps))
    value_and_grad = optax.value_and_grad_from_state(fun)

    def body(_, carry):
      z, opt_state = carry
      value, grad = value_and_grad(z, state=opt_state)
      updates, opt_state = opt.update(grad, opt_state, z, value=value, grad=grad, value_fn=fun)
      return optax.apply_updates(z, updates), opt_state

  z, _ = jax.lax.fori_loop(0, params.iterations, body, (z0, opt.init(z0)))
  return z


def init_state(origin, params: FusionParams) -> SolverState:
  """The solver state at the start of a trajectory: an empty window anchored at `origin` `[3]`."""
  origin = jnp.asarray(origin)
  if not jnp.issubdtype(origin.dtype, jnp.floating):
    origin = origin.astype(jnp.float32)
  window = Window.empty(origin, params.window)
  return SolverState(window, jnp.zeros((params.window, 3), origin.dtype),
                     jnp.zeros((), origin.dtype), jnp.tile(origin[None], (params.window, 1)))


def gate(predicted, targets, has_match, since_accept_m, step_m, params: FusionParams):
  """Accepts the matches of `s` new frames whose node is near the odometry prediction.

  Args:
    predicted: `[s, 3]` VO-predicted poses of the new frames.
    targets: `[s, 3]` node poses; has_match: `[s]` bool (confident, unambiguous).
    since_accept_m: VO metres since the last accepted match before these frames.
    step_m: `[s]` VO step lengths of the new frames.

  Returns:
    `(accepted [s] bool, since_accept_m after the frames)`.
  """
  cum = cost._cumsum(step_m)
  travelled = since_accept_m + cum
  radius_m = params.gate_m + params.gate_per_m * travelled
  radius_yaw = params.gate_yaw_rad + params.gate_yaw_per_m * travelled
  err_m = jnp.linalg.norm(predicted[:, :2] - targets[:, :2], axis=-1)
  err_yaw = jnp.abs(geometry.angle_diff(predicted[:, 2], targets[:, 2]))
  accepted = has_match & (err_m <= radius_m) & (err_yaw <= radius_yaw)
  idx = jnp.arange(accepted.shape[0])
  last = jnp.max(jnp.where(accepted, idx, -1))
  since = jnp.where(last >= 0, cum[-1] - cum[jnp.maximum(last, 0)], since_accept_m + cum[-1])
  return accepted, since


def block_update(state: SolverState, increments, targets, has_match, params: FusionParams, H):
  """Slides the window by `s = params.stride` new frames and re-solves it.

  Args:
    state: the solver state.
    increments: `[s, 3]` VO increments of the new frames.
    targets: `[s, 3]` their node poses; has_match: `[s]` bool confident matches.
    H: the window's LOESS matrix (`cost.window_smoother`).

  Returns:
    `(state, out)` with out a dict: `finalized` `[s, 3]` the poses leaving the window (the
    virtual slots before the first frame included), `filtered` `[s, 3]` the causal estimates of
    the new frames and `accepted` `[s]` bool.
  """
  s = params.stride
  w = state.window
  poses = state.poses
  finalized = poses[:s]
  anchor = poses[s - 1]
  predicted = cost.chain(poses[-1], increments)
  step_m = jnp.linalg.norm(increments[:, :2], axis=-1)
  accepted, since = gate(predicted, targets, has_match, state.since_accept_m, step_m, params)
  dtype = poses.dtype
  shift = lambda old, new: jnp.concatenate([old[s:], new.astype(dtype)], axis=0)
  window = Window(anchor, shift(w.increments, increments), shift(w.targets, targets),
                  shift(w.weights, accepted), shift(w.valid, jnp.ones((s,), dtype)))
  z0 = shift(state.z, jnp.zeros((s, 3), dtype))
  # The shifted window's poses before solving: the kept poses and the VO predictions.
  poses0 = jnp.concatenate([poses[s:], predicted], axis=0)
  z = solve_window(window, z0, params, H, poses0)
  solved = window_poses(window, z, params)
  filtered = predicted.at[-1].set(solved[-1])
  return SolverState(window, z, since, solved), {"finalized": finalized, "filtered": filtered,
                                                 "accepted": accepted}


def window_trajectory(state: SolverState, params: FusionParams):
  """The poses `[t_w, 3]` currently in the window (virtual slots included)."""
  del params
  return state.poses


def init_paper_state(origin, params: FusionParams) -> PaperState:
  origin = jnp.asarray(origin)
  if not jnp.issubdtype(origin.dtype, jnp.floating):
    origin = origin.astype(jnp.float32)
  n = params.window + 1
  valid = jnp.zeros((n,), origin.dtype).at[-1].set(1.0)
  return PaperState(jnp.tile(origin[None], (n, 1)), valid)


def paper_step(state: PaperState, increment, target, has_match, params: FusionParams, H):
  """One frame of the paper's literal procedure (snap, decayed back-correction, LOESS blend).

  Args:
    increment: `[3]` VO increment of the new frame; target `[3]` its node; has_match: bool
      (probability >= delta).
    H: `[t_w + 1, t_w + 1]` LOESS matrix.

  Returns:
    `(state, out)`: out has `finalized` `[3]` (the pose leaving the window), `filtered` `[3]`.
  """
  finalized = state.poses[0]
  predicted = geometry.compose(state.poses[-1], increment)
  poses = jnp.concatenate([state.poses[1:], predicted[None]], axis=0)
  valid = jnp.concatenate([state.valid[1:], jnp.ones((1,), state.valid.dtype)])

  def correct(poses):
    # Eq. F: snap x_t onto its node; the jump is the correction to propagate backwards.
    delta_tr = target[:2] - poses[-1, :2]
    delta_theta = geometry.angle_diff(target[2], poses[-1, 2])
    # Eq. B: earlier poses move by the correction decayed with their age t - tau.
    age = jnp.arange(poses.shape[0] - 1, -1, -1, dtype=poses.dtype)
    moved_tr = poses[:, :2] + jnp.exp(-params.lambda_tr * age)[:, None] * delta_tr
    moved_theta = geometry.wrap_angle(poses[:, 2] + jnp.exp(-params.lambda_theta * age)
                                      * delta_theta)
    # Eq. S: the per-point minimiser of ||p - p'||^2 + lambda ||p - H p'||^2 (LOESS blend).
    blended = (moved_tr + params.lambda_smooth * (H @ moved_tr)) / (1.0 + params.lambda_smooth)
    return jnp.concatenate([blended, moved_theta[:, None]], axis=1)

  poses = jax.lax.cond(has_match, correct, lambda p: p, poses)
  return PaperState(poses, valid), {"finalized": finalized, "filtered": poses[-1]}


def _check_mode(mode: str):
  if mode not in MODES:
    raise ValueError(f"unknown fusion mode {mode!r}; known: {MODES}")


@functools.partial(jax.jit, static_argnames=("mode",))
def fuse_matches(increments, targets, has_match, origin, params: FusionParams,
                 mode: str = "default") -> FusionResult:
  """Offline fusion of one sequence from per-frame matches (jitted; vmap it for many).

  Args:
    increments: `[N - 1, 3]` VO increments; row i links frame i to frame i + 1.
    targets: `[N, 3]` the matched node's pose per frame (anything where unmatched).
    has_match: `[N]` bool, frames with a confident, unambiguous match (`matching`). Frame 0 is
      the fixed origin: its match is not used.
    origin: `[3]` the pose of frame 0.
    params: `FusionParams`; mode: "default" or "paper".

  Returns:
    `FusionResult` with `[N, 3]` poses and filtered poses and `[N]` accepted flags.
  """
  _check_mode(mode)
  params.validate()
  dtype = jnp.result_type(increments.dtype, jnp.float32)
  increments = increments.astype(dtype)
  targets = targets.astype(dtype)[1:]
  has_match = has_match.astype(bool)[1:]
  origin = jnp.asarray(origin, dtype)
  m = increments.shape[0]
  H = cost.window_smoother(params, dtype)
  if mode == "paper":
    def step(state, xs):
      return paper_step(state, *xs, params, H)
    state, out = jax.lax.scan(step, init_paper_state(origin, params),
                              (increments, targets, has_match))
    tail = state.poses
    finalized = jnp.concatenate([out["finalized"], tail], axis=0)[params.window + 1:]
    poses = jnp.concatenate([origin[None], finalized], axis=0)
    filtered = jnp.concatenate([origin[None], out["filtered"]], axis=0)
    accepted = jnp.concatenate([jnp.zeros((1,), bool), has_match])
    return FusionResult(poses, filtered, accepted)

  s = params.stride
  num_blocks = -(-m // s)
  pad = num_blocks * s - m
  # The last partial block is padded with standing-still frames without matches and solved
  # (the streaming localizer's `trajectory()` does the same), then the padding is dropped.
  inc_b = jnp.concatenate([increments, jnp.zeros((pad, 3), dtype)]).reshape(num_blocks, s, 3)
  tgt_b = jnp.concatenate([targets, jnp.zeros((pad, 3), dtype)]).reshape(num_blocks, s, 3)
  has_b = jnp.concatenate([has_match, jnp.zeros((pad,), bool)]).reshape(num_blocks, s)

  def step(state, xs):
    return block_update(state, *xs, params, H)

  state, out = jax.lax.scan(step, init_state(origin, params), (inc_b, tgt_b, has_b))
  finalized = jnp.concatenate([out["finalized"].reshape(-1, 3),
                               window_trajectory(state, params)], axis=0)
  finalized = finalized[params.window:params.window + m]
  poses = jnp.concatenate([origin[None], finalized], axis=0)
  filtered = jnp.concatenate([origin[None], out["filtered"].reshape(-1, 3)[:m]], axis=0)
  accepted = jnp.concatenate([jnp.zeros((1,), bool), out["accepted"].reshape(-1)[:m]])
  return FusionResult(poses, filtered, accepted)


def fuse_batch(increments, targets, has_match, origin, params: FusionParams,
               mode: str = "default") -> FusionResult:
  """`fuse_matches` vmapped over a leading batch axis of B trajectories of equal length.

  Args: `[B, N - 1, 3]`, `[B, N, 3]`, `[B, N]`, `[B, 3]`; params shared.
  """
  return jax.vmap(lambda i, t, h, o: fuse_matches(i, t, h, o, params, mode))(
      increments, targets, has_match, origin)


def prepare_inputs(increments, node_poses, *, place_probs=None, detections=None, origin=None,
                   params: FusionParams = FusionParams(), mode: str = "default"):
  """Validates `fuse_offline`'s inputs and extracts the per-frame matches (numpy, no jit).

  Returns:
    `(increments [N - 1, 3] float64, matching.Matches of N frames, origin [3])`.

  Raises:
    FusionInputError: for any malformed input (never another exception for array inputs).
  """
  _check_mode(mode)
  params.validate()
  inc = inputs.check_increments(increments)
  n = inc.shape[0] + 1
  nodes = inputs.check_poses(node_poses, "node_poses")
  if nodes.shape[0] == 0 and (place_probs is not None or detections is not None):
    raise FusionInputError(None, "the map has no nodes", key="node_poses")
  if origin is None:
    origin = np.zeros(3)
  else:
    o = np.asarray(origin)
    if o.shape != (3,):
      raise FusionInputError(None, f"must have shape [3], got {o.shape}", key="origin")
    origin = inputs.check_poses(o[None], "origin", "[3]")[0]
  literal = mode == "paper"
  if place_probs is not None and detections is not None:
    raise FusionInputError(None, "pass place_probs or detections, not both", key="place_probs")
  if place_probs is not None:
    probs = inputs.check_probabilities(place_probs, n, nodes.shape[0])
    m = matching.matches_from_probs(probs, nodes, params, literal)
    m = jax.tree.map(np.asarray, m)
  else:
    if detections is None:
      fi, ni, p = np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
    else:
      if not isinstance(detections, (tuple, list)) or len(detections) != 3:
        raise FusionInputError(None, "must be (frame_index, node_index, probabilities)",
                               key="detections")
      fi, ni, p = inputs.check_detections(*detections, n, nodes.shape[0])
    m = matching.matches_from_detections(fi, ni, p, nodes, n, params, literal)
  return inc, m, origin


def fuse_offline(increments, node_poses, *, place_probs=None, detections=None, origin=None,
                 params: FusionParams = FusionParams(), mode: str = "default") -> FusionResult:
  """Fuses a whole sequence's VO with place recognition: the entry point for any pipeline.

  Args:
    increments: `[N - 1, 3]` VO increments `(dx_m, dy_m, dyaw_rad)`, row i from frame i to
      frame i + 1 in frame i's axes (`geometry.increments` of an absolute VO trajectory, or
      VONet's decoded predictions).
    node_poses: `[K, 3]` poses of the topological map's nodes (LocNet's classes), world frame.
    place_probs: `[N, K]` per-frame node probabilities in [0, 1] (LocNet's softmax), or
    detections: `(frame_index [D], node_index [D], probabilities [D])`, sparse rows (row
      indices into frames and nodes). Exactly one of the two, or neither (pure VO).
    origin: `[3]` the pose of frame 0 in the map's frame (zeros by default). It is fixed.
    params: `FusionParams` (the defaults are the tuned default-mode values).
    mode: "default" (our cost with odometry term, gate and ambiguity test) or "paper".

  Returns:
    `FusionResult` of numpy float64 arrays: `poses` `[N, 3]`, `filtered` `[N, 3]`,
    `accepted` `[N]` bool.

  Raises:
    FusionInputError: NaN/inf, wrong shapes, probabilities outside [0, 1], indices out of range.

  >>> import numpy as np
  >>> inc = np.tile([1.0, 0.0, 0.0], (9, 1))
  >>> nodes = np.array([[5.0, 1.0, 0.0]])
  >>> probs = np.zeros((10, 1)); probs[5] = 1.0
  >>> r = fuse_offline(inc, nodes, place_probs=probs, params=FusionParams(window=8, stride=4))
  >>> r.poses.shape, bool(r.accepted[5]), bool(0.0 < r.poses[5, 1] < 1.0)
  ((10, 3), True, True)
  """
  inc, m, origin = prepare_inputs(increments, node_poses, place_probs=place_probs,
                                  detections=detections, origin=origin, params=params, mode=mode)
  out = fuse_matches(jnp.asarray(inc, jnp.float32), jnp.asarray(m.targets, jnp.float32),
                     jnp.asarray(m.has_match), jnp.asarray(origin, jnp.float32), params, mode)
  poses = np.asarray(out.poses, np.float64)
  if not np.isfinite(poses).all():
    raise NumericalError("the fusion produced non-finite poses; check the odometry weights "
                         "and the learning rate")
  return FusionResult(poses, np.asarray(out.filtered, np.float64), np.asarray(out.accepted))
