"""Gradients through the fusion: finite everywhere, and equal to central finite differences.

`jax.grad` of a smooth loss of the fused poses with respect to the VO increments, the place
probabilities, the verified relative poses and the continuous `FusionParams`, in both modes,
through `fuse_matches`, `fuse_places`, `fuse_batch` and the streaming localizer's step. The
checks run in float64 on an L-shaped corridor (nodes every metre, odometry 10 % long, confident
places on 30 % of the frames, a few standing-still frames, a padded last block) and on the
classical inputs of the rendered smoke route. A finite difference along a random direction
moves no discrete decision (the filter's argmax, the gates, the thresholds), so it measures
the same smooth branch as the gradient.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import enable_x64

from experiments.configs import vonet
from jtopo import geometry, localization, sim
from jtopo.data import keyframes
from jtopo.models import classical
from jtopo.topometric import (FusionParams, build_graph, fuse_batch, fuse_matches, fuse_places,
                              observations_from_probs, solver, streaming)

# Small shapes, so each gradient compiles once and quickly.
P = FusionParams(window=8, stride=4, iterations=3, filter_neighbours=8, filter_top=3)
N = 122  # 121 increments: not a multiple of the stride, so the last block is padded
STEP_M = 0.5
EPS = 1e-6
MAX_REL_ERR = 1e-3  # float64 (the measured errors are below 1e-4)
# Fields that act only through comparisons: their gradient is 0 by construction.
DISCRETE_FIELDS = ("delta", "filter_confidence", "reset_m", "reset_confidence",
                   "reset_persist_m", "odo_failure_factor")


def _corridor(seed=0, n=N):
  """L-shaped corridor: `(vo [n-1, 3], nodes [K, 3], probs [n, K], relative [n, K, 3], truth)`.

  Straight for half the frames, a left turn, straight again; nodes every metre along the truth.
  The odometry is 10 % long with a little noise and stands still for three frames; 30 % of the
  frames detect their nearest node at 0.8-0.95 and a neighbour at less, and half of those are
  verified (the true pose in the node's frame, a few cm off; NaN elsewhere).
  """
  rng = np.random.default_rng(seed)
  inc = np.tile([STEP_M, 0.0, 0.0], (n - 1, 1))
  inc[n // 2, 2] = np.pi / 2
  truth = geometry.accumulate_np(inc, np.zeros(3))
  s = np.r_[0.0, np.cumsum(np.full(n - 1, STEP_M))]
  nodes = truth[np.searchsorted(s, np.arange(0.0, s[-1], 1.0))]
  vo = inc.copy()
  vo[:, :2] *= 1.1
  vo[:, 0] += rng.normal(0.0, 0.01, n - 1)
  vo[:, 2] += rng.normal(0.0, 0.002, n - 1)
  vo[n // 4:n // 4 + 3] = 0.0
  k = len(nodes)
  probs = np.zeros((n, k))
  relative = np.full((n, k, 3), np.nan)
  frames = rng.choice(np.arange(1, n), int(0.3 * n), replace=False)
  nearest = np.linalg.norm(truth[frames, None, :2] - nodes[None, :, :2], axis=-1).argmin(1)
  probs[frames, nearest] = rng.uniform(0.8, 0.95, len(frames))
  other = np.clip(nearest + rng.choice([-2, -1, 1, 2], len(frames)), 0, k - 1)
  other = np.where(other == nearest, (nearest + 3) % k, other)
  probs[frames, other] = rng.uniform(0.02, 0.08, len(frames))
  checked = frames[::2]
  near = nearest[::2]
  relative[checked, near] = geometry.between_np(nodes[near], truth[checked])
  relative[checked, near, :2] += rng.normal(0.0, 0.05, (len(checked), 2))
  return vo, nodes, probs, relative, truth


def _weights(n, seed=1):
  """Fixed random weights `[n, 4]` of the loss' features."""
  return jnp.asarray(np.random.default_rng(seed).normal(size=(n, 4)))


def _loss(poses, weights):
  """A smooth loss of poses `[n, 3]`: random weights on x, y, cos yaw, sin yaw."""
  feats = jnp.stack([poses[:, 0], poses[:, 1], jnp.cos(poses[:, 2]), jnp.sin(poses[:, 2])], -1)
  return jnp.sum(weights * feats) / poses.shape[0]


def _params64(params=P):
  return jax.tree.map(lambda v: jnp.asarray(v, jnp.float64), params)


def _relative_obs(relative, obs_nodes):
  """`[n, M, 3]` the verified poses of each frame's detections (NaN where none)."""
  rows = jnp.arange(obs_nodes.shape[0])[:, None]
  return jnp.where((obs_nodes >= 0)[..., None], relative[rows, jnp.maximum(obs_nodes, 0)],
                   jnp.nan)


def _direction(name, x, rng):
  """A random direction for argument `name`: zero where a move would change a decision (a
  probability or weight of 0 becoming a match, a standing-still step starting to move) or on
  NaN entries; relative for the parameters."""
  if name == "params":
    leaves, tree = jax.tree.flatten(x)
    return jax.tree.unflatten(tree, [jnp.asarray(rng.normal() * max(abs(float(v)), 1e-2))
                                     for v in leaves])
  v = rng.normal(size=np.shape(x))
  if name in ("probs", "weights"):
    v = v * (np.asarray(x) > 0) * 0.01
  if name == "relative":
    v = np.where(np.isfinite(np.asarray(x)), v * 0.05, 0.0)
  if name == "increments":
    # A standing-still step is a kink (its length |u|), and moving it either way makes it a
    # moving step (the tracking check counts those): no difference quotient of the gradient.
    v = v * np.array([0.02, 0.02, 0.002]) * np.any(np.asarray(x) != 0, axis=-1, keepdims=True)
  return jnp.asarray(v)


def check_gradients(value_and_grad, args, names, seed=0, directions=2):
  """Asserts finite gradients and the central differences along random directions of each
  argument in `names`; returns `{name: max relative error}`."""
  _, grads = value_and_grad(args)
  for path, leaf in jax.tree_util.tree_leaves_with_path(grads):
    assert np.isfinite(np.asarray(leaf)).all(), jax.tree_util.keystr(path)
  rng = np.random.default_rng(seed)
  errors = {}
  for name in names:
    worst = 0.0
    for _ in range(directions):
      v = _direction(name, args[name], rng)
      moved = lambda sign: {**args, name: jax.tree.map(
          lambda x, d: jnp.where(d != 0, x + sign * EPS * d, x), args[name], v)}
      fd = (float(value_and_grad(moved(1.0))[0]) - float(value_and_grad(moved(-1.0))[0])) / (
          2 * EPS)
      an = float(sum(jnp.vdot(g, d) for g, d in zip(jax.tree.leaves(grads[name]),
                                                    jax.tree.leaves(v))))
      worst = max(worst, abs(fd - an) / max(abs(fd), abs(an), 1e-9))
    errors[name] = worst
  print({k: f"{v:.1e}" for k, v in errors.items()})
  for name, err in errors.items():
    assert err <= MAX_REL_ERR, (name, err)
  return grads


@pytest.fixture(scope="module")
def corridor():
  return _corridor()


@pytest.mark.parametrize("mode", ["default", "paper"])
def test_fuse_places_gradients_match_finite_differences(corridor, mode):
  vo, nodes, probs, relative, _ = corridor
  graph = build_graph(nodes, P.filter_neighbours)
  with enable_x64():
    weights = _weights(N)
    top = P.filter_top if mode == "default" else 1

    @jax.jit
    @jax.value_and_grad
    def value_and_grad(args):
      obs_nodes, obs_probs = observations_from_probs(args["probs"], top)
      rel = _relative_obs(args["relative"], obs_nodes) if mode == "default" else None
      out, _ = fuse_places(args["increments"], obs_nodes, obs_probs, graph, jnp.zeros(3),
                           args["params"], mode, rel)
      return _loss(out.poses, weights)

    args = {"increments": jnp.asarray(vo), "probs": jnp.asarray(probs),
            "relative": jnp.asarray(relative), "params": _params64()}
    names = ["increments", "probs", "params"] + (["relative"] if mode == "default" else [])
    grads = check_gradients(value_and_grad, args, names)
    g_prob = np.asarray(grads["probs"])
    assert np.all(g_prob[probs == 0] == 0)
    if mode == "default":
      # The place filter's belief carries the probabilities into the match weights, and a
      # verified detection's pose is its match's target.
      assert np.abs(g_prob).max() > 0
      assert np.abs(np.nan_to_num(np.asarray(grads["relative"]))).max() > 0
    else:
      # The paper's rule uses a probability only to compare it with delta.
      assert np.all(g_prob == 0)
    for field in DISCRETE_FIELDS:
      assert float(getattr(grads["params"], field)) == 0.0, field
    assert float(grads["params"].lambda_smooth) != 0.0


@pytest.mark.parametrize("mode", ["default", "paper"])
@pytest.mark.parametrize("n", [6, N])
def test_fuse_matches_gradients_match_finite_differences(corridor, mode, n):
  """Also a sequence shorter than the window: every slot of its windows is virtual or
  padding."""
  vo, nodes, probs, _, _ = corridor
  has = probs.max(1) > 0
  targets = nodes[probs.argmax(1)]
  with enable_x64():
    weights = _weights(n)

    @jax.jit
    @jax.value_and_grad
    def value_and_grad(args):
      out = fuse_matches(args["increments"], args["targets"], args["weights"], jnp.zeros(3),
                         args["params"], mode)
      return _loss(out.poses, weights)

    w = np.where(has, probs.max(1), 0.0)
    if n < N:  # the short sequence has a match too
      w[3] = 0.9
    args = {"increments": jnp.asarray(vo[:n - 1]), "targets": jnp.asarray(targets[:n]),
            "weights": jnp.asarray(w[:n]), "params": _params64()}
    names = ["increments", "targets", "params"] + (["weights"] if mode == "default" else [])
    grads = check_gradients(value_and_grad, args, names)
    assert np.abs(np.asarray(grads["increments"])).max() > 0
    assert np.abs(np.asarray(grads["targets"])).max() > 0


@pytest.mark.parametrize("mode", ["default", "paper"])
def test_fuse_batch_gradients_are_those_of_each_trajectory(mode):
  """vmap turns the solver's branches into selects that run both sides; the gradient stays
  finite and equal to `fuse_matches`' of each trajectory (whose gradient the test above checks
  against finite differences)."""
  n = 42
  batch = [_corridor(seed, n) for seed in (0, 1)]
  with enable_x64():
    weights = _weights(n)
    inc = jnp.asarray(np.stack([b[0] for b in batch]))
    targets = jnp.asarray(np.stack([b[1][b[2].argmax(1)] for b in batch]))
    w = jnp.asarray(np.stack([b[2].max(1) for b in batch]))
    origin = jnp.zeros((2, 3))
    params = _params64()

    def batch_loss(inc, targets, w, params):
      out = fuse_batch(inc, targets, w, origin, params, mode)
      return jax.vmap(_loss, in_axes=(0, None))(out.poses, weights).sum()

    def one_loss(inc, targets, w, params):
      return _loss(fuse_matches(inc, targets, w, jnp.zeros(3), params, mode).poses, weights)

    argnums = (0, 1, 2, 3)
    g_batch = jax.jit(jax.grad(batch_loss, argnums))(inc, targets, w, params)
    g_one = jax.jit(jax.grad(one_loss, argnums))
    each = [g_one(inc[b], targets[b], w[b], params) for b in range(2)]
    for path, leaf in jax.tree_util.tree_leaves_with_path(g_batch):
      assert np.isfinite(np.asarray(leaf)).all(), jax.tree_util.keystr(path)
    for k in range(3):
      np.testing.assert_allclose(np.asarray(g_batch[k]), np.stack([e[k] for e in each]),
                                 rtol=1e-7, atol=1e-12)
    summed = jax.tree.map(lambda a, b: a + b, each[0][3], each[1][3])
    for a, b in zip(jax.tree.leaves(g_batch[3]), jax.tree.leaves(summed)):
      np.testing.assert_allclose(float(a), float(b), rtol=1e-7, atol=1e-12)


def _streaming_value_and_grad(graph, weights, mode):
  """Value and gradient of `_loss` of the poses `streaming.step` returns, scanned over frames."""
  top = P.filter_top if mode == "default" else 1

  @jax.jit
  @jax.value_and_grad
  def value_and_grad(args):
    params = args["params"]
    obs_nodes, obs_probs = observations_from_probs(args["probs"], top)
    rel = _relative_obs(args["relative"], obs_nodes)
    origin = jnp.zeros(3, jnp.float64)
    state = streaming.init(origin, graph, params, mode)

    def body(state, xs):
      inc, obs_n, obs_p, obs_rel = xs
      state, pose, _ = streaming.step(state, inc, obs_n, obs_p, graph, params, mode, obs_rel,
                                      True)
      return state, pose

    _, poses = jax.lax.scan(body, state, (args["increments"], obs_nodes[1:], obs_probs[1:],
                                          rel[1:]))
    return _loss(jnp.concatenate([origin[None], poses]), weights)

  return value_and_grad


@pytest.mark.parametrize("mode", ["default", "paper"])
def test_streaming_step_gradients_match_finite_differences(corridor, mode):
  """The per-frame localizer's step, scanned over the corridor, differentiated end to end."""
  vo, nodes, probs, relative, _ = corridor
  n = 64
  graph = build_graph(nodes, P.filter_neighbours)
  with enable_x64():
    value_and_grad = _streaming_value_and_grad(graph, _weights(n), mode)
    args = {"increments": jnp.asarray(vo[:n - 1]), "probs": jnp.asarray(probs[:n]),
            "relative": jnp.asarray(relative[:n]), "params": _params64()}
    names = ["increments", "probs", "params"] + (["relative"] if mode == "default" else [])
    grads = check_gradients(value_and_grad, args, names)
    if mode == "default":
      assert np.abs(np.asarray(grads["probs"])).max() > 0


@pytest.fixture(scope="module")
def smoke_route_inputs():
  """The rendered smoke route's query run: ORB RGB-D increments, HOG place probabilities (a
  node's best mapping frame of its place, top 5 a frame) and the nodes, in frame 0's axes."""
  route = sim.default_route(**dict(vonet.get_config("smoke").route_kwargs), depth=True,
                            progress=False)
  topomap = keyframes.load_or_select(route)
  query = route["query_run"]
  frames = list(query.iter_rgb())
  d, _ = topomap.best_in_place(classical.hog_distances(list(route.map_run.iter_rgb()), frames))
  nodes, p = classical.place_probabilities(d, 5)
  probs = np.zeros((len(frames), topomap.num_nodes))
  np.put_along_axis(probs, nodes, p, axis=1)
  inc = classical.orb_rgbd_vo(frames, [query.load_depth_m(i) for i in range(len(frames))],
                              localization.camera_intrinsics(route), axes=route.camera_se2)
  gt = np.asarray(query.poses, np.float64)
  return np.asarray(inc, np.float64), solver.to_local(topomap.node_poses, gt[0]), probs


@pytest.mark.parametrize("mode", ["default", "paper"])
def test_gradients_on_the_smoke_routes_real_inputs(smoke_route_inputs, mode):
  inc, nodes, probs = smoke_route_inputs
  params = FusionParams(window=8, stride=4, iterations=3)
  graph = build_graph(nodes, params.filter_neighbours)
  with enable_x64():
    weights = _weights(len(probs))
    top = params.filter_top if mode == "default" else 1

    @jax.jit
    @jax.value_and_grad
    def value_and_grad(args):
      obs_nodes, obs_probs = observations_from_probs(args["probs"], top)
      out, _ = fuse_places(args["increments"], obs_nodes, obs_probs, graph, jnp.zeros(3),
                           args["params"], mode)
      return _loss(out.poses, weights)

    args = {"increments": jnp.asarray(inc), "probs": jnp.asarray(probs),
            "params": _params64(params)}
    grads = check_gradients(value_and_grad, args, ["increments", "probs", "params"])
    assert np.abs(np.asarray(grads["increments"])).max() > 0
