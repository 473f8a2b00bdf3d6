"""Bad inputs that end in one line naming the flag or the file and field: no traceback, no hang.

Each CLI runs in-process (its `main(argv)`), except the absl ones, which share one subprocess.
"""

from __future__ import annotations

import json
import os
import pathlib
import signal
import subprocess
import sys

import cv2
import numpy as np
import pytest

from experiments import classical, convert, export_trajectory, fuse, make_routes
from jtopo import configs, launch, topometric
from jtopo import sweep as sweep_lib
from jtopo.data import keyframes
from jtopo.errors import ConfigError, FusionInputError
from tests.conftest import REPO
from tests.synthetic_routes import make_route
from tests.test_convert import _make_cambridge, _make_floc
from tests.test_fuse_cli import FLAGS, _write_inputs

VONET_SMOKE = "experiments/configs/vonet.py:smoke"
LOCNET_SMOKE = "experiments/configs/locnet.py:smoke"


def _one_error_line(capsys) -> str:
  err = capsys.readouterr().err
  lines = [line for line in err.splitlines() if line.strip()]
  assert len(lines) == 1 and lines[0].startswith("error: "), err
  assert "Traceback" not in err
  return lines[0]


@pytest.mark.parametrize("args,expected", [
    (["--length-m", "1e12"], "error: [--length-m]: length_m=1000000000000.0: at most 15000 m"),
    (["--length-m", "1e308"], "error: [--length-m]: length_m=1e+308: at most 15000 m"),
    (["--frames", "1000000000000"],
     "error: [--frames]: frames=1000000000000: at most 100000 frames a run"),
    (["--train-runs", "100000000000000000000"],
     "error: [--train-runs]: train_runs=100000000000000000000: at most 1000 training runs"),
    (["--map-conditions", "clen"], "error: [--map-conditions]: unknown conditions 'clen'"),
])
def test_make_routes_refuses_sizes_it_cannot_render_at_once(tmp_path, capsys, args, expected):
  def too_slow(*_):
    raise TimeoutError("make_routes did not refuse within 30 s")

  previous = signal.signal(signal.SIGALRM, too_slow)
  signal.alarm(30)
  try:
    rc = make_routes.main(["--wad", "freedoom1", "--map", "E1M6", "--out", str(tmp_path / "r"),
                           "--no-progress", *args])
  finally:
    signal.alarm(0)
    signal.signal(signal.SIGALRM, previous)
  assert rc == 2
  assert _one_error_line(capsys).startswith(expected)
  assert not (tmp_path / "r").exists()


def _fuse(d, *args, **files):
  paths = {"odometry": d / "vo.csv", "nodes": d / "nodes.csv", "detections": d / "det.csv",
           **files}
  return fuse.main(["--odometry", str(paths["odometry"]), "--nodes", str(paths["nodes"]),
                    "--detections", str(paths["detections"]), "--out", str(d / "fused.csv"),
                    *args])


def test_fuse_window_longer_than_any_sequence_is_refused(tmp_path, capsys):
  _write_inputs(tmp_path)
  assert _fuse(tmp_path, "--window", "100000", "--stride", "1") == 2
  assert _one_error_line(capsys) == "error: --window: must be in [2, 1024], got 100000"
  assert not (tmp_path / "fused.csv").exists()


def test_fuse_node_and_detection_beyond_float32_name_the_line(tmp_path, capsys):
  _write_inputs(tmp_path)
  lines = (tmp_path / "nodes.csv").read_text().splitlines()
  fields = lines[1].split(",")
  (tmp_path / "far.csv").write_text("\n".join(
      [lines[0], ",".join([fields[0], "1e200", *fields[2:]]), *lines[2:]]) + "\n")
  assert _fuse(tmp_path, *FLAGS, nodes=tmp_path / "far.csv") == 2
  assert _one_error_line(capsys) == (f"error: {tmp_path / 'far.csv'}:2: x_m: 1e200 is beyond "
                                     "1e+08 in magnitude")
  (tmp_path / "metric.csv").write_text("frame,node,probability,x_m,y_m,yaw_rad\n"
                                       "110,110,0.9,0.1,0.0,1e300\n")
  assert _fuse(tmp_path, *FLAGS, detections=tmp_path / "metric.csv") == 2
  assert _one_error_line(capsys) == (f"error: {tmp_path / 'metric.csv'}:2: yaw_rad: 1e300 is "
                                     "beyond 1e+06 in magnitude")
  with pytest.raises(FusionInputError, match=r"\[relative\]: detection 0 is .* beyond 1e\+08 m"):
    topometric.fuse_offline(np.ones((19, 3)), np.zeros((2, 3)),
                            detections=([3], [0], [0.5], [[0.0, 0.0, 1e300]]))


def test_fuse_frame_between_odometry_frames_names_its_neighbours(tmp_path, capsys):
  _write_inputs(tmp_path)
  lines = (tmp_path / "vo.csv").read_text().splitlines()
  (tmp_path / "half.csv").write_text("\n".join(lines[:1] + lines[1::2]) + "\n")
  (tmp_path / "odd.csv").write_text("frame,node,probability\n103,110,0.9\n")
  assert _fuse(tmp_path, *FLAGS, odometry=tmp_path / "half.csv",
               detections=tmp_path / "odd.csv") == 2
  assert _one_error_line(capsys) == (
      f"error: {tmp_path / 'odd.csv'}:2: frame 103 is not in the odometry (42 frames from 100 "
      "to 182, not every frame; the nearest are 102 and 104)")
  with pytest.raises(FusionInputError, match=r"\[frame_index\]: detection 0: 3.7 is not a whole "
                     r"number \(a row index in \[0, 20\)\)"):
    topometric.fuse_offline(np.ones((19, 3)), np.zeros((2, 3)), detections=([3.7], [0], [0.5]))


def _route_json(root: pathlib.Path, **fields):
  meta = json.loads((root / "route.json").read_text())
  meta.update(fields)
  (root / "route.json").write_text(json.dumps(meta))


@pytest.mark.parametrize("field,value,expected", [
    ("intrinsics", "oops", "[intrinsics]: expected an object with fx, fy, cx, cy (or null), "
                           "got str 'oops'"),
    ("intrinsics", {"fx": "1", "fy": 1, "cx": 1, "cy": 1},
     "[intrinsics.fx]: expected a finite focal length in pixels > 0, got '1'"),
    ("metres_per_unit", "x", "[metres_per_unit]: expected a positive number, got 'x'"),
    ("format_version", "1", "[format_version]: expected an integer, got '1'"),
])
def test_classical_on_a_route_json_with_a_field_of_the_wrong_type(tmp_path, capsys, field, value,
                                                                  expected):
  root = make_route(tmp_path / "r", n_map=6, n_query=5)
  _route_json(root, **{field: value})
  assert classical.main(["--route", str(root), "--no-vo"]) == 2
  assert _one_error_line(capsys) == f"error: {root / 'route.json'} {expected}"


def _kitti_sequence(root: pathlib.Path, n: int = 4) -> pathlib.Path:
  (root / "image_0").mkdir(parents=True)
  for i in range(n):
    cv2.imwrite(str(root / "image_0" / f"{i:06d}.png"), np.full((24, 32), 20 * i, np.uint8))
  (root / "poses.txt").write_text("".join(f"1 0 0 0 0 1 0 0 0 0 1 {0.5 * i}\n" for i in range(n)))
  (root / "calib.txt").write_text("P0: 20 0 16 0 0 20 12 0 0 0 1 0\n")
  return root


def test_convert_kitti_times_with_a_word_names_the_line(tmp_path, capsys):
  seq = _kitti_sequence(tmp_path / "seq")
  (seq / "times.txt").write_text("0.0\n0.1\nabc\n0.3\n")
  assert convert.main(["kitti", "--root", str(seq), "--sequence", "00", "--out",
                       str(tmp_path / "out")]) == 2
  assert _one_error_line(capsys) == (f"error: {seq / 'times.txt'}:3: column 1 (timestamp): "
                                     "'abc' is not a number")
  assert not (tmp_path / "out").exists()


def test_convert_cambridge_header_not_utf8_names_the_line(tmp_path, capsys):
  scene = tmp_path / "KingsCollege"
  _make_cambridge(scene, np.eye(3))
  data = (scene / "dataset_train.txt").read_bytes().split(b"\n")
  data[1] = data[1].replace(b"Camera", b"Cam\xe9ra", 1)
  (scene / "dataset_train.txt").write_bytes(b"\n".join(data))
  assert convert.main(["cambridge", "--scene", str(scene), "--out", str(tmp_path / "out")]) == 2
  assert _one_error_line(capsys) == (f"error: {scene / 'dataset_train.txt'}:2: not UTF-8 text "
                                     "(byte 0xE9 at column 15)")


def test_convert_onto_a_folder_names_the_flag(tmp_path, capsys):
  _make_floc(tmp_path / "floc")
  (tmp_path / "out").mkdir()
  (tmp_path / "out" / "keep.txt").write_text("mine")
  assert convert.main(["floc", "--root", str(tmp_path / "floc"), "--out",
                       str(tmp_path / "out")]) == 2
  assert _one_error_line(capsys) == (f"error: {tmp_path / 'out'}: exists and is not empty "
                                     "(pass --overwrite to replace it)")
  assert (tmp_path / "out" / "keep.txt").read_text() == "mine"


def test_sweep_workdir_that_is_a_file_and_a_bad_grid_point(tmp_path):
  a_file = tmp_path / "a_file"
  a_file.write_text("keep")
  with pytest.raises(ConfigError, match=r"a_file \[--workdir\]: is a file, not a folder"):
    sweep_lib.run_sweep(VONET_SMOKE, ["beta=1"], a_file, say=lambda *a: None)
  assert a_file.read_text() == "keep"
  # beta=-1 is refused before beta=1 trains: nothing is written.
  with pytest.raises(ConfigError, match=r"\[beta\]: must be >= 0, got -1.0 \(grid point "
                     r"beta=-1\)"):
    sweep_lib.run_sweep(VONET_SMOKE, ["beta=1,-1"], tmp_path / "sw", say=lambda *a: None)
  assert not (tmp_path / "sw").exists()


def test_predict_vo_empty_batch_and_wrong_channel_count():
  from jtopo import inference, models, pure
  from flax import nnx

  from tests.test_inference import TINY_VONET

  net = models.build_model("vonet", rngs=nnx.Rngs(0), **TINY_VONET)
  model_def, params, model_state = pure.split_model(net, "vo")
  predict = inference.make_predict_vo(model_def)
  state = {"params": params, "model_state": model_state}
  empty = np.zeros((0, 24, 32, 3), np.float32)
  assert predict(state, empty, empty).shape == (0, 4)
  for channels in (1, 4):
    img = np.zeros((1, 24, 32, channels), np.float32)
    with pytest.raises(ValueError, match=rf"predict_vo: img_prev must be RGB images "
                       rf"\[B, H, W, 3\], got {channels} channel\(s\)"):
      predict(state, img, img)


@pytest.mark.parametrize("spec,overrides,workdir,expected", [
    ("experiments/configs/vonet.py:quik", [], "w",
     "error: experiments/configs/vonet.py [config]: get_config('quik'): vonet config takes only "
     "a variant"),
    (LOCNET_SMOKE, ["label_sigma_m=1e-300"], "w",
     "error: [label_sigma_m]: must be 0 (one-hot targets) or at least 0.01 m (key-frames lie "
     "metres apart), got 1e-300"),
    (VONET_SMOKE, [], "a_file", "error: {tmp}/a_file [workdir]: is a file, not a folder"),
    (VONET_SMOKE, ["keyframe_kwargs.min_spacing_m=-3.0"], "w",
     "error: [keyframe_kwargs.min_spacing_m]: must be a finite number >= 0 (metres), got -3.0"),
    (VONET_SMOKE, ["keyframe_kwargs.descriptor_hw=0,0"], "w",
     "error: [keyframe_kwargs.descriptor_hw]: must be (height, width) in pixels, each in "
     "[1, 1024], got (0, 0)"),
])
def test_training_cli_refuses_in_one_line(tmp_path, capsys, spec, overrides, workdir, expected):
  (tmp_path / "a_file").write_text("keep")
  assert launch.execute(spec, overrides, str(tmp_path / workdir)) == 2
  assert _one_error_line(capsys).startswith(expected.format(tmp=tmp_path))
  assert (tmp_path / "a_file").read_text() == "keep" and not (tmp_path / "w").exists()


def test_a_refused_training_run_leaves_no_workdir(tmp_path, capsys):
  wd = tmp_path / "w"
  assert launch.execute(VONET_SMOKE, [f"route={tmp_path / 'no_route'}"], str(wd)) == 2
  assert "no_route" in _one_error_line(capsys)
  assert not wd.exists()
  wd.mkdir()  # a workdir the user made stays
  assert launch.execute(VONET_SMOKE, [f"route={tmp_path / 'no_route'}"], str(wd)) == 2
  assert wd.is_dir()


def test_keyframe_kwargs_are_config_fields_with_the_selection_defaults():
  c = configs.load(VONET_SMOKE, ["keyframe_kwargs.min_spacing_m=3.0"])
  assert c.keyframe_kwargs.min_spacing_m == 3.0
  defaults = {k: tuple(v) if isinstance(v, (list, tuple)) else v
              for k, v in configs.load(VONET_SMOKE).keyframe_kwargs.items()}
  assert defaults == keyframes.SELECTION_DEFAULTS
  import inspect
  sig = inspect.signature(keyframes.select_keyframes).parameters
  assert {k: sig[k].default for k in defaults} == keyframes.SELECTION_DEFAULTS


def test_a_workdir_recorded_with_empty_keyframe_kwargs_resumes_with_the_defaults(tmp_path):
  from jtopo.train import workdir as workdir_lib

  c = configs.load(VONET_SMOKE)
  configs.write_json(c, tmp_path / "config.json")
  recorded = json.loads((tmp_path / "config.json").read_text())
  recorded["keyframe_kwargs"] = {}  # {}: the selection with select_keyframes' defaults
  (tmp_path / "config.json").write_text(json.dumps(recorded))
  assert workdir_lib.read_config(tmp_path)["keyframe_kwargs"] == configs.to_dict(
      c)["keyframe_kwargs"]


def test_export_trajectory_out_under_a_file_and_a_tum_file_as_input(tmp_path, capsys):
  _write_inputs(tmp_path)
  (tmp_path / "a_file").write_text("keep")
  assert export_trajectory.main(["--traj", str(tmp_path / "vo.csv"), "--format", "tum",
                                 "--out", str(tmp_path / "a_file" / "x.tum")]) == 2
  assert _one_error_line(capsys) == (f"error: {tmp_path / 'a_file' / 'x.tum'}: "
                                     f"{tmp_path / 'a_file'} is a file, not a folder")
  assert export_trajectory.main(["--traj", str(tmp_path / "vo.csv"), "--format", "tum",
                                 "--out", str(tmp_path / "fused.tum")]) == 0
  capsys.readouterr()
  assert export_trajectory.main(["--traj", str(tmp_path / "fused.tum"), "--format", "kitti",
                                 "--out", str(tmp_path / "x.txt")]) == 2
  line = _one_error_line(capsys)
  assert line.startswith(f"error: {tmp_path / 'fused.tum'}:2: expected the header "
                         "'frame,timestamp_s,x_m,y_m,yaw_rad', got '0.000000000 0.000000000 ")


def test_absl_clis_without_workdir_or_with_a_bad_grid_point(tmp_path):
  """`experiments.evaluate_nets` and `experiments.sweep` (absl flags: one process each)."""
  env = dict(os.environ, JAX_PLATFORMS="cpu")
  p = subprocess.run([sys.executable, "-m", "experiments.evaluate_nets"], cwd=REPO, env=env,
                     capture_output=True, text=True, timeout=300)
  assert p.returncode == 2 and p.stderr.strip() == (
      "error: --workdir: give at least one trained workdir (repeat --workdir for more)"), p.stderr
  p = subprocess.run([sys.executable, "-m", "experiments.sweep", "--config", VONET_SMOKE,
                      "--sweep", "beta=1,-1", "--workdir", str(tmp_path / "sw")], cwd=REPO,
                     env=env, capture_output=True, text=True, timeout=300)
  assert p.returncode == 2 and p.stderr.strip() == (
      "error: [beta]: must be >= 0, got -1.0 (grid point beta=-1)"), p.stderr
  assert not (tmp_path / "sw").exists()


@pytest.mark.parametrize("overrides,key", [
    (["locnet.beta=-1"], "locnet.beta"),
    (["vo_baselines=deepvo", "baseline_configs.deepvo.learning_rate=0"],
     "baseline_configs.deepvo.learning_rate"),
    (["fusion.delta=2"], "fusion.delta"),
])
def test_topometric_refuses_a_bad_network_config_before_any_network_trains(tmp_path, overrides,
                                                                           key):
  from jtopo import localization

  config = configs.load("experiments/configs/topometric.py:smoke", overrides)
  with pytest.raises(ConfigError) as e:
    localization.run_topometric(config, tmp_path / "w", say=lambda *a: None)
  assert e.value.key == key
  assert not (tmp_path / "w").exists() and not (tmp_path / "networks").exists()
