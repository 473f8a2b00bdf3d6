"""The streaming topometric localizer: one frame in, the corrected current pose out.

The state machine is the offline solver's (`solver.block_update` / `solver.paper_step`), fed
one frame at a time, so `StreamingLocalizer` and `solver.fuse_matches` agree on the same inputs:
the poses `step` returns are the offline result's `filtered` poses and `trajectory()` its
`poses`. In the default mode the window is re-solved every `params.stride` frames; in between,
the returned pose is the last solution propagated by the VO increments (so a match corrects the
returned pose at most `stride - 1` frames late; `stride=1` solves every frame).

The pure functions `init` and `step` are jit- and vmap-safe (many robots at once); the class
wraps them with a compiled step and keeps the finished poses for `trajectory()`.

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
from jtopo.topometric import cost, inputs, matching, solver
from jtopo.topometric.cost import FusionParams

Array = jax.Array


@flax.struct.dataclass
class StreamState:
  """The localizer's state between two frames.

  Attributes:
    core: `solver.SolverState` (default mode) or `solver.PaperState` (paper mode).
    pending_increments, pending_targets: `[stride, 3]` the frames since the last solve.
    pending_has: `[stride]` bool, their confident matches.
    count: int32, frames pending (0 .. stride - 1).
    pose: `[3]` the current corrected pose (what `step` returned last).
  """
  core: solver.SolverState | solver.PaperState
  pending_increments: Array
  pending_targets: Array
  pending_has: Array
  count: Array
  pose: Array


def init(origin, params: FusionParams, mode: str = "default") -> StreamState:
  """The state before the first increment; `origin` `[3]` is frame 0's (fixed) pose."""
  solver._check_mode(mode)
  params.validate()
  origin = jnp.asarray(origin, jnp.float32)
  s = params.stride if mode == "default" else 1
  core = (solver.init_state(origin, params) if mode == "default"
          else solver.init_paper_state(origin, params))
  return StreamState(core, jnp.zeros((s, 3), origin.dtype), jnp.zeros((s, 3), origin.dtype),
                     jnp.zeros((s,), bool), jnp.zeros((), jnp.int32), origin)


def step(state: StreamState, increment, target, has_match, params: FusionParams,
         mode: str = "default"):
  """Advances by one frame.

  Args:
    state: the localizer state.
    increment: `[3]` the VO increment from the previous frame to this one.
    target: `[3]` the pose of this frame's matched node; has_match: bool, a confident,
      unambiguous match (`matching.matches_from_probs`).

  Returns:
    `(state, pose [3], finalized)`: the corrected pose of this frame, and the poses that left
    the window at this step (`[stride, 3]` in the default mode, valid when `count` wrapped to
    0; `[1, 3]` in the paper mode).
  """
  dtype = state.pose.dtype
  increment = jnp.asarray(increment, dtype)
  target = jnp.asarray(target, dtype)
  has_match = jnp.asarray(has_match, bool)
  H = cost.window_smoother(params, dtype)
  if mode == "paper":
    core, out = solver.paper_step(state.core, increment, target, has_match, params, H)
    return (state.replace(core=core, pose=out["filtered"]), out["filtered"],
            out["finalized"][None])
  k = state.count
  inc = state.pending_increments.at[k].set(increment)
  tgt = state.pending_targets.at[k].set(target)
  has = state.pending_has.at[k].set(has_match)
  predicted = geometry.compose(state.pose, increment)

  def solve(core):
    core, out = solver.block_update(core, inc, tgt, has, params, H)
    return core, out["filtered"][-1], out["finalized"]

  def wait(core):
    return core, predicted, jnp.zeros((params.stride, 3), dtype)

  full = k == params.stride - 1
  core, pose, finalized = jax.lax.cond(full, solve, wait, state.core)
  count = jnp.where(full, 0, k + 1).astype(jnp.int32)
  state = StreamState(core, inc, tgt, has, count, pose)
  return state, pose, finalized


def flush(state: StreamState, params: FusionParams, mode: str = "default"):
  """The poses still open in the window, as the offline call ends them: `[t_w + count, 3]`.

  Default mode: pending frames are padded with standing-still frames and solved once, then the
  window's poses (virtual slots first when the sequence is short) and the pending frames' are
  returned. Paper mode: the window `[t_w + 1, 3]`.
  """
  if mode == "paper":
    return state.core.poses
  H = cost.window_smoother(params, state.pose.dtype)
  s = params.stride
  keep = jnp.arange(s) < state.count
  inc = jnp.where(keep[:, None], state.pending_increments, 0.0)
  has = keep & state.pending_has
  core, out = solver.block_update(state.core, inc, state.pending_targets, has, params, H)
  return jnp.concatenate([out["finalized"], solver.window_trajectory(core, params)], axis=0)


class StreamingLocalizer:
  """A robot's topometric localizer: `step(increment, place_probs)` -> corrected pose.

  Args:
    node_poses: `[K, 3]` the map's node poses.
    params: `FusionParams`; mode: "default" or "paper".
    origin: `[3]` the start pose (zeros by default).
  """

  def __init__(self, node_poses, params: FusionParams = FusionParams(), mode: str = "default",
               origin=None):
    self.params = params.validate()
    self.mode = mode
    self.node_poses = jnp.asarray(inputs.check_poses(node_poses, "node_poses"), jnp.float32)
    origin = np.zeros(3) if origin is None else np.asarray(origin, np.float64)
    self.state = init(origin, params, mode)
    self._origin = jnp.asarray(origin, jnp.float32)
    self._finalized = []
    self._frames = 0
    self._step = jax.jit(functools.partial(_step_probs, params=params, mode=mode))
    self._flush = jax.jit(functools.partial(flush, params=params, mode=mode))

  def step(self, increment, place_probs=None) -> np.ndarray:
    """One frame: `increment` `[3]` VO motion since the last frame, `place_probs` `[K]` or None.

    Returns the corrected pose `[3]` of this frame (a numpy array).
    """
    inc = inputs.check_increments(np.reshape(np.asarray(increment), (1, -1)), "increment")[0]
    k = self.node_poses.shape[0]
    observed = place_probs is not None
    probs = (inputs.check_probabilities(np.reshape(np.asarray(place_probs), (1, -1)), 1, k)[0]
             if observed else np.zeros(k))
    self.state, pose, finalized = self._step(self.state, jnp.asarray(inc, jnp.float32),
                                             jnp.asarray(probs, jnp.float32), observed,
                                             self.node_poses)
    self._frames += 1
    if self.mode == "paper" or self._frames % self.params.stride == 0:
      self._finalized.append(finalized)
    return np.asarray(pose, np.float64)

  def trajectory(self) -> np.ndarray:
    """All poses so far `[frames + 1, 3]`, equal to the offline `fuse_matches(...).poses`."""
    rows = [self._origin[None]] + self._finalized + [self._flush(self.state)]
    lead = self.params.window if self.mode == "default" else self.params.window + 1
    return np.asarray(jnp.concatenate(rows, axis=0), np.float64)[
        np.r_[0, np.arange(lead + 1, lead + 1 + self._frames)]]


def _step_probs(state, increment, probs, observed, node_poses, *, params, mode):
  m = matching.matches_from_probs(probs, node_poses, params, literal=mode == "paper")
  return step(state, increment, m.targets, m.has_match & observed, params, mode)
