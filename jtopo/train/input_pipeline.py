"""The data of a training run: its route, the route's TFDS datasets and the Grain iterator.

* `resolve_route(config)`: `config.route`, or the default ViZDoom route of
  `config.route_kwargs`, rendered on first use;
* `open_data(config, route)`: builds (or reuses) the route's TFDS datasets of the config's task;
* `training_source(ds, config)`: the examples of `config.train_runs`, one run after another;
* `train_iterator(config, source, task)`: the seeded, shuffled, augmented batches of this
  process, as a checkpointable Grain iterator.

The shuffle seed is drawn from `jax.random.key(config.seed)` (`data_seed`), so a run is
reproducible and a resumed run, restoring the iterator's position, continues the same sequence.
"""

from __future__ import annotations

import os

import jax
from jax.experimental import multihost_utils

from jtopo import models, sim
from jtopo.data import pipeline, tfds_builders
from jtopo.data import route as route_lib
from jtopo.errors import ConfigError
from jtopo.train import checks, tasks


def resolve_route(config):
  """The route folder of a run: `config.route`, or the default ViZDoom route."""
  if config.route:
    return route_lib.Route.open(config.route)
  kw = dict(config.route_kwargs)
  kw.setdefault("progress", config.progress and jax.process_index() == 0)
  # The default route renders the training runs the config names (`train_run_3` needs 3).
  kw.setdefault("train_runs", default_route_train_runs(config))
  return sim.default_route(**kw)


def default_route_train_runs(config) -> int:
  """How many training runs the default route needs for `config.train_runs`: the largest
  `k` of a `train_run_<k>` it names (0 when it names none)."""
  prefix = route_lib.TRAIN_RUN_PREFIX
  return max([int(r[len(prefix):]) for r in config.train_runs
              if isinstance(r, str) and r.startswith(prefix) and r[len(prefix):].isdigit()],
             default=0)


def check_depth(config, route, runs) -> None:
  """Refuses, before any data is built, a network that reads depth on runs of `route` that
  have none.

  Raises:
    ConfigError [model]: a run of `runs` without depth images, named by its folder.
  """
  if not models.spec(config.model).reads_depth:
    return
  for run in runs:
    if run in route.traversals and not route[run].has_depth:
      raise ConfigError(route[run].root, f"has no depth images (depth/), and {config.model} "
                        "reads them; render the route with depth (make_routes --depth)",
                        key="model")


def open_data(config, route):
  """Builds (or reuses) the route's TFDS datasets; returns `RouteDatasets`."""
  data_dir = config.data_dir or os.fspath(route.root.parent / f"{route.root.name}.tfds")
  kinds = (tasks.for_model(config.model).data_kind,)
  # One process builds; the others wait and open the finished build.
  if jax.process_index() == 0:
    with checks.config_errors():
      ds = tfds_builders.build_datasets(route.root, data_dir, kinds=kinds,
                                        keyframe_kwargs=dict(config.keyframe_kwargs) or None)
  if jax.process_count() > 1:
    multihost_utils.sync_global_devices("jtopo:datasets-built")
    if jax.process_index() != 0:
      ds = tfds_builders.open_datasets(route.root, data_dir, kinds=kinds)
  return ds


def training_source(ds, config, task: tasks.Task, pairs: bool = True):
  """The training examples of `config.train_runs`, one run after another
  (`pipeline.concat_sources`); with `pairs`, each VO run's pairs are `VOPairs` of the config's
  `pair_sampling` (gaps and reversal within one run, never across two).

  Raises:
    ConfigError [train_runs]: the route has no such run.
  """
  sources = [task.source(ds, run, "train_runs") for run in checks.check_train_runs(config)]
  sampling = checks.pair_sampling(config)
  with checks.config_errors():
    if pairs and task.takes_pairs and sampling != checks.DEFAULT_PAIRS:
      sources = [pipeline.VOPairs(s, *sampling) for s in sources]
    return pipeline.concat_sources(sources)


def data_seed(seed: int) -> int:
  """The Grain shuffle seed of a run: drawn from `fold_in(jax.random.key(seed), 1)`."""
  k = jax.random.fold_in(jax.random.key(seed), 1)
  return int(jax.random.randint(k, (), 0, 2 ** 31 - 1))


def local_batch_size(config) -> int:
  """The share of `config.batch_size` each process loads."""
  return config.batch_size // jax.process_count()


def steps_per_epoch(config, source) -> int:
  """Full global batches in one pass over `source`, else `ConfigError [batch_size]`."""
  n = len(source) // jax.process_count() // local_batch_size(config)
  if n < 1:
    raise ConfigError(None, f"the training run has {len(source)} examples, fewer than "
                      f"one batch of {config.batch_size}", key="batch_size")
  return n


def turn_options(config, route) -> dict:
  """The training pipeline's turn arguments: `config.turn_deg` and the intrinsics of `route`
  (none without a turn), checked before any data is built.

  Raises:
    ConfigError [turn_deg]: a turn on a route without intrinsics.
  """
  if not config.turn_deg:
    return {}
  turn = {"turn_deg": config.turn_deg, "intrinsics": route.intrinsics}
  with checks.config_errors():
    pipeline.check_turn(**turn)
  return turn


def train_iterator(config, source, task: tasks.Task, depth: bool, turn: dict | None = None):
  """This process's training batches of `source`, endless, as a checkpointable iterator;
  `turn`: its `turn_options`."""
  with checks.config_errors():
    train_ds = task.train_dataset(
        source, batch_size=local_batch_size(config), image_hw=tuple(config.image_hw),
        seed=data_seed(config.seed), train=True, num_epochs=None,
        shard_index=jax.process_index(), shard_count=jax.process_count(), depth=depth,
        augmentation=checks.make_augmentation(config), **(turn or {}))
    return pipeline.make_iterator(train_ds, config.worker_count)
