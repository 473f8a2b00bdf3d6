"""The route simulator (`jtopo.sim`): both runs, poses from the engine, determinism, the CLI."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from jtopo import sim
from jtopo.data import augment
from jtopo.data import route as route_lib
from jtopo.errors import ConfigError, RouteError
from jtopo.sim import render
from jtopo.sim import wad as sim_wad

REPO = pathlib.Path(__file__).resolve().parent.parent
SIZE = (64, 48)


@pytest.fixture(scope="module")
def depth_route(tmp_path_factory):
  """40 mapping frames at 64x48 with depth; the query run with monsters and dusk light."""
  out = tmp_path_factory.mktemp("doom") / "depth"
  return sim.make_route(out, frames=40, size=SIZE, depth=True, seed=3,
                        query_conditions="both", progress=False)


@pytest.fixture(scope="module")
def clean_route(tmp_path_factory):
  """No depth, a clean query run: frames can be compared with fresh renders."""
  out = tmp_path_factory.mktemp("doom") / "clean"
  return sim.make_route(out, frames=30, size=SIZE, depth=False, seed=5,
                        query_conditions="clean", progress=False)


@pytest.fixture(scope="module")
def train_route(tmp_path_factory):
  """8 mapping frames, the query run with `both`, and two training runs of random conditions."""
  out = tmp_path_factory.mktemp("doom") / "train"
  return sim.make_route(out, **TRAIN_ROUTE)


TRAIN_ROUTE = dict(frames=8, size=SIZE, seed=7, query_conditions="both", train_runs=2,
                   progress=False)


def _digest(root: pathlib.Path) -> dict[str, str]:
  return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
          for p in sorted(root.rglob("*")) if p.is_file()}


def test_both_runs_decode_with_depth(depth_route):
  route = route_lib.Route.open(depth_route.root, validate_images=True)
  assert list(route.traversals) == ["map_run", "query_run"]
  assert len(route.map_run) == 40
  assert len(route.query_run) >= 30
  for t in (route.map_run, route.query_run):
    assert t.has_depth and t.image_size == SIZE
    d = t.load_depth_m(len(t) // 2)
    valid = d[d > 0]
    # Planar depth of walls a few metres away: within the calibrated range.
    assert valid.size > 0.5 * d.size
    assert 0.4 < valid.min() and valid.max() < 35.0
  assert route.intrinsics == {"fx": 32.0, "fy": 38.4, "cx": 31.5, "cy": 23.5, "width": 64,
                              "height": 48}
  assert route.metres_per_unit == pytest.approx(1 / 32)
  q = route.meta["runs"]["query_run"]
  assert q["conditions"]["monsters"] and q["conditions"]["fog_m"]
  assert not route.meta["runs"]["map_run"]["conditions"]["monsters"]


def test_clean_route_has_no_depth(clean_route):
  assert not clean_route.map_run.has_depth and not clean_route.query_run.has_depth
  assert not (clean_route.map_run.root / "depth").exists()


def test_poses_match_the_engine(clean_route):
  """Teleporting a fresh camera to each recorded pose reports that pose and shows that frame."""
  t = clean_route.map_run
  mpu = clean_route.metres_per_unit
  renders = []
  assert clean_route.meta["renderer"]["open_doors"]
  with sim.DoomCamera("freedoom2", "MAP01", size=SIZE, open_doors=True) as cam:
    for i in range(len(t)):
      x, y, yaw = t.poses[i]
      target = (int(round(x / mpu)), int(round(y / mpu)), math.degrees(yaw))
      # Recorded positions are whole map units (warp truncates): exact in the CSV's 6 digits.
      assert abs(x / mpu - target[0]) < 1e-3 and abs(y / mpu - target[1]) < 1e-3
      cap = cam.capture(*target)
      assert sim.pose_error(cap, target) is None
      assert cap.pose_units[0] * mpu == pytest.approx(x, abs=1e-6)
      assert cap.pose_units[1] * mpu == pytest.approx(y, abs=1e-6)
      renders.append(cap.rgb.astype(np.int16))
  stored = [t.load_rgb(i).astype(np.int16) for i in range(len(t))]
  diff = np.array([[np.abs(r - s).mean() for r in renders] for s in stored])
  # Same pose, same picture: most frames agree to the bit (animated textures and flickering
  # lights differ a little), and every frame is closer to its own pose's render than to any
  # other frame's.
  assert np.median(np.diag(diff)) < 0.1
  assert np.all(np.argmin(diff, axis=1) == np.arange(len(t)))


def test_a_turned_view_is_the_engines_view_turned(clean_route):
  """`augment.turn_view` (the VO pairs' turn augmentation) against the engine: the view from a
  recorded pose turned by a few degrees matches the frame the engine renders there, at the
  angle the engine reports, better than the unturned view, the opposite turn, or a turn 20 %
  too short or too long (the 90-degree view's homography, not a shift)."""
  size = (128, 96)
  intr = sim.camera.doom_intrinsics(*size)
  mpu = clean_route.metres_per_unit
  with sim.DoomCamera("freedoom2", "MAP01", size=size, open_doors=True) as cam:
    for i in (0, len(clean_route.map_run) // 2):
      x, y, yaw = clean_route.map_run.poses[i]
      xu, yu = int(round(x / mpu)), int(round(y / mpu))
      base = cam.capture(xu, yu, math.degrees(yaw))
      img = base.rgb.astype(np.float32) / 255.0
      for turn_deg in (4.0, -6.0):
        cap = cam.capture(xu, yu, base.pose_units[2] + turn_deg)
        seen = cap.rgb.astype(np.float32) / 255.0
        turn = math.radians(cap.pose_units[2] - base.pose_units[2])
        inner = slice(16, 112)  # the columns both views see
        err = {f: np.abs(augment.turn_view(img, f * turn, intr) - seen)[:, inner].mean()
               for f in (-1.0, 0.0, 0.8, 1.0, 1.2)}
        assert min(err, key=err.get) == 1.0, (i, turn_deg, err)
        assert err[1.0] < 0.75 * err[0.0], (i, turn_deg, err)


def test_a_turned_depth_image_is_the_engines_depth_turned(clean_route):
  """`augment.turn_depth` against the engine: the depth buffer from a recorded pose turned by
  a few degrees matches the one the engine renders there (mean relative error) better than the
  unturned depth, or than the depth only moved with the view (the homography without the change of optical
  axis, which is wrong by up to 10 % at the image's sides)."""
  size = (128, 96)
  intr = sim.camera.doom_intrinsics(*size)
  mpu = clean_route.metres_per_unit
  with sim.DoomCamera("freedoom2", "MAP01", size=size, open_doors=True, depth=True) as cam:
    for i in (0, len(clean_route.map_run) // 2):
      x, y, yaw = clean_route.map_run.poses[i]
      xu, yu = int(round(x / mpu)), int(round(y / mpu))
      base = cam.capture(xu, yu, math.degrees(yaw))
      for turn_deg in (6.0, -8.0):
        cap = cam.capture(xu, yu, base.pose_units[2] + turn_deg)
        turn = math.radians(cap.pose_units[2] - base.pose_units[2])
        inner = slice(20, 108)  # the columns both views see
        seen = cap.depth_m[:, inner]
        def err(d):
          d = d[:, inner]
          ok = (d > 0) & (seen > 0)
          return float(np.mean(np.abs(d[ok] - seen[ok]) / seen[ok]))
        turned = err(augment.turn_depth(base.depth_m, turn, intr))
        moved = err(augment.turn_view(base.depth_m, turn, intr))
        unturned = err(base.depth_m)
        assert turned < 0.03, (i, turn_deg, turned)
        # Measured: 0.019-0.021 turned, 0.036-0.047 moved, 0.043-0.070 unturned (the 8-bit
        # depth buffer's levels, 0.22 m apart, are the floor).
        assert turned < 0.75 * moved and turned < 0.6 * unturned, (turned, moved, unturned)


def test_runs_cover_the_same_route(depth_route):
  m, q = depth_route.map_run.poses, depth_route.query_run.poses
  d = np.linalg.norm(q[:, None, :2] - m[None, :, :2], axis=-1).min(1)
  assert d.max() < 1.5  # every query frame is near the mapped route ...
  assert d.mean() > 0.02  # ... but not on it: the lateral offset
  # Both runs walk the same stretch: their path lengths agree.
  lm = np.linalg.norm(np.diff(m[:, :2], axis=0), axis=1).sum()
  lq = np.linalg.norm(np.diff(q[:, :2], axis=0), axis=1).sum()
  assert lq == pytest.approx(lm, rel=0.25)
  spacing_m = lm / (len(m) - 1)
  spacing_q = lq / (len(q) - 1)
  assert spacing_q < 0.9 * spacing_m  # different frame spacing


def test_query_jitter_is_smooth():
  """Heading jitter and lateral offset are correlated over metres, not white per frame."""
  plan = sim.plan_route("freedoom2", "MAP01", seed=0)
  poses, s = sim.run_trajectory(plan, sim.QUERY_RUN, 40 / sim.METRES_PER_UNIT,
                                np.random.default_rng(0))
  ref_xy, ref_yaw, _ = plan.at(s)
  jitter = np.angle(np.exp(1j * (poses[:, 2] - ref_yaw)))
  # Robust spread (the few frames turning in place at a dead end would dominate a std).
  spread = 1.4826 * np.median(np.abs(jitter - np.median(jitter)))
  assert spread > np.deg2rad(2.0)  # the query run does look around ...
  turn = np.abs(np.angle(np.exp(1j * np.diff(poses[:, 2]))))
  # ... smoothly: white jitter of this size turns ~6 degrees between frames (measured with
  # correlation_m=0.02), a walker's correlated jitter under 1.
  assert np.median(turn) < np.deg2rad(2.0)
  normal = np.stack([-np.sin(ref_yaw), np.cos(ref_yaw)], -1)
  lateral = np.sum((poses[:, :2] - ref_xy) * normal, axis=1) * sim.METRES_PER_UNIT
  assert np.std(lateral) > 0.2  # metres off the mapped line (white noise: 0.06 m)
  # White noise changes by ~1.1 std from frame to frame; a walker's offset barely moves.
  assert np.median(np.abs(np.diff(lateral))) < 0.1 * np.std(lateral)


def test_same_seed_same_bytes(tmp_path):
  kw = dict(frames=12, size=SIZE, depth=True, seed=11, query_conditions="both",
            progress=False)
  a = sim.make_route(tmp_path / "a", **kw)
  b = sim.make_route(tmp_path / "b", **kw)
  c = sim.make_route(tmp_path / "c", **{**kw, "seed": 12})
  da, db = _digest(a.root), _digest(b.root)
  assert len(da) > 40 and da == db
  assert _digest(c.root) != da


def test_training_runs_render_the_same_bytes_and_leave_the_other_runs_alone(train_route,
                                                                             tmp_path):
  again = sim.make_route(tmp_path / "again", **TRAIN_ROUTE)
  da = _digest(train_route.root)
  assert len([k for k in da if k.startswith("train_run_2/rgb/")]) >= 5
  assert _digest(again.root) == da
  # Without training runs: the same mapping and query runs, byte for byte, and nothing of the
  # training runs in route.json.
  plain = sim.make_route(tmp_path / "plain", **{**TRAIN_ROUTE, "train_runs": 0})
  assert list(plain.traversals) == ["map_run", "query_run"] and plain.train_run_names == []
  assert "train_runs" not in plain.meta["renderer"]
  assert set(plain.meta["runs"]) == {"map_run", "query_run"}
  dp = _digest(plain.root)
  assert {k: v for k, v in da.items() if not k.startswith("train_run_")
          and k != route_lib.ROUTE_JSON} == {k: v for k, v in dp.items()
                                              if k != route_lib.ROUTE_JSON}


def test_training_runs_are_recorded_in_route_json(train_route):
  route = route_lib.Route.open(train_route.root, validate_images=True)
  assert list(route.traversals) == ["map_run", "query_run", "train_run_1", "train_run_2"]
  assert route.train_run_names == ["train_run_1", "train_run_2"]
  renderer = route.meta["renderer"]
  assert renderer["train_runs"] == 2 and renderer["train_conditions"] == "random"
  seeds = set()
  for k, name in enumerate(route.train_run_names, 1):
    rec = route.meta["runs"][name]
    seed, spec, cond = sim.train_run_settings(7, k)
    assert rec["seed"] == seed == sim.train_run_seed(7, k)
    assert rec["spec"] == dataclasses.asdict(spec)
    assert sim.Conditions(**{**rec["conditions"], "color": tuple(rec["conditions"]["color"]),
                             "fog_color": tuple(rec["conditions"]["fog_color"])}) == cond
    assert rec["stats"]["frames"] == len(route[name])
    seeds.add(seed)
    # The run moves as its spec says: its mean frame spacing (m) and frame interval (s).
    t = route[name]
    steps = np.linalg.norm(np.diff(t.poses[:, :2], axis=0), axis=1)
    assert steps.mean() == pytest.approx(spec.spacing_m, rel=0.3)
    assert np.median(np.diff(t.trajectory.timestamps_s)) == pytest.approx(
        spec.tics_per_frame / sim.TICRATE, abs=1e-5)  # poses.csv keeps 6 digits
  # Every run renders with a seed of its own (the mapping and query runs: 2 s and 2 s + 1).
  assert len(seeds) == 2 and not seeds & {14, 15}


def test_query_run_is_none_of_the_training_runs(train_route):
  q = train_route.query_run.poses
  for name in train_route.train_run_names:
    t = train_route[name].poses
    assert len(t) != len(q) or not np.allclose(t, q, atol=1e-3)
    # Another walk of the same stretch: near the query run, not on it.
    d = np.linalg.norm(q[:, None, :2] - t[None, :, :2], axis=-1).min(1)
    assert d.max() < 2.0 and d.mean() > 0.02


def test_random_training_settings_cover_the_mapping_and_query_runs():
  draws = [sim.train_run_settings(0, k) for k in range(1, 301)]
  assert len({s for s, _, _ in draws}) == 300
  specs = [spec for _, spec, _ in draws]
  spacing = np.array([s.spacing_m for s in specs])
  for values, (lo, hi), inside in (
      (spacing, sim.TRAIN_STEP_M, (sim.MAP_RUN.spacing_m, sim.QUERY_RUN.spacing_m)),
      ([s.lateral_std_m for s in specs], sim.TRAIN_LATERAL_STD_M, (0.0, 0.35)),
      ([s.heading_std_deg for s in specs], sim.TRAIN_HEADING_STD_DEG, (0.0, 6.0)),
      ([s.speed_jitter for s in specs], sim.TRAIN_SPEED_JITTER, (0.0, 0.15))):
    values = np.asarray(values)
    assert lo - 1e-3 <= values.min() and values.max() <= hi + 1e-3
    assert values.min() < min(inside) + 0.1 * (hi - lo)  # spread over the whole range,
    assert values.max() > max(inside)  # past both runs' values
  assert {s.tics_per_frame for s in specs} == {5, 6}
  conds = [c for _, _, c in draws]
  dusk = sim.CONDITIONS["both"]
  assert 0.35 < np.mean([c.monsters for c in conds]) < 0.65
  assert sim.Conditions() in conds  # some runs are clean ...
  bright = [c.brightness for c in conds if c.brightness != 1.0]
  fog = [c.fog_m for c in conds if c.fog_m is not None]
  noise = [c.noise_std for c in conds if c.noise_std > 0]
  assert min(bright) < dusk.brightness < max(bright)  # ... others darker than dusk,
  assert min(fog) < dusk.fog_m < max(fog)  # foggier, noisier
  assert max(noise) > dusk.noise_std
  assert any(c.monsters and c.fog_m and c.brightness < 1 and c.noise_std for c in conds)
  # A named condition replaces the draw for every run and leaves the motion as drawn.
  for name in ("clean", "light"):
    fixed = [sim.train_run_settings(0, k, name) for k in range(1, 6)]
    assert all(c == sim.CONDITIONS[name] for _, _, c in fixed)
    assert [spec for _, spec, _ in fixed] == specs[:5]


def test_bad_training_run_settings_are_refused_before_rendering(tmp_path):
  with pytest.raises(ConfigError, match=r"unknown train conditions 'rain'; valid names: "
                     r"random, clean, monsters, light, both") as e:
    sim.make_route(tmp_path / "r", train_runs=2, train_conditions="rain", progress=False)
  assert e.value.key == "train_conditions"
  for bad in (-1, 1.5, True, "2"):
    with pytest.raises(ConfigError, match=r"must be a non-negative integer") as e:
      sim.make_route(tmp_path / "r", train_runs=bad, progress=False)
    assert e.value.key == "train_runs"
  assert not (tmp_path / "r").exists()


def test_training_run_labels_come_from_their_true_poses(train_route, tmp_path):
  """Places: each frame's label is its nearest key-frame, all key-frames from `map_run`; VO:
  each pair's target is the true motion between its poses."""
  from jtopo import geometry
  from jtopo.data import tfds_builders

  root = tmp_path / "route"
  shutil.copytree(train_route.root, root)
  ds = tfds_builders.build_datasets(root, tmp_path / "data")
  route = route_lib.Route.open(root)
  tm = ds.topomap
  assert tm.params["map_run"] == "map_run"
  np.testing.assert_array_equal(tm.node_poses, route.map_run.poses[tm.node_frames])
  for name in route.train_run_names:
    t = route[name]
    dist = np.linalg.norm(t.poses[:, None, :2] - tm.node_poses[None, :, :2], axis=-1)
    places = ds.places[name]
    assert len(places) == len(t)
    for i in range(len(t)):
      ex = places[i]
      assert ex["label"] == np.argmin(dist[i])
      assert ex["node_distance_m"] == pytest.approx(dist[i].min(), abs=1e-5)
      np.testing.assert_array_equal(ex["pose"], t.poses[i])
    pairs = ds.vo[name]
    assert len(pairs) == len(t) - 1
    for i in range(len(pairs)):
      want = geometry.euler6_encode(geometry.between(t.poses[i], t.poses[i + 1]))
      np.testing.assert_allclose(pairs[i]["target"], np.asarray(want), atol=1e-5)


def test_unknown_names_list_the_valid_ones(tmp_path):
  with pytest.raises(ConfigError, match=r"unknown map 'MAP99'.*MAP01.*MAP32"):
    sim.make_route(tmp_path / "r", map_name="MAP99", progress=False)
  with pytest.raises(ConfigError, match=r"unknown wad 'doom3'.*freedoom1, freedoom2"):
    sim.make_route(tmp_path / "r", wad="doom3", progress=False)
  with pytest.raises(ConfigError, match=r"unknown conditions 'rain'.*clean"):
    sim.make_route(tmp_path / "r", query_conditions="rain", progress=False)
  with pytest.raises(ConfigError, match="4:3"):
    sim.make_route(tmp_path / "r", size="100x100", progress=False)
  assert not (tmp_path / "r").exists()


def test_existing_route_is_not_overwritten(clean_route):
  with pytest.raises(RouteError, match="overwrite"):
    sim.make_route(clean_route.root, frames=5, size=SIZE, progress=False)


def test_default_route_is_cached(tmp_path, monkeypatch):
  kw = dict(frames=8, size=SIZE, seed=1, query_conditions="clean", cache_dir=tmp_path,
            progress=False)
  renders = []
  make_route = render.make_route
  monkeypatch.setattr(render, "make_route", lambda out, spec, **k: renders.append(spec) or
                      make_route(out, spec, **k))
  a = sim.default_route(**kw)
  stamp = (a.root / route_lib.ROUTE_JSON).stat().st_mtime_ns
  b = sim.default_route(**kw)
  assert len(renders) == 1  # opened, not rendered again
  assert (b.root / route_lib.ROUTE_JSON).stat().st_mtime_ns == stamp
  assert a.root == b.root and a.root.parent == tmp_path
  c = sim.default_route(**{**kw, "seed": 2})
  assert len(renders) == 2 and renders[1].seed == 2
  assert c.root != a.root  # the key names every setting
  # Without training runs the key holds only the route's other settings; with them, their
  # settings join the key.
  clean = sim.CONDITIONS["clean"]
  assert a.root.name == sim.route_key(
      wad=sim.DEFAULT_MAP[0], map_name=sim.DEFAULT_MAP[1], frames=8, length_m=None,
      size=SIZE, depth=False, seed=1, query_conditions=clean, map_conditions=clean,
      open_doors=True)
  d = sim.default_route(**kw, train_runs=1)
  assert len(renders) == 3 and d.root not in (a.root, c.root)
  assert d.train_run_names == ["train_run_1"]
  np.testing.assert_array_equal(d.query_run.poses, a.query_run.poses)
  e = sim.default_route(**kw, train_runs=1, train_conditions="clean")
  assert len(renders) == 4 and e.root != d.root
  assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def test_default_route_renders_the_training_runs_a_config_names(tmp_path, monkeypatch):
  from jtopo import configs
  from jtopo.train import input_pipeline

  monkeypatch.setenv("JTOPO_ROUTES", str(tmp_path))
  spec = str(REPO / "experiments/configs/vonet.py") + ":smoke"
  config = configs.load(spec, ["route_kwargs.frames=6", "train_runs=map_run,train_run_2"])
  route = input_pipeline.resolve_route(config)
  assert route.root.parent == tmp_path
  assert route.train_run_names == ["train_run_1", "train_run_2"]
  assert route.meta["renderer"]["train_conditions"] == "random"
  plain = input_pipeline.resolve_route(configs.load(spec, ["route_kwargs.frames=6"]))
  assert plain.train_run_names == [] and plain.root != route.root


def test_cli_end_to_end(tmp_path):
  env = {**os.environ, "PYTHONPATH": str(REPO)}
  out = tmp_path / "cli"
  r = subprocess.run([sys.executable, "-m", "experiments.make_routes", "--out", str(out),
                      "--frames", "10", "--size", "64x48", "--depth", "--seed", "4",
                      "--conditions", "light"], cwd=REPO, env=env, capture_output=True,
                     text=True, timeout=120)
  assert r.returncode == 0, r.stderr
  route = route_lib.Route.open(out, validate_images=True)
  assert len(route.map_run) == 10 and route.map_run.has_depth
  assert route.meta["runs"]["query_run"]["conditions"]["fog_m"] is not None
  bad = subprocess.run([sys.executable, "-m", "experiments.make_routes", "--out",
                        str(tmp_path / "bad"), "--map", "MAP99"], cwd=REPO, env=env,
                       capture_output=True, text=True, timeout=120)
  assert bad.returncode != 0
  assert "unknown map 'MAP99'" in bad.stderr and "Traceback" not in bad.stderr


def test_cli_training_runs(tmp_path):
  out = tmp_path / "cli"
  r = subprocess.run([sys.executable, "-m", "experiments.make_routes", "--out", str(out),
                      "--frames", "6", "--size", "64x48", "--seed", "4", "--conditions",
                      "clean", "--train-runs", "2", "--train-conditions", "light",
                      "--no-progress"], cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)},
                     capture_output=True, text=True, timeout=180)
  assert r.returncode == 0, r.stderr
  route = route_lib.Route.open(out, validate_images=True)
  assert route.train_run_names == ["train_run_1", "train_run_2"]
  for name in route.train_run_names:
    assert f"{name} {len(route[name])} frames" in r.stdout
    assert route.meta["runs"][name]["conditions"] == json.loads(json.dumps(
        sim.CONDITIONS["light"].as_dict()))
    # Dusk light and fog: the bright parts of the clean mapping run's frames are dimmed.
    bright = lambda t: np.mean([np.percentile(t.load_rgb(i), 99) for i in range(len(t))])
    assert bright(route[name]) < 0.8 * bright(route.map_run)


def test_pose_error_names_what_is_wrong():
  good = sim.Capture(rgb=np.zeros((2, 2, 3), np.uint8), depth_m=None,
                     pose_units=(10.0, 20.0, 90.0), z_units=0.0, view_height_units=41.0,
                     camera_z_units=41.0, tic=3, monsters_visible=None)
  assert sim.pose_error(good, (10, 20, 90.01), [0.0, 16.0]) is None
  cases = [
      (dict(pose_units=(11.0, 20.0, 90.0)), "camera at (11.00, 20.00) instead of (10, 20)"),
      (dict(pose_units=(10.0, 20.0, 91.0)), "heading 91.000 deg instead of 90.000"),
      (dict(view_height_units=4.0), "eye height 4.0 units"),  # grabbed too soon after a warp
      (dict(camera_z_units=20.0), "camera at z=20.0"),  # a closing door clips the view
      (dict(z_units=56.0, camera_z_units=97.0), "feet at z=56.0, not on a floor"),  # a lift
  ]
  for change, msg in cases:
    bad = dataclasses.replace(good, **change)
    assert msg in sim.pose_error(bad, (10, 20, 90.0), [0.0, 16.0])


class _ScriptedCamera:
  """Stands in for `DoomCamera`: each capture or settle returns the next scripted change of a
  good capture, and records which call it was."""

  def __init__(self, good: sim.Capture, script):
    self.good, self.script, self.calls = good, list(script), []

  def capture(self, x, y, angle, tics=sim.SETTLE_TICS):
    self.calls.append(("capture", tics))
    return self._next()

  def settle(self, tics=sim.SETTLE_TICS):
    self.calls.append(("settle", tics))
    return self._next()

  def _next(self):
    return dataclasses.replace(self.good, **self.script.pop(0))


def test_capture_frames_retries_then_refuses():
  """The capture loop rendering and `survey_map` share: a camera pushed away is sent again, one
  still rising is given time, and a frame is refused after 4 more tries."""
  geom = sim.load_map("freedoom2", "MAP01", open_doors=True)
  fs = sim.free_space(geom)
  x, y = (int(v) for v in geom.player_start[:2])
  floor = sim.floors_under(geom, fs, x, y)[0]
  good = sim.Capture(rgb=np.zeros((2, 2, 3), np.uint8), depth_m=None,
                     pose_units=(float(x), float(y), 90.0), z_units=floor,
                     view_height_units=41.0, camera_z_units=floor + 41.0, tic=0,
                     monsters_visible=None)
  poses = np.array([[x, y, math.pi / 2]] * 3, np.float64)
  away = dict(pose_units=(x + 5.0, float(y), 90.0))
  rising = dict(view_height_units=30.0)
  cam = _ScriptedCamera(good, [{}, away, away, away, away, away, rising, {}])
  got = [(k, reason) for k, _, reason in sim.capture_frames(cam, geom, fs, poses,
                                                            tics_per_frame=6)]
  assert [k for k, _ in got] == [0, 1, 2]
  assert got[0][1] is None and got[2][1] is None
  assert got[1][1].startswith(f"camera at ({x + 5}.00")
  assert cam.calls == [("capture", 6),  # frame 0: right the first time
                       ("capture", 6), *[("capture", sim.SETTLE_TICS)] * 4,  # sent again
                       ("capture", 6), ("settle", sim.SETTLE_TICS)]  # given time
  stop = threading.Event()
  stop.set()
  assert list(sim.capture_frames(cam, geom, fs, poses, stop=stop)) == []


def test_route_spec_holds_the_defaults_of_both_entry_points(tmp_path):
  # make_route renders `RouteSpec()`, default_route `DEFAULT_ROUTE`: the same but for the map.
  assert dataclasses.replace(sim.DEFAULT_ROUTE, wad="freedoom2",
                             map_name="MAP01") == sim.RouteSpec()
  assert (sim.DEFAULT_ROUTE.wad, sim.DEFAULT_ROUTE.map_name) == sim.DEFAULT_MAP
  checked = sim.RouteSpec(map_name="map01", size="64x48").checked()
  assert checked.map_name == "MAP01" and checked.size == (64, 48)
  assert checked.query_conditions == sim.CONDITIONS["both"] and checked.checked() == checked
  assert checked.train_conditions == "random"
  # Motion other than the standard runs' is part of the cache key; the standard runs are not.
  spec = sim.RouteSpec(frames=8, size=SIZE)
  slow = dataclasses.replace(sim.QUERY_RUN, speed_mps=1.0)
  assert spec.replace(query_run=slow).cache_key() != spec.cache_key()
  assert spec.replace(query_run=sim.QUERY_RUN).cache_key() == spec.cache_key()
  with pytest.raises(TypeError, match="frame"):
    sim.make_route(tmp_path / "r", frame=8, progress=False)  # not a RouteSpec field
  fast = dataclasses.replace(sim.MAP_RUN, tics_per_frame=2)
  with pytest.raises(ConfigError, match="tics_per_frame=2: at least 3") as e:
    sim.make_route(tmp_path / "r", map_run=fast, progress=False)
  assert e.value.key == "tics_per_frame"
  assert not (tmp_path / "r").exists()


def test_open_doors_wad(tmp_path):
  """The doors-open map differs from the shipped one only in door ceilings and specials."""
  shipped = sim.load_map("freedoom2", "MAP01")
  opened = sim.load_map("freedoom2", "MAP01", open_doors=True)
  changed = np.nonzero(shipped.ceiling != opened.ceiling)[0]
  assert len(changed) >= 3
  # Closed doors (ceiling on the floor) become passable; nothing else moves.
  assert np.all(shipped.ceiling[changed] - shipped.floor[changed] < 56)
  assert np.all(opened.ceiling[changed] - opened.floor[changed] >= 56)
  np.testing.assert_array_equal(shipped.floor, opened.floor)
  np.testing.assert_array_equal(shipped.vertices, opened.vertices)
  assert not np.isin(opened.line_special, list(sim_wad._MANUAL_DOORS)).any()
  pwad = sim.open_doors_wad("freedoom2", "MAP01")
  assert pwad.read_bytes()[:4] == b"PWAD"
  # The open area the planner can use grows (rooms behind doors join the route).
  a0 = (sim.free_space(shipped).clearance >= 40).sum()
  a1 = (sim.free_space(opened).clearance >= 40).sum()
  assert a1 > a0


def test_bright_and_dark_maps():
  bright = sim.survey_map(*sim.BRIGHT_MAPS[0], frames=8)
  dark = sim.survey_map(*sim.DARK_MAPS[-1], frames=8)
  assert bright["mean_brightness"] > 45 > 20 > dark["mean_brightness"]
  assert bright["refused_fraction"] == 0 and bright["loop_length_m"] > 100


def test_interrupted_overwrite_keeps_the_old_route(tmp_path, monkeypatch):
  kw = dict(frames=8, size=SIZE, query_conditions="clean", progress=False)
  old = sim.make_route(tmp_path / "r", seed=1, **kw)
  before = _digest(old.root)
  capture, calls = sim.DoomCamera.capture, {"n": 0}

  def dying_capture(self, *a, **k):
    calls["n"] += 1
    if calls["n"] > 5:
      raise KeyboardInterrupt  # Ctrl-C halfway through the new route
    return capture(self, *a, **k)

  monkeypatch.setattr(sim.DoomCamera, "capture", dying_capture)
  with pytest.raises(KeyboardInterrupt):
    sim.make_route(tmp_path / "r", seed=2, overwrite=True, **kw)
  monkeypatch.undo()
  assert _digest(route_lib.Route.open(tmp_path / "r", validate_images=True).root) == before
  assert [p.name for p in tmp_path.iterdir()] == ["r"]  # no half route beside it
  new = sim.make_route(tmp_path / "r", seed=2, overwrite=True, **kw)
  assert new.meta["renderer"]["seed"] == 2 and _digest(new.root) != before
  assert [p.name for p in tmp_path.iterdir()] == ["r"]


def _make_routes(*args):
  from experiments import make_routes
  return make_routes.main(["--size", "64x48", "--frames", "4", "--no-progress", *args])


def test_cli_bad_out_and_seed_are_one_line(tmp_path, capsys):
  a_file = tmp_path / "a_file"
  a_file.write_text("keep me")
  (tmp_path / "stuff").mkdir()
  (tmp_path / "stuff" / "notes.txt").write_text("")
  cases = [
      (["--out", str(a_file)], f"error: {a_file}: is a file, not a route folder"),
      (["--out", str(a_file / "r")],
       f"error: {a_file / 'r'}: cannot create the route folder: {a_file} is a file"),
      (["--out", str(tmp_path / "r"), "--seed", "-1"],
       "error: [--seed]: seed=-1: must be a non-negative integer"),
      (["--out", str(tmp_path / "r"), "--train-runs", "-1"],
       "error: [--train-runs]: train_runs=-1: must be a non-negative integer"),
      (["--out", str(tmp_path / "r"), "--train-runs", "2", "--train-conditions", "rain"],
       "error: [--train-conditions]: unknown train conditions 'rain'; valid names: random, "
       "clean, monsters, light, both"),
      (["--out", str(tmp_path / "stuff")],
       f"error: {tmp_path / 'stuff'}: exists and is not empty (pass --overwrite to replace it)"),
      (["--out", str(tmp_path / "stuff"), "--overwrite"],
       f"error: {tmp_path / 'stuff'}: refusing to overwrite a folder that is not a route folder"),
  ]
  for args, message in cases:
    assert _make_routes(*args) == 2, args
    assert capsys.readouterr().err == message + "\n"
  assert a_file.read_text() == "keep me" and not (tmp_path / "r").exists()
  assert [p.name for p in (tmp_path / "stuff").iterdir()] == ["notes.txt"]


def _group_members(pgid: int) -> list[int]:
  members = []
  for entry in os.listdir("/proc"):
    try:
      with open(f"/proc/{entry}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
      continue
    if int(fields[2]) == pgid:
      members.append(int(entry))
  return members


@pytest.mark.parametrize("signum,whom,status", [
    (signal.SIGINT, "group", 130),  # Ctrl-C in a terminal signals the whole process group
    (signal.SIGTERM, "process", 143),  # a job scheduler stopping the command
])
def test_cli_interrupted_says_so_and_leaves_an_incomplete_route(tmp_path, signum, whom, status):
  out = tmp_path / "r"
  proc = subprocess.Popen(
      [sys.executable, "-m", "experiments.make_routes", "--out", str(out), "--frames", "5000",
       "--size", "64x48", "--no-progress"], cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)},
      stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
  try:
    deadline = time.monotonic() + 180
    while len(list(out.glob("*_run/rgb/*.png"))) < 5:  # rendering is under way
      assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read()
      time.sleep(0.2)
    if whom == "group":
      os.killpg(proc.pid, signum)
    else:
      proc.send_signal(signum)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == status, err
    assert err == (f"error: interrupted by {signal.Signals(signum).name}; {out} is incomplete "
                   "(route.json: \"complete\": false) and is refused when opened; render it "
                   "again with --overwrite\n")
    with pytest.raises(RouteError, match="route is incomplete"):
      route_lib.Route.open(out)
    assert _group_members(proc.pid) == []  # no engine left running
  finally:
    if _group_members(proc.pid):
      os.killpg(proc.pid, signal.SIGKILL)


def test_an_episode_that_ends_is_a_route_error():
  """When the engine ends the episode under the camera (the player died or left the map), the
  render stops with one RouteError naming the map, not an engine traceback."""
  class Ended:  # the engine with its episode over: no state to read
    def __init__(self, game):
      self._game = game

    def get_state(self):
      return None

    def __getattr__(self, name):
      return getattr(self._game, name)

  with sim.DoomCamera("freedoom2", "MAP01", size=SIZE) as cam:
    cam.game = Ended(cam.game)
    with pytest.raises(RouteError, match=r"^\[map\]: the ViZDoom episode on "
                       r"freedoom2:MAP01 ended while rendering"):
      cam.settle()
