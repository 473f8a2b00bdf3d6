"""From place-recognition output to per-frame matches: the confidence and ambiguity rules.

A frame's candidate is its most probable node. It is a *confident* match if that probability is
at least delta (Section 3.3). Beyond the paper, it is *ambiguous*, hence unused, if a rival node
farther than `ambiguity_radius_m` from the best one has at least `ambiguity_ratio` times its
probability (neighbouring key-frames sharing the mass is not ambiguity; two places far apart
are). `literal=True` (the paper mode) applies delta only. The gate against the odometry
prediction is applied later, inside the solver (`solver.gate`), because it needs the trajectory.

Dense (`[N, K]` probabilities, in jnp, usable inside jit for the streaming localizer) and sparse
(`(frame, node, probability)` rows, numpy) inputs follow the same rule.

>>> import numpy as np
>>> nodes = np.array([[0.0, 0, 0], [1.0, 0, 0], [50.0, 0, 0]])
>>> m = matches_from_probs(np.array([[0.9, 0.1, 0.0], [0.5, 0.0, 0.5], [0.1, 0.2, 0.3]]), nodes)
>>> m.has_match.tolist()  # frame 1 is ambiguous (0 m vs 50 m), frame 2 below delta = 0.5
[True, False, False]
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from jtopo.topometric.cost import FusionParams

Array = jax.Array


@flax.struct.dataclass
class Matches:
  """Per-frame matches of an `N`-frame sequence.

  Attributes:
    targets: `[N, 3]` pose of the frame's best node (zeros where it has no detection).
    has_match: `[N]` bool, confident and unambiguous.
    probability: `[N]` the best node's probability (0 where none).
    node: `[N]` int32 index of the best node (-1 where none).
    ambiguous: `[N]` bool, rejected as ambiguous.
  """
  targets: Array
  has_match: Array
  probability: Array
  node: Array
  ambiguous: Array


def _decide(best_p, ambiguous, params: FusionParams, literal: bool, xp):
  confident = best_p >= params.delta
  if literal:
    return confident, xp.zeros_like(confident)
  return confident & ~ambiguous, ambiguous & confident


def matches_from_probs(probs, node_poses, params: FusionParams = FusionParams(),
                       literal: bool = False) -> Matches:
  """Matches from dense probabilities `[..., K]` over the `[K, 3]` nodes (jnp; jit/vmap-safe).

  Returns a `Matches` with leading shape `probs.shape[:-1]`.
  """
  probs = jnp.asarray(probs)
  node_poses = jnp.asarray(node_poses, jnp.result_type(probs.dtype, jnp.float32))
  best = jnp.argmax(probs, axis=-1)
  best_p = jnp.take_along_axis(probs, best[..., None], axis=-1)[..., 0]
  best_pose = node_poses[best]
  dist = jnp.linalg.norm(node_poses[:, :2] - best_pose[..., None, :2], axis=-1)  # [..., K]
  rival = (probs >= params.ambiguity_ratio * best_p[..., None]) & (
      dist > params.ambiguity_radius_m)
  has, amb = _decide(best_p, jnp.any(rival, axis=-1), params, literal, jnp)
  return Matches(best_pose, has, best_p, best.astype(jnp.int32), amb)


def matches_from_detections(frame_index, node_index, probabilities, node_poses, num_frames: int,
                            params: FusionParams = FusionParams(),
                            literal: bool = False) -> Matches:
  """Matches from sparse detections (numpy): `[D]` frame and node row indices, probabilities.

  Ties between equally probable nodes of a frame go to the lower node index.
  """
  fi = np.asarray(frame_index, np.int64)
  ni = np.asarray(node_index, np.int64)
  p = np.asarray(probabilities, np.float64)
  node_poses = np.asarray(node_poses, np.float64)
  targets = np.zeros((num_frames, 3))
  best_p = np.zeros(num_frames)
  node = np.full(num_frames, -1, np.int32)
  ambiguous = np.zeros(num_frames, bool)
  if len(fi):
    order = np.lexsort((ni, -p, fi))  # by frame, then most probable, then lowest node
    fi, ni, p = fi[order], ni[order], p[order]
    starts = np.r_[0, np.nonzero(np.diff(fi))[0] + 1]
    group = np.repeat(np.arange(len(starts)), np.diff(np.r_[starts, len(fi)]))
    best_row = starts[group]  # each row's frame's best row
    dist = np.linalg.norm(node_poses[ni, :2] - node_poses[ni[best_row], :2], axis=-1)
    rival = (p >= params.ambiguity_ratio * p[best_row]) & (dist > params.ambiguity_radius_m)
    frames = fi[starts]
    targets[frames] = node_poses[ni[starts]]
    best_p[frames] = p[starts]
    node[frames] = ni[starts]
    ambiguous[frames] = np.logical_or.reduceat(rival, starts)
  has, amb = _decide(best_p, ambiguous, params, literal, np)
  has = has & (node >= 0)
  return Matches(targets, has, best_p, node, amb)
