"""`python -m experiments.classical` on a rendered ViZDoom route."""

import json
import math

import numpy as np
import pytest

from experiments import classical
from experiments.configs import vonet
from jtopo import sim


@pytest.fixture(scope="module")
def route():
  return sim.default_route(**dict(vonet.get_config("smoke").route_kwargs))


def test_mapping_run_against_itself_is_placed_exactly(route):
  # Known answer: every frame of the mapping run matches itself.
  out = classical.run(route, "map_run", say=lambda *a: None)
  rows = {r["method"]: r for r in out["rows"]}
  assert rows["HOG NN"]["accuracy_1m_percent"] == 100.0
  assert rows["SeqSLAM"]["accuracy_1m_percent"] == 100.0
  vo = rows["ORB mono (GT scale, optimistic)"]
  assert math.isfinite(vo["t_err_percent"]) and vo["t_err_percent"] >= 0


def test_cli_writes_json_for_the_query_run(route, tmp_path):
  out = tmp_path / "c.json"
  assert classical.main(["--route", str(route.root), "--no-vo", "--json", str(out)]) == 0
  res = json.loads(out.read_text())
  assert res["run"] == "query_run" and [r["method"] for r in res["rows"]] == ["HOG NN", "SeqSLAM"]
  assert all(0 <= r["accuracy_1m_percent"] <= 100 for r in res["rows"])


def test_missing_route_is_one_line_error(tmp_path, capsys):
  assert classical.main(["--route", str(tmp_path / "nope")]) == 2
  assert "route folder not found" in capsys.readouterr().err


# --- --fuse-inputs ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def depth_route():
  # The smoke route with depth (cached like the default route): a `both` query run.
  return sim.default_route(**dict(vonet.get_config("smoke").route_kwargs), depth=True,
                           progress=False)


@pytest.fixture(scope="module")
def fuse_inputs(depth_route, tmp_path_factory):
  out = tmp_path_factory.mktemp("inputs") / "inputs"
  assert classical.main(["--route", str(depth_route.root), "--fuse-inputs", str(out),
                         "--json", str(out.parent / "summary.json")]) == 0
  return out


def test_fuse_inputs_writes_every_file(fuse_inputs):
  summary = json.loads((fuse_inputs / "inputs.json").read_text())
  assert sorted(p.name for p in fuse_inputs.iterdir()) == sorted(summary["files"]) == sorted([
      "nodes.csv", "gt.csv", "vo_orb_rgbd.csv", "vo_orb_mono.csv", "vo_truth_scale1.5.csv",
      "places_hog.csv", "places_seqslam.csv", "places_hog_frames.csv", "places_hog_pnp.csv",
      "places_seqslam_pnp.csv", "places_hog_frames_pnp.csv", "inputs.json"])
  # --json gets the same summary.
  assert json.loads((fuse_inputs.parent / "summary.json").read_text()) == summary


def test_fuse_inputs_nodes_and_gt_are_the_routes(depth_route, fuse_inputs):
  from jtopo import poses, topometric
  from jtopo.data import keyframes
  tm = keyframes.TopologicalMap.load(depth_route)
  nodes = topometric.read_nodes_csv(fuse_inputs / "nodes.csv")
  assert nodes.ids.tolist() == list(range(tm.num_nodes))
  np.testing.assert_allclose(nodes.poses, tm.node_poses, atol=1e-6)
  gt = poses.read_route_csv(fuse_inputs / "gt.csv")
  q = depth_route.query_run
  assert gt.frames.tolist() == q.frames.tolist()
  np.testing.assert_allclose(gt.timestamps_s, q.trajectory.timestamps_s, atol=1e-6)
  np.testing.assert_allclose(gt.poses, q.poses, atol=1e-6)


@pytest.mark.parametrize("name", ["places_hog.csv", "places_seqslam.csv",
                                  "places_hog_frames.csv"])
def test_fuse_inputs_places_are_top5_probabilities_of_every_frame(depth_route, fuse_inputs,
                                                                   name):
  from jtopo import topometric
  det = topometric.read_detections_csv(fuse_inputs / name)
  frames = depth_route.query_run.frames
  k = min(5, len(topometric.read_nodes_csv(fuse_inputs / "nodes.csv").ids))
  assert det.frames.tolist() == np.repeat(frames, k).tolist()
  p = det.probabilities.reshape(-1, k)
  assert np.all((p >= 0) & (p <= 1)) and np.all(p.sum(1) <= 1 + 1e-5)
  assert np.all(np.diff(p, axis=1) <= 0)  # by decreasing probability
  assert all(len(set(row)) == k for row in det.nodes.reshape(-1, k).tolist())


@pytest.fixture(scope="module")
def clean_inputs(tmp_path_factory):
  # A clean 128x96 query run (the fusion benchmark's frames).
  kw = {**dict(vonet.get_config("smoke").route_kwargs), "size": (128, 96)}
  route = sim.default_route(**kw, depth=True, query_conditions="clean", progress=False)
  out = tmp_path_factory.mktemp("clean_inputs")
  return route, out, classical.write_fusion_inputs(route, out, vo=False, say=lambda *a: None)


@pytest.mark.parametrize("source", ["hog", "hog_frames"])
def test_fuse_inputs_verified_places_hold_the_query_pose(clean_inputs, source):
  """places_<source>_pnp.csv: the recogniser's candidates of every frame and, where ORB + PnP
  against the key-frame's depth (`hog`) or the best-matched mapping frame of the node's place
  (`hog_frames`) verified one, the frame's pose in the node's frame."""
  from jtopo import geometry, topometric
  route, tmp_path, summary = clean_inputs
  det = topometric.read_detections_csv(tmp_path / f"places_{source}_pnp.csv")
  hog = topometric.read_detections_csv(tmp_path / f"places_{source}.csv")
  nodes = topometric.read_nodes_csv(tmp_path / "nodes.csv").poses
  frames = route.query_run.frames
  # Every candidate is there once with its probability; tracking may add nodes at 0.
  got = {(f, n): p for f, n, p in zip(det.frames, det.nodes, det.probabilities)}
  assert len(got) == len(det.frames)
  for f, n, p in zip(hog.frames, hog.nodes, hog.probabilities):
    assert got[(f, n)] == pytest.approx(p)
  ok = np.isfinite(det.relative[:, 0])
  entry = summary["places"][f"{source}_pnp"]
  assert entry["verified_candidates"] == int(ok.sum()) and ok.sum() >= len(frames) // 3
  # The verified poses are the query's true poses, to the accuracy of PnP on 128x96 frames.
  gt = route.query_run.poses[np.searchsorted(frames, det.frames[ok])]
  measured = geometry.compose_np(nodes[det.nodes[ok]], det.relative[ok])
  err = np.linalg.norm(measured[:, :2] - gt[:, :2], axis=1)
  assert np.median(err) < 0.3
  assert entry["verified_error_m_median"] == pytest.approx(float(np.median(err)), abs=1e-4)
  yaw = np.abs(np.asarray(geometry.angle_diff(measured[:, 2], gt[:, 2])))
  assert np.median(yaw) < np.radians(2.0)


def test_fuse_inputs_odometry_starts_at_the_truth(depth_route, fuse_inputs):
  from jtopo import geometry, poses
  gt = depth_route.query_run.poses
  for name in ("vo_orb_rgbd.csv", "vo_orb_mono.csv", "vo_truth_scale1.5.csv"):
    vo = poses.read_route_csv(fuse_inputs / name)
    assert vo.frames.tolist() == depth_route.query_run.frames.tolist(), name
    np.testing.assert_allclose(vo.poses[0], gt[0], atol=1e-5, err_msg=name)
  # The synthetic failure: translation x1.5, yaw noise of about 0.01 rad a step.
  vo = poses.read_route_csv(fuse_inputs / "vo_truth_scale1.5.csv")
  inc, true = (np.asarray(geometry.increments(p), np.float64) for p in (vo.poses, gt))
  step = np.linalg.norm(true[:, :2], axis=1)
  moving = step > 0.05
  np.testing.assert_allclose(np.linalg.norm(inc[moving, :2], axis=1), 1.5 * step[moving],
                             rtol=1e-3)
  noise = np.asarray(geometry.angle_diff(inc[:, 2], true[:, 2]))
  assert 0.003 < np.std(noise) < 0.03 and np.max(np.abs(noise)) < 0.05


def test_fuse_inputs_summary_states_the_quality(depth_route, fuse_inputs):
  summary = json.loads((fuse_inputs / "inputs.json").read_text())
  assert summary["route"] == str(depth_route.root) and summary["run"] == "query_run"
  assert summary["conditions"]["monsters"] is True  # the `both` query conditions
  assert summary["frames"] == len(depth_route.query_run)
  assert sorted(summary["places"]) == ["hog", "hog_frames", "hog_frames_pnp", "hog_pnp",
                                      "seqslam", "seqslam_pnp"]
  for row in summary["places"].values():
    assert 0 <= row["accuracy_1m_percent"] <= 100
  assert sorted(summary["odometry"]) == ["orb_mono", "orb_rgbd", "truth_scale1.5"]
  for row in summary["odometry"].values():
    assert math.isfinite(row["ate_m"]) and row["ate_m"] >= 0


def test_fuse_inputs_into_a_file_is_one_line_error(depth_route, tmp_path, capsys):
  target = tmp_path / "taken"
  target.write_text("keep me\n")
  assert classical.main(["--route", str(depth_route.root), "--fuse-inputs", str(target)]) == 2
  err = capsys.readouterr().err
  assert err == f"error: {target}: exists and is not a folder (--fuse-inputs needs a folder)\n"
  assert target.read_text() == "keep me\n"
