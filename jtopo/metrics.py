"""Trajectory and place metrics: the KITTI odometry error, ATE and place accuracy.

`kitti_errors` follows the KITTI odometry devkit (`evaluate_odometry.cpp`) step for step:
cumulative ground-truth path length; a start frame every `step` (10) frames; for each segment
length L the first frame whose distance is strictly beyond `dist[start] + L`; the error pose
`inv(inv(E_s) E_l) · inv(G_s) G_l`; translation error `|t| / L`, rotation error
`acos(clip((tr R - 1) / 2)) / L`; the headline value is the plain mean over all (start, L)
segments. Poses are inverted exactly (`np.linalg.inv`, float64).

Units are in every name: translation in percent (`t_err_percent`), rotation in degrees per
metre (`r_err_deg_per_m`).

>>> import numpy as np
>>> gt = np.stack([np.arange(200.0), np.zeros(200), np.zeros(200)], -1)  # 1 m a frame, SE(2)
>>> est = gt * np.array([1.02, 1.0, 1.0])                                # 2 % too long
>>> # Segments end at the first frame beyond L (51 m for L = 50, 101 m for L = 100), and the
>>> # devkit divides by L: (2 % * 51/50 + 2 % * 101/100) / 2 = 2.032 %.
>>> round(kitti_errors(gt, est, lengths=(50, 100)).t_err_percent, 6)
2.032
"""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import numpy as np

from jtopo import geometry, tables

KITTI_LENGTHS_M = (100, 200, 300, 400, 500, 600, 700, 800)
SHORT_LENGTHS_M = (10, 20, 30, 40, 50, 60, 70, 80)


@dataclasses.dataclass(frozen=True)
class LengthError:
  length_m: float
  t_err_percent: float
  r_err_deg_per_m: float
  num_segments: int


@dataclasses.dataclass(frozen=True)
class KittiResult:
  """The KITTI odometry error of one trajectory.

  Attributes:
    t_err_percent: mean translation error over all segments, in percent.
    r_err_deg_per_m: mean rotation error over all segments, in degrees per metre.
    num_segments: how many (start, length) segments were evaluated.
    per_length: the same means for each segment length that had at least one segment.
    lengths_m: the lengths asked for.
  """
  t_err_percent: float
  r_err_deg_per_m: float
  num_segments: int
  per_length: tuple[LengthError, ...]
  lengths_m: tuple[float, ...]

  def as_dict(self) -> dict:
    return {
        "t_err_percent": self.t_err_percent,
        "r_err_deg_per_m": self.r_err_deg_per_m,
        "num_segments": self.num_segments,
        "lengths_m": list(self.lengths_m),
        "per_length": [dataclasses.asdict(p) for p in self.per_length],
    }


def as_se3(poses) -> np.ndarray:
  """`[N, 3]` SE(2) or `[N, 3|4, 4]` SE(3) poses -> float64 `[N, 4, 4]`."""
  p = np.asarray(poses, np.float64)
  if p.ndim == 2 and p.shape[1] == 3:
    return geometry.se2_to_se3(p, "z_up")
  if p.ndim == 3 and p.shape[1:] == (4, 4):
    return p
  if p.ndim == 3 and p.shape[1:] == (3, 4):
    out = np.tile(np.eye(4), (len(p), 1, 1))
    out[:, :3] = p
    return out
  raise ValueError(f"poses must be SE(2) [N, 3] or SE(3) [N, 3|4, 4], got shape {p.shape}")


def trajectory_distances(poses) -> np.ndarray:
  """Cumulative path length `[N]` (metres) of a trajectory, starting at 0."""
  t = as_se3(poses)[:, :3, 3]
  steps = np.linalg.norm(np.diff(t, axis=0), axis=1)
  return np.concatenate([[0.0], np.cumsum(steps)])


def _check_pair(gt, est) -> tuple[np.ndarray, np.ndarray]:
  g, e = as_se3(gt), as_se3(est)
  if len(g) != len(e):
    raise ValueError(f"ground truth has {len(g)} poses, the estimate {len(e)}: they must be "
                     "the same frames")
  if not (np.all(np.isfinite(g)) and np.all(np.isfinite(e))):
    raise ValueError("poses contain NaN or inf")
  return g, e


def kitti_errors(gt, est, lengths: Sequence[float] = KITTI_LENGTHS_M,
                 step: int = 10) -> KittiResult:
  """The KITTI odometry error of `est` against `gt` (devkit-exact).

  Args:
    gt, est: `[N, 3]` SE(2) or `[N, 4, 4]` / `[N, 3, 4]` SE(3) poses of the same N frames.
    lengths: segment lengths in metres (KITTI: 100..800; short routes: e.g. 10..80).
    step: a segment starts every `step` frames (the devkit's 10).

  Returns:
    A `KittiResult`. With no segment (a route shorter than the shortest length) the means are
    NaN and `num_segments` is 0.
  """
  g, e = _check_pair(gt, est)
  dist = trajectory_distances(g)
  g_inv, e_inv = np.linalg.inv(g), np.linalg.inv(e)
  firsts, lasts, seg_len = [], [], []
  for first in range(0, len(g), step):
    for L in lengths:
      # The devkit's lastFrameFromSegmentLength: first i with dist[i] > dist[first] + L.
      last = int(np.searchsorted(dist, dist[first] + L, side="right"))
      if last < len(g):
        firsts.append(first)
        lasts.append(last)
        seg_len.append(float(L))
  lengths_m = tuple(float(L) for L in lengths)
  if not firsts:
    nan = float("nan")
    return KittiResult(nan, nan, 0, (), lengths_m)
  f, l, L = np.asarray(firsts), np.asarray(lasts), np.asarray(seg_len)
  delta_gt = g_inv[f] @ g[l]
  delta_est = e_inv[f] @ e[l]
  err = np.linalg.inv(delta_est) @ delta_gt
  t_err = np.linalg.norm(err[:, :3, 3], axis=1) / L
  d = 0.5 * (err[:, 0, 0] + err[:, 1, 1] + err[:, 2, 2] - 1.0)
  r_err = np.arccos(np.clip(d, -1.0, 1.0)) / L
  per_length = []
  for length in lengths_m:
    m = L == length
    if m.any():
      per_length.append(LengthError(length, float(t_err[m].mean() * 100),
                                    float(np.degrees(r_err[m].mean())), int(m.sum())))
  return KittiResult(float(t_err.mean() * 100), float(np.degrees(r_err.mean())), len(L),
                     tuple(per_length), lengths_m)


def _align(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """Rigid (R, t) minimising |R src + t - dst|² (Kabsch/Umeyama without scale)."""
  mu_s, mu_d = src.mean(0), dst.mean(0)
  cov = (dst - mu_d).T @ (src - mu_s)
  u, _, vt = np.linalg.svd(cov)
  s = np.eye(src.shape[1])
  s[-1, -1] = np.sign(np.linalg.det(u @ vt))
  R = u @ s @ vt
  return R, mu_d - R @ mu_s


def ate(gt, est, align: str | None = None) -> float:
  """Absolute trajectory error: RMSE of the position differences, in metres.

  Args:
    gt, est: poses as in `kitti_errors`.
    align: None (compare as given), "se3" (best rigid 3-D alignment of est onto gt) or "se2"
      (best planar alignment; SE(3) inputs are first projected with KITTI's axes).
  """
  if align not in (None, "se2", "se3"):
    raise ValueError(f"align must be None, 'se2' or 'se3', got {align!r}")
  g, e = _check_pair(gt, est)
  if align == "se2" and np.asarray(gt).ndim == 3:
    pg = geometry.se3_to_se2(g, "kitti")[:, :2]
    pe = geometry.se3_to_se2(e, "kitti")[:, :2]
  elif np.asarray(gt).ndim == 2:
    pg, pe = np.asarray(gt, np.float64)[:, :2], np.asarray(est, np.float64)[:, :2]
  else:
    pg, pe = g[:, :3, 3], e[:, :3, 3]
  if align is not None:
    R, t = _align(pe, pg)
    pe = pe @ R.T + t
  return float(np.sqrt(np.mean(np.sum((pg - pe) ** 2, axis=1))))


def place_accuracy(pred_xy, gt_xy, radius_m: float = 1.0) -> float:
  """Fraction of frames whose predicted position lies within `radius_m` of the truth.

  >>> place_accuracy([[0, 0], [3, 0]], [[0.5, 0], [0, 0]])
  0.5
  """
  p, g = np.asarray(pred_xy, np.float64), np.asarray(gt_xy, np.float64)
  if p.shape != g.shape or p.ndim != 2 or p.shape[1] < 2:
    raise ValueError(f"pred_xy and gt_xy must both be [N, 2], got {p.shape} and {g.shape}")
  if len(p) == 0:
    raise ValueError("place accuracy of zero frames is undefined")
  return float(np.mean(np.linalg.norm(p[:, :2] - g[:, :2], axis=1) <= radius_m))


def error_row(gt, est, lengths: Sequence[float] = KITTI_LENGTHS_M, *,
              within_m: Sequence[float] = (), segments: bool = False) -> dict:
  """One estimate's result row: KITTI errors at `lengths`, ATE, and shares close to the truth.

  Keys: `t_err_percent`, `r_err_deg_per_m`, `ate_m`; then `within_<r>m_percent` for each radius
  `r` of `within_m` (the percentage of poses within `r` metres of the truth in x, y); then
  `num_segments` when `segments`.

  >>> import numpy as np
  >>> gt = np.stack([np.arange(200.0), np.zeros(200), np.zeros(200)], -1)
  >>> row = error_row(gt, gt * np.array([1.02, 1.0, 1.0]), lengths=(50, 100), within_m=(1,))
  >>> sorted(row), round(row["t_err_percent"], 6), row["within_1m_percent"]
  (['ate_m', 'r_err_deg_per_m', 't_err_percent', 'within_1m_percent'], 2.032, 25.5)
  """
  r = kitti_errors(gt, est, lengths=lengths)
  row = {"t_err_percent": r.t_err_percent, "r_err_deg_per_m": r.r_err_deg_per_m,
         "ate_m": ate(gt, est)}
  for radius in within_m:
    row[f"within_{radius:g}m_percent"] = 100.0 * place_accuracy(np.asarray(est)[:, :2],
                                                                np.asarray(gt)[:, :2], radius)
  if segments:
    row["num_segments"] = r.num_segments
  return row


def format_kitti_table(result: KittiResult, ate_m: float | None = None, title: str = "") -> str:
  """The overall and per-length errors as a plain-text table with units in the headers."""
  rows = [[f"{p.length_m:.0f}", p.num_segments, f"{p.t_err_percent:.4f}",
           f"{p.r_err_deg_per_m:.6f}"] for p in result.per_length]
  rows.append(["all", result.num_segments, f"{result.t_err_percent:.4f}",
               f"{result.r_err_deg_per_m:.6f}"])
  text = tables.format_table(["length_m", "segments", "t_err_percent", "r_err_deg_per_m"], rows,
                             align=">", sep=" ", min_widths=(10, 9, 14, 16), title=title)
  if ate_m is not None and math.isfinite(ate_m):
    text += f"\nate_m = {ate_m:.4f}"
  return text
