"""The route folder: round trip, and every bad input a route can bring."""

from __future__ import annotations

import json
import pathlib

import cv2
import numpy as np
import pytest

from jtopo import sim
from jtopo.data import route as route_lib
from jtopo.data.route import Route, RouteWriter
from jtopo.errors import ConfigError, ImageError, PoseFileError, RouteError

H, W = 12, 16


def _frame(i: int) -> np.ndarray:
  return np.random.default_rng(i).integers(0, 255, (H, W, 3), dtype=np.uint8)


def _write(root: pathlib.Path, n: int = 6, depth: bool = True, runs=("map_run", "query_run"),
           finish: bool = True) -> pathlib.Path:
  w = RouteWriter(root, name="t", source="synthetic", metres_per_unit=0.5,
                  intrinsics={"fx": 8.0, "fy": 8.0, "cx": 7.5, "cy": 5.5, "width": W,
                              "height": H}, meta={"extra": 1})
  for r, name in enumerate(runs):
    t = w.traversal(name, depth=depth)
    for i in range(n):
      t.add(_frame(10 * r + i), (0.5 * i, -0.25 * i, 0.1 * i - 0.3), timestamp_s=0.2 * i,
            depth_m=np.full((H, W), 1.0 + 0.5 * i) if depth else None)
  if finish:
    w.finish()
  return root


@pytest.fixture
def route_dir(tmp_path):
  return _write(tmp_path / "route")


def test_round_trip(route_dir):
  route = Route.open(route_dir, validate_images=True)
  assert list(route.traversals) == ["map_run", "query_run"]
  assert route.metres_per_unit == 0.5 and route.meta["extra"] == 1
  assert route.intrinsics["cx"] == 7.5
  for r, t in enumerate((route.map_run, route.query_run)):
    assert len(t) == 6 and t.image_size == (W, H) and t.has_depth
    for i in range(6):
      assert np.array_equal(t.load_rgb(i), _frame(10 * r + i))  # PNG is lossless
      assert t.load_depth_m(i) == pytest.approx(np.full((H, W), 1.0 + 0.5 * i))
    np.testing.assert_allclose(t.poses[:, 0], 0.5 * np.arange(6))
    np.testing.assert_allclose(t.poses[:, 2], 0.1 * np.arange(6) - 0.3, atol=1e-9)
    np.testing.assert_allclose(t.trajectory.timestamps_s, 0.2 * np.arange(6))


def test_training_runs_are_listed_by_index(tmp_path):
  runs = ("map_run", "train_run_10", "query_run", "train_run_2", "train_run_x", "train_run_1")
  route = Route.open(_write(tmp_path / "route", n=2, depth=False, runs=runs))
  assert list(route.traversals) == list(runs)
  assert route.train_run_names == ["train_run_1", "train_run_2", "train_run_10"]
  assert Route.open(_write(tmp_path / "plain", n=2, depth=False)).train_run_names == []


def test_missing_frame(route_dir):
  (route_dir / "map_run" / "rgb" / "000003.png").unlink()
  with pytest.raises(RouteError, match=r"map_run/rgb: 1 frame\(s\) listed in poses.csv are "
                     r"missing \(first: 000003.png\)"):
    Route.open(route_dir)


def test_corrupt_png(route_dir):
  path = route_dir / "query_run" / "rgb" / "000002.png"
  path.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(range(256)) * 4)
  route = Route.open(route_dir)  # opening decodes only the first frame of each run ...
  with pytest.raises(ImageError, match=r"query_run/rgb/000002.png: cannot decode"):
    route.query_run.load_rgb(2)
  with pytest.raises(ImageError, match=r"query_run/rgb/000002.png: cannot decode"):
    Route.open(route_dir, validate_images=True)  # ... validation decodes all


def test_truncated_png(route_dir):
  path = route_dir / "map_run" / "rgb" / "000004.png"
  data = path.read_bytes()
  path.write_bytes(data[:len(data) // 2])
  with pytest.raises(ImageError, match=r"map_run/rgb/000004.png: cannot decode .*truncated"):
    Route.open(route_dir).map_run.load_rgb(4)
  depth = route_dir / "map_run" / "depth" / "000001.png"
  depth.write_bytes(depth.read_bytes()[:40])
  with pytest.raises(ImageError, match=r"map_run/depth/000001.png: cannot decode"):
    Route.open(route_dir).map_run.load_depth_m(1)


def test_frame_of_wrong_size(route_dir):
  path = route_dir / "map_run" / "rgb" / "000005.png"
  cv2.imwrite(str(path), np.zeros((H + 2, W, 3), np.uint8))
  with pytest.raises(ImageError, match=r"map_run/rgb/000005.png: frame is 16x14 \(WxH\), "
                     r"expected 16x12"):
    Route.open(route_dir, validate_images=True)
  # The writer refuses it before it reaches the disk.
  with pytest.raises(ImageError, match=r"000001.png: frame is 16x14"):
    w = RouteWriter(route_dir.parent / "w", name="w")
    t = w.traversal("map_run")
    t.add(_frame(0), (0, 0, 0), 0.0)
    t.add(np.zeros((H + 2, W, 3), np.uint8), (0, 0, 0), 0.1)


def test_pose_rows_do_not_match_frames(route_dir):
  csv = route_dir / "query_run" / "poses.csv"
  lines = csv.read_text().splitlines()
  csv.write_text("\n".join(lines[:-2]) + "\n")  # two rows fewer than frames
  with pytest.raises(RouteError, match=r"query_run/rgb: 2 frame\(s\) have no row in poses.csv "
                     r"\(first: 000004.png\): 4 poses, 6 frames"):
    Route.open(route_dir)


def test_depth_frames_do_not_match(route_dir):
  (route_dir / "map_run" / "depth" / "000000.png").unlink()
  with pytest.raises(RouteError, match=r"map_run/depth: has 5 depth frames for 6 frames"):
    Route.open(route_dir)


@pytest.mark.parametrize("value", ["nan", "inf", "abc"])
def test_bad_number_in_a_pose(route_dir, value):
  csv = route_dir / "map_run" / "poses.csv"
  lines = csv.read_text().splitlines()
  f = lines[3].split(",")
  f[3] = value  # y_m of frame 2, on line 4
  lines[3] = ",".join(f)
  csv.write_text("\n".join(lines) + "\n")
  with pytest.raises(PoseFileError, match=r"map_run/poses.csv:4: column 4 \(y_m\)"):
    Route.open(route_dir)


def test_writer_refuses_a_nan_pose(tmp_path):
  w = RouteWriter(tmp_path / "r", name="r")
  t = w.traversal("map_run")
  with pytest.raises(PoseFileError, match=r"map_run/poses.csv \(frame 0\): non-finite"):
    t.add(_frame(0), (0.0, float("nan"), 0.0), 0.0)


def test_unknown_map_name():
  with pytest.raises(ConfigError, match=r"freedoom2.wad \[map\]: unknown map 'MAP77'; valid "
                     r"names: MAP01, MAP02"):
    sim.load_map("freedoom2", "MAP77")
  with pytest.raises(ConfigError, match=r"freedoom1.wad \[map\]: unknown map 'MAP01'; valid "
                     r"names: E1M1"):
    sim.load_map("freedoom1", "MAP01")


def test_half_written_route_is_refused(tmp_path):
  root = _write(tmp_path / "half", finish=False)
  with pytest.raises(RouteError, match=r"half/route.json \[complete\]: route is incomplete"):
    Route.open(root)
  # An exception inside the writer's `with` leaves the route incomplete too.
  with pytest.raises(KeyboardInterrupt):
    with RouteWriter(tmp_path / "crash", name="c") as w:
      with w.traversal("map_run") as t:
        t.add(_frame(0), (0, 0, 0), 0.0)
        raise KeyboardInterrupt
  with pytest.raises(RouteError, match="incomplete"):
    Route.open(tmp_path / "crash")


def test_interrupted_rendering_is_refused(tmp_path, monkeypatch):
  calls = {"n": 0}
  capture = sim.DoomCamera.capture

  def dying_capture(self, *a, **k):
    calls["n"] += 1
    if calls["n"] > 5:
      raise KeyboardInterrupt  # the user pressed Ctrl-C mid-render
    return capture(self, *a, **k)

  monkeypatch.setattr(sim.DoomCamera, "capture", dying_capture)
  with pytest.raises(KeyboardInterrupt):
    sim.make_route(tmp_path / "r", frames=20, size=(64, 48), progress=False)
  with pytest.raises(RouteError, match=r"r/route.json \[complete\]: route is incomplete"):
    Route.open(tmp_path / "r")
  calls["n"] = 0
  with pytest.raises(KeyboardInterrupt):
    sim.default_route(frames=20, size=(64, 48), cache_dir=tmp_path / "cache", progress=False)
  assert list((tmp_path / "cache").iterdir()) == []  # nothing half-made under the key


def test_empty_route(tmp_path):
  with pytest.raises(RouteError, match=r"empty/route.json: missing"):
    (tmp_path / "empty").mkdir()
    Route.open(tmp_path / "empty")
  with pytest.raises(RouteError, match=r"a traversal needs at least one frame"):
    with RouteWriter(tmp_path / "none", name="n") as w:
      w.traversal("map_run")
  root = _write(tmp_path / "zero", n=2, runs=("map_run",))
  meta = json.loads((root / "route.json").read_text())
  (root / "route.json").write_text(json.dumps({**meta, "traversals": []}))
  with pytest.raises(RouteError, match=r"zero/route.json \[traversals\]: route has no "
                     "traversals"):
    Route.open(root)
  (root / "route.json").write_text(json.dumps(meta))
  (root / "map_run" / "poses.csv").write_text(",".join(route_lib.poses_lib.ROUTE_CSV_HEADER)
                                              + "\n")
  with pytest.raises(PoseFileError, match=r"map_run/poses.csv: contains no poses"):
    Route.open(root)


def test_one_frame_route(tmp_path):
  root = _write(tmp_path / "one", n=1, runs=("map_run",), depth=False)
  route = Route.open(root)  # a valid folder ...
  assert len(route.map_run) == 1
  # ... that nothing built on consecutive-frame pairs can use.
  with pytest.raises(RouteError, match=r"one/map_run/poses.csv: has 1 frame\(s\) \(frame 0\); "
                     "at least 2 needed"):
    Route.open(root, min_frames=2)
  with pytest.raises(ConfigError, match=r"\[frames\]: frames=1: a route needs at least 2"):
    sim.make_route(tmp_path / "doom1", frames=1, progress=False)


def test_route_json_damaged(route_dir):
  (route_dir / "route.json").write_text('{"name": "t", "traversals": ["map_run"],\n oops}')
  with pytest.raises(RouteError, match=r"route/route.json:2: invalid JSON"):
    Route.open(route_dir)


def test_camera_se2_convention(tmp_path):
  def make(name, source, meta=None):
    with RouteWriter(tmp_path / name, name=name, source=source, meta=meta) as w:
      with w.traversal("map_run") as t:
        t.add(np.zeros((8, 8, 3), np.uint8), (0.0, 0.0, 0.0), timestamp_s=0.0)
    return Route.open(tmp_path / name)

  assert make("a", "kitti:00").camera_se2 == "kitti"
  assert make("b", "vizdoom:freedoom1/E1M6").camera_se2 == "flu"  # routes rendered before it
  assert make("c", "tum", {"camera_se2": "flu"}).camera_se2 == "flu"
  with pytest.raises(RouteError, match=r"route.json.*camera_se2.*unknown camera_se2 'up'"):
    make("d", "x", {"camera_se2": "up"}).camera_se2


def test_writer_refuses_a_file_where_the_folder_goes(tmp_path):
  a_file = tmp_path / "a_file"
  a_file.write_text("keep me")
  with pytest.raises(RouteError, match=r"a_file: is a file, not a route folder"):
    RouteWriter(a_file, name="t", overwrite=True)
  assert a_file.read_text() == "keep me"
