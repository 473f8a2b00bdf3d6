"""The trained networks as pure functions that other JAX code can `jit`, `vmap` or `grad`.

>>> import jax
>>> net = load("runs/vonet")                                   # doctest: +SKIP
>>> pred = jax.jit(net.predict_vo)(net.state, img_prev, img_cur)   # [B, 4]  # doctest: +SKIP
>>> places = load("runs/locnet")                               # doctest: +SKIP
>>> probs = jax.jit(places.predict_places)(places.state, img)  # [B, K]  # doctest: +SKIP
>>> xy_yaw = places.node_poses[probs.argmax(-1)]               # [B, 3]  # doctest: +SKIP

`state` is a plain pytree `{"params": ..., "model_state": ...}` of arrays; the functions close
over the static network definition only, so a user's function can take `state` as an argument
(e.g. to `vmap` over ensembles or to differentiate with respect to the images). A `Network`
returns the same function object on every access, so `jax.jit(net.predict_vo)` traces and
compiles once per input shape. Loading reads the checkpoint (`jtopo.checkpoints.load`) and never
imports the training code.

Images are `[B, H, W, C]`, uint8 (0..255) or float in [0, 1], of the size the network was
trained on (`Network.image_hw`); an unbatched image or one of another size is refused with a
ValueError naming the argument, and float images outside [0, 1] or holding NaN or infinite
values give a `UserWarning` at run time, also inside `jit`.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import pathlib
import warnings
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from jtopo import checkpoints, geometry, pure
from jtopo.errors import CheckpointError
from jtopo.models import layers

# Written by training beside the checkpoints: the route trained on and, for place networks,
# the poses of the classes (`jtopo.train.workdir`).
TRAIN_ROUTE_JSON = "train_route.json"


def _warn_nonfinite(fn_name: str, key: str, count) -> None:
  """Warns (`UserWarning`) when an input holds NaN or infinite values; a host callback."""
  count = int(count)
  if count:
    warnings.warn(f"{fn_name}: {key} holds {count} NaN or infinite value(s); the predictions "
                  "of the images holding them are NaN", UserWarning, stacklevel=3)


def _check_inputs(fn_name: str, input_keys, arrays, image_hw=None) -> None:
  """Shape checks with the argument's name (and the network's image size `image_hw`, where
  known), and run-time warnings for float inputs that are not finite or images outside [0, 1].

  Depth inputs (`[B, H, W]` or `[B, H, W, 1]` metres) have no range to check.
  """
  for key, x in zip(input_keys, arrays):
    if key.startswith("depth"):
      if getattr(x, "ndim", None) not in (3, 4):
        raise ValueError(f"{fn_name}: {key} must be a batch [B, H, W] or [B, H, W, 1], got "
                         f"shape {tuple(getattr(x, 'shape', ()))}")
    else:
      layers.check_image_batch(x, f"{fn_name}: {key}")
    if image_hw is not None and tuple(x.shape[1:3]) != tuple(image_hw):
      raise ValueError(f"{fn_name}: {key} has images of {x.shape[1]}x{x.shape[2]} (HxW), but the "
                       f"network was trained on {image_hw[0]}x{image_hw[1]}; resize them to "
                       "that size")
    if jnp.issubdtype(x.dtype, jnp.floating):
      bad = jnp.sum(~jnp.isfinite(x))
      if isinstance(bad, jax.core.Tracer):
        jax.debug.callback(functools.partial(_warn_nonfinite, fn_name, key), bad)
      else:
        _warn_nonfinite(fn_name, key, bad)
    if key.startswith("depth"):
      continue
    if x.shape[-1] != 3:
      raise ValueError(f"{fn_name}: {key} must be RGB images [B, H, W, 3], got {x.shape[-1]} "
                       f"channel(s) in shape {tuple(x.shape)}")
    if jnp.issubdtype(x.dtype, jnp.floating) and isinstance(x, jax.core.Tracer):
      # Traced values are unknown here: check them when the compiled function runs. Concrete
      # ones are checked by `layers.normalize_image` itself.
      jax.debug.callback(layers.warn_image_range, jnp.min(x), jnp.max(x))


def make_predict_vo(model_def: pure.ModelDef, image_hw=None) -> Callable:
  """`predict_vo(state, *inputs) -> [B, 4]` `[dx, dy, sin dθ, cos dθ]` (eval mode).

  The inputs are the network's `model_def.input_keys`, in order: `(img_prev, img_cur)` for an
  image network, `(depth_prev, depth_cur)` for a depth one and `(img_prev, img_cur,
  depth_prev, depth_cur)` for an RGB-D one. Images are `[B, H, W, C]`, uint8 or float in
  [0, 1]; depth images `[B, H, W, 1]` (or `[B, H, W]`) in metres. With `image_hw` (the size
  the network was trained on) inputs of another size are a ValueError; NaN or infinite input
  values give a `UserWarning` at run time.
  """
  if model_def.task != "vo":
    raise ValueError(f"this network is a {model_def.task!r} network, not visual odometry")
  keys = model_def.input_keys

  def predict_vo(state, *inputs):
    if len(inputs) != len(keys):
      raise TypeError(f"predict_vo takes the network's {len(keys)} inputs ({', '.join(keys)}) "
                      f"after state, got {len(inputs)}")
    _check_inputs("predict_vo", keys, inputs, image_hw)
    if inputs[0].shape[0] == 0:  # an empty batch: no motion to predict (the shape is static)
      return jnp.zeros((0, 4), jnp.float32)
    out, _ = pure.apply_model(model_def, state["params"], state["model_state"], inputs,
                              train=False)
    return out

  return predict_vo


MIRROR_SIGNS = (1.0, -1.0, -1.0, 1.0)  # `[dx, dy, sin dθ, cos dθ]` of the mirrored motion


def mirror_averaged(predict_vo: Callable) -> Callable:
  """`predict_vo` averaged with its prediction on the pair mirrored left to right.

  A mirrored pair shows the mirrored motion `[dx, -dy, -sin dθ, cos dθ]`: its prediction,
  mirrored back, is a second estimate of the same motion, and the mean of the two is exactly
  mirror-symmetric (a network's bias to one side cancels). Twice the compute of one prediction.

  >>> biased = lambda state, a, b: jnp.array([[1.0, 0.25, 0.125, 1.0]])  # always to the left
  >>> img = jnp.zeros((1, 8, 8, 3))
  >>> mirror_averaged(biased)(None, img, img).tolist()
  [[1.0, 0.0, 0.0, 1.0]]
  """

  def predict(state, *images):
    direct = predict_vo(state, *images)
    # Axis 2 is the width of `[B, H, W, C]` images and of `[B, H, W]` depth images alike.
    mirrored = predict_vo(state, *(jnp.flip(x, axis=2) for x in images))
    return 0.5 * (direct + mirrored * jnp.asarray(MIRROR_SIGNS, mirrored.dtype))

  return predict


def make_predict_places(model_def: pure.ModelDef, image_hw=None) -> Callable:
  """`predict_places(state, img) -> [B, K]` softmax probabilities over the route's places.

  `image_hw` and the warnings as in `make_predict_vo`.
  """
  if model_def.task != "place":
    raise ValueError(f"this network is a {model_def.task!r} network, not a place classifier")

  def predict_places(state, img):
    _check_inputs("predict_places", model_def.input_keys, (img,), image_hw)
    logits, _ = pure.apply_model(model_def, state["params"], state["model_state"], (img,),
                                 train=False)
    return jax.nn.softmax(logits, axis=-1)

  return predict_places


PLACE_POSITION_WINDOW = 2


def place_position(probs, node_poses, window: int = PLACE_POSITION_WINDOW):
  """Metric positions `[..., 2]` between the places, from place probabilities `[..., K]`.

  The probability-weighted mean of the `(x, y)` of the arg-max place and of its `window`
  neighbours on each side in the places' order (key-frames are numbered along the mapping run,
  so these are its neighbours along the route; at either end of the numbering the window is
  cut, not wrapped). A classifier that spreads its probability over a key-frame and its
  neighbour (soft targets, `label_sigma_m`) thus places the image between them; `window=0` is
  the arg-max place itself. A pure function of arrays: `jit`, `vmap` and `grad` (with respect
  to `probs`) go through it.

  >>> nodes = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0], [9.0, 0.0, 0.0]])
  >>> np.asarray(place_position(jnp.array([0.1, 0.6, 0.3, 0.0]), nodes, window=1)).round(3)
  array([1.2, 0. ], dtype=float32)
  """
  if window < 0:
    raise ValueError(f"window: must be >= 0, got {window}")
  probs = jnp.asarray(probs)
  xy = jnp.asarray(node_poses, probs.dtype)[:, :2]
  k = xy.shape[0]
  if probs.shape[-1] != k:
    raise ValueError(f"probs: {probs.shape[-1]} places, node_poses: {k}")
  top = jnp.argmax(probs, axis=-1)
  idx = top[..., None] + jnp.arange(-window, window + 1)
  inside = (idx >= 0) & (idx < k)
  idx = jnp.clip(idx, 0, k - 1)
  w = jnp.where(inside, jnp.take_along_axis(probs, idx, axis=-1), 0.0)
  w = w / jnp.maximum(jnp.sum(w, axis=-1, keepdims=True), jnp.finfo(probs.dtype).tiny)
  return jnp.sum(w[..., None] * xy[idx], axis=-2)


# The sequence smoother's defaults (`place_sequence`), in units that carry across maps and frame
# rates: node spacings, and the distance a frame moves.
PLACE_SEQUENCE_SIGMA = 0.6
PLACE_SEQUENCE_EVIDENCE = 0.7
PLACE_SEQUENCE_FLOOR = 1e-3
_PLACE_SEQUENCE_EPS = 1e-6
_PLACE_SEQUENCE_MIN_TEMPERATURE = 0.05


def place_sequence(probs, node_poses, *, step_m=None, temperature=None,
                   sigma: float = PLACE_SEQUENCE_SIGMA, floor: float = PLACE_SEQUENCE_FLOOR):
  """The place probabilities `[N, K]` of an image sequence, smoothed over the sequence.

  A hidden Markov model over the `K` places, run forward and backward over the `N` frames
  (offline: each frame's posterior uses the frames before and after it). No odometry: between
  two frames the robot moves to a place near the one it was at, with Gaussian weights over
  the places' distance, of standard deviation `hypot(sigma * spacing, step_m)` (`spacing`: the
  map's node spacing, the median distance of a node to its nearest other node; `step_m`: the
  distance a frame moves); a share `floor` of the mass goes anywhere on the map, so the
  sequence can recover from a stretch of wrong predictions. Each frame's evidence is its
  probabilities raised to `temperature`: consecutive frames of one place are nearly the same
  image, so a frame adds about the share of a node spacing it moves of independent evidence;
  by default `PLACE_SEQUENCE_EVIDENCE * step_m / spacing`, clipped to [0.05, 1]. Without
  `step_m` the step is the median distance between consecutive frames' `place_position`s
  (robust to the wrong frames). Feed the result to `place_position` or take its arg-max. A pure
  function of arrays (`lax.scan`): `jit` and `grad` (with respect to `probs`) go through it. It
  holds `[K, K]` transitions and `[N, K]` messages in memory.

  Args:
    probs: `[N, K]` the classifier's probabilities of the frames, in the order they were taken.
    node_poses: `[K, 3]` (or `[K, 2]`) the places' poses; only `(x, y)` is used.
    step_m: the distance between consecutive frames (m, > 0); default: estimated (above).
    temperature: the exponent of each frame's probabilities (> 0; 1: independent frames);
      default: from the step (above).
    sigma: the motion noise of a frame beyond its step, in node spacings (> 0).
    floor: the share of the mass spread over every place at each frame, in [0, 1).

  Returns:
    `[N, K]` posteriors, each row summing to 1.

  >>> nodes = np.stack([np.arange(5.0), np.zeros(5), np.zeros(5)], -1)
  >>> p = np.full((7, 5), 0.02)
  >>> p[:, 2] = 0.92; p[3] = np.roll(p[3], 2)  # frame 3 points at a far place
  >>> np.asarray(place_sequence(p, nodes)).argmax(axis=1)
  array([2, 2, 2, 2, 2, 2, 2])
  """
  if not sigma > 0:
    raise ValueError(f"sigma: must be > 0, got {sigma}")
  if step_m is not None and not step_m > 0:
    raise ValueError(f"step_m: must be > 0, got {step_m}")
  if temperature is not None and not temperature > 0:
    raise ValueError(f"temperature: must be > 0, got {temperature}")
  if not 0.0 <= floor < 1.0:
    raise ValueError(f"floor: must be in [0, 1), got {floor}")
  probs = jnp.asarray(probs)
  if not jnp.issubdtype(probs.dtype, jnp.floating):
    probs = probs.astype(jnp.float32)
  xy = jnp.asarray(node_poses, probs.dtype)[:, :2]
  k = xy.shape[0]
  if probs.ndim != 2 or probs.shape[-1] != k:
    raise ValueError(f"probs: expected [N, {k}] (one column a place of node_poses), "
                     f"got {list(probs.shape)}")
  if probs.shape[0] == 0:
    return probs
  d = jnp.linalg.norm(xy[:, None] - xy[None], axis=-1)
  spacing = jnp.median(jnp.min(jnp.where(jnp.eye(k, dtype=bool), jnp.inf, d), axis=1)) \
      if k > 1 else jnp.ones((), probs.dtype)
  spacing = jnp.where(spacing > 1e-6, spacing, 1.0)
  if step_m is None:
    pos = jax.lax.stop_gradient(place_position(probs, node_poses))  # a setting, not an output
    step_m = (jnp.median(jnp.linalg.norm(pos[1:] - pos[:-1], axis=-1)) if len(pos) > 1
              else jnp.zeros((), probs.dtype))
  if temperature is None:
    temperature = jnp.clip(PLACE_SEQUENCE_EVIDENCE * step_m / spacing,
                           _PLACE_SEQUENCE_MIN_TEMPERATURE, 1.0)
  logt = -0.5 * jnp.square(d) / (jnp.square(sigma * spacing) + jnp.square(step_m))
  trans = jnp.exp(logt - jnp.max(logt, axis=1, keepdims=True))
  trans = (1.0 - floor) * trans / jnp.sum(trans, axis=1, keepdims=True) + floor / k
  evidence = jnp.power(probs + _PLACE_SEQUENCE_EPS, temperature)

  def normalize(b):
    return b / jnp.maximum(jnp.sum(b), jnp.finfo(b.dtype).tiny)

  def forward(belief, e):
    belief = normalize((belief @ trans) * e)
    return belief, belief

  def backward(message, e_next):
    message = normalize(trans @ (message * e_next))
    return message, message

  first = normalize(evidence[0])
  _, alphas = jax.lax.scan(forward, first, evidence[1:])
  alphas = jnp.concatenate([first[None], alphas])
  last = jnp.full((k,), 1.0 / k, probs.dtype)
  _, betas = jax.lax.scan(backward, last, evidence[1:], reverse=True)
  betas = jnp.concatenate([betas, last[None]])
  return jax.vmap(normalize)(alphas * betas)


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
    node_poses: for a place network, `[K, 3]` float64 poses `(x_m, y_m, yaw_rad)` of its K
      classes (the key-frames of the route it learned), so class `k` is at `node_poses[k]`;
      None for VO networks and for checkpoints without a training record.
  """
  state: Any
  meta: dict
  step: int
  model_def: pure.ModelDef
  node_poses: np.ndarray | None = None

  @property
  def task(self) -> str:
    return self.model_def.task

  @property
  def input_keys(self) -> tuple[str, ...]:
    """The inputs `predict_vo` / `predict_places` take after `state`, in order."""
    return self.model_def.input_keys

  @property
  def image_hw(self) -> tuple[int, int] | None:
    hw = self.meta.get("image_hw")
    return tuple(hw) if hw else None

  @functools.cached_property
  def predict_vo(self) -> Callable:
    """`predict_vo(state, *inputs) -> [B, 4]` (`make_predict_vo`): one function object per
    network."""
    return make_predict_vo(self.model_def, self.image_hw)

  @functools.cached_property
  def predict_places(self) -> Callable:
    """`predict_places(state, img) -> [B, K]`: one function object per network."""
    return make_predict_places(self.model_def, self.image_hw)


def load(workdir, *, step: int | None = None) -> Network:
  """Loads the latest (or `step`'s) checkpoint of a training workdir.

  Raises:
    CheckpointError: no checkpoint, a newer format, or parameters that do not fit the model.
  """
  loaded = checkpoints.load(workdir, step=step)
  node_poses = None
  if loaded.model_def.task == "place":
    node_poses = _node_poses(pathlib.Path(workdir).absolute(), loaded.meta)
  return Network(state=loaded.state, meta=loaded.meta, step=loaded.step,
                 model_def=loaded.model_def, node_poses=node_poses)


def _node_poses(root: pathlib.Path, meta: dict) -> np.ndarray | None:
  """The class poses from the workdir's `train_route.json` (None when it has none).

  Raises:
    CheckpointError: an unreadable record, or one whose node count is not the class count.
  """
  candidates = [root / TRAIN_ROUTE_JSON]
  if root.name == checkpoints.CHECKPOINT_DIR:  # the checkpoints folder itself was given
    candidates.append(root.parent / TRAIN_ROUTE_JSON)
  path = next((c for c in candidates if c.is_file()), None)
  if path is None:
    return None
  try:
    rec = json.loads(path.read_text())
    poses = rec.get("node_poses") if isinstance(rec, dict) else None
    if poses is None:
      return None
    poses = np.asarray(poses, np.float64).reshape(-1, 3)
  except (OSError, ValueError) as e:
    raise CheckpointError(path, f"cannot read the node poses: {e}", key="node_poses") from None
  kwargs = meta.get("model_kwargs") or {}
  classes = kwargs.get("num_places", kwargs.get("num_classes"))
  if classes is not None and int(classes) != len(poses):
    raise CheckpointError(path, f"holds {len(poses)} node poses, but the network has "
                          f"{int(classes)} classes", key="node_poses")
  return poses


def load_vo(workdir, *, step: int | None = None):
  """`(predict_vo, state)` of a VO workdir."""
  net = load(workdir, step=step)
  return net.predict_vo, net.state


def load_places(workdir, *, step: int | None = None):
  """`(predict_places, state)` of a place-classifier workdir (`load(...).node_poses`: poses)."""
  net = load(workdir, step=step)
  return net.predict_places, net.state
