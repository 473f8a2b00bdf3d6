"""Figures: trajectories (the paper's Figures 3, 4, 6, 7) and error against distance travelled.

Every function writes a PNG and returns its path. The figures are drawn on a
`matplotlib.figure.Figure` with its own Agg canvas, so importing this module or drawing with it
leaves the user's matplotlib backend (a notebook's inline backend, a GUI) untouched, and pyplot's
global figure list never holds them.

>>> import numpy as np, tempfile, os
>>> gt = np.stack([np.arange(50.0), np.zeros(50), np.zeros(50)], -1)
>>> out = plot_trajectories(os.path.join(tempfile.mkdtemp(), "t.png"), gt, {"VO": gt * 1.1})
>>> os.path.getsize(out) > 0
True
"""

from __future__ import annotations

import os
from typing import Mapping

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from jtopo import metrics

_STYLES = {
    "ground truth": dict(color="black", lw=2.0, ls="-"),
    "VO": dict(color="tab:red", lw=1.2, ls="--"),
    "metric": dict(color="tab:red", lw=1.2, ls="--"),
    "topometric": dict(color="tab:blue", lw=1.4, ls="-"),
}


def _xy(p) -> np.ndarray:
  p = np.asarray(p, np.float64)
  return p[:, :2] if p.ndim == 2 else p[:, :3, 3][:, [2, 0]]


def _subplots(figsize):
  """A figure on a headless Agg canvas of its own, and its one axes."""
  fig = Figure(figsize=figsize)
  FigureCanvasAgg(fig)
  return fig, fig.add_subplot()


def _save(fig, path) -> str:
  path = os.fspath(path)
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  fig.tight_layout()
  fig.savefig(path, dpi=120)
  return path


def plot_trajectories(path, gt, estimates: Mapping[str, np.ndarray], *, keyframes=None,
                      matches=None, title: str = "") -> str:
  """Top view of the ground truth, each estimate and the key-frames (SE(2) `[N, 3]` poses).

  Args:
    path: PNG to write.
    gt: `[N, 3]` ground-truth poses.
    estimates: name -> `[N, 3]` poses, e.g. `{"VO": ..., "topometric": ...}`.
    keyframes: optional `[K, 3]` node poses of the topological map.
    matches: optional `[M, 3]` poses of the frames whose place match the fusion used.
  """
  fig, ax = _subplots((6.4, 5.6))
  g = _xy(gt)
  ax.plot(g[:, 0], g[:, 1], label="ground truth", **_STYLES["ground truth"])
  for i, (name, est) in enumerate(estimates.items()):
    e = _xy(est)
    style = _STYLES.get(name, dict(lw=1.2, color=f"C{i + 2}"))
    ax.plot(e[:, 0], e[:, 1], label=name, **style)
  if keyframes is not None and len(keyframes):
    k = _xy(keyframes)
    ax.scatter(k[:, 0], k[:, 1], s=9, marker="o", color="tab:green", label="key-frames",
               zorder=3)
  if matches is not None and len(matches):
    m = _xy(matches)
    ax.scatter(m[:, 0], m[:, 1], s=6, marker="x", color="tab:red", lw=0.6,
               label="accepted matches", zorder=4)
  ax.plot(*g[0], marker="*", ms=12, color="gold", mec="black", ls="", label="start")
  ax.set_xlabel("x_m")
  ax.set_ylabel("y_m")
  ax.set_aspect("equal", adjustable="datalim")
  ax.grid(alpha=0.3)
  ax.legend(loc="best", fontsize=8)
  ax.set_title(title or "trajectories")
  return _save(fig, path)


def plot_error_vs_distance(path, gt, estimates: Mapping[str, np.ndarray], *,
                           keyframe_frames=None, title: str = "") -> str:
  """Position error (m) of each estimate against the distance travelled along the truth.

  With `keyframe_frames` (the frames where a confident place match fused), vertical ticks
  show where the topometric error is reset: it stays bounded between key-frames.
  """
  g = _xy(gt)
  dist = metrics.trajectory_distances(np.asarray(gt, np.float64))
  fig, ax = _subplots((7.0, 3.6))
  for i, (name, est) in enumerate(estimates.items()):
    err = np.linalg.norm(_xy(est) - g, axis=1)
    style = _STYLES.get(name, dict(lw=1.2, color=f"C{i + 2}"))
    ax.plot(dist, err, label=f"{name} (max {err.max():.2f} m)", **style)
  if keyframe_frames is not None and len(keyframe_frames):
    for d in dist[np.asarray(keyframe_frames, int)]:
      ax.axvline(d, color="tab:green", alpha=0.15, lw=0.8)
  ax.set_xlabel("distance travelled (m)")
  ax.set_ylabel("position error (m)")
  ax.grid(alpha=0.3)
  ax.legend(loc="upper left", fontsize=8)
  ax.set_title(title or "position error against distance travelled")
  return _save(fig, path)


def plot_sweep(path, values, series: Mapping[str, np.ndarray], *, xlabel: str,
               ylabel: str, title: str = "", logx: bool = False) -> str:
  """One line per series over a swept parameter (ablations on β, λ, δ, t_w)."""
  fig, ax = _subplots((5.6, 3.6))
  for name, ys in series.items():
    ax.plot(values, ys, marker="o", label=name)
  if logx:
    ax.set_xscale("log")
  ax.set_xlabel(xlabel)
  ax.set_ylabel(ylabel)
  ax.grid(alpha=0.3)
  ax.legend(fontsize=8)
  ax.set_title(title)
  return _save(fig, path)
