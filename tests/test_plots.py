"""Figures are written and show what they claim (pixels differ where the lines are)."""

import os
import subprocess
import sys

import cv2
import numpy as np

from jtopo import plots
from tests.conftest import REPO


def _circle(n=200, r=20.0):
  a = np.linspace(0, 2 * np.pi, n)
  return np.stack([r * np.cos(a), r * np.sin(a), a + np.pi / 2], -1)


def test_trajectory_figure(tmp_path):
  gt = _circle()
  out = plots.plot_trajectories(tmp_path / "traj.png", gt, {"VO": gt * [1.2, 1.2, 1],
                                                            "topometric": gt + 0.1},
                                keyframes=gt[::10], title="demo")
  img = cv2.imread(out)
  assert img is not None and img.shape[0] > 300 and img.shape[1] > 300
  # Red (VO), blue (topometric) and green (key-frames) all appear in the picture.
  b, g, r = (img[..., i].astype(int) for i in range(3))
  assert ((r > 180) & (g < 100) & (b < 100)).sum() > 50
  assert ((b > 150) & (r < 100)).sum() > 50
  assert ((g > 100) & (r < 100) & (b < 100)).sum() > 10


def test_error_figure_and_sweep(tmp_path):
  gt = _circle()
  out = plots.plot_error_vs_distance(tmp_path / "err.png", gt, {"VO": gt * [1.1, 1.1, 1]},
                                     keyframe_frames=np.arange(0, 200, 20))
  assert cv2.imread(out) is not None
  out = plots.plot_sweep(tmp_path / "sweep.png", [1, 10, 100], {"t_err_percent": [3, 2, 4]},
                         xlabel="beta", ylabel="t_err_percent", logx=True)
  assert cv2.imread(out) is not None


def test_plots_leave_the_users_backend_alone(tmp_path):
  # A notebook or GUI user has chosen a backend before importing jtopo: importing the module
  # and drawing a figure must keep it, and must not register figures with pyplot.
  code = f"""
import sys, matplotlib
matplotlib.use("svg")
import numpy as np
from jtopo import plots
gt = np.stack([np.arange(20.0), np.zeros(20), np.zeros(20)], -1)
plots.plot_trajectories({str(tmp_path / "t.png")!r}, gt, {{"VO": gt * 1.1}})
print(matplotlib.get_backend(), "matplotlib.pyplot" in sys.modules)
"""
  env = {k: v for k, v in os.environ.items() if k != "MPLBACKEND"}
  env["PYTHONPATH"] = str(REPO)
  out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                       cwd=REPO, check=True).stdout.split()
  assert out == ["svg", "False"]
  assert cv2.imread(str(tmp_path / "t.png")) is not None
