"""Trajectories leave jtopo as KITTI and TUM files that read back to the same poses and metric."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from experiments import export_trajectory, trajectory_error
from jtopo import geometry, metrics, poses
from tests.conftest import REPO


def _loop(n=400, seed=0, scale=1.0):
  """A 2-lap loop with a little yaw noise: frames 0.., 10 Hz stamps, poses [N, 3]."""
  rng = np.random.default_rng(seed)
  a = np.linspace(0, 4 * np.pi, n)
  p = np.stack([30 * np.cos(a) * scale, 20 * np.sin(a) * scale,
                geometry.wrap_angle(a + np.pi / 2 + rng.normal(0, 0.01, n))], -1)
  return poses.RouteTrajectory(np.arange(n) + 5, 100.0 + np.arange(n) * 0.1, np.asarray(p))


@pytest.mark.parametrize("fmt,axes", [("tum", "z_up"), ("kitti", "kitti"), ("tum", "kitti"),
                                      ("kitti", "z_up")])
def test_export_reads_back_to_the_same_poses(tmp_path, fmt, axes):
  traj = _loop()
  src = tmp_path / "vo.csv"
  poses.write_route_csv(src, traj)
  out = tmp_path / f"vo.{fmt}"
  argv = ["--traj", str(src), "--format", fmt, "--out", str(out)]
  if axes != poses.EXPORT_AXES[fmt]:
    argv += ["--axes", axes]
  assert export_trajectory.main(argv) == 0
  T, stamps = poses.read_trajectory(out, fmt)
  assert T.shape == (len(traj), 4, 4)
  np.testing.assert_allclose(np.linalg.det(T[:, :3, :3]), 1.0, atol=1e-9)
  back = geometry.se3_to_se2(T, axes)
  np.testing.assert_allclose(back[:, :2], traj.poses[:, :2], atol=1e-6)
  np.testing.assert_allclose(geometry.angle_diff(back[:, 2], traj.poses[:, 2]), 0, atol=1e-6)
  if fmt == "tum":
    np.testing.assert_allclose(stamps, traj.timestamps_s, atol=1e-6)
  else:
    assert stamps is None  # 12 columns: what evo's `kitti` format reads
    assert len(out.read_text().splitlines()[0].split()) == 12


def test_exported_files_give_the_route_csvs_metric(tmp_path):
  gt, est = _loop(seed=1), _loop(seed=2, scale=1.03)
  for name, traj in (("gt", gt), ("est", est)):
    poses.write_route_csv(tmp_path / f"{name}.csv", traj)
    assert export_trajectory.main(["--traj", str(tmp_path / f"{name}.csv"), "--format", "tum",
                                   "--out", str(tmp_path / f"{name}.tum")]) == 0
  direct = metrics.kitti_errors(gt.poses, est.poses, lengths=(10, 20, 40))
  for ext, extra in (("csv", []), ("tum", ["--se2", "--axes", "z_up"])):
    js = tmp_path / f"{ext}.json"
    assert trajectory_error.main(["--gt", str(tmp_path / f"gt.{ext}"), "--est", str(tmp_path / f"est.{ext}"),
                          "--lengths", "10,20,40", "--json", str(js), *extra]) == 0
    res = json.loads(js.read_text())
    assert res["t_err_percent"] == pytest.approx(direct.t_err_percent, rel=1e-5)
    assert res["r_err_deg_per_m"] == pytest.approx(direct.r_err_deg_per_m, rel=1e-4)


def _cli(*args):
  return subprocess.run([sys.executable, "-m", "experiments.export_trajectory", *args],
                        cwd=REPO, capture_output=True, text=True,
                        env={**os.environ, "PYTHONPATH": str(REPO)})


def test_bad_input_and_output_are_one_line_errors(tmp_path):
  src = tmp_path / "vo.csv"
  src.write_text("frame,x_m,y_m,yaw_rad\n0,0,0,0\n")  # no timestamp column
  r = _cli("--traj", str(src), "--format", "tum", "--out", str(tmp_path / "vo.tum"))
  assert r.returncode == 2 and r.stderr.count("\n") == 1
  assert r.stderr.startswith(f"error: {src}:1: expected the header "
                             "'frame,timestamp_s,x_m,y_m,yaw_rad'")
  assert not (tmp_path / "vo.tum").exists()
  poses.write_route_csv(src, _loop(n=5))
  r = _cli("--traj", str(src), "--format", "kitti", "--out", str(tmp_path / "no" / "vo.txt"))
  assert r.returncode == 2 and r.stderr == (f"error: {tmp_path / 'no' / 'vo.txt'}: the folder "
                                            f"{tmp_path / 'no'} does not exist\n")
  before = src.read_text()
  r = _cli("--traj", str(src), "--format", "kitti", "--out", str(src))
  assert r.returncode == 2 and "--out is the input file" in r.stderr
  assert src.read_text() == before
