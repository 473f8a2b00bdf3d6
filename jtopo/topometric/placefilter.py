"""A discrete Bayes filter over the map's nodes: which place the robot is at, from VO and places.

The belief `b [K]` is the probability that node k is the robot's nearest node. Two updates:

* Motion (the odometry): the VO increments are composed into `travel` until it covers the map's
  node spacing; then the belief moves along the map, node i sending its mass to the nodes near
  the predicted position `n_i ⊕ travel` (Gaussian weights, sigma growing with the distance, so
  a scale error of the odometry is absorbed), and a small share `floor` of the mass is spread
  over the whole map: the filter can always find its place again (global re-localization after
  a kidnapping, a long stretch of wrong matches or a large odometry error).
  Where the VO reports less motion than its typical step (a tracking failure), the spread
  grows with the distance the robot usually covers in the frames since the last update.
* Observation (the place recogniser): a frame's top-M node probabilities, blurred over the
  neighbouring nodes (`filter_obs_sigma` node spacings: a neighbouring key-frame is nearly
  right), multiply the belief by
  the likelihood `1 + gain * score`. The likelihood never falls below 1, so a wrong detection
  can only raise a wrong node, never erase the right one.

The filter emits a match at a frame when one of the frame's detected nodes holds, with the nodes
within `filter_radius` node spacings of it, a belief mass of at least `filter_confidence`; the
match's target is that node's pose and its weight the mass. This replaces hard gates: a match is used
because the sequence of detections and the odometry agree on it, not because it lies near a
drifting estimate.

`filter_places` runs forward (causal, what the streaming localizer does). With
`smooth=True` it also runs the backward pass (forward-backward smoothing, offline only).

The neighbour graph (`build_graph`) keeps the `max_neighbours` nearest nodes of every node, so
each update costs O(K * max_neighbours), whatever the map's shape (loops, crossings, branches).

>>> import numpy as np
>>> nodes = np.stack([np.arange(20.0) * 2.0, np.zeros(20), np.zeros(20)], -1)
>>> g = build_graph(nodes)
>>> inc = np.tile([0.5, 0.0, 0.0], (39, 1))
>>> obs_nodes = np.round(np.arange(40) * 0.25).astype(int)[:, None]  # the nearest node
>>> m = filter_places(inc, obs_nodes, np.full((40, 1), 0.9), g, np.zeros(3), FusionParams())
>>> int(m.has_match.sum()) > 30, float(abs(m.targets[39, 0] - 19.5)) <= 1.0
(True, True)
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
from scipy import spatial

from jtopo import geometry
from jtopo.topometric.cost import FusionParams
from jtopo.topometric.matching import Matches

Array = jax.Array
# The running mean of the VO step length forgets with this rate per frame (about 200 frames of
# memory).
STEP_RATE = 0.005


@flax.struct.dataclass
class PlaceGraph:
  """The filter's states with their nearest neighbours (its motion and blur support).

  A state is a node with a direction: `2 K` states, state `k < K` being node k as mapped and
  state `K + k` the same place travelled the other way (a corridor the mapping run passed only
  in the opposite direction). Motion updates move each state along its own heading, so the
  belief tells the two apart even where the detections cannot.

  Attributes:
    poses: `[2K, 3]` state poses in the fusion's (local) frame (`K + k` has node k's yaw + pi).
    nbr: `[2K, M]` int32 indices of each state's M nearest states, itself first.
    nbr_d2: `[2K, M]` their squared distances (m^2).
    nbr_same: `[2K, M]` bool, the neighbour faces within 90 degrees of the state's heading.
    nbr_ok: `[2K, M]` bool, real neighbours (False for padding on maps with few nodes).
    spacing_m: the median distance of a node to its nearest other node.
    nbr_dx, nbr_dy: `[2K, M]` each neighbour's position in the state's own axes (m), and
    nbr_dyaw: `[2K, M]` its heading relative to the state's (rad, wrapped): the motion
      update needs only these and the travel, no trigonometry per neighbour.
  """
  poses: Array
  nbr: Array
  nbr_d2: Array
  nbr_same: Array
  nbr_ok: Array
  spacing_m: Array
  nbr_dx: Array
  nbr_dy: Array
  nbr_dyaw: Array

  @property
  def num_nodes(self) -> int:
    return self.poses.shape[0] // 2


def build_graph(node_poses, max_neighbours: int = 16) -> PlaceGraph:
  """The `PlaceGraph` of `[K, 3]` node poses (numpy, k-d tree; run once per map)."""
  nodes = np.asarray(node_poses, np.float64)
  k = len(nodes)
  if k == 0:
    raise ValueError("the map has no nodes")
  if k > 1:
    d, _ = spatial.cKDTree(nodes[:, :2]).query(nodes[:, :2], k=2)
    spacing = float(np.median(d[:, 1]))
  else:
    spacing = 1.0
  spacing = spacing if spacing > 1e-6 else 1.0
  flipped = nodes.copy()
  flipped[:, 2] = np.mod(nodes[:, 2] + 2 * np.pi, 2 * np.pi) - np.pi
  poses = np.concatenate([nodes, flipped])
  n = 2 * k
  m = min(max_neighbours, n)
  dist, idx = spatial.cKDTree(poses[:, :2]).query(poses[:, :2], k=m)
  dist, idx = np.reshape(dist, (n, m)), np.reshape(idx, (n, m))
  # Put each state first in its own row (its twin shares its position).
  rows = np.arange(n)
  hit = idx == rows[:, None]
  missing = ~hit.any(axis=1)
  idx[missing, -1], dist[missing, -1] = rows[missing], 0.0
  self_col = np.argmax(idx == rows[:, None], axis=1)
  idx[rows, self_col], idx[rows, 0] = idx[rows, 0], rows
  dist[rows, self_col], dist[rows, 0] = dist[rows, 0], 0.0
  pad = max_neighbours - m
  ok = np.ones((n, m), bool)
  if pad:
    idx = np.pad(idx, ((0, 0), (0, pad)), constant_values=0)
    dist = np.pad(dist, ((0, 0), (0, pad)), constant_values=0.0)
    ok = np.pad(ok, ((0, 0), (0, pad)), constant_values=False)
  same = np.cos(poses[idx, 2] - poses[:, None, 2]) > 0
  rel = geometry.between_np(np.broadcast_to(poses[:, None], idx.shape + (3,)), poses[idx])
  return PlaceGraph(jnp.asarray(poses, jnp.float32), jnp.asarray(idx, jnp.int32),
                    jnp.asarray(dist ** 2, jnp.float32), jnp.asarray(same & ok),
                    jnp.asarray(ok), jnp.float32(spacing),
                    *(jnp.asarray(rel[..., i], jnp.float32) for i in range(3)))


@flax.struct.dataclass
class FilterState:
  """The filter between two frames.

  Attributes:
    belief: `[K]` the posterior over the nodes.
    travel: `[3]` the odometry not yet applied by a motion update.
    unobserved_m: VO metres since the last frame with a detection.
    unobserved_frames: frames since the last frame with a detection.
    step_sum: a running mean of the VO step length forgetting at `STEP_RATE` a frame, and
    step_norm: its normalizer (`step_sum / step_norm` is the typical step, unbiased from the
      first frame): the expected travel of a frame where the odometry under-reports the
      motion (a tracking failure).
    travel_frames: frames since the last motion update.
  """
  belief: Array
  travel: Array
  unobserved_m: Array
  unobserved_frames: Array
  step_sum: Array
  step_norm: Array
  travel_frames: Array


def init_belief(graph: PlaceGraph, origin, params: FusionParams, dtype=jnp.float32):
  """The belief `[2K]` (in `dtype`) at frame 0: around `origin` (sigma `filter_init_sigma_m`;
  inf = anywhere), facing its yaw (sigma `filter_heading_sigma_rad`)."""
  origin = jnp.asarray(origin, dtype)
  d2 = jnp.sum((graph.poses[:, :2] - origin[:2]) ** 2, axis=-1)
  sigma = jnp.asarray(params.filter_init_sigma_m, dtype)
  dyaw = geometry.angle_diff(graph.poses[:, 2], origin[2])
  # An inf sigma's branch divides by 1 instead, so its gradient is 0, not inf * 0.
  finite = jnp.isfinite(sigma)
  logb = (jnp.where(finite, -0.5 * d2 / jnp.square(jnp.where(finite, sigma, 1.0)), 0.0)
          - 0.5 * jnp.square(dyaw / params.filter_heading_sigma_rad))
  b = jnp.exp(logb - jnp.max(logb))
  b = b / jnp.sum(b)
  k = b.shape[0]
  return (1.0 - params.filter_floor) * b + params.filter_floor / k


def init(graph: PlaceGraph, origin, params: FusionParams, dtype=jnp.float32) -> FilterState:
  """The filter's state at frame 0, in `dtype` (float32, or float64 for float64 inputs)."""
  zero = jnp.zeros((), dtype)
  return FilterState(init_belief(graph, origin, params, dtype), jnp.zeros(3, dtype),
                     graph.spacing_m.astype(dtype), zero, zero, zero, zero)


def _transition_weights(graph: PlaceGraph, travel, params: FusionParams, expected_m=0.0):
  """`[K, M]` row-stochastic weights from node i to its neighbours after moving by `travel`.

  The spread grows with the distance travelled: the VO's, or `expected_m` (the frames since the
  last update times the typical step) when that is longer, so where the odometry under-reports
  the motion the belief still spreads as far as the robot usually moves.
  """
  # In each state's axes: the neighbour's offset from the predicted position `travel`, and its
  # heading from the predicted heading, wrapped to [-pi, pi].
  d2 = jnp.square(graph.nbr_dx - travel[0]) + jnp.square(graph.nbr_dy - travel[1])
  turn = graph.nbr_dyaw - travel[2]
  dyaw = turn - 2.0 * jnp.pi * jnp.round(turn / (2.0 * jnp.pi))
  dist = jnp.maximum(geometry.safe_norm(travel[:2]), expected_m)
  var = params.filter_motion_sigma_m ** 2 + (params.filter_scale_sigma * dist) ** 2
  logw = -0.5 * d2 / var - 0.5 * jnp.square(dyaw / params.filter_heading_sigma_rad)
  logw = jnp.where(graph.nbr_ok, logw, -jnp.inf)
  e = jnp.exp(logw - _row_reduce(jnp.maximum, logw)[:, None])
  return e / _row_reduce(jnp.add, e)[:, None]


def _row_reduce(op, x):
  """`op` over the few columns of `x` `[S, M]`, one column after the other (XLA:CPU reduces a
  short minor axis many times slower than it combines its columns elementwise)."""
  out = x[:, 0]
  for m in range(1, x.shape[1]):
    out = op(out, x[:, m])
  return out


def predict(belief, graph: PlaceGraph, travel, params: FusionParams, expected_m=0.0):
  """The motion update `b'_j = sum_i b_i T_ij`, then the re-localization floor."""
  w = _transition_weights(graph, travel, params, expected_m)
  moved = jnp.zeros_like(belief).at[graph.nbr].add(belief[:, None] * w)
  k = belief.shape[0]
  return (1.0 - params.filter_floor) * moved + params.filter_floor / k


def retrodict(message, graph: PlaceGraph, travel, params: FusionParams, expected_m=0.0):
  """The backward message through the same transition: `m'_i = sum_j T_ij m_j`."""
  w = _transition_weights(graph, travel, params, expected_m)
  k = message.shape[0]
  return ((1.0 - params.filter_floor) * _row_reduce(jnp.add, w * message[graph.nbr])
          + params.filter_floor * jnp.sum(message) / k)


def observation_score(graph: PlaceGraph, obs_nodes, obs_probs, params: FusionParams):
  """`[2K]` score in [0, 1]: the frame's detections `[M]` (node index or -1) blurred to the
  neighbouring states; the states facing the other way get `filter_reverse_evidence` of it (a
  corridor can look alike both ways; the motion tells the directions apart)."""
  ok = obs_nodes >= 0
  nodes = jnp.where(ok, obs_nodes, 0)
  p = jnp.where(ok, obs_probs, 0.0)
  sigma_m = params.filter_obs_sigma * graph.spacing_m
  blur = jnp.exp(-0.5 * graph.nbr_d2[nodes] / sigma_m ** 2)
  blur = blur * jnp.where(graph.nbr_same[nodes], 1.0, params.filter_reverse_evidence)
  blur = jnp.where(graph.nbr_ok[nodes], blur, 0.0)
  k = graph.poses.shape[0]
  score = jnp.zeros((k,), p.dtype).at[graph.nbr[nodes]].max(p[:, None] * blur)
  return score


def likelihood(score, params: FusionParams, weight=1.0):
  """`(1 + gain * score) ** weight`: `weight` in [0, 1] is the detection's share of evidence."""
  return jnp.exp(weight * jnp.log1p(params.filter_obs_gain * score))


def evidence_weight(unobserved_m, graph: PlaceGraph, unobserved_frames=0.0,
                    typical_step_m=0.0):
  """The weight of a frame's detection: the distance since the last one, in node spacings.

  Consecutive frames of one place see nearly the same image, so their detections are not
  independent: a recogniser says about one thing per node passed, however often it is asked.
  The distance is the VO's, or the frames times the typical VO step when that is longer: an
  odometry that stops tracking (and reports almost no motion) must not silence the recogniser,
  which is then the only source of information. Capped at 1, so sparse detections (one a
  key-frame) count fully.
  """
  dist = jnp.maximum(unobserved_m, unobserved_frames * typical_step_m)
  return jnp.clip(dist / graph.spacing_m, 0.0, 1.0)


def _normalize(b):
  return b / jnp.maximum(jnp.sum(b), 1e-30)


def _step_travel(state: FilterState, increment, graph: PlaceGraph, params: FusionParams):
  """Composes the increment into `travel`; returns (applied?, travel to apply, new travel)."""
  travel = geometry.compose(state.travel, increment)
  move = geometry.safe_norm(travel[:2]) >= graph.spacing_m
  return move, travel, jnp.where(move, jnp.zeros_like(travel), travel)


def step(state: FilterState, increment, obs_nodes, obs_probs, graph: PlaceGraph,
         params: FusionParams):
  """One frame: motion by `increment` `[3]`, then the detections `[M]`. Returns (state, out).

  `out` holds the posterior `belief [K]`, the prior `prior [K]`, the `score [K]`, `moved`
  (whether the motion update ran), `travel [3]` (what it moved by) and `expected` (the frames
  since the last update times the typical step).
  """
  move, travel, rest = _step_travel(state, increment, graph, params)
  step_m = geometry.safe_norm(increment[:2])
  step_sum = (1.0 - STEP_RATE) * state.step_sum + STEP_RATE * step_m
  step_norm = (1.0 - STEP_RATE) * state.step_norm + STEP_RATE
  typical = step_sum / step_norm
  expected = (state.travel_frames + 1.0) * typical
  prior = jax.lax.cond(move, lambda b: predict(b, graph, travel, params, expected),
                       lambda b: b, state.belief)
  score = observation_score(graph, obs_nodes, obs_probs, params)
  has_obs = jnp.any((obs_nodes >= 0) & (obs_probs > 0))
  unobserved = state.unobserved_m + step_m
  frames = state.unobserved_frames + 1.0
  weight = jnp.where(has_obs, evidence_weight(unobserved, graph, frames, typical), 0.0)
  belief = _normalize(prior * likelihood(score, params, weight))
  state = FilterState(belief, rest, jnp.where(has_obs, 0.0, unobserved),
                      jnp.where(has_obs, 0.0, frames), step_sum, step_norm,
                      jnp.where(move, 0.0, state.travel_frames + 1.0))
  return state, {"belief": belief, "score": score, "weight": weight, "moved": move,
                 "travel": travel, "expected": expected}


def match_from_belief(belief, obs_nodes, obs_probs, graph: PlaceGraph, params: FusionParams,
                      obs_relative=None):
  """The frame's match from its posterior: `(target [3], confident bool, mass, state, metric)`.

  The candidates are the frame's detected nodes (its top `M`), each in both directions; a
  candidate's mass is the posterior of the states within `filter_radius` node spacings of it
  that face its way. The best candidate is the match: its node's position, with the node's yaw
  or its reverse, as the belief says the robot travels. The recogniser says where, the filter
  says whether (and which way). Where the best candidate's detection is verified
  (`obs_relative` `[M, 3]` finite: the query's pose in the node's frame), the target is that
  pose, `node ⊕ relative`, and `metric` is True; where other candidates within
  `filter_radius` node spacings of it are verified too, the one the query stands nearest
  (the smallest measured offset) gives the pose.
  """
  k = graph.num_nodes
  ok = (obs_nodes >= 0) & (obs_probs > 0)
  nodes = jnp.where(ok, obs_nodes, 0)
  states = jnp.concatenate([nodes, nodes + k])  # [2M]
  radius_m = params.filter_radius * graph.spacing_m
  near = graph.nbr_same[states] & (graph.nbr_d2[states] <= radius_m ** 2)
  mass = jnp.sum(jnp.where(near, belief[graph.nbr[states]], 0.0), axis=-1)
  mass = jnp.where(jnp.concatenate([ok, ok]), mass, -1.0)
  j = jnp.argmax(mass)
  state = states[j]
  confident = jnp.any(ok) & (mass[j] >= params.filter_confidence)
  target = graph.poses[state]
  metric = jnp.zeros((), bool)
  if obs_relative is not None:
    slot = j % obs_nodes.shape[0]
    # Of the verified candidates at the best one's place, the one with the smallest measured
    # offset gives the pose: PnP against distant features places the query the worse the
    # farther it stands from the key-frame.
    verified = ok & jnp.isfinite(obs_relative[:, 0])
    d2 = jnp.sum((graph.poses[nodes, :2] - graph.poses[nodes[slot], :2]) ** 2, axis=-1)
    same_place = verified & (d2 <= radius_m ** 2) & verified[slot]
    offset2 = jnp.sum(jnp.where(verified[:, None], obs_relative[:, :2], 0.0) ** 2, axis=-1)
    slot = jnp.where(jnp.any(same_place),
                     jnp.argmin(jnp.where(same_place, offset2, jnp.inf)), slot)
    rel = obs_relative[slot]
    metric = ok[slot] & jnp.isfinite(rel[0])
    measured = geometry.compose(graph.poses[nodes[slot]], jnp.where(metric, rel, 0.0))
    target = jnp.where(metric, measured, target)
  return target, confident, jnp.maximum(mass[j], 0.0), state.astype(jnp.int32), metric


def filter_places(increments, obs_nodes, obs_probs, graph: PlaceGraph, origin,
                  params: FusionParams, smooth: bool = False, obs_relative=None) -> Matches:
  """Per-frame matches of an `N`-frame sequence from VO and detections (jit/vmap-safe).

  Args:
    increments: `[N - 1, 3]` VO increments; obs_nodes: `[N, M]` int node indices (-1: none);
    obs_probs: `[N, M]` their probabilities; graph: `build_graph` of the nodes (same frame as
    `origin`); origin: `[3]` the pose of frame 0; smooth: forward-backward (offline);
    obs_relative: optional `[N, M, 3]` relative poses of verified detections (NaN where not):
    they count as `metric_probability` at least and make metric matches.

  Returns:
    `Matches` with `[N]` fields; `probability` is the belief mass of the match (its weight).
    The filter runs in the dtype of the increments, at least float32.
  """
  increments = jnp.asarray(increments)
  dtype = jnp.result_type(increments.dtype, jnp.float32)
  increments = increments.astype(dtype)
  obs_nodes = jnp.asarray(obs_nodes, jnp.int32)
  obs_probs = jnp.asarray(obs_probs, dtype)
  node_weight = 1.0
  if obs_relative is not None:
    obs_relative = jnp.asarray(obs_relative, dtype)
    obs_probs = verified_probabilities(obs_probs, obs_relative, params)
    node_weight = params.metric_node_weight
  else:
    obs_relative = jnp.full(obs_nodes.shape + (3,), jnp.nan, dtype)
  state0 = init(graph, origin, params, dtype)
  # Frame 0 is the fixed origin: the filter starts there and its detections are not used (so
  # the streaming localizer, which starts at the origin, runs the same updates).
  score0 = jnp.zeros_like(state0.belief)

  match = lambda b, on, op, rel: match_from_belief(b, on, op, graph, params, rel)
  xs = (increments, obs_nodes[1:], obs_probs[1:], obs_relative[1:])
  if smooth:  # the backward pass needs every frame's posterior and score: [N, 2K] each
    def fwd(state, xs):
      inc, on, op, _ = xs
      state, out = step(state, inc, on, op, graph, params)
      return state, (out["belief"], out["score"], out["weight"], out["moved"], out["travel"],
                     out["expected"])

    _, (beliefs, scores, weights, moved, travel, expected) = jax.lax.scan(fwd, state0, xs)
    beliefs = jnp.concatenate([state0.belief[None], beliefs], axis=0)
    scores = jnp.concatenate([score0[None], scores], axis=0)
    beliefs = _smooth(beliefs, scores, weights, moved, travel, expected, graph, params)
    target, confident, mass, node, metric = jax.vmap(match)(beliefs, obs_nodes, obs_probs,
                                                             obs_relative)
  else:  # forward only: each frame's match as it is filtered, O(N) memory
    def fwd_match(state, xs):
      inc, on, op, rel = xs
      state, out = step(state, inc, on, op, graph, params)
      return state, (match(out["belief"], on, op, rel), out["weight"])

    _, (found, weights) = jax.lax.scan(fwd_match, state0, xs)
    first = match(state0.belief, obs_nodes[0], obs_probs[0], obs_relative[0])
    target, confident, mass, node, metric = (jnp.concatenate([a[None], b], axis=0)
                                             for a, b in zip(first, found))
  confident = confident.at[0].set(False)
  share = jnp.concatenate([jnp.zeros((1,), weights.dtype), weights])
  share = share * jnp.where(metric, 1.0, node_weight)
  return Matches(target, confident, jnp.where(confident, mass, 0.0),
                 jnp.where(confident, node % graph.num_nodes, -1),
                 jnp.where(confident, mass * share, 0.0), confident & metric)


def _smooth(beliefs, scores, weights, moved, travel, expected, graph, params):
  """Forward-backward: `gamma_t ∝ alpha_t * beta_t`, beta through the same transitions.

  `scores [N, K]`, `weights [N - 1]`, `moved [N - 1]`, `travel [N - 1, 3]`, `expected [N - 1]`
  of frames 1..N-1 (scores include frame 0).
  """
  k = beliefs.shape[1]

  def bwd(beta, xs):
    score_next, weight_next, moved_next, travel_next, expected_next = xs
    m = beta * likelihood(score_next, params, weight_next)
    m = jax.lax.cond(moved_next,
                     lambda v: retrodict(v, graph, travel_next, params, expected_next),
                     lambda v: v, m)
    m = _normalize(m)
    return m, m

  beta_last = jnp.full((k,), 1.0 / k, beliefs.dtype)
  _, betas = jax.lax.scan(bwd, beta_last, (scores[1:], weights, moved, travel, expected),
                          reverse=True)
  betas = jnp.concatenate([betas, beta_last[None]], axis=0)
  return jax.vmap(_normalize)(beliefs * betas)


def observations_from_probs(probs, top: int = 8):
  """Dense `[N, K]` probabilities -> `([N, top] node indices, [N, top] probabilities)`.

  The probabilities keep their dtype (at least float32) and their gradient: `jax.lax.top_k`
  passes it to the `top` values kept.
  """
  probs = jnp.asarray(probs)
  probs = probs.astype(jnp.result_type(probs.dtype, jnp.float32))
  top = min(top, probs.shape[-1])
  p, idx = jax.lax.top_k(probs, top)
  return jnp.where(p > 0, idx, -1).astype(jnp.int32), p


def observations_from_detections(frame_index, node_index, probabilities, num_frames: int,
                                 top: int = 8, relative=None):
  """Sparse `(frame, node, p)` rows (numpy) -> `[N, top]` node indices (-1: none), probabilities.

  A frame keeps its `top` most probable rows (ties to the lower node index). With `relative`
  `[D, 3]` (metric detections, NaN rows where not verified) the verified rows come first, and
  their `[N, top, 3]` float32 relative poses are returned too, NaN in the empty slots.
  """
  fi = np.asarray(frame_index, np.int64)
  ni = np.asarray(node_index, np.int64)
  p = np.asarray(probabilities, np.float64)
  rel = None if relative is None else np.asarray(relative, np.float64).reshape(-1, 3)
  nodes = np.full((num_frames, top), -1, np.int32)
  probs = np.zeros((num_frames, top), np.float32)
  rel_out = np.full((num_frames, top, 3), np.nan, np.float32)
  if len(fi):
    verified = np.zeros(len(fi), bool) if rel is None else np.isfinite(rel[:, 0])
    order = np.lexsort((ni, -p, ~verified, fi))
    fi, ni, p = fi[order], ni[order], p[order]
    starts = np.r_[0, np.nonzero(np.diff(fi))[0] + 1]
    rank = np.arange(len(fi)) - np.repeat(starts, np.diff(np.r_[starts, len(fi)]))
    keep = rank < top
    nodes[fi[keep], rank[keep]] = ni[keep]
    probs[fi[keep], rank[keep]] = p[keep]
    if rel is not None:
      rel_out[fi[keep], rank[keep]] = rel[order][keep]
  return (nodes, probs) if rel is None else (nodes, probs, rel_out)


def verified_probabilities(obs_probs, obs_relative, params: FusionParams):
  """The detections' probabilities with the verified ones (a finite `obs_relative` `[..., 3]`)
  raised to `metric_probability`: a place that the key-frame's geometry confirms is a strong
  detection whatever the recogniser's score."""
  if obs_relative is None:
    return obs_probs
  verified = jnp.isfinite(obs_relative[..., 0])
  return jnp.where(verified, jnp.maximum(obs_probs, params.metric_probability), obs_probs)
