"""From place-recognition output to per-frame matches by the paper's rule.

A frame's candidate is its most probable node; it is a *confident* match if that probability is
at least delta (Section 3.3). This is the paper mode's matching; the default mode decides with
the place filter instead (`jtopo.topometric.placefilter`), which weighs every detection against
the odometry and the detections before it, and returns the same `Matches`.

Dense (`[N, K]` probabilities, in jnp, usable inside jit) and sparse (`(frame, node,
probability)` rows, numpy) inputs follow the same rule.

>>> import numpy as np
>>> nodes = np.array([[0.0, 0, 0], [1.0, 0, 0], [50.0, 0, 0]])
>>> m = matches_from_probs(np.array([[0.9, 0.1, 0.0], [0.5, 0.0, 0.5], [0.1, 0.2, 0.3]]), nodes)
>>> m.has_match.tolist(), m.node.tolist()  # frame 2 is below delta = 0.5
([True, True, False], [0, 0, 2])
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
    targets: `[N, 3]` the match's target pose (zeros where the frame has no detection).
    has_match: `[N]` bool, the frame's match is used.
    probability: `[N]` the match's weight: the best node's probability (paper rule) or the
      place filter's belief mass (0 where none).
    node: `[N]` int32 index of the matched node (-1 where none).
    weight: `[N]` the match's weight in the cost: 1 for a confident match by the paper rule;
      the belief mass times the detection's share of evidence (`placefilter.evidence_weight`)
      for the place filter.
    metric: `[N]` bool, the target is the query's verified pose rather than a node's
      (`placefilter.match_from_belief`), or None (never).
  """
  targets: Array
  has_match: Array
  probability: Array
  node: Array
  weight: Array
  metric: Array | None = None


def matches_from_probs(probs, node_poses, params: FusionParams = FusionParams()) -> Matches:
  """Matches from dense probabilities `[..., K]` over the `[K, 3]` nodes (jnp; jit/vmap-safe).

  Returns a `Matches` with leading shape `probs.shape[:-1]`.
  """
  probs = jnp.asarray(probs)
  node_poses = jnp.asarray(node_poses, jnp.result_type(probs.dtype, jnp.float32))
  best = jnp.argmax(probs, axis=-1)
  best_p = jnp.take_along_axis(probs, best[..., None], axis=-1)[..., 0]
  has = best_p >= params.delta
  return Matches(node_poses[best], has, best_p, best.astype(jnp.int32), has.astype(best_p.dtype))


def matches_from_detections(frame_index, node_index, probabilities, node_poses, num_frames: int,
                            params: FusionParams = FusionParams()) -> Matches:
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
  if len(fi):
    order = np.lexsort((ni, -p, fi))  # by frame, then most probable, then lowest node
    fi, ni, p = fi[order], ni[order], p[order]
    starts = np.r_[0, np.nonzero(np.diff(fi))[0] + 1]
    frames = fi[starts]
    targets[frames] = node_poses[ni[starts]]
    best_p[frames] = p[starts]
    node[frames] = ni[starts]
  has = (best_p >= params.delta) & (node >= 0)
  return Matches(targets, has, best_p, node, has.astype(np.float64))
