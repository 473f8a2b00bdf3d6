"""Re-localization of the sliding window: a rigid move onto persistent, near-certain matches.

After a kidnapping, a long drift or an odometry tracking failure that turned the estimate, no
small correction of the window can reach the truth. `relocalize` watches the new frames'
matches and, once far matches have persisted, moves the window's free poses rigidly onto the
matches' path (`rigid_fit`), or onto one far match whose heading agrees.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jtopo import geometry
from jtopo.topometric.cost import FusionParams, Window

_MAX_RELOCALIZE_TURN = 2.0  # rad, without a tracking failure


def rigid_fit(src, dst, weights, iterations: int = 3, scale_m: float = 2.0):
  """The rigid move `T` `[3]` with `compose(T, src) ≈ dst` in position, robust and weighted.

  `src`, `dst` `[W, 2]` positions, `weights` `[W]` >= 0. Weighted 2-D Procrustes (closed form),
  refitted `iterations` times with Cauchy weights `1 / (1 + (r / scale_m)^2)` on the residuals
  r, so a few wrong pairs move little. Where the weighted points spread less than a metre the
  rotation is not determined and `T` is a translation.

  >>> src = jnp.array([[0.0, 0.0], [2.0, 0.0], [4.0, 0.0]])
  >>> T = rigid_fit(src, jnp.array([[1.0, 1.0], [1.0, 3.0], [1.0, 5.0]]), jnp.ones(3))
  >>> [round(float(v), 4) for v in T]
  [1.0, 1.0, 1.5708]
  """
  def fit(w):
    total = jnp.maximum(jnp.sum(w), 1e-9)
    cs = jnp.sum(w[:, None] * src, axis=0) / total
    cd = jnp.sum(w[:, None] * dst, axis=0) / total
    a, b = src - cs, dst - cd
    spread_sq = jnp.sum(w * jnp.sum(a * a, axis=-1)) / total
    cos_part = jnp.sum(w * (a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1]))
    sin_part = jnp.sum(w * (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]))
    # arctan2's gradient at (0, 0) is 0 / 0: the unused branch sees (0, 1) instead.
    turn = (spread_sq >= 1.0) & ((sin_part != 0) | (cos_part != 0))
    theta = jnp.where(turn, jnp.arctan2(jnp.where(turn, sin_part, 0.0),
                                        jnp.where(turn, cos_part, 1.0)), 0.0)
    c, s = jnp.cos(theta), jnp.sin(theta)
    t = cd - jnp.stack([c * cs[0] - s * cs[1], s * cs[0] + c * cs[1]])
    return jnp.stack([t[0], t[1], theta])

  T = fit(weights)
  for _ in range(iterations):
    moved = geometry.compose(T, jnp.concatenate([src, jnp.zeros_like(src[:, :1])], -1))[:, :2]
    r2 = jnp.sum(jnp.square(moved - dst), axis=-1)
    T = fit(weights / (1.0 + r2 / scale_m ** 2))
  return T


def relocalize(window: Window, z, poses, predicted, targets, weights, step_m, far_run_m,
                params: FusionParams):
  """Moves the window rigidly onto far, near-certain matches that have persisted, if any.

  Returns `(window, z, poses, predicted, reset, far_run_m)`. A new frame's match is near when
  its weight is >= `reset_confidence`, its target is within `reset_m` of its prediction and
  within `reset_yaw_rad` of its heading; a near-certain match that is not near is far (the
  odometry lost the position, or the heading, as where visual odometry stops tracking and
  turns the estimate around). Far matches must go on for `reset_persist_m` of travel
  (`step_m` `[s]`, the new frames' steps), with no near match between them: a recogniser that
  is wrong with confidence for a few metres then moves nothing. Then the free poses and
  predictions are moved by the rigid `T` that best fits the window's matches in position
  (`rigid_fit`, by their weights, the newer matches weighing more), the first window
  increment taking the jump: the heading of the move comes from the matches' path, not from
  one node's yaw (the mapping run's heading there). The fit is used only when it explains the
  matches' positions far better than the estimate, agrees with most of their headings after
  the move, and turns by at most `_MAX_RELOCALIZE_TURN` unless the window holds a tracking
  failure (a step four times its median). Otherwise a far match whose heading agrees moves
  the window onto itself (`target ⊖ prediction`), and anything else moves nothing.
  """
  s = predicted.shape[0]
  err = geometry.safe_norm(predicted[:, :2] - targets[:, :2])
  turn = jnp.abs(geometry.angle_diff(targets[:, 2], predicted[:, 2]))
  sure = weights >= params.reset_confidence
  near = sure & (err <= params.reset_m) & (turn <= params.reset_yaw_rad)
  far = sure & ~near
  # A far match whose heading agrees may also move the window alone (onto itself).
  lone = far & (err > params.reset_m) & (turn <= params.reset_yaw_rad)

  def count(run, xs):
    f, n, d = xs
    run = jnp.where(n, 0.0, jnp.where(f | (run > 0), run + d, 0.0))
    return run, f & (run >= params.reset_persist_m)

  far_run_m, fire = jax.lax.scan(count, far_run_m, (far, near, step_m.astype(far_run_m.dtype)))
  reset = jnp.any(fire)
  far_run_m = jnp.where(reset, 0.0, far_run_m)
  frames = jnp.arange(s)
  k_lone = jnp.max(jnp.where(fire & lone, frames, -1))

  def move(args):
    window, z, poses, predicted = args
    t_w = window.weights.shape[0]
    both = jnp.concatenate([poses, predicted])
    fit_w = window.weights * window.valid * jnp.exp(-(t_w - 1 - jnp.arange(t_w)) / (0.5 * t_w))
    T = rigid_fit(both[:, :2], window.targets[:, :2], fit_w)
    # On a straight corridor a half turn fits the positions nearly as well as none: the
    # recogniser cannot tell the two apart, so large turns need an odometry failure too.
    moved = geometry.compose(T, both)
    misfit = lambda a: jnp.sum(
        fit_w * jnp.log1p(jnp.sum(jnp.square(a[:, :2] - window.targets[:, :2]), -1) / 4.0))
    agree = jnp.abs(geometry.angle_diff(window.targets[:, 2], moved[:, 2])) <= params.reset_yaw_rad
    agree_share = jnp.sum(fit_w * agree) / jnp.maximum(jnp.sum(fit_w), 1e-9)
    # A turn beyond _MAX_RELOCALIZE_TURN needs a tracking failure of the odometry in the
    # window: one the tracking check replaced, or a step four times its median or more.
    steps = geometry.safe_norm(window.increments[:, :2])
    median = jnp.nanmedian(jnp.where(window.valid > 0, steps, jnp.nan))
    failed = jnp.max(jnp.where(window.valid > 0, steps, 0.0)) > 4.0 * median
    if window.failed is not None:
      failed = failed | jnp.any((window.failed * window.valid) > 0)
    fit_ok = ((misfit(moved) < 0.5 * misfit(both)) & (agree_share >= 0.7)
              & (failed | (jnp.abs(T[2]) <= _MAX_RELOCALIZE_TURN)))
    kk = jnp.maximum(k_lone, 0)
    T_lone = geometry.compose(targets[kk], geometry.inverse(predicted[kk]))
    T = jnp.where(fit_ok, T, T_lone)
    # The jump goes into the first real increment (virtual slots before the first frame stay).
    j0 = jnp.argmax(window.valid > 0)
    rows = jnp.arange(poses.shape[0])
    moved = jnp.where((rows >= j0)[:, None], geometry.compose(T, poses), poses)
    prev = jnp.where(j0 > 0, poses[jnp.maximum(j0 - 1, 0)], window.anchor)
    first = geometry.between(prev, moved[j0])
    out = (window.replace(increments=window.increments.at[j0].set(first)), z.at[j0].set(0.0),
           moved, geometry.compose(T, predicted))
    keep = fit_ok | (k_lone >= 0)
    return jax.tree_util.tree_map(lambda new, old: jnp.where(keep, new, old), out, args)

  window, z, poses, predicted = jax.lax.cond(reset, move, lambda a: a,
                                             (window, z, poses, predicted))
  return window, z, poses, predicted, reset, far_run_m
