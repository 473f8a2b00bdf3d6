"""Odometry tracking failures: steps far longer than the odometry's typical step.

Feature-based visual odometry that loses track (dark frames, a monster filling the view) reports
in one frame a jump of metres and a turn that is not there; ORB RGB-D does so tens to hundreds of
times a route on the darker maps. The default mode replaces such a step, before the place
filter and the window solver see it, by the typical step straight ahead: the robot kept walking,
and the matches then correct what the replacement misses.

The typical step is a running median of the step lengths (in the log, moved by `RATE` up or
down toward each step, so a few failures barely shift it): a step longer than
`odo_failure_factor` times it is a failure. A failure raises the median by `RATE_UP`, so a
real speed-up is followed within a few frames; a step shorter than `1 / factor` of it (standing
still, or the odometry under-reporting) leaves it alone. The first `WARMUP` moving frames only
learn the median (at `RATE_UP`). Causal: the streaming localizer runs the same step per frame.

>>> import jax.numpy as jnp
>>> inc = jnp.tile(jnp.array([[0.25, 0.0, 0.01]]), (100, 1)).at[60].set(jnp.array([3.0, 0.4, 2.0]))
>>> fixed, failed = fix_increments(inc, FusionParams())
>>> [round(float(v), 3) for v in fixed[60]], bool((fixed[:60] == inc[:60]).all()), int(failed.sum())
([0.25, 0.0, 0.0], True, 1)
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp

from jtopo import geometry
from jtopo.topometric.cost import FusionParams

Array = jax.Array
RATE = 0.01  # log-median step toward each ordinary step
RATE_UP = 0.1  # log-median rise at a failure, and the learning rate of the warm-up
WARMUP = 32  # moving frames that only learn the median


@flax.struct.dataclass
class StepState:
  """The running median of the step lengths.

  Attributes:
    log_typical: log of the typical step (m); meaningless before the first moving frame.
    moving: float, moving frames seen so far (steps longer than 0).
  """
  log_typical: Array
  moving: Array


def init(dtype=jnp.float32) -> StepState:
  return StepState(jnp.zeros((), dtype), jnp.zeros((), dtype))


def step(state: StepState, increment, params: FusionParams):
  """One VO increment `[3]` -> `(state, increment or its replacement, failed)`."""
  length = geometry.safe_norm(increment[:2])
  typical = jnp.exp(state.log_typical)
  factor = params.odo_failure_factor
  started = state.moving > 0
  warm = state.moving >= WARMUP
  failed = warm & (length > factor * typical)
  replacement = jnp.stack([typical, jnp.zeros_like(typical), jnp.zeros_like(typical)])
  out = jnp.where(failed, replacement.astype(increment.dtype), increment)
  ordinary = length * factor >= typical
  move = jnp.where(failed, RATE_UP,
                   jnp.where(ordinary, jnp.where(warm, RATE, RATE_UP), 0.0)
                   * jnp.sign(length - typical))
  log_length = jnp.log(jnp.maximum(length, 1e-12))
  log_typical = jnp.where(started, state.log_typical + move, log_length)
  moving = state.moving + (length > 0).astype(state.moving.dtype)
  log_typical = jnp.where(length > 0, log_typical, state.log_typical)
  return StepState(log_typical.astype(state.log_typical.dtype), moving), out, failed


def fix_increments(increments, params: FusionParams):
  """`[N, 3]` VO increments -> `(increments, failed [N] bool)`, the failures replaced.

  Causal and jit-safe; with `params.odo_failure_factor` inf nothing is replaced.
  """
  increments = jnp.asarray(increments)

  def body(state, inc):
    state, out, failed = step(state, inc, params)
    return state, (out, failed)

  _, (out, failed) = jax.lax.scan(body, init(increments.dtype), increments)
  return out, failed
