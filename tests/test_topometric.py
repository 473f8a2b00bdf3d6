"""Tests of jtopo.topometric: LOESS, the cost terms, the solver, streaming, input validation."""

from __future__ import annotations

import chex
import hypothesis
import hypothesis.extra.numpy as hnp
import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import enable_x64

from jtopo import geometry, metrics
from jtopo.errors import FusionInputError
from jtopo.topometric import cost, inputs, loess, matching, solver, streaming
from jtopo.topometric.cost import FusionParams, Window
from tests.conftest import require_shared

# One small configuration shared by the solver tests, so each graph compiles once.
P = FusionParams(window=16, stride=4, iterations=3)
N = 203  # 202 increments: not a multiple of the stride, so every run ends with a flush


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


def _wrap(a):
  return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def _cost_by_hand(poses, w, params):
  """C = F + B + lambda S + O written out from Section 3.3 in float64 numpy, term by term."""
  p, t, wt = (np.asarray(x, np.float64) for x in (poses, w.targets, w.weights))
  anchor, inc, valid = (np.asarray(x, np.float64) for x in (w.anchor, w.increments, w.valid))
  n = len(p)
  sq = np.sum((p[:, :2] - t[:, :2]) ** 2, axis=1)
  sq_yaw = _wrap(p[:, 2] - t[:, 2]) ** 2
  F = wt[-1] * (sq[-1] + sq_yaw[-1])
  age = (n - 1) - np.arange(n - 1)  # t - tau of the earlier poses
  B = np.sum(wt[:-1] * (np.exp(-params.lambda_tr * age) * sq[:-1]
                        + np.exp(-params.lambda_theta * age) * sq_yaw[:-1]))
  P_ = np.concatenate([anchor[None, :2], p[:, :2]])
  H = loess.smoother_matrix(np.arange(n + 1, dtype=np.float64), params.span)
  S = np.sum(np.concatenate([[1.0], valid]) * np.sum((P_ - H @ P_) ** 2, axis=1))
  before = np.concatenate([anchor[None], p[:-1]])
  c, s_ = np.cos(before[:, 2]), np.sin(before[:, 2])
  d = p[:, :2] - before[:, :2]
  rel = np.stack([c * d[:, 0] + s_ * d[:, 1], -s_ * d[:, 0] + c * d[:, 1]], axis=1)
  O = np.sum(valid * (params.odo_weight_tr * np.sum((rel - inc[:, :2]) ** 2, axis=1)
                      + params.odo_weight_theta * _wrap(_wrap(p[:, 2] - before[:, 2])
                                                        - inc[:, 2]) ** 2))
  return {"F": F, "B": B, "S": S, "O": O, "total": F + B + params.lambda_smooth * S + O}


def test_cost_terms_equal_the_papers_formulas_by_hand():
  rng = np.random.default_rng(1)
  w = _random_window(rng, P.window)
  w = w.replace(valid=w.valid.at[:3].set(0.0))  # three slots before the first frame
  poses = cost.chain(w.anchor, w.increments + 0.1 * jnp.asarray(
      rng.standard_normal((P.window, 3)), jnp.float32))
  want = _cost_by_hand(poses, w, P)
  got = cost.cost_terms(poses, w, P)
  for k in ("F", "B", "S", "O", "total"):
    assert float(got[k]) == pytest.approx(want[k], rel=2e-4), k
  assert float(cost.topometric_cost(poses, w, P)) == pytest.approx(want["total"], rel=2e-4)
  assert all(want[k] > 0 for k in ("F", "B", "S", "O"))


def _random_window(rng, window, dtype=np.float32):
  inc = np.stack([rng.uniform(0.5, 1.0, window), 0.05 * rng.standard_normal(window),
                  0.05 * rng.standard_normal(window)], -1)
  targets = np.asarray(solver_np_accumulate(inc, np.zeros(3)))[1:]
  targets[:, :2] += rng.standard_normal((window, 2))
  targets[:, 2] += 0.1 * rng.standard_normal(window)
  weights = (rng.uniform(size=window) < 0.4).astype(dtype)
  weights[-1] = 1.0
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
      assert eig.min() > 1.0  # O's 2 I dominates: the window problem is well conditioned


# ----------------------------------------------------------------------------------------------
# The solver


def test_solver_removes_injected_drift():
  truth = _truth()
  inc = _drifted_vo(truth)
  vo = solver_np_accumulate(inc, truth[0])
  has = (np.arange(N) % 10) == 0
  out = _fuse(inc, truth, has, truth[0])
  err_vo = np.linalg.norm(vo[:, :2] - truth[:, :2], axis=1)
  err = np.linalg.norm(out.poses[:, :2] - truth[:, :2], axis=1)
  assert err_vo.max() > 10.0
  # A constant bias is not white noise: the fixed-lag smoother keeps a lag of about 1 m with
  # this short test window (0.55 m with the default t_w = 64), 1/15 of the drift.
  assert err.max() < err_vo.max() / 15, (err.max(), err_vo.max())
  assert err.mean() < 1.0
  assert out.accepted[has][1:].all()
  # The paper mode also removes it (it snaps onto the nodes).
  paper = _fuse(inc, truth, has, truth[0], mode="paper")
  assert np.linalg.norm(paper.poses[:, :2] - truth[:, :2], axis=1).max() < 1.0


def test_lbfgs_solver_agrees_with_heavy_ball():
  """Three heavy-ball steps a window reach what L-BFGS with line search reaches: converged."""
  truth = _truth()
  inc = _drifted_vo(truth)
  has = (np.arange(N) % 10) == 0
  a = _fuse(inc, truth, has, truth[0], P.replace(iterations=3))
  b = _fuse(inc, truth, has, truth[0], P.replace(method="lbfgs", iterations=4))
  assert np.abs(a.poses[:, :2] - b.poses[:, :2]).max() < 0.05


def test_confident_wrong_match_is_gated():
  truth = _truth()
  inc = _drifted_vo(truth, scale=1.01, yaw_bias_rad=0.0)
  has = (np.arange(N) % 10) == 0
  without = has.copy()
  without[100] = False
  base = _fuse(inc, truth, without, truth[0])  # frame 100 without any detection
  wrong = truth.copy()
  wrong[100, :2] += [40.0, -30.0]  # a confident match 50 m from the truth
  far = _fuse(inc, wrong, has, truth[0])
  assert not far.accepted[100]
  np.testing.assert_allclose(far.poses, base.poses, atol=1e-5)
  # Inside the gate (2.5 m < gate_m = 3 m) it is used, and moves no pose by more than the gate.
  near = truth.copy()
  near[100, :2] += [1.5, 2.0]
  moved = _fuse(inc, near, has, truth[0])
  assert moved.accepted[100]
  shift = np.linalg.norm(moved.poses[:, :2] - base.poses[:, :2], axis=1)
  assert 0.1 < shift.max() <= P.gate_m
  # Without the gate (the paper's procedure) the far match drags the trajectory away.
  paper = _fuse(inc, wrong, has, truth[0], mode="paper")
  assert np.linalg.norm(paper.filtered[100, :2] - truth[100, :2]) > 40.0  # snapped onto it
  assert np.linalg.norm(paper.poses[100, :2] - truth[100, :2]) > 3 * P.gate_m


def test_gate_widens_with_distance_since_last_match():
  truth = _truth()
  inc = _drifted_vo(truth, scale=1.06, yaw_bias_rad=0.0)  # 6 % too long
  has = np.zeros(N, bool)
  has[[40, 190]] = True  # a 150-frame (120 m) gap: the drift exceeds gate_m = 3 m
  out = _fuse(inc, truth, has, truth[0])
  vo = solver_np_accumulate(inc, truth[0])
  assert np.linalg.norm(vo[190, :2] - truth[190, :2]) > 2 * P.gate_m
  assert out.accepted[40] and out.accepted[190]
  fixed = _fuse(inc, truth, has, truth[0], P.replace(gate_per_m=0.0))  # a gate that never grows
  assert fixed.accepted[40] and not fixed.accepted[190]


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
    params = P.replace(lambda_smooth=0.1 * k, delta=0.5 + 0.05 * k)
    state, out = fn(state, inc, jnp.zeros((P.stride, 3)), jnp.zeros(P.stride, bool), params)
  assert np.isfinite(np.asarray(out["filtered"])).all()


# ----------------------------------------------------------------------------------------------
# Matching: confidence and ambiguity


def test_ambiguous_matches_are_not_confident():
  nodes = np.array([[0.0, 0, 0], [2.0, 0, 0], [80.0, 0, 0]])
  probs = np.array([
      [0.50, 0.45, 0.05],  # two neighbouring key-frames share the mass: not ambiguous
      [0.50, 0.00, 0.45],  # two places 80 m apart: ambiguous
      [0.90, 0.00, 0.10],  # a clear winner
      [0.30, 0.20, 0.10],  # below delta
  ])
  m = matching.matches_from_probs(probs, nodes, FusionParams())
  assert np.asarray(m.has_match).tolist() == [True, False, True, False]
  assert np.asarray(m.ambiguous).tolist() == [False, True, False, False]
  lit = matching.matches_from_probs(probs, nodes, FusionParams(), literal=True)
  assert np.asarray(lit.has_match).tolist() == [True, True, True, False]


def test_sparse_and_dense_matching_agree():
  rng = np.random.default_rng(6)
  nodes = rng.uniform(0, 30, (6, 3))
  probs = rng.uniform(size=(40, 6)) * (rng.uniform(size=(40, 6)) < 0.4)
  probs[probs.sum(1) == 0, 0] = 0.3
  fi, ni = np.nonzero(probs)
  params = FusionParams(ambiguity_ratio=0.7, ambiguity_radius_m=10.0)
  dense = matching.matches_from_probs(probs, nodes, params)
  sparse = matching.matches_from_detections(fi, ni, probs[fi, ni], nodes, 40, params)
  np.testing.assert_array_equal(np.asarray(dense.has_match), sparse.has_match)
  np.testing.assert_array_equal(np.asarray(dense.ambiguous), sparse.ambiguous)
  sel = sparse.has_match
  np.testing.assert_allclose(np.asarray(dense.targets)[sel], sparse.targets[sel], atol=1e-5)


# ----------------------------------------------------------------------------------------------
# Streaming == offline


@pytest.mark.parametrize("mode", ["default", "paper"])
def test_streaming_agrees_with_offline(mode):
  n = N  # the shape the other tests compiled for
  truth = _truth(n)
  inc = _drifted_vo(truth)
  nodes = truth[::5].copy()
  nodes[:, :2] += 0.3
  probs = np.zeros((n, len(nodes)))
  probs[::5, :] = 0.02
  probs[np.arange(0, n, 5), np.arange(len(nodes))] = 0.9
  offline = solver.fuse_offline(inc, nodes, place_probs=probs, origin=truth[0], params=P,
                                mode=mode)
  loc = streaming.StreamingLocalizer(nodes, P, mode, origin=truth[0])
  live = np.stack([loc.step(inc[i], probs[i + 1]) for i in range(n - 1)])
  np.testing.assert_allclose(live, offline.filtered[1:], atol=1e-3)
  np.testing.assert_allclose(loc.trajectory(), offline.poses, atol=1e-3)
  assert offline.accepted.sum() >= 10


def test_streaming_step_compiles_once():
  params = P
  step = jax.jit(chex.assert_max_traces(
      lambda s, i, t, h: streaming.step(s, i, t, h, params), n=1))
  state = streaming.init(jnp.zeros(3), params)
  for k in range(2 * params.stride + 1):
    state, pose, _ = step(state, jnp.array([0.8, 0.0, 0.01]), jnp.array([0.8 * k, 0.0, 0.0]),
                          jnp.asarray(k % 3 == 0))
  assert np.isfinite(np.asarray(pose)).all()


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
    out_inc, m, out_origin = solver.prepare_inputs(inc, nodes, origin=origin, **kwargs)
  except FusionInputError:
    return
  # Whatever was accepted is clean.
  assert np.isfinite(out_inc).all() and np.isfinite(out_origin).all()
  assert m.targets.shape == (len(out_inc) + 1, 3)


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
# The KITTI 00 workload of issue 5


def test_kitti00_fusion_reaches_target():
  from experiments.benchmarks import fusion_kitti

  gt = fusion_kitti.load_gt(require_shared("data", "kitti_gt", "00.txt"))
  results = fusion_kitti.run(gt, seed=0)
  for variant in fusion_kitti.VARIANTS:
    rows = results[variant]
    odo, fused = rows["odometry"], rows["default"]
    assert 2.5 < odo["t_err_percent"] < 3.5  # the workload: about 3 % VO drift
    assert fused["t_err_percent"] <= 1.0, (variant, fused)
    assert fused["t_err_percent"] < odo["t_err_percent"]
    assert fused["r_err_deg_per_m"] < odo["r_err_deg_per_m"]
    assert fused["accepted_wrong"] == 0
  # The paper's own procedure is wrecked by wrong matches as probable as right ones.
  assert results["confident"]["paper"]["t_err_percent"] > results["confident"]["odometry"][
      "t_err_percent"]
  assert results["low"]["paper"]["t_err_percent"] <= 1.5
