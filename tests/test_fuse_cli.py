"""The fusion CLI `python -m experiments.fuse`: round trip on small files and every file error."""

from __future__ import annotations

import dataclasses
import os
import pathlib
import subprocess
import sys

import hypothesis
import hypothesis.strategies as st
import numpy as np
import pytest

from experiments import fuse
from jtopo import poses, topometric
from jtopo.errors import FusionInputError

REPO = pathlib.Path(__file__).resolve().parent.parent
N = 83  # frames in the small odometry file
FLAGS = ["--window", "16", "--stride", "4"]  # a small window: fast to compile


def _truth(n=N):
  out = np.zeros((n, 3))
  for i in range(1, n):
    x, y, t = out[i - 1]
    out[i] = (x + 0.8 * np.cos(t), y + 0.8 * np.sin(t), t + 0.01)
  return out


def _write_inputs(d: pathlib.Path, *, scale=1.05):
  """VO.csv (5 % too long), NODES.csv (every 10th true pose), DET.csv (those frames)."""
  truth = _truth()
  vo = np.zeros_like(truth)
  for i in range(1, N):
    x, y, t = vo[i - 1]
    dt = truth[i, 2] - truth[i - 1, 2]
    vo[i] = (x + 0.8 * scale * np.cos(t), y + 0.8 * scale * np.sin(t), t + dt)
  frames = np.arange(100, 100 + N)  # frame numbers need not start at 0
  poses.write_route_csv(d / "vo.csv", poses.RouteTrajectory(frames, 0.1 * np.arange(N), vo))
  key = np.arange(10, N, 10)
  lines = ["node,x_m,y_m,yaw_rad"] + [f"{100 + k},{truth[k, 0]:.6f},{truth[k, 1]:.6f},"
                                      f"{truth[k, 2]:.6f}" for k in key]
  (d / "nodes.csv").write_text("\n".join(lines) + "\n")
  lines = ["frame,node,probability", "# one confident detection every 10 frames"]
  lines += [f"{100 + k},{100 + k},0.9" for k in key]
  lines += [f"{100 + key[2]},{100 + key[3]},0.1"]  # a second, weak candidate
  (d / "det.csv").write_text("\n".join(lines) + "\n")
  return truth, vo


def _run(d, *extra):
  return fuse.main(["--odometry", str(d / "vo.csv"), "--nodes", str(d / "nodes.csv"),
                    "--detections", str(d / "det.csv"), "--out", str(d / "fused.csv"),
                    *FLAGS, *extra])


@pytest.mark.parametrize("mode", ["default", "paper"])
def test_round_trip(tmp_path, capsys, mode):
  truth, vo = _write_inputs(tmp_path)
  assert _run(tmp_path, "--mode", mode) == 0
  assert "fused 83 poses" in capsys.readouterr().out
  fused = poses.read_route_csv(tmp_path / "fused.csv")
  vo_file = poses.read_route_csv(tmp_path / "vo.csv")
  np.testing.assert_array_equal(fused.frames, vo_file.frames)
  np.testing.assert_allclose(fused.timestamps_s, vo_file.timestamps_s)
  np.testing.assert_allclose(fused.poses[0], vo[0], atol=1e-6)
  err_vo = np.linalg.norm(vo[:, :2] - truth[:, :2], axis=1).max()
  err = np.linalg.norm(fused.poses[:, :2] - truth[:, :2], axis=1).max()
  # The paper mode snaps onto each node. The default mode weighs a match (sigma 1 m) against
  # the odometry's 10 cm a step and removes the scale error gradually through its calibration:
  # on 66 m it takes off part of the drift.
  assert err < (err_vo / 3 if mode == "paper" else 0.8 * err_vo), (err, err_vo)
  # The file holds what the library computes from the same inputs.
  params = topometric.FusionParams(window=16, stride=4)
  node_map = topometric.read_nodes_csv(tmp_path / "nodes.csv")
  det = topometric.read_detections_csv(tmp_path / "det.csv")
  fi, ni, p = topometric.inputs.resolve_detections(det, vo_file.frames, node_map)
  inc = np.asarray(topometric.solver.geometry.increments(vo_file.poses))
  ref = topometric.fuse_offline(inc, node_map.poses, detections=(fi, ni, p),
                                origin=vo_file.poses[0], params=params, mode=mode)
  np.testing.assert_allclose(fused.poses[:, :2], ref.poses[:, :2], atol=5e-5)  # float32 solver


def _expect_error(tmp_path, capsys, needle, *extra):
  assert _run(tmp_path, *extra) == 2
  err = capsys.readouterr().err
  assert err.startswith("error: "), err
  assert needle in err, err
  assert "Traceback" not in err
  assert not (tmp_path / "fused.csv").exists()
  return err


@pytest.mark.parametrize("file,content,needle", [
    ("det.csv", "frame,node,probability\n110,999,0.9\n", "det.csv:2: unknown node id 999"),
    ("det.csv", "frame,node,probability\n110,110,0.9\n5000,110,0.9\n",
     "det.csv:3: frame 5000 is not in the odometry"),
    ("det.csv", "frame,node,probability\n110,110,1.5\n", "det.csv:2: probability 1.5 is outside"),
    ("det.csv", "frame,node,probability\n110,110,-0.2\n", "probability -0.2 is outside [0, 1]"),
    ("det.csv", "frame,node,probability\n110,110,nan\n", "det.csv:2: probability: nan is not"),
    ("det.csv", "frame,node,probability\n110,110\n", "det.csv:2: expected 3 columns"),
    ("det.csv", "frame,node,prob\n", "det.csv:1: expected the header"),
    ("det.csv", "", "det.csv: is empty"),
    ("det.csv", "frame,node,probability\n11.5,110,0.9\n", "frame: '11.5' is not an integer"),
    ("det.csv", "frame,node,probability\n110,abc,0.9\n", "node: 'abc' is not an integer"),
    ("det.csv", "frame,node,probability\n110,110,0.9\n110,110,0.8\n",
     "det.csv:3: frame 110 lists node 110 twice"),
    ("nodes.csv", "node,x_m,y_m,yaw_rad\n1,0,0,0\n1,2,0,0\n", "nodes.csv:3: duplicate node id 1"),
    ("nodes.csv", "node,x_m,y_m,yaw_rad\n1,0,inf,0\n", "nodes.csv:2: y_m: inf is not finite"),
    ("nodes.csv", "node,x_m,y_m,yaw_rad\n", "nodes.csv: contains no nodes"),
    ("nodes.csv", "node,x,y,yaw\n1,0,0,0\n", "nodes.csv:1: expected the header"),
    ("vo.csv", "frame,timestamp_s,x_m,y_m,yaw_rad\n0,0.0,0,0,0\n1,0.1,nan,0,0\n",
     "vo.csv:3"),
    ("vo.csv", "frame,timestamp_s,x_m,y_m,yaw_rad\n0,0.0,0,0,0\n", "needs at least 2 poses"),
])
def test_malformed_files_are_reported(tmp_path, capsys, file, content, needle):
  _write_inputs(tmp_path)
  (tmp_path / file).write_text(content)
  _expect_error(tmp_path, capsys, needle)


def test_missing_file_and_bad_flags(tmp_path, capsys):
  _write_inputs(tmp_path)
  os.remove(tmp_path / "nodes.csv")
  _expect_error(tmp_path, capsys, "nodes.csv [--nodes]: file not found")
  _write_inputs(tmp_path)
  err = _expect_error(tmp_path, capsys, "", "--stride", "5")
  assert err == "error: --stride: must divide window 16, got 5\n"


def test_cli_exits_nonzero_without_traceback(tmp_path):
  _write_inputs(tmp_path)
  (tmp_path / "det.csv").write_text("frame,node,probability\n110,999,0.9\n")
  proc = subprocess.run(
      [sys.executable, "-m", "experiments.fuse", "--odometry", str(tmp_path / "vo.csv"),
       "--nodes", str(tmp_path / "nodes.csv"), "--detections", str(tmp_path / "det.csv"),
       "--out", str(tmp_path / "fused.csv")],
      cwd=REPO, capture_output=True, text=True, timeout=120)
  assert proc.returncode == 2
  assert "unknown node id 999" in proc.stderr and "Traceback" not in proc.stderr


@hypothesis.settings(max_examples=80, deadline=None,
                     suppress_health_check=[hypothesis.HealthCheck.function_scoped_fixture])
@hypothesis.given(body=st.one_of(
    st.text(max_size=120),
    st.lists(st.lists(st.one_of(st.integers(-5, 200).map(str), st.floats().map(str),
                                st.text(max_size=4)), min_size=0, max_size=5),
             max_size=5).map(lambda rows: "\n".join(",".join(r) for r in rows)),
    st.binary(max_size=60).map(lambda b: b.decode("latin-1"))),
    header=st.booleans())
def test_garbage_files_only_raise_fusion_input_errors(tmp_path, body, header):
  nodes = topometric.Nodes(np.array([3, 7]), np.zeros((2, 3)))
  for name, head, reader in (("n.csv", "node,x_m,y_m,yaw_rad", topometric.read_nodes_csv),
                             ("d.csv", "frame,node,probability",
                              topometric.read_detections_csv)):
    path = tmp_path / name
    path.write_bytes(((head + "\n" if header else "") + body).encode("utf-8", "surrogatepass"))
    try:
      out = reader(path)
      if name == "d.csv":
        topometric.inputs.resolve_detections(out, np.arange(50), nodes)
    except FusionInputError:
      continue


@pytest.fixture
def no_fusion(monkeypatch):
  """Fails the test if the fusion runs: path errors must come before any work."""
  def fail(*args, **kwargs):
    raise AssertionError("the fusion ran before the output path was checked")

  monkeypatch.setattr(topometric, "fuse_offline", fail)


@pytest.mark.parametrize("flag,name", [("--odometry", "vo.csv"), ("--nodes", "nodes.csv"),
                                       ("--detections", "det.csv")])
def test_out_that_is_an_input_is_refused(tmp_path, capsys, no_fusion, flag, name):
  _write_inputs(tmp_path)
  before = (tmp_path / name).read_bytes()
  (tmp_path / "sub").mkdir()
  out = tmp_path / "sub" / ".." / name  # another spelling of the same file
  assert fuse.main(["--odometry", str(tmp_path / "vo.csv"), "--nodes", str(tmp_path / "nodes.csv"),
                    "--detections", str(tmp_path / "det.csv"), "--out", str(out), *FLAGS]) == 2
  err = capsys.readouterr().err
  assert err == f"error: {out} [--out]: is also the {flag} input; write the result to another " \
      "file\n"
  assert (tmp_path / name).read_bytes() == before


@pytest.mark.parametrize("case", ["missing_folder", "existing_folder", "under_a_file"])
def test_bad_out_path_is_refused_before_fusing(tmp_path, capsys, no_fusion, case):
  _write_inputs(tmp_path)
  (tmp_path / "folder").mkdir()
  out, message = {
      "missing_folder": (tmp_path / "nope" / "fused.csv",
                         f"the folder {tmp_path / 'nope'} does not exist"),
      "existing_folder": (tmp_path / "folder", "is a directory; give the path of the CSV file"),
      "under_a_file": (tmp_path / "vo.csv" / "fused.csv",
                       f"{tmp_path / 'vo.csv'} is a file, not a folder"),
  }[case]
  assert fuse.main(["--odometry", str(tmp_path / "vo.csv"), "--nodes", str(tmp_path / "nodes.csv"),
                    "--detections", str(tmp_path / "det.csv"), "--out", str(out), *FLAGS]) == 2
  err = capsys.readouterr().err
  assert err.startswith(f"error: {out} [--out]: {message}") and err.count("\n") == 1, err
  assert list((tmp_path / "folder").iterdir()) == []


def test_every_fusion_param_is_a_flag():
  """Each `FusionParams` field has its flag, and the flag's value reaches the params."""
  defaults = topometric.FusionParams()
  parser = fuse.build_parser()
  required = ["--odometry", "v", "--nodes", "n", "--detections", "d", "--out", "o"]
  for f in dataclasses.fields(topometric.FusionParams):
    flag = "--" + f.name.replace("_", "-")
    default = getattr(defaults, f.name)
    assert getattr(parser.parse_args(required), f.name) == default
    if f.metadata.get("choices"):
      value = f.metadata["choices"][-1]
    elif isinstance(default, str):
      value = default
    else:
      value = type(default)(default * 2 + 1)
    args = parser.parse_args(required + [flag, str(value)])
    assert getattr(args, f.name) == value, flag
    assert type(getattr(args, f.name)) is type(default), flag


@pytest.mark.parametrize("flags,message", [
    (["--delta", "nan"], "error: --delta: must be a finite number, got nan\n"),
    (["--reset-m", "-5"], "error: --reset-m: must be in (0, inf), got -5\n"),
    (["--delta", "1.5"], "error: --delta: must be in [0, 1], got 1.5\n"),
    (["--odo-weight-tr", "0"], "error: --odo-weight-tr: must be in (0, inf), got 0\n"),
    (["--filter-init-sigma-m=-inf"], "error: --filter-init-sigma-m: must be in (0, inf), got "
     "-inf\n"),
    (["--window", "1"], "error: --window: must be in [2, 1024], got 1\n"),
])
def test_a_bad_parameter_is_one_line_naming_its_flag(tmp_path, capsys, no_fusion, flags,
                                                     message):
  _write_inputs(tmp_path)
  assert _run(tmp_path, *flags) == 2
  assert capsys.readouterr().err == message
  assert not (tmp_path / "fused.csv").exists()


def test_every_number_flag_refuses_nan(tmp_path, capsys, no_fusion):
  """The message of any field `FusionParams.validate` refuses is spelled with the field's flag."""
  _write_inputs(tmp_path)
  floats = [f for f in dataclasses.fields(topometric.FusionParams) if type(f.default) is float]
  assert len(floats) > 20
  for f in floats:
    flag = "--" + f.name.replace("_", "-")
    assert _run(tmp_path, flag, "nan") == 2, flag
    assert capsys.readouterr().err == f"error: {flag}: must be a finite number, got nan\n"


def test_a_bad_parameter_exits_with_status_2(tmp_path):
  _write_inputs(tmp_path)
  proc = subprocess.run(
      [sys.executable, "-m", "experiments.fuse", "--odometry", str(tmp_path / "vo.csv"),
       "--nodes", str(tmp_path / "nodes.csv"), "--detections", str(tmp_path / "det.csv"),
       "--out", str(tmp_path / "fused.csv"), "--reset-m", "-5"],
      cwd=REPO, capture_output=True, text=True, timeout=120)
  assert proc.returncode == 2
  assert proc.stderr == "error: --reset-m: must be in (0, inf), got -5\n"
  assert not (tmp_path / "fused.csv").exists()


def test_without_detections_the_output_is_the_odometry(tmp_path, capsys):
  _write_inputs(tmp_path)
  (tmp_path / "det.csv").write_text("frame,node,probability\n")
  assert _run(tmp_path) == 0
  assert "(default mode, 0 matches used)" in capsys.readouterr().out
  fused = poses.read_route_csv(tmp_path / "fused.csv")
  vo_file = poses.read_route_csv(tmp_path / "vo.csv")
  np.testing.assert_array_equal(fused.frames, vo_file.frames)
  np.testing.assert_allclose(fused.poses, vo_file.poses, rtol=0, atol=1.5e-6)  # 6 decimals


def test_csv_files_with_a_byte_order_mark_and_int64_ids(tmp_path, capsys):
  truth, vo = _write_inputs(tmp_path)
  big = 2**53 + 1  # above float64's exact integers: ids must be read as integers
  frames = big + np.arange(N)
  poses.write_route_csv(tmp_path / "vo.csv", poses.RouteTrajectory(frames, 0.1 * np.arange(N), vo))
  bom = "\ufeff"  # written by spreadsheet programs
  key = np.arange(10, N, 10)
  (tmp_path / "nodes.csv").write_text(bom + "node,x_m,y_m,yaw_rad\n" + "".join(
      f"{big + k},{truth[k, 0]:.6f},{truth[k, 1]:.6f},{truth[k, 2]:.6f}\n" for k in key),
      encoding="utf-8")
  (tmp_path / "det.csv").write_text(bom + "frame,node,probability\n" + "".join(
      f"{big + k},{big + k},0.9\n" for k in key), encoding="utf-8")
  det = topometric.read_detections_csv(tmp_path / "det.csv")
  assert det.frames.tolist() == (big + key).tolist()
  assert topometric.read_nodes_csv(tmp_path / "nodes.csv").ids.tolist() == (big + key).tolist()
  assert _run(tmp_path) == 0
  assert f"{len(key)} matches used" in capsys.readouterr().out
  assert poses.read_route_csv(tmp_path / "fused.csv").frames.tolist() == frames.tolist()


@pytest.mark.parametrize("text,message", [
    ("100000000000000000000", "is out of range (integers are int64, below 2^63 in magnitude)"),
    ("1e300", "is out of range (integers are int64, below 2^63 in magnitude)"),
])
def test_detection_ids_out_of_range(tmp_path, text, message):
  (tmp_path / "det.csv").write_text(f"frame,node,probability\n{text},3,0.5\n")
  with pytest.raises(FusionInputError) as e:
    topometric.read_detections_csv(tmp_path / "det.csv")
  assert str(e.value) == f"{tmp_path / 'det.csv'}:2: frame: '{text}' {message}"
