"""The inference API: a loaded workdir gives pure functions a user's own jit/vmap/grad can call."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx

from jtopo import checkpoints, inference, models, pure
from jtopo.train import steps
from tests.conftest import REPO

TINY_VONET = dict(stem_features=(4, 8), block_layers=(1, 1, 1), fusion_layers=1, growth_rate=4,
                  spp_levels=(1, 2), hidden=16, head_hidden=8)
TINY_LOCNET = dict(block_layers=(1, 1, 1, 1), growth_rate=4, init_features=8, hidden=16,
                   num_places=5)


def _save_workdir(tmp_path, name, kwargs, task, batch):
  """Trains two steps (so BatchNorm statistics move) and checkpoints like the loop does."""
  net = models.build_model(name, rngs=nnx.Rngs(0), **kwargs)
  model_def, params, model_state = pure.split_model(net, task)
  loss = steps.make_loss_fn(task, "eq1" if task == "vo" else "xent")
  trainer = steps.Trainer(model_def, optax.adam(1e-2), loss)
  state = trainer.init_state(params, model_state)
  for _ in range(2):
    state, _ = trainer.train_step(state, trainer.shard_batch(batch))
  hw = list(batch["img_prev" if task == "vo" else "image"].shape[1:3])
  meta = checkpoints.checkpoint_meta(name, kwargs, task, params, extra={"inputs": "image",
                                                                       "image_hw": hw})
  ck = checkpoints.Checkpoints(tmp_path / "checkpoints", meta=meta)
  ck.save(2, state)
  ck.close()
  expected = jax.device_get({"params": state.params, "model_state": state.model_state})
  return tmp_path, expected, model_def


@pytest.fixture(scope="module")
def vo_workdir(tmp_path_factory):
  rng = np.random.default_rng(0)
  batch = {"img_prev": rng.random((2, 24, 32, 3), np.float32),
           "img_cur": rng.random((2, 24, 32, 3), np.float32),
           "target": rng.normal(size=(2, 4)).astype(np.float32)}
  return _save_workdir(tmp_path_factory.mktemp("vo"), "vonet", TINY_VONET, "vo", batch)


@pytest.fixture(scope="module")
def place_workdir(tmp_path_factory):
  rng = np.random.default_rng(1)
  batch = {"image": rng.random((4, 32, 32, 3), np.float32),
           "label": np.array([0, 1, 2, 3], np.int32)}
  return _save_workdir(tmp_path_factory.mktemp("loc"), "locnet121", TINY_LOCNET, "place", batch)


def _images(n, b=3, hw=(24, 32), seed=2):
  rng = np.random.default_rng(seed)
  return jnp.asarray(rng.random((n, b, *hw, 3), np.float32))


def test_predict_vo_inside_a_users_jit_and_vmap(vo_workdir):
  workdir, expected, _ = vo_workdir
  net = inference.load(workdir)
  assert net.task == "vo" and net.step == 2 and net.image_hw == (24, 32)
  for a, b in zip(jax.tree.leaves(net.state), jax.tree.leaves(expected)):
    np.testing.assert_array_equal(a, b)
  predict_vo = net.predict_vo

  @jax.jit
  def users_odometry(state, prev, cur):
    # A user's own function: the net's output, decoded, plus something of their own.
    out = predict_vo(state, prev, cur)
    return out, inference.relative_pose(out)

  prev, cur = _images(2, seed=2), _images(2, seed=3)
  out, rel = users_odometry(net.state, prev[0], cur[0])
  assert out.shape == (3, 4) and rel.shape == (3, 3)
  # The same as the NNX module itself in eval mode, built from the saved variables.
  module = pure.merge(net.model_def, net.state["params"], net.state["model_state"], train=False)
  np.testing.assert_allclose(out, module(prev[0], cur[0]), rtol=1e-5, atol=1e-6)
  # vmap over a leading axis of image batches, state shared.
  batched = jax.jit(jax.vmap(predict_vo, in_axes=(None, 0, 0)))(net.state, prev, cur)
  assert batched.shape == (2, 3, 4)
  np.testing.assert_allclose(batched[0], out, rtol=1e-5, atol=1e-6)
  # Eval mode is deterministic (no dropout): the same input twice gives the same output.
  np.testing.assert_array_equal(users_odometry(net.state, prev[0], cur[0])[0], out)


def test_mirror_averaged_vo_is_mirror_symmetric(vo_workdir):
  """The averaged prediction of a mirrored pair is the mirrored prediction of the pair, for a
  real network; and the mirror is left to right (a predictor that reads the image's left and
  right halves keeps its answer, one that leans to one side loses the lean)."""
  net = inference.load(vo_workdir[0])
  averaged = jax.jit(inference.mirror_averaged(net.predict_vo))
  prev, cur = _images(1, seed=4)[0], _images(1, seed=5)[0]
  out = averaged(net.state, prev, cur)
  mirrored = averaged(net.state, prev[:, :, ::-1], cur[:, :, ::-1])
  np.testing.assert_allclose(mirrored, out * jnp.asarray(inference.MIRROR_SIGNS), rtol=1e-5,
                             atol=1e-6)
  assert not np.allclose(out, net.predict_vo(net.state, prev, cur), atol=1e-6)

  def sided(state, a, b):  # dy and sin dθ: the left half's brightness minus the right half's
    lean = jnp.mean(a[:, :, :16], axis=(1, 2, 3)) - jnp.mean(a[:, :, 16:], axis=(1, 2, 3))
    one = jnp.ones_like(lean)
    return jnp.stack([one, lean, 0.1 * lean, one], -1)

  left = jnp.zeros((1, 24, 32, 3)).at[:, :, :16].set(1.0)
  np.testing.assert_allclose(inference.mirror_averaged(sided)(None, left, left),
                             [[1.0, 1.0, 0.1, 1.0]], rtol=1e-6)
  biased = lambda state, a, b: jnp.tile(jnp.array([[1.0, 0.3, 0.2, 0.9]]), (a.shape[0], 1))
  np.testing.assert_allclose(inference.mirror_averaged(biased)(None, left, left),
                             [[1.0, 0.0, 0.0, 0.9]], atol=1e-7)


def test_predict_vo_is_differentiable_wrt_images(vo_workdir):
  predict_vo, state = inference.load_vo(vo_workdir[0])
  prev, cur = _images(1, seed=2), _images(1, seed=3)
  g = jax.jit(jax.grad(lambda x: jnp.sum(predict_vo(state, x, cur[0])[:, 0])))(prev[0])
  assert g.shape == prev[0].shape and np.all(np.isfinite(g)) and np.any(g != 0)


def test_predict_places_inside_a_users_jit_and_vmap(place_workdir):
  workdir, _, _ = place_workdir
  predict_places, state = inference.load_places(workdir)
  imgs = _images(2, b=4, hw=(32, 32))

  @jax.jit
  def users_top_place(state, img):
    p = predict_places(state, img)
    return p, jnp.argmax(p, axis=-1)

  p, top = users_top_place(state, imgs[0])
  assert p.shape == (4, 5) and top.shape == (4,)
  np.testing.assert_allclose(jnp.sum(p, axis=-1), 1.0, rtol=1e-5)
  pv = jax.vmap(predict_places, in_axes=(None, 0))(state, imgs)
  assert pv.shape == (2, 4, 5)
  np.testing.assert_allclose(pv[0], p, rtol=1e-5, atol=1e-6)


def test_wrong_task_and_missing_workdir(vo_workdir, tmp_path):
  net = inference.load(vo_workdir[0])
  with pytest.raises(ValueError, match="not a place classifier"):
    net.predict_places
  from jtopo.errors import CheckpointError
  with pytest.raises(CheckpointError, match="not a trained workdir"):
    inference.load(tmp_path / "nothing")


def test_predict_vo_is_one_function_that_jit_compiles_once(vo_workdir, monkeypatch):
  net = inference.load(vo_workdir[0])
  assert net.predict_vo is net.predict_vo
  traces = []
  apply_model = pure.apply_model
  monkeypatch.setattr(pure, "apply_model", lambda *a, **k: traces.append(1) or apply_model(*a, **k))
  prev, cur = _images(1, seed=2)[0], _images(1, seed=3)[0]
  first = jax.jit(net.predict_vo)(net.state, prev, cur)
  second = jax.jit(net.predict_vo)(net.state, prev, cur)  # a user's second jit of the network
  assert len(traces) == 1
  np.testing.assert_array_equal(first, second)


def test_uint8_images_predict_what_their_float_images_predict(vo_workdir, place_workdir):
  rng = np.random.default_rng(4)
  prev, cur = (rng.integers(0, 256, (3, 24, 32, 3), dtype=np.uint8) for _ in range(2))
  predict_vo, state = inference.load_vo(vo_workdir[0])
  out = jax.jit(predict_vo)(state, prev, cur)
  assert np.all(np.isfinite(out))
  np.testing.assert_allclose(out, predict_vo(state, (prev / 255).astype(np.float32),
                                             (cur / 255).astype(np.float32)), rtol=1e-5, atol=1e-6)
  predict_places, state = inference.load_places(place_workdir[0])
  img = rng.integers(0, 256, (2, 32, 32, 3), dtype=np.uint8)
  np.testing.assert_allclose(jax.jit(predict_places)(state, img),
                             predict_places(state, (img / 255).astype(np.float32)), rtol=1e-5,
                             atol=1e-6)


def test_float_images_outside_the_unit_range_warn_inside_jit(vo_workdir):
  predict_vo, state = inference.load_vo(vo_workdir[0])
  prev, cur = _images(1, seed=2)[0], _images(1, seed=3)[0]
  jitted = jax.jit(predict_vo)
  with pytest.warns(UserWarning, match=r"expected in \[0, 1\].*pass uint8 images"):
    jax.block_until_ready(jitted(state, prev * 255, cur * 255))
  with warnings.catch_warnings():
    warnings.simplefilter("error")
    jax.block_until_ready(jitted(state, prev, cur))


def test_an_unbatched_image_is_refused_naming_the_argument(vo_workdir, place_workdir):
  predict_vo, state = inference.load_vo(vo_workdir[0])
  img = _images(1, b=1)[0, 0]
  with pytest.raises(ValueError, match=r"predict_vo: img_prev must be a batch \[B, H, W, C\], "
                     r"got shape \(24, 32, 3\) \(one image: add a batch axis"):
    jax.jit(predict_vo)(state, img, img)
  predict_places, state = inference.load_places(place_workdir[0])
  with pytest.raises(ValueError, match=r"predict_places: image must be a batch"):
    predict_places(state, np.zeros((32, 32, 3), np.float32))


def test_a_loaded_place_network_carries_its_node_poses(place_workdir, vo_workdir, tmp_path):
  workdir = tmp_path / "locnet"
  shutil.copytree(place_workdir[0], workdir)
  assert inference.load(workdir).node_poses is None  # a checkpoint without a training record
  node_poses = np.random.default_rng(5).normal(size=(5, 3))
  (workdir / "train_route.json").write_text(json.dumps(
      {"route": "r", "route_name": "r", "node_poses": node_poses.tolist()}))
  net = inference.load(workdir)
  np.testing.assert_array_equal(net.node_poses, node_poses)
  probs = net.predict_places(net.state, _images(1, b=2, hw=(32, 32))[0])
  assert net.node_poses[np.argmax(probs, -1)].shape == (2, 3)  # class -> (x_m, y_m, yaw_rad)
  np.testing.assert_array_equal(inference.load(workdir / "checkpoints").node_poses, node_poses)
  assert inference.load(vo_workdir[0]).node_poses is None
  (workdir / "train_route.json").write_text(json.dumps({"node_poses": node_poses[:3].tolist()}))
  from jtopo.errors import CheckpointError
  with pytest.raises(CheckpointError, match=r"train_route.json \[node_poses\]: holds 3 node "
                     r"poses, but the network has 5 classes"):
    inference.load(workdir)


def test_import_jtopo_gives_inference_and_topometric_on_first_use():
  code = """
import sys, jtopo
assert "jtopo.inference" not in sys.modules and "jtopo.topometric" not in sys.modules
assert {"inference", "topometric"} <= set(dir(jtopo))
print(jtopo.inference.load.__module__, jtopo.topometric.fuse_offline.__module__)
"""
  env = {**os.environ, "PYTHONPATH": str(REPO)}
  out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                       cwd=REPO, check=True).stdout.split()
  assert out[0] == "jtopo.inference" and out[1].startswith("jtopo.topometric")


def test_place_position_lies_between_the_places_by_their_probabilities():
  nodes = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [2.0, 2.0, 0.0], [40.0, 0.0, 0.0]])
  one_hot = jnp.eye(4)
  np.testing.assert_allclose(inference.place_position(one_hot, nodes), nodes[:, :2], atol=1e-6)
  # Shared by two neighbours: on the segment between them, by their shares.
  xy = inference.place_position(jnp.array([0.25, 0.75, 0.0, 0.0]), nodes)
  np.testing.assert_allclose(xy, [1.5, 0.0], atol=1e-6)
  # Only the arg-max's neighbours count: the far place's probability is left out at window 1.
  probs = jnp.array([0.0, 0.5, 0.3, 0.2])
  np.testing.assert_allclose(inference.place_position(probs, nodes, window=1),
                             (0.5 * nodes[1, :2] + 0.3 * nodes[2, :2]) / 0.8, atol=1e-6)
  np.testing.assert_allclose(inference.place_position(probs, nodes, window=0), [2.0, 0.0])
  # The window is cut at the ends of the numbering, not wrapped to the last place.
  np.testing.assert_allclose(inference.place_position(jnp.array([0.6, 0.0, 0.0, 0.4]), nodes),
                             [0.0, 0.0], atol=1e-6)
  # A pure function: jit over a batch, and a gradient with respect to the probabilities.
  batch = jax.nn.softmax(jax.random.normal(jax.random.key(0), (6, 4)), -1)
  fn = jax.jit(inference.place_position, static_argnums=2)
  np.testing.assert_allclose(fn(batch, nodes, 2), inference.place_position(batch, nodes),
                             atol=1e-6)
  grad = jax.grad(lambda p: inference.place_position(p, nodes)[0])(jnp.array([0.2, 0.7, 0.1, 0.0]))
  assert np.all(np.isfinite(grad)) and float(grad[1]) > float(grad[0])
  with pytest.raises(ValueError, match="window: must be >= 0, got -1"):
    inference.place_position(probs, nodes, window=-1)
  with pytest.raises(ValueError, match="probs: 4 places, node_poses: 3"):
    inference.place_position(probs, nodes[:3])


def _brute_force_posteriors(probs, trans, temperature):
  """Each frame's posterior over the places by summing every path of the hidden Markov model:
  a uniform start, `trans [K, K]` between frames, evidence `probs ** temperature`."""
  import itertools
  n, k = probs.shape
  e = (probs + 1e-6) ** temperature
  post = np.zeros((n, k))
  for path in itertools.product(range(k), repeat=n):
    w = np.prod([e[t, path[t]] for t in range(n)])
    w *= np.prod([trans[path[t - 1], path[t]] for t in range(1, n)])
    post[np.arange(n), path] += w
  return post / post.sum(axis=1, keepdims=True)


def test_place_sequence_is_the_posterior_of_the_hidden_markov_model_over_the_places():
  # Three places, 1 m apart and a far one: the node spacing is 1 m.
  nodes = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0], [6.0, 0.0, 0.0]])
  probs = np.asarray(jax.nn.softmax(jax.random.normal(jax.random.key(3), (5, 4)) * 2.0, -1))
  sigma, step, temperature, floor = 0.7, 0.5, 0.4, 0.01
  d = np.linalg.norm(nodes[:, None, :2] - nodes[None, :, :2], axis=-1)
  trans = np.exp(-0.5 * d ** 2 / (sigma ** 2 + step ** 2))
  trans = (1 - floor) * trans / trans.sum(axis=1, keepdims=True) + floor / 4
  want = _brute_force_posteriors(probs.astype(np.float64), trans, temperature)
  got = inference.place_sequence(probs, nodes, step_m=step, temperature=temperature,
                                 sigma=sigma, floor=floor)
  np.testing.assert_allclose(got, want, atol=1e-5)
  # The same model on a map twice the size: sigma is in node spacings, the answer the same.
  np.testing.assert_allclose(inference.place_sequence(probs, 2.0 * nodes, step_m=2.0 * step,
                                                      temperature=temperature, sigma=sigma,
                                                      floor=floor), want, atol=1e-5)
  # By default the temperature follows the step: 0.7 of a node spacing's evidence per spacing.
  d_half = _brute_force_posteriors(probs.astype(np.float64), trans, 0.7 * step)
  np.testing.assert_allclose(inference.place_sequence(probs, nodes, step_m=step, sigma=sigma,
                                                      floor=floor), d_half, atol=1e-5)


def _corridor_sequence(wrong_every=5, step_m=0.3):
  """A robot at `step_m` a frame along 40 places 1.5 m apart (at most 180 frames, to the end);
  the classifier gives the nearest place 0.6, its neighbours 0.1 each, and every
  `wrong_every`-th frame puts 0.7 on a place 30 m away instead."""
  nodes = np.stack([np.arange(40) * 1.5, np.zeros(40), np.zeros(40)], -1)
  pos = np.arange(min(180, int(58.5 / step_m) + 1)) * step_m
  n = len(pos)
  true = np.rint(pos / 1.5).astype(int)
  probs = np.full((n, 40), 0.2 / 37)
  probs[np.arange(n), true] = 0.6
  probs[np.arange(n), np.clip(true - 1, 0, 39)] += 0.1
  probs[np.arange(n), np.clip(true + 1, 0, 39)] += 0.1
  bad = np.arange(0, n, wrong_every)[1:]
  far = (true[bad] + 20) % 40
  probs[bad] = 0.3 / 39
  probs[bad, far] = 0.7
  probs /= probs.sum(axis=1, keepdims=True)
  return nodes, pos, true, probs.astype(np.float32), bad


def test_place_sequence_outvotes_single_wrong_frames_and_follows_a_kidnapping():
  nodes, _, true, probs, bad = _corridor_sequence()
  assert np.mean(probs.argmax(axis=1) == true) == pytest.approx(1 - len(bad) / 180)
  smoothed = np.asarray(inference.place_sequence(probs, nodes))
  np.testing.assert_allclose(smoothed.sum(axis=1), 1.0, atol=1e-5)
  # Every wrong frame is outvoted by its neighbours in the sequence; within one place of the
  # truth everywhere (at a place boundary the sequence may keep the previous place a frame).
  assert np.all(np.abs(smoothed.argmax(axis=1) - true) <= 1)
  assert np.all(smoothed.argmax(axis=1)[bad] == true[bad])
  # A kidnapping: from frame 100 on the robot (and the classifier) is 30 m elsewhere; the floor
  # lets the sequence follow within a few frames.
  jumped = np.concatenate([probs[:100], np.roll(probs[100:], 20, axis=1)])
  top = np.asarray(inference.place_sequence(jumped, nodes)).argmax(axis=1)
  assert np.all(np.abs(top[103:] - (true[103:] + 20) % 40) <= 1)
  assert np.all(np.abs(top[:97] - true[:97]) <= 1)


@pytest.mark.parametrize("step_m", [0.15, 0.75, 1.5])
def test_place_sequence_keeps_up_with_the_frame_rate(step_m):
  # A fifth of a node spacing to a full one a frame: the step (estimated from the sequence)
  # sets the motion, and every wrong frame is still outvoted.
  nodes, pos, true, probs, bad = _corridor_sequence(step_m=step_m)
  top = np.asarray(inference.place_sequence(probs, nodes)).argmax(axis=1)
  assert np.all(np.abs(top - true) <= 1)  # the wrong frames among them


def test_place_sequence_jits_differentiates_and_rejects_bad_arguments():
  nodes, _, _, probs, _ = _corridor_sequence()
  fn = jax.jit(lambda p: inference.place_sequence(p, nodes))
  np.testing.assert_allclose(fn(probs), inference.place_sequence(probs, nodes), atol=1e-6)
  xy = lambda p: inference.place_position(inference.place_sequence(p, nodes), nodes)[50, 0]
  grad = jax.grad(xy)(jnp.asarray(probs))
  assert np.all(np.isfinite(grad)) and np.any(grad != 0)
  assert inference.place_sequence(np.zeros((0, 40)), nodes).shape == (0, 40)
  with pytest.raises(ValueError, match=r"probs: expected \[N, 40\].*got \[180, 39\]"):
    inference.place_sequence(probs[:, :39], nodes)
  with pytest.raises(ValueError, match=r"probs: expected \[N, 40\].*got \[40\]"):
    inference.place_sequence(probs[0], nodes)
  for kw, msg in ((dict(sigma=0.0), "sigma: must be > 0, got 0.0"),
                  (dict(step_m=0.0), "step_m: must be > 0, got 0.0"),
                  (dict(temperature=-1.0), "temperature: must be > 0, got -1.0"),
                  (dict(floor=1.0), r"floor: must be in \[0, 1\), got 1.0")):
    with pytest.raises(ValueError, match=msg):
      inference.place_sequence(probs, nodes, **kw)


def test_images_of_another_size_than_the_networks_are_refused(vo_workdir, place_workdir):
  net = inference.load(vo_workdir[0])
  assert net.image_hw == (24, 32)
  img = _images(1, hw=(48, 64))[0]
  with pytest.raises(ValueError, match=r"predict_vo: img_prev has images of 48x64 \(HxW\), but "
                     r"the network was trained on 24x32; resize them to that size"):
    jax.jit(net.predict_vo)(net.state, img, img)
  places = inference.load(place_workdir[0])
  with pytest.raises(ValueError, match=r"predict_places: image has images of 24x32 \(HxW\), "
                     r"but the network was trained on 32x32"):
    places.predict_places(places.state, _images(1)[0])


def test_nan_pixels_warn_eagerly_and_inside_jit(vo_workdir):
  net = inference.load(vo_workdir[0])
  prev, cur = np.array(_images(1, seed=2)[0]), np.array(_images(1, seed=3)[0])
  prev[1, 3, 4, 0] = np.nan
  for fn in (net.predict_vo, jax.jit(net.predict_vo)):
    with pytest.warns(UserWarning, match=r"predict_vo: img_prev holds 1 NaN or infinite "
                      r"value\(s\); the predictions of the images holding them are NaN"):
      out = jax.block_until_ready(fn(net.state, prev, cur))
    assert np.isnan(np.asarray(out)[1]).all() and np.isfinite(np.asarray(out)[0]).all()
