"""Converters: KITTI on the real clips of ../shared; TUM, Cambridge, FLOC on built fixtures."""

from __future__ import annotations

import math
import os
import pathlib
import subprocess
import sys

import cv2
import numpy as np
import pytest

from jtopo import geometry, metrics, poses
from jtopo.data import convert
from jtopo.data import route as route_lib
from jtopo.errors import ImageError, PoseFileError, RouteError
from tests.conftest import require_shared

REPO = pathlib.Path(__file__).resolve().parent.parent


def _kitti_layout(tmp_path, clip: str, seq: str) -> pathlib.Path:
  """The clip laid out as the public KITTI odometry tree, by symlinks (nothing copied)."""
  src = require_shared("data", "kitti_clips", clip)
  root = tmp_path / "kitti"
  (root / "sequences" / seq).mkdir(parents=True)
  (root / "poses").mkdir()
  os.symlink(src / "image_l", root / "sequences" / seq / "image_0")
  os.symlink(src / "calib.txt", root / "sequences" / seq / "calib.txt")
  os.symlink(src / "poses.txt", root / "poses" / f"{seq}.txt")
  return root


@pytest.mark.parametrize("clip,seq,length_m,turn_deg", [
    ("kitti06_0000_0050", "06", 59.9, 0.0),
    ("kitti_turn_51", "08", 51.8, 98.0),
])
def test_kitti_real_clips(tmp_path, clip, seq, length_m, turn_deg):
  root = _kitti_layout(tmp_path, clip, seq)
  route = convert.convert_kitti(root, seq, tmp_path / "route", query_sequence=seq,
                                query_frames=(1, None, 2))
  m = route.map_run
  assert len(m) == 51 and len(route.query_run) == 25
  d = metrics.trajectory_distances(m.poses)[-1]
  assert d == pytest.approx(length_m, abs=0.1)
  # The planar projection keeps the 3-D path length (the car barely climbs).
  T, _ = poses.read_kitti(root / "poses" / f"{seq}.txt")
  d3 = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1).sum()
  assert d == pytest.approx(d3, abs=0.05)
  assert abs(math.degrees(m.poses[-1, 2] - m.poses[0, 2])) == pytest.approx(turn_deg, abs=3.0)
  # Forward motion is +x: the first metres go along x.
  assert m.poses[5, 0] - m.poses[0, 0] > 3 * abs(m.poses[5, 1] - m.poses[0, 1])
  # Frames are the clip's own pixels (gray, lossless PNG).
  src = cv2.imread(str(root / "sequences" / seq / "image_0" / "000010.png"),
                   cv2.IMREAD_GRAYSCALE)
  assert np.array_equal(m.load_rgb(10)[..., 0], src)
  calib = convert.read_kitti_calib(root / "sequences" / seq / "calib.txt")
  assert route.intrinsics["fx"] == pytest.approx(calib["P0"][0, 0])
  assert (route.intrinsics["width"], route.intrinsics["height"]) == m.image_size
  # The query run holds the odd frames with the same poses.
  np.testing.assert_allclose(route.query_run.poses, m.poses[1::2], atol=1e-6)


def test_kitti_flat_clip_and_resize(tmp_path):
  src = require_shared("data", "kitti_clips", "kitti_turn_51")
  route = convert.convert_kitti(src, None, tmp_path / "r", frames=(0, 20), size=(310, 94))
  assert len(route.map_run) == 20 and route.map_run.image_size == (310, 94)
  assert route.intrinsics["fx"] == pytest.approx(718.856 * 310 / 1241)


def test_kitti_bad_inputs(tmp_path):
  root = _kitti_layout(tmp_path, "kitti06_0000_0050", "06")
  with pytest.raises(RouteError, match="sequence 07 not found"):
    convert.convert_kitti(root, "07", tmp_path / "r")
  bad = tmp_path / "poses_short.txt"
  lines = (root / "poses" / "06.txt").read_text().splitlines()
  bad.write_text("\n".join(lines[:40]) + "\n")
  os.unlink(root / "poses" / "06.txt")
  os.symlink(bad, root / "poses" / "06.txt")
  with pytest.raises(RouteError, match="51 frames but .*06.txt has 40 poses"):
    convert.convert_kitti(root, "06", tmp_path / "r2")
  calib = tmp_path / "calib_bad.txt"
  calib.write_text("P0: 1 2 3\n")
  with pytest.raises(PoseFileError, match=r"calib_bad.txt:1: P0: expected 12"):
    convert.read_kitti_calib(calib)


def _gray(i: int, hw=(24, 32)) -> np.ndarray:
  rng = np.random.default_rng(i)
  return rng.integers(0, 255, hw + (3,), dtype=np.uint8)


def _camera_rotation(yaw: float) -> np.ndarray:
  """World-from-camera rotation of a level camera looking along `yaw` (world z up)."""
  z = np.array([math.cos(yaw), math.sin(yaw), 0.0])  # optical axis
  x = np.array([math.sin(yaw), -math.cos(yaw), 0.0])  # image right
  y = np.array([0.0, 0.0, -1.0])  # image down
  return np.stack([x, y, z], -1)


def _circle(n: int, t):
  """A walk along a circle of radius 2 m, looking along the direction of motion."""
  a = 0.05 * np.asarray(t)
  xy = np.stack([2 * np.cos(a), 2 * np.sin(a)], -1)
  return xy, a + math.pi / 2


def _make_tum(seq: pathlib.Path, n: int = 12):
  """A TUM RGB-D sequence folder in the published layout."""
  (seq / "rgb").mkdir(parents=True)
  (seq / "depth").mkdir()
  t0 = 1305031102.0
  rgb_t = t0 + np.arange(n) / 30.0
  depth_t = rgb_t + 0.004
  depth_t[5] += 0.1  # no depth within 0.02 s for frame 5: it must be skipped
  gt_t = t0 - 0.2 + np.arange(int((n / 30 + 0.5) * 100)) / 100.0
  rgb_lines = ["# color images", "# file: 'rgbd_dataset_freiburg1_xyz.bag'",
               "# timestamp filename"]
  depth_lines = ["# depth maps", "# file: 'rgbd_dataset_freiburg1_xyz.bag'",
                 "# timestamp filename"]
  for i, (tr, td) in enumerate(zip(rgb_t, depth_t)):
    cv2.imwrite(str(seq / "rgb" / f"{tr:.6f}.png"), _gray(i))
    cv2.imwrite(str(seq / "depth" / f"{td:.6f}.png"),
                np.full((24, 32), 5000 * (1.0 + 0.1 * i), np.uint16))
    rgb_lines.append(f"{tr:.6f} rgb/{tr:.6f}.png")
    depth_lines.append(f"{td:.6f} depth/{td:.6f}.png")
  (seq / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
  (seq / "depth.txt").write_text("\n".join(depth_lines) + "\n")
  xy, yaw = _circle(len(gt_t), (gt_t - t0) * 30.0)
  gt = ["# ground truth trajectory", "# file: 'rgbd_dataset_freiburg1_xyz.bag'",
        "# timestamp tx ty tz qx qy qz qw"]
  for t, p, th in zip(gt_t, xy, yaw):
    q = geometry.rotation_to_quat(_camera_rotation(th), "xyzw")
    gt.append(f"{t:.4f} {p[0]:.6f} {p[1]:.6f} 1.5 " + " ".join(f"{v:.8f}" for v in q))
  (seq / "groundtruth.txt").write_text("\n".join(gt) + "\n")
  return rgb_t


def test_tum(tmp_path):
  seq = tmp_path / "rgbd_dataset_freiburg1_xyz"
  rgb_t = _make_tum(seq)
  route = convert.convert_tum([seq], tmp_path / "route")
  t = route.map_run
  assert len(t) == 11 and t.has_depth  # frame 5 had no depth within 0.02 s
  np.testing.assert_allclose(t.trajectory.timestamps_s, np.delete(rgb_t, 5), atol=1e-6)
  # Ground truth at 100 Hz: the nearest pose is within 5 ms of each frame.
  xy, yaw = _circle(len(rgb_t), (np.delete(rgb_t, 5) - rgb_t[0]) * 30.0)
  np.testing.assert_allclose(t.poses[:, :2], xy, atol=0.01)
  np.testing.assert_allclose(np.cos(t.poses[:, 2] - yaw), 1.0, atol=1e-4)
  # 5000 units per metre in, millimetres out: frame 6 (route index 5) is 1.6 m.
  assert t.load_depth_m(5) == pytest.approx(np.full((24, 32), 1.6), abs=1e-3)
  assert np.array_equal(t.load_rgb(0), cv2.cvtColor(_gray(0), cv2.COLOR_BGR2RGB))
  assert route.intrinsics["fx"] == pytest.approx(517.3 * 32 / 640)
  assert route.meta["converter"]["runs"]["map_run"]["skipped_unassociated"] == 1


def test_tum_bad_groundtruth(tmp_path):
  seq = tmp_path / "rgbd_dataset_freiburg2_desk"
  _make_tum(seq)
  lines = (seq / "groundtruth.txt").read_text().splitlines()
  lines[7] = lines[7].rsplit(" ", 1)[0] + " nan"
  (seq / "groundtruth.txt").write_text("\n".join(lines) + "\n")
  with pytest.raises(PoseFileError, match=r"groundtruth.txt:8: .*not finite"):
    convert.convert_tum([seq], tmp_path / "route")


def _make_cambridge(scene: pathlib.Path, world: np.ndarray):
  """A Cambridge Landmarks scene whose SfM world is `world` @ (a z-up world)."""
  truth = {}
  for split, seqs in (("train", (1, 2)), ("test", (3,))):
    lines = ["Visual Landmark Dataset V1",
             "ImageFile, Camera Position [X Y Z], Camera Orientation [W P Q R]", ""]
    poses_se2 = []
    for s in seqs:
      (scene / f"seq{s}").mkdir(parents=True, exist_ok=True)
      for f in range(1, 7):
        k = (s - 1) * 6 + f
        (xy,), (yaw,) = _circle(1, [k * 2.0])
        R_wc = world @ _camera_rotation(yaw)
        C = world @ np.array([xy[0], xy[1], 1.7])
        q = geometry.rotation_to_quat(R_wc.T, "wxyz")  # world-to-camera (NVM convention)
        name = f"seq{s}/frame{f:05d}.png"
        cv2.imwrite(str(scene / name), _gray(k))
        lines.append(f"{name} {C[0]:.6f} {C[1]:.6f} {C[2]:.6f} "
                     + " ".join(f"{v:.9f}" for v in q))
        poses_se2.append((xy[0], xy[1], yaw))
    # Listed out of order: the converter sorts by sequence and frame number.
    (scene / f"dataset_{split}.txt").write_text("\n".join(lines[:3] + lines[3:][::-1]) + "\n")
    truth[split] = np.asarray(poses_se2)
  return truth


def test_cambridge_levels_the_sfm_world(tmp_path):
  scene = tmp_path / "KingsCollege"
  # The SfM world's up axis is -y (a common SfM output), rotated a bit about it too.
  world = geometry.quat_to_rotation([math.cos(0.9), math.sin(0.9), 0.0, 0.0], "wxyz")
  truth = _make_cambridge(scene, world)
  route = convert.convert_cambridge(scene, tmp_path / "route")
  assert len(route.map_run) == 12 and len(route.query_run) == 6
  for name, split in (("map_run", "train"), ("query_run", "test")):
    got, want = route[name].poses, truth[split]
    # The levelled world equals the z-up one up to a rotation about z: relative motions agree.
    rel_got = np.asarray(geometry.between(got[:-1], got[1:]))
    rel_want = np.asarray(geometry.between(want[:-1], want[1:]))
    np.testing.assert_allclose(rel_got[:, :2], rel_want[:, :2], atol=1e-4)
    np.testing.assert_allclose(np.cos(rel_got[:, 2] - rel_want[:, 2]), 1.0, atol=1e-6)
  assert np.array_equal(route.map_run.load_rgb(0), cv2.cvtColor(_gray(1), cv2.COLOR_BGR2RGB))
  # Train and test share one world: the test run continues the train run's circle.
  gap = np.linalg.norm(route.query_run.poses[0, :2] - route.map_run.poses[-1, :2])
  step = np.linalg.norm(np.diff(truth["train"][:, :2], axis=0), axis=1).mean()
  assert gap == pytest.approx(step, rel=1e-3)


def test_cambridge_bad_line(tmp_path):
  scene = tmp_path / "ShopFacade"
  _make_cambridge(scene, np.eye(3))
  lines = (scene / "dataset_test.txt").read_text().splitlines()
  lines[5] = lines[5].rsplit(" ", 1)[0]
  (scene / "dataset_test.txt").write_text("\n".join(lines) + "\n")
  with pytest.raises(PoseFileError, match=r"dataset_test.txt:6: expected 'image X Y Z W P Q R'"):
    convert.convert_cambridge(scene, tmp_path / "route")



def test_cambridge_and_floc_name_the_bad_column(tmp_path):
  scene = tmp_path / "ShopFacade"
  _make_cambridge(scene, np.eye(3))
  lines = (scene / "dataset_test.txt").read_text().splitlines()
  parts = lines[5].split()
  parts[2] = "y?"
  lines[5] = " ".join(parts)
  (scene / "dataset_test.txt").write_text("\n".join(lines) + "\n")
  with pytest.raises(PoseFileError, match=r"dataset_test.txt:6: column 3 \(Y\): 'y\?' is not a"):
    convert.convert_cambridge(scene, tmp_path / "route")
  _make_floc(tmp_path / "floc")
  nodes = tmp_path / "floc" / "map_run" / "nodes.csv"
  lines = nodes.read_text().splitlines()
  parts = lines[2].split(",")
  parts[3] = "nan"
  lines[2] = ",".join(parts)
  nodes.write_text("\n".join(lines) + "\n")
  with pytest.raises(PoseFileError, match=r"nodes.csv:3: column 4 \(y\): nan is not finite"):
    convert.convert_floc(tmp_path / "floc", tmp_path / "route2")

def _make_floc(root: pathlib.Path):
  truth = {}
  for run, shift in (("map_run", 0.0), ("query_run", 0.3)):
    (root / run / "images").mkdir(parents=True)
    lines = [",".join(convert.FLOC_HEADER)]
    rows = []
    for i in range(8):
      x, y, yaw = 1.0 * i, shift + 0.1 * i, 0.2 * i - 0.5
      z = 0.05 * math.sin(i)  # a bumpy floor: dropped
      q = geometry.rotation_to_quat(geometry.se2_to_se3(np.array([0.0, 0.0, yaw]),
                                                        "z_up")[:3, :3], "wxyz")
      name = f"images/{i:04d}.png"
      cv2.imwrite(str(root / run / name), _gray(i))
      lines.append(f"{name},{0.5 * i:.3f},{x},{y},{z}," + ",".join(f"{v:.9f}" for v in q))
      rows.append((x, y, yaw))
    (root / run / "nodes.csv").write_text("\n".join(lines) + "\n")
    truth[run] = np.asarray(rows)
  return truth


def test_floc(tmp_path):
  truth = _make_floc(tmp_path / "floc")
  route = convert.convert_floc(tmp_path / "floc", tmp_path / "route")
  for run in ("map_run", "query_run"):
    np.testing.assert_allclose(route[run].poses, truth[run], atol=1e-6)
    np.testing.assert_allclose(route[run].trajectory.timestamps_s, 0.5 * np.arange(8))


def test_floc_missing_image(tmp_path):
  _make_floc(tmp_path / "floc")
  os.unlink(tmp_path / "floc" / "query_run" / "images" / "0003.png")
  with pytest.raises(ImageError, match=r"query_run/images/0003.png: missing frame"):
    convert.convert_floc(tmp_path / "floc", tmp_path / "route")
  # The interrupted conversion is never read as a route.
  with pytest.raises(RouteError, match="incomplete"):
    route_lib.Route.open(tmp_path / "route")


def test_cli(tmp_path):
  _make_floc(tmp_path / "floc")
  env = {**os.environ, "PYTHONPATH": str(REPO)}
  r = subprocess.run([sys.executable, "-m", "experiments.convert", "floc", "--root",
                      str(tmp_path / "floc"), "--out", str(tmp_path / "route")], cwd=REPO,
                     env=env, capture_output=True, text=True, timeout=120)
  assert r.returncode == 0, r.stderr
  assert "map_run: 8 frames" in r.stdout
  bad = subprocess.run([sys.executable, "-m", "experiments.convert", "kitti", "--root",
                        str(tmp_path / "nothing"), "--sequence", "06", "--out",
                        str(tmp_path / "r2")], cwd=REPO, env=env, capture_output=True,
                       text=True, timeout=120)
  assert bad.returncode == 2
  assert "not a KITTI odometry root" in bad.stderr and "Traceback" not in bad.stderr
