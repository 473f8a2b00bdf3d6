"""Nothing already written is lost: bad input is refused before an existing file is replaced.

  * a conversion onto an existing route (`--overwrite`) with bad input keeps the old route, and
    a new conversion with bad input never leaves a route marked complete; the error names the
    input file and line;
  * `evaluate_nets` on two routes of the same name keeps both results;
  * `classical --json` onto one of the route's files is refused;
  * a rerun of a finished (or resumed) training run keeps its whole training time;
  * a TFDS `data_dir` holding another route's build is refused, never rebuilt;
  * a resume with another config is refused even without `config.json`.
"""

from __future__ import annotations

import json
import os
import pathlib
import shutil
import subprocess
import sys

import cv2
import numpy as np
import pytest

from jtopo import geometry
from jtopo.data import convert
from jtopo.data import route as route_lib
from jtopo.errors import PoseFileError
from tests import synthetic_routes

REPO = pathlib.Path(__file__).resolve().parent.parent


def _cli(*args, timeout=300):
  env = dict(os.environ, PYTHONUNBUFFERED="1")
  return subprocess.run([sys.executable, "-m", *args], cwd=REPO, capture_output=True,
                        text=True, timeout=timeout, env=env)


def _gray(i: int, hw=(12, 16)) -> np.ndarray:
  return np.full(hw, 10 * i, np.uint8)


def _make_floc(root: pathlib.Path, unsorted_line: int | None = None) -> None:
  """A FLOC-like layout of 8 nodes a run; `unsorted_line` (1-based line of `map_run`'s
  nodes.csv) gets a timestamp before the one above it."""
  for run in ("map_run", "query_run"):
    (root / run / "images").mkdir(parents=True)
    lines = [",".join(convert.FLOC_HEADER)]
    for i in range(8):
      q = geometry.rotation_to_quat(geometry.se2_to_se3(np.array([0.0, 0.0, 0.1 * i]),
                                                        "z_up")[:3, :3], "wxyz")
      name = f"images/{i:04d}.png"
      cv2.imwrite(str(root / run / name), _gray(i))
      t = 0.5 * i
      if run == "map_run" and unsorted_line == i + 2:
        t = 0.5 * (i - 1) - 0.1
      lines.append(f"{name},{t:.3f},{1.0 * i},0.0,0.0," + ",".join(f"{v:.9f}" for v in q))
    (root / run / "nodes.csv").write_text("\n".join(lines) + "\n")


def _make_kitti_clip(root: pathlib.Path, n: int = 6, times: list[str] | None = None) -> None:
  """A flat KITTI clip: image_0/, poses.txt (straight ahead), calib.txt, times.txt."""
  (root / "image_0").mkdir(parents=True)
  rows = []
  for i in range(n):
    cv2.imwrite(str(root / "image_0" / f"{i:06d}.png"), _gray(i))
    T = np.eye(4)[:3]
    T[2, 3] = 0.5 * i
    rows.append(" ".join(f"{v:.6e}" for v in T.reshape(-1)))
  (root / "poses.txt").write_text("\n".join(rows) + "\n")
  p = "8.0 0 7.5 0 0 8.0 5.5 0 0 0 1 0"
  (root / "calib.txt").write_text("\n".join(f"P{k}: {p}" for k in range(4)) + "\n")
  times = times or [f"{0.1 * i:.6e}" for i in range(n)]
  (root / "times.txt").write_text("\n".join(times) + "\n")


# ------------------------------------------------------------------------ conversions

def test_a_bad_conversion_with_overwrite_keeps_the_old_route(tmp_path, capsys):
  from experiments import convert as convert_cli
  _make_floc(tmp_path / "ok")
  _make_floc(tmp_path / "uns", unsorted_line=6)
  out = tmp_path / "fr_ok"
  assert convert_cli.main(["floc", "--root", str(tmp_path / "ok"), "--out", str(out)]) == 0
  capsys.readouterr()
  before = sorted(p.relative_to(out).as_posix() for p in out.rglob("*"))
  assert convert_cli.main(["floc", "--root", str(tmp_path / "uns"), "--out", str(out),
                           "--overwrite"]) == 2
  assert capsys.readouterr().err.splitlines() == [
      f"error: {tmp_path / 'uns' / 'map_run' / 'nodes.csv'}:6: unsorted timestamp_s: 1.4 after "
      "1.5 (must be strictly increasing)"]
  # The old route opens as before, and nothing is left beside it.
  assert len(route_lib.Route.open(out).map_run) == 8
  assert sorted(p.relative_to(out).as_posix() for p in out.rglob("*")) == before
  assert sorted(p.name for p in tmp_path.iterdir()) == ["fr_ok", "ok", "uns"]


def test_a_kitti_conversion_with_a_nan_timestamp_keeps_the_old_route(tmp_path):
  _make_kitti_clip(tmp_path / "ok")
  _make_kitti_clip(tmp_path / "nan", times=["0.0", "0.1", "nan", "0.3", "0.4", "0.5"])
  out = tmp_path / "route"
  convert.convert_kitti(tmp_path / "ok", None, out)
  with pytest.raises(PoseFileError, match=r"nan/times.txt:3: column 1 \(timestamp\): nan is "
                     "not finite"):
    convert.convert_kitti(tmp_path / "nan", None, out, overwrite=True)
  assert len(route_lib.Route.open(out).map_run) == 6


def test_a_bad_new_conversion_names_the_input_line_and_leaves_no_complete_route(tmp_path):
  _make_floc(tmp_path / "uns", unsorted_line=6)
  out = tmp_path / "fr_new"
  with pytest.raises(PoseFileError, match=r"uns/map_run/nodes.csv:6: unsorted timestamp_s"):
    convert.convert_floc(tmp_path / "uns", out)
  assert not (out / "route.json").exists() or not json.loads(
      (out / "route.json").read_text())["complete"]


def test_a_route_writer_never_marks_unsorted_timestamps_complete(tmp_path):
  """The writer itself refuses what `Route.open` would refuse, so a finished route opens."""
  with pytest.raises(PoseFileError, match=r"map_run/poses.csv \(frame 2\): timestamp 0.05 "
                     r"after 0.1 \(must be strictly increasing\)"):
    with route_lib.RouteWriter(tmp_path / "r", name="r") as w:
      with w.traversal("map_run") as t:
        for i, stamp in enumerate((0.0, 0.1, 0.05)):
          t.add(np.zeros((4, 4, 3), np.uint8), (i, 0.0, 0.0), timestamp_s=stamp)
  assert not json.loads((tmp_path / "r" / "route.json").read_text())["complete"]


# ------------------------------------------------------------------------ training runs

LOCNET = "experiments/configs/locnet.py:smoke"


def _route(root, *, n_map: int = 24, source: str | None = None):
  """A synthetic route named `synth` (every one of them: like routes of one map and seed);
  `source` replaces its `route.json` source (another map)."""
  synthetic_routes.make_route(root, n_map=n_map, n_query=16, step_m=0.5, hw=(32, 32))
  if source is not None:
    meta = json.loads((root / "route.json").read_text())
    (root / "route.json").write_text(json.dumps(dict(meta, source=source)))
  return root


def _config(route, **overrides):
  from jtopo import configs
  return configs.load(LOCNET, [f"route={route}", "progress=False"] +
                      [f"{k}={v}" for k, v in overrides.items()])


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
  """A LocNet trained 4 smoke steps on a synthetic route: `(route, workdir, results)`."""
  from jtopo.train import loop
  base = tmp_path_factory.mktemp("trained")
  route = _route(base / "a")
  workdir = base / "w_loc1"
  results = loop.train_and_evaluate(_config(route), workdir)
  return route, workdir, results


def test_evaluations_on_two_routes_of_one_name_keep_both_results(trained, tmp_path):
  from jtopo.train import reevaluation
  _, workdir, _ = trained
  a = reevaluation.evaluate_workdir(workdir, route=_route(tmp_path / "A", n_map=20))
  b = reevaluation.evaluate_workdir(workdir, route=_route(tmp_path / "B", n_map=28))
  assert a["route_name"] == b["route_name"] == "synth" and a["tag"] != b["tag"]
  for r, folder in ((a, "A"), (b, "B")):
    saved = json.loads((workdir / f"results_{r['tag']}.json").read_text())
    assert saved["route"] == str(tmp_path / folder)
    assert (workdir / f"place_predictions_{r['tag']}.csv").exists()


def test_a_place_network_on_a_route_of_another_map_is_refused(trained, tmp_path):
  from jtopo.errors import ConfigError
  from jtopo.train import reevaluation
  _, workdir, _ = trained
  other = _route(tmp_path / "other", source="vizdoom:freedoom1/E1M5")
  with pytest.raises(ConfigError, match=r"other/route.json \[source\]: is a route of "
                     r"'vizdoom:freedoom1/E1M5', but the place network's classes are key-frames "
                     r"of 'synthetic'"):
    reevaluation.evaluate_workdir(workdir, route=other)
  assert not list(workdir.glob("results_synth-*_query_run.json")) or all(
      json.loads(p.read_text())["route"] != str(other) for p in workdir.glob("results_*.json"))


def test_evaluate_nets_on_a_run_trained_on_says_so(trained):
  """The training route keeps the plain tag `<name>_<run>`."""
  _, workdir, _ = trained
  r = _cli("experiments.evaluate_nets", "--workdir", str(workdir), "--run", "map_run")
  assert r.returncode == 0, r.stderr[-2000:]
  assert ("warning: synth_map_run: map_run is a run the network trained on (train_runs "
          "map_run): its scores are training scores") in r.stderr
  assert (workdir / "results_synth_map_run.json").exists()


def test_a_rerun_and_a_resume_keep_the_whole_training_time(trained, tmp_path):
  from jtopo.train import loop
  route, workdir, first = trained
  assert first["train_time_s"] > 0
  wd = tmp_path / "w"
  shutil.copytree(workdir, wd)
  again = loop.train_and_evaluate(_config(route), wd)  # already trained: evaluates only
  assert again["train_steps"] == 4
  assert again["train_time_s"] == pytest.approx(first["train_time_s"])
  assert json.loads((wd / "results.json").read_text())["train_time_s"] == pytest.approx(
      first["train_time_s"])
  more = loop.train_and_evaluate(_config(route, num_steps=6), wd, allow_config_change=True)
  assert more["train_steps"] == 6 and more["train_time_s"] > first["train_time_s"]


def test_a_resume_without_config_json_is_checked_against_the_checkpoint(trained, tmp_path):
  from jtopo.errors import ConfigError
  from jtopo.train import loop
  route, workdir, _ = trained
  wd = tmp_path / "w"
  shutil.copytree(workdir, wd)
  (wd / "config.json").unlink()
  with pytest.raises(ConfigError, match=r"checkpoints/4/meta \[batch_size\]: the checkpoint "
                     r"\(step 4\) was trained with another config: batch_size 4 -> 2, "
                     r"learning_rate 0.01 -> 0.1; rerun with the recorded values"):
    loop.train_and_evaluate(_config(route, batch_size=2, learning_rate=0.1, num_steps=9), wd)
  assert not (wd / "config.json").exists()


def test_a_data_dir_holding_another_routes_build_is_refused_and_kept(trained, tmp_path):
  from jtopo.data import tfds_builders
  from jtopo.errors import DataDirError
  route, _, _ = trained
  data_dir = route.parent / f"{route.name}.tfds"
  other = _route(tmp_path / "other", n_map=20)
  with pytest.raises(DataDirError, match=r"jtopo_build.json \[route_dir\]: holds the build of "
                     rf"another route \({route}\); give this route \({other}\) its own data_dir"):
    tfds_builders.build_datasets(other, data_dir, kinds=("places",))
  # The build is still the first route's.
  assert len(tfds_builders.open_datasets(route, data_dir, kinds=("places",)).frames["map_run"]) \
      == 24


# ------------------------------------------------------------------------ outputs

@pytest.mark.parametrize("target", ["route.json", "topomap.json", "map_run/poses.csv"])
def test_classical_json_onto_a_file_of_the_route_is_refused(tmp_path, capsys, target):
  from experiments import classical
  route = synthetic_routes.make_route(tmp_path / "R", n_map=6, n_query=4, hw=(12, 16))
  (route / "topomap.json").write_text("{}\n")
  before = (route / target).read_bytes()
  assert classical.main(["--route", str(route), "--no-vo", "--json", str(route / target)]) == 2
  err = capsys.readouterr().err
  assert err.count("\n") == 1 and err.startswith(f"error: {route / target} [--json]: ")
  assert (route / target).read_bytes() == before
  route_lib.Route.open(route)
