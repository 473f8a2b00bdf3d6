"""The topometric cost C = F + B + lambda * S + O of Section 3.3, as differentiable JAX functions.

At time t the window holds the poses x_{t-t_w} .. x_t. x_{t-t_w} is the *anchor*, the last pose
that already left the optimisation (fixed); the t_w poses after it are free. A pose tau whose
frame has a match (from the place filter, `jtopo.topometric.placefilter`) has a target n_tau and
a weight c_tau in (0, 1], the filter's belief mass.

* F (forward) and B (backward): the paper's pulls of the newest pose and of the earlier window
  poses to their nodes, B's weights decaying as `exp(-lambda_tr (t - tau))` and
  `exp(-lambda_theta (t - tau))`. Each residual is whitened by the match's standard deviation
  (`place_sigma_m`; `place_sigma_yaw_rad` for the yaw: a node's yaw is the mapping run's
  heading, a prior on the query's heading as good as the query's heading jitter; a *metric*
  match, whose target is the query's own pose measured against the node's key-frame, has the
  smaller `metric_sigma_m` and `metric_sigma_yaw_rad`) and passed
  through a Cauchy kernel `rho(r^2) = s^2 log(1 + r^2 / s^2)` (`s = robust_scale`): a match
  several sigmas off pulls less and less, so no gate is needed.
* S (smoothness): `||(I - H) D||^2`, H the LOESS smoother of `jtopo.topometric.loess` (tricube,
  local quadratic) over the window's translations and D the correction of the translations with
  respect to the VO chain (anchor included, where it is 0). S smooths the correction the matches
  make, as the paper's LOESS blend does, without bending the odometry's own shape; with no match
  every term is 0 at the VO, which the fusion then returns unchanged.
* O (odometry, our addition; the paper "propagates" the correction through the VO instead):
  `sum_tau rho(w_tr ||between(x_{tau-1}, x_tau)^tr - u_tau^tr||^2)
   + rho(w_theta |between(x_{tau-1}, x_tau)^theta - u_tau^theta|^2)` over the window's
  increments, u_tau being the (calibrated) VO increments and rho the Cauchy kernel of
  `odo_robust_scale` (the identity where it is inf: the negative log-likelihood of Gaussian VO
  errors). Visual odometry that loses track reports jumps of metres and turns that are not
  there; under the kernel such a step costs little to correct, so the matches can undo it.

Angles enter only through `geometry.angle_diff`, so no term jumps where a yaw crosses +-pi.

>>> import jax.numpy as jnp
>>> params = FusionParams(window=8, stride=4)
>>> w = Window.empty(jnp.zeros(3), params.window)
>>> poses = chain(w.anchor, jnp.array([[1.0, 0, 0]] * 8))
>>> float(odometry_term(w.anchor, poses, jnp.array([[1.0, 0, 0]] * 8), 20.0, 4e3))
0.0
>>> round(float(cauchy(jnp.float32(9.0), 3.0)), 4)  # 9 log 2: a 3-sigma residual counts 6.2
6.2383
"""

from __future__ import annotations

import dataclasses
import functools
import math

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from jtopo import geometry
from jtopo.topometric import loess

Array = jax.Array


def _param(default, help_text: str, static: bool = False, **checks):
  """A `FusionParams` field: its default, a help text and its valid range (`lo`, `hi`, ...)."""
  meta = {"help": help_text, **checks}
  return flax.struct.field(pytree_node=not static, default=default, metadata=meta)


# The window's LOESS matrix and its Gram matrix are [t_w + 1, t_w + 1, 3] and a solve costs
# O(t_w^2) a frame: about ten times the paper's 96 frames is the most a window holds.
MAX_WINDOW = 1024
# The largest traced parameter: float32 holds 3.4e38, and the cost multiplies parameters with
# squared residuals and with each other.
FLOAT32_PARAM_LIMIT = 1e30


@flax.struct.dataclass
class FusionParams:
  """Parameters of the topometric fusion (floats are traced: changing them does not recompile).

  Each field carries its help text and valid range in its metadata (`dataclasses.fields`), from
  which `validate` checks a setting and `experiments.fuse` makes its flags.

  Paper parameters (Section 3.3): `delta`, `window` (t_w), `lambda_tr`, `lambda_theta` (B's
  decay per frame), `lambda_smooth` (lambda of S), `span` (LOESS). The odometry term O:
  `odo_weight_tr`, `odo_weight_theta`. The default mode's place terms, place filter
  (`jtopo.topometric.placefilter`), odometry calibration and re-localization: the other fields.
  The paper mode uses the paper parameters only.
  """
  delta: float = _param(0.5, "probability above which a detection is a confident match "
                        "(paper mode)", lo=0.0, hi=1.0)
  lambda_tr: float = _param(0.02, "decay per frame of B's translation weights", lo=0.0)
  lambda_theta: float = _param(0.02, "decay per frame of B's yaw weights", lo=0.0)
  lambda_smooth: float = _param(0.1, "weight lambda of the LOESS smoothness term S", lo=0.0)
  odo_weight_tr: float = _param(100.0, "O's weight of one VO step's translation error [1/m^2]",
                                lo=0.0, open_lo=True)
  odo_weight_theta: float = _param(4.0e3, "O's weight of one VO step's yaw error [1/rad^2]",
                                   lo=0.0, open_lo=True)
  odo_robust_scale: float = _param(1.0, "Cauchy kernel scale of O's whitened step "
                                   "errors, in standard deviations (inf: Gaussian)", lo=0.0,
                                   hi=1e6, open_lo=True, allow_inf=True)
  odo_failure_factor: float = _param(4.0, "a VO step this many times the typical step is a "
                                     "tracking failure, replaced by the typical step straight "
                                     "ahead (inf: off)", lo=1.0, open_lo=True, allow_inf=True)
  place_sigma_m: float = _param(1.0, "standard deviation of a match's position [m]", lo=0.0,
                                open_lo=True)
  place_sigma_yaw_rad: float = _param(0.1, "standard deviation of a node's yaw as the query's "
                                      "heading [rad]", lo=0.0, open_lo=True)
  metric_sigma_m: float = _param(0.3, "standard deviation of a metric match's position (a "
                                 "detection verified against its key-frame) [m]", lo=0.0,
                                 open_lo=True)
  metric_sigma_yaw_rad: float = _param(0.05, "standard deviation of a metric match's heading "
                                       "[rad]", lo=0.0, open_lo=True)
  metric_probability: float = _param(0.9, "place filter: probability a verified detection "
                                     "counts as, at least", lo=0.0, hi=1.0)
  metric_node_weight: float = _param(0.3, "factor on the weight of a match that is not "
                                     "verified where the detections are metric (their "
                                     "verification failed)", lo=0.0, hi=1.0)
  robust_scale: float = _param(3.0, "Cauchy kernel scale of the place terms, in standard "
                               "deviations", lo=0.0, hi=1e6, open_lo=True)
  filter_obs_gain: float = _param(30.0, "place filter: likelihood gain of a detection "
                                  "(1 + gain * probability)", lo=0.0)
  filter_obs_sigma: float = _param(0.7, "place filter: blur of a detection over neighbouring "
                                   "nodes, in node spacings", lo=0.0, open_lo=True)
  filter_reverse_evidence: float = _param(0.3, "place filter: share of a detection's evidence "
                                          "for the node travelled the other way", lo=0.0,
                                          hi=1.0)
  filter_motion_sigma_m: float = _param(0.5, "place filter: motion noise [m]", lo=0.0,
                                        open_lo=True)
  filter_heading_sigma_rad: float = _param(0.5, "place filter: heading noise of a motion "
                                           "update [rad]", lo=0.0, open_lo=True)
  filter_scale_sigma: float = _param(0.3, "place filter: motion noise per metre travelled "
                                     "(odometry scale error)", lo=0.0)
  filter_floor: float = _param(1e-3, "place filter: belief share spread over the whole map at "
                               "each motion update (re-localization)", lo=0.0, hi=1.0,
                               open_hi=True)
  filter_confidence: float = _param(0.5, "place filter: belief mass near the best node that "
                                    "makes a match", lo=0.0, hi=1.0)
  filter_radius: float = _param(1.5, "place filter: radius of a match's nodes, in node "
                                "spacings", lo=0.0, open_lo=True)
  filter_init_sigma_m: float = _param(5.0, "place filter: spread of the start belief around "
                                      "the origin [m] (inf: unknown start)", lo=0.0,
                                      open_lo=True, allow_inf=True)
  calib_rate: float = _param(0.2, "gain of the online odometry scale estimate per window solve "
                             "(0: off)", lo=0.0, hi=1.0)
  calib_yaw_rate: float = _param(0.0, "gain of the online odometry yaw-bias estimate per "
                                 "window solve (0: off)", lo=0.0, hi=1.0)
  reset_m: float = _param(8.0, "a confident match this far from the estimate re-localizes "
                          "the window [m]", lo=0.0, open_lo=True, allow_inf=True)
  reset_yaw_rad: float = _param(1.0, "a near-certain match farther than this from the "
                                "estimate's heading disagrees with it, as one beyond reset_m "
                                "does [rad]", lo=0.0)
  reset_confidence: float = _param(0.9, "belief mass a re-localizing match needs", lo=0.0,
                                   hi=1.0)
  reset_persist_m: float = _param(5.0, "far near-certain matches must go on for this travel "
                                  "before they re-localize [m] (0: at the first)", lo=0.0)
  learning_rate: float = _param(1.0, "factor on the sgd rate derived from the window's "
                                "curvature", lo=0.0, hi=100.0, open_lo=True)
  window: int = _param(96, "t_w, free poses in the sliding window", static=True, lo=2,
                       hi=MAX_WINDOW)
  stride: int = _param(24, "frames between two window solves (divides window)", static=True,
                       lo=1)
  iterations: int = _param(8, "gradient steps per window solve", static=True, lo=0,
                           hi=10_000)
  method: str = _param("sgd", "window solver", static=True, choices=("sgd", "lbfgs"))
  memory_size: int = _param(8, "L-BFGS memory", static=True, lo=1, hi=1000)
  linesearch_steps: int = _param(8, "L-BFGS zoom line-search steps", static=True, lo=1,
                                 hi=1000)
  span: float = _param(0.75, "LOESS span over the t_w + 1 window points", static=True, lo=0.0,
                       hi=1.0, open_lo=True)
  filter_neighbours: int = _param(24, "place filter: neighbours kept per state (node and "
                                  "direction)", static=True, lo=2)
  filter_top: int = _param(8, "place filter: detections kept per frame", static=True, lo=1)
  filter_smooth: bool = _param(False, "place filter: forward-backward smoothing (offline only; "
                               "the streaming localizer is causal)", static=True)

  def validate(self) -> "FusionParams":
    """Raises ValueError naming the field for a setting out of its range; returns self.

    Traced fields (inside `jit`) are not checked.
    """
    for f in dataclasses.fields(self):
      v = getattr(self, f.name)
      meta = f.metadata
      if isinstance(v, jax.core.Tracer) or not meta:
        continue
      if "choices" in meta:
        if v not in meta["choices"]:
          raise ValueError(f"{f.name}: must be one of {list(meta['choices'])}, got {v!r}")
        continue
      if isinstance(f.default, bool):
        if not isinstance(v, (bool, np.bool_)):
          raise ValueError(f"{f.name}: must be true or false, got {v!r}")
        continue
      if isinstance(f.default, int):
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)):
          raise ValueError(f"{f.name}: must be an integer, got {v!r}")
      if isinstance(v, (str, bytes, bool, np.bool_)):
        raise ValueError(f"{f.name}: must be a number, got {v!r}")
      try:
        x = float(np.asarray(v))
      except (TypeError, ValueError):
        raise ValueError(f"{f.name}: must be a number, got {v!r}") from None
      if math.isnan(x) or (math.isinf(x) and not meta.get("allow_inf")):
        raise ValueError(f"{f.name}: must be a finite number, got {x:g}")
      if (f.metadata.get("pytree_node", True) and math.isfinite(x)
          and abs(x) > FLOAT32_PARAM_LIMIT):
        # Traced parameters are float32: beyond this, products with them overflow to inf.
        raise ValueError(f"{f.name}: must be at most {FLOAT32_PARAM_LIMIT:g} in magnitude "
                         f"(the fusion computes in float32), got {x:g}")
      lo, hi = meta.get("lo"), meta.get("hi")
      bad_lo = lo is not None and (x < lo or (meta.get("open_lo") and x == lo))
      off = x == math.inf  # allowed (allow_inf): the term is off, whatever its finite range
      bad_hi = hi is not None and not off and (x > hi or (meta.get("open_hi") and x == hi))
      if bad_lo or bad_hi:
        left = "(" if meta.get("open_lo") else "["
        right = ")" if meta.get("open_hi") or hi is None else "]"
        also = " or inf" if meta.get("allow_inf") and hi is not None else ""
        raise ValueError(f"{f.name}: must be in {left}{lo:g}, "
                         f"{'inf' if hi is None else format(hi, 'g')}{right}{also}, got {x:g}")
    if self.window % self.stride:
      raise ValueError(f"stride: must divide window {self.window}, got {self.stride}")
    loess.num_neighbours(self.window + 1, self.span)
    return self


@flax.struct.dataclass
class Window:
  """The data of one sliding window of t_w free poses after a fixed anchor.

  Attributes:
    anchor: `[3]` the fixed pose x_{t-t_w} before the window.
    increments: `[t_w, 3]` VO increments u_tau; row k links window pose k-1 (the anchor for
      k = 0) to pose k.
    targets: `[t_w, 3]` match targets n_tau (anything where unmatched).
    weights: `[t_w]` the match weight c_tau in [0, 1] (0 where unmatched).
    valid: `[t_w]` 1 for real frames, 0 for the slots before the first frame.
    failed: `[t_w]` 1 where the VO step was a tracking failure (`jtopo.topometric.tracking`,
      replaced in `increments`), or None where the caller does not say.
    metric: `[t_w]` 1 where the match is metric (its target is the verified pose of the query,
      `metric_sigma_*`), 0 where it is a node's pose (`place_sigma_*`); None: all nodes.
  """
  anchor: Array
  increments: Array
  targets: Array
  weights: Array
  valid: Array
  failed: Array | None = None
  metric: Array | None = None

  @classmethod
  def empty(cls, origin, window: int) -> "Window":
    """A window of `window` virtual slots sitting at `origin` (the start of a trajectory)."""
    origin = jnp.asarray(origin)
    zeros = jnp.zeros((window, 3), origin.dtype)
    none = jnp.zeros((window,), origin.dtype)
    return cls(origin, zeros, zeros, none, none, none, none)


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


def cauchy(sq, scale):
  """The Cauchy (Lorentzian) kernel `scale^2 log(1 + sq / scale^2)` of a squared residual.

  Equal to `sq` for small residuals; its influence `d rho / d r` peaks at `r = scale` and falls
  as `1 / r` beyond, so a far outlier barely moves the solution.
  """
  s2 = jnp.square(scale)
  return s2 * jnp.log1p(sq / s2)


def robust_square(sq, scale):
  """`cauchy(sq, scale)`, or `sq` itself where `scale` is inf (traced: no recompilation)."""
  finite = jnp.isfinite(scale)
  return jnp.where(finite, cauchy(sq, jnp.where(finite, scale, 1.0)), sq)


def decay_weights(weights, lambda_tr, lambda_theta):
  """Per-pose weights of F and B: `weights * exp(-lambda (t - tau))`, `[W]` -> two `[W]`.

  The last row (tau = t) has age 0: its weights are F's; the others are B's.
  """
  age = jnp.arange(weights.shape[0] - 1, -1, -1, dtype=weights.dtype)
  return weights * jnp.exp(-lambda_tr * age), weights * jnp.exp(-lambda_theta * age)


def place_terms(poses, targets, weight_tr, weight_theta, params: FusionParams, metric=None):
  """F + B of the default mode, robust: `[W, 3]` poses and targets, `[W]` per-pose weights.

  `sum_tau a_tau rho(||x_tau^tr - n_tau^tr||^2 / sigma_tr^2)
   + b_tau rho(|x_tau^theta - n_tau^theta|^2 / sigma_theta^2)`, rho the Cauchy kernel; the
  sigmas are `metric_sigma_*` where `metric` `[W]` is 1, else `place_sigma_*`.
  """
  sq_tr, sq_theta = _node_errors(poses, targets)
  sigma_tr, sigma_theta = params.place_sigma_m, params.place_sigma_yaw_rad
  if metric is not None:
    sigma_tr = jnp.where(metric > 0, params.metric_sigma_m, sigma_tr)
    sigma_theta = jnp.where(metric > 0, params.metric_sigma_yaw_rad, sigma_theta)
  r_tr = sq_tr / jnp.square(sigma_tr)
  r_theta = sq_theta / jnp.square(sigma_theta)
  return jnp.sum(weight_tr * cauchy(r_tr, params.robust_scale)
                 + weight_theta * cauchy(r_theta, params.robust_scale))


def match_terms(poses, targets, weight_tr, weight_theta):
  """The paper's F + B with precomputed per-pose weights (`decay_weights`), unit variances."""
  sq_tr, sq_theta = _node_errors(poses, targets)
  return jnp.sum(weight_tr * sq_tr + weight_theta * sq_theta)


def forward_term(pose, target, weight):
  """The paper's F = weight * (||x_t^tr - n_t^tr||^2 + |x_t^theta - n_t^theta|^2), `[3]` each."""
  sq_tr, sq_theta = _node_errors(pose, target)
  return weight * (sq_tr + sq_theta)


def backward_term(poses, targets, weights, lambda_tr, lambda_theta):
  """The paper's B over earlier window poses `[M, 3]` (the last row is t - 1, the first t - M).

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


@jax.custom_jvp
def gram_form(columns, gram):
  """`sum_c x_c^T G x_c` over the rows x_c of `columns` `[c, n]`, `G` `[n, n]` symmetric.

  The smoothness term of a window whose slots are all valid is this form of its translation
  corrections with `window_gram` (`||(I - H) D||^2 = tr(D^T (I - H)^T (I - H) D)`): one product
  by G instead of H's product forward and its transpose backward. The product is a fused
  multiply-reduce over `[c, n, n]`, which XLA:CPU runs several times faster than a dot with two
  columns; its input is materialised first, so XLA does not fuse (and repeat) the computation
  of the corrections into each of its `n` rows.
  """
  return jnp.sum(columns * _gram_product(columns, gram))


def _gram_product(columns, gram):
  columns = jax.lax.optimization_barrier(columns)
  return jnp.sum(columns[:, :, None] * gram[None], axis=1)


def _gram_form_jvp(primals, tangents):
  columns, gram = primals
  d_columns, d_gram = tangents
  g_cols = _gram_product(columns, gram)
  out = jnp.sum(columns * g_cols)
  d_out = jnp.zeros_like(out)
  if not isinstance(d_columns, jax.custom_derivatives.SymbolicZero):
    d_out = d_out + 2.0 * jnp.sum(g_cols * d_columns)
  if not isinstance(d_gram, jax.custom_derivatives.SymbolicZero):
    d_out = d_out + jnp.sum(columns * _gram_product(columns, d_gram))
  return out, d_out


gram_form.defjvp(_gram_form_jvp, symbolic_zeros=True)


def odometry_term(anchor, poses, increments, weight_tr, weight_theta, mask=None,
                  robust_scale=float("inf")):
  """O = sum_tau rho(w_tr ||between(x_{tau-1}, x_tau)^tr - u_tau^tr||^2) + rho(w_theta |...|^2).

  Args:
    anchor: `[3]` the pose before `poses[0]`.
    poses: `[W, 3]`; increments: `[W, 3]` the VO increments u; mask: optional `[W]`.
    robust_scale: the Cauchy scale of rho in standard deviations (`robust_square`); inf (the
      default here) makes O the plain weighted sum of squares.
  """
  before = jnp.concatenate([anchor[None], poses[:-1]], axis=0)
  rel = geometry.between(before, poses)
  sq = (robust_square(weight_tr * jnp.sum((rel[:, :2] - increments[:, :2]) ** 2, axis=-1),
                      robust_scale)
        + robust_square(weight_theta * geometry.angle_diff(rel[:, 2], increments[:, 2]) ** 2,
                        robust_scale))
  return jnp.sum(sq if mask is None else mask * sq)


@functools.lru_cache(maxsize=32)
def _window_smoother_np(window: int, span: float) -> np.ndarray:
  return loess.smoother_matrix(np.arange(window + 1, dtype=np.float64), span)


def window_smoother(params: FusionParams, dtype=jnp.float32):
  """The LOESS matrix `[t_w + 1, t_w + 1]` over the window indices (anchor first), a constant."""
  return jnp.asarray(_window_smoother_np(params.window, params.span), dtype)


@functools.lru_cache(maxsize=32)
def _window_gram_np(window: int, span: float) -> np.ndarray:
  a = np.eye(window + 1) - _window_smoother_np(window, span)
  return (a.T @ a)[1:, 1:]


def window_gram(params: FusionParams, dtype=jnp.float32):
  """`[(I - H)^T (I - H)]` without the anchor's row and column, `[t_w, t_w]`, a constant.

  S of a window whose slots are all valid is `gram_form(D^T, window_gram(params))`, D `[t_w, 2]`
  the free poses' translation corrections (the anchor's is 0).
  """
  return jnp.asarray(_window_gram_np(params.window, params.span), dtype)


def cost_terms(poses, window: Window, params: FusionParams, H=None):
  """The terms of the default mode's C for window poses `[t_w, 3]`: F, B, S, O and total.

  total = F + B + lambda_smooth * S + O; F and B are robust and whitened (`place_terms`), O
  robust with `odo_robust_scale`.
  """
  if H is None:
    H = window_smoother(params, poses.dtype)
  a, b = decay_weights(window.weights, params.lambda_tr, params.lambda_theta)
  metric = window.metric
  f = place_terms(poses[-1:], window.targets[-1:], a[-1:], b[-1:], params,
                  None if metric is None else metric[-1:])
  bb = place_terms(poses[:-1], window.targets[:-1], a[:-1], b[:-1], params,
                   None if metric is None else metric[:-1])
  s = correction_smoothness(window, poses, H)
  o = odometry_term(window.anchor, poses, window.increments, params.odo_weight_tr,
                    params.odo_weight_theta, window.valid, params.odo_robust_scale)
  return {"F": f, "B": bb, "S": s, "O": o, "total": f + bb + params.lambda_smooth * s + o}


def correction_smoothness(window: Window, poses, H):
  """S of the window: the LOESS residual of the translation corrections w.r.t. the VO chain."""
  vo = chain(window.anchor, window.increments)
  dev = jnp.concatenate([jnp.zeros((1, 2), poses.dtype), poses[:, :2] - vo[:, :2]], axis=0)
  s_mask = jnp.concatenate([jnp.ones((1,), poses.dtype), window.valid])
  return smoothness_term(dev, H, s_mask)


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
