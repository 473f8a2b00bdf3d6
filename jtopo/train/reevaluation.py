"""`evaluate_workdir(workdir, ...)`: a finished training workdir evaluated on another run, route
or ViZDoom condition, as training evaluates it.

The network is loaded as a user loads it (`jtopo.inference.load`) and its task's prediction
function runs on the evaluation data (`jtopo.train.tasks.Task.evaluate`): the same function
and the same scores as the evaluation at the end of training. Place predictions are looked up
in the classes the network learned, the training route's key-frames recorded in
`train_route.json`.
"""

from __future__ import annotations

import os
import pathlib

import jax
import ml_collections

from jtopo import inference, pure
from jtopo import sim
from jtopo.data import keyframes
from jtopo.data import route as route_lib
from jtopo.errors import ConfigError
from jtopo.train import input_pipeline, steps, tasks
from jtopo.train import workdir as workdir_lib


def evaluate_workdir(workdir, *, route=None, eval_run: str = "query_run",
                     query_conditions: str | None = None, mirror_average: bool = False) -> dict:
  """Evaluates a trained workdir's latest checkpoint on another run, route or condition.

  Args:
    workdir: a finished (or checkpointed) training workdir.
    route: a route folder; default: the training route, or with `query_conditions` the default
      ViZDoom route of the run's `route_kwargs` rendered with that query condition
      (`"clean"`, `"monsters"`, `"light"`, `"both"`).
    eval_run: the traversal to evaluate on.
    query_conditions: see `route`.
    mirror_average: a VO network's predictions averaged with those of the mirrored pairs
      (`jtopo.inference.mirror_averaged`); the results' tag and file end in `_mirror`.

  Writes `results_<tag>.json` and the predictions (`vo_predictions_<tag>.csv`, ...) beside the
  training results, `<tag>` being `<route>_<run>[_<conditions>][_mirror]`, `<route>` the
  route's name, followed by `-` and the first 8 digits of its fingerprint for any route but the
  training route; returns the results, `tag` among them, and a `warning` when `eval_run` is a
  run the network trained on.

  Raises:
    ConfigError: a place network evaluated on a route of another source (another map): its
      classes are the training route's places.
  """
  workdir = pathlib.Path(workdir).absolute()
  recorded = workdir_lib.read_config(workdir)  # config.json with the recorded changes
  if not recorded:
    raise ConfigError(workdir / workdir_lib.CONFIG_JSON, "missing: not a training workdir")
  config = ml_collections.ConfigDict(recorded)
  config.image_hw = tuple(config.image_hw)
  net = inference.load(workdir)
  task, depth = tasks.get(net.task), net.meta.get("inputs", "image") in pure.DEPTH_INPUTS
  if mirror_average and net.task != "vo":
    raise ConfigError(workdir, f"mirror averaging is for visual odometry; this is a {net.task} "
                      "network (a mirrored place is another place)", key="mirror_average")
  trained_on = workdir_lib.read_train_route(workdir)
  if trained_on:
    train_route = route_lib.Route.open(trained_on["route"])
  else:
    train_route = input_pipeline.resolve_route(config)
  eval_route = _eval_route(config, workdir, train_route, route, query_conditions)
  same_route = eval_route.root.resolve() == train_route.root.resolve()
  if net.task == "place" and not same_route and eval_route.source != train_route.source:
    raise ConfigError(eval_route.root / route_lib.ROUTE_JSON, f"is a route of "
                      f"{eval_route.source or 'an unnamed source'!r}, but the place network's "
                      f"classes are key-frames of {train_route.source or 'an unnamed source'!r} "
                      f"({train_route.root}): its places are not on this route's map",
                      key="source")
  input_pipeline.check_depth(config, eval_route, (eval_run,))
  with config.unlocked():
    config.eval_run = eval_run
    config.data_dir = ""
  ds = input_pipeline.open_data(config, eval_route)
  source = task.source(ds, eval_run, "eval_run")
  node_poses = task.learned_node_poses(trained_on, train_route)
  mesh = steps.make_mesh()
  predict_fn = task.predict_fn(net.model_def)
  if mirror_average:
    predict_fn = inference.mirror_averaged(predict_fn)
  predict = steps.sharded_predict(predict_fn, net.model_def.input_keys, mesh)
  variables = jax.device_put(net.state, jax.sharding.NamedSharding(
      mesh, jax.sharding.PartitionSpec()))
  name = "".join(c if c.isalnum() or c in "-_" else "_" for c in eval_route.name)
  if not same_route:
    # Routes of one map and seed share their name (other frames, doors or conditions): the
    # route's fingerprint keeps their results apart.
    name += f"-{keyframes.route_fingerprint(eval_route)[:8]}"
  tag = f"{name}_{eval_run}" + (f"_{query_conditions}" if query_conditions else "")
  tag += "_mirror" if mirror_average else ""
  out = task.evaluate(predict, variables, source, eval_route[eval_run], config=config,
                      workdir=workdir, tag=tag, depth=depth, node_poses=node_poses)
  out.update(method=config.method, model=config.model, task=task.name,
             route=os.fspath(eval_route.root), route_name=eval_route.name, eval_run=eval_run,
             query_conditions=query_conditions or eval_route.meta.get("query_conditions"),
             train_steps=net.step, num_params=net.meta.get("num_params", 0),
             mirror_average=bool(mirror_average), tag=tag)
  if same_route and eval_run in list(config.get("train_runs", ())):
    out["warning"] = (f"{eval_run} is a run the network trained on (train_runs "
                      f"{', '.join(config.train_runs)}): its scores are training scores, not "
                      "those of unseen frames")
  train_time = workdir_lib.read_train_time(workdir)
  if train_time is not None:
    out["train_time_s"] = train_time
  if jax.process_index() == 0:
    workdir_lib.write_json(workdir / f"results_{tag}.json", out, indent=2, sort_keys=True,
                           default=str)
  return out


def _eval_route(config, workdir: pathlib.Path, train_route, route, query_conditions):
  """The route to evaluate on: `route`, the default route with `query_conditions`, or the
  training route."""
  if route is not None:
    return route_lib.Route.open(route)
  if query_conditions is None:
    return train_route
  if config.route:
    raise ConfigError(workdir / workdir_lib.CONFIG_JSON, f"query conditions render the default "
                      f"ViZDoom route, but this run trained on {config.route}; render that "
                      f"route's conditions with experiments.make_routes and pass it as the route",
                      key="route")
  kw = dict(config.route_kwargs, query_conditions=query_conditions, progress=False)
  return sim.default_route(**kw)
