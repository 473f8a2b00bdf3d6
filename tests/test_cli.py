"""The command-line entry points end to end on the `smoke` configs (real subprocesses)."""

from __future__ import annotations

import json
import os
import pathlib
import shutil
import subprocess
import sys

import numpy as np
import pytest

from tests import synthetic_routes

REPO = pathlib.Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def route(tmp_path_factory):
  root = tmp_path_factory.mktemp("cli") / "route"
  synthetic_routes.make_route(root, n_map=24, n_query=16, step_m=0.5, hw=(48, 64))
  return root


def _cmd(module, config, workdir, *overrides):
  return [sys.executable, "-m", f"experiments.{module}", "--config", str(config),
          "--workdir", str(workdir), *overrides]


def _run(cmd, timeout=600):
  env = dict(os.environ, PYTHONUNBUFFERED="1")
  return subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=timeout, env=env)


def _steps(workdir) -> list[int]:
  path = pathlib.Path(workdir) / "metrics.jsonl"
  if not path.exists():
    return []
  return [json.loads(l)["step"] for l in path.read_text().splitlines()
          if l.strip() and json.loads(l)["kind"] == "train"]


def test_vonet_smoke_then_rerun_resumes_and_continues_the_step_count(route, tmp_path):
  wd = tmp_path / "vonet"
  cfg = "experiments/configs/vonet.py:smoke"
  r = _run(_cmd("vonet", cfg, wd, f"--config.route={route}"))
  assert r.returncode == 0, r.stderr[-3000:]
  assert "Tables 1-2" in r.stdout and "VONet" in r.stdout
  res = json.loads((wd / "results.json").read_text())
  assert res["train_steps"] == 4 and res["compiles_train_step"] == 1
  assert res["t_err_percent"] >= 0 and res["r_err_deg_per_m"] >= 0 and res["num_segments"] > 0
  assert json.loads((wd / "config.json").read_text())["model"] == "vonet"
  assert (wd / "vo_predictions_query_run.csv").exists()
  # The VO trajectory is a route CSV with the query run's frames and timestamps (fuse, evaluate
  # and export_trajectory read it).
  from jtopo import poses
  traj, truth = (poses.read_route_csv(p) for p in (wd / "vo_trajectory_query_run.csv",
                                                   route / "query_run" / "poses.csv"))
  np.testing.assert_array_equal(traj.frames, truth.frames)
  np.testing.assert_array_equal(traj.timestamps_s, truth.timestamps_s)
  assert _steps(wd) == [1, 2, 3, 4]
  # More steps resume from the last checkpoint (step 4) when the change is allowed.
  r = _run(_cmd("vonet", cfg, wd, f"--config.route={route}", "--config.num_steps=6"))
  assert r.returncode == 2 and "Traceback" not in r.stderr
  assert ("[num_steps]: the checkpoint (step 4) was trained with another config: num_steps "
          "4 -> 6; pass --allow_config_change") in r.stderr
  r = _run(_cmd("vonet", cfg, wd, f"--config.route={route}", "--config.num_steps=6",
                "--allow_config_change"))
  assert r.returncode == 0, r.stderr[-3000:]
  assert "resumed from step 4" in r.stdout
  assert _steps(wd) == [1, 2, 3, 4, 5, 6]
  assert json.loads((wd / "results.json").read_text())["train_steps"] == 6
  assert json.loads((wd / "config.json").read_text())["num_steps"] == 4
  change = json.loads((wd / "config_changes.jsonl").read_text())
  assert change["step"] == 4 and change["changes"] == {"num_steps": [4, 6]}


def test_locnet_smoke(route, tmp_path):
  wd = tmp_path / "locnet"
  r = _run(_cmd("locnet", "experiments/configs/locnet.py:smoke", wd, f"--config.route={route}"))
  assert r.returncode == 0, r.stderr[-3000:]
  assert "Tables 3-4" in r.stdout and "LocNet-121" in r.stdout
  res = json.loads((wd / "results.json").read_text())
  assert res["task"] == "place" and 0.0 <= res["accuracy_1m"] <= 1.0
  assert res["num_frames"] == 16 and res["train_steps"] == 4


def test_locnet_evaluated_later_uses_the_places_it_trained_on(route, tmp_path):
  """`evaluate_nets` on a finished run equals its own evaluation, even after the route's
  key-frames were selected again (the classes are the ones the run trained on)."""
  from jtopo.data import keyframes
  from jtopo.data import route as route_lib

  own = tmp_path / "route"
  shutil.copytree(route, own)
  wd = tmp_path / "locnet"
  r = _run(_cmd("locnet", "experiments/configs/locnet.py:smoke", wd, f"--config.route={own}"))
  assert r.returncode == 0, r.stderr[-3000:]
  trained = json.loads((wd / "results.json").read_text())
  rec = json.loads((wd / "train_route.json").read_text())
  assert rec["route"] == str(own.absolute())
  tm = keyframes.TopologicalMap.load(route_lib.Route.open(own))
  assert np.array_equal(np.asarray(rec["node_poses"]), tm.node_poses)
  # Another key-frame selection on the same route: other nodes, in another number.
  keyframes.select_keyframes(route_lib.Route.open(own), min_spacing_m=3.0).save(own)
  assert keyframes.TopologicalMap.load(route_lib.Route.open(own)).num_nodes != tm.num_nodes
  r = _run([sys.executable, "-m", "experiments.evaluate_nets", "--workdir", str(wd)])
  assert r.returncode == 0, r.stderr[-3000:]
  later = json.loads((wd / f"results_{trained['route_name']}_query_run.json").read_text())
  assert later["accuracy_1m"] == pytest.approx(trained["accuracy_1m"], abs=1e-12)
  assert later["num_places"] == trained["num_places"]
  # The table's last column is the run's training time, carried from its results.json.
  assert later["train_time_s"] == trained["train_time_s"] > 0
  row = [line.split() for line in r.stdout.splitlines() if "LocNet-121" in line.split()]
  assert row and row[0][-1] == f"{trained['train_time_s']:.0f}", r.stdout


# A 90-degree view of 64x48 (the renderer's), for the turned VO pairs.
PINHOLE_64X48 = {"fx": 32.0, "fy": 38.4, "cx": 31.5, "cy": 23.5, "width": 64, "height": 48}


@pytest.fixture(scope="module")
def train_route(tmp_path_factory):
  """The smoke route with two training runs beside the mapping run."""
  root = tmp_path_factory.mktemp("cli") / "train_route"
  synthetic_routes.make_route(root, n_map=24, n_query=16, step_m=0.5, hw=(48, 64),
                              n_train=(20, 18), intrinsics=PINHOLE_64X48)
  return root


TRAIN_RUNS = "--config.train_runs=map_run,train_run_1,train_run_2"


def test_vonet_smoke_on_three_training_runs(train_route, tmp_path):
  wd = tmp_path / "vonet"
  r = _run(_cmd("vonet", "experiments/configs/vonet.py:smoke", wd,
                f"--config.route={train_route}", TRAIN_RUNS, "--config.turn_deg=3"))
  assert r.returncode == 0, r.stderr[-3000:]
  assert json.loads((wd / "config.json").read_text())["turn_deg"] == 3.0
  # The pairs of all three runs (23 + 19 + 17), none from the query run.
  assert "59 training examples of synth:map_run+train_run_1+train_run_2" in r.stdout
  res = json.loads((wd / "results.json").read_text())
  assert res["train_runs"] == ["map_run", "train_run_1", "train_run_2"]
  assert res["eval_run"] == "query_run" and res["train_steps"] == 4
  assert json.loads((wd / "config.json").read_text())["train_runs"] == res["train_runs"]
  r = _run(_cmd("vonet", "experiments/configs/vonet.py:smoke", tmp_path / "bad",
                f"--config.route={train_route}", "--config.train_runs=map_run,train_run_3"))
  assert r.returncode == 2 and "Traceback" not in r.stderr
  assert r.stderr.strip().splitlines() == [
      "error: [train_runs]: the route has no run 'train_run_3' (has ['map_run', 'query_run', "
      "'train_run_1', 'train_run_2'])"]


def test_locnet_smoke_on_three_training_runs(train_route, tmp_path):
  from jtopo.data import keyframes
  from jtopo.data import route as route_lib

  wd = tmp_path / "locnet"
  # With soft targets over the key-frames (`label_sigma_m`).
  r = _run(_cmd("locnet", "experiments/configs/locnet.py:smoke", wd,
                f"--config.route={train_route}", TRAIN_RUNS, "--config.label_sigma_m=0.75"))
  assert r.returncode == 0, r.stderr[-3000:]
  assert "62 training examples of synth:map_run+train_run_1+train_run_2" in r.stdout  # 24+20+18
  res = json.loads((wd / "results.json").read_text())
  assert 0.0 <= res["ece"] <= 1.0 and res["accuracy_2m"] >= res["accuracy_1m"]
  assert 0.0 <= res["accuracy_1m_between"] <= 1.0 and "between_percent" in r.stdout
  assert 0.0 <= res["accuracy_1m_sequence"] <= 1.0 and "sequence_percent" in r.stdout
  # The classes are the mapping run's key-frames.
  tm = keyframes.TopologicalMap.load(route_lib.Route.open(train_route))
  assert res["num_places"] == tm.num_nodes and res["num_frames"] == 16
  rec = json.loads((wd / "train_route.json").read_text())
  np.testing.assert_array_equal(np.asarray(rec["node_poses"]),
                                route_lib.Route.open(train_route).map_run.poses[tm.node_frames])


def test_evaluate_nets_mirror_average_adds_a_row_for_vo_networks(route, tmp_path):
  wd = tmp_path / "vonet"
  r = _run(_cmd("vonet", "experiments/configs/vonet.py:smoke", wd, f"--config.route={route}"))
  assert r.returncode == 0, r.stderr[-3000:]
  r = _run([sys.executable, "-m", "experiments.evaluate_nets", "--workdir", str(wd),
            "--mirror_average"])
  assert r.returncode == 0, r.stderr[-3000:]
  name = json.loads((wd / "results.json").read_text())["route_name"]
  plain = json.loads((wd / f"results_{name}_query_run.json").read_text())
  mirror = json.loads((wd / f"results_{name}_query_run_mirror.json").read_text())
  assert not plain["mirror_average"] and mirror["mirror_average"]
  rows = [line.split()[:3] for line in r.stdout.splitlines() if "VONet" in line.split()[2:3]]
  assert rows == [["-", "-", "VONet"], ["-", "yes", "VONet"]], r.stdout
  p = np.loadtxt(wd / f"vo_predictions_{name}_query_run.csv", delimiter=",", skiprows=1)
  m = np.loadtxt(wd / f"vo_predictions_{name}_query_run_mirror.csv", delimiter=",", skiprows=1)
  assert p.shape == m.shape and not np.allclose(p[:, 1:], m[:, 1:])


def test_conditions_need_the_default_route(route, tmp_path):
  wd = tmp_path / "locnet"
  r = _run(_cmd("locnet", "experiments/configs/locnet.py:smoke", wd, f"--config.route={route}"))
  assert r.returncode == 0, r.stderr[-3000:]
  r = _run([sys.executable, "-m", "experiments.evaluate_nets", "--workdir", str(wd),
            "--conditions", "clean"])
  assert r.returncode == 2
  assert "config.json" in r.stderr and "make_routes" in r.stderr and "Traceback" not in r.stderr



@pytest.fixture(scope="module")
def varied_route(tmp_path_factory):
  """A route whose steps differ in length and turn from frame to frame, so that no constant
  motion predicts its pairs (the smoke route moves one step length along a gentle curve)."""
  from jtopo.data.route import RouteWriter

  root = tmp_path_factory.mktemp("cli") / "varied"
  rng = np.random.default_rng(11)
  with RouteWriter(root, name="varied", source="synthetic") as w:
    for run, n in (("map_run", 12), ("query_run", 8)):
      pose = np.zeros(3)
      with w.traversal(run) as t:
        for i in range(n):
          t.add(synthetic_routes.texture(*pose, hw=(48, 64)), tuple(pose), timestamp_s=0.1 * i)
          step, turn = rng.uniform(0.1, 1.0), rng.uniform(-0.3, 0.3)
          pose = pose + [step * np.cos(pose[2]), step * np.sin(pose[2]), turn]
  return root


def _overfit(config, route, workdir, *flags):
  r = _run([sys.executable, "-m", "experiments.overfit", "--config", config,
            f"--config.route={route}", "--workdir", str(workdir), *flags])
  assert r.returncode == 0, r.stderr[-3000:]
  return r, json.loads((pathlib.Path(workdir) / "overfit.json").read_text())


def test_overfit_check_vonet_learns_four_pairs(varied_route, tmp_path):
  """The tiny VONet fits 4 pairs of different motion in 40 passes (one batch of 4, so that
  BatchNorm's running statistics are the batch's): its eval-mode loss ends below half the
  best constant prediction's (about a quarter of it). Gradient ascent, or targets wired to
  the wrong pairs, stay above it."""
  import jax.numpy as jnp

  from jtopo import geometry
  from jtopo.data import route as route_lib
  from jtopo.train import losses

  r, rec = _overfit("experiments/configs/vonet.py:smoke", varied_route, tmp_path / "vo",
                    "--pairs", "4", "--passes", "40", "--config.model_kwargs.dropout=0",
                    "--config.batch_size=4", "--config.learning_rate=0.002")
  assert "VONet: fits 4 pairs after 40 passes" in r.stdout, r.stdout[-2000:]
  assert [row["pass"] for row in rec["rows"]] == [10, 20, 30, 40] and rec["num_pairs"] == 4
  last = rec["rows"][-1]
  assert rec["fits"] and last["eval_loss"] < 0.5 * last["constant_loss"]
  # The best constant's loss, from the route's first five poses.
  poses = route_lib.Route.open(varied_route)["map_run"].poses[:5]
  target = np.asarray(geometry.euler6_encode(geometry.increments(
      jnp.asarray(poses - poses[0] * [1, 1, 0], jnp.float32))))
  const = np.broadcast_to(np.median(target, axis=0), target.shape)
  expected = float(losses.vo_loss(jnp.asarray(const), jnp.asarray(target), beta=10.0)[0])
  assert last["constant_loss"] == pytest.approx(expected, rel=1e-4)
  assert expected > 0.2  # the pairs differ: a constant is a poor answer


def test_overfit_check_locnet_learns_four_places(route, tmp_path):
  """The tiny LocNet tells 4 images of different places apart in 30 passes: eval-mode
  cross-entropy below half the constant's (log 4 for 4 labels)."""
  r, rec = _overfit("experiments/configs/locnet.py:smoke", route, tmp_path / "places",
                    "--pairs", "4", "--passes", "30", "--spread",
                    "--config.model_kwargs.dropout=0")
  assert "LocNet-121: fits 4 examples after 30 passes" in r.stdout, r.stdout[-2000:]
  last = rec["rows"][-1]
  assert rec["fits"] and last["accuracy"] == 1.0
  assert last["constant_loss"] == pytest.approx(np.log(4), rel=1e-6)  # four places, once each
  assert last["eval_loss"] < 0.5 * last["constant_loss"]


def test_baselines_smoke_deepvo(route, tmp_path):
  wd = tmp_path / "deepvo"
  # With gap-0/2 and reversed training pairs: 24 map frames -> 24 + 2 * 22 pairs.
  r = _run(_cmd("baselines", "experiments/configs/baselines.py:deepvo,smoke", wd,
                f"--config.route={route}", "--config.pair_gaps=(0,2)",
                "--config.pair_reverse=True"))
  assert r.returncode == 0, r.stderr[-3000:]
  assert "68 training examples" in r.stdout
  res = json.loads((wd / "results.json").read_text())
  assert res["method"] == "DeepVO" and res["model"] == "deepvo" and res["train_steps"] == 4
  assert set(res["motion_r2"]) == {"dx", "dy", "dtheta"}


def test_sweep_smoke_two_values(route, tmp_path):
  wd = tmp_path / "sweep"
  r = _run([sys.executable, "-m", "experiments.sweep", "--config",
            "experiments/configs/vonet.py:smoke", "--sweep", "beta=1,100",
            f"--config.route={route}", "--config.num_steps=2", "--workdir", str(wd)])
  assert r.returncode == 0, r.stderr[-3000:]
  sweep = json.loads((wd / "sweep.json").read_text())
  assert [run["overrides"] for run in sweep["runs"]] == [{"beta": "1"}, {"beta": "100"}]
  assert all(run["results"]["train_steps"] == 2 for run in sweep["runs"])
  assert json.loads((wd / "beta-100" / "config.json").read_text())["beta"] == 100.0
  table = r.stdout[r.stdout.rindex("beta  method"):]
  assert len([l for l in table.splitlines() if l.startswith(("1 ", "100 "))]) == 2


def test_turned_pairs_need_the_routes_intrinsics(route, tmp_path):
  r = _run(_cmd("vonet", "experiments/configs/vonet.py:smoke", tmp_path / "vonet",
                f"--config.route={route}", "--config.turn_deg=3"), timeout=300)
  assert r.returncode == 2 and "Traceback" not in r.stderr
  assert r.stderr.strip().splitlines() == [  # before the route's datasets are built
      "error: [turn_deg]: turning the cameras needs the route's pinhole intrinsics (fx, "
      "fy, cx, cy, width, height), got None"]


@pytest.mark.parametrize("override,key", [("--config.batch_szie=2", "batch_szie"),
                                          ("--config.beta=ten", "beta"),
                                          ("--config.model=vonet9", "model"),
                                          ("--config.augmentation.preset=strong",
                                           "augmentation.preset"),
                                          ("--config.lr_schedule=linear", "lr_schedule"),
                                          ("--config.pair_gaps=(-1,)", "pair_gaps"),
                                          ("--config.beta=-1", "beta"),
                                          ("--config.model_kwargs.dropout=1.5",
                                           "model_kwargs.dropout"),
                                          ("--config.image_hw=2,2", "image_hw"),
                                          ("--config.label_sigma_m=0.75", "label_sigma_m"),
                                          ("--config.turn_deg=20", "turn_deg")])
def test_bad_config_prints_the_key_without_traceback(route, tmp_path, override, key):
  r = _run(_cmd("vonet", "experiments/configs/vonet.py:smoke", tmp_path / "bad",
                f"--config.route={route}", override), timeout=300)
  assert r.returncode == 2
  assert f"[{key}]" in r.stderr and "Traceback" not in r.stderr
  assert len([l for l in r.stderr.splitlines() if l.startswith("error:")]) == 1, r.stderr
  assert not (tmp_path / "bad").exists()  # refused before anything is written


@pytest.mark.parametrize("module", ["vonet", "locnet", "baselines", "overfit", "topometric",
                                    "sweep"])
def test_help_lists_config_and_workdir(module):
  r = _run([sys.executable, "-m", f"experiments.{module}", "--help"], timeout=120)
  assert "--config:" in r.stdout and "--workdir:" in r.stdout, r.stdout
