"""Key-frame selection (paper Section 3.2): spacing, labels, clustering, save/load."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from scipy.spatial.distance import pdist

from jtopo.data import keyframes
from jtopo.data.route import Route, RouteWriter
from jtopo.errors import ArgumentError, RouteError
from tests import synthetic_routes


@pytest.fixture(scope="module")
def loop_route(tmp_path_factory):
  # A route that passes its start again: spacing must hold between laps too.
  root = tmp_path_factory.mktemp("loop") / "route"
  synthetic_routes.make_route(root, n_map=60, n_query=45, step_m=0.3, loop=True)
  return Route.open(root)


@pytest.mark.parametrize("min_spacing_m", [1.0, 2.0])
def test_keyframes_are_min_spacing_apart(loop_route, min_spacing_m):
  tm = keyframes.select_keyframes(loop_route, min_spacing_m=min_spacing_m)
  assert tm.num_nodes >= 3
  assert pdist(tm.node_poses[:, :2]).min() >= min_spacing_m
  # A node is its key-frame's pose on the mapping run.
  np.testing.assert_array_equal(tm.node_poses, loop_route.map_run.poses[tm.node_frames])
  assert tm.hash_table()[1] == tuple(tm.node_poses[1])


def test_every_frame_labelled_with_its_nearest_node(loop_route):
  tm = keyframes.select_keyframes(loop_route)
  for run, trav in loop_route.traversals.items():
    d = np.linalg.norm(trav.poses[:, None, :2] - tm.node_poses[None, :, :2], axis=-1)
    assert tm.labels[run].shape == (len(trav),)
    np.testing.assert_allclose(d[np.arange(len(trav)), tm.labels[run]], d.min(axis=1))
  # Each key-frame is labelled with its own node.
  np.testing.assert_array_equal(tm.labels["map_run"][tm.node_frames], np.arange(tm.num_nodes))


def _write(root, frames, poses):
  with RouteWriter(root, name="custom") as w:
    with w.traversal("map_run") as t:
      for i, (img, p) in enumerate(zip(frames, poses)):
        t.add(img, p, timestamp_s=float(i))
  return Route.open(root)


def test_clusters_break_where_the_view_changes(tmp_path):
  # 20 frames 5 cm apart: the first 10 show scene 0, the last 10 scene 1. With a generous
  # d_th and no spacing constraint, correlation alone must split them into exactly two places.
  poses = [(0.05 * i, 0.0, 0.0) for i in range(20)]
  frames = [synthetic_routes.texture(0.0, 0.0, 0.0, scene=0 if i < 10 else 1) for i in range(20)]
  tm = keyframes.select_keyframes(_write(tmp_path / "r", frames, poses), d_th_m=100.0,
                                  min_spacing_m=0.0)
  assert tm.params["num_clusters"] == 2
  assert tm.node_frames[0] < 10 <= tm.node_frames[1]


def test_clusters_stay_within_d_th(tmp_path):
  # Identical views every 0.25 m: only the distance threshold closes clusters; each holds the
  # frames within 1 m of its first frame: 5 frames, so 20 frames make 4 clusters.
  img = synthetic_routes.texture(0.0, 0.0, 0.0)
  route = _write(tmp_path / "r", [img] * 20, [(0.25 * i, 0.0, 0.0) for i in range(20)])
  tm = keyframes.select_keyframes(route, d_th_m=1.0, min_spacing_m=0.0)
  assert tm.params["num_clusters"] == 4


def test_save_load_round_trip(loop_route):
  tm = keyframes.select_keyframes(loop_route)
  path = tm.save(loop_route.root)
  assert path.name == keyframes.TOPOMAP_JSON
  back = keyframes.TopologicalMap.load(loop_route.root)
  np.testing.assert_array_equal(back.node_poses, tm.node_poses)
  np.testing.assert_array_equal(back.node_frames, tm.node_frames)
  assert back.labels.keys() == tm.labels.keys()
  for run in tm.labels:
    np.testing.assert_array_equal(back.labels[run], tm.labels[run])
  assert back.params == tm.params
  # load_or_select reuses a matching map and reselects when the parameters differ.
  assert keyframes.load_or_select(loop_route).fingerprint == tm.fingerprint
  other = keyframes.load_or_select(loop_route, min_spacing_m=2.5)
  assert other.params["min_spacing_m"] == 2.5
  assert keyframes.TopologicalMap.load(loop_route).params["min_spacing_m"] == 2.5


def test_map_of_another_route_is_refused(tmp_path):
  a = Route.open(synthetic_routes.make_route(tmp_path / "a", n_map=20, n_query=10))
  b = Route.open(synthetic_routes.make_route(tmp_path / "b", n_map=20, n_query=10, step_m=0.3))
  keyframes.select_keyframes(a).save(a.root)
  shutil.copy(a.root / keyframes.TOPOMAP_JSON, b.root / keyframes.TOPOMAP_JSON)
  with pytest.raises(RouteError, match="another route") as e:
    keyframes.TopologicalMap.load(b)
  assert str(b.root / keyframes.TOPOMAP_JSON) in str(e.value)


def test_missing_and_malformed_maps(tmp_path):
  route = Route.open(synthetic_routes.make_route(tmp_path / "r", n_map=12, n_query=8))
  with pytest.raises(RouteError, match="no topological map"):
    keyframes.TopologicalMap.load(route)
  path = route.root / keyframes.TOPOMAP_JSON
  path.write_text("{not json")
  with pytest.raises(RouteError, match="invalid JSON"):
    keyframes.TopologicalMap.load(route)
  tm = keyframes.select_keyframes(route)
  obj = tm.to_json()
  obj["labels"]["query_run"] = obj["labels"]["query_run"][:-1]
  path.write_text(json.dumps(obj))
  with pytest.raises(RouteError, match="labels of run 'query_run'"):
    keyframes.TopologicalMap.load(route)
  del obj["nodes"]
  path.write_text(json.dumps(obj))
  with pytest.raises(RouteError, match="malformed"):
    keyframes.TopologicalMap.load(route)


@pytest.mark.parametrize("kwargs", [{"d_th_m": 0.0}, {"min_spacing_m": -1.0},
                                    {"min_corr": 1.5}])
def test_bad_parameters(loop_route, kwargs):
  with pytest.raises(ArgumentError, match="must be") as e:
    keyframes.select_keyframes(loop_route, **kwargs)
  assert e.value.arg == next(iter(kwargs))
