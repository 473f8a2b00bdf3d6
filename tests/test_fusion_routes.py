"""`experiments.benchmarks.fusion_routes` on the fusion inputs of a tiny rendered route."""

import json
import math
import shutil

import numpy as np
import pytest

from experiments import classical
from experiments.benchmarks import fusion_routes
from experiments.configs import vonet
from jtopo import metrics, poses, sim, topometric
from jtopo.train import evaluation


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
  route = sim.default_route(**dict(vonet.get_config("smoke").route_kwargs), depth=True,
                            progress=False)
  out = tmp_path_factory.mktemp("inputs") / "inputs"
  classical.write_fusion_inputs(route, out, say=lambda *a: None)
  return out


def test_oracle_places_are_the_nearest_nodes_and_localize(inputs, tmp_path):
  rows = fusion_routes.evaluate_workload(inputs, tmp_path / "fused", odometry=("orb_rgbd",),
                                         places=("oracle",), modes=("default",))
  assert [(r["odometry"], r["places"]) for r in rows] == [("orb_rgbd", "oracle")]
  gt = poses.read_route_csv(inputs / "gt.csv")
  nodes = topometric.read_nodes_csv(inputs / "nodes.csv")
  det = topometric.read_detections_csv(tmp_path / "fused" / "places_oracle.csv")
  nearest = np.linalg.norm(gt.poses[:, None, :2] - nodes.poses[None, :, :2], axis=2).argmin(1)
  assert list(det.frames) == list(gt.frames)
  assert list(det.nodes) == list(nodes.ids[nearest])
  assert np.all(det.probabilities == fusion_routes.ORACLE_PROBABILITY)
  row = rows[0]
  assert row["default_within_2m_percent"] >= row["vo_within_2m_percent"]
  assert row["default_ate_m"] < row["vo_ate_m"]


def test_rows_hold_the_metrics_of_the_files(inputs, tmp_path):
  rows = fusion_routes.evaluate_workload(inputs, tmp_path / "fused", places=("hog",))
  assert [(r["odometry"], r["places"]) for r in rows] == [("orb_rgbd", "hog"),
                                                           ("truth_scale1.5", "hog")]
  gt = poses.read_route_csv(inputs / "gt.csv").poses
  lengths = evaluation.segment_lengths(float(metrics.trajectory_distances(gt)[-1]))
  for row in rows:
    assert row["frames"] == len(gt) and row["lengths_m"] == list(lengths)
    nodes = topometric.read_nodes_csv(inputs / "nodes.csv").poses
    nearest = np.linalg.norm(gt[:, None, :2] - nodes[None, :, :2], axis=2).min(1)
    assert row["nodes_within_1m_percent"] == pytest.approx(100 * np.mean(nearest <= 1.0))
    vo = poses.read_route_csv(inputs / f"vo_{row['odometry']}.csv").poses
    direct = metrics.kitti_errors(gt, vo, lengths=lengths)
    assert row["vo_t_err_percent"] == pytest.approx(direct.t_err_percent)
    assert row["vo_r_err_deg_per_m"] == pytest.approx(direct.r_err_deg_per_m)
    assert row["vo_ate_m"] == pytest.approx(metrics.ate(gt, vo))
    for mode in fusion_routes.MODES:
      fused = poses.read_route_csv(tmp_path / "fused" / f"{row['odometry']}_hog_{mode}.csv")
      assert len(fused) == len(gt)
      err = np.linalg.norm(fused.poses[:, :2] - gt[:, :2], axis=1)
      assert row[f"{mode}_t_err_percent"] == pytest.approx(
          metrics.kitti_errors(gt, fused.poses, lengths=lengths).t_err_percent)
      assert row[f"{mode}_ate_m"] == pytest.approx(metrics.ate(gt, fused.poses))
      assert row[f"{mode}_within_1m_percent"] == pytest.approx(100 * np.mean(err <= 1.0))
      assert row[f"{mode}_within_2m_percent"] == pytest.approx(100 * np.mean(err <= 2.0))
      assert row[f"{mode}_improvement"] == pytest.approx(
          row["vo_t_err_percent"] / row[f"{mode}_t_err_percent"])
      assert 0 <= row[f"{mode}_matches_used"] <= len(gt)
      assert math.isfinite(row[f"{mode}_r_err_deg_per_m"])


def test_cli_reuses_the_inputs_of_its_workdir(inputs, tmp_path, capsys):
  key = fusion_routes.workload_key("freedoom1", "E1M6", "both", 24)
  shutil.copytree(inputs, tmp_path / "wd" / "fusion_workloads" / key)
  (tmp_path / "wd" / "fusion_workloads" / key / "READY").touch()
  out = tmp_path / "r.json"
  # No route in the workdir: with READY inputs nothing is rendered.
  assert fusion_routes.main(["--maps", "freedoom1:E1M6", "--conditions", "both", "--frames",
                             "24", "--places", "seqslam", "--odometry", "truth_scale1.5",
                             "--workdir", str(tmp_path / "wd"), "--json", str(out)]) == 0
  assert not (tmp_path / "wd" / "routes").exists()
  res = json.loads(out.read_text())
  assert res["benchmark"] == "fusion_routes" and len(res["rows"]) == 1
  row = res["rows"][0]
  assert (row["map"], row["condition"], row["odometry"], row["places"]) == (
      "freedoom1:E1M6", "both", "truth_scale1.5", "seqslam")
  assert row["place_accuracy_1m_percent"] == res["inputs"][key]["places"]["seqslam"][
      "accuracy_1m_percent"]
  table = capsys.readouterr().out
  assert "VO t %" in table and "paper x" in table and "default used" in table
  # An ablation: the same rows with other fusion parameters, recorded in the JSON.
  assert fusion_routes.main(["--maps", "freedoom1:E1M6", "--conditions", "both", "--frames",
                             "24", "--places", "seqslam", "--odometry", "truth_scale1.5",
                             "--workdir", str(tmp_path / "wd"), "--json", str(out),
                             "--set", "odo_robust_scale=inf", "window=16", "stride=4"]) == 0
  ablation = json.loads(out.read_text())
  assert ablation["params"] == ["odo_robust_scale=inf", "window=16", "stride=4"]
  assert ablation["rows"][0]["default_t_err_percent"] != row["default_t_err_percent"]
  assert "odo_robust_scale=inf window=16 stride=4" in capsys.readouterr().out


@pytest.mark.parametrize("argv,message", [
    (["--maps", "freedoom1E1M6"], "error: [--maps]: 'freedoom1E1M6' is not WAD:MAP"),
    (["--conditions", "night"], "error: [--conditions]: unknown condition 'night'"),
    (["--set", "windw=64"], "error: [--set]: expected NAME=VALUE with NAME a FusionParams "
     "field, got 'windw=64'"),
    (["--set", "window=6.5"], "error: [--set]: window: expected an integer, got '6.5'"),
    (["--set", "window=64", "stride=5"], "error: [--set]: stride: must divide window 64"),
])
def test_bad_arguments_are_one_line_errors(argv, message, tmp_path, capsys):
  assert fusion_routes.main([*argv, "--workdir", str(tmp_path), "--json",
                             str(tmp_path / "r.json")]) == 2
  err = capsys.readouterr().err
  assert err.startswith(message) and err.count("\n") == 1
  assert not (tmp_path / "r.json").exists()
