"""The sliding-window topometric solver: offline over a sequence, vmapped over many.

Default mode (`mode="default"`):

0. The odometry's tracking failures (a step `odo_failure_factor` times its running median step,
   `jtopo.topometric.tracking`) are replaced by the typical step straight ahead.
1. The place filter (`jtopo.topometric.placefilter`) turns the detections and the odometry into
   per-frame matches with weights: only detections that the sequence and the motion agree on.
2. Every `stride` frames the window slides by `stride` poses; the poses leaving it are final.
   The new VO increments are calibrated by the online estimate of the odometry's scale and yaw
   bias. Matches with belief mass >= `reset_confidence` farther than `reset_m` from the
   prediction or `reset_yaw_rad` from its heading, going on for `reset_persist_m` of travel,
   re-localize the window (a rigid move of its free poses onto the matches: after a
   kidnapping, a long drift or a tracking failure that turned the odometry no small correction
   can reach the truth).
3. `iterations` steps of optax minimise C = F + B + lambda * S + O (`jtopo.topometric.cost`)
   over the window, warm-started from the previous window's solution.
4. The solution updates the calibration: the log of the ratio of the solved to the VO path
   length (gain `calib_rate`) and the yaw correction per metre of the poses leaving the window
   (gain `calib_yaw_rate`), each times the window's share of matched frames.

The unknowns are the whitened corrections z of the VO increments: window pose k is
`anchor ⊕ (u_0 + d_0) ⊕ ... ⊕ (u_k + d_k)` with `d = z * (1/sqrt(w_tr), 1/sqrt(w_tr),
1/sqrt(w_theta))`. Then O is `sum rho(z^2)` (exactly `||z||^2` without the robust kernel), its
curvature at most 2 and 2 near the VO, and the Hessian of C is close to 2 I (a match's pull on
one pose is spread over many increments), so heavy-ball gradient descent with a fixed budget
converges in a few steps whatever the window's length. Sliding the window only drops the
first `stride` rows of z and appends zeros (pure VO prediction): the warm start keeps the poses.

Paper mode (`mode="paper"`): the paper's literal procedure, `jtopo.topometric.paper`.

The solver runs in float32 (float64 for float64 inputs under `jax_enable_x64`) in the frame of
the first pose (`fuse_offline` moves the nodes there and the result back in float64), so
georeferenced coordinates lose nothing; the fused trajectory is the VO increments plus the
solved corrections, chained in float64, so frames the matches do not touch keep the odometry
exactly (but for its replaced tracking failures). Every step is differentiable (see
`fuse_matches` and `fuse_places` for what carries a gradient).

>>> import jax.numpy as jnp
>>> from jtopo import geometry
>>> truth = geometry.accumulate(jnp.tile(jnp.array([[1.0, 0.0, 0.01]]), (99, 1)))
>>> vo = truth.at[:, 0].multiply(1.05)  # a 5 % scale drift
>>> has = (jnp.arange(100) % 10) == 0
>>> out = fuse_matches(geometry.increments(vo), truth, has, truth[0], FusionParams())
>>> bool(jnp.abs(out.poses - truth)[:, :2].max() < jnp.abs(vo - truth)[:, :2].max() / 3)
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
from jtopo.topometric import cost, inputs, matching, paper, placefilter, relocalize, tracking
from jtopo.topometric.cost import FusionParams, Window

Array = jax.Array
MODES = ("default", "paper")
_MAX_LOG_SCALE = float(np.log(2.0))
_MAX_YAW_RATE = 0.05  # rad per metre


@flax.struct.dataclass
class SolverState:
  """The carried state of the default-mode solver between two window solves.

  Attributes:
    window: the current `cost.Window`.
    z: `[t_w, 3]` whitened increment corrections (the warm start of the next solve).
    poses: `[t_w, 3]` the window's poses for `z` (`window_poses(window, z, params)`).
    log_scale: the log of the odometry's estimated scale correction.
    yaw_rate: the odometry's estimated yaw correction per metre [rad/m].
    far_run_m: VO metres since the first of the current run of far, near-certain matches (0
      when the last near-certain match agreed with the estimate): re-localization waits for
      `reset_persist_m` of them.
  """
  window: Window
  z: Array
  poses: Array
  log_scale: Array
  yaw_rate: Array
  far_run_m: Array


@flax.struct.dataclass
class FusionResult:
  """Output of the offline fusion of an `N`-frame sequence.

  Attributes:
    poses: `[N, 3]` the fused trajectory (each pose as it left the window: fixed-lag smoothed).
    filtered: `[N, 3]` the pose the streaming localizer returns at each frame (causal).
    accepted: `[N]` bool, frames whose match was used.
    increments: `[N - 1, 3]` the fused trajectory's increments (VO plus corrections).
    scale: `[N]` the odometry scale estimate in use at each frame (1 in the paper mode).
  """
  poses: Array
  filtered: Array
  accepted: Array
  increments: Array
  scale: Array


def _scale(params: FusionParams, dtype):
  s_tr = 1.0 / jnp.sqrt(params.odo_weight_tr)
  return jnp.stack([s_tr, s_tr, 1.0 / jnp.sqrt(params.odo_weight_theta)]).astype(dtype)


def corrections(window: Window, z, params: FusionParams):
  """The increment corrections d `[t_w, 3]` of whitened `z` (0 on virtual slots)."""
  return z * _scale(params, z.dtype) * window.valid[:, None]


def window_poses(window: Window, z, params: FusionParams):
  """The window's poses `[t_w, 3]` for whitened corrections `z` `[t_w, 3]`."""
  return cost.chain(window.anchor, window.increments + corrections(window, z, params))


def objective(z, window: Window, params: FusionParams, H, match_weights=None, vo=None,
              gram=None):
  """C(z) = O(z) + F + B + lambda * S, C of `cost.topometric_cost` in the unknowns z.

  `match_weights` are `cost.decay_weights(window.weights, ...)` and `vo` the window's VO chain
  `cost.chain(window.anchor, window.increments)`, both constant during a solve. `gram`
  (`cost.window_gram`) computes S faster where every slot of the window is valid; the caller
  must know that they are (`solve_window` checks).
  """
  if match_weights is None:
    match_weights = cost.decay_weights(window.weights, params.lambda_tr, params.lambda_theta)
  if vo is None:
    vo = cost.chain(window.anchor, window.increments)
  poses = window_poses(window, z, params)
  fb = cost.place_terms(poses, window.targets, *match_weights, params, window.metric)
  if gram is None:
    dev = jnp.concatenate([jnp.zeros((1, 2), poses.dtype), poses[:, :2] - vo[:, :2]], axis=0)
    s_mask = jnp.concatenate([jnp.ones((1,), poses.dtype), window.valid])
    s = cost.smoothness_term(dev, H, s_mask)
  else:
    s = cost.gram_form((poses[:, :2] - vo[:, :2]).T, gram)
  o = odometry_cost(z, window.valid, params.odo_robust_scale)
  return fb + params.lambda_smooth * s + o


def odometry_cost(z, valid, robust_scale):
  """O in the whitened corrections `z` `[t_w, 3]`: `||z||^2`, or robust per step.

  A step's translation `z_x^2 + z_y^2` and yaw `z_theta^2` each pass through the Cauchy kernel
  of `robust_scale` (`cost.robust_square`): near the VO it is the quadratic, and a step that
  lost track (a jump of metres, a turn that is not there) costs little to correct.
  """
  sq = (z * valid[:, None]) ** 2
  return jnp.sum(cost.robust_square(sq[:, 0] + sq[:, 1], robust_scale)
                 + cost.robust_square(sq[:, 2], robust_scale))


def _smoother_gain(params: FusionParams) -> float:
  """||(I - H) C||^2, C `[t_w + 1, t_w]` the increment-to-translation map (a static constant).

  With the window's increment corrections rotated into the world frame, the translations are
  `C e`, so this bounds the curvature S adds per unit of translation variance, whatever the yaws.
  """
  H = cost._window_smoother_np(params.window, params.span)
  C = np.tril(np.ones((params.window + 1, params.window)), -1)
  return float(np.linalg.norm((np.eye(params.window + 1) - H) @ C, 2) ** 2)


def curvature_bound(window: Window, z, params: FusionParams, poses=None):
  """An upper bound L of the Hessian of C(z) (Gauss-Newton part); O's curvature is 2 at z = 0.

  A match of weight a at window pose k pulls k + 1 increments: its Hessian has norm
  2 a (sigma_tr^2 (k + 1) + sigma_theta^2 sum_j ||p_k - p_{j-1}||^2) for the translation and
  2 b sigma_theta^2 (k + 1) for the yaw (a, b its weights over the match's variances; the
  Cauchy kernel's curvature is at most the quadratic's); S adds at most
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
  sigma_tr, sigma_theta = params.place_sigma_m, params.place_sigma_yaw_rad
  if window.metric is not None:
    sigma_tr = jnp.where(window.metric > 0, params.metric_sigma_m, sigma_tr)
    sigma_theta = jnp.where(window.metric > 0, params.metric_sigma_yaw_rad, sigma_theta)
  a = a / jnp.square(sigma_tr)
  b = b / jnp.square(sigma_theta)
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
  vo = cost.chain(window.anchor, window.increments)
  if params.method == "sgd":
    root_l = jnp.sqrt(curvature_bound(window, z0, params, poses0))
    root_mu = jnp.sqrt(2.0)
    lr = params.learning_rate * 4.0 / (root_l + root_mu) ** 2
    momentum = ((root_l - root_mu) / (root_l + root_mu)) ** 2
    opt = optax.sgd(lr, momentum=momentum)

    def run(fun, z0):
      grad_fn = jax.grad(fun)

      def body(_, carry):
        z, opt_state = carry
        updates, opt_state = opt.update(grad_fn(z), opt_state, z)
        return optax.apply_updates(z, updates), opt_state

      return jax.lax.fori_loop(0, params.iterations, body, (z0, opt.init(z0)))[0]
  else:
    opt = optax.lbfgs(memory_size=params.memory_size,
                      linesearch=optax.scale_by_zoom_linesearch(
                          max_linesearch_steps=params.linesearch_steps))

    def run(fun, z0):
      value_and_grad = optax.value_and_grad_from_state(fun)

      def body(_, carry):
        z, opt_state = carry
        value, grad = value_and_grad(z, state=opt_state)
        updates, opt_state = opt.update(grad, opt_state, z, value=value, grad=grad,
                                        value_fn=fun)
        return optax.apply_updates(z, updates), opt_state

      return jax.lax.fori_loop(0, params.iterations, body, (z0, opt.init(z0)))[0]

  # Once the trajectory fills the window (every solve but the first t_w / stride), S takes
  # the faster form of the window's Gram matrix; the general one masks the virtual slots.
  gram = cost.window_gram(params, z0.dtype)
  return jax.lax.cond(
      jnp.all(window.valid > 0),
      lambda z: run(lambda zz: objective(zz, window, params, H, match_weights, vo, gram), z),
      lambda z: run(lambda zz: objective(zz, window, params, H, match_weights, vo), z), z0)


def init_state(origin, params: FusionParams) -> SolverState:
  """The solver state at the start of a trajectory: an empty window anchored at `origin` `[3]`."""
  origin = jnp.asarray(origin)
  if not jnp.issubdtype(origin.dtype, jnp.floating):
    origin = origin.astype(jnp.float32)
  window = Window.empty(origin, params.window)
  zero = jnp.zeros((), origin.dtype)
  return SolverState(window, jnp.zeros((params.window, 3), origin.dtype),
                     jnp.tile(origin[None], (params.window, 1)), zero, zero, zero)


def calibrate(increments, log_scale, yaw_rate):
  """VO increments `[s, 3]` with the scale and yaw-bias estimate applied (identity at 0, 0)."""
  scale = jnp.exp(log_scale)
  step_m = geometry.safe_norm(increments[:, :2]) * scale
  return jnp.concatenate([increments[:, :2] * scale,
                          increments[:, 2:] + (yaw_rate * step_m)[:, None]], axis=-1)


def block_update(state: SolverState, increments, targets, weights, params: FusionParams, H,
                 certainty=None, failed=None, metric=None):
  """Slides the window by `s = params.stride` new frames and re-solves it.

  Args:
    state: the solver state.
    increments: `[s, 3]` raw VO increments of the new frames.
    targets: `[s, 3]` their match targets; weights: `[s]` match weights (0: no match).
    H: the window's LOESS matrix (`cost.window_smoother`).
    certainty: `[s]` how sure the matches are (re-localization); the weights by default.
    failed: `[s]` whether each increment replaced a VO tracking failure (`tracking`); none by
      default.
    metric: `[s]` whether each match is metric (`cost.Window.metric`); none by default.

  Returns:
    `(state, out)` with out a dict: `finalized` `[s, 3]` the poses leaving the window (the
    virtual slots before the first frame included) and `finalized_increments` `[s, 3]` their
    increments, `filtered` `[s, 3]` the causal estimates of the new frames, `accepted` `[s]`
    bool and `scale` `[s]` the scale estimate applied to the new frames.
  """
  s = params.stride
  w = state.window
  dtype = state.poses.dtype
  weights = weights.astype(dtype)
  finalized = state.poses[:s]
  finalized_inc = (w.increments + corrections(w, state.z, params))[:s]
  anchor = state.poses[s - 1]
  cal = calibrate(increments.astype(dtype), state.log_scale, state.yaw_rate)
  predicted = cost.chain(state.poses[-1], cal)
  shift = lambda old, new: jnp.concatenate([old[s:], new.astype(dtype)], axis=0)
  failed = jnp.zeros((s,), dtype) if failed is None else failed.astype(dtype)
  metric = jnp.zeros((s,), dtype) if metric is None else metric.astype(dtype)
  window = Window(anchor, shift(w.increments, cal), shift(w.targets, targets),
                  shift(w.weights, weights), shift(w.valid, jnp.ones((s,), dtype)),
                  shift(w.failed, failed), shift(w.metric, metric))
  z0 = shift(state.z, jnp.zeros((s, 3), dtype))
  kept = state.poses[s:]
  sure = weights if certainty is None else certainty.astype(dtype) * (weights > 0)
  step_m = geometry.safe_norm(cal[:, :2])
  window, z0, kept, predicted, _, far_run_m = relocalize.relocalize(
      window, z0, kept, predicted, targets, sure, step_m, state.far_run_m, params)
  # The shifted window's poses before solving: the kept poses and the VO predictions.
  poses0 = jnp.concatenate([kept, predicted], axis=0)
  z = solve_window(window, z0, params, H, poses0)
  solved = window_poses(window, z, params)
  # Odometry calibration. The scale from this solution (rows after the first, which may hold a
  # jump): the log ratio of the solved to the VO path length. The yaw bias from the poses that
  # leave the window (solved `t_w / stride` times): their yaw correction per metre, with the
  # slower gain `calib_yaw_rate`, since a window's yaw correction is mostly the re-alignment
  # of its heading, which averages out, and a bias is what remains over many windows.
  d = corrections(window, z, params)[1:]
  inc = window.increments[1:]
  valid = window.valid[1:]
  vo_len = jnp.sum(valid * geometry.safe_norm(inc[:, :2]))
  sol_len = jnp.sum(valid * geometry.safe_norm(inc[:, :2] + d[:, :2]))
  share = jnp.minimum(1.0, 2.0 * jnp.sum(window.weights > 0) / params.window)
  ok = vo_len > 1e-3
  ratio = jnp.log(jnp.where(ok, sol_len, 1.0) / jnp.where(ok, vo_len, 1.0))
  log_scale = jnp.clip(state.log_scale + params.calib_rate * share * ratio, -_MAX_LOG_SCALE,
                       _MAX_LOG_SCALE)
  d_out = corrections(w, state.z, params)[:s]
  out_len = jnp.sum(w.valid[:s] * geometry.safe_norm(w.increments[:s, :2]))
  out_share = jnp.minimum(1.0, 2.0 * jnp.sum(w.weights > 0) / params.window)
  ok_out = out_len > 1e-3
  yaw_fix = jnp.where(ok_out, jnp.sum(d_out[:, 2]) / jnp.where(ok_out, out_len, 1.0), 0.0)
  yaw_rate = jnp.clip(state.yaw_rate + params.calib_yaw_rate * out_share * yaw_fix,
                      -_MAX_YAW_RATE, _MAX_YAW_RATE)
  filtered = predicted.at[-1].set(solved[-1])
  out = {"finalized": finalized, "finalized_increments": finalized_inc, "filtered": filtered,
         "accepted": weights > 0,
         "scale": jnp.full((s,), jnp.exp(state.log_scale), dtype)}
  return SolverState(window, z, solved, log_scale, yaw_rate, far_run_m), out


def window_trajectory(state: SolverState, params: FusionParams):
  """The poses `[t_w, 3]` currently in the window (virtual slots included)."""
  del params
  return state.poses


def window_increments(state: SolverState, params: FusionParams):
  """The increments `[t_w, 3]` of the poses currently in the window (virtual slots: 0)."""
  return state.window.increments + corrections(state.window, state.z, params)


def _check_mode(mode: str):
  if mode not in MODES:
    raise ValueError(f"unknown fusion mode {mode!r}; known: {MODES}")


@functools.partial(jax.jit, static_argnames=("mode",))
def fuse_matches(increments, targets, has_match, origin, params: FusionParams,
                 mode: str = "default", certainty=None, failed=None,
                 metric=None) -> FusionResult:
  """Offline fusion of one sequence from per-frame matches (jitted; vmap it for many).

  Args:
    increments: `[N - 1, 3]` VO increments; row i links frame i to frame i + 1.
    targets: `[N, 3]` per-frame match targets (node poses; anything where unmatched).
    has_match: `[N]` bool, or float match weights in [0, 1] (`Matches.probability` of the
      place filter); the paper mode uses `weight > 0`. Frame 0 is the fixed origin: its match is
      not used.
    origin: `[3]` the pose of frame 0.
    params: `FusionParams`; mode: "default" or "paper".
    certainty: optional `[N]` how sure each match is (the place filter's belief mass), for the
      re-localization rule; the weights by default.
    failed: optional `[N - 1]` bool, the increments that replaced VO tracking failures
      (`tracking.fix_increments`): a window holding one may re-localize by a large turn.
    metric: optional `[N]` bool, the matches whose target is a metric pose of the query
      (`placefilter.match_from_belief`), weighed with `metric_sigma_*`.

  Returns:
    `FusionResult` with `[N, 3]` poses and filtered poses, `[N]` accepted flags, `[N - 1, 3]`
    increments and `[N]` scale estimates (in the dtype of the increments, at least float32).

  Gradients: the poses are differentiable (finite gradients, whatever `N`, padding included)
  with respect to `increments`, `targets`, float `has_match` weights and the float
  `FusionParams` fields (`method="sgd"`; L-BFGS' line search is a while loop, which reverse
  mode does not cross). The decisions carry none: which frames have a match (`weight > 0`, the
  paper's rule), the count of matched frames in the calibration, the re-localization's gates on
  `certainty`, `reset_*` and `failed`, and the clipping of the calibration.
  """
  _check_mode(mode)
  params.validate()
  dtype = jnp.result_type(increments.dtype, jnp.float32)
  increments = increments.astype(dtype)
  targets = targets.astype(dtype)[1:]
  weights = has_match.astype(dtype)[1:]
  sure = weights if certainty is None else jnp.asarray(certainty).astype(dtype)[1:]
  origin = jnp.asarray(origin, dtype)
  m = increments.shape[0]
  H = cost.window_smoother(params, dtype)
  if mode == "paper":
    poses, filtered, accepted = paper.fuse(increments, targets, weights > 0, origin, params, H)
    return FusionResult(poses, filtered, accepted, geometry.increments(poses),
                        jnp.ones((m + 1,), dtype))

  s = params.stride
  num_blocks = -(-m // s)
  pad = num_blocks * s - m
  # The last partial block is padded with standing-still frames without matches and solved
  # (the streaming localizer's `trajectory()` does the same), then the padding is dropped.
  inc_b = jnp.concatenate([increments, jnp.zeros((pad, 3), dtype)]).reshape(num_blocks, s, 3)
  tgt_b = jnp.concatenate([targets, jnp.zeros((pad, 3), dtype)]).reshape(num_blocks, s, 3)
  w_b = jnp.concatenate([weights, jnp.zeros((pad,), dtype)]).reshape(num_blocks, s)
  c_b = jnp.concatenate([sure, jnp.zeros((pad,), dtype)]).reshape(num_blocks, s)
  failed = jnp.zeros((m,), dtype) if failed is None else jnp.asarray(failed).astype(dtype)
  f_b = jnp.concatenate([failed, jnp.zeros((pad,), dtype)]).reshape(num_blocks, s)
  metric = (jnp.zeros((m,), dtype) if metric is None
            else jnp.asarray(metric).astype(dtype)[1:])
  mt_b = jnp.concatenate([metric, jnp.zeros((pad,), dtype)]).reshape(num_blocks, s)

  def step(state, xs):
    inc, tgt, w, c, f, mt = xs
    return block_update(state, inc, tgt, w, params, H, c, f, mt)

  state, out = jax.lax.scan(step, init_state(origin, params),
                            (inc_b, tgt_b, w_b, c_b, f_b, mt_b))
  finalized = jnp.concatenate([out["finalized"].reshape(-1, 3),
                               window_trajectory(state, params)], axis=0)
  finalized = finalized[params.window:params.window + m]
  fin_inc = jnp.concatenate([out["finalized_increments"].reshape(-1, 3),
                             window_increments(state, params)], axis=0)
  fin_inc = fin_inc[params.window:params.window + m]
  poses = jnp.concatenate([origin[None], finalized], axis=0)
  filtered = jnp.concatenate([origin[None], out["filtered"].reshape(-1, 3)[:m]], axis=0)
  accepted = jnp.concatenate([jnp.zeros((1,), bool), out["accepted"].reshape(-1)[:m]])
  scale = jnp.concatenate([jnp.ones((1,), dtype), out["scale"].reshape(-1)[:m]])
  return FusionResult(poses, filtered, accepted, fin_inc, scale)


def fuse_batch(increments, targets, has_match, origin, params: FusionParams,
               mode: str = "default") -> FusionResult:
  """`fuse_matches` vmapped over a leading batch axis of B trajectories of equal length.

  Args: `[B, N - 1, 3]`, `[B, N, 3]`, `[B, N]`, `[B, 3]`; params shared.

  Its gradient is `fuse_matches`' of each trajectory (vmap runs both sides of the solver's
  branches; each side is safe to differentiate).
  """
  return jax.vmap(lambda i, t, h, o: fuse_matches(i, t, h, o, params, mode))(
      increments, targets, has_match, origin)


@functools.partial(jax.jit, static_argnames=("mode",))
def fuse_places(increments, obs_nodes, obs_probs, graph: placefilter.PlaceGraph, origin,
                params: FusionParams, mode: str = "default",
                obs_relative=None) -> tuple[FusionResult, matching.Matches]:
  """The whole fusion from detections, jitted: place filter (default mode) or delta, then solve.

  Args:
    increments: `[N - 1, 3]`; obs_nodes: `[N, M]` int node indices (-1: none); obs_probs:
      `[N, M]` (see `placefilter.observations_from_probs` / `observations_from_detections`);
    graph: `placefilter.build_graph` of the nodes (in the frame of `origin`); origin: `[3]`.
    obs_relative: optional `[N, M, 3]` the query's pose in each detected node's frame where the
      detection was verified, NaN where not (metric detections; default mode only).

  Returns:
    `(FusionResult, Matches)`: the fused trajectory and the per-frame matches it used.

  Gradients: the poses are differentiable with respect to `increments`, `obs_probs` (through
  `observations_from_probs`, the dense probabilities), `obs_relative` (its finite rows) and the
  float `FusionParams` fields, as in `fuse_matches`. The probabilities reach the poses through
  the place filter's belief, which makes the match weights; the filter's decisions carry no
  gradient: the argmax that picks the matched node and its direction (so the target), the
  `filter_confidence` gate, the tracking-failure threshold (`tracking.fix_increments`) and the
  paper mode's delta rule (its poses do not depend on the probabilities).
  """
  if mode == "paper":
    ok = obs_nodes[:, 0] >= 0
    p = jnp.where(ok, obs_probs[:, 0], 0.0)
    node = jnp.where(ok, obs_nodes[:, 0], 0)
    has = ok & (p >= params.delta)
    m = matching.Matches(graph.poses[node], has, p, jnp.where(has, node, -1), has.astype(p.dtype))
    return fuse_matches(increments, m.targets, has, origin, params, mode), m
  # The odometry's tracking failures are replaced before the filter and the solver see them.
  increments, failed = tracking.fix_increments(increments, params)
  m = placefilter.filter_places(increments, obs_nodes, obs_probs, graph, origin, params,
                                smooth=params.filter_smooth, obs_relative=obs_relative)
  return fuse_matches(increments, m.targets, m.weight, origin, params, mode,
                      certainty=m.probability, failed=failed, metric=m.metric), m


def prepare_inputs(increments, node_poses, *, place_probs=None, detections=None, origin=None,
                   params: FusionParams = FusionParams(), mode: str = "default"):
  """Validates `fuse_offline`'s inputs and extracts the per-frame detections (numpy, no jit).

  Returns:
    `(increments [N - 1, 3] float64, nodes [K, 3] float64, obs_nodes [N, M] int32,
    obs_probs [N, M] float32, origin [3] float64, obs_relative)`; `M = params.filter_top` (1 in
    the paper mode: its rule looks at the best node only); `obs_relative` `[N, M, 3]` float32
    for metric detections (NaN where not verified), else None.

  Raises:
    FusionInputError: for any malformed input (never another exception for array inputs).
  """
  _check_mode(mode)
  try:
    params.validate()
  except ValueError as e:
    raise FusionInputError(None, str(e), key="params") from None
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
  if place_probs is not None and detections is not None:
    raise FusionInputError(None, "pass place_probs or detections, not both", key="place_probs")
  top = 1 if mode == "paper" else params.filter_top
  obs_relative = None
  if place_probs is not None:
    probs = inputs.check_probabilities(place_probs, n, nodes.shape[0])
    obs_nodes, obs_probs = placefilter.observations_from_probs(probs, top)
    obs_nodes, obs_probs = np.asarray(obs_nodes), np.asarray(obs_probs, np.float32)
  else:
    if detections is None:
      fi, ni, p = np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
    else:
      if not isinstance(detections, (tuple, list)) or len(detections) not in (3, 4):
        raise FusionInputError(None, "must be (frame_index, node_index, probabilities[, "
                               "relative])", key="detections")
      fi, ni, p = inputs.check_detections(*detections[:3], n, nodes.shape[0])
      if len(detections) == 4 and mode == "default":
        obs_relative = inputs.check_relative(detections[3], len(fi))
    obs = placefilter.observations_from_detections(fi, ni, p, n, top, relative=obs_relative)
    obs_nodes, obs_probs = obs[:2]
    obs_relative = obs[2] if obs_relative is not None else None
  return inc, nodes, obs_nodes, obs_probs, origin, obs_relative


def to_local(poses, origin):
  """World poses `[..., 3]` -> the frame of `origin` `[3]` (float64)."""
  return geometry.between_np(np.broadcast_to(origin, np.shape(poses)), poses)


def fuse_offline(increments, node_poses, *, place_probs=None, detections=None, origin=None,
                 params: FusionParams = FusionParams(), mode: str = "default") -> FusionResult:
  """Fuses a whole sequence's VO with place recognition: the entry point for any pipeline.

  Args:
    increments: `[N - 1, 3]` VO increments `(dx_m, dy_m, dyaw_rad)`, row i from frame i to
      frame i + 1 in frame i's axes (`geometry.increments_np` of an absolute VO trajectory, or
      VONet's decoded predictions).
    node_poses: `[K, 3]` poses of the topological map's nodes (LocNet's classes), world frame.
    place_probs: `[N, K]` per-frame node probabilities in [0, 1] (LocNet's softmax), or
    detections: `(frame_index [D], node_index [D], probabilities [D])`, sparse rows (row
      indices into frames and nodes), optionally with `relative [D, 3]` after them: metric
      detections, the query's pose in the node's frame where the detection was verified
      against the node's key-frame, NaN rows where not (the default mode's match target is
      then that pose). Exactly one of the two, or neither (pure VO).
    origin: `[3]` the pose of frame 0 in the map's frame (zeros by default). It is fixed.
    params: `FusionParams` (the defaults are the default mode's values).
    mode: "default" (tracking-failure check, place filter, robust cost, calibration,
      re-localization) or "paper".

  Returns:
    `FusionResult` of numpy arrays: `poses` `[N, 3]` float64 (the VO increments plus the
    solved corrections, chained from `origin` in float64), `filtered` `[N, 3]`, `accepted`
    `[N]` bool, `increments` `[N - 1, 3]`, `scale` `[N]`.

  Raises:
    FusionInputError: NaN/inf, wrong shapes, probabilities outside [0, 1], indices out of range,
      parameters out of range.

  >>> import numpy as np
  >>> inc = np.tile([1.0, 0.0, 0.0], (9, 1))
  >>> nodes = np.array([[5.0, 1.0, 0.0]])
  >>> probs = np.zeros((10, 1)); probs[5] = 1.0
  >>> r = fuse_offline(inc, nodes, place_probs=probs, params=FusionParams(window=8, stride=4))
  >>> r.poses.shape, bool(r.accepted[5]), bool(0.0 < r.poses[5, 1] < 1.0)
  ((10, 3), True, True)
  """
  inc, nodes, obs_nodes, obs_probs, origin, obs_relative = prepare_inputs(
      increments, node_poses, place_probs=place_probs, detections=detections, origin=origin,
      params=params, mode=mode)
  n = inc.shape[0] + 1
  if len(nodes) == 0:
    nodes = np.zeros((1, 3))
    obs_nodes = np.full_like(obs_nodes, -1)
    obs_relative = None
  graph = placefilter.build_graph(to_local(nodes, origin), params.filter_neighbours)
  inc32 = jnp.asarray(inc, jnp.float32)
  out, _ = fuse_places(inc32, jnp.asarray(obs_nodes), jnp.asarray(obs_probs), graph,
                       jnp.zeros(3, jnp.float32), params, mode,
                       None if obs_relative is None else jnp.asarray(obs_relative))
  fused_inc = np.asarray(out.increments)
  if not np.isfinite(fused_inc).all() or not np.isfinite(np.asarray(out.filtered)).all():
    raise NumericalError("the fusion produced non-finite poses; check the odometry weights "
                         "and the learning rate")
  # VO plus the solver's correction, so an untouched increment is the VO's to the last bit.
  delta = (fused_inc - np.asarray(inc32)).astype(np.float64)
  final_inc = inc + delta
  poses = geometry.accumulate_np(final_inc, origin)
  filtered = geometry.compose_np(np.broadcast_to(origin, (n, 3)),
                                 np.asarray(out.filtered, np.float64))
  return FusionResult(poses, filtered, np.asarray(out.accepted), final_inc,
                      np.asarray(out.scale, np.float64))
