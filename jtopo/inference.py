"""The trained networks as pure functions that other JAX code can `jit`, `vmap` or `grad`.

>>> import jax
>>> net = load("runs/vonet")                                   # doctest: +SKIP
>>> pred = jax.jit(net.predict_vo)(net.state, img_prev, img_cur)   # [B, 4]  # doctest: +SKIP
>>> places = load("runs/locnet")                               # doctest: +SKIP
>>> probs = jax.jit(places.predict_places)(places.state, img)  # [B, K]  # doctest: +SKIP

`state` is a plain pytree `{"params": ..., "model_state": ...}` of arrays; the functions close
over the static network definition only, so a user's function can take `state` as an argument
(e.g. to `vmap` over ensembles or to differentiate with respect to the images). Loading reads the
checkpoint (`jtopo.checkpoints.load`) and never imports the training code.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp

from jtopo import checkpoints, geometry, pure


def make_predict_vo(model_def: pure.ModelDef) -> Callable:
  """`predict_vo(state, img_prev, img_cur) -> [B, 4]` `[dx, dy, sin dθ, cos dθ]` (eval mode).

  Images are float32 `[B, H, W, C]` in [0, 1] (depth networks: `[B, H, W, 1]` metres).
  """
  if model_def.task != "vo":
    raise ValueError(f"this network is a {model_def.task!r} network, not visual odometry")

  def predict_vo(state, img_prev, img_cur):
    out, _ = pure.apply_model(model_def, state["params"], state["model_state"],
                              (img_prev, img_cur), train=False)
    return out

  return predict_vo


def make_predict_places(model_def: pure.ModelDef) -> Callable:
  """`predict_places(state, img) -> [B, K]` softmax probabilities over the route's places."""
  if model_def.task != "place":
    raise ValueError(f"this network is a {model_def.task!r} network, not a place classifier")

  def predict_places(state, img):
    logits, _ = pure.apply_model(model_def, state["params"], state["model_state"], (img,),
                                 train=False)
    return jax.nn.softmax(logits, axis=-1)

  return predict_places


def relative_pose(pred):
  """VO output `[..., 4]` -> relative SE(2) pose `[..., 3]` `(dx_m, dy_m, dyaw_rad)`."""
  return geometry.euler6_decode(jnp.asarray(pred))


@dataclasses.dataclass
class Network:
  """A loaded network: its `state` pytree and the pure prediction function of its task.

  Attributes:
    state: `{"params", "model_state"}` arrays.
    meta: the checkpoint metadata (model name, kwargs, task, image_hw, method, ...).
    step: the training step of the checkpoint.
    model_def: the static network definition (`jtopo.pure.ModelDef`).
  """
  state: Any
  meta: dict
  step: int
  model_def: pure.ModelDef

  @property
  def task(self) -> str:
    return self.model_def.task

  @property
  def image_hw(self) -> tuple[int, int] | None:
    hw = self.meta.get("image_hw")
    return tuple(hw) if hw else None

  @property
  def predict_vo(self) -> Callable:
    return make_predict_vo(self.model_def)

  @property
  def predict_places(self) -> Callable:
    return make_predict_places(self.model_def)


def load(workdir, *, step: int | None = None) -> Network:
  """Loads the latest (or `step`'s) checkpoint of a training workdir.

  Raises:
    CheckpointError: no checkpoint, a newer format, or parameters that do not fit the model.
  """
  loaded = checkpoints.load(workdir, step=step)
  return Network(state=loaded.state, meta=loaded.meta, step=loaded.step,
                 model_def=loaded.model_def)


def load_vo(workdir, *, step: int | None = None):
  """`(predict_vo, state)` of a VO workdir."""
  net = load(workdir, step=step)
  return net.predict_vo, net.state


def load_places(workdir, *, step: int | None = None):
  """`(predict_places, state)` of a place-classifier workdir."""
  net = load(workdir, step=step)
  return net.predict_places, net.state
