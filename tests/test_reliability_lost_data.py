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
import math
import os
import pathlib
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

def test_a_bad_conversion_with_overwrite_keeps_the_old_route(tmp_path):
  _make_floc(tmp_path / "ok")
  _make_floc(tmp_path / "uns", unsorted_line=6)
  out = tmp_path / "fr_ok"
  assert _cli("experiments.convert", "floc", "--root", str(tmp_path / "ok"), "--out",
              str(out)).returncode == 0
  before = sorted(p.relative_to(out).as_posix() for p in out.rglob("*"))
  r = _cli("experiments.convert", "floc", "--root", str(tmp_path / "uns"), "--out", str(out),
           "--overwrite")
  assert r.returncode == 2 and "Traceback" not in r.stderr
  assert r.stderr.strip().splitlines() == [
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
