"""No silent wrong result: what would give a plausible but wrong answer is refused, or said.

Each test feeds the real entry point (a CLI's `main`, or the library function it calls) the
input that would mislead it: a TUM round trip, a key-frame cache of other parameters, a route
too short to pair frames, intrinsics no camera has, files that ignore the umask, a Markdown
cell holding `|`, a CRLF document, and flags that do nothing without the flag they need.
"""

from __future__ import annotations

import json
import os
import re
import stat

import numpy as np
import pytest

from jtopo import geometry, poses
from jtopo.data import keyframes
from jtopo.data import route as route_lib
from jtopo.errors import RouteError
from tests import synthetic_routes
from tests.test_reliability_lost_data import _make_kitti_clip


def _curve(n: int = 80) -> np.ndarray:
  """`[n, 3]` SE(2) poses of a drive that turns: x forward, then round to the left."""
  yaw = np.concatenate([np.zeros(n // 2), np.linspace(0, np.pi / 2, n - n // 2)])
  step = np.stack([np.full(n - 1, 0.5), np.zeros(n - 1), np.diff(yaw)], -1)
  return geometry.accumulate_np(step, np.zeros(3))


def _write_route_csv(path, se2):
  poses.write_route_csv(path, poses.RouteTrajectory(np.arange(len(se2)),
                                                    0.1 * np.arange(len(se2)), se2))


# --------------------------------------------------------------------- trajectories

def test_a_tum_round_trip_scores_what_the_route_csvs_score(tmp_path, capsys):
  """export_trajectory writes TUM files z-up; trajectory_error --se2 projects them z-up."""
  from experiments import export_trajectory, trajectory_error
  gt = _curve()
  est = gt.copy()
  est[:, 2] += np.linspace(0, 0.3, len(gt))  # a heading drift...
  est = geometry.accumulate_np(np.column_stack([geometry.increments_np(gt)[:, :2] * 1.1,
                                                np.diff(est[:, 2])]), gt[0])  # ...and scale
  for name, se2 in (("gt", gt), ("est", est)):
    _write_route_csv(tmp_path / f"{name}.csv", se2)
    assert export_trajectory.main(["--traj", str(tmp_path / f"{name}.csv"), "--format", "tum",
                                   "--out", str(tmp_path / f"{name}.tum")]) == 0
  common = ["--lengths", "5,10", "--step", "1", "--decompose"]
  results = {}
  for ext, extra in (("csv", []), ("tum", ["--se2"])):
    out = tmp_path / f"{ext}.json"
    assert trajectory_error.main(["--gt", str(tmp_path / f"gt.{ext}"), "--est",
                                  str(tmp_path / f"est.{ext}"), *common, *extra,
                                  "--json", str(out)]) == 0
    results[ext] = json.loads(out.read_text())
  csv, tum = results["csv"], results["tum"]
  assert tum["axes"] == {"gt": "z_up", "est": "z_up"}
  assert tum["ate_m"] == pytest.approx(csv["ate_m"], abs=1e-4) and csv["ate_m"] > 1.0
  for key in ("true_heading", "true_steps"):
    assert tum[key]["t_err_percent"] == pytest.approx(csv[key]["t_err_percent"], abs=1e-3)
  assert tum["true_steps"]["t_err_percent"] > 1.0


# --------------------------------------------------------------------- key-frames

def test_a_key_frame_cache_of_other_parameters_is_not_reused(tmp_path):
  route = route_lib.Route.open(synthetic_routes.make_route(tmp_path / "r", n_map=40,
                                                           n_query=8, step_m=0.25))
  wide = keyframes.select_keyframes(route, min_spacing_m=3.0)
  wide.save(route.root)
  default = keyframes.select_keyframes(route)
  assert wide.num_nodes < default.num_nodes
  got = keyframes.load_or_select(route)
  assert got.num_nodes == default.num_nodes and got.params["min_spacing_m"] == 1.0
  assert keyframes.TopologicalMap.load(route).num_nodes == default.num_nodes
  # The cache of the parameters asked for is reused.
  assert keyframes.load_or_select(route, min_spacing_m=3.0).num_nodes == wide.num_nodes


# --------------------------------------------------------------------- routes

def test_a_route_too_short_for_two_frames_is_refused(tmp_path, capsys):
  from experiments import make_routes
  out = tmp_path / "r"
  assert make_routes.main(["--wad", "freedoom1", "--map", "E1M6", "--length-m", "0.01",
                           "--size", "64x48", "--out", str(out), "--no-progress"]) == 2
  err = capsys.readouterr().err
  assert err.startswith("error: [--length-m]: length_m=0.01 gives map_run 1 frame(s)")
  assert err.count("\n") == 1 and "every run needs at least 2 frames" in err
  assert not out.exists()


def test_a_kitti_frame_range_of_one_frame_is_refused(tmp_path, capsys):
  from experiments import convert
  _make_kitti_clip(tmp_path / "clip")
  out = tmp_path / "r"
  assert convert.main(["kitti", "--root", str(tmp_path / "clip"), "--sequence", "00",
                       "--frames", "0:1", "--out", str(out)]) == 2
  assert capsys.readouterr().err == (
      f"error: --frames 0:1: selects 1 of the 6 frames of {tmp_path / 'clip' / 'poses.txt'}; "
      "a traversal needs at least 2\n")
  assert not out.exists()


def test_query_frames_without_a_query_sequence_are_refused(tmp_path, capsys):
  from experiments import convert
  _make_kitti_clip(tmp_path / "clip")
  assert convert.main(["kitti", "--root", str(tmp_path / "clip"), "--sequence", "00",
                       "--query-frames", "2:5", "--out", str(tmp_path / "r")]) == 2
  assert capsys.readouterr().err.startswith(
      "error: --query-frames: selects frames of the query run, but no --query-sequence is given")
  assert not (tmp_path / "r").exists()


def test_train_conditions_without_training_runs_are_refused(tmp_path, capsys):
  from experiments import make_routes
  assert make_routes.main(["--wad", "freedoom1", "--map", "E1M6", "--frames", "4",
                           "--train-conditions", "both", "--out", str(tmp_path / "r"),
                           "--no-progress"]) == 2
  assert capsys.readouterr().err == (
      "error: --train-conditions both: sets the conditions of the training runs, and there "
      "are none; pass --train-runs N\n")
  assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("intrinsics,key,message", [
    ({"fx": 0, "fy": 38.4, "cx": 31.5, "cy": 23.5}, "intrinsics.fx", "expected a finite focal "
     "length in pixels > 0, got 0"),
    ({"fx": 32.0, "fy": float("nan"), "cx": 31.5, "cy": 23.5}, "intrinsics.fy", "got nan"),
    ({"fx": 32.0, "fy": 38.4, "cy": 23.5}, "intrinsics.cx", "missing field"),
    ({"fx": 32.0, "fy": 38.4, "cx": 31.5, "cy": 23.5, "width": 0}, "intrinsics.width",
     "a positive integer number of pixels, got 0"),
    ("oops", "intrinsics", "expected an object with fx, fy, cx, cy (or null), got str"),
])
def test_intrinsics_no_camera_has_are_refused(tmp_path, intrinsics, key, message):
  root = synthetic_routes.make_route(tmp_path / "r", n_map=4, n_query=3, hw=(12, 16))
  meta = json.loads((root / "route.json").read_text())
  (root / "route.json").write_text(json.dumps(dict(meta, intrinsics=intrinsics)))
  with pytest.raises(RouteError, match=rf"route.json \[{key}\]: .*{re.escape(message)}"):
    route_lib.Route.open(root)
  with pytest.raises(RouteError, match=rf"\[{key}\]"):
    synthetic_routes.make_route(tmp_path / "r2", n_map=4, n_query=3, hw=(12, 16),
                                intrinsics=intrinsics)
  assert not (tmp_path / "r2").exists()


# --------------------------------------------------------------------- written files

@pytest.fixture
def umask_022():
  old = os.umask(0o022)
  yield
  os.umask(old)


def test_written_trajectories_respect_the_umask_and_symlinks(tmp_path, umask_022):
  from experiments import export_trajectory, trajectory_error
  traj = poses.RouteTrajectory(np.arange(3), 0.1 * np.arange(3), _curve(3))
  poses.write_route_csv(tmp_path / "vo.csv", traj)  # the VO CSVs and fuse's output
  poses.write_kitti(tmp_path / "vo.kitti", geometry.se2_to_se3(traj.poses))
  assert export_trajectory.main(["--traj", str(tmp_path / "vo.csv"), "--format", "tum",
                                 "--out", str(tmp_path / "vo.tum")]) == 0
  trajectory_error.write_json(tmp_path / "r.json", {"ate_m": 0.0})
  for name in ("vo.csv", "vo.kitti", "vo.tum", "r.json"):
    assert stat.S_IMODE(os.stat(tmp_path / name).st_mode) == 0o644, name
  # An output that is a symlink is written through: the link stays, its target changes.
  (tmp_path / "data").mkdir()
  target = tmp_path / "data" / "out.tum"
  target.write_text("old\n")
  os.chmod(target, 0o640)
  os.symlink(target, tmp_path / "link.tum")
  assert export_trajectory.main(["--traj", str(tmp_path / "vo.csv"), "--format", "tum",
                                 "--out", str(tmp_path / "link.tum")]) == 0
  assert os.path.islink(tmp_path / "link.tum")
  assert target.read_text().startswith("# timestamp") and len(poses.read_tum(target)[0]) == 3
  assert stat.S_IMODE(os.stat(target).st_mode) == 0o640  # an existing file keeps its mode


# --------------------------------------------------------------------- reports

def _table5_row(method: str) -> dict:
  m = {"t_err_percent": 78.9, "r_err_deg_per_m": 2.31, "within_1m_percent": 3.0,
       "within_2m_percent": 5.0, "ate_m": 30.0}
  return {"method": method, "metric": m, "topometric": m, "num_frames": 10, "paper_mode": m,
          "improvement_t": 1.0, "accepted_matches": 3}


def test_report_escapes_bars_and_keeps_crlf_line_endings(tmp_path, capsys):
  from experiments import report
  results = tmp_path / "results.json"
  results.write_text(json.dumps({"table5": [_table5_row("VO | LocNet")]}))
  doc = tmp_path / "doc.md"
  doc.write_bytes(b"# Results\r\n<!-- report:table5 -->\r\nold\r\n<!-- /report:table5 -->\r\n"
                  b"after\r\n")
  assert report.main(["table5", str(results), "--update", str(doc)]) == 0
  table = capsys.readouterr().out.splitlines()[2]
  assert table.startswith("| VO \\| LocNet | 78.9 / 2.31 |") and table.count(" | ") == 7
  data = doc.read_bytes()
  assert data.count(b"\r\n") == data.count(b"\n") == 7
  assert data.startswith(b"# Results\r\n<!-- report:table5 -->\r\n| inputs |")
  assert data.endswith(b"<!-- /report:table5 -->\r\nafter\r\n")
