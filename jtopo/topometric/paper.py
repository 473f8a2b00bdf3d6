"""The paper's topometric procedure, taken literally (Section 3.3): `mode="paper"`.

Every frame the pose is predicted by VO; at a confident match (probability >= delta) the pose
is snapped onto the node (F), the correction is added to the earlier window poses with weights
exp(-lambda_tr (t - tau)) and exp(-lambda_theta (t - tau)) (B), and the window's translations
are blended with their LOESS fit, `(P + lambda H P) / (1 + lambda)` (S). The following VO
increments propagate from the corrected pose. No filter, no calibration, no robust kernel: the
baseline the default mode (`jtopo.topometric.solver`) is measured against.

>>> import jax.numpy as jnp
>>> from jtopo.topometric import cost
>>> from jtopo.topometric.cost import FusionParams
>>> params = FusionParams(window=8, stride=4)
>>> inc = jnp.tile(jnp.array([[1.0, 0.0, 0.0]]), (9, 1))
>>> targets = jnp.zeros((9, 3)).at[4].set(jnp.array([5.0, 1.0, 0.0]))
>>> has = jnp.arange(9) == 4
>>> poses, filtered, accepted = fuse(inc, targets, has, jnp.zeros(3), params,
...                                  cost.window_smoother(params, jnp.float32))
>>> [round(float(v), 3) for v in filtered[5]], bool(accepted[5])  # frame 5 snapped onto its node
([5.0, 1.0, 0.0], True)
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp

from jtopo import geometry
from jtopo.topometric.cost import FusionParams

Array = jax.Array


@flax.struct.dataclass
class PaperState:
  """The carried state of the paper-mode procedure.

  Attributes:
    poses: `[t_w + 1, 3]` x_{t-t_w} .. x_t, the poses still open to back-correction.
    valid: `[t_w + 1]` 1 for real frames, 0 for slots before the first frame.
  """
  poses: Array
  valid: Array


def init_state(origin, params: FusionParams) -> PaperState:
  """The state at the start of a trajectory: the window is the origin alone."""
  origin = jnp.asarray(origin)
  if not jnp.issubdtype(origin.dtype, jnp.floating):
    origin = origin.astype(jnp.float32)
  n = params.window + 1
  valid = jnp.zeros((n,), origin.dtype).at[-1].set(1.0)
  return PaperState(jnp.tile(origin[None], (n, 1)), valid)


def step(state: PaperState, increment, target, has_match, params: FusionParams, H):
  """One frame of the paper's literal procedure (snap, decayed back-correction, LOESS blend).

  Args:
    increment: `[3]` VO increment of the new frame; target `[3]` its node; has_match: bool
      (probability >= delta).
    H: `[t_w + 1, t_w + 1]` LOESS matrix.

  Returns:
    `(state, out)`: out has `finalized` `[3]` (the pose leaving the window), `filtered` `[3]`.
  """
  finalized = state.poses[0]
  predicted = geometry.compose(state.poses[-1], increment)
  poses = jnp.concatenate([state.poses[1:], predicted[None]], axis=0)
  valid = jnp.concatenate([state.valid[1:], jnp.ones((1,), state.valid.dtype)])

  def correct(poses):
    # Eq. F: snap x_t onto its node; the jump is the correction to propagate backwards.
    delta_tr = target[:2] - poses[-1, :2]
    delta_theta = geometry.angle_diff(target[2], poses[-1, 2])
    # Eq. B: earlier poses move by the correction decayed with their age t - tau.
    age = jnp.arange(poses.shape[0] - 1, -1, -1, dtype=poses.dtype)
    moved_tr = poses[:, :2] + jnp.exp(-params.lambda_tr * age)[:, None] * delta_tr
    moved_theta = geometry.wrap_angle(poses[:, 2] + jnp.exp(-params.lambda_theta * age)
                                      * delta_theta)
    # Eq. S: the per-point minimiser of ||p - p'||^2 + lambda ||p - H p'||^2 (LOESS blend).
    blended = (moved_tr + params.lambda_smooth * (H @ moved_tr)) / (1.0 + params.lambda_smooth)
    return jnp.concatenate([blended, moved_theta[:, None]], axis=1)

  poses = jax.lax.cond(has_match, correct, lambda p: p, poses)
  return PaperState(poses, valid), {"finalized": finalized, "filtered": poses[-1]}


def fuse(increments, targets, has_match, origin, params: FusionParams, H):
  """The procedure over a sequence: `[M, 3]` increments, `[M, 3]` targets and `[M]` bool flags
  of frames 1..M, `origin` `[3]`, `H` the `[t_w + 1, t_w + 1]` LOESS matrix.

  Returns `(poses [M + 1, 3], filtered [M + 1, 3], accepted [M + 1])`: each pose as it left
  the window, the pose at its own frame, and the frames snapped onto their node.
  """
  def scan_step(state, xs):
    return step(state, *xs, params, H)

  state, out = jax.lax.scan(scan_step, init_state(origin, params),
                            (increments, targets, has_match))
  finalized = jnp.concatenate([out["finalized"], state.poses], axis=0)[params.window + 1:]
  poses = jnp.concatenate([origin[None], finalized], axis=0)
  filtered = jnp.concatenate([origin[None], out["filtered"]], axis=0)
  accepted = jnp.concatenate([jnp.zeros((1,), bool), has_match])
  return poses, filtered, accepted
