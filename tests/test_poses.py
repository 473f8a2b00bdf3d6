"""Pose files: round trips of every format and errors that name the file and line."""

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.spatial.transform import Rotation

from jtopo import poses
from jtopo.errors import JtopoError, PoseFileError


def _random_se3(n, seed=0):
  rng = np.random.default_rng(seed)
  T = np.tile(np.eye(4), (n, 1, 1))
  T[:, :3, :3] = Rotation.random(n, random_state=seed).as_matrix()
  T[:, :3, 3] = rng.normal(size=(n, 3)) * 10
  return T


def test_kitti_round_trip_12_and_13_columns(tmp_path):
  T = _random_se3(7)
  p = tmp_path / "poses.txt"
  poses.write_kitti(p, T)
  back, stamps = poses.read_kitti(p)
  assert stamps is None
  np.testing.assert_allclose(back, T, atol=1e-8)
  ts = np.arange(7) * 0.1 + 1.0
  poses.write_kitti(p, T, ts)
  back, stamps = poses.read_kitti(p)
  np.testing.assert_allclose(stamps, ts)
  np.testing.assert_allclose(back, T, atol=1e-8)
  assert poses.guess_format(p) == "kitti"


def test_tum_round_trip(tmp_path):
  T = _random_se3(9, seed=4)
  ts = np.linspace(100.0, 101.0, 9)
  p = tmp_path / "traj.txt"
  poses.write_tum(p, ts, T)
  back_ts, back = poses.read_tum(p)
  np.testing.assert_allclose(back_ts, ts)
  np.testing.assert_allclose(back, T, atol=1e-8)
  assert poses.guess_format(p) == "tum"


def test_route_csv_round_trip(tmp_path):
  traj = poses.RouteTrajectory(np.array([0, 1, 5]), np.array([0.0, 0.5, 1.25]),
                               np.array([[0.0, 0.0, 0.0], [1.5, -2.0, 3.1], [2.0, 1.0, -3.0]]))
  p = tmp_path / "poses.csv"
  poses.write_route_csv(p, traj)
  back = poses.read_route_csv(p)
  np.testing.assert_array_equal(back.frames, traj.frames)
  np.testing.assert_allclose(back.timestamps_s, traj.timestamps_s)
  np.testing.assert_allclose(back.poses, traj.poses, atol=1e-6)
  assert poses.guess_format(p) == "route"
  assert p.read_text().splitlines()[0] == "frame,timestamp_s,x_m,y_m,yaw_rad"


def test_real_kitti_ground_truth_with_timestamps(shared_path):
  T, stamps = poses.read_kitti(shared_path("data", "kitti_gt", "00.txt"))
  assert T.shape == (4541, 4, 4) and stamps.shape == (4541,)
  np.testing.assert_allclose(T[0], np.eye(4), atol=1e-6)
  est, none = poses.read_kitti(shared_path("data", "kitti_gt", "KITTI_00_ORB.txt"))
  assert none is None and est.shape == (4541, 4, 4)


GOOD_KITTI = "1 0 0 0 0 1 0 0 0 0 1 0"


@pytest.mark.parametrize("content, line, message", [
    (GOOD_KITTI + "\n1 0 0\n", 2, "expected 12 columns"),
    (GOOD_KITTI + "\n1 0 0 0 0 1 0 0 0 0 x 0\n", 2, r"column 11: 'x' is not a number"),
    ("1 0 0 0 0 1 0 0 0 0 1 nan\n", 1, "not finite"),
    ("1 0 0 0 0 1 0 0 0 0 1 inf\n", 1, "not finite"),
    (GOOD_KITTI + "\n2 0 0 0 0 1 0 0 0 0 1 0\n", 2, "not orthonormal"),
    ("-1 0 0 0 0 1 0 0 0 0 1 0\n", 1, "reflection"),
    ("0.0 " + GOOD_KITTI + "\n" + GOOD_KITTI + "\n", 2, "expected 13 columns like the lines"),
    ("0.5 " + GOOD_KITTI + "\n0.5 " + GOOD_KITTI + "\n", 2, "duplicate timestamp"),
    ("0.5 " + GOOD_KITTI + "\n0.1 " + GOOD_KITTI + "\n", 2, "unsorted timestamp"),
])
def test_kitti_errors_name_file_and_line(tmp_path, content, line, message):
  p = tmp_path / "bad_poses.txt"
  p.write_text(content)
  with pytest.raises(PoseFileError, match=message) as e:
    poses.read_kitti(p)
  assert str(e.value).startswith(f"{p}:{line}: ")
  assert e.value.line == line


@pytest.mark.parametrize("content, message", [
    ("", "contains no poses"),
    ("\n\n", "contains no poses"),
])
def test_empty_files(tmp_path, content, message):
  p = tmp_path / "empty.txt"
  p.write_text(content)
  with pytest.raises(PoseFileError, match=message):
    poses.read_kitti(p)
  with pytest.raises(PoseFileError, match=message):
    poses.read_tum(p)


def test_missing_and_binary_files(tmp_path):
  with pytest.raises(PoseFileError, match="file not found"):
    poses.read_kitti(tmp_path / "nope.txt")
  b = tmp_path / "binary.txt"
  b.write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe\x00")
  with pytest.raises(PoseFileError, match="not a text file"):
    poses.read_tum(b)
  with pytest.raises(PoseFileError, match="is a directory"):
    poses.read_route_csv(tmp_path)


@pytest.mark.parametrize("content, line, message", [
    ("0 1 2 3 0 0 0 1\n1 1 2 3 0 0 0\n", 2, "expected 8 columns"),
    ("0 1 2 3 0 0 0 2\n", 1, "quaternion has norm 2"),
    ("0 1 2 3 0 0 nan 1\n", 1, r"column 7 \(qz\): nan is not finite"),
    ("# comment\n0 1 2 3 0 0 0 1\n0 1 2 3 0 0 0 1\n", 3, "duplicate timestamp"),
])
def test_tum_errors(tmp_path, content, line, message):
  p = tmp_path / "gt.txt"
  p.write_text(content)
  with pytest.raises(PoseFileError, match=message) as e:
    poses.read_tum(p)
  assert e.value.line == line and str(p) in str(e.value)


HEADER = "frame,timestamp_s,x_m,y_m,yaw_rad\n"


@pytest.mark.parametrize("content, line, message", [
    ("frame,t,x,y,yaw\n0,0,0,0,0\n", 1, "expected the header"),
    (HEADER + "0,0,0,0\n", 2, "expected 5 columns"),
    (HEADER + "0,0,0,0,0\n1,0.1,1,nan,0\n", 3, r"column 4 \(y_m\): nan is not finite"),
    (HEADER + "0,0,0,0,0\n1.5,0.1,1,0,0\n", 3, "not a non-negative integer"),
    (HEADER + "0,0,0,0,0\n0,0.1,1,0,0\n", 3, "duplicate frame"),
    (HEADER + "0,0.2,0,0,0\n1,0.1,1,0,0\n", 3, "unsorted timestamp_s"),
    (HEADER + "0,0,a,0,0\n", 2, r"column 3 \(x_m\): 'a' is not a number"),
    (HEADER, None, "contains no poses"),
])
def test_route_csv_errors(tmp_path, content, line, message):
  p = tmp_path / "poses.csv"
  p.write_text(content)
  with pytest.raises(PoseFileError, match=message) as e:
    poses.read_route_csv(p)
  assert e.value.line == line and e.value.path == str(p)


def test_route_csv_refuses_to_write_nan(tmp_path):
  traj = poses.RouteTrajectory(np.arange(2), np.arange(2.0), np.array([[0, 0, 0], [np.nan, 0,
                                                                                   0.0]]))
  p = tmp_path / "poses.csv"
  with pytest.raises(PoseFileError, match="non-finite pose at row 1"):
    poses.write_route_csv(p, traj)
  assert not p.exists()  # nothing half-written


def test_guess_format_error(tmp_path):
  p = tmp_path / "weird.txt"
  p.write_text("1 2 3\n")
  with pytest.raises(PoseFileError, match="cannot tell the pose format from 3 columns"):
    poses.read_trajectory(p)


lines = st.lists(st.text(alphabet=st.sampled_from("0123456789.-e naif,#\t"), max_size=60),
                 max_size=6)


@settings(max_examples=150, deadline=None)
@given(lines)
def test_garbage_gives_a_pose_file_error_never_a_crash(tmp_path_factory, rows):
  p = tmp_path_factory.mktemp("garbage") / "g.txt"
  p.write_text("\n".join(rows))
  for reader in (poses.read_kitti, poses.read_tum, poses.read_route_csv, poses.read_trajectory):
    try:
      reader(p)
    except JtopoError as e:
      assert str(p) in str(e)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.floats(-1e4, 1e4), st.floats(-1e4, 1e4),
                          st.floats(-math.pi, math.pi)), min_size=1, max_size=20))
def test_route_csv_property_round_trip(tmp_path_factory, rows):
  p = tmp_path_factory.mktemp("rt") / "poses.csv"
  n = len(rows)
  traj = poses.RouteTrajectory(np.arange(n), np.arange(n) * 0.1, np.array(rows, np.float64))
  poses.write_route_csv(p, traj)
  back = poses.read_route_csv(p)
  np.testing.assert_allclose(back.poses, traj.poses, atol=1e-6)
  np.testing.assert_array_equal(back.frames, traj.frames)


def test_frame_ids_are_exact_int64(tmp_path):
  p = tmp_path / "poses.csv"
  big = 2**53 + 1  # the first integer float64 cannot hold
  p.write_text(HEADER + f"{big},0.0,0,0,0\n{big + 2},0.1,1,0,0\n")
  traj = poses.read_route_csv(p)
  assert traj.frames.tolist() == [big, big + 2]
  poses.write_route_csv(tmp_path / "back.csv", traj)
  assert (tmp_path / "back.csv").read_text().splitlines()[1].startswith(f"{big},")
  p.write_text(HEADER + "0,0.0,0,0,0\n1e3,0.1,1,0,0\n")  # float notation, exact below 2^53
  assert poses.read_route_csv(p).frames.tolist() == [0, 1000]


@pytest.mark.parametrize("frame, message", [
    ("100000000000000000000", r"'100000000000000000000' is out of range \(integers are int64"),
    ("1e300", r"'1e300' is out of range"),
    ("9.007199254740993e15", r"'9.007199254740993e15' is not exact in float notation above "
                             r"2\^53: write it as an integer"),
    ("-1", r"'-1' is not a non-negative integer"),
    ("nan", r"'nan' is not a non-negative integer"),
])
def test_frame_ids_out_of_range_name_the_line(tmp_path, frame, message):
  p = tmp_path / "poses.csv"
  p.write_text(HEADER + f"0,0.0,0,0,0\n{frame},0.1,1,0,0\n")
  with pytest.raises(PoseFileError, match=rf"poses.csv:3: column 1 \(frame\): {message}"):
    poses.read_route_csv(p)


def test_a_byte_order_mark_is_not_part_of_the_first_line(tmp_path):
  bom = "\ufeff"
  p = tmp_path / "poses.csv"
  p.write_text(bom + HEADER + "0,0.0,0,0,0\n1,0.1,1,0,0\n", encoding="utf-8")
  assert poses.guess_format(p) == "route"
  assert poses.read_route_csv(p).frames.tolist() == [0, 1]
  k = tmp_path / "poses.txt"
  k.write_text(bom + GOOD_KITTI + "\n", encoding="utf-8")
  assert poses.guess_format(k) == "kitti" and poses.read_kitti(k)[0].shape == (1, 4, 4)


@pytest.mark.parametrize("content, message", [
    (HEADER + "0,1.0,0,0,0\n1,0.99995,1,0,0\n",
     "unsorted timestamp_s: 0.99995 after 1.0 (must be strictly increasing)"),
    (HEADER + "3,1.0,0,0,0\n3,1.1,1,0,0\n", "duplicate frame: 3 after 3 (must be"),
])
def test_order_errors_print_plain_numbers(tmp_path, content, message):
  p = tmp_path / "poses.csv"
  p.write_text(content)
  with pytest.raises(PoseFileError) as e:
    poses.read_route_csv(p)
  assert message in str(e.value) and "np." not in str(e.value)


def test_tum_estimate_is_paired_with_the_ground_truth_at_its_timestamps(tmp_path):
  """A TUM estimate covering part of the ground truth, stamped 5 ms off, on motion whose
  speed, heading and frame rate all change: each estimate must meet the ground-truth pose of
  its own time, so the error is zero, and a pairing one or two frames off is not."""
  import json

  from experiments import trajectory_error

  n = 50
  rng = np.random.default_rng(7)
  ts = np.cumsum(rng.uniform(0.05, 0.15, n))
  yaw = 0.8 * np.sin(ts)
  speed = 1.0 + 2.0 * ts  # accelerating
  T = np.tile(np.eye(4), (n, 1, 1))
  T[:, :3, :3] = Rotation.from_euler("z", yaw[:, None]).as_matrix()
  step = np.diff(ts, prepend=ts[0])[:, None] * speed[:, None]
  T[:, :2, 3] = np.cumsum(step * np.stack([np.cos(yaw), np.sin(yaw)], -1), axis=0)
  poses.write_tum(tmp_path / "gt.txt", ts, T)

  def run(est_poses, name):
    poses.write_tum(tmp_path / f"{name}.txt", ts[5:40] + 0.005, est_poses)
    out = tmp_path / f"{name}.json"
    assert trajectory_error.main(["--gt", str(tmp_path / "gt.txt"), "--est", str(tmp_path / f"{name}.txt"),
                          "--format", "tum", "--lengths", "1", "--step", "1",
                          "--json", str(out)]) == 0
    return json.loads(out.read_text())

  res = run(T[5:40], "est")
  assert res["num_poses"] == 35 and res["num_segments"] > 0
  assert res["t_err_percent"] == pytest.approx(0.0, abs=1e-5)
  assert res["r_err_deg_per_m"] == pytest.approx(0.0, abs=1e-5)
  assert res["ate_m"] == pytest.approx(0.0, abs=1e-6)
  for lag in (1, 2):  # the same estimate paired with poses `lag` frames later
    off = run(T[5 - lag:40 - lag], f"lag{lag}")
    assert off["ate_m"] > 0.05 and off["t_err_percent"] > 1.0, off
