"""The two tasks jtopo trains, visual odometry and place recognition, as objects.

A `Task` owns everything that differs between them: the batch fields (`input_keys`,
`target_key`), the loss, the route's datasets it reads, the Grain datasets of training and
evaluation, the prediction function of `jtopo.inference`, and its evaluation on the query run
(Tables 1-2 or 3-4, and the prediction files). The loop asks the task of a config's model
(`for_model(config.model)`) and never branches on its name.

>>> for_model("vonet").target_key, for_model("locnet121").target_key
('target', 'label')
>>> for_model("depthvo").input_keys("depth")
('depth_prev', 'depth_cur')
"""

from __future__ import annotations

import io
import operator
import pathlib
from typing import Any, Callable

import jax
import numpy as np
from jax.experimental import multihost_utils

from jtopo import atomic, errors, inference, models, pure
from jtopo import poses as poses_lib
from jtopo.data import keyframes, pipeline
from jtopo.errors import ConfigError
from jtopo.train import evaluation, losses


class Task:
  """What a task trains on and how it is scored; `VO` and `PLACES` are the two instances.

  Attributes:
    name: `"vo"` or `"place"`, as `jtopo.models.ModelSpec.task` and the checkpoints' `task`.
    target_key: the batch field the loss compares the network's output with.
    data_kind: the route's TFDS datasets it reads (`tfds_builders.build_datasets(kinds=...)`).
    loss_names: the losses of `losses.LOSSES` that fit the task's outputs.
    takes_pairs: whether the config's VO pair sampling (`pair_gaps`, ...) applies.
    example_noun: what one training example is called in messages.
    eval_keys: the batch fields kept beside the outputs in evaluation.
    sources: `RouteDatasets -> {run: source}`, the runs' random-access sources of this task.
    train_dataset: `(source, **kwargs) -> grain.MapDataset`, shuffled, batched training
      examples (`pipeline.vo_dataset` / `place_dataset`).
    eval_dataset: the same for every example once, in order (`pipeline.vo_eval_dataset` /
      `place_eval_dataset`).
    predict_fn: `model_def -> predict(state, *inputs)`, the task's pure prediction function
      of `jtopo.inference`.
  """
  name: str
  target_key: str
  data_kind: str
  loss_names: tuple[str, ...]
  takes_pairs: bool = False
  example_noun: str = "examples"
  eval_keys: tuple[str, ...] = ("frame",)
  sources: Callable[[Any], dict]
  train_dataset: Callable[..., Any]
  eval_dataset: Callable[..., Any]
  predict_fn: Callable[[pure.ModelDef], Callable]

  def input_keys(self, inputs: str) -> tuple[str, ...]:
    """The batch fields a network of this task reading `inputs` ("image"/"depth") takes."""
    return pure.INPUT_KEYS[self.name, inputs]

  def source(self, ds, run: str, key: str):
    """Run `run`'s source, else `ConfigError [key]` naming the runs the route has."""
    sources = self.sources(ds)
    if run not in sources:
      raise ConfigError(None, f"the route has no run {run!r} (has {sorted(sources)})", key=key)
    return sources[run]

  def loss_fn(self, loss: str = "eq1", beta: float = losses.DEFAULT_BETA
              ) -> Callable[[jax.Array, jax.Array], tuple[jax.Array, dict]]:
    """`(outputs, targets) -> (loss, terms)` for a loss name (see `losses.LOSSES`)."""
    if loss not in losses.LOSSES:
      raise ValueError(f"unknown loss {loss!r}; known: {sorted(losses.LOSSES)}")
    if loss not in self.loss_names:
      raise ValueError(f"loss {loss!r} does not fit task {self.name!r} (places use 'xent', VO "
                       f"'eq1' or 'l2')")
    if loss == "eq1":
      return lambda out, tgt: losses.vo_loss(out, tgt, beta=beta)
    return losses.LOSSES[loss]

  def train_loss_fn(self, config, ds) -> Callable[[jax.Array, jax.Array], tuple[jax.Array, dict]]:
    """The loss a run of `config` minimises on the route's datasets `ds`: `loss_fn` of
    `config.loss` and `config.beta` (places: soft targets with `config.label_sigma_m > 0`)."""
    return self.loss_fn(config.loss, config.beta)

  def model_kwargs(self, kwargs: dict, ds) -> dict:
    """The constructor arguments of a network trained on `ds` (places: their number)."""
    return dict(kwargs)

  def node_poses(self, ds) -> np.ndarray | None:
    """`[K, 3]` poses of the classes a network trained on `ds` learns (places), else None."""
    return None

  def learned_node_poses(self, train_route_record: dict, train_route) -> np.ndarray | None:
    """The class poses of a trained network (places): those of its `train_route.json`, else
    those of its training route's topological map; None for a task without classes."""
    return None

  def init_network(self, config, ds):
    """`config.model` for the route's datasets `ds`, initialised from `model_key(config.seed)`
    and split at the pure boundary: `(model_def, params, model_state, model_kwargs)`.

    Raises:
      ConfigError [model_kwargs]: the model cannot be built with these arguments.
    """
    kwargs = {k: (tuple(v) if isinstance(v, list) else v)
              for k, v in self.model_kwargs(dict(config.model_kwargs), ds).items()}
    try:
      model = models.init_model(config.model, key=model_key(config.seed), **kwargs)
    except (TypeError, ValueError) as e:
      raise ConfigError(None, f"cannot build {config.model!r}: {e}", key="model_kwargs") from None
    model_def, params, model_state = pure.split_model(model, self.name,
                                                      models.spec(config.model).inputs)
    return model_def, params, model_state, kwargs

  def evaluate(self, predict: Callable, variables, source, run, *, config, workdir, tag: str,
               depth: bool, node_poses=None) -> dict:
    """Predicts every example of `source` (run `run` of the route) and scores them; process 0
    also writes the prediction files `<workdir>/<kind>_predictions_<tag>.csv` and the like.

    `predict(variables, batch) -> outputs` is `steps.sharded_predict(self.predict_fn(...))`.
    """
    with errors.config_errors(batch_size="eval_batch_size"):
      ds = self.eval_dataset(source, batch_size=config.eval_batch_size,
                             image_hw=tuple(config.image_hw), shard_index=jax.process_index(),
                             shard_count=jax.process_count(), depth=depth)
    out, extra = predict_dataset(predict, variables, ds, self.eval_keys)
    order = np.argsort(extra["frame"], kind="stable")
    out, extra = out[order], {k: v[order] for k, v in extra.items()}
    return self._score(out, extra, run, config=config, workdir=pathlib.Path(workdir), tag=tag,
                       node_poses=node_poses)

  def _score(self, out, extra, run, *, config, workdir, tag, node_poses) -> dict:
    raise NotImplementedError


class _VisualOdometry(Task):
  name, target_key, data_kind = "vo", "target", "vo"
  loss_names = ("eq1", "l2")
  takes_pairs, example_noun = True, "pairs"
  sources = operator.attrgetter("vo")
  train_dataset = staticmethod(pipeline.vo_dataset)
  eval_dataset = staticmethod(pipeline.vo_eval_dataset)
  predict_fn = staticmethod(inference.make_predict_vo)

  def _score(self, pred, extra, run, *, config, workdir, tag, node_poses) -> dict:
    frames, fr = np.asarray(run.frames), extra["frame"]
    if not np.array_equal(fr, frames[1:]):
      raise RuntimeError("the evaluation pairs do not cover the query run's frames in order")
    out, est = evaluation.vo_results(pred, np.asarray(run.poses, np.float64),
                                     tuple(config.eval_lengths_m) or None)
    if jax.process_index() == 0:
      write_csv(workdir / f"vo_predictions_{tag}.csv", "frame,dx_m,dy_m,sin_dyaw,cos_dyaw",
                np.column_stack([fr, pred]))
      # A route CSV (frame, timestamp_s, x_m, y_m, yaw_rad): what `experiments.fuse`,
      # `experiments.trajectory_error` and `experiments.export_trajectory` read.
      poses_lib.write_route_csv(workdir / f"vo_trajectory_{tag}.csv", poses_lib.RouteTrajectory(
          frames, run.trajectory.timestamps_s, est))
    return out


class _PlaceRecognition(Task):
  name, target_key, data_kind = "place", "label", "places"
  loss_names = ("xent",)
  eval_keys = ("frame", "pose", "label")
  sources = operator.attrgetter("places")
  train_dataset = staticmethod(pipeline.place_dataset)
  eval_dataset = staticmethod(pipeline.place_eval_dataset)
  predict_fn = staticmethod(inference.make_predict_places)

  def train_loss_fn(self, config, ds):
    if not config.label_sigma_m > 0:
      return super().train_loss_fn(config, ds)
    soft = losses.soft_place_targets(ds.topomap.node_poses, config.label_sigma_m)
    return lambda out, labels: losses.place_loss(out, labels, soft)

  def model_kwargs(self, kwargs: dict, ds) -> dict:
    return {**kwargs, "num_places": int(ds.topomap.num_nodes)}

  def node_poses(self, ds) -> np.ndarray:
    # The classes are the training route's nodes: their poses come from its topological map.
    return ds.topomap.node_poses

  def learned_node_poses(self, train_route_record: dict, train_route) -> np.ndarray:
    if "node_poses" in train_route_record:
      return np.asarray(train_route_record["node_poses"], np.float64)
    return keyframes.TopologicalMap.load(train_route).node_poses

  def _score(self, probs, extra, run, *, config, workdir, tag, node_poses) -> dict:
    if not np.all(np.diff(extra["frame"]) > 0):
      raise RuntimeError("the evaluation images are not the run's frames in order")
    out = evaluation.place_results(probs, extra["pose"], node_poses, extra["label"])
    if jax.process_index() == 0:
      top = np.argmax(probs, axis=-1)
      write_csv(workdir / f"place_predictions_{tag}.csv",
                "frame,node,probability,x_m,y_m,yaw_rad",
                np.column_stack([extra["frame"], top, probs[np.arange(len(top)), top],
                                 node_poses[top]]))
      np.save(workdir / f"place_probabilities_{tag}.npy", probs.astype(np.float32))
    return out


VO = _VisualOdometry()
PLACES = _PlaceRecognition()
TASKS = {t.name: t for t in (VO, PLACES)}


def get(name: str) -> Task:
  """The task called `name` (`"vo"` or `"place"`)."""
  if name not in TASKS:
    raise ValueError(f"unknown task {name!r}; known: {', '.join(TASKS)}")
  return TASKS[name]


def for_model(model: str) -> Task:
  """The task of the model called `model` (a key of `jtopo.models.MODELS`)."""
  return TASKS[models.spec(model).task]


def model_key(seed: int):
  """The key of the model's RNG streams (initialisation, dropout): `fold_in(key(seed), 0)`."""
  return jax.random.fold_in(jax.random.key(seed), 0)


def predict_dataset(predict: Callable, variables, dataset, keys) -> tuple[np.ndarray, dict]:
  """`predict(variables, batch)` over an eval dataset: the host outputs of the valid examples
  and their fields `keys`, in the dataset's order (all processes' examples on every one)."""
  outs, valid, extra = [], [], {k: [] for k in keys}
  for batch in pipeline.make_iterator(dataset, 0):
    y = predict(variables, batch)
    if jax.process_count() > 1:
      y = multihost_utils.process_allgather(y, tiled=True)
      batch = {k: multihost_utils.process_allgather(np.asarray(batch[k]), tiled=True)
               for k in (*keys, "valid")}
    outs.append(np.asarray(y))
    valid.append(np.asarray(batch["valid"]))
    for k in keys:
      extra[k].append(np.asarray(batch[k]))
  v = np.concatenate(valid)
  return np.concatenate(outs)[v], {k: np.concatenate(x)[v] for k, x in extra.items()}


def write_csv(path: pathlib.Path, header: str, rows: np.ndarray) -> None:
  """`rows` as a CSV with `header`, written atomically (`jtopo.atomic`)."""
  text = io.StringIO()
  np.savetxt(text, rows, delimiter=",", header=header, comments="", fmt="%.9g")
  atomic.write_text(path, text.getvalue())
