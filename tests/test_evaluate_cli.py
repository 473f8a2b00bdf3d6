"""The evaluation command, run as a user runs it."""

import json
import subprocess
import sys

import numpy as np
import pytest

from experiments import evaluate
from jtopo import poses
from tests.conftest import REPO


def test_cli_on_real_kitti_00_orb_slam(shared_path, tmp_path):
  out = tmp_path / "new_folder" / "orb.json"  # the folder is created
  proc = subprocess.run(
      [sys.executable, "-m", "experiments.evaluate", "--gt",
       str(shared_path("data", "kitti_gt", "00.txt")), "--est",
       str(shared_path("data", "kitti_gt", "KITTI_00_ORB.txt")), "--json", str(out)],
      cwd=REPO, capture_output=True, text=True, check=True)
  assert "t_err_percent" in proc.stdout and "r_err_deg_per_m" in proc.stdout
  res = json.loads(out.read_text())
  assert res["t_err_percent"] == pytest.approx(0.699734, rel=1e-4)
  assert res["r_err_deg_per_m"] == pytest.approx(0.0025335, rel=1e-4)
  assert res["num_segments"] == 3283
  assert res["ate_m"] > 0
  assert [p["length_m"] for p in res["per_length"]] == [100, 200, 300, 400, 500, 600, 700, 800]


def test_se2_route_csv_against_kitti_with_short_lengths(shared_path, tmp_path):
  gt_path = shared_path("data", "kitti_clips", "kitti06_0000_0050", "poses.txt")
  gt, _ = poses.read_kitti(gt_path)
  traj = poses.kitti_to_route(gt)
  stretched = poses.RouteTrajectory(traj.frames, traj.timestamps_s, traj.poses * [1.1, 1.1, 1])
  est = tmp_path / "est.csv"
  poses.write_route_csv(est, stretched)
  out = tmp_path / "res.json"
  assert evaluate.main(["--gt", str(gt_path), "--est", str(est), "--lengths", "10,20,30",
                        "--json", str(out)]) == 0
  res = json.loads(out.read_text())
  assert res["space"] == "se2"
  assert res["path_length_m"] == pytest.approx(59.9, abs=0.1)
  # A 10 % scale error: about 10 % translation error (a bit more: segments overshoot L).
  assert 10.0 < res["t_err_percent"] < 11.5


def test_tum_files_are_associated_by_timestamp(tmp_path):
  n = 50
  T = np.tile(np.eye(4), (n, 1, 1))
  T[:, 0, 3] = np.arange(n) * 0.5
  ts = np.arange(n) * 0.1
  poses.write_tum(tmp_path / "gt.txt", ts, T)
  poses.write_tum(tmp_path / "est.txt", ts[5:40] + 0.005, T[5:40])
  out = tmp_path / "r.json"
  assert evaluate.main(["--gt", str(tmp_path / "gt.txt"), "--est", str(tmp_path / "est.txt"),
                        "--format", "tum", "--lengths", "5", "--json", str(out)]) == 0
  res = json.loads(out.read_text())
  assert res["num_poses"] == 35 and res["t_err_percent"] == pytest.approx(0.0, abs=1e-9)


def test_bad_input_prints_the_error_without_traceback(tmp_path):
  bad = tmp_path / "bad.txt"
  bad.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1\n")
  proc = subprocess.run([sys.executable, "-m", "experiments.evaluate", "--gt", str(bad), "--est",
                         str(bad)], cwd=REPO, capture_output=True, text=True)
  assert proc.returncode == 2
  assert f"{bad}:2:" in proc.stderr and "Traceback" not in proc.stderr


def test_unequal_kitti_files_are_refused(tmp_path):
  T = np.tile(np.eye(4), (5, 1, 1))
  poses.write_kitti(tmp_path / "a.txt", T)
  poses.write_kitti(tmp_path / "b.txt", T[:3])
  assert evaluate.main(["--gt", str(tmp_path / "a.txt"), "--est", str(tmp_path / "b.txt")]) == 2
