"""The streaming topometric localizer: one frame in, the corrected current pose out.

The state machine is the offline solver's (`placefilter.step`, `solver.block_update`,
`paper.step`), fed one frame at a time, so `StreamingLocalizer` and
`solver.fuse_offline` agree on the same inputs: the poses `step` returns are the offline
result's `filtered` poses and `trajectory()` its `poses` (with the causal place filter, the
default; `filter_smooth=True` is an offline-only smoother). In the default mode the window is
re-solved every `params.stride` frames; in between, the returned pose is the last solution
propagated by the VO increments (so a match corrects the returned pose at most `stride - 1`
frames late; `stride=1` solves every frame).

The pure functions `init` and `step` are jit- and vmap-safe (many robots at once); the class
wraps them with a compiled step, works in the frame of its start pose (float64 outside) and
keeps the finished increments for `trajectory()`.

>>> import numpy as np
>>> loc = StreamingLocalizer(np.array([[3.0, 0.5, 0.0]]), FusionParams(window=8, stride=4))
>>> poses = [loc.step(np.array([1.0, 0.0, 0.0]), np.array([1.0 if t == 2 else 0.0]))
...          for t in range(4)]
>>> loc.trajectory().shape
(5, 3)
"""

from __future__ import annotations

import functools

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from jtopo import geometry
from jtopo.topometric import cost, inputs, paper, placefilter, solver, tracking
from jtopo.topometric.cost import FusionParams

Array = jax.Array


@flax.struct.dataclass
class StreamState:
  """The localizer's state between two frames.

  Attributes:
    core: `solver.SolverState` (default mode) or `paper.PaperState` (paper mode).
    places: `placefilter.FilterState` (default mode; carried unused in the paper mode).
    pending_increments, pending_targets: `[stride, 3]` the frames since the last solve.
    pending_weights: `[stride]` their match weights; pending_certainty: `[stride]` their
      belief mass; pending_failed: `[stride]` their VO tracking failures; pending_metric:
      `[stride]` whether their matches are metric.
    count: int32, frames pending (0 .. stride - 1).
    pose: `[3]` the current corrected pose (what `step` returned last).
    steps: `tracking.StepState`, the odometry's typical step (default mode).
  """
  core: solver.SolverState | paper.PaperState
  places: placefilter.FilterState
  pending_increments: Array
  pending_targets: Array
  pending_weights: Array
  pending_certainty: Array
  pending_failed: Array
  pending_metric: Array
  count: Array
  pose: Array
  steps: tracking.StepState


def init(origin, graph: placefilter.PlaceGraph, params: FusionParams,
         mode: str = "default") -> StreamState:
  """The state before the first increment; `origin` `[3]` is frame 0's (fixed) pose.

  The localizer runs in `origin`'s dtype, at least float32 (float64 under `jax_enable_x64`).
  """
  solver._check_mode(mode)
  params.validate()
  origin = jnp.asarray(origin)
  origin = origin.astype(jnp.result_type(origin.dtype, jnp.float32))
  s = params.stride if mode == "default" else 1
  core = (solver.init_state(origin, params) if mode == "default"
          else paper.init_state(origin, params))
  return StreamState(core, placefilter.init(graph, origin, params, origin.dtype),
                     jnp.zeros((s, 3), origin.dtype), jnp.zeros((s, 3), origin.dtype),
                     jnp.zeros((s,), origin.dtype), jnp.zeros((s,), origin.dtype),
                     jnp.zeros((s,), origin.dtype), jnp.zeros((s,), origin.dtype),
                     jnp.zeros((), jnp.int32), origin, tracking.init(origin.dtype))


def step(state: StreamState, increment, obs_nodes, obs_probs, graph: placefilter.PlaceGraph,
         params: FusionParams, mode: str = "default", obs_relative=None, checked=None):
  """Advances by one frame.

  Args:
    state: the localizer state.
    increment: `[3]` the VO increment from the previous frame to this one.
    obs_nodes, obs_probs: `[M]` this frame's detections (node indices, -1 for none).
    obs_relative: optional `[M, 3]` the query's pose in each detected node's frame where the
      detection was verified, NaN where not (metric detections, default mode).
    checked: whether this frame's detections went through verification (a match that is not
      verified then weighs `metric_node_weight`); by default, whether `obs_relative` is given.

  Returns:
    `(state, pose [3], finalized)`: the corrected pose of this frame, and the increments of the
    poses that left the window at this step (`[stride, 3]` in the default mode, valid when
    `count` wrapped to 0), or the pose that left it (`[1, 3]`, paper mode).

  The pose is differentiable with respect to the increments, `obs_probs`, `obs_relative` and the
  float `FusionParams` fields, carried through the state, with the decisions of
  `solver.fuse_places` carrying none.
  """
  dtype = state.pose.dtype
  increment = jnp.asarray(increment, dtype)
  H = cost.window_smoother(params, dtype)
  if mode == "paper":
    ok = obs_nodes[0] >= 0
    p = jnp.where(ok, obs_probs[0], 0.0)
    target = graph.poses[jnp.where(ok, obs_nodes[0], 0)]
    core, out = paper.step(state.core, increment, target, ok & (p >= params.delta),
                                  params, H)
    return (state.replace(core=core, pose=out["filtered"]), out["filtered"],
            out["finalized"][None])
  steps, increment, failed = tracking.step(state.steps, increment, params)
  if checked is None:
    checked = obs_relative is not None
  if obs_relative is None:
    obs_relative = jnp.full(obs_nodes.shape + (3,), jnp.nan, dtype)
  else:
    obs_relative = jnp.asarray(obs_relative, dtype)
    obs_probs = placefilter.verified_probabilities(obs_probs, obs_relative, params)
  places, fout = placefilter.step(state.places, increment, obs_nodes, obs_probs, graph, params)
  target, confident, mass, _, metric = placefilter.match_from_belief(
      fout["belief"], obs_nodes, obs_probs, graph, params, obs_relative)
  k = state.count
  inc = state.pending_increments.at[k].set(increment)
  tgt = state.pending_targets.at[k].set(target.astype(dtype))
  node_weight = jnp.where(checked & ~metric, params.metric_node_weight, 1.0)
  wts = state.pending_weights.at[k].set(
      jnp.where(confident, mass * fout["weight"] * node_weight, 0.0).astype(dtype))
  sure = state.pending_certainty.at[k].set(jnp.where(confident, mass, 0.0).astype(dtype))
  fail = state.pending_failed.at[k].set(failed.astype(dtype))
  met = state.pending_metric.at[k].set((confident & metric).astype(dtype))
  predicted = geometry.compose(state.pose, solver.calibrate(increment[None], state.core.log_scale,
                                                            state.core.yaw_rate)[0])

  def solve(core):
    core, out = solver.block_update(core, inc, tgt, wts, params, H, sure, fail, met)
    return core, out["filtered"][-1], out["finalized_increments"]

  def wait(core):
    return core, predicted, jnp.zeros((params.stride, 3), dtype)

  full = k == params.stride - 1
  core, pose, finalized = jax.lax.cond(full, solve, wait, state.core)
  count = jnp.where(full, 0, k + 1).astype(jnp.int32)
  state = StreamState(core, places, inc, tgt, wts, sure, fail, met, count, pose, steps)
  return state, pose, finalized


def flush(state: StreamState, params: FusionParams, mode: str = "default"):
  """What is still open in the window, as the offline call ends it.

  Default mode: the pending frames are padded with standing-still frames and solved once; returns
  the increments `[stride + t_w, 3]` of the poses leaving then and of the window. Paper mode:
  the window's poses `[t_w + 1, 3]`.
  """
  if mode == "paper":
    return state.core.poses
  H = cost.window_smoother(params, state.pose.dtype)
  s = params.stride
  keep = jnp.arange(s) < state.count
  inc = jnp.where(keep[:, None], state.pending_increments, 0.0)
  wts = jnp.where(keep, state.pending_weights, 0.0)
  sure = jnp.where(keep, state.pending_certainty, 0.0)
  fail = jnp.where(keep, state.pending_failed, 0.0)
  met = jnp.where(keep, state.pending_metric, 0.0)
  core, out = solver.block_update(state.core, inc, state.pending_targets, wts, params, H, sure,
                                  fail, met)
  return jnp.concatenate([out["finalized_increments"], solver.window_increments(core, params)],
                         axis=0)


class StreamingLocalizer:
  """A robot's topometric localizer: `step(increment, place_probs)` -> corrected pose.

  Args:
    node_poses: `[K, 3]` the map's node poses.
    params: `FusionParams`; mode: "default" or "paper".
    origin: `[3]` the start pose (zeros by default).
  """

  def __init__(self, node_poses, params: FusionParams = FusionParams(), mode: str = "default",
               origin=None):
    solver._check_mode(mode)
    self.params = params.validate()
    self.mode = mode
    nodes = inputs.check_poses(node_poses, "node_poses")
    if len(nodes) == 0:
      raise inputs.FusionInputError(None, "the map has no nodes", key="node_poses")
    self._origin = np.zeros(3) if origin is None else np.asarray(origin, np.float64)
    self.num_nodes = len(nodes)
    self.graph = placefilter.build_graph(solver.to_local(nodes, self._origin),
                                         params.filter_neighbours)
    self.state = init(np.zeros(3, np.float32), self.graph, params, mode)
    self._top = 1 if mode == "paper" else params.filter_top
    self._finalized = []
    self._increments = []
    self._step = jax.jit(functools.partial(_step_probs, params=params, mode=mode,
                                           top=self._top))
    self._flush = jax.jit(functools.partial(flush, params=params, mode=mode))

  def step(self, increment, place_probs=None, relative_poses=None) -> np.ndarray:
    """One frame: `increment` `[3]` VO motion since the last frame, `place_probs` `[K]` or None.

    `relative_poses` `[K, 3]` (optional, with `place_probs`): the frame's pose in each node's
    frame where the node's key-frame verified the detection, NaN rows elsewhere (metric
    detections; see `fuse_offline`). Give it (all NaN if need be) on every frame whose
    detections went through verification: there a match that is not verified weighs
    `metric_node_weight`, as offline.

    Returns the corrected pose `[3]` of this frame (a numpy float64 array, world frame).
    """
    inc = inputs.check_increments(np.reshape(np.asarray(increment), (1, -1)), "increment")[0]
    observed = place_probs is not None
    probs = (inputs.check_probabilities(np.reshape(np.asarray(place_probs), (1, -1)), 1,
                                        self.num_nodes)[0]
             if observed else np.zeros(self.num_nodes))
    if relative_poses is None or not observed:
      rel = np.full((self.num_nodes, 3), np.nan)
    else:
      rel = inputs.check_relative(relative_poses, self.num_nodes)
    self.state, pose, finalized = self._step(self.state, jnp.asarray(inc, jnp.float32),
                                             jnp.asarray(probs, jnp.float32), observed,
                                             self.graph, jnp.asarray(rel, jnp.float32),
                                             relative_poses is not None)
    self._increments.append(inc)
    if self.mode == "paper" or len(self._increments) % self.params.stride == 0:
      self._finalized.append(finalized)
    return geometry.compose_np(self._origin, np.asarray(pose, np.float64))

  def trajectory(self) -> np.ndarray:
    """All poses so far `[frames + 1, 3]`, equal to the offline `fuse_offline(...).poses`."""
    n = len(self._increments)
    inc = np.asarray(self._increments, np.float64).reshape(n, 3)
    rows = self._finalized + [self._flush(self.state)]
    if self.mode == "paper":
      lead = self.params.window + 1
      local = jnp.concatenate([jnp.zeros((1, 3))] + rows, axis=0)
      local = local[np.r_[0, np.arange(lead + 1, lead + 1 + n)]]
      fused = np.asarray(geometry.increments(local))
    else:
      lead = self.params.window
      fused = np.asarray(jnp.concatenate(rows, axis=0))[lead:lead + n]
    delta = (fused - inc.astype(np.float32)).astype(np.float64)
    return geometry.accumulate_np(inc + delta, self._origin)


def _step_probs(state, increment, probs, observed, graph, relative, checked, *, params, mode,
                top):
  obs_nodes, obs_probs = placefilter.observations_from_probs(probs[None], top)
  obs_nodes = jnp.where(observed, obs_nodes[0], -1)
  obs_probs = jnp.where(observed, obs_probs[0], 0.0)
  obs_relative = jnp.where((obs_nodes >= 0)[:, None], relative[jnp.maximum(obs_nodes, 0)],
                           jnp.nan)
  return step(state, increment, obs_nodes, obs_probs, graph, params, mode, obs_relative,
              checked)
