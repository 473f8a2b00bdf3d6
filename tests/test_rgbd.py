"""The RGB-D VONet end to end (`vonet.py:smoke,rgbd`), and the seed rule of every training run.

Real subprocesses of the command-line tools on small synthetic routes with depth, as a user runs
them; the network reads each frame's depth image beside it, through training (mirrored and
turned pairs), evaluation and `jtopo.inference`.
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

import cv2
import numpy as np
import pytest

from jtopo.data.route import RouteWriter
from tests import synthetic_routes

REPO = pathlib.Path(__file__).resolve().parent.parent
# A 90-degree view of 64x48, for the turned pairs.
INTRINSICS = {"fx": 32.0, "fy": 32.0, "cx": 31.5, "cy": 23.5, "width": 64, "height": 48}


@pytest.fixture(scope="module")
def depth_route(tmp_path_factory):
  root = tmp_path_factory.mktemp("rgbd") / "route"
  synthetic_routes.make_route(root, n_map=24, n_query=16, step_m=0.5, hw=(48, 64), depth=True,
                              intrinsics=INTRINSICS)
  return root


@pytest.fixture(scope="module")
def varied_depth_route(tmp_path_factory):
  """Steps of different length and turn, seen by a camera facing a wall whose distance shrinks
  by each step's forward motion: the depth images tell the steps apart."""
  root = tmp_path_factory.mktemp("rgbd") / "varied"
  rng = np.random.default_rng(12)
  cols = np.linspace(-1.0, 1.0, 64)[None, :]
  with RouteWriter(root, name="varied-depth", source="synthetic") as w:
    for run, n in (("map_run", 12), ("query_run", 8)):
      pose, ahead = np.zeros(3), 8.0
      with w.traversal(run, depth=True) as t:
        for i in range(n):
          depth = np.broadcast_to(ahead + 0.5 * cols, (48, 64)).astype(np.float32)
          t.add(synthetic_routes.texture(*pose, hw=(48, 64)), tuple(pose), timestamp_s=0.1 * i,
                depth_m=depth)
          step, turn = rng.uniform(0.1, 1.0), rng.uniform(-0.3, 0.3)
          pose = pose + [step * np.cos(pose[2]), step * np.sin(pose[2]), turn]
          ahead -= 0.5 * step
  return root


def _run(*args, timeout=600):
  env = dict(os.environ, PYTHONUNBUFFERED="1")
  return subprocess.run([sys.executable, "-m", *map(str, args)], cwd=REPO, capture_output=True,
                        text=True, timeout=timeout, env=env)


def _frames_at(route, run: str, hw):
  """The run's images (float in [0, 1]) and depth images (metres) at the network's size, as
  the input pipeline decodes them."""
  h, w = hw
  imgs = np.stack([cv2.resize(run.load_rgb(i), (w, h), interpolation=cv2.INTER_AREA)
                   for i in range(len(run))]).astype(np.float32) / 255.0
  depths = np.stack([cv2.resize(run.load_depth_m(i), (w, h), interpolation=cv2.INTER_NEAREST)
                     for i in range(len(run))]).astype(np.float32)[..., None]
  return imgs, depths


def test_rgbd_vonet_trains_evaluates_and_predicts_with_depth(depth_route, tmp_path):
  import jax

  from jtopo import inference
  from jtopo.data.route import Route

  wd = tmp_path / "rgbd"
  # Mirrored and turned pairs: the depth images are flipped and turned with their images.
  r = _run("experiments.vonet", "--config", "experiments/configs/vonet.py:smoke,rgbd",
           "--workdir", wd, f"--config.route={depth_route}", "--config.pair_mirror=True",
           "--config.turn_deg=4")
  assert r.returncode == 0, r.stderr[-3000:]
  assert "VONet RGB-D" in r.stdout and "Tables 1-2" in r.stdout
  res = json.loads((wd / "results.json").read_text())
  assert res["model"] == "vonet_rgbd" and res["method"] == "VONet RGB-D"
  assert res["train_steps"] == 4 and res["compiles_train_step"] == 1
  assert np.isfinite(res["t_err_percent"])

  net = inference.load(wd)
  assert net.meta["inputs"] == "rgbd"
  assert net.input_keys == ("img_prev", "img_cur", "depth_prev", "depth_cur")
  query = Route.open(depth_route).query_run
  imgs, depths = _frames_at(Route.open(depth_route), query, net.image_hw)
  predict = jax.jit(net.predict_vo)
  pred = np.asarray(predict(net.state, imgs[:-1], imgs[1:], depths[:-1], depths[1:]))
  saved = np.loadtxt(wd / "vo_predictions_query_run.csv", delimiter=",", skiprows=1)
  np.testing.assert_array_equal(saved[:, 0], np.asarray(query.frames)[1:])
  np.testing.assert_allclose(pred, saved[:, 1:], rtol=1e-4, atol=1e-5)
  # The depth is read: other depths, other motion.
  other = np.asarray(predict(net.state, imgs[:-1], imgs[1:], 2 * depths[:-1], depths[1:]))
  assert not np.allclose(other, pred, atol=1e-6)
  with pytest.raises(TypeError, match="4 inputs \\(img_prev, img_cur, depth_prev, depth_cur\\)"):
    net.predict_vo(net.state, imgs[:2], imgs[1:3])

  # A later evaluation reads the depth again, and mirror-averages with it.
  r = _run("experiments.evaluate_nets", "--workdir", wd, "--mirror_average")
  assert r.returncode == 0, r.stderr[-3000:]
  name = res["route_name"]
  later = json.loads((wd / f"results_{name}_query_run.json").read_text())
  assert later["t_err_percent"] == pytest.approx(res["t_err_percent"], rel=1e-6)
  mirrored = np.loadtxt(wd / f"vo_predictions_{name}_query_run_mirror.csv", delimiter=",",
                        skiprows=1)
  flip = lambda x: x[:, :, ::-1]
  want = 0.5 * (pred + np.asarray(predict(net.state, flip(imgs[:-1]), flip(imgs[1:]),
                                          flip(depths[:-1]), flip(depths[1:]))) * [1, -1, -1, 1])
  np.testing.assert_allclose(mirrored[:, 1:], want, rtol=1e-4, atol=1e-5)


def test_rgbd_vonet_needs_a_route_with_depth(tmp_path):
  root = tmp_path / "no_depth"
  synthetic_routes.make_route(root, n_map=12, n_query=8, step_m=0.5, hw=(48, 64))
  wd = tmp_path / "rgbd"
  r = _run("experiments.vonet", "--config", "experiments/configs/vonet.py:smoke,rgbd",
           "--workdir", wd, f"--config.route={root}")
  assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr[-3000:]
  lines = r.stderr.strip().splitlines()
  assert len(lines) == 1 and "depth" in lines[0], r.stderr


def test_overfit_check_rgbd_vonet_learns_four_pairs(varied_depth_route, tmp_path):
  """The tiny RGB-D VONet fits 4 pairs of different motion, with their depth, in 40 passes:
  eval-mode loss below half the best constant prediction's."""
  r = _run("experiments.overfit", "--config", "experiments/configs/vonet.py:smoke,rgbd",
           f"--config.route={varied_depth_route}", "--workdir", tmp_path / "vo", "--pairs", "4",
           "--passes", "40", "--config.model_kwargs.dropout=0", "--config.batch_size=4",
           "--config.learning_rate=0.002")
  assert r.returncode == 0, r.stderr[-3000:]
  rec = json.loads((tmp_path / "vo" / "overfit.json").read_text())
  assert "VONet RGB-D: fits 4 pairs after 40 passes" in r.stdout, r.stdout[-2000:]
  last = rec["rows"][-1]
  assert rec["fits"] and last["eval_loss"] < 0.5 * last["constant_loss"]
  assert last["constant_loss"] > 0.2


def test_a_seed_fixes_the_run_and_another_seed_changes_it(depth_route, tmp_path):
  """Initialisation, data order and augmentation all follow `config.seed`: two runs of one seed
  give the same losses and predictions to the bit, another seed other ones."""
  def run(name, seed):
    wd = tmp_path / name
    r = _run("experiments.vonet", "--config", "experiments/configs/vonet.py:smoke",
             "--workdir", wd, f"--config.route={depth_route}", f"--config.seed={seed}",
             "--config.pair_mirror=True")
    assert r.returncode == 0, r.stderr[-3000:]
    losses = [json.loads(line)["loss"] for line in (wd / "metrics.jsonl").read_text().splitlines()
              if json.loads(line)["kind"] == "train"]
    pred = np.loadtxt(wd / "vo_predictions_query_run.csv", delimiter=",", skiprows=1)
    return losses, pred

  a, b, c = run("a", 0), run("b", 0), run("c", 1)
  assert a[0] == b[0] and np.array_equal(a[1], b[1])
  assert a[0] != c[0] and not np.allclose(a[1], c[1])


def test_main_job_fuses_the_rgbd_vonet_beside_vonet(depth_route, tmp_path):
  """`experiments.topometric` with `--config.vo_baselines=vonet_rgbd`: the RGB-D VONet trains on
  the route's depth and its odometry gets its own Table 5 rows, plain and verified."""
  work = tmp_path / "main"
  proc = _run("experiments.topometric", "--config", "experiments/configs/topometric.py:smoke",
              "--workdir", work, f"--config.vonet.route={depth_route}",
              "--config.vo_baselines=vonet_rgbd", timeout=900)
  assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
  res = json.loads((work / "results.json").read_text())
  methods = [r["method"] for r in res["table5"]]
  assert methods[:2] == ["VONet + LocNet", "VONet RGB-D + LocNet"]
  assert "VONet RGB-D + LocNet, verified" in methods
  assert set(res["networks"]) == {"vonet", "locnet", "vonet_rgbd"}
  rgbd = json.loads((pathlib.Path(res["networks"]["vonet_rgbd"]) / "config.json").read_text())
  assert rgbd["model"] == "vonet_rgbd" and rgbd["route"] == res["route"]
  assert (work / "fuse_inputs_query_run" / "vo_vonet_rgbd.csv").exists()
