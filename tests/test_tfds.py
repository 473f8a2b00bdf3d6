"""The TFDS build of a route's frames: its VO and place views round-trip, keep order, are reused,
and bad data_dirs are refused."""

from __future__ import annotations

import json
import os
import shutil
import socket

import cv2
import numpy as np
import pytest

from jtopo import geometry
from jtopo.data import keyframes
from jtopo.data import tfds_builders as tb
from jtopo.data.route import Route
from jtopo.errors import ImageError
from tests import synthetic_routes


@pytest.fixture(scope="module")
def built(tmp_path_factory):
  root = tmp_path_factory.mktemp("tfds")
  route = synthetic_routes.make_route(root / "route", n_map=24, n_query=18, depth=True)
  return route, root / "data", tb.build_datasets(route, root / "data")


def _decode(data, flags=cv2.IMREAD_COLOR):
  img = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
  return cv2.cvtColor(img, cv2.COLOR_BGR2RGB) if img.ndim == 3 else img


def test_vo_pairs_round_trip(built):
  route_dir, _, ds = built
  route = Route.open(route_dir)
  assert set(ds.vo) == {"map_run", "query_run"}
  for run, trav in route.traversals.items():
    src = ds.vo[run]
    assert len(src) == len(trav) - 1
    p = trav.poses
    for i in range(len(src)):
      ex = src[i]
      # Sequence order is kept: example i is the pair (frame i, frame i + 1).
      assert (ex["frame_prev"], ex["frame_cur"]) == (trav.frames[i], trav.frames[i + 1])
      np.testing.assert_array_equal(_decode(ex["img_prev"]), trav.load_rgb(i))
      np.testing.assert_array_equal(_decode(ex["img_cur"]), trav.load_rgb(i + 1))
      want = np.asarray(geometry.euler6_encode(geometry.between(p[i], p[i + 1])))
      np.testing.assert_allclose(ex["target"], want, atol=1e-5)
      np.testing.assert_array_equal(ex["pose_cur"], p[i + 1])
      depth = _decode(ex["depth_cur"], cv2.IMREAD_UNCHANGED).astype(np.float32) / 1000
      np.testing.assert_array_equal(depth, trav.load_depth_m(i + 1))


def test_places_round_trip(built):
  route_dir, _, ds = built
  route = Route.open(route_dir)
  tm = keyframes.TopologicalMap.load(route)
  assert ds.topomap.num_nodes == tm.num_nodes
  for run, trav in route.traversals.items():
    src = ds.places[run]
    assert len(src) == len(trav)
    for i in range(len(src)):
      ex = src[i]
      assert ex["frame"] == trav.frames[i]
      assert ex["label"] == tm.labels[run][i]
      np.testing.assert_array_equal(ex["pose"], trav.poses[i])
      np.testing.assert_array_equal(_decode(ex["image"]), trav.load_rgb(i))
      d = np.linalg.norm(trav.poses[i, :2] - tm.node_poses[ex["label"], :2])
      assert ex["node_distance_m"] == pytest.approx(d, abs=1e-5)


def test_unchanged_route_reuses_the_build_and_a_changed_one_rebuilds(tmp_path):
  route = synthetic_routes.make_route(tmp_path / "route", n_map=12, n_query=8)
  ds = tb.build_datasets(route, tmp_path / "data", kinds=("vo",))
  files = sorted(ds.version_dir.glob("*.array_record*"))
  before = [f.stat().st_mtime_ns for f in files]
  ds2 = tb.build_datasets(route, tmp_path / "data", kinds=("vo",))
  assert [f.stat().st_mtime_ns for f in files] == before
  assert len(ds2.vo["map_run"]) == 11
  # The route is rendered again, longer: the old build is replaced, not read.
  synthetic_routes.make_route(route, n_map=15, n_query=8, overwrite=True)
  ds3 = tb.build_datasets(route, tmp_path / "data", kinds=("vo",))
  assert len(ds3.vo["map_run"]) == 14


def test_training_runs_are_splits_labelled_by_the_mapping_runs_key_frames(tmp_path):
  route_dir = synthetic_routes.make_route(tmp_path / "route", n_map=16, n_query=8,
                                          n_train=(12, 9))
  ds = tb.build_datasets(route_dir, tmp_path / "data")
  route = Route.open(route_dir)
  runs = ["map_run", "query_run", "train_run_1", "train_run_2"]
  assert sorted(ds.vo) == sorted(ds.places) == runs
  assert [len(ds.vo[r]) for r in runs] == [15, 7, 11, 8]
  assert [len(ds.places[r]) for r in runs] == [16, 8, 12, 9]
  # The classes are the mapping run's key-frames, whatever other runs the route holds.
  tm = ds.topomap
  only_map = keyframes.select_keyframes(Route.open(
      synthetic_routes.make_route(tmp_path / "map_only", n_map=16, n_query=8)))
  np.testing.assert_array_equal(tm.node_frames, only_map.node_frames)
  np.testing.assert_array_equal(tm.node_poses, route.map_run.poses[tm.node_frames])
  for run in ("train_run_1", "train_run_2"):
    trav = route[run]
    nearest = np.linalg.norm(trav.poses[:, None, :2] - tm.node_poses[None, :, :2],
                             axis=-1).argmin(1)
    assert [ds.places[run][i]["label"] for i in range(len(trav))] == nearest.tolist()
    p = trav.poses
    for i in range(len(trav) - 1):
      want = np.asarray(geometry.euler6_encode(geometry.between(p[i], p[i + 1])))
      np.testing.assert_allclose(ds.vo[run][i]["target"], want, atol=1e-5)
      np.testing.assert_array_equal(_decode(ds.vo[run][i]["img_cur"]), trav.load_rgb(i + 1))


def test_spilled_writer_buffer_keeps_order(tmp_path):
  # With a 1 kB writer buffer TFDS spills every example to its temporary buckets (the path a
  # 100,000-frame route takes); the order must survive it.
  route = synthetic_routes.make_route(tmp_path / "route", n_map=30, n_query=6)
  ds = tb.build_datasets(route, tmp_path / "data", kinds=("vo",), shuffle_buffer_bytes=1024)
  frames = [ds.vo["map_run"][i]["frame_cur"] for i in range(29)]
  assert frames == list(range(1, 30))


def test_missing_data_dir(built, tmp_path):
  route_dir, _, _ = built
  with pytest.raises(tb.DataDirError, match="does not exist") as e:
    tb.open_datasets(route_dir, tmp_path / "nowhere")
  assert str(tmp_path / "nowhere") in str(e.value)


def test_data_dir_without_this_route(built, tmp_path):
  route_dir, _, _ = built
  (tmp_path / "empty").mkdir()
  with pytest.raises(tb.DataDirError, match="no build of this route"):
    tb.open_datasets(route_dir, tmp_path / "empty")


def test_data_dir_built_from_another_route(built, tmp_path):
  # Same route name, other poses (e.g. re-rendered with another seed): the build is refused.
  route_dir, data_dir, _ = built
  other = synthetic_routes.make_route(tmp_path / "other", n_map=24, n_query=18, step_m=0.3,
                                      depth=True)
  with pytest.raises(tb.DataDirError, match="built from another route") as e:
    tb.open_datasets(other, data_dir, kinds=("vo",))
  assert str(data_dir) in str(e.value)


def _copy_build(data_dir, tmp_path):
  dst = tmp_path / "copy"
  shutil.copytree(data_dir, dst)
  return dst


def test_truncated_array_record_is_corrupt(built, tmp_path):
  route_dir, data_dir, _ = built
  copy = _copy_build(data_dir, tmp_path)
  shard = sorted((copy / tb.FRAMES_NAME).rglob("*map_run.array_record*"))[0]
  with open(shard, "r+b") as f:
    f.truncate(os.path.getsize(shard) // 2)
  with pytest.raises(tb.DataDirError, match="corrupt") as e:
    tb.open_datasets(route_dir, copy, kinds=("vo",))
  assert shard.name in str(e.value)


def test_interrupted_build_is_never_read(built, tmp_path):
  route_dir, data_dir, _ = built
  copy = _copy_build(data_dir, tmp_path)
  stamp = next((copy / tb.FRAMES_NAME).rglob(tb.STAMP))
  stamp.unlink()
  with pytest.raises(tb.DataDirError, match="interrupted"):
    tb.open_datasets(route_dir, copy)
  # build_datasets repairs it.
  ds = tb.build_datasets(route_dir, copy)
  assert json.loads(stamp.read_text())["files"]
  assert len(ds.places["map_run"]) == 24


def test_corrupt_png_names_the_frame(tmp_path):
  route = synthetic_routes.make_route(tmp_path / "route", n_map=10, n_query=6)
  bad = Route.open(route).map_run.rgb_path(4)
  bad.write_bytes(bad.read_bytes()[:40])
  with pytest.raises(ImageError, match="cannot decode") as e:
    tb.build_datasets(route, tmp_path / "data", kinds=("vo",))
  assert str(bad) in str(e.value)


def test_build_needs_no_network(tmp_path, monkeypatch):
  def refuse(*args, **kwargs):
    raise AssertionError("the TFDS build tried to use the network")
  monkeypatch.setattr(socket.socket, "connect", refuse)
  monkeypatch.setattr(socket, "create_connection", refuse)
  monkeypatch.setattr(socket, "getaddrinfo", refuse)
  route = synthetic_routes.make_route(tmp_path / "route", n_map=8, n_query=5)
  ds = tb.build_datasets(route, tmp_path / "data")
  assert len(ds.vo["query_run"]) == 4 and len(ds.places["query_run"]) == 5


def test_unwritable_data_dir(built, tmp_path):
  route_dir, _, _ = built
  if os.geteuid() == 0:
    # root writes anywhere: a file where the data_dir should be fails for everyone.
    (tmp_path / "file").write_text("")
    bad = tmp_path / "file" / "data"
  else:
    (tmp_path / "ro").mkdir(mode=0o500)
    bad = tmp_path / "ro" / "data"
  with pytest.raises(tb.DataDirError, match="cannot") as e:
    tb.build_datasets(route_dir, bad, kinds=("vo",))
  assert str(bad) in str(e.value)
