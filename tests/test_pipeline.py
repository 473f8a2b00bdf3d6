"""Grain pipelines: fixed shapes, seeded order, train-only augmentation, resumable position."""

from __future__ import annotations

import dataclasses
import itertools
import json
import pathlib

import cv2
import numpy as np
import pytest

from jtopo import configs, geometry, sim
from jtopo.data import augment, pipeline
from jtopo.data import tfds_builders as tb
from jtopo.data.route import Route
from jtopo.errors import ArgumentError, ConfigError, ImageError
from jtopo.train import checks, input_pipeline, tasks
from tests import synthetic_routes

HW = (12, 16)  # half the synthetic frames' 24x32: the pipeline resizes


@pytest.fixture(scope="module")
def data(tmp_path_factory):
  root = tmp_path_factory.mktemp("pipe")
  route = synthetic_routes.make_route(root / "route", n_map=27, n_query=21, depth=True)
  return Route.open(route), tb.build_datasets(route, root / "data")


def _frames(batches):
  return [b["frame"].tolist() for b in batches]


def _take(ds, n, **kw):
  it = pipeline.make_iterator(ds, **kw)
  return list(itertools.islice(it, n))


def test_fixed_shapes_and_drop_remainder(data):
  route, ds = data
  src = ds.vo["map_run"]  # 26 pairs
  batches = list(pipeline.make_iterator(pipeline.vo_dataset(
      src, batch_size=4, image_hw=HW, seed=0, train=True, num_epochs=1, depth=True)))
  assert len(batches) == 26 // 4
  for b in batches:
    assert b["img_prev"].shape == b["img_cur"].shape == (4, *HW, 3)
    assert b["img_prev"].dtype == np.float32
    assert 0.0 <= b["img_cur"].min() and b["img_cur"].max() <= 1.0
    assert b["target"].shape == (4, 4) and b["target"].dtype == np.float32
    assert b["frame"].shape == (4,) and b["frame"].dtype == np.int32
    assert b["depth_prev"].shape == (4, *HW, 1) and b["depth_cur"].dtype == np.float32
  frames = sum(_frames(batches), [])
  assert len(set(frames)) == len(frames) == 24  # an epoch without repeats; 2 left out
  # Targets travel with their frames; depth is in metres (nearest-neighbour resize).
  by_frame = {int(src[i]["frame_cur"]): i for i in range(len(src))}
  b = batches[0]
  for j, f in enumerate(b["frame"]):
    np.testing.assert_array_equal(b["target"][j], src[by_frame[int(f)]]["target"])
    depth = route.map_run.load_depth_m(by_frame[int(f)] + 1)
    near = cv2.resize(depth, HW[::-1], interpolation=cv2.INTER_NEAREST)
    np.testing.assert_allclose(b["depth_cur"][j, ..., 0], near, atol=1e-6)


def test_place_batches(data):
  _, ds = data
  b = _take(pipeline.place_dataset(ds.places["map_run"], batch_size=5, image_hw=(20, 20),
                                   seed=1, train=True), 1)[0]
  assert b["image"].shape == (5, 20, 20, 3) and b["image"].dtype == np.float32
  assert b["label"].dtype == np.int32 and b["label"].shape == (5,)
  assert b["pose"].dtype == np.float32 and b["pose"].shape == (5, 3)
  np.testing.assert_array_equal(b["label"], ds.topomap.labels["map_run"][b["frame"]])


def test_seeded_order(data):
  _, ds = data
  src = ds.vo["map_run"]
  make = lambda seed: pipeline.vo_dataset(src, batch_size=4, image_hw=HW, seed=seed,
                                          train=True)
  a, a2, b = _frames(_take(make(0), 12)), _frames(_take(make(0), 12)), _frames(_take(make(1), 12))
  assert a == a2
  assert a != b
  # Each epoch (6 batches) is a new permutation.
  assert a[:6] != a[6:]
  assert len(set(sum(a[:6], []))) == 24  # 24 distinct pairs of the 26 an epoch


def test_augmentation_only_in_training(data):
  _, ds = data
  src = ds.vo["query_run"]
  kw = dict(batch_size=4, image_hw=HW, seed=3, num_epochs=1)
  plain = _take(pipeline.vo_dataset(src, train=False, **kw), 2)
  aug = _take(pipeline.vo_dataset(src, train=True, **kw), 2)
  aug2 = _take(pipeline.vo_dataset(src, train=True, **kw), 2)
  by_frame = {int(src[i]["frame_cur"]): i for i in range(len(src))}
  for p, a, a2 in zip(plain, aug, aug2):
    assert p["frame"].tolist() == a["frame"].tolist()  # augmentation does not reorder
    for j, f in enumerate(p["frame"]):
      want = pipeline.decode_rgb(src[by_frame[int(f)]]["img_cur"], HW)
      np.testing.assert_array_equal(p["img_cur"][j], want)
    assert np.abs(a["img_cur"] - p["img_cur"]).mean() > 1e-3
    assert 0.0 <= a["img_cur"].min() and a["img_cur"].max() <= 1.0
    np.testing.assert_array_equal(a["img_cur"], a2["img_cur"])  # seeded per example
    np.testing.assert_array_equal(a["target"], p["target"])  # labels untouched


@pytest.mark.parametrize("worker_count", [0, 2])
def test_checkpointed_state_resumes_the_same_sequence(data, worker_count):
  _, ds = data
  make = lambda: pipeline.vo_dataset(ds.vo["map_run"], batch_size=3, image_hw=HW, seed=7,
                                     train=True)
  k, m = 5, 6 if worker_count == 0 else 3
  it = pipeline.make_iterator(make(), worker_count=worker_count)
  head = list(itertools.islice(it, k))
  state = json.loads(json.dumps(it.get_state()))  # what a checkpoint stores: plain JSON
  tail = list(itertools.islice(it, m))
  resumed = pipeline.make_iterator(make(), worker_count=worker_count)
  resumed.set_state(state)
  again = list(itertools.islice(resumed, m))
  assert _frames(again) == _frames(tail)
  for x, y in zip(again, tail):
    np.testing.assert_array_equal(x["img_prev"], y["img_prev"])  # same augmentation too
  if worker_count:
    # Workers change nothing about the order.
    assert _frames(head + tail) == _frames(_take(make(), k + m))
    it.close()
    resumed.close()


def test_eval_covers_every_frame_once_with_a_mask(data):
  _, ds = data
  src = ds.places["query_run"]  # 21 frames
  batches = list(pipeline.make_iterator(pipeline.place_eval_dataset(src, batch_size=4,
                                                                    image_hw=HW)))
  assert len(batches) == 6 and all(b["image"].shape == (4, *HW, 3) for b in batches)
  valid = np.concatenate([b["valid"] for b in batches])
  frames = np.concatenate([b["frame"] for b in batches])
  assert valid.sum() == 21 and not valid[21:].any()
  assert frames[valid].tolist() == [src[i]["frame"] for i in range(21)]  # in order
  # Unaugmented: exactly the decoded frame.
  np.testing.assert_array_equal(batches[0]["image"][1], pipeline.decode_rgb(src[1]["image"], HW))


def test_sharded_eval_and_training(data):
  _, ds = data
  src = ds.vo["map_run"]  # 26 pairs
  shards = [list(pipeline.make_iterator(pipeline.vo_eval_dataset(
      src, batch_size=4, image_hw=HW, shard_index=i, shard_count=3))) for i in range(3)]
  assert len({len(s) for s in shards}) == 1  # every host runs the same number of steps
  seen = [f for s in shards for b in s for f, v in zip(b["frame"], b["valid"]) if v]
  assert sorted(seen) == list(range(1, 27))
  train = [set(sum(_frames(pipeline.make_iterator(pipeline.vo_dataset(
      src, batch_size=4, image_hw=HW, seed=0, train=True, num_epochs=1, shard_index=i,
      shard_count=2))), [])) for i in range(2)]
  assert not train[0] & train[1]
  assert len(train[0]) == len(train[1]) == 12


def test_bad_arguments(data):
  _, ds = data
  src = ds.vo["map_run"]
  # The library names its own argument; the config layer maps it to the config key.
  with pytest.raises(ArgumentError, match="batch_size") as e:
    pipeline.vo_dataset(src, batch_size=0, image_hw=HW, seed=0, train=True)
  assert e.value.arg == "batch_size"
  with pytest.raises(ConfigError, match=r"\[batch_size\]: batch_size must be a positive int"):
    with checks.config_errors():
      pipeline.vo_dataset(src, batch_size=0, image_hw=HW, seed=0, train=True)
  with pytest.raises(ArgumentError, match="image_hw"):
    pipeline.vo_dataset(src, batch_size=2, image_hw=(0, 4), seed=0, train=True)
  with pytest.raises(ArgumentError, match="fewer than batch_size"):
    pipeline.vo_dataset(src, batch_size=64, image_hw=HW, seed=0, train=True)
  with pytest.raises(ArgumentError, match="shard_index"):
    pipeline.vo_dataset(src, batch_size=2, image_hw=HW, seed=0, train=True, shard_index=2,
                        shard_count=2)
  no_depth = [{k: v for k, v in src[i].items() if not k.startswith("depth")} for i in range(4)]
  with pytest.raises(ArgumentError, match="depth_prev"):
    pipeline.vo_dataset(no_depth, batch_size=2, image_hw=HW, seed=0, train=True, depth=True)


def test_corrupt_example_names_the_frame(data):
  _, ds = data
  src = [dict(ds.places["map_run"][i]) for i in range(4)]
  src[2]["image"] = src[2]["image"][:30]
  it = pipeline.make_iterator(pipeline.place_eval_dataset(src, batch_size=4, image_hw=HW))
  with pytest.raises(ImageError, match=r"frame 2"):
    next(it)


def test_jitter_known_answers():
  img = np.random.default_rng(0).uniform(0.2, 0.8, size=(6, 5, 3)).astype(np.float32)
  ident = {"brightness": 0.0, "contrast": 1.0, "saturation": 1.0, "gains": np.ones(3)}
  np.testing.assert_allclose(augment.apply_jitter(img, ident), img, atol=1e-6)
  np.testing.assert_allclose(augment.apply_jitter(img, dict(ident, brightness=0.1)),
                             np.clip(img + 0.1, 0, 1), atol=1e-6)
  grey = augment.apply_jitter(img, dict(ident, saturation=0.0))
  np.testing.assert_allclose(grey, np.repeat(img.mean(-1, keepdims=True), 3, -1), atol=1e-6)
  flat = augment.apply_jitter(img, dict(ident, contrast=0.0))
  np.testing.assert_allclose(flat, np.full_like(img, img.mean()), atol=1e-6)
  cast = augment.apply_jitter(img, dict(ident, gains=np.array([2.0, 1.0, 0.5])))
  np.testing.assert_allclose(cast, np.clip(img * [2.0, 1.0, 0.5], 0, 1), atol=1e-6)



def test_place_augmentation_known_answers():
  img = np.random.default_rng(0).uniform(0.2, 0.8, size=(8, 10, 3)).astype(np.float32)
  ident = {"brightness": 0.0, "contrast": 1.0, "saturation": 1.0, "gains": np.ones(3)}
  j = augment.apply_jitter
  np.testing.assert_allclose(j(img, dict(ident, exposure=0.5)), img * 0.5, atol=1e-6)
  np.testing.assert_allclose(j(img, dict(ident, gamma=2.0)), img ** 2, atol=1e-6)
  fog = np.array([0.3, 0.4, 0.5], np.float32)
  np.testing.assert_allclose(j(img, dict(ident, haze=0.25, haze_colour=fog)),
                             0.75 * img + 0.25 * fog, atol=1e-6)
  # A full-size crop is the image; a half-size crop at the top-left corner is that quarter.
  np.testing.assert_allclose(j(img, dict(ident, crop=(1.0, 0.3, 0.7))), img, atol=1e-6)
  quarter = j(img, dict(ident, crop=(0.5, 0.0, 0.0)))
  np.testing.assert_allclose(quarter, cv2.resize(img[:4, :5], (10, 8)), atol=1e-6)
  # The erased rectangle: 10 % of 80 pixels at aspect 1 -> 3x3 at the bottom-right corner.
  colour = np.array([1.0, 0.0, 0.5], np.float32)
  er = j(img, dict(ident, erase=(0.1, 1.0, 1.0, 1.0, colour)))
  np.testing.assert_allclose(er[5:, 7:], np.broadcast_to(colour, (3, 3, 3)))
  np.testing.assert_allclose(er[:5], img[:5], atol=1e-6)
  noisy = j(img, dict(ident, noise_std=0.05, noise_seed=3))
  assert 0.03 < float(np.std(noisy - img)) < 0.07
  np.testing.assert_array_equal(noisy, j(img, dict(ident, noise_std=0.05, noise_seed=3)))


def test_place_augmentation_draws_and_ranges():
  rng = np.random.default_rng(0)
  # The default ranges draw only the four photometric parts (older runs keep their streams).
  assert set(augment.Augmentation().sample(rng)) == {"brightness", "contrast", "saturation",
                                                      "gains"}
  aug = augment.Augmentation.places()
  img = np.random.default_rng(1).uniform(0, 1, size=(48, 64, 3)).astype(np.float32)
  outs = [augment.apply_jitter(img, aug.sample(rng)) for _ in range(50)]
  assert all(o.shape == img.shape and o.dtype == np.float32 for o in outs)
  assert all(float(o.min()) >= 0.0 and float(o.max()) <= 1.0 for o in outs)
  assert {"crop", "haze", "gamma", "noise_std", "exposure"} <= set(aug.sample(rng))
  a = augment.Augmentation.places().sample(np.random.default_rng(5))
  b = augment.Augmentation.places().sample(np.random.default_rng(5))
  assert a.keys() == b.keys() and a["crop"] == b["crop"]
  with pytest.raises(ArgumentError, match="augmentation darken") as e:
    augment.Augmentation(darken=1.5)
  assert e.value.arg == "augmentation.darken"
  with pytest.raises(ArgumentError, match="augmentation noise_std"):
    augment.Augmentation(noise_std=-1.0)


def test_vo_pairs_refuse_a_crop(data):
  _, ds = data
  with pytest.raises(ArgumentError, match="crop") as e:
    pipeline.vo_dataset(ds.vo["map_run"], batch_size=2, image_hw=HW, seed=0, train=True,
                        augmentation=augment.Augmentation(scale=0.1))
  assert e.value.arg == "augmentation.scale"
  # The "conditions" preset is the places jitter without the crop: VO pairs take it.
  cond = checks.make_augmentation({"augmentation": {"preset": "conditions", "noise_std": 0.05}})
  assert cond == augment.Augmentation.places(scale=0.0, noise_std=0.05) and not cond.geometric
  b = next(pipeline.make_iterator(pipeline.vo_dataset(
      ds.vo["map_run"], batch_size=2, image_hw=HW, seed=0, train=True, augmentation=cond)))
  assert b["img_prev"].shape == (2, *HW, 3)
  # Every field can be set from the command line; None keeps the preset's value.
  c = configs.load("experiments/configs/vonet.py:smoke",
                   ["augmentation.preset=conditions", "augmentation.haze=0.3"])
  assert set(c.augmentation) == {"preset"} | {f.name for f in dataclasses.fields(
      augment.Augmentation)}
  assert checks.make_augmentation(c) == augment.Augmentation.conditions(haze=0.3)
  with pytest.raises(ConfigError, match="augmentation.haze"):
    checks.make_augmentation(configs.load("experiments/configs/locnet.py:smoke",
                                        ["augmentation.haze=lots"]))
  # "none" trains on the images as they are, and takes no overrides.
  assert checks.make_augmentation(configs.load("experiments/configs/vonet.py:smoke",
                                               ["augmentation.preset=none"])) is None
  with pytest.raises(ConfigError, match="augmentation.haze"):
    checks.make_augmentation({"augmentation": {"preset": "none", "haze": 0.3}})
  # Places take it, and keep fixed shapes.
  b = next(pipeline.make_iterator(pipeline.place_dataset(
      ds.places["map_run"], batch_size=2, image_hw=HW, seed=0, train=True,
      augmentation=augment.Augmentation.places())))
  assert b["image"].shape == (2, *HW, 3) and 0.0 <= b["image"].min() <= b["image"].max() <= 1.0

@pytest.mark.slow
def test_end_to_end_on_a_vizdoom_route(tmp_path):
  # The renderer's real output through key-frames, both TFDS builds and the pipelines.
  route = sim.make_route(tmp_path / "route", frames=40, size=(64, 48), depth=True,
                         progress=False)
  ds = tb.build_datasets(route.root, tmp_path / "data")
  tm = ds.topomap
  if tm.num_nodes > 1:
    assert np.min(np.linalg.norm(tm.node_poses[:, None, :2] - tm.node_poses[None, :, :2],
                                 axis=-1)[~np.eye(tm.num_nodes, dtype=bool)]) >= 1.0
  b = next(pipeline.make_iterator(pipeline.vo_dataset(
      ds.vo["map_run"], batch_size=4, image_hw=(48, 64), seed=0, train=True, depth=True)))
  poses = route.map_run.poses
  for f, target in zip(b["frame"], b["target"]):
    i = int(np.flatnonzero(route.map_run.frames == f)[0])
    rel = poses[i] - poses[i - 1]
    c, s = np.cos(poses[i - 1, 2]), np.sin(poses[i - 1, 2])
    want = [c * rel[0] + s * rel[1], -s * rel[0] + c * rel[1], np.sin(rel[2]), np.cos(rel[2])]
    np.testing.assert_allclose(target, want, atol=1e-5)
  assert b["depth_cur"].max() > 0
  n = len(route.query_run)
  seen = [f for b in pipeline.make_iterator(pipeline.place_eval_dataset(
      ds.places["query_run"], batch_size=8, image_hw=(48, 64)))
          for f, v in zip(b["frame"], b["valid"]) if v]
  assert seen == list(route.query_run.frames) and len(seen) == n


def test_gap_and_reversed_pairs_have_the_poses_motion(data):
  route, ds = data
  src = ds.vo["map_run"]
  n = len(src)
  # Gap 1 alone reproduces the TFDS pairs (images, ids and targets).
  same = pipeline.VOPairs(src, gaps=(1,))
  assert len(same) == n
  for i in (0, 7, n - 1):
    a, b = same[i], src[i]
    assert a["img_prev"] == b["img_prev"] and a["img_cur"] == b["img_cur"]
    assert (a["frame_prev"], a["frame_cur"]) == (b["frame_prev"], b["frame_cur"])
    np.testing.assert_allclose(a["target"], b["target"], atol=1e-6)
    np.testing.assert_array_equal(a["depth_cur"], b["depth_cur"])
  pairs = pipeline.VOPairs(src, gaps=(0, 3), reverse=True)
  assert len(pairs) == (n + 1) + 2 * (n - 2)   # gap 0 is not repeated reversed
  poses, frames = route.map_run.poses, list(route.map_run.frames)
  for j in range(len(pairs)):
    ex = pairs[j]
    a, b = frames.index(ex["frame_prev"]), frames.index(ex["frame_cur"])
    assert abs(a - b) in (0, 3) and (a <= b) == (j < (n + 1) + (n - 2))
    pa, pb = poses[a], poses[b]
    c, s = np.cos(pa[2]), np.sin(pa[2])
    d = pb[:2] - pa[:2]
    dt = np.arctan2(np.sin(pb[2] - pa[2]), np.cos(pb[2] - pa[2]))
    np.testing.assert_allclose(ex["target"], [c * d[0] + s * d[1], -s * d[0] + c * d[1],
                                              np.sin(dt), np.cos(dt)], atol=1e-5)
    np.testing.assert_allclose(ex["pose_prev"], pa)
    if a == b:
      assert ex["img_prev"] == ex["img_cur"]
      np.testing.assert_allclose(ex["target"], [0, 0, 0, 1], atol=1e-7)
  # They go through the training pipeline like the consecutive pairs.
  batch = next(pipeline.make_iterator(pipeline.vo_dataset(pairs, batch_size=4, image_hw=HW,
                                                          seed=0, train=True, depth=True)))
  assert batch["img_prev"].shape == (4, *HW, 3) and batch["depth_prev"].shape == (4, *HW, 1)


def test_mirrored_pairs_flip_the_images_and_the_turn(data):
  _, ds = data
  src = ds.vo["map_run"]
  n = len(src)
  pairs = pipeline.VOPairs(src, gaps=(1,), mirror=True)
  assert len(pairs) == 2 * n
  for i in (0, n - 1):
    plain, mirrored = pairs[i], pairs[n + i]
    assert not plain["mirror"] and mirrored["mirror"]
    np.testing.assert_allclose(plain["target"], src[i]["target"], atol=1e-6)
    np.testing.assert_allclose(mirrored["target"], src[i]["target"] * [1, -1, -1, 1], atol=1e-6)
  # Decoded in order (no shuffle): the mirrored pair's images are the plain ones, flipped.
  batches = list(pipeline.make_iterator(pipeline.vo_eval_dataset(
      [pairs[0], pairs[n]], batch_size=2, image_hw=HW, depth=True)))
  b = batches[0]
  np.testing.assert_array_equal(b["img_prev"][1], b["img_prev"][0][:, ::-1])
  np.testing.assert_array_equal(b["img_cur"][1], b["img_cur"][0][:, ::-1])
  np.testing.assert_array_equal(b["depth_cur"][1], b["depth_cur"][0][:, ::-1])
  assert not np.array_equal(b["img_prev"][1], b["img_prev"][0])
  assert "mirror" not in b


# A 90-degree pinhole camera of the synthetic frames' 24x32 size.
SYNTH_INTRINSICS = {"fx": 16.0, "fy": 16.0, "cx": 15.5, "cy": 11.5, "width": 32, "height": 24}


def test_turned_pair_is_the_pair_of_the_turned_cameras(data):
  # The target of a pair whose cameras are turned by u and v is the motion between the poses
  # with those headings added, and its images are the views turned by u and v.
  route, ds = data
  pairs = pipeline.VOPairs(ds.vo["map_run"], gaps=(0, 1, 3), reverse=True)
  intr = augment.scale_intrinsics(SYNTH_INTRINSICS, HW)
  turn = pipeline._TurnPair(np.radians(6.0), intr)
  decode = pipeline._DecodeVO(HW, True)
  poses, frames = route.map_run.poses, list(route.map_run.frames)
  for j in (0, 5, len(pairs) // 2, len(pairs) - 1):
    ex = decode.map(pairs[j])
    u, v = np.random.default_rng(j).uniform(-np.radians(6.0), np.radians(6.0), size=2)
    out = turn.random_map(ex, np.random.default_rng(j))
    pa = poses[frames.index(pairs[j]["frame_prev"])] + [0.0, 0.0, u]
    pb = poses[frames.index(pairs[j]["frame_cur"])] + [0.0, 0.0, v]
    want, _ = geometry.vo_targets_np(pa, pb)
    np.testing.assert_allclose(out["target"], want, atol=1e-5)
    np.testing.assert_array_equal(out["img_prev"], augment.turn_view(ex["img_prev"], u, intr))
    np.testing.assert_array_equal(out["img_cur"], augment.turn_view(ex["img_cur"], v, intr))
    # Each depth image turns with its camera.
    np.testing.assert_array_equal(out["depth_prev"],
                                  augment.turn_depth(ex["depth_prev"], u, intr))
    np.testing.assert_array_equal(out["depth_cur"], augment.turn_depth(ex["depth_cur"], v, intr))
    assert out["depth_cur"].shape == ex["depth_cur"].shape
    assert out["target"].dtype == np.float32 and out["frame"] == ex["frame"]


def test_turn_view_round_trip_and_direction():
  # A left turn moves the scene right in the image (by fx * tan(yaw) at the centre); turning
  # back restores the columns both views see; no turn is the image itself.
  intr = augment.scale_intrinsics(SYNTH_INTRINSICS, (48, 64))
  rng = np.random.default_rng(0)
  img = cv2.GaussianBlur(rng.uniform(0, 1, (48, 64, 3)).astype(np.float32), (0, 0), 1.5)
  np.testing.assert_allclose(augment.turn_view(img, 0.0, intr), img, atol=1e-6)
  yaw = np.arctan(4.0 / intr["fx"])  # 4 pixels at the centre column
  left = augment.turn_view(img, yaw, intr)
  np.testing.assert_allclose(left[20:28, 28:36], img[20:28, 24:32], atol=0.02)
  back = augment.turn_view(left, -yaw, intr)
  assert np.abs(back - img)[:, 8:-8].mean() < 0.1 * np.abs(left - img)[:, 8:-8].mean()


def test_turned_depth_is_the_turned_cameras_depth():
  # A wall 4 m ahead and a nearer box: turned by u, each pixel's depth is that of the point
  # its ray meets, measured along the turned camera's axis; unseen columns have none.
  intr = augment.scale_intrinsics(SYNTH_INTRINSICS, (48, 64))
  fx, cx = intr["fx"], intr["cx"]
  x_n = (np.arange(64) - cx) / fx
  depth = np.full((48, 64), 4.0, np.float32)
  depth[:, 40:50] = 2.0  # the box: a nearer plane, x_n in [0.28, 0.59]
  yaw = np.radians(7.0)
  out = augment.turn_depth(depth[..., None], yaw, intr)[..., 0]
  assert out.shape == (48, 64)
  c, s = np.cos(yaw), np.sin(yaw)
  # The turned pixel's ray (x_n', 1) in the original camera: x = c x_n' - s, z = s x_n' + c.
  x_orig = (c * x_n - s) / (s * x_n + c)
  seen = (x_orig >= (0 - cx) / fx) & (x_orig <= (63 - cx) / fx)
  on_wall = seen & ((x_orig < (39.5 - cx) / fx) | (x_orig > (50.5 - cx) / fx))
  np.testing.assert_allclose(out[24, on_wall], 4.0 / (s * x_n[on_wall] + c), rtol=1e-5)
  on_box = (x_orig > (40.5 - cx) / fx) & (x_orig < (48.5 - cx) / fx)
  np.testing.assert_allclose(out[24, on_box], 2.0 / (s * x_n[on_box] + c), rtol=1e-5)
  assert np.all(out[:, ~seen] == 0.0) and (~seen).sum() >= 2  # the strip at the left
  # No depth stays no depth; no turn is the image itself; a turn and its inverse go back.
  holes = depth.copy()
  holes[10:20, 10:20] = 0.0
  assert np.all(augment.turn_depth(holes, 0.0, intr)[10:20, 10:20] == 0.0)
  np.testing.assert_array_equal(augment.turn_depth(depth, 0.0, intr), depth)
  # (To the nearest-neighbour sampling's error: a column's neighbour's depth on the wall, the
  # other plane's at the box's edges.)
  back = augment.turn_depth(augment.turn_depth(depth, yaw, intr), -yaw, intr)[:, 12:-12]
  inner = back > 0
  assert inner.mean() > 0.95
  assert np.isclose(back, depth[:, 12:-12], rtol=0.005)[inner].mean() > 0.9


def test_turned_pairs_in_training_batches(data):
  _, ds = data
  pairs = pipeline.VOPairs(ds.vo["map_run"], gaps=(1,))
  kw = dict(batch_size=8, image_hw=HW, seed=3, train=True, augmentation=None)
  plain = next(pipeline.make_iterator(pipeline.vo_dataset(pairs, **kw)))
  turned = [next(pipeline.make_iterator(pipeline.vo_dataset(
      pairs, turn_deg=4.0, intrinsics=SYNTH_INTRINSICS, **kw))) for _ in range(2)]
  # The same pairs in the same order, turned the same way for a seed.
  np.testing.assert_array_equal(turned[0]["frame"], plain["frame"])
  for k in ("img_prev", "img_cur", "target"):
    np.testing.assert_array_equal(turned[0][k], turned[1][k])
  # Each heading change moves by v - u, at most 8 degrees, and the step length stays.
  dth = lambda t: np.arctan2(t[:, 2], t[:, 3])
  change = np.degrees(np.angle(np.exp(1j * (dth(turned[0]["target"]) - dth(plain["target"])))))
  assert np.all(np.abs(change) <= 8.0 + 1e-4) and np.std(change) > 0.5
  np.testing.assert_allclose(np.hypot(*turned[0]["target"][:, :2].T),
                             np.hypot(*plain["target"][:, :2].T), atol=1e-5)
  assert not np.array_equal(turned[0]["img_cur"], plain["img_cur"])
  # Without `train` the pairs are not turned.
  ev = next(pipeline.make_iterator(pipeline.vo_dataset(
      pairs, **{**kw, "train": False}, turn_deg=4.0, intrinsics=SYNTH_INTRINSICS)))
  for k in ("frame", "img_cur", "target"):
    np.testing.assert_array_equal(ev[k], plain[k])


def test_turned_places_keep_their_labels(data):
  _, ds = data
  kw = dict(batch_size=8, image_hw=HW, seed=1, train=True, augmentation=None)
  plain = next(pipeline.make_iterator(pipeline.place_dataset(ds.places["map_run"], **kw)))
  turned = [next(pipeline.make_iterator(pipeline.place_dataset(
      ds.places["map_run"], turn_deg=8.0, intrinsics=SYNTH_INTRINSICS, **kw))) for _ in range(2)]
  for k in ("frame", "label", "pose"):
    np.testing.assert_array_equal(turned[0][k], plain[k])
  np.testing.assert_array_equal(turned[0]["image"], turned[1]["image"])
  moved = np.abs(turned[0]["image"] - plain["image"]).mean(axis=(1, 2, 3))
  assert np.all(moved > 0) and turned[0]["image"].shape == plain["image"].shape
  # A place's depth image turns with its view, by the same angle; the view is the same as
  # without depth.
  with_depth = next(pipeline.make_iterator(pipeline.place_dataset(
      ds.places["map_run"], **kw, depth=True, turn_deg=8.0, intrinsics=SYNTH_INTRINSICS)))
  np.testing.assert_array_equal(with_depth["image"], turned[0]["image"])
  intr = augment.scale_intrinsics(SYNTH_INTRINSICS, HW)
  turn = pipeline._TurnView(np.radians(8.0), intr)
  ex = pipeline._DecodePlace(HW, True).map(ds.places["map_run"][3])
  out = turn.random_map(ex, np.random.default_rng(7))
  yaw = np.random.default_rng(7).uniform(-np.radians(8.0), np.radians(8.0))
  np.testing.assert_array_equal(out["image"], augment.turn_view(ex["image"], yaw, intr))
  np.testing.assert_array_equal(out["depth"], augment.turn_depth(ex["depth"], yaw, intr))
  assert not np.array_equal(out["depth"], ex["depth"])


@pytest.mark.parametrize("kw, arg, match", [
    (dict(turn_deg=-1.0), "turn_deg", "in \\[0, 15\\]"),
    (dict(turn_deg=20.0), "turn_deg", "in \\[0, 15\\]"),
    (dict(turn_deg=True), "turn_deg", "number of degrees"),
    (dict(turn_deg=3.0), "intrinsics", "pinhole intrinsics"),
    (dict(turn_deg=3.0, intrinsics={"fx": 16.0}), "intrinsics", "pinhole intrinsics")])
def test_bad_turn_arguments(data, kw, arg, match):
  _, ds = data
  with pytest.raises(ArgumentError, match=match) as e:
    pipeline.vo_dataset(ds.vo["map_run"], batch_size=2, image_hw=HW, seed=0, train=True, **kw)
  assert e.value.arg == arg


@pytest.mark.parametrize("gaps, match", [((), "distinct non-negative"), ((1, 1), "distinct"),
                                         ((-1,), "non-negative"), ((99,), "longer than")])
def test_bad_pair_gaps(data, gaps, match):
  _, ds = data
  with pytest.raises(ArgumentError, match=match) as e:
    pipeline.VOPairs(ds.vo["map_run"], gaps=gaps)
  assert e.value.arg == "pair_gaps"
  with pytest.raises(IndexError):
    pipeline.VOPairs(ds.vo["map_run"])[len(ds.vo["map_run"])]


@pytest.fixture(scope="module")
def train_data(tmp_path_factory):
  """A route with two training runs beside the mapping run."""
  root = tmp_path_factory.mktemp("pipe_train")
  route = synthetic_routes.make_route(root / "route", n_map=14, n_query=6, n_train=(11, 9))
  return Route.open(route), tb.build_datasets(route, root / "data")


def _config(**overrides):
  return configs.load(str(pathlib.Path(__file__).resolve().parent.parent
                          / "experiments/configs/vonet.py") + ":smoke",
                      [f"{k}={v}" for k, v in overrides.items()])


def test_several_training_runs_are_one_source_of_all_their_examples(train_data):
  route, ds = train_data
  runs = ("map_run", "train_run_1", "train_run_2")
  parts = [ds.vo[r] for r in runs]
  both = pipeline.concat_sources(parts)
  assert len(both) == 13 + 10 + 8
  assert pipeline.concat_sources(parts[:1]) is parts[0]
  # In order, every pair of every run once ...
  want = [(r, i) for r, p in zip(runs, parts) for i in range(len(p))]
  seen = [b["target"][j] for b in pipeline.make_iterator(pipeline.vo_eval_dataset(
      both, batch_size=4, image_hw=HW)) for j in range(4) if b["valid"][j]]
  assert len(seen) == len(want)
  for t, (r, i) in zip(seen, want):
    np.testing.assert_array_equal(t, ds.vo[r][i]["target"])
  # ... and shuffled together for training: an epoch holds each of them once.
  batches = list(pipeline.make_iterator(pipeline.vo_dataset(
      both, batch_size=1, image_hw=HW, seed=0, train=True, num_epochs=1, augmentation=None)))
  key = lambda t: tuple(np.round(np.asarray(t, np.float64), 6))
  assert sorted(key(b["target"][0]) for b in batches) == sorted(key(t) for t in seen)
  assert [key(b["target"][0]) for b in batches] != [key(t) for t in seen]


def test_training_source_follows_the_config(train_data):
  route, ds = train_data
  runs = "map_run,train_run_1,train_run_2"
  source = input_pipeline.training_source
  assert len(source(ds, _config(), tasks.VO)) == 13  # the paper's: map_run only
  assert len(source(ds, _config(train_runs=runs), tasks.VO)) == 31
  assert len(source(ds, _config(train_runs=runs), tasks.PLACES)) == 14 + 11 + 9
  # Gap and reversed pairs are made within each run, never from two runs' frames.
  src = source(ds, _config(train_runs=runs, pair_gaps=(0, 1, 2), pair_reverse=True), tasks.VO)
  per_run = {r: len(pipeline.VOPairs(ds.vo[r], (0, 1, 2), True)) for r in runs.split(",")}
  assert len(src) == sum(per_run.values())
  poses = {r: route[r].poses for r in runs.split(",")}
  for i in range(len(src)):
    ex = src[i]
    home = [r for r, p in poses.items() if (p == ex["pose_prev"]).all(1).any()]
    assert len(home) == 1 and (poses[home[0]] == ex["pose_cur"]).all(1).any()
  with pytest.raises(ConfigError, match=r"\[train_runs\]: the route has no run 'train_run_3' "
                     r"\(has \['map_run', 'query_run', 'train_run_1', 'train_run_2'\]\)"):
    source(ds, _config(train_runs="map_run,train_run_3"), tasks.VO)
