"""The evaluation command, run as a user runs it."""

import json
import subprocess
import sys

import numpy as np
import pytest

from experiments import trajectory_error
from jtopo import poses
from tests.conftest import REPO


def test_cli_on_real_kitti_00_orb_slam(shared_path, tmp_path):
  out = tmp_path / "new_folder" / "orb.json"  # the folder is created
  proc = subprocess.run(
      [sys.executable, "-m", "experiments.trajectory_error", "--gt",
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
  assert trajectory_error.main(["--gt", str(gt_path), "--est", str(est), "--lengths", "10,20,30",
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
  assert trajectory_error.main(["--gt", str(tmp_path / "gt.txt"), "--est", str(tmp_path / "est.txt"),
                        "--format", "tum", "--lengths", "5", "--json", str(out)]) == 0
  res = json.loads(out.read_text())
  assert res["num_poses"] == 35 and res["t_err_percent"] == pytest.approx(0.0, abs=1e-9)


def test_bad_input_prints_the_error_without_traceback(tmp_path):
  bad = tmp_path / "bad.txt"
  bad.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1\n")
  proc = subprocess.run([sys.executable, "-m", "experiments.trajectory_error", "--gt", str(bad), "--est",
                         str(bad)], cwd=REPO, capture_output=True, text=True)
  assert proc.returncode == 2
  assert f"{bad}:2:" in proc.stderr and "Traceback" not in proc.stderr


def test_unequal_kitti_files_are_refused(tmp_path):
  T = np.tile(np.eye(4), (5, 1, 1))
  poses.write_kitti(tmp_path / "a.txt", T)
  poses.write_kitti(tmp_path / "b.txt", T[:3])
  assert trajectory_error.main(["--gt", str(tmp_path / "a.txt"), "--est", str(tmp_path / "b.txt")]) == 2


def _curvy(n, seed=0):
  """SE(3) poses of a drive that speeds up and turns (so a pairing off by a few frames shows)."""
  rng = np.random.default_rng(seed)
  step = 0.3 + 0.5 * rng.random(n)
  yaw = np.cumsum(0.2 * rng.standard_normal(n))
  T = np.tile(np.eye(4), (n, 1, 1))
  T[:, 0, 3] = np.cumsum(step * np.cos(yaw))
  T[:, 1, 3] = np.cumsum(step * np.sin(yaw))
  c, s = np.cos(yaw), np.sin(yaw)
  T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1] = c, -s, s, c
  return T


def _tum_args(tmp_path, *extra):
  return ["--gt", str(tmp_path / "gt.txt"), "--est", str(tmp_path / "est.txt"), "--format",
          "tum", "--lengths", "2", *extra]


def test_equal_length_files_are_paired_by_timestamp(tmp_path, capsys):
  """Equal lengths, but the estimate starts 5 frames later: pairs by time, not by row."""
  T, ts = _curvy(55), np.arange(55) * 0.1
  poses.write_tum(tmp_path / "gt.txt", ts[:50], T[:50])
  poses.write_tum(tmp_path / "est.txt", ts[5:], T[5:])
  out = tmp_path / "r.json"
  assert trajectory_error.main(_tum_args(tmp_path, "--json", str(out))) == 0
  res = json.loads(out.read_text())
  assert res["pairing"] == "timestamp" and res["num_poses"] == 45
  assert res["t_err_percent"] == pytest.approx(0.0, abs=1e-6) and res["ate_m"] < 1e-6
  assert "note: 45 of the 50 estimated poses paired with the ground truth by timestamp" in \
      capsys.readouterr().err


def test_timestamps_that_do_not_overlap_are_refused(tmp_path, capsys):
  T, ts = _curvy(50), np.arange(50) * 0.1
  poses.write_tum(tmp_path / "gt.txt", ts, T)
  poses.write_tum(tmp_path / "est.txt", ts + 1000.0, T)
  assert trajectory_error.main(_tum_args(tmp_path)) == 2
  err = capsys.readouterr().err
  assert err == (f"error: {tmp_path / 'est.txt'}: only 0 of its 50 timestamps (1000.000..1004.900 "
                 f"s) lie within 0.02 s of one of {tmp_path / 'gt.txt'} (0.000..4.900 s); at "
                 "least 2 are needed (see --max-dt)\n")


def test_json_path_that_is_a_folder_or_an_input(tmp_path, capsys):
  T = _curvy(20)
  poses.write_kitti(tmp_path / "gt.txt", T)
  poses.write_kitti(tmp_path / "est.txt", T)
  (tmp_path / "results").mkdir()
  before = sorted(p.name for p in tmp_path.iterdir())
  args = ["--gt", str(tmp_path / "gt.txt"), "--est", str(tmp_path / "est.txt"), "--lengths", "2"]
  assert trajectory_error.main(args + ["--json", str(tmp_path / "results")]) == 2
  assert capsys.readouterr().err == (f"error: {tmp_path / 'results'} [--json]: is a directory; "
                                     "give the path of the JSON file to write\n")
  gt_bytes = (tmp_path / "gt.txt").read_bytes()
  assert trajectory_error.main(args + ["--json", str(tmp_path / "gt.txt")]) == 2
  assert "[--json]: is also the --gt input" in capsys.readouterr().err
  assert (tmp_path / "gt.txt").read_bytes() == gt_bytes
  # Nothing left beside them (no temporary file), the folder still empty.
  assert sorted(p.name for p in tmp_path.iterdir()) == before
  assert list((tmp_path / "results").iterdir()) == []


@pytest.mark.parametrize("step", ["0", "-5"])
def test_step_must_be_positive(tmp_path, capsys, step):
  poses.write_kitti(tmp_path / "gt.txt", _curvy(20))
  with pytest.raises(SystemExit) as e:
    trajectory_error.main(["--gt", str(tmp_path / "gt.txt"), "--est", str(tmp_path / "gt.txt"),
                   "--step", step])
  assert e.value.code == 2
  assert (f"error: argument --step: must be a positive integer (frames between segment starts), "
          f"got {step}") in capsys.readouterr().err


def test_json_is_standard_json_with_null_for_undefined_errors(tmp_path):
  T = _curvy(20)  # about 11 m: no segment of 100 m
  poses.write_kitti(tmp_path / "gt.txt", T)
  poses.write_kitti(tmp_path / "est.txt", T)
  out = tmp_path / "r.json"
  assert trajectory_error.main(["--gt", str(tmp_path / "gt.txt"), "--est", str(tmp_path / "est.txt"),
                        "--json", str(out)]) == 0

  def refuse(name):
    raise AssertionError(f"{name} is not standard JSON")

  res = json.loads(out.read_text(), parse_constant=refuse)
  assert res["num_segments"] == 0 and res["t_err_percent"] is None
  assert all(p["t_err_percent"] is None for p in res["per_length"])


def test_route_csv_with_a_byte_order_mark(tmp_path):
  traj = poses.kitti_to_route(_curvy(20))
  poses.write_route_csv(tmp_path / "est.csv", traj)
  (tmp_path / "gt.csv").write_bytes(b"\xef\xbb\xbf" + (tmp_path / "est.csv").read_bytes())
  out = tmp_path / "r.json"
  assert trajectory_error.main(["--gt", str(tmp_path / "gt.csv"), "--est", str(tmp_path / "est.csv"),
                        "--lengths", "2", "--json", str(out)]) == 0
  assert json.loads(out.read_text())["t_err_percent"] == pytest.approx(0.0, abs=1e-9)


def test_within_gives_the_share_of_poses_near_the_truth(tmp_path, capsys):
  """10 route poses, the estimate 0.5 m off on 4 of them, 1.5 m on 3, 3 m on 3: 40 % within
  1 m, 70 % within 2 m, in the JSON and on stdout; a bad radius is refused in one line."""
  traj = poses.kitti_to_route(_curvy(10))
  off = np.repeat([0.5, 1.5, 3.0], [4, 3, 3])
  est = traj.poses.copy()
  est[:, 1] += off
  poses.write_route_csv(tmp_path / "gt.csv", traj)
  poses.write_route_csv(tmp_path / "est.csv", poses.RouteTrajectory(traj.frames,
                                                                    traj.timestamps_s, est))
  out = tmp_path / "r.json"
  assert trajectory_error.main(["--gt", str(tmp_path / "gt.csv"), "--est", str(tmp_path / "est.csv"),
                                "--lengths", "2", "--within", "1,2", "--json", str(out)]) == 0
  res = json.loads(out.read_text())
  assert res["within_1m_percent"] == pytest.approx(40.0)
  assert res["within_2m_percent"] == pytest.approx(70.0)
  assert "within_2m_percent = 70.00" in capsys.readouterr().out
  with pytest.raises(SystemExit) as e:
    trajectory_error.main(["--gt", str(tmp_path / "gt.csv"), "--est", str(tmp_path / "est.csv"),
                           "--within", "-1"])
  assert e.value.code == 2
  assert "error: argument --within: --within must be positive metres, got '-1'" in (
      capsys.readouterr().err)


def test_decompose_tells_a_heading_error_from_a_step_length_error(tmp_path, capsys):
  """A curvy walk estimated once with 20 % long steps and once with a heading that drifts
  0.5° a frame: each hybrid puts the error where it was made."""
  from jtopo import geometry
  rng = np.random.default_rng(3)
  inc = np.column_stack([rng.uniform(0.2, 0.3, 400), rng.normal(0, 0.01, 400),
                         rng.normal(0, 0.05, 400)])
  gt = geometry.accumulate_np(inc)
  frames, ts = np.arange(401), np.arange(401) * 0.1
  poses.write_route_csv(tmp_path / "gt.csv", poses.RouteTrajectory(frames, ts, gt))
  long_steps = geometry.accumulate_np(inc * [1.2, 1.2, 1.0])
  drift = geometry.accumulate_np(inc + [0.0, 0.0, np.radians(0.5)])
  res = {}
  for name, est in (("long_steps", long_steps), ("drift", drift)):
    poses.write_route_csv(tmp_path / f"{name}.csv", poses.RouteTrajectory(frames, ts, est))
    out = tmp_path / f"{name}.json"
    assert trajectory_error.main(["--gt", str(tmp_path / "gt.csv"), "--est",
                                  str(tmp_path / f"{name}.csv"), "--lengths", "10,20",
                                  "--decompose", "--json", str(out)]) == 0
    res[name] = json.loads(out.read_text())
  steps, drift = res["long_steps"], res["drift"]
  assert 19.0 < steps["t_err_percent"] < 21.5
  # Its heading is the true one: the true-heading hybrid is the estimate itself.
  assert steps["true_heading"]["t_err_percent"] == pytest.approx(steps["t_err_percent"], rel=1e-6)
  assert steps["true_steps"]["t_err_percent"] == pytest.approx(0.0, abs=1e-3)
  assert drift["t_err_percent"] > 5.0 and drift["r_err_deg_per_m"] > 1.0
  assert drift["true_heading"]["t_err_percent"] == pytest.approx(0.0, abs=1e-3)
  assert drift["true_steps"]["t_err_percent"] == pytest.approx(drift["t_err_percent"], rel=1e-6)
  assert "true_heading: t_err_percent = 0.00" in capsys.readouterr().out
  # SE(3) poses need --se2 first.
  T = np.tile(np.eye(4), (20, 1, 1))
  T[:, 0, 3] = np.arange(20) * 0.5
  poses.write_tum(tmp_path / "a.txt", np.arange(20) * 0.1, T)
  assert trajectory_error.main(["--gt", str(tmp_path / "a.txt"), "--est", str(tmp_path / "a.txt"),
                                "--lengths", "2", "--decompose"]) == 2
  assert capsys.readouterr().err.strip() == (
      "error: --decompose: needs SE(2) trajectories; pass --se2 to project SE(3) poses")
