"""Evaluation of trained networks on a query run, and the paper's tables.

* VO (Tables 1-2): the predictions of every consecutive pair of the query run are decoded and
  accumulated into a trajectory (`geometry.accumulate(geometry.euler6_decode(pred))`, started at
  the ground-truth first pose) and scored with the KITTI odometry metric at segment lengths
  scaled to the route (`segment_lengths`), plus the ATE.
* Places (Tables 3-4): each query frame's predicted place (arg-max of the softmax) is looked up
  in the topological map (node id -> pose, the paper's "hash table"); the accuracy is the
  fraction of frames whose node lies within 1 m of the frame's true position.
"""

from __future__ import annotations

import math
import re
from typing import Sequence

import jax
import numpy as np

from jtopo import geometry, inference, metrics, tables


def segment_lengths(path_length_m: float, count: int = 8) -> tuple[float, ...]:
  """KITTI-style segment lengths for a route of `path_length_m` metres.

  KITTI uses 100..800 m on sequences of several km. A short route gets `count` equally spaced
  lengths up to about half its length, on a round step (1, 2, 2.5, 5 x 10^k m), so that every
  length has several segments: a 160 m route gives 10, 20, ..., 80 m.

  >>> segment_lengths(160.0)
  (10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 70.0, 80.0)
  >>> segment_lengths(5000.0)
  (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)
  """
  if not path_length_m > 0:
    raise ValueError(f"the route has no length ({path_length_m} m)")
  if path_length_m >= 1600:
    return tuple(float(v) for v in metrics.KITTI_LENGTHS_M)
  raw = 0.5 * path_length_m / count
  mag = 10 ** math.floor(math.log10(raw))
  step = max(f * mag for f in (1, 2, 2.5, 5, 10) if f * mag <= raw) if raw >= mag else mag
  return tuple(float(round(step * (i + 1), 6)) for i in range(count))


def vo_trajectory(pred: np.ndarray, origin) -> np.ndarray:
  """Euler6 predictions `[N-1, 4]` of consecutive pairs -> trajectory `[N, 3]` from `origin`."""
  rel = geometry.euler6_decode(jax.numpy.asarray(pred, jax.numpy.float32))
  traj = geometry.accumulate(rel, jax.numpy.asarray(origin, jax.numpy.float32))
  return np.asarray(traj, np.float64)


def vo_results(pred: np.ndarray, gt: np.ndarray, lengths: Sequence[float] | None = None) -> dict:
  """KITTI errors and ATE of the accumulated predictions against the ground truth `[N, 3]`.

  The trajectory is accumulated in float32 relative to the first pose (so routes far from the
  origin lose nothing), then moved back.
  """
  gt = np.asarray(gt, np.float64)
  if len(pred) != len(gt) - 1:
    raise ValueError(f"{len(pred)} predictions for a run of {len(gt)} frames (expected "
                     f"{len(gt) - 1}: one a consecutive pair)")
  local = vo_trajectory(pred, np.zeros(3))
  est = np.array(geometry.compose(gt[0], local), np.float64)
  est[0] = gt[0]
  path_m = float(metrics.trajectory_distances(gt)[-1])
  lengths = tuple(lengths) if lengths else segment_lengths(path_m)
  res = metrics.kitti_errors(gt, est, lengths=lengths)
  out = res.as_dict()
  out.update(ate_m=metrics.ate(gt, est), path_length_m=path_m, num_frames=int(len(gt)),
             prediction_spread=prediction_spread(pred, gt), motion_r2=motion_r2(pred, gt),
             **step_lengths(pred, gt))
  return out, est


def step_lengths(pred: np.ndarray, gt: np.ndarray) -> dict:
  """The mean predicted step and the mean true step, in metres a pair:
  `{"mean_step_m", "true_mean_step_m"}` (their ratio is the odometry's scale error).

  >>> gt = np.array([[0.0, 0, 0], [0.2, 0, 0], [0.4, 0, 0]])
  >>> step_lengths(np.array([[0.3, 0, 0, 1], [0.3, 0, 0, 1]]), gt)
  {'mean_step_m': 0.3, 'true_mean_step_m': 0.2}
  """
  p = np.asarray(pred, np.float64)
  true = np.linalg.norm(np.diff(np.asarray(gt, np.float64)[:, :2], axis=0), axis=1)
  return {"mean_step_m": round(float(np.mean(np.linalg.norm(p[:, :2], axis=1))), 6),
          "true_mean_step_m": round(float(np.mean(true)), 6)}


def _true_euler6(gt: np.ndarray) -> np.ndarray:
  gt = np.asarray(gt, np.float64)
  return np.asarray(geometry.euler6_encode(geometry.increments(jax.numpy.asarray(
      gt - gt[:1] * [1, 1, 0], jax.numpy.float32))))


def motion_r2(pred: np.ndarray, gt: np.ndarray) -> dict:
  """How much of the true motion the predictions explain: `R² = 1 - SSE / SST` per component
  of the relative motion, `{"dx", "dy", "dtheta"}` (`dtheta` decoded with atan2).

  1 is a perfect prediction, 0 is no better than predicting the run's mean motion for every
  pair, below 0 is worse than that (e.g. the mean of another run).

  >>> gt = np.array([[0.0, 0, 0], [1, 0, 0], [1.5, 0, 0.1], [2.5, 0, 0]])
  >>> true = np.array([[1.0, 0, 0, 1], [0.5, 0, np.sin(0.1), np.cos(0.1)],
  ...                  [0.995, -0.0998, np.sin(-0.1), np.cos(-0.1)]])
  >>> round(motion_r2(true, gt)["dx"], 3)
  1.0
  >>> abs(motion_r2(np.tile(true.mean(0), (3, 1)), gt)["dx"]) < 1e-6  # the mean: R² = 0
  True
  """
  true = np.asarray(geometry.euler6_decode(_true_euler6(gt)), np.float64)
  p = np.asarray(geometry.euler6_decode(jax.numpy.asarray(pred, jax.numpy.float32)), np.float64)
  sse = np.sum(np.square(p - true), axis=0)
  sst = np.sum(np.square(true - true.mean(axis=0)), axis=0)
  r2 = 1.0 - sse / np.maximum(sst, 1e-12)
  return {name: float(v) for name, v in zip(("dx", "dy", "dtheta"), r2)}


def prediction_spread(pred: np.ndarray, gt: np.ndarray) -> float:
  """How much the predictions vary against the true motion: std(pred) / std(truth) of the
  Euler6 components, averaged. Near 0 means one motion is predicted for every pair (a network
  that collapsed to the mean); `collapse_warning` turns that into a message.
  """
  target = _true_euler6(gt)
  p = np.asarray(pred, np.float64)
  ratio = np.std(p[:, :3], axis=0) / np.maximum(np.std(target[:, :3], axis=0), 1e-9)
  return float(np.mean(ratio))


def collapse_warning(results: dict, threshold: float = 0.05) -> str | None:
  """A warning when a VO network's predictions hardly vary (`prediction_spread < threshold`)."""
  spread = results.get("prediction_spread")
  if spread is None or spread >= threshold:
    return None
  return (f"warning: {results.get('method', 'the network')} predicts nearly the same motion for "
          f"every pair (prediction spread {spread:.3f} of the true motion's): it has collapsed "
          f"to the mean (try a lower learning_rate, less dropout or more epochs)")


def place_results(probs: np.ndarray, gt_poses: np.ndarray, node_poses: np.ndarray,
                  labels: np.ndarray | None = None, radius_m: float = 1.0) -> dict:
  """Place accuracy within `radius_m` of the arg-max node of `probs [N, K]`.

  `accuracy_1m_between` scores the position between the places instead
  (`jtopo.inference.place_position`: the probability-weighted mean over the arg-max node and its
  neighbours along the route), and `accuracy_1m_sequence` that position from the probabilities
  smoothed over the sequence (`jtopo.inference.place_sequence`; the rows of `probs` are the
  frames of one run, in order).
  """
  probs = np.asarray(probs)
  pred = np.argmax(probs, axis=-1)
  pred_xy = np.asarray(node_poses, np.float64)[pred, :2]
  gt_xy = np.asarray(gt_poses)[:, :2]
  error_m = np.linalg.norm(pred_xy - gt_xy, axis=1)
  top = np.max(probs, axis=-1)
  out = {"accuracy_1m": metrics.place_accuracy(pred_xy, gt_xy, radius_m),
         "accuracy_2m": metrics.place_accuracy(pred_xy, gt_xy, 2.0 * radius_m),
         "radius_m": float(radius_m), "num_frames": int(len(probs)),
         "num_places": int(probs.shape[-1]),
         "mean_top_probability": float(np.mean(top)),
         "ece": expected_calibration_error(top, error_m <= radius_m)}
  between_xy = np.asarray(inference.place_position(probs, node_poses), np.float64)
  out["accuracy_1m_between"] = metrics.place_accuracy(between_xy, gt_xy, radius_m)
  smoothed = inference.place_sequence(probs, node_poses)
  sequence_xy = np.asarray(inference.place_position(smoothed, node_poses), np.float64)
  out["accuracy_1m_sequence"] = metrics.place_accuracy(sequence_xy, gt_xy, radius_m)
  if labels is not None:
    out["label_accuracy"] = float(np.mean(pred == np.asarray(labels)))
  out["accuracy_1m_percent"] = 100.0 * out["accuracy_1m"]
  return out


def expected_calibration_error(confidence, correct, bins: int = 15) -> float:
  """How far a classifier's confidence is from its accuracy: the mean over `bins` equal-width
  bins of the top probability of `|accuracy - mean confidence|`, weighted by the bin's share of
  the frames (0: calibrated). For places, `correct` is "the predicted node lies within 1 m",
  the event whose probability a fusion reads the classifier's output as.

  >>> expected_calibration_error(np.array([0.9, 0.9, 0.9, 0.9]), np.array([1, 1, 1, 0]))
  0.15
  >>> expected_calibration_error(np.array([0.5, 0.5]), np.array([1, 0]))
  0.0
  """
  conf = np.asarray(confidence, np.float64)
  ok = np.asarray(correct, np.float64)
  if conf.shape != ok.shape or conf.ndim != 1 or not len(conf):
    raise ValueError(f"expected two [N] arrays, got {conf.shape} and {ok.shape}")
  idx = np.minimum((conf * bins).astype(int), bins - 1)
  err = 0.0
  for b in np.unique(idx):
    m = idx == b
    err += m.mean() * abs(ok[m].mean() - conf[m].mean())
  return round(float(err), 6)


def model_depth(model_name: str) -> str:
  """`"locnet121"` -> `"121"`; `""` when the name has no depth."""
  m = re.search(r"(\d+)$", model_name)
  return m.group(1) if m else ""


def format_params(n: int) -> str:
  return f"{n / 1e6:.1f}M" if n >= 1e5 else f"{n / 1e3:.1f}k"


def format_tables(results: Sequence[dict], extra_columns: Sequence[str] = ()) -> str:
  """The paper's tables for a list of `results.json` objects.

  Tables 1-2 (odometry): method, t_err_percent, r_err_deg_per_m, ATE, the R² of dx and dθ
  (`motion_r2`: 0 is no better than the mean motion), the mean predicted and true step and the
  lengths used; Tables 3-4 (places): classifier, depth, params, accuracy within 1 m and 2 m, the
  accuracy within 1 m of the position between the places and of that position over the image
  sequence (`place_results`), and the expected calibration error. Both end with the run's
  training wall time (`train_s`; "-" where a result does not record it). `extra_columns` (e.g. a
  sweep's overridden fields, read from each result's `"overrides"`) come first.
  """
  out = []
  vo = [r for r in results if r.get("task") == "vo"]
  pl = [r for r in results if r.get("task") == "place"]
  ex = list(extra_columns)
  exv = lambda r: [r.get("overrides", {}).get(c, "") for c in ex]
  if vo:
    lengths = sorted({(min(r["lengths_m"]), max(r["lengths_m"])) for r in vo if r.get("lengths_m")})
    span = ", ".join(f"{a:g}..{b:g} m" for a, b in lengths)
    out.append(f"Tables 1-2: visual odometry on {_runs(vo)} (KITTI metric, segments {span})")
    r2 = lambda r, k: (f"{r['motion_r2'][k]:.2f}" if "motion_r2" in r else "-")
    header = ex + ["method", "t_err_percent", "r_err_deg_per_m", "ate_m", "r2_dx", "r2_dtheta",
                   "step_m", "true_step_m", "segments", "train_s"]
    rows = [exv(r) + [r["method"], f"{r['t_err_percent']:.2f}", f"{r['r_err_deg_per_m']:.4f}",
                      f"{r['ate_m']:.2f}", r2(r, "dx"), r2(r, "dtheta"), _opt(r, "mean_step_m", ".3f"),
                      _opt(r, "true_mean_step_m", ".3f"), r["num_segments"],
                      _opt(r, "train_time_s", ".0f")] for r in vo]
    out.append(tables.format_table(header, rows, rule=True))
  if pl:
    out.append(f"Tables 3-4: place recognition on {_runs(pl)} (accuracy within 1 m)")
    header = ex + ["classifier", "depth", "params", "accuracy_percent", "within_2m_percent",
                   "between_percent", "sequence_percent", "ece", "train_s"]
    rows = [exv(r) + [r["method"], model_depth(r["model"]), format_params(r["num_params"]),
                      f"{r['accuracy_1m_percent']:.1f}",
                      _opt(r, "accuracy_2m", ".1%").rstrip("%"),
                      _opt(r, "accuracy_1m_between", ".1%").rstrip("%"),
                      _opt(r, "accuracy_1m_sequence", ".1%").rstrip("%"), _opt(r, "ece", ".3f"),
                      _opt(r, "train_time_s", ".0f")]
            for r in pl]
    out.append(tables.format_table(header, rows, rule=True))
  return "\n\n".join(out)


def _opt(result: dict, key: str, fmt: str) -> str:
  """`result[key]` formatted, or "-" for a result without it (or where it is unknown)."""
  return format(result[key], fmt) if result.get(key) is not None else "-"


def _runs(results) -> str:
  return ", ".join(sorted({f"{r.get('route_name', '?')}:{r.get('eval_run', '?')}"
                           for r in results}))
