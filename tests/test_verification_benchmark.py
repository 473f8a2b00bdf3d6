"""`experiments.benchmarks.verification` on a tiny rendered route with depth."""

import json
import math

import numpy as np
import pytest

from experiments.benchmarks import verification
from experiments.configs import vonet
from jtopo import sim


@pytest.fixture(scope="module")
def route():
  return sim.default_route(**dict(vonet.get_config("smoke").route_kwargs), depth=True,
                           progress=False)


def test_the_mapping_run_verifies_against_its_own_key_frames(route):
  row = verification.measure(route.root, "map_run", step=1, far_m=0.0, say=lambda *a: None)
  assert row["frames_tested"] == len(route.map_run)
  # The quarter of the frames nearest their key-frame include the key-frames themselves: the
  # same image and depth, so every one verifies, at the key-frame's pose.
  assert row["power_distance_q1_percent"] == 100.0
  assert 0.0 < row["power_percent"] <= 100.0
  assert row["error_median_m"] < 0.2 and row["error_over_2m_percent"] == 0.0
  assert row["far_tested"] == len(route.map_run)  # far_m 0: every frame has a far candidate
  assert 0.0 <= row["false_percent"] <= 100.0
  for name in ("contrast", "distance"):
    shares = [row[f"power_{name}_{q}_percent"] for q in verification.QUARTILES]
    assert all(math.isnan(s) or 0.0 <= s <= 100.0 for s in shares)


def test_cli_writes_a_row_a_route(route, tmp_path, capsys):
  out = tmp_path / "v.json"
  assert verification.main([str(route.root), "--run", "map_run", "--step", "2",
                            "--json", str(out)]) == 0
  res = json.loads(out.read_text())
  assert res["benchmark"] == "verification" and res["step"] == 2
  assert [r["route"] for r in res["rows"]] == [route.root.name]
  assert res["rows"][0]["frames_tested"] == len(range(0, len(route.map_run), 2))
  assert "power %" in capsys.readouterr().out


def test_bad_input_is_one_line_naming_it(route, tmp_path, capsys):
  missing = tmp_path / "no_route"
  assert verification.main([str(missing), "--json", str(tmp_path / "v.json")]) == 2
  err = capsys.readouterr().err.strip()
  assert err.startswith("error: ") and str(missing) in err and "\n" not in err
  assert verification.main([str(route.root), "--step", "0"]) == 2
  assert "--step" in capsys.readouterr().err
  assert verification.main(["--workdir", str(tmp_path)]) == 2
  assert "no route folders" in capsys.readouterr().err
  assert not (tmp_path / "v.json").exists()
  flat = sim.default_route(**dict(vonet.get_config("smoke").route_kwargs), progress=False)
  assert verification.main([str(flat.root)]) == 2
  err = capsys.readouterr().err
  assert "route.json" in err and "depth" in err


def test_detection_errors_by_offset_from_the_key_frame(tmp_path):
  from jtopo import geometry, poses, topometric
  truth = np.stack([np.arange(8) * 0.5, np.zeros(8), np.zeros(8)], 1)
  nodes = np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0]])
  poses.write_route_csv(tmp_path / "gt.csv", poses.RouteTrajectory(
      np.arange(8), np.arange(8) * 0.1, truth))
  topometric.write_nodes_csv(tmp_path / "nodes.csv", nodes)
  # Every frame against node 0 (its offset is its x): exact poses within 1 m of the key-frame,
  # 0.5 m off beyond; frame 0 against node 1 as well, not verified.
  rel = geometry.between_np(np.repeat(nodes[:1], 8, 0), truth)
  rel[truth[:, 0] >= 1.0, 1] += 0.5
  topometric.write_detections_csv(tmp_path / "places_x_pnp.csv", np.r_[np.arange(8), 0],
                                  np.r_[np.zeros(8, int), 1], np.full(9, 0.5),
                                  np.r_[rel, np.full((1, 3), np.nan)])
  (row,) = verification.detection_errors(tmp_path)
  assert (row["workload"], row["places"], row["verified"]) == (tmp_path.name, "x_pnp", 8)
  assert (row["n_0_1m"], row["n_1_2m"], row["n_2_3m"], row["n_3_4m"]) == (2, 2, 2, 2)
  assert row["error_0_1m"] == pytest.approx(0.0, abs=1e-6)
  for k in ("error_1_2m", "error_2_3m", "error_3_4m"):
    assert row[k] == pytest.approx(0.5, abs=1e-6)
  assert row["wrong_percent"] == 0.0
  # Two of the eight verified a wrong place: one 5 m off, one facing the other way.
  rel[6, 0] += 5.0
  rel[7, 2] += np.pi
  topometric.write_detections_csv(tmp_path / "places_x_pnp.csv", np.arange(8),
                                  np.zeros(8, int), np.full(8, 0.5), rel)
  (row,) = verification.detection_errors(tmp_path)
  assert row["wrong_percent"] == pytest.approx(25.0)


def test_detections_only_reads_the_workloads_and_needs_a_workdir(tmp_path, capsys):
  from jtopo import poses, topometric
  d = tmp_path / "work" / "fusion_workloads" / "w"
  d.mkdir(parents=True)
  poses.write_route_csv(d / "gt.csv", poses.RouteTrajectory(
      np.arange(2), np.arange(2) * 0.1, np.zeros((2, 3))))
  topometric.write_nodes_csv(d / "nodes.csv", np.zeros((1, 3)))
  topometric.write_detections_csv(d / "places_x_pnp.csv", np.arange(2), np.zeros(2, int),
                                  np.full(2, 0.5), np.zeros((2, 3)))
  out = tmp_path / "v.json"
  assert verification.main(["--workdir", str(tmp_path / "work"), "--detections-only",
                            "--json", str(out)]) == 0
  res = json.loads(out.read_text())
  assert res["rows"] == [] and [r["verified"] for r in res["detection_errors"]] == [2]
  assert verification.main(["--detections-only", "--json", str(out)]) == 2
  assert "--detections-only" in capsys.readouterr().err
