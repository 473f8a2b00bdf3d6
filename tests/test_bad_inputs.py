"""Bad inputs not covered elsewhere, and the command lines' answer to them.

Every place a user hands jtopo data has a row in the bad-input table of docs/reliability.md; the rows other
test files already cover are referenced there (e.g. `test_route.py::test_truncated_png`). This
file holds the rest:

  * images of another bit depth or channel count, read from a route and through a TFDS build;
  * a route written over an existing one: refused, the existing one still opens;
  * a full disk while a checkpoint is written (Orbax's write raises `OSError(ENOSPC)`): a
    `CheckpointError` naming the step folder; the earlier checkpoint still restores and the
    next save, once there is room, succeeds;
  * the command-line entry points (`experiments.vonet`, `experiments.locnet`,
    `experiments.make_routes`) given an unknown config field, a value of the wrong type, a
    missing config file, a workdir that cannot be written, a route that does not exist, an
    invalid frame size: one line `error: <file or [key]>: <what was expected>` on stderr, no
    traceback, exit status 2.
"""

from __future__ import annotations

import errno
import os
import pathlib
import subprocess
import sys

import cv2
import jax
import numpy as np
import optax
import pytest
from flax import nnx

from jtopo import checkpoints, models, pure
from jtopo.data import tfds_builders
from jtopo.data.route import Route, RouteWriter
from jtopo.errors import CheckpointError, ImageError, RouteError
from jtopo.train import steps
from tests import synthetic_routes

REPO = pathlib.Path(__file__).resolve().parent.parent
TINY_VONET = dict(stem_features=(4, 8), block_layers=(1, 1, 1), fusion_layers=1, growth_rate=4,
                  spp_levels=(1, 2), hidden=16, head_hidden=8)


@pytest.fixture
def route(tmp_path):
  return synthetic_routes.make_route(tmp_path / "route", n_map=6, n_query=4, hw=(12, 16),
                                     depth=True)


# ------------------------------------------------------------------------------- images

@pytest.mark.parametrize("folder,image,expected", [
    # 16-bit colour where 8-bit frames are expected (OpenCV's default decode would silently
    # squeeze it to 8 bits).
    ("rgb", np.zeros((12, 16, 3), np.uint16), r"expected an 8-bit"),
    # A 3-channel 8-bit image where a 1-channel 16-bit depth map is expected.
    ("depth", np.zeros((12, 16, 3), np.uint8), r"expected a 1-channel 16-bit depth PNG"),
])
def test_frame_of_another_bit_depth_or_channel_count(route, folder, image, expected):
  frame = route / "map_run" / folder / "000002.png"
  assert cv2.imwrite(str(frame), image)
  Route.open(route)  # the folder's structure is fine; the frame is wrong
  with pytest.raises(ImageError, match=rf"map_run/{folder}/000002.png: {expected}"):
    Route.open(route, validate_images=True)
  # A TFDS build reads every frame: the same kind of error, naming the same file.
  with pytest.raises(ImageError, match=rf"map_run/{folder}/000002.png: {expected}"):
    tfds_builders.build_datasets(route, route.parent / "tfds", kinds=("vo",))


def test_route_over_an_existing_route_is_refused_and_the_route_kept(route):
  before = (route / "map_run" / "poses.csv").read_bytes()
  with pytest.raises(RouteError, match=r"route: exists and is not empty"):
    RouteWriter(route, name="other")
  opened = Route.open(route, validate_images=True)
  assert len(opened.map_run) == 6
  assert (route / "map_run" / "poses.csv").read_bytes() == before


# ------------------------------------------------------------------------------- full disk

def _state():
  net = models.build_model("vonet", rngs=nnx.Rngs(0), **TINY_VONET)
  model_def, params, model_state = pure.split_model(net, "vo")
  trainer = steps.Trainer(model_def, optax.adam(1e-3), steps.make_loss_fn("vo"))
  meta = checkpoints.checkpoint_meta("vonet", TINY_VONET, "vo", params)
  return trainer, params, model_state, meta


def test_full_disk_while_writing_a_checkpoint(tmp_path, monkeypatch):
  from orbax.checkpoint._src.handlers import json_checkpoint_handler as json_handler

  trainer, params, model_state, meta = _state()
  ckpts = checkpoints.Checkpoints(tmp_path / "ckpt", meta=meta)
  state = trainer.init_state(params, model_state)
  state = state.replace(step=state.step + 1)
  ckpts.save(1, state)
  changed = state.replace(step=state.step + 1,
                          params=jax.tree.map(lambda x: x + 1.0, state.params))

  def no_space(self, *args, **kwargs):
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

  # Orbax writes the JSON items (meta, data position) after the arrays: the disk fills up
  # midway through step 2.
  monkeypatch.setattr(json_handler.JsonCheckpointHandler, "_save_fn", no_space)
  with pytest.raises(CheckpointError, match=r"ckpt/2: writing the checkpoint failed: No space "
                     r"left on device; the earlier checkpoints \[1\] are intact"):
    ckpts.save(2, changed)
  monkeypatch.undo()
  ckpts.close()

  reopened = checkpoints.Checkpoints(tmp_path / "ckpt", meta=meta)
  assert reopened.all_steps() == [1]
  restored = reopened.restore(trainer.abstract_state(params, model_state))
  assert int(restored.step) == 1
  for a, b in zip(jax.tree.leaves(restored.params), jax.tree.leaves(state.params)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  reopened.save(2, changed)  # room again: the same step saves
  assert reopened.all_steps() == [1, 2]
  reopened.close()
  net = checkpoints.load(tmp_path / "ckpt")
  assert net.step == 2
  for a, b in zip(jax.tree.leaves(net.params), jax.tree.leaves(changed.params)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


# ------------------------------------------------------------------------------- CLIs

def _cli(*args, timeout=240, env=None):
  env = dict(os.environ, JAX_PLATFORMS="cpu", **(env or {}))
  return subprocess.run([sys.executable, "-m", *args], cwd=REPO, env=env, capture_output=True,
                        text=True, timeout=timeout)


def _vonet(*args):
  return ("experiments.vonet", "--config", "experiments/configs/vonet.py:smoke", *args)


@pytest.mark.parametrize("case", [
    "unknown_field", "wrong_type", "missing_config", "unwritable_workdir", "missing_route",
    "locnet_group_override", "make_routes_size", "half_set_cluster_env"])
def test_cli_prints_one_line_and_exits_2(case, tmp_path):
  blocker = tmp_path / "a_file"
  blocker.write_text("")
  args, expected = {
      "unknown_field": (_vonet("--config.nonexistent=1", f"--workdir={tmp_path}/w"),
                        r"\[nonexistent\]: unknown config field; known fields: .*batch_size"),
      "wrong_type": (_vonet("--config.batch_size=abc", f"--workdir={tmp_path}/w"),
                     r"\[batch_size\]: expected a value of type int \(like 2\), got 'abc'"),
      "missing_config": (("experiments.vonet", "--config", "experiments/configs/nope.py:smoke",
                          f"--workdir={tmp_path}/w"),
                         r"experiments/configs/nope.py: config file not found"),
      "unwritable_workdir": (_vonet(f"--workdir={blocker}/w"),
                             rf"{blocker}/w \[workdir\]: cannot create the folder: {blocker} is a file"),
      "missing_route": (_vonet(f"--config.route={tmp_path}/no_route", f"--workdir={tmp_path}/w"),
                        rf"{tmp_path}/no_route"),
      "locnet_group_override": (("experiments.locnet", "--config",
                                 "experiments/configs/locnet.py:smoke", "--config.model_kwargs=3",
                                 f"--workdir={tmp_path}/w"),
                                r"\[model_kwargs\]: is a group of fields"),
      "make_routes_size": (("experiments.make_routes", "--out", str(tmp_path / "r"),
                            "--size", "100x100"),
                           r"\[--size\]: size 100x100: ViZDoom frames are 4:3"),
      "half_set_cluster_env": (_vonet(f"--workdir={tmp_path}/w"),
                               r"\[JAX_NUM_PROCESSES\]: the coordinator address is set "
                               r"\(127.0.0.1:1\), so JAX_NUM_PROCESSES must be an integer"),
  }[case]
  env = {"JAX_COORDINATOR_ADDRESS": "127.0.0.1:1"} if case == "half_set_cluster_env" else {}
  p = _cli(*args, env=env)
  assert p.returncode == 2, (p.returncode, p.stderr[-2000:])
  assert "Traceback" not in p.stderr
  errors = [l for l in p.stderr.splitlines() if l.startswith("error:")]
  assert len(errors) == 1, p.stderr[-2000:]
  import re
  assert re.search(expected, errors[0]), errors[0]
  assert not (tmp_path / "w").exists() or case in ("missing_route",)
