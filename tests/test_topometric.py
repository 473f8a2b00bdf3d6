"""Tests of jtopo.topometric: LOESS, the cost terms, the solver, streaming, parameters, inputs."""

from __future__ import annotations

import dataclasses
import math

import chex
import hypothesis
import hypothesis.extra.numpy as hnp
import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import enable_x64

from jtopo import geometry
from jtopo.errors import FusionInputError
from jtopo.topometric import (cost, inputs, loess, matching, placefilter, solver, streaming,
                              tracking)
from jtopo.topometric.cost import FusionParams, Window
from tests.conftest import require_shared

# One small configuration shared by the solver tests, so each graph compiles once.
P = FusionParams(window=16, stride=4, iterations=3)
N = 203  # 202 increments: not a multiple of the stride, so every run ends with a flush
UTM = np.array([5e5, 5.4e6, 0.0])  # a georeferenced origin (UTM easting, northing)


def _truth(n=N, seed=0):
  """A gently curving 0.8 m-a-frame ground truth `[n, 3]` (float64)."""
  t = np.arange(n - 1)
  inc = np.stack([np.full(n - 1, 0.8), np.zeros(n - 1), 0.01 * np.sin(t / 30.0)], -1)
  return np.asarray(solver_np_accumulate(inc, np.zeros(3)))


def solver_np_accumulate(inc, origin):
  out = np.empty((len(inc) + 1, 3))
  out[0] = origin
  for i, (dx, dy, dt) in enumerate(inc):
    x, y, t = out[i]
    out[i + 1] = (x + np.cos(t) * dx - np.sin(t) * dy, y + np.sin(t) * dx + np.cos(t) * dy,
                  np.arctan2(np.sin(t + dt), np.cos(t + dt)))
  return out


def _drifted_vo(truth, scale=1.05, yaw_bias_rad=0.002):
  """VO increments with a 5 % scale error and a constant yaw bias."""
  inc = np.asarray(geometry.between(truth[:-1], truth[1:]), np.float64)
  inc[:, 0] *= scale
  inc[:, 2] += yaw_bias_rad
  return inc


def _fuse(inc, targets, has, origin, params=P, mode="default"):
  out = solver.fuse_matches(jnp.asarray(inc, jnp.float32), jnp.asarray(targets, jnp.float32),
                            jnp.asarray(has), jnp.asarray(origin, jnp.float32), params, mode)
  return jax.tree.map(np.asarray, out)


def _err(a, b):
  """Translation errors `[N]` between two trajectories."""
  return np.linalg.norm(np.asarray(a)[..., :2] - np.asarray(b)[..., :2], axis=-1)


def _place_workload():
  """Drifted VO of `_truth()`, nodes every 5th true pose (0.3 m off), dense place probabilities:
  on every 5th frame the right node at 0.9 and every other at 0.02, in between the nearest node
  at 0.6 (detections closer than a node spacing count for a share of their evidence)."""
  truth = _truth()
  inc = _drifted_vo(truth)
  nodes = truth[::5].copy()
  nodes[:, :2] += 0.3
  probs = np.zeros((N, len(nodes)))
  probs[np.arange(N), (np.arange(N) + 2) // 5] = 0.6
  probs[::5, :] = 0.02
  probs[np.arange(0, N, 5), np.arange(len(nodes))] = 0.9
  return truth, inc, nodes, probs


# ----------------------------------------------------------------------------------------------
# LOESS


@pytest.mark.parametrize("n,span,spacing", [(12, 0.75, "even"), (33, 0.5, "even"),
                                            (65, 0.75, "even"), (20, 0.3, "random"),
                                            (40, 1.0, "random")])
def test_loess_matches_cleveland(n, span, spacing):
  from skmisc import loess as skmisc_loess  # a test dependency: never skipped
  rng = np.random.default_rng(n)
  x = np.arange(n, dtype=np.float64) if spacing == "even" else np.sort(rng.uniform(0, 10, n))
  y = np.sin(x / 2.0) + 0.3 * rng.standard_normal(n)
  ref = skmisc_loess.loess(x, y, span=span, degree=2, surface="direct", family="gaussian")
  ref.fit()
  H = loess.smoother_matrix(x, span)
  np.testing.assert_allclose(H @ y, ref.outputs.fitted_values, atol=1e-6)


def test_loess_jax_path_equals_numpy_path():
  x = np.sort(np.random.default_rng(0).uniform(0, 10, 17))
  H_jax = jax.jit(lambda x: loess.smoother_matrix(x, 0.5))(jnp.asarray(x, jnp.float32))
  np.testing.assert_allclose(np.asarray(H_jax), loess.smoother_matrix(x, 0.5), atol=2e-3)


def test_loess_keeps_quadratics_and_rejects_tiny_spans():
  x = np.arange(20.0)
  y = 1.0 - 0.3 * x + 0.05 * x**2
  H = loess.smoother_matrix(x, 0.5)
  np.testing.assert_allclose(H @ y, y, atol=1e-9)
  np.testing.assert_allclose(H.sum(axis=1), 1.0, atol=1e-12)
  with pytest.raises(ValueError, match="points per local fit"):
    loess.smoother_matrix(np.arange(5.0), 0.6)
  with pytest.raises(ValueError, match="span"):
    loess.smoother_matrix(x, 1.5)


# ----------------------------------------------------------------------------------------------
# The cost terms, by hand


def test_forward_term_by_hand():
  f = cost.forward_term(jnp.array([1.0, 2.0, 0.1]), jnp.array([0.0, 0.0, -0.1]), 2.0)
  assert float(f) == pytest.approx(2.0 * (1.0 + 4.0 + 0.04), rel=1e-6)


def test_angles_on_the_circle():
  # 0.1 rad apart across +-pi, not 2 pi - 0.1.
  f = cost.forward_term(jnp.array([0.0, 0.0, np.pi - 0.05]), jnp.array([0.0, 0.0, -np.pi + 0.05]),
                        1.0)
  assert float(f) == pytest.approx(0.01, rel=1e-4)
  g = jax.grad(lambda yaw: cost.forward_term(jnp.array([0.0, 0.0, 1.0]) * yaw,
                                             jnp.array([0.0, 0.0, -np.pi + 0.05]), 1.0))(
                                                 np.pi - 0.05)
  assert float(g) == pytest.approx(-0.2, rel=1e-3)  # d/dyaw (yaw - target)^2, wrapped


def test_backward_term_by_hand():
  poses = jnp.array([[1.0, 0.0, 0.2], [0.0, 2.0, 0.0]])  # ages t - tau = 2, 1
  b = cost.backward_term(poses, jnp.zeros((2, 3)), jnp.array([1.0, 1.0]), np.log(2.0), 0.0)
  assert float(b) == pytest.approx(1.0 * 0.25 + 0.04 * 1.0 + 4.0 * 0.5, rel=1e-6)
  b0 = cost.backward_term(poses, jnp.zeros((2, 3)), jnp.array([0.0, 1.0]), np.log(2.0), 0.0)
  assert float(b0) == pytest.approx(2.0, rel=1e-6)


def test_smoothness_term_by_hand():
  H = jnp.array([[0.5, 0.5], [0.5, 0.5]])
  s = cost.smoothness_term(jnp.array([[0.0, 0.0], [2.0, 0.0]]), H)
  assert float(s) == pytest.approx(2.0)
  # A straight line is its own local quadratic: S = 0 with the real LOESS matrix.
  H = cost.window_smoother(P)
  line = jnp.stack([jnp.arange(P.window + 1.0), 0.5 * jnp.arange(P.window + 1.0)], -1)
  assert float(cost.smoothness_term(line, H)) == pytest.approx(0.0, abs=1e-6)


def test_odometry_term_by_hand():
  anchor = jnp.zeros(3)
  poses = jnp.array([[1.0, 0.0, 0.0], [2.0, 0.0, 0.1]])
  incs = jnp.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
  assert float(cost.odometry_term(anchor, poses, incs, 20.0, 100.0)) == pytest.approx(1.0, 1e-5)
  incs = jnp.array([[0.5, 0.0, 0.0], [1.0, 0.0, 0.1]])
  assert float(cost.odometry_term(anchor, poses, incs, 20.0, 100.0)) == pytest.approx(5.0, 1e-5)


def test_robust_odometry_term_by_hand():
  anchor = jnp.zeros(3)
  poses = jnp.array([[1.0, 0.0, 0.0], [2.0, 0.0, 0.1]])
  incs = jnp.array([[0.5, 0.0, 0.0], [1.0, 0.0, 0.0]])
  # The first step's whitened translation square is 20 * 0.5^2 = 5, the second's yaw square
  # 100 * 0.1^2 = 1; each passes through the Cauchy kernel of scale 2.
  o = lambda s: float(cost.odometry_term(anchor, poses, incs, 20.0, 100.0, robust_scale=s))
  rho = lambda sq, s: s * s * math.log1p(sq / (s * s))
  assert o(2.0) == pytest.approx(rho(5.0, 2.0) + rho(1.0, 2.0), 1e-5)
  assert o(float("inf")) == pytest.approx(6.0, 1e-5)
  assert float(cost.robust_square(jnp.float32(9.0), 3.0)) == pytest.approx(9 * math.log(2), 1e-6)
  assert float(cost.robust_square(jnp.float32(9.0), jnp.inf)) == 9.0
  # The solver's O in the whitened corrections is the same kernel.
  z = jnp.array([[1.0, 2.0, 3.0]])
  assert float(solver.odometry_cost(z, jnp.ones(1), 2.0)) == pytest.approx(
      rho(5.0, 2.0) + rho(9.0, 2.0), 1e-5)


def test_robust_odometry_undoes_a_tracking_failure():
  """A VO that jumps 4 m forward in one frame (lost track, as ORB does in the dark), with the
  right node at every frame: the robust O lets the matches undo the jump sooner than the
  Gaussian O, which spreads its correction over many frames."""
  truth = _truth(161)
  inc = np.asarray(geometry.between(truth[:-1], truth[1:]), np.float64)
  inc[80, 0] += 4.0
  has = np.ones(len(truth), bool)
  params = P.replace(place_sigma_m=0.5)
  err = {s: _err(_fuse(inc, truth, has, truth[0], params.replace(odo_robust_scale=s)).poses,
                 truth)[81:121] for s in (0.5, float("inf"))}
  assert err[0.5].mean() < 0.7 * err[float("inf")].mean()  # 0.29 m against 0.53 m
  assert err[0.5][:10].mean() < 0.7 * err[float("inf")][:10].mean()


# ----------------------------------------------------------------------------------------------
# Odometry tracking failures


def _fix(inc, **kw):
  fixed, failed = tracking.fix_increments(jnp.asarray(inc, jnp.float32), FusionParams(**kw))
  return np.asarray(fixed), np.asarray(failed)


def test_tracking_failures_are_replaced_by_the_typical_step():
  rng = np.random.default_rng(3)
  inc = np.stack([rng.normal(0.25, 0.03, 300), rng.normal(0, 0.01, 300),
                  rng.normal(0, 0.02, 300)], -1)
  jumps = [100, 101, 102, 250]
  inc[jumps] = [[2.9, 0.5, 2.5], [1.3, -0.2, -0.4], [1.6, 0.0, 0.1], [3.0, 1.0, 0.0]]
  fixed, failed = _fix(inc)
  assert np.flatnonzero(failed).tolist() == jumps
  np.testing.assert_allclose(fixed[~failed], inc[~failed])
  # The running median, raised by RATE_UP at each failure of the run of three.
  np.testing.assert_allclose(fixed[jumps, 0], 0.25 * np.exp(tracking.RATE_UP * np.array(
      [0, 1, 2, 0])), rtol=0.1)
  np.testing.assert_allclose(fixed[jumps, 1:], 0.0)
  # Off with an infinite factor; frames before the warm-up are never replaced.
  assert not _fix(inc, odo_failure_factor=float("inf"))[1].any()
  early = inc.copy()
  early[10] = [3.0, 0.0, 0.0]
  assert not _fix(early)[1][:tracking.WARMUP].any()


def test_tracking_check_follows_stops_and_speed_ups():
  """Standing still does not shrink the typical step (the first steps after a stop are not
  failures), and a real four-fold speed-up is followed within a few frames."""
  walk = np.tile([0.25, 0.0, 0.0], (100, 1))
  stop = np.zeros((300, 3))
  run = np.tile([1.2, 0.0, 0.0], (100, 1))
  fixed, failed = _fix(np.concatenate([walk, stop, walk, run]))
  assert not failed[:500].any()
  assert 0 < failed[500:].sum() <= 20
  np.testing.assert_allclose(fixed[-50:, 0], 1.2)


def test_fusion_undoes_a_tracking_failure_that_turns_the_odometry():
  """A VO step that jumps 3 m and turns 1.5 rad, with the right node at every fifth frame: the
  default mode ends near the truth, as without the failure."""
  truth = _truth()
  inc = np.asarray(geometry.between(truth[:-1], truth[1:]), np.float64)
  bad = inc.copy()
  bad[100] += [3.0, 0.0, 1.5]
  nodes = truth[::5]
  probs = np.zeros((N, len(nodes)))
  probs[np.arange(0, N, 5), np.arange(len(nodes))] = 0.9
  params = P.replace(window=32, stride=8)
  err = lambda i, **kw: _err(solver.fuse_offline(
      i, nodes, place_probs=probs, origin=truth[0], params=params.replace(**kw)).poses, truth)
  vo_err = _err(geometry.accumulate_np(bad, truth[0]), truth)
  assert vo_err[-1] > 50.0
  assert err(bad)[-20:].max() < 1.0
  assert err(bad, odo_failure_factor=float("inf"))[-20:].max() > 2 * err(bad)[-20:].max()


def test_cauchy_kernel():
  rho = lambda sq, s=3.0: float(cost.cauchy(jnp.float32(sq), s))
  assert rho(9.0) == pytest.approx(9.0 * np.log(2.0), rel=1e-6)  # a residual at the scale
  assert rho(36.0, 6.0) == pytest.approx(36.0 * np.log(2.0), rel=1e-6)
  assert rho(0.0) == 0.0
  for sq in (1e-4, 1e-2):  # small residuals count as the quadratic
    assert rho(sq) == pytest.approx(sq, rel=sq / 9.0)
  assert rho(100.0) < 100.0 / 3
  # The influence d rho(r^2) / d r = 2 r / (1 + r^2 / s^2) peaks at r = s and falls as 1 / r.
  influence = jax.vmap(jax.grad(lambda r: cost.cauchy(r**2, 3.0)))
  r = jnp.array([0.5, 1.0, 2.0, 3.0, 4.0, 6.0, 10.0, 30.0])
  g = np.asarray(influence(r))
  np.testing.assert_allclose(g, 2 * r / (1 + r**2 / 9.0), rtol=1e-5)
  assert np.argmax(g) == 3 and g[3] == pytest.approx(3.0, rel=1e-6)
  assert g[-1] < g[3] / 5


def test_place_terms_by_hand():
  params = FusionParams(place_sigma_m=1.0, place_sigma_yaw_rad=0.1, robust_scale=3.0)
  poses = jnp.array([[0.0, 0.0, 0.0], [3.0, 4.0, 0.3]])
  targets = jnp.array([[0.0, 0.0, 0.1], [0.0, 0.0, 0.0]])
  got = cost.place_terms(poses, targets, jnp.array([2.0, 1.0]), jnp.array([1.0, 0.5]), params)
  # Pose 0: a 1-sigma yaw residual; pose 1: a 5-sigma translation and a 3-sigma yaw residual.
  want = 9 * np.log(1 + 1 / 9) + 9 * np.log(1 + 25 / 9) + 0.5 * 9 * np.log(2.0)
  assert float(got) == pytest.approx(want, rel=1e-5)
  # The whitening: twice the sigma is a quarter of the squared residual.
  wide = cost.place_terms(poses, targets, jnp.array([0.0, 1.0]), jnp.array([0.0, 0.0]),
                          params.replace(place_sigma_m=2.0))
  assert float(wide) == pytest.approx(9 * np.log(1 + 25 / 36), rel=1e-5)


def test_cost_terms_by_hand_on_a_tiny_window():
  """F, B, S, O of a 4-pose window against values worked out from their definitions."""
  params = FusionParams(window=4, stride=2, span=1.0, place_sigma_m=2.0, place_sigma_yaw_rad=0.1,
                        robust_scale=3.0, lambda_tr=np.log(2.0) / 2, lambda_theta=np.log(2.0),
                        lambda_smooth=0.5, odo_weight_tr=100.0, odo_weight_theta=400.0)
  anchor = np.array([1.0, 2.0, 0.3])
  inc = np.array([[1.0, 0.0, 0.5], [1.0, 0.1, -1.0], [1.0, 0.0, 1.0], [0.8, 0.0, -1.0]])
  vo = solver_np_accumulate(inc, anchor)[1:]  # a zigzag: far from any local quadratic
  poses = vo.copy()
  poses[3] += [0.6, 0.0, 0.05]  # the newest pose, off the VO
  targets = vo.copy()
  targets[0] += [40.0, 0.0, 0.0]  # weight 0: ignored
  targets[1] += [3.0, 4.0, 0.2]
  weights = np.array([0.0, 0.8, 0.0, 1.0])
  w = Window(*(jnp.asarray(a, jnp.float32) for a in (anchor, inc, targets, weights, np.ones(4))))
  t = {k: float(v) for k, v in cost.cost_terms(jnp.asarray(poses, jnp.float32), w, params).items()}
  # F: the newest pose, 0.6 m (0.3 sigma) and 0.05 rad (0.5 sigma) off its target, weight 1.
  f = 9 * np.log(1 + 0.09 / 9) + 9 * np.log(1 + 0.25 / 9)
  # B: pose 1, age t - tau = 2: 5 m (2.5 sigma) and 0.2 rad (2 sigma) off; the decays are 1/2
  # (translation) and 1/4 (yaw) of its weight 0.8.
  b = 0.4 * 9 * np.log(1 + 6.25 / 9) + 0.2 * 9 * np.log(1 + 4 / 9)
  # O: the last increment is 0.6 m and 0.05 rad longer than the VO's: whitened squares 36 and
  # 1, each through the Cauchy kernel of odo_robust_scale.
  c = params.odo_robust_scale
  o = c * c * (np.log1p(100.0 * 0.36 / c**2) + np.log1p(400.0 * 0.05**2 / c**2))
  # S: the correction w.r.t. the VO chain (anchor row first) is 0.6 m at the last row only, so
  # S = 0.36 ||(I - H) e_4||^2, H the LOESS matrix of the 5 window points.
  H = loess.smoother_matrix(np.arange(5.0), 1.0)
  s = 0.36 * np.sum((np.eye(5) - H)[:, 4] ** 2)
  assert s > 1e-3
  assert t["F"] == pytest.approx(f, rel=1e-4)
  assert t["B"] == pytest.approx(b, rel=1e-4)
  assert t["O"] == pytest.approx(o, rel=1e-4)
  assert t["S"] == pytest.approx(s, rel=1e-3)
  assert t["total"] == pytest.approx(f + b + 0.5 * s + o, rel=1e-4)
  # S smooths the correction, not the trajectory: at the VO (no correction) it is 0, though
  # the zigzag's own LOESS residual is large.
  at_vo = cost.cost_terms(jnp.asarray(vo, jnp.float32), w, params)
  assert float(at_vo["S"]) == pytest.approx(0.0, abs=1e-9)
  assert float(at_vo["O"]) == pytest.approx(0.0, abs=1e-6)
  pts = np.concatenate([anchor[None, :2], vo[:, :2]])
  assert float(cost.smoothness_term(jnp.asarray(pts), jnp.asarray(H))) > 0.05
  # A virtual slot (valid 0) has no O and no S row.
  virtual = w.replace(valid=jnp.array([0.0, 1.0, 1.0, 1.0]))
  poses0 = poses.copy()
  poses0[0] += [0.0, 0.5, 0.0]
  t0 = cost.cost_terms(jnp.asarray(poses0, jnp.float32), virtual, params)
  t1 = cost.cost_terms(jnp.asarray(poses0, jnp.float32), w, params)
  # pose 0's step, whitened square 100 * 0.5^2
  assert float(t1["O"] - t0["O"]) == pytest.approx(c * c * np.log1p(25.0 / c**2), rel=1e-3)


def _random_window(rng, window, dtype=np.float32):
  """A window with matches at about 40 % of the poses, every third target far beyond the
  Cauchy kernel's scale (the kernel's tail is differentiated too)."""
  inc = np.stack([rng.uniform(0.5, 1.0, window), 0.05 * rng.standard_normal(window),
                  0.05 * rng.standard_normal(window)], -1)
  targets = np.asarray(solver_np_accumulate(inc, np.zeros(3)))[1:]
  targets[:, :2] += rng.standard_normal((window, 2))
  targets[::3, :2] += 6.0
  targets[:, 2] += 0.1 * rng.standard_normal(window)
  weights = (rng.uniform(size=window) < 0.4).astype(dtype)
  weights[0] = weights[-1] = 1.0
  return Window(jnp.asarray([0.3, -0.2, 0.4], dtype), jnp.asarray(inc, dtype),
                jnp.asarray(targets, dtype), jnp.asarray(weights), jnp.ones(window, dtype))


def test_chain_equals_accumulate():
  rng = np.random.default_rng(2)
  inc = jnp.asarray(rng.standard_normal((30, 3)) * np.array([1.0, 0.3, 0.5]), jnp.float32)
  anchor = jnp.array([1.0, -2.0, 3.0])
  ref = geometry.accumulate(inc, anchor)[1:]
  got = cost.chain(anchor, inc)
  np.testing.assert_allclose(got[:, :2], ref[:, :2], atol=1e-4)
  np.testing.assert_allclose(np.asarray(geometry.angle_diff(got[:, 2], ref[:, 2])), 0, atol=1e-4)


# ----------------------------------------------------------------------------------------------
# Gradients against finite differences (float64)


def _finite_diff(f, x, eps=1e-6):
  g = np.zeros_like(x)
  for idx in np.ndindex(x.shape):
    d = np.zeros_like(x)
    d[idx] = eps
    g[idx] = (f(x + d) - f(x - d)) / (2 * eps)
  return g


def test_gradients_match_finite_differences():
  with enable_x64():
    rng = np.random.default_rng(3)
    params = FusionParams(window=8, stride=2)
    w = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), _random_window(rng, 8, np.float64))
    H = cost.window_smoother(params, jnp.float64)
    poses = np.array(solver.window_poses(w, jnp.asarray(rng.standard_normal((8, 3))), params))
    poses[3, 2] = np.pi - 1e-3  # a yaw next to the wrap
    terms = jax.jit(lambda p: cost.cost_terms(p, w, params, H))
    grads = jax.jit(jax.jacrev(lambda p: cost.cost_terms(p, w, params, H)))(jnp.asarray(poses))
    for name in ("F", "B", "S", "O", "total"):
      f = lambda p: float(terms(jnp.asarray(p))[name])
      np.testing.assert_allclose(np.asarray(grads[name]), _finite_diff(f, poses), rtol=1e-5,
                                 atol=1e-5, err_msg=name)
    # The solver's objective in the whitened corrections is C of the poses they make.
    z = rng.standard_normal((8, 3))
    obj_fn = jax.jit(lambda zz: solver.objective(zz, w, params, H))
    obj = lambda zz: float(obj_fn(jnp.asarray(zz)))
    poses_of = jax.jit(lambda zz: solver.window_poses(w, zz, params))
    assert obj(z) == pytest.approx(float(terms(poses_of(jnp.asarray(z)))["total"]), rel=1e-9)
    gz = np.asarray(jax.jit(jax.grad(lambda zz: solver.objective(zz, w, params, H)))(
        jnp.asarray(z)))
    np.testing.assert_allclose(gz, _finite_diff(obj, z), rtol=1e-5, atol=1e-5)


def test_the_gram_form_of_s_is_the_masked_smoothness_of_a_full_window():
  """The solver's fast S (the window's Gram matrix) gives the value, gradient and Hessian of the
  general masked S on a window with every slot valid, and is not used on a window with
  virtual slots (the first solves of a trajectory), where the two differ."""
  with enable_x64():
    rng = np.random.default_rng(5)
    params = FusionParams(window=8, stride=2)
    w = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), _random_window(rng, 8, np.float64))
    H = cost.window_smoother(params, jnp.float64)
    gram = cost.window_gram(params, jnp.float64)
    general = lambda zz: solver.objective(zz, w, params, H)
    fast = lambda zz: solver.objective(zz, w, params, H, gram=gram)
    z = jnp.asarray(rng.standard_normal((8, 3)))
    assert float(fast(z)) == pytest.approx(float(general(z)), rel=1e-12)
    np.testing.assert_allclose(np.asarray(jax.grad(fast)(z)), np.asarray(jax.grad(general)(z)),
                               rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(np.asarray(jax.hessian(fast)(z)),
                               np.asarray(jax.hessian(general)(z)), rtol=1e-10, atol=1e-12)
    # By hand: sum over x and y of d^T G d, G = (I - H)^T (I - H) without the anchor.
    d = np.asarray(rng.standard_normal((2, 8)))
    a = np.eye(9) - np.asarray(H)
    s = sum(float(np.sum((a @ np.concatenate([[0.0], row])) ** 2)) for row in d)
    assert float(cost.gram_form(jnp.asarray(d), gram)) == pytest.approx(s, rel=1e-12)
    # A window that still has virtual slots takes the general form in `solve_window`.
    part = w.replace(valid=jnp.asarray([0.0] * 4 + [1.0] * 4))
    zp = z * part.valid[:, None]
    poses = solver.window_poses(part, zp, params)
    dev = (poses[:, :2] - cost.chain(part.anchor, part.increments)[:, :2]).T
    s_general = float(cost.correction_smoothness(part, poses, H))
    assert abs(float(cost.gram_form(dev, gram)) - s_general) > 0.01 * s_general
    z_solved = jax.jit(lambda z0: solver.solve_window(part, z0, params, H))(zp)
    ref = _solve_general(part, zp, params, H)
    np.testing.assert_allclose(np.asarray(z_solved), np.asarray(ref), rtol=1e-9, atol=1e-12)


def _solve_general(window, z0, params, H):
  """`solver.solve_window` with the general S (its sgd step size and momentum recomputed)."""
  root_l = jnp.sqrt(solver.curvature_bound(window, z0, params))
  root_mu = jnp.sqrt(2.0)
  lr = params.learning_rate * 4.0 / (root_l + root_mu) ** 2
  momentum = ((root_l - root_mu) / (root_l + root_mu)) ** 2
  grad = jax.grad(lambda zz: solver.objective(zz, window, params, H))
  z, v = z0, jnp.zeros_like(z0)
  for _ in range(params.iterations):
    v = momentum * v + grad(z)
    z = z - lr * v
  return z


def test_curvature_bound_bounds_the_hessian():
  with enable_x64():
    rng = np.random.default_rng(4)
    params = FusionParams(window=8, stride=2)
    w = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), _random_window(rng, 8, np.float64))
    H = cost.window_smoother(params, jnp.float64)
    for z in (jnp.zeros((8, 3)), jnp.asarray(rng.standard_normal((8, 3)))):
      hess = jax.jit(jax.hessian(lambda zz: solver.objective(zz, w, params, H)))(z)
      eig = np.linalg.eigvalsh(np.asarray(hess).reshape(24, 24))
      bound = float(jax.jit(lambda zz: solver.curvature_bound(w, zz, params))(z))
      assert eig.max() <= bound
      if not float(jnp.abs(z).max()):  # at the VO O's 2 I dominates: well conditioned
        assert eig.min() > 1.0


def test_without_matches_the_objective_is_least_at_zero():
  """With no match the cost is 0 at the VO (z = 0), where its gradient vanishes: the fusion
  leaves an unmatched window's odometry as it is, however the odometry bends."""
  with enable_x64():
    rng = np.random.default_rng(7)
    params = FusionParams(window=8, stride=2)
    w = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), _random_window(rng, 8, np.float64))
    zigzag = w.increments.at[:, 2].set(jnp.asarray([0.6, -0.9] * 4))
    w = w.replace(increments=zigzag, weights=jnp.zeros(8))
    H = cost.window_smoother(params, jnp.float64)
    obj = jax.jit(lambda z: solver.objective(z, w, params, H))
    zero = jnp.zeros((8, 3))
    assert abs(float(obj(zero))) < 1e-20
    np.testing.assert_allclose(np.asarray(jax.jit(jax.grad(obj))(zero)), 0.0, atol=1e-12)
    for _ in range(3):
      assert float(obj(jnp.asarray(0.1 * rng.standard_normal((8, 3))))) > 0.0
    # The solver goes there from anywhere.
    z0 = jnp.asarray(rng.standard_normal((8, 3)))
    z = jax.jit(lambda z0: solver.solve_window(w, z0, params.replace(iterations=20), H))(z0)
    assert float(jnp.abs(z).max()) < 0.05 * float(jnp.abs(z0).max())


# ----------------------------------------------------------------------------------------------
# The solver


def test_solver_removes_injected_drift():
  truth = _truth()
  inc = _drifted_vo(truth)
  vo = solver_np_accumulate(inc, truth[0])
  has = (np.arange(N) % 10) == 0
  out = _fuse(inc, truth, has, truth[0])
  err_vo, err = _err(vo, truth), _err(out.poses, truth)
  assert err_vo.max() > 30.0
  # A match (sigma 1 m) pulls against the odometry's 10 cm a step, so a constant bias leaves a
  # lag of a few metres with this short window (the calibration absorbs the rest over time);
  # the error stops growing.
  assert err.max() < err_vo.max() / 7, (err.max(), err_vo.max())
  assert err.mean() < err_vo.mean() / 4, (err.mean(), err_vo.mean())
  assert err[-50:].max() < err[-100:-50].max() + 0.5
  assert out.accepted[has][1:].all() and not out.accepted[~has].any()
  # The paper mode also removes it (it snaps onto the nodes).
  paper = _fuse(inc, truth, has, truth[0], mode="paper")
  assert _err(paper.poses, truth).max() < 1.0


def test_lbfgs_solver_agrees_with_heavy_ball():
  """Three heavy-ball steps a window reach what L-BFGS with line search reaches: converged."""
  truth = _truth()
  inc = _drifted_vo(truth)
  has = (np.arange(N) % 10) == 0
  a = _fuse(inc, truth, has, truth[0], P.replace(iterations=3))
  b = _fuse(inc, truth, has, truth[0], P.replace(method="lbfgs", iterations=4))
  assert np.abs(a.poses[:, :2] - b.poses[:, :2]).max() < 0.05


def test_a_far_match_pulls_little():
  """The Cauchy kernel: a wrong match (below the re-localization confidence) far from the
  estimate moves the trajectory less than a near one; the paper's snap is dragged away."""
  truth = _truth()
  inc = _drifted_vo(truth, scale=1.01, yaw_bias_rad=0.0)
  weights = ((np.arange(N) % 10) == 0) * 0.5
  without = weights.copy()
  without[100] = 0.0
  base = _fuse(inc, truth, without, truth[0])  # frame 100 without any detection
  shift = {}
  for name, off in (("near", [0.0, 3.0]), ("far", [40.0, -30.0])):
    moved = truth.copy()
    moved[100, :2] += off
    out = _fuse(inc, moved, weights, truth[0])
    assert out.accepted[100]
    shift[name] = _err(out.poses, base.poses).max()
  assert shift["far"] < 0.05 and shift["far"] < shift["near"] / 4, shift
  wrong = truth.copy()
  wrong[100, :2] += [40.0, -30.0]
  paper = _fuse(inc, wrong, weights > 0, truth[0], mode="paper")
  assert _err(paper.filtered[100], truth[100]) > 40.0  # snapped onto it
  assert _err(paper.poses[100], truth[100]) > 5.0


def test_a_far_confident_match_relocalizes():
  """The robot is carried 32 m at frame 100 (a kidnapping the odometry does not see)."""
  truth = _truth()
  inc = geometry.increments_np(truth)
  kidnapped = truth.copy()
  kidnapped[100:, :2] += [25.0, -20.0]
  has = (np.arange(N) % 10) == 0
  out = _fuse(inc, kidnapped, has, truth[0])
  err = _err(out.poses, kidnapped)
  assert err[:100 - P.window - P.stride].max() < 0.2  # before: the poses that had left
  assert err[100:].max() < 0.5, err[100:].max()
  # The causal estimate waits for reset_persist_m (5 m) of far matches: the next match, 8 m
  # on, confirms the one at frame 100.
  filtered = _err(out.filtered, kidnapped)
  assert filtered[101:106].min() > 25.0 and filtered[111:].max() < 0.5, filtered[98:112]
  at_once = _fuse(inc, kidnapped, has, truth[0], P.replace(reset_persist_m=0.0))
  assert _err(at_once.filtered, kidnapped)[101:].max() < 0.5
  # Without re-localization the far matches barely pull (Cauchy): the estimate stays lost.
  lost = _fuse(inc, kidnapped, has, truth[0], P.replace(reset_m=np.inf))
  assert _err(lost.poses, kidnapped)[100:].min() > 25.0
  # A far match that turns the robot around is not near-certain enough to trust.
  turned = kidnapped.copy()
  turned[100:, 2] += np.pi
  out = _fuse(inc, turned, has, truth[0])
  assert _err(out.poses, kidnapped)[100:].min() > 25.0


def test_a_tracking_failure_that_turns_the_estimate_is_undone():
  """At frame 100 the odometry loses track: one step reports 6 m and a 2.5 rad turn. The
  matches go on along the true path; the window moves onto them, turn included, fitted to
  their positions. The same turn without a failed step is beyond what re-localization trusts
  (a recogniser's half turn on a straight corridor fits the positions too): nothing moves."""
  truth = _truth()
  inc = geometry.increments_np(truth)
  has = (np.arange(N) % 5) == 0
  failed = inc.copy()
  failed[100, :2] = [6.0, 0.0]
  failed[100, 2] += 2.5
  vo = geometry.accumulate_np(failed, truth[0])
  assert _err(vo, truth)[150:].min() > 20.0
  out = _fuse(failed, truth, has, truth[0])
  err = _err(out.poses, truth)
  assert err[150:].max() < 1.0, err[150:].max()
  yaw = np.abs(np.asarray(geometry.angle_diff(out.poses[150:, 2], truth[150:, 2])))
  assert yaw.max() < 0.1, yaw.max()
  turned = inc.copy()
  turned[100, 2] += 2.5
  out = _fuse(turned, truth, has, truth[0])
  assert _err(out.poses, truth)[150:].min() > 5.0


def test_scale_estimate_converges():
  """A straight corridor (nodes 1.5 m apart, one detection a frame) driven with odometry 30 %
  too long: the online scale estimate approaches the true correction 1 / 1.3."""
  n = N
  truth = geometry.accumulate_np(np.tile([0.5, 0.0, 0.0], (n - 1, 1)))
  inc = geometry.increments_np(truth)
  inc[:, 0] *= 1.3
  nodes = truth[::3]
  det = (np.arange(n), np.arange(n) // 3, np.full(n, 0.9))
  out = solver.fuse_offline(inc, nodes, detections=det, params=P)
  assert out.scale[0] == 1.0
  np.testing.assert_allclose(out.scale[-40:], 1 / 1.3, rtol=0.05)
  vo = geometry.accumulate_np(inc)
  assert _err(out.poses, truth)[-40:].max() < _err(vo, truth)[-40:].min() / 20


def test_no_matches_returns_the_odometry():
  _, inc, nodes, probs = _place_workload()
  origin = UTM + [3.0, -4.0, 2.5]
  vo = geometry.accumulate_np(inc, origin)
  np.testing.assert_allclose(vo, solver_np_accumulate(inc, origin), atol=1e-6)
  for kwargs in ({}, {"place_probs": np.zeros_like(probs)}):
    out = solver.fuse_offline(inc, nodes + UTM, origin=origin, params=P, **kwargs)
    np.testing.assert_allclose(out.poses, vo, rtol=0, atol=1e-9)
    np.testing.assert_allclose(out.increments, inc, rtol=0, atol=1e-12)
    assert not out.accepted.any()
    np.testing.assert_array_equal(out.scale, 1.0)


def test_georeferenced_origin_changes_nothing():
  """The same workload at the origin and 5e5 m east, 5.4e6 m north (nodes moved too)."""
  truth, inc, nodes, probs = _place_workload()
  local = solver.fuse_offline(inc, nodes, place_probs=probs, origin=truth[0], params=P)
  far = solver.fuse_offline(inc, nodes + UTM, place_probs=probs, origin=truth[0] + UTM,
                            params=P)
  assert local.accepted.sum() >= 10
  np.testing.assert_array_equal(far.accepted, local.accepted)
  np.testing.assert_array_equal(far.poses[0], truth[0] + UTM)  # the start pose, exactly
  np.testing.assert_allclose(far.poses - UTM, local.poses, rtol=0, atol=1e-3)
  np.testing.assert_allclose(far.filtered - UTM, local.filtered, rtol=0, atol=1e-3)
  assert _err(local.poses, truth).max() < _err(solver_np_accumulate(inc, truth[0]), truth).max()


def test_fuse_batch_vmaps_over_trajectories():
  truth = _truth()
  incs = np.stack([_drifted_vo(truth, s) for s in (1.0, 1.03, 1.06)])
  targets = np.stack([truth] * 3)
  has = np.stack([(np.arange(N) % k) == 0 for k in (5, 10, 20)])
  origins = np.stack([truth[0]] * 3)
  batch = solver.fuse_batch(jnp.asarray(incs, jnp.float32), jnp.asarray(targets, jnp.float32),
                            jnp.asarray(has), jnp.asarray(origins, jnp.float32), P)
  for b in range(3):
    one = _fuse(incs[b], targets[b], has[b], origins[b])
    np.testing.assert_allclose(np.asarray(batch.poses[b]), one.poses, atol=1e-4)


def test_block_update_compiles_once():
  H = cost.window_smoother(P)
  fn = jax.jit(chex.assert_max_traces(
      lambda s, i, t, h, p: solver.block_update(s, i, t, h, p, H), n=1))
  state = solver.init_state(jnp.zeros(3), P)
  rng = np.random.default_rng(5)
  for k in range(6):
    inc = jnp.asarray(rng.uniform(0.5, 1.0, (P.stride, 3)) * [1, 0.1, 0.01], jnp.float32)
    # Changing float parameters (a sweep over lambda) does not retrace either.
    params = P.replace(lambda_smooth=0.1 * k, place_sigma_m=0.5 + 0.1 * k)
    state, out = fn(state, inc, jnp.zeros((P.stride, 3)), jnp.zeros(P.stride, bool), params)
  assert np.isfinite(np.asarray(out["filtered"])).all()


# ----------------------------------------------------------------------------------------------
# Matching by the paper's rule (the paper mode)


def test_delta_rule():
  nodes = np.array([[0.0, 0, 0], [2.0, 0, 0], [80.0, 0, 0]])
  probs = np.array([
      [0.50, 0.45, 0.05],  # at delta: confident
      [0.49, 0.00, 0.45],  # below delta
      [0.40, 0.00, 0.60],  # the best node is the match, wherever it lies
      [0.50, 0.00, 0.50],  # a tie goes to the lower node
  ])
  m = jax.tree.map(np.asarray, matching.matches_from_probs(probs, nodes, FusionParams()))
  assert m.has_match.tolist() == [True, False, True, True]
  assert m.node.tolist() == [0, 0, 2, 0]
  np.testing.assert_allclose(m.probability, [0.5, 0.49, 0.6, 0.5])
  np.testing.assert_allclose(m.weight, [1.0, 0.0, 1.0, 1.0])
  np.testing.assert_allclose(m.targets, nodes[[0, 0, 2, 0]])
  strict = matching.matches_from_probs(probs, nodes, FusionParams(delta=0.55))
  assert np.asarray(strict.has_match).tolist() == [False, False, True, False]
  # Sparse rows in any order give the same matches; a frame without rows has none.
  fi, ni = np.nonzero(probs)
  order = np.random.default_rng(0).permutation(len(fi))
  sparse = matching.matches_from_detections(fi[order], ni[order], probs[fi, ni][order], nodes, 5)
  assert sparse.has_match.tolist() == [True, False, True, True, False]
  assert sparse.node.tolist() == [0, 0, 2, 0, -1]


def test_sparse_and_dense_matching_agree():
  rng = np.random.default_rng(6)
  nodes = rng.uniform(0, 30, (6, 3))
  probs = rng.uniform(size=(40, 6)) * (rng.uniform(size=(40, 6)) < 0.4)
  probs[probs.sum(1) == 0, 0] = 0.3
  fi, ni = np.nonzero(probs)
  params = FusionParams(delta=0.6)
  dense = jax.tree.map(np.asarray, matching.matches_from_probs(probs, nodes, params))
  sparse = matching.matches_from_detections(fi, ni, probs[fi, ni], nodes, 40, params)
  assert 0 < sparse.has_match.sum() < 40
  np.testing.assert_array_equal(dense.has_match, sparse.has_match)
  np.testing.assert_array_equal(dense.node, sparse.node)
  np.testing.assert_allclose(dense.probability, sparse.probability, atol=1e-6)
  np.testing.assert_allclose(dense.weight, sparse.weight)
  np.testing.assert_allclose(dense.targets, sparse.targets, atol=1e-5)


# ----------------------------------------------------------------------------------------------
# Streaming == offline


@pytest.mark.parametrize("mode,params", [("default", P.replace(filter_smooth=False)),
                                         ("paper", P)])
def test_streaming_agrees_with_offline(mode, params):
  truth, inc, nodes, probs = _place_workload()
  inc[[60, 61, 140], :2] += 5.0  # tracking failures: the streaming check replaces them too
  offline = solver.fuse_offline(inc, nodes, place_probs=probs, origin=truth[0], params=params,
                                mode=mode)
  loc = streaming.StreamingLocalizer(nodes, params, mode, origin=truth[0])
  live = np.stack([loc.step(inc[i], probs[i + 1]) for i in range(N - 1)])
  np.testing.assert_allclose(live, offline.filtered[1:], atol=1e-3)
  np.testing.assert_allclose(loc.trajectory(), offline.poses, atol=1e-3)
  assert offline.accepted.sum() >= 10


def test_streaming_step_compiles_once():
  nodes = np.stack([np.arange(10.0) * 2.0, np.zeros(10), np.zeros(10)], -1)
  graph = placefilter.build_graph(nodes, P.filter_neighbours)
  step = jax.jit(chex.assert_max_traces(
      lambda s, i, on, op, p: streaming.step(s, i, on, op, graph, p), n=1))
  state = streaming.init(jnp.zeros(3), graph, P)
  top = P.filter_top
  for k in range(2 * P.stride + 1):
    obs_nodes = jnp.full((top,), -1, jnp.int32).at[0].set(k // 2)
    obs_probs = jnp.zeros((top,), jnp.float32).at[0].set(0.9 if k % 3 == 0 else 0.0)
    # Float parameters are traced: a sweep does not retrace.
    params = P.replace(filter_obs_gain=10.0 + k, reset_m=8.0 + k)
    state, pose, _ = step(state, jnp.array([0.8, 0.0, 0.01]), obs_nodes, obs_probs, params)
  assert np.isfinite(np.asarray(pose)).all()
  assert float(pose[0]) > 0.8 * 2 * P.stride


# ----------------------------------------------------------------------------------------------
# Parameters


FIELDS = dataclasses.fields(FusionParams)


def _refusal(**kwargs) -> str:
  """The one-line message `FusionParams(**kwargs).validate()` raises."""
  with pytest.raises(ValueError) as e:
    FusionParams(**kwargs).validate()
  message = str(e.value)
  assert "\n" not in message, message
  return message


@pytest.mark.parametrize("name", [f.name for f in FIELDS])
def test_every_param_refuses_nan(name):
  assert _refusal(**{name: math.nan}).startswith(f"{name}: must be "), name


@pytest.mark.parametrize("name", [f.name for f in FIELDS])
def test_every_param_keeps_to_its_range(name):
  """Each field refuses the values just outside its declared range and infinities unless it
  allows them; its default is inside."""
  f = next(f for f in FIELDS if f.name == name)
  meta = f.metadata
  assert meta.get("help"), name
  FusionParams(**{name: f.default}).validate()
  if "choices" in meta:
    assert _refusal(**{name: "foo"}) == f"{name}: must be one of {list(meta['choices'])}, got 'foo'"
    return
  if isinstance(f.default, bool):
    assert _refusal(**{name: 1}) == f"{name}: must be true or false, got 1"
    return
  step = 1 if isinstance(f.default, int) else 0.5
  if meta.get("lo") is not None:
    bad = meta["lo"] if meta.get("open_lo") else meta["lo"] - step
    assert _refusal(**{name: bad}).startswith(f"{name}: must be in "), name
  if meta.get("hi") is not None:
    bad = meta["hi"] if meta.get("open_hi") else meta["hi"] + step
    assert _refusal(**{name: bad}).startswith(f"{name}: must be in "), name
  if isinstance(f.default, int):
    assert _refusal(**{name: float(f.default)}) == f"{name}: must be an integer, got " \
        f"{float(f.default)!r}"
  elif meta.get("allow_inf"):
    FusionParams(**{name: math.inf}).validate()
  else:
    assert _refusal(**{name: math.inf}) == f"{name}: must be a finite number, got inf"


def test_param_messages():
  assert _refusal(delta=-0.1) == "delta: must be in [0, 1], got -0.1"
  assert _refusal(delta=1.5) == "delta: must be in [0, 1], got 1.5"
  assert _refusal(delta=math.nan) == "delta: must be a finite number, got nan"
  FusionParams(delta=0.0).validate()
  FusionParams(delta=1.0).validate()
  assert _refusal(lambda_smooth=-1.0) == "lambda_smooth: must be in [0, inf), got -1"
  assert _refusal(odo_weight_tr=-5.0) == "odo_weight_tr: must be in (0, inf), got -5"
  assert _refusal(odo_weight_theta=0.0) == "odo_weight_theta: must be in (0, inf), got 0"
  assert _refusal(filter_floor=1.0) == "filter_floor: must be in [0, 1), got 1"
  assert _refusal(reset_m=-5.0) == "reset_m: must be in (0, inf), got -5"
  assert _refusal(method="foo") == "method: must be one of ['sgd', 'lbfgs'], got 'foo'"
  assert _refusal(window=16, stride=5) == "stride: must divide window 16, got 5"
  assert _refusal(window=True) == "window: must be an integer, got True"
  assert _refusal(delta="abc") == "delta: must be a number, got 'abc'"
  assert _refusal(delta="0.5") == "delta: must be a number, got '0.5'"  # a string, not a number
  assert _refusal(delta=True) == "delta: must be a number, got True"
  FusionParams(window=16, stride=16).validate()


def test_bad_params_are_fusion_input_errors():
  inc = np.tile([0.8, 0.0, 0.0], (9, 1))
  nodes = np.zeros((2, 3))
  with pytest.raises(FusionInputError) as e:
    solver.fuse_offline(inc, nodes, params=FusionParams(delta=math.nan))
  assert str(e.value) == "[params]: delta: must be a finite number, got nan"
  with pytest.raises(FusionInputError, match=r"^\[params\]: stride: must divide window 96"):
    solver.fuse_offline(inc, nodes, params=FusionParams(stride=5), mode="paper")


# ----------------------------------------------------------------------------------------------
# Input validation


def test_invalid_arrays_raise_fusion_input_errors():
  inc = np.tile([0.8, 0.0, 0.0], (9, 1))
  nodes = np.zeros((2, 3))
  bad_inc = inc.copy()
  bad_inc[4, 1] = np.nan
  with pytest.raises(FusionInputError, match="increment 4"):
    solver.prepare_inputs(bad_inc, nodes)
  bad_inc[4, 1] = np.inf
  with pytest.raises(FusionInputError, match="not finite"):
    solver.prepare_inputs(bad_inc, nodes)
  probs = np.zeros((10, 2))
  probs[3, 1] = 1.5
  with pytest.raises(FusionInputError, match=r"\(frame 3\) \[place_probs\]: probability of node 1 "
                     r"is 1.5, not in \[0, 1\]"):
    solver.prepare_inputs(inc, nodes, place_probs=probs)
  probs[3, 1] = np.nan
  with pytest.raises(FusionInputError, match=r"\(frame 3\) \[place_probs\]: .* is nan"):
    solver.prepare_inputs(inc, nodes, place_probs=probs)
  with pytest.raises(FusionInputError, match="shape"):
    solver.prepare_inputs(inc, nodes, place_probs=np.zeros((9, 2)))
  with pytest.raises(FusionInputError, match="not an index"):
    solver.prepare_inputs(inc, nodes, detections=([3], [2], [0.9]))  # unknown node
  with pytest.raises(FusionInputError, match="not an index"):
    solver.prepare_inputs(inc, nodes, detections=([10], [0], [0.9]))  # frame out of range
  with pytest.raises(FusionInputError, match="probability"):
    solver.prepare_inputs(inc, nodes, detections=([3], [0], [-0.1]))
  bad_nodes = nodes.copy()
  bad_nodes[1, 2] = np.inf
  with pytest.raises(FusionInputError, match="node_poses"):
    solver.prepare_inputs(inc, bad_nodes)


_garbage_arrays = st.one_of(
    hnp.arrays(st.sampled_from([np.float64, np.float32, np.int64, np.bool_]),
               hnp.array_shapes(min_dims=0, max_dims=3, max_side=6),
               elements=None),
    st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=6),
    st.none(),
    st.text(max_size=5),
)


@hypothesis.settings(max_examples=150, deadline=None)
@hypothesis.given(inc=_garbage_arrays, nodes=_garbage_arrays, probs=_garbage_arrays,
                  det=st.one_of(st.none(), st.tuples(_garbage_arrays, _garbage_arrays,
                                                     _garbage_arrays)),
                  origin=_garbage_arrays)
def test_garbage_inputs_only_raise_fusion_input_errors(inc, nodes, probs, det, origin):
  kwargs = {"place_probs": probs} if det is None else {"detections": det}
  try:
    out_inc, out_nodes, obs_nodes, obs_probs, out_origin = solver.prepare_inputs(
        inc, nodes, origin=origin, **kwargs)
  except FusionInputError:
    return
  # Whatever it accepts is clean.
  assert np.isfinite(out_inc).all() and np.isfinite(out_nodes).all()
  assert np.isfinite(out_origin).all() and out_origin.shape == (3,)
  n = len(out_inc) + 1
  assert obs_nodes.shape == obs_probs.shape == (n, min(P.filter_top, max(len(out_nodes), 1)))
  assert ((obs_nodes >= -1) & (obs_nodes < len(out_nodes))).all()
  assert ((obs_probs >= 0) & (obs_probs <= 1)).all()


@hypothesis.settings(max_examples=60, deadline=None)
@hypothesis.given(frames=hnp.arrays(np.float64, st.integers(0, 8),
                                    elements=st.one_of(st.floats(-3, 30), st.just(np.nan))),
                  node_ids=hnp.arrays(np.float64, st.integers(0, 8),
                                      elements=st.one_of(st.integers(-3, 10), st.just(np.inf))),
                  p=hnp.arrays(np.float64, st.integers(0, 8),
                               elements=st.one_of(st.floats(-1, 2), st.just(np.nan))))
def test_detection_indices_are_checked(frames, node_ids, p):
  try:
    fi, ni, pp = inputs.check_detections(frames, node_ids, p, num_frames=20, num_nodes=5)
  except FusionInputError:
    return
  assert ((fi >= 0) & (fi < 20)).all() and ((ni >= 0) & (ni < 5)).all()
  assert ((pp >= 0) & (pp <= 1)).all()


# ----------------------------------------------------------------------------------------------
# The KITTI 00 workload (experiments.benchmarks.fusion_kitti)


def test_kitti00_fusion_reaches_target():
  from experiments.benchmarks import fusion_kitti

  gt = fusion_kitti.load_gt(require_shared("data", "kitti_gt", "00.txt"))
  results = fusion_kitti.run(gt, seed=0)
  for variant in fusion_kitti.VARIANTS:
    rows = results[variant]
    odo, fused = rows["odometry"], rows["default"]
    assert 2.5 < odo["t_err_percent"] < 3.5  # the workload: about 3 % VO drift
    assert fused["t_err_percent"] <= 1.0, (variant, fused)
    # The place filter keeps the wrong detections out, however probable they are.
    assert fused["accepted_wrong"] <= 0.05 * rows["detections"]["wrong"], (variant, fused)
  # The default mode is never worse than the odometry, even when wrong matches are as probable
  # as right ones; the paper's own procedure is wrecked by them.
  conf = results["confident"]
  for key in ("t_err_percent", "r_err_deg_per_m", "ate_m"):
    assert conf["default"][key] < conf["odometry"][key], (key, conf)
  assert conf["paper"]["t_err_percent"] > conf["odometry"]["t_err_percent"]
  assert results["low"]["paper"]["t_err_percent"] <= 1.5


def test_kitti_benchmark_refuses_a_bad_parameter(capsys):
  from experiments.benchmarks import fusion_kitti

  assert fusion_kitti.main(["--set", "window=1"]) == 2
  assert capsys.readouterr().err == "error: [--set]: window: must be in [2, 1024], got 1\n"
