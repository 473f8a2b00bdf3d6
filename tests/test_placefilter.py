"""Tests of jtopo.topometric.placefilter: the discrete Bayes filter over the map's nodes.

Known answers on a small synthetic map: an L-shaped corridor of nodes 1.5 m apart, a robot
driving along it at 0.5 m a frame, one detection every frame. Every fusion here has the same
shapes (`N` frames, `K` nodes, `P`), so `solver.fuse_places` compiles once for the module.
"""

from __future__ import annotations

import jax
import numpy as np
import pytest

from jtopo import geometry
from jtopo.topometric import placefilter, solver
from jtopo.topometric.cost import FusionParams

P = FusionParams(window=16, stride=4, iterations=3)
SPACING_M = 1.5
STEP_M = 0.5
LEG = 30  # nodes a leg: the corner is at 29 * SPACING_M = 43.5 m
N = 111  # frames of a run: 55 m, through the corner
# The corridor: 30 nodes along +x, then 30 along +y (heading pi / 2).
NODES = np.concatenate([
    np.stack([np.arange(LEG) * SPACING_M, np.zeros(LEG), np.zeros(LEG)], -1),
    np.stack([np.full(LEG, (LEG - 1) * SPACING_M), np.arange(1, LEG + 1) * SPACING_M,
              np.full(LEG, np.pi / 2)], -1)])
K = len(NODES)
GRAPH = placefilter.build_graph(NODES, P.filter_neighbours)


def _corridor(start_m=0.0, n=N, reverse=False):
  """The true poses `[n, 3]` at 0.5 m a frame along the corridor from `start_m` metres in.

  `reverse`: the same places driven the other way, from the far end of the corridor back.
  """
  corner = (LEG - 1) * SPACING_M
  s = start_m + STEP_M * np.arange(n)
  if reverse:
    s = corner + LEG * SPACING_M - s
  x, y = np.minimum(s, corner), np.maximum(s - corner, 0.0)
  yaw = np.where(s > corner, np.pi / 2, 0.0)
  if reverse:
    yaw = geometry.wrap_angle(yaw + np.pi)
  assert s.min() >= 0.0 and s.max() <= corner + LEG * SPACING_M  # on the map
  return np.stack([x, y, np.asarray(yaw)], -1)


def _nearest_node(poses):
  d = np.linalg.norm(poses[:, None, :2] - NODES[None, :, :2], axis=-1)
  return np.argmin(d, axis=1)


def _fuse(increments, det_nodes, origin, params=P):
  """Fuses `[N - 1, 3]` increments with one detection (p = 0.9) a frame: (result, matches)."""
  obs_nodes, obs_probs = placefilter.observations_from_detections(
      np.arange(N), det_nodes, np.full(N, 0.9), N, params.filter_top)
  out = solver.fuse_places(np.asarray(increments, np.float32), obs_nodes, obs_probs, GRAPH,
                           np.asarray(origin, np.float32), params)
  return jax.tree.map(np.asarray, out)


def _dist(a, b):
  return np.linalg.norm(a[..., :2] - b[..., :2], axis=-1)


def test_an_odometry_that_under_reports_the_motion_keeps_the_evidence_and_the_spread():
  """Known values: a detection's weight counts the frames times the typical step when the VO
  reports less, and a motion update spreads by the expected distance when that is longer."""
  # 0.3 m of VO in 3 frames of a typical 0.5 m: 1.5 m, one spacing (full weight).
  w = placefilter.evidence_weight(0.3, GRAPH, unobserved_frames=3.0, typical_step_m=0.5)
  assert float(w) == pytest.approx(1.0)
  assert float(placefilter.evidence_weight(0.3, GRAPH)) == pytest.approx(0.2)
  assert float(placefilter.evidence_weight(0.3, GRAPH, 1.0, 0.1)) == pytest.approx(0.2)
  # From node 0, 1.5 m forward: node 1 gets most; with 6 m expected, node 3 (4.5 m) gets more.
  travel = np.array([SPACING_M, 0.0, 0.0], np.float32)
  near = np.asarray(placefilter._transition_weights(GRAPH, travel, P))[0]
  wide = np.asarray(placefilter._transition_weights(GRAPH, travel, P, 6.0))[0]
  nbr = np.asarray(GRAPH.nbr)[0]
  assert nbr[np.argmax(near)] == 1 and nbr[np.argmax(wide)] == 1
  to3 = nbr == 3
  assert wide[to3].sum() > 10 * near[to3].sum()
  sigma = np.hypot(P.filter_motion_sigma_m, P.filter_scale_sigma * 6.0)
  expected = np.exp(-0.5 * (2 * SPACING_M / sigma) ** 2)  # node 3 against node 1
  assert wide[to3].sum() / wide[nbr == 1].sum() == pytest.approx(expected, rel=1e-4)


@pytest.mark.parametrize("reverse", [False, True])
def test_right_detections_give_matches_at_the_truth(reverse):
  truth = _corridor(reverse=reverse)
  fused, m = _fuse(geometry.increments_np(truth), _nearest_node(truth), truth[0])
  assert m.has_match[1:].mean() > 0.9  # nearly every frame is matched
  assert _dist(m.targets, truth)[m.has_match].max() <= SPACING_M
  # `node` names the map's node; the target faces the way the robot drives: the node's yaw, or
  # its reverse on the way back. (At the corner node the other leg's states lie exactly 90
  # degrees off, where "facing the same way" is a tie: the legs only.)
  assert ((m.node[m.has_match] >= 0) & (m.node[m.has_match] < K)).all()
  np.testing.assert_allclose(m.targets[m.has_match, :2], NODES[m.node[m.has_match], :2],
                             atol=1e-5)
  yaw = NODES[m.node, 2] + (np.pi if reverse else 0.0)
  yaw_err = np.abs(np.asarray(geometry.angle_diff(m.targets[:, 2], yaw)))
  leg = m.has_match & (_dist(truth, NODES[LEG - 1]) > SPACING_M)
  assert leg.sum() > 0.8 * N
  assert yaw_err[leg].max() < 1e-5
  np.testing.assert_array_equal(m.has_match, fused.accepted)
  assert _dist(fused.poses, truth).max() < 0.5


@pytest.mark.parametrize("init_sigma_m", [P.filter_init_sigma_m, np.inf])
def test_kidnapped_start_is_found_again(init_sigma_m):
  """The robot starts 30 m into the corridor, but the fusion is told it starts at node 0."""
  truth = _corridor(start_m=30.0)
  origin = NODES[0]
  assert _dist(origin, truth[0]) == 30.0
  fused, m = _fuse(geometry.increments_np(truth), _nearest_node(truth), origin,
                   P.replace(filter_init_sigma_m=init_sigma_m))
  found = 20  # frames (10 m) to find the place
  assert m.has_match[found:].mean() > 0.9
  assert _dist(m.targets, truth)[found:][m.has_match[found:]].max() <= SPACING_M
  err = _dist(fused.poses, truth)
  assert err[0] == 30.0  # the given start stays fixed
  assert err[found:].max() < 2.0, err.round(1)


def test_kidnapped_midway_is_found_again():
  """After 15 m the robot is carried 25 m on along the corridor; the odometry sees one normal
  step. The belief, sure of the old place by then, finds the new one within 10 m (the
  re-localization floor spreads mass over the whole map at every motion update)."""
  jump = 30
  truth = np.concatenate([_corridor(0.0, jump), _corridor(40.0, N - jump)])
  inc = geometry.increments_np(truth)
  inc[jump - 1] = [STEP_M, 0.0, 0.0]
  fused, m = _fuse(inc, _nearest_node(truth), truth[0])
  found = jump + 20
  assert m.has_match[found:].mean() > 0.9
  assert _dist(m.targets, truth)[found:][m.has_match[found:]].max() <= SPACING_M
  err = _dist(fused.poses, truth)
  assert err[:jump - P.window - P.stride].max() < 0.5
  assert err[found:].max() < 2.0, err.round(1)


def test_half_the_detections_wrong_are_rejected():
  """Every other frame on average sees a random node at least 10 m away, as probable as the
  right one; the odometry is 5 % too long and turns 0.003 rad a frame too much."""
  rng = np.random.default_rng(0)
  truth = _corridor()
  inc = geometry.increments_np(truth)
  inc[:, 0] *= 1.05
  inc[:, 2] += 0.003
  vo = geometry.accumulate_np(inc, truth[0])
  det = _nearest_node(truth)
  wrong = rng.uniform(size=N) < 0.5
  for i in np.nonzero(wrong)[0]:
    det[i] = rng.choice(np.nonzero(_dist(NODES, truth[i]) > 10.0)[0])
  assert 0.4 < wrong.mean() < 0.6
  fused, m = _fuse(inc, det, truth[0])
  right = _dist(m.targets, truth) <= SPACING_M
  assert m.has_match.sum() > N / 3
  assert (m.has_match & ~right).sum() <= 0.02 * m.has_match.sum()
  err, err_vo = _dist(fused.poses, truth), _dist(vo, truth)
  assert err_vo.max() > 5.0
  assert err.max() < err_vo.max() / 4, (err.max(), err_vo.max())
  assert err.mean() < err_vo.mean() / 4, (err.mean(), err_vo.mean())


def test_observations_keep_the_top_detections_of_each_frame():
  # Rows in any order; frame 3 holds five, two of them tied at 0.5.
  frames = [3, 0, 3, 3, 3, 3, 2]
  nodes = [7, 4, 9, 2, 5, 1, 6]
  probs = [0.5, 0.8, 0.9, 0.5, 0.1, 0.3, 0.0]
  obs_nodes, obs_probs = placefilter.observations_from_detections(frames, nodes, probs, 5, 3)
  assert obs_nodes.shape == obs_probs.shape == (5, 3)
  assert obs_nodes.tolist() == [[4, -1, -1], [-1, -1, -1], [6, -1, -1], [9, 2, 7],
                                [-1, -1, -1]]
  np.testing.assert_allclose(obs_probs, [[0.8, 0, 0], [0, 0, 0], [0, 0, 0], [0.9, 0.5, 0.5],
                                         [0, 0, 0]])
  # The dense form keeps the same top nodes.
  dense = np.zeros((5, 10))
  dense[frames, nodes] = probs
  d_nodes, d_probs = placefilter.observations_from_probs(dense, 3)
  np.testing.assert_array_equal(np.asarray(d_nodes)[3], [9, 2, 7])
  np.testing.assert_allclose(np.asarray(d_probs), obs_probs)
  assert (np.asarray(d_nodes)[[1, 4]] == -1).all()


@pytest.mark.parametrize("max_neighbours", [4, 16])
def test_graph_states_are_nodes_and_their_reverses(max_neighbours):
  # Five nodes 2 m apart on a line and one on top of node 2: coincident states.
  nodes = np.array([[0.0, 0, 0.1], [2.0, 0, 0.2], [4.0, 0, 3.1], [6.0, 0, -3.1], [8.0, 0, 0.0],
                    [4.0, 0, 1.0]])
  k = len(nodes)
  g = jax.tree.map(np.asarray, placefilter.build_graph(nodes, max_neighbours))
  assert g.num_nodes == k
  assert g.poses.shape == (2 * k, 3) and g.nbr.shape == (2 * k, max_neighbours)
  np.testing.assert_allclose(g.poses[:k], nodes, atol=1e-6)
  np.testing.assert_allclose(g.poses[k:, :2], nodes[:, :2], atol=1e-6)
  yaw_back = np.asarray(geometry.angle_diff(g.poses[k:, 2], nodes[:, 2] + np.pi))
  np.testing.assert_allclose(yaw_back, 0.0, atol=1e-6)
  assert (np.abs(g.poses[:, 2]) <= np.pi).all()
  # Each state is first in its own row, though its twin (and node 5) share its position.
  np.testing.assert_array_equal(g.nbr[:, 0], np.arange(2 * k))
  np.testing.assert_array_equal(g.nbr_d2[:, 0], 0.0)
  assert g.nbr_ok[:, 0].all() and g.nbr_same[:, 0].all()
  for i in range(2 * k):
    real = g.nbr[i][g.nbr_ok[i]]
    assert len(set(real.tolist())) == len(real)  # no state twice
    d2 = np.sum((g.poses[real, :2] - g.poses[i, :2]) ** 2, axis=-1)
    np.testing.assert_allclose(g.nbr_d2[i][g.nbr_ok[i]], d2, atol=1e-5)
    twin = (i + k) % (2 * k)
    if twin in real:
      assert not g.nbr_same[i][g.nbr_ok[i]][real.tolist().index(twin)]  # faces the other way
  assert g.nbr_ok.sum(axis=1).tolist() == [min(max_neighbours, 2 * k)] * (2 * k)
  assert float(g.spacing_m) == 2.0  # the median distance to the nearest other node


def test_graph_of_one_node_and_of_none():
  g = placefilter.build_graph(np.array([[1.0, 2.0, 0.5]]), 4)
  np.testing.assert_array_equal(np.asarray(g.nbr)[:, :2], [[0, 1], [1, 0]])
  assert np.asarray(g.nbr_ok).sum() == 4 and float(g.spacing_m) == 1.0
  with pytest.raises(ValueError, match="no nodes"):
    placefilter.build_graph(np.zeros((0, 3)))
