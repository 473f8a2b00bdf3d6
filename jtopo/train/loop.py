"""`train_and_evaluate(config, workdir)`: one training run of a VO or place network, then its
evaluation on the query run.

The run, in order:
  1. checks the config (`ConfigError` naming the key) and the workdir (absolute, writable),
     takes the workdir's lock (a second run on it is refused) and, when the workdir holds a
     checkpoint, checks that the config is the one it was trained with (`jtopo.train.workdir`);
  2. opens the route (the default ViZDoom route, rendered on first use, when `config.route` is
     empty), builds or reuses its TFDS datasets and makes the Grain iterator of the training runs
     (`config.train_runs`: `map_run`, as in the paper, and any `train_run_<k>`, concatenated),
     shuffled with a seed derived from `jax.random.key(config.seed)`;
  3. builds the network (`jtopo.models.build_model`), splits it at the pure boundary
     (`jtopo.pure`) and compiles one `Trainer` step for the device mesh;
  4. resumes from the latest checkpoint of the workdir if there is one (parameters, optimiser,
     step and the data iterator's position), so rerunning the same command continues the run;
     a damaged checkpoint is a one-line error naming the intact earlier steps; then cuts the
     steps after the checkpoint from `metrics.jsonl` and writes the resolved `config.json`
     (or, on a resume, records an allowed config change beside it);
  5. trains with a progress bar (loss, examples/s), writing `metrics.jsonl` (and TensorBoard
     event files when a writer is installed); checkpoints every `checkpoint_every_steps` and at
     the end; a NaN/inf loss or gradient stops the run with `NumericalError` naming the step,
     leaving the last good checkpoint as the latest; SIGTERM or Ctrl-C save a checkpoint and
     raise `Interrupted`;
  6. evaluates on the query run (`jtopo.train.evaluation`), writes `results.json` and the
     predictions, and prints the paper's table.

Only process 0 writes logs, config and results; every process takes part in the steps and in
Orbax's collective checkpoint writes.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import pathlib
import signal
import sys
import time
from typing import Any

import jax
import ml_collections
import numpy as np
import optax
from flax import nnx
from jax.experimental import multihost_utils

from jtopo import checkpoints as ckpt_lib
from jtopo import pure
from jtopo import poses as poses_lib
from jtopo.errors import ConfigError, JtopoError, NumericalError
from jtopo.train import evaluation, steps, stopping
from jtopo.train import workdir as workdir_lib

REQUIRED_FIELDS = {
    "model": str, "model_kwargs": ml_collections.ConfigDict, "method": str, "loss": str,
    "beta": float, "optimizer": str, "learning_rate": float, "lr_decay": float,
    "lr_decay_epochs": float, "momentum": float, "nesterov": bool, "grad_clip_norm": float,
    "batch_size": int, "eval_batch_size": int, "num_epochs": int, "num_steps": int,
    "image_hw": tuple, "augment": bool, "seed": int, "route": str,
    "route_kwargs": ml_collections.ConfigDict, "data_dir": str, "train_runs": tuple,
    "eval_run": str, "eval_lengths_m": tuple, "keyframe_kwargs": ml_collections.ConfigDict,
    "log_every_steps": int, "checkpoint_every_steps": int, "keep_checkpoints": int,
    "worker_count": int, "progress": bool,
}


class Interrupted(JtopoError):
  """The run was stopped by SIGTERM or Ctrl-C after saving a checkpoint."""

  def __init__(self, message: str, signum: int):
    super().__init__(message)
    self.signum = signum


def is_main_process() -> bool:
  return jax.process_index() == 0


# ----------------------------------------------------------------------------- config checks

def check_config(config: ml_collections.ConfigDict) -> None:
  """Raises `ConfigError` naming the first missing, mistyped or invalid field."""
  from jtopo import models

  for key, typ in REQUIRED_FIELDS.items():
    if key not in config:
      raise ConfigError(None, "missing config field", key=key)
    v = config[key]
    ok = isinstance(v, typ) or (typ is float and isinstance(v, int) and not isinstance(v, bool))
    if typ is tuple:
      ok = isinstance(v, (tuple, list))
    if typ is int and isinstance(v, bool):
      ok = False
    if not ok:
      raise ConfigError(None, f"expected {typ.__name__}, got {type(v).__name__} {v!r}", key=key)
  if config.model not in models.MODELS:
    raise ConfigError(None, f"unknown model {config.model!r}; known: "
                      f"{', '.join(sorted(models.MODELS))}", key="model")
  task = models.MODELS[config.model].task
  try:
    steps.make_loss_fn(task, config.loss, config.beta)
  except ValueError as e:
    raise ConfigError(None, str(e), key="loss") from None
  if config.optimizer not in OPTIMIZERS:
    raise ConfigError(None, f"unknown optimizer {config.optimizer!r}; known: "
                      f"{', '.join(OPTIMIZERS)}", key="optimizer")
  for key in ("batch_size", "eval_batch_size", "log_every_steps", "checkpoint_every_steps",
              "keep_checkpoints"):
    if config[key] <= 0:
      raise ConfigError(None, f"must be positive, got {config[key]}", key=key)
  for key in ("num_epochs", "num_steps", "worker_count"):
    if config[key] < 0:
      raise ConfigError(None, f"must be >= 0, got {config[key]}", key=key)
  if config.num_steps <= 0 and config.num_epochs <= 0:
    raise ConfigError(None, "set num_epochs or num_steps to a positive value", key="num_epochs")
  n = jax.device_count()
  for key in ("batch_size", "eval_batch_size"):
    if config[key] % n:
      raise ConfigError(None, f"{config[key]} is not a multiple of the {n} devices (the batch "
                        "is split evenly over them)", key=key)
  _check_ranges(config)
  check_train_runs(config)
  _check_model(config)
  make_augmentation(config)
  _check_schedule(config.get("lr_schedule", "staircase"))
  if pair_sampling(config) != DEFAULT_PAIRS and task != "vo":
    raise ConfigError(None, f"pair sampling is for VO models; {config.model!r} learns places",
                      key="pair_gaps")


# The loss and optimiser hyperparameters: (key, lowest, highest, whether each end is allowed).
# Out of range they train on silently: beta < 0 rewards rotation error, lr_decay > 1 grows the
# rate, momentum >= 1 never forgets a gradient.
RANGES = (
    ("beta", 0.0, math.inf, True, False),
    ("learning_rate", 0.0, math.inf, False, False),
    ("lr_decay", 0.0, 1.0, False, True),
    ("lr_decay_epochs", 0.0, math.inf, False, False),
    ("momentum", 0.0, 1.0, True, False),
    ("grad_clip_norm", 0.0, math.inf, True, False),
)


def _interval(lo, hi, lo_in, hi_in) -> str:
  if hi == math.inf:
    return f">= {lo:g}" if lo_in else f"> {lo:g}" if lo else "positive"
  return f"in {'[' if lo_in else '('}{lo:g}, {hi:g}{']' if hi_in else ')'}"


def _check_ranges(config) -> None:
  for key, lo, hi, lo_in, hi_in in RANGES:
    v = float(config[key])
    ok = (math.isfinite(v) and (v >= lo if lo_in else v > lo) and
          (v <= hi if hi_in else v < hi))
    if not ok:
      raise ConfigError(None, f"must be {_interval(lo, hi, lo_in, hi_in)}, got {config[key]}",
                        key=key)
  for v in config.eval_lengths_m:
    if not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
            and v > 0):
      raise ConfigError(None, f"segment lengths must be positive metres, got "
                        f"{tuple(config.eval_lengths_m)}", key="eval_lengths_m")


def _check_model(config) -> None:
  """The model's arguments and the image size it can take (before any data is built)."""
  from jtopo.models import checks

  kwargs = dict(config.model_kwargs)
  try:
    checks.check_kwargs(config.model, kwargs)
  except checks.ModelArgError as e:
    raise ConfigError(None, e.reason, key=f"model_kwargs.{e.arg}") from None
  hw = tuple(config.image_hw)
  if len(hw) != 2 or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0
                             for v in hw):
    raise ConfigError(None, f"expected (height, width) in pixels, got {hw}", key="image_hw")
  smallest = checks.min_input_size(config.model, kwargs)
  if min(hw) < smallest:
    raise ConfigError(None, f"{config.model} needs images of at least {smallest} pixels a side "
                      f"(its downsampling leaves no pixel of a smaller one), got {hw}",
                      key="image_hw")


def check_train_runs(config) -> tuple[str, ...]:
  """`config.train_runs` as a tuple of distinct run names, else `ConfigError [train_runs]`.

  Whether the route has them is checked once it is open (`training_source`).
  """
  runs = config.train_runs
  if (not isinstance(runs, (tuple, list)) or not runs
      or not all(isinstance(r, str) and r.strip() for r in runs)):
    raise ConfigError(None, f"expected run names like ('map_run', 'train_run_1'), got {runs!r}",
                      key="train_runs")
  if len(set(runs)) != len(runs):
    raise ConfigError(None, f"names a run twice: {tuple(runs)}", key="train_runs")
  if config.get("eval_run") in runs:
    raise ConfigError(None, f"includes the evaluation run {config.eval_run!r}: the run a "
                      "network is evaluated on is never trained on", key="train_runs")
  return tuple(runs)


DEFAULT_PAIRS = ((1,), False, False)  # the training run's consecutive pairs, as in the paper


def pair_sampling(config) -> tuple[tuple[int, ...], bool, bool]:
  """`(config.pair_gaps, config.pair_reverse, config.pair_mirror)`, by default
  `DEFAULT_PAIRS`: which training pairs a VO model sees (`jtopo.data.pipeline.VOPairs`)."""
  from jtopo.data import pipeline

  gaps = pipeline.check_pair_gaps(config.get("pair_gaps", (1,)))
  flags = []
  for key in ("pair_reverse", "pair_mirror"):
    v = config.get(key, False)
    if not isinstance(v, bool):
      raise ConfigError(None, f"expected a bool, got {v!r}", key=key)
    flags.append(v)
  return (gaps, *flags)


def make_augmentation(config):
  """`config.augmentation` (optional): `preset` ("default", "places" or "conditions", the
  places ranges without the geometric crop, for VO) and field overrides."""
  from jtopo.data import pipeline

  spec = {k: v for k, v in dict(config.get("augmentation") or {}).items() if v is not None}
  preset = spec.pop("preset", "default")
  presets = {"default": pipeline.Augmentation, "places": pipeline.Augmentation.places,
             "conditions": pipeline.Augmentation.conditions}
  if preset not in presets:
    raise ConfigError(None, f"unknown augmentation preset {preset!r}; known: "
                      f"{', '.join(presets)}", key="augmentation.preset")
  fields = {f.name for f in dataclasses.fields(pipeline.Augmentation)}
  for k in spec:
    if k not in fields:
      raise ConfigError(None, f"unknown augmentation field; known: {', '.join(sorted(fields))}",
                        key=f"augmentation.{k}")
  return presets[preset](**spec)


# ----------------------------------------------------------------------------- optimiser

def _adam(config, schedule):
  return optax.adam(schedule)


def _sgd(config, schedule):
  return optax.sgd(schedule, momentum=config.momentum or None, nesterov=config.nesterov)


OPTIMIZERS = {"adam": _adam, "sgd": _sgd}


LR_SCHEDULES = ("staircase", "cosine")


def _check_schedule(kind) -> None:
  if kind not in LR_SCHEDULES:
    raise ConfigError(None, f"unknown schedule {kind!r}; known: {', '.join(LR_SCHEDULES)}",
                      key="lr_schedule")


def make_optimizer(config, steps_per_epoch: int, total_steps: int = 0):
  """The paper's optimisers: `(tx, schedule)`.

  VONet: Adam at `learning_rate` (1e-3) multiplied by `lr_decay` (0.99) every `lr_decay_epochs`
  (2) epochs (a staircase). LocNet: SGD with Nesterov momentum (`momentum`) at 0.01.
  `lr_decay = 1` keeps the rate constant. `config.lr_schedule = "cosine"` (optional field)
  decays from `learning_rate` to zero over `total_steps` instead.
  """
  kind = config.get("lr_schedule", "staircase")
  _check_schedule(kind)
  if kind == "cosine":  # to zero over the run (`total_steps`)
    if not total_steps:
      raise ConfigError(None, "a cosine schedule needs the run's length", key="lr_schedule")
    schedule = optax.cosine_decay_schedule(config.learning_rate, decay_steps=total_steps)
  else:
    every = max(1, int(round(config.lr_decay_epochs * steps_per_epoch)))
    schedule = optax.exponential_decay(config.learning_rate, transition_steps=every,
                                       decay_rate=config.lr_decay, staircase=True)
  tx = OPTIMIZERS[config.optimizer](config, schedule)
  if config.grad_clip_norm > 0:
    tx = optax.chain(optax.clip_by_global_norm(config.grad_clip_norm), tx)
  return tx, schedule


# ----------------------------------------------------------------------------- workdir, logs

def prepare_workdir(workdir) -> pathlib.Path:
  """The absolute workdir, created; `ConfigError` if it cannot be written."""
  if not workdir:
    raise ConfigError(None, "no workdir given", key="workdir")
  path = pathlib.Path(workdir).expanduser().absolute()
  try:
    path.mkdir(parents=True, exist_ok=True)
    probe = path / f".write-test-{os.getpid()}"
    probe.write_text("")
    probe.unlink()
  except OSError as e:
    raise ConfigError(path, f"workdir is not writable: {e.strerror or e}", key="workdir") from None
  return path


class MetricsLog:
  """Appends one JSON object a line to `<workdir>/metrics.jsonl` (and TensorBoard if present)."""

  def __init__(self, workdir: pathlib.Path, enabled: bool):
    self.enabled = enabled
    self.path = workdir / "metrics.jsonl"
    self._tb = None
    if enabled:
      self._tb = _tensorboard_writer(workdir / "tensorboard")

  def write(self, step: int, scalars: dict, kind: str = "train"):
    if not self.enabled:
      return
    row = {"step": int(step), "kind": kind, "time": time.time(),
           **{k: _num(v) for k, v in scalars.items()}}
    with open(self.path, "a") as f:
      f.write(json.dumps(row) + "\n")
    if self._tb is not None:
      for k, v in scalars.items():
        if isinstance(row[k], (int, float)):
          self._tb.add_scalar(f"{kind}/{k}", row[k], int(step))
      self._tb.flush()

  def close(self):
    if self._tb is not None:
      self._tb.close()


def _num(v):
  v = np.asarray(v).item() if hasattr(v, "shape") else v
  return bool(v) if isinstance(v, (bool, np.bool_)) else v


def _tensorboard_writer(logdir):
  for mod in ("tensorboardX", "torch.utils.tensorboard"):
    try:
      writer = __import__(mod, fromlist=["SummaryWriter"]).SummaryWriter
    except Exception:  # noqa: BLE001 - optional: not installed or broken
      continue
    return writer(os.fspath(logdir))
  return None


# ----------------------------------------------------------------------------- data

def resolve_route(config):
  """The route folder of a run: `config.route`, or the default ViZDoom route."""
  from jtopo.data import route as route_lib

  if config.route:
    return route_lib.Route.open(config.route)
  from jtopo.data import vizdoom

  kw = dict(config.route_kwargs)
  kw.setdefault("progress", config.progress and is_main_process())
  # The default route renders the training runs the config names (`train_run_3` needs 3).
  kw.setdefault("train_runs", default_route_train_runs(config))
  return vizdoom.default_route(**kw)


def default_route_train_runs(config) -> int:
  """How many training runs the default route needs for `config.train_runs`: the largest
  `k` of a `train_run_<k>` it names (0 when it names none)."""
  from jtopo.data import route as route_lib

  prefix = route_lib.TRAIN_RUN_PREFIX
  return max([int(r[len(prefix):]) for r in config.get("train_runs", ())
              if isinstance(r, str) and r.startswith(prefix) and r[len(prefix):].isdigit()],
             default=0)


def open_data(config, route):
  """Builds (or reuses) the route's TFDS datasets; returns `RouteDatasets`."""
  from jtopo.data import tfds_builders

  data_dir = config.data_dir or os.fspath(route.root.parent / f"{route.root.name}.tfds")
  kinds = ("vo",) if _task(config) == "vo" else ("places",)
  # One process builds; the others wait and open the finished build.
  if is_main_process():
    ds = tfds_builders.build_datasets(route.root, data_dir, kinds=kinds,
                                      keyframe_kwargs=dict(config.keyframe_kwargs) or None)
  if jax.process_count() > 1:
    multihost_utils.sync_global_devices("jtopo:datasets-built")
    if not is_main_process():
      ds = tfds_builders.open_datasets(route.root, data_dir, kinds=kinds)
  return ds


def _task(config) -> str:
  from jtopo import models
  return models.MODELS[config.model].task


def _inputs(config) -> str:
  from jtopo import models
  return models.MODELS[config.model].inputs


def _source(ds, task: str, run: str, key: str):
  sources = ds.vo if task == "vo" else ds.places
  if run not in sources:
    raise ConfigError(None, f"the route has no run {run!r} (has {sorted(sources)})", key=key)
  return sources[run]


def training_source(ds, config, task: str, pairs: bool = True):
  """The training examples of `config.train_runs`, one run after another
  (`pipeline.concat_sources`); with `pairs`, each VO run's pairs are `VOPairs` of the config's
  `pair_sampling` (gaps and reversal within one run, never across two).

  Raises:
    ConfigError [train_runs]: the route has no such run.
  """
  from jtopo.data import pipeline

  sources = [_source(ds, task, run, "train_runs") for run in check_train_runs(config)]
  if pairs and task == "vo" and pair_sampling(config) != DEFAULT_PAIRS:
    sources = [pipeline.VOPairs(s, *pair_sampling(config)) for s in sources]
  return pipeline.concat_sources(sources)


def data_seed(seed: int) -> int:
  """The Grain shuffle seed of a run: drawn from `fold_in(jax.random.key(seed), 1)`."""
  k = jax.random.fold_in(jax.random.key(seed), 1)
  return int(jax.random.randint(k, (), 0, 2 ** 31 - 1))


def model_key(seed: int):
  """The key of the model's RNG streams (initialisation, dropout): `fold_in(key(seed), 0)`."""
  return jax.random.fold_in(jax.random.key(seed), 0)


# ----------------------------------------------------------------------------- the run

def train_and_evaluate(config: ml_collections.ConfigDict, workdir, *,
                       allow_config_change: bool = False, resume_step: int | None = None) -> dict:
  """Trains `config.model` on the route's training run, evaluates it, returns `results.json`.

  Args:
    config: an experiment config (`experiments/configs/*.py`).
    workdir: where config.json, metrics.jsonl, checkpoints/ and results.json go; a workdir
      with checkpoints is resumed from its latest step, with the config it was trained with.
    allow_config_change: let a resumed run change the fields of `workdir.CHANGEABLE` (the
      length of the run, the evaluation); the change is recorded in `config_changes.jsonl`.
    resume_step: resume from this saved step instead of the latest (e.g. the last intact one
      before a damaged checkpoint); the later steps move to `checkpoints_set_aside/`.

  Returns:
    The results dict written to `<workdir>/results.json`.

  Raises:
    ConfigError, RouteError, CheckpointError, ...: bad inputs (all `JtopoError`), including
      a second run on the same workdir and a resume with another config.
    NumericalError: a NaN/inf loss or gradient (names the step).
    Interrupted: SIGTERM or Ctrl-C (after saving a checkpoint).
  """
  t_start = time.time()
  check_config(config)
  workdir = prepare_workdir(workdir)
  with _workdir_lock(workdir):
    return _train_and_evaluate(config, workdir, t_start, allow_config_change, resume_step)


@contextlib.contextmanager
def _workdir_lock(workdir: pathlib.Path):
  """Process 0 holds the workdir's lock (`workdir.lock`); every process learns its outcome."""
  error = None
  with contextlib.ExitStack() as stack:
    if is_main_process():
      try:
        stack.enter_context(workdir_lib.lock(workdir))
      except ConfigError as e:
        error = e
    if jax.process_count() > 1:
      refused = bool(multihost_utils.broadcast_one_to_all(np.int32(error is not None)))
      if refused and error is None:
        error = ConfigError(workdir / workdir_lib.LOCK_FILE, "process 0 found the workdir in "
                            "use by another run", key="workdir")
    if error is not None:
      raise error
    yield


def _resume_point(workdir: pathlib.Path, config, allow_config_change: bool,
                  resume_step: int | None):
  """`(step to resume or None, latest saved step, allowed config changes)`, checked before
  any data is built: the step exists, and the config is the one it was trained with."""
  saved = ckpt_lib.saved_steps(workdir / ckpt_lib.CHECKPOINT_DIR)
  latest = saved[-1] if saved else None
  start = latest
  if resume_step is not None:
    if resume_step not in saved:
      raise ConfigError(workdir / ckpt_lib.CHECKPOINT_DIR, f"no checkpoint of step "
                        f"{resume_step} to resume from; saved steps: "
                        f"{', '.join(map(str, saved)) or 'none'}", key="resume_step")
    start = resume_step
  changes = {}
  if start is not None:
    changes = workdir_lib.check_resume_config(workdir, config, start, allow_config_change)
  return start, latest, changes


def _train_and_evaluate(config, workdir: pathlib.Path, t_start: float,
                        allow_config_change: bool, resume_step: int | None) -> dict:
  main = is_main_process()
  start, latest, config_changes = _resume_point(workdir, config, allow_config_change,
                                                resume_step)
  log = MetricsLog(workdir, enabled=main)
  say = print if main else (lambda *a, **k: None)

  from jtopo import models
  from jtopo.data import pipeline

  task, inputs = _task(config), _inputs(config)
  route = resolve_route(config)
  ds = open_data(config, route)
  train_source = training_source(ds, config, task)
  eval_source = _source(ds, task, config.eval_run, "eval_run")

  nproc, pid = jax.process_count(), jax.process_index()
  local_batch = config.batch_size // nproc
  steps_per_epoch = len(train_source) // nproc // local_batch
  if steps_per_epoch < 1:
    raise ConfigError(None, f"the training run has {len(train_source)} examples, fewer than "
                      f"one batch of {config.batch_size}", key="batch_size")
  total_steps = config.num_steps if config.num_steps > 0 else config.num_epochs * steps_per_epoch
  depth = inputs == "depth"
  make_ds = pipeline.vo_dataset if task == "vo" else pipeline.place_dataset
  train_ds = make_ds(train_source, batch_size=local_batch, image_hw=tuple(config.image_hw),
                     seed=data_seed(config.seed), train=True, num_epochs=None,
                     shard_index=pid, shard_count=nproc, depth=depth,
                     augmentation=make_augmentation(config) if config.augment else None)
  train_iter = pipeline.make_iterator(train_ds, config.worker_count)

  model_kwargs = dict(config.model_kwargs)
  if task == "place":
    model_kwargs["num_places"] = int(ds.topomap.num_nodes)
  try:
    model = models.init_model(config.model, key=model_key(config.seed), **model_kwargs)
  except (TypeError, ValueError) as e:
    raise ConfigError(None, f"cannot build {config.model!r}: {e}", key="model_kwargs") from None
  model_def, params, model_state = pure.split_model(model, task, inputs)
  del model
  tx, schedule = make_optimizer(config, steps_per_epoch, total_steps)
  trainer = steps.Trainer(model_def, tx, steps.make_loss_fn(task, config.loss, config.beta),
                          learning_rate=schedule)
  num_params = pure.count_params(params)
  meta = ckpt_lib.checkpoint_meta(config.model, model_kwargs, task, params, extra={
      "inputs": inputs, "image_hw": list(config.image_hw), "method": config.method})
  if start is not None and start != latest:
    moved = ckpt_lib.set_aside_steps_after(workdir / ckpt_lib.CHECKPOINT_DIR, start,
                                           workdir / ckpt_lib.SET_ASIDE_DIR)
    if jax.process_count() > 1:
      multihost_utils.sync_global_devices("jtopo:checkpoints-set-aside")
    say(f"moved the checkpoints of steps {', '.join(map(str, moved))} to "
        f"{workdir / ckpt_lib.SET_ASIDE_DIR}")
  ckpts = ckpt_lib.Checkpoints(workdir / ckpt_lib.CHECKPOINT_DIR, meta=meta,
                               max_to_keep=config.keep_checkpoints)
  state = trainer.init_state(params, model_state)
  if start is not None:
    fallback = (f"rerun with --resume_step={{step}} to resume from step {{step}} (the later "
                f"steps move to {workdir / ckpt_lib.SET_ASIDE_DIR})")
    state = ckpts.restore(trainer.abstract_state(params, model_state), step=start,
                          data_iter=train_iter, fallback=fallback)
    say(f"resumed from step {int(state.step)} (checkpoint {ckpts.directory / str(start)})")
  del params, model_state
  # Written only now: a rerun whose config does not fit the workdir's checkpoint (refused
  # above) leaves the config.json that describes that checkpoint as it was; the steps a
  # killed run logged after its last checkpoint are trained again, so their rows go.
  if main:
    workdir_lib.trim_metrics(workdir, start)
    workdir_lib.record_config(workdir, config, start, config_changes)
    _write_train_route(workdir, route, ds.topomap if task == "place" else None)

  say(f"{config.method}: {config.model} ({evaluation.format_params(num_params)} parameters), "
      f"{len(train_source)} training examples of {route.name}:{'+'.join(config.train_runs)}, "
      f"{steps_per_epoch} steps/epoch, {total_steps} steps, batch {config.batch_size} on "
      f"{trainer.num_devices} device(s)")
  state_box = [state]
  train_time = train_loop(config, trainer, state_box, train_iter, ckpts, log, say, total_steps,
                      steps_per_epoch)
  state = state_box[0]

  if trainer.num_traces["train_step"] > 1:
    raise RuntimeError(f"the train step compiled {trainer.num_traces['train_step']} times; "
                       "batches must have one static shape")
  results = _evaluate(config, trainer, state, eval_source, ds, route, workdir, task, depth)
  results.update(
      method=config.method, model=config.model, task=task, route=os.fspath(route.root),
      route_name=route.name, train_runs=list(config.train_runs), eval_run=config.eval_run,
      num_params=num_params, train_steps=int(state.step), steps_per_epoch=steps_per_epoch,
      batch_size=config.batch_size, image_hw=list(config.image_hw), seed=config.seed,
      train_time_s=train_time, wall_time_s=time.time() - t_start,
      num_devices=trainer.num_devices, compiles_train_step=trainer.num_traces["train_step"])
  if main:
    tmp = workdir / ".tmp-results.json"
    tmp.write_text(json.dumps(results, indent=2, sort_keys=True) + "\n")
    os.replace(tmp, workdir / "results.json")
    log.write(int(state.step), {k: v for k, v in results.items()
                                if isinstance(v, (int, float)) and not isinstance(v, bool)},
              kind="eval")
    say("\n" + evaluation.format_tables([results]))
    warning = evaluation.collapse_warning(results)
    if warning:
      say(warning)
  log.close()
  ckpts.close()
  return results


def train_loop(config, trainer, state_box, train_iter, ckpts, log, say, total_steps,
               steps_per_epoch) -> float:
  """Steps `trainer` on batches of `train_iter` until `total_steps`; returns seconds spent.

  `state_box[0]` holds the current `TrainState` (updated in place, so a caller sees the last
  good state when this raises). Uses `config.{log_every_steps, checkpoint_every_steps,
  batch_size, progress, method}`; `log` is a `MetricsLog`, `say` prints.

  Raises:
    NumericalError: a non-finite loss or gradient norm, naming the step; nothing is saved
      after the last good checkpoint.
    Interrupted: SIGTERM/SIGINT, after saving the state of the last completed step.
  """
  from tqdm import tqdm

  state = state_box[0]
  step = int(state.step)
  if step >= total_steps:
    say(f"already trained to step {step} (>= {total_steps}); evaluating")
    return 0.0
  window: dict[str, list[float]] = {}
  since_save: list[float] = []
  t0 = time.time()
  t_log, n_log = time.time(), 0
  bar = tqdm(total=total_steps, initial=step, disable=not (config.progress and
                                                          is_main_process()),
             dynamic_ncols=True, desc=config.method, file=sys.stderr)
  # `(step, data position after it)`: a second Ctrl-C may land inside `next(train_iter)`,
  # and the checkpoint it leaves must resume with the first batch that step did not train on.
  checkpointable = hasattr(train_iter, "get_state")
  position = (step, train_iter.get_state()) if checkpointable else None
  with stopping.stop_signals(ckpts.manager) as stop:
    try:
      while step < total_steps:
        batch = next(train_iter)
        state, m = trainer.train_step(state, trainer.shard_batch(batch))
        state_box[0] = state
        if checkpointable:
          position = (step + 1, train_iter.get_state())
        m = jax.device_get(m)
        step += 1
        if not bool(m["finite"]):
          last = ckpts.latest_step()
          raise NumericalError(
              f"step {step}: non-finite loss ({float(m['loss'])}) or gradient norm "
              f"({float(m['grad_norm'])}); training stopped. The last good checkpoint is "
              + (f"step {last} in {ckpts.directory}" if last is not None else "none (no "
                 "checkpoint was saved yet)")
              + "; lower the learning rate or check the data")
        for k, v in m.items():
          if k != "finite":
            window.setdefault(k, []).append(float(v))
        since_save.append(float(m["loss"]))
        n_log += config.batch_size
        bar.update(1)
        if step % config.log_every_steps == 0 or step == total_steps:
          dt = max(time.time() - t_log, 1e-9)
          scalars = {k: float(np.mean(v)) for k, v in window.items()}
          scalars.update(examples_per_s=n_log / dt, epoch=step / steps_per_epoch)
          log.write(step, scalars)
          bar.set_postfix(loss=f"{scalars['loss']:.4g}", ex_s=f"{n_log / dt:.1f}")
          window, t_log, n_log = {}, time.time(), 0
        # Every process asks at every step: on several hosts the answer is agreed (one step
        # for all), so the collective save below starts on all of them together.
        if stop.should_stop(step):
          with stop.saving_checkpoint():
            ckpts.save(step, state, data_iter=train_iter,
                       metrics={"loss": float(np.mean(since_save))})
          bar.close()
          raise Interrupted(f"{stop.reason(step)}; checkpoint saved in {ckpts.directory}; "
                            "rerun the same command to resume",
                            stop.signals[0] if stop.signals else signal.SIGTERM)
        if step % config.checkpoint_every_steps == 0 or step == total_steps:
          with stop.saving_checkpoint():
            ckpts.save(step, state, data_iter=train_iter,
                       metrics={"loss": float(np.mean(since_save))})
          since_save = []
    except KeyboardInterrupt:
      # A second Ctrl-C during a step (one process only): the state in hand is the last
      # completed step, the data position the one saved after it.
      stop.saving = True  # later signals are counted, never raised
      bar.close()
      step_done = int(state_box[0].step)
      if ckpts.latest_step() != step_done:
        if position is not None and position[0] == step_done:
          train_iter.set_state(position[1])
        ckpts.save(step_done, state_box[0], data_iter=train_iter)
      raise Interrupted(f"interrupted at step {step_done}; checkpoint saved in "
                        f"{ckpts.directory}; rerun the same command to resume",
                        signal.SIGINT) from None
  bar.close()
  return time.time() - t0


def _gather_eval(trainer, state, eval_ds, keys):
  """Runs `eval_step` over an eval dataset; returns host arrays of outputs and `keys`."""
  from jtopo.data import pipeline

  outs, extra = [], {k: [] for k in keys}
  valid = []
  for batch in pipeline.make_iterator(eval_ds, 0):
    y = trainer.eval_step(state, trainer.shard_inputs(batch))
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


def _evaluate(config, trainer, state, eval_source, ds, route, workdir, task, depth,
              node_poses=None, tag: str = "") -> dict:
  from jtopo.data import pipeline

  tag = tag or config.eval_run
  hw = tuple(config.image_hw)
  run = route[config.eval_run]
  gt = np.asarray(run.poses, np.float64)
  frames = np.asarray(run.frames)
  if task == "vo":
    eval_ds = pipeline.vo_eval_dataset(eval_source, batch_size=config.eval_batch_size,
                                       image_hw=hw, shard_index=jax.process_index(),
                                       shard_count=jax.process_count(), depth=depth)
    pred, extra = _gather_eval(trainer, state, eval_ds, ("frame",))
    order = np.argsort(extra["frame"], kind="stable")
    pred, fr = pred[order], extra["frame"][order]
    if not np.array_equal(fr, frames[1:]):
      raise RuntimeError("the evaluation pairs do not cover the query run's frames in order")
    out, est = evaluation.vo_results(pred, gt, tuple(config.eval_lengths_m) or None)
    if is_main_process():
      _write_csv(workdir / f"vo_predictions_{tag}.csv",
                 "frame,dx_m,dy_m,sin_dyaw,cos_dyaw", np.column_stack([fr, pred]))
      # A route CSV (frame, timestamp_s, x_m, y_m, yaw_rad): what `experiments.fuse`,
      # `experiments.evaluate` and `experiments.export_trajectory` read.
      poses_lib.write_route_csv(workdir / f"vo_trajectory_{tag}.csv", poses_lib.RouteTrajectory(
          frames, run.trajectory.timestamps_s, est))
    return out
  eval_ds = pipeline.place_eval_dataset(eval_source, batch_size=config.eval_batch_size,
                                        image_hw=hw, shard_index=jax.process_index(),
                                        shard_count=jax.process_count(), depth=depth)
  probs, extra = _gather_eval(trainer, state, eval_ds, ("frame", "pose", "label"))
  order = np.argsort(extra["frame"], kind="stable")
  probs = probs[order]
  extra = {k: v[order] for k, v in extra.items()}
  # The classes are the training route's nodes: their poses come from its topological map.
  node_poses = ds.topomap.node_poses if node_poses is None else node_poses
  out = evaluation.place_results(probs, extra["pose"], node_poses, extra["label"])
  if is_main_process():
    top = np.argmax(probs, axis=-1)
    _write_csv(workdir / f"place_predictions_{tag}.csv",
               "frame,node,probability,x_m,y_m,yaw_rad",
               np.column_stack([extra["frame"], top, probs[np.arange(len(top)), top],
                                node_poses[top]]))
    np.save(workdir / f"place_probabilities_{tag}.npy", probs.astype(np.float32))
  return out


TRAIN_ROUTE_JSON = "train_route.json"


def _write_train_route(workdir: pathlib.Path, route, topomap) -> None:
  """Records the route a run trained on and, for places, its classes' poses.

  `config.route` may be empty (the default ViZDoom route), and the default changes with the
  renderer's version: evaluating later must use the route and key-frames trained on.
  """
  rec = {"route": os.fspath(route.root), "route_name": route.name}
  if topomap is not None:
    rec["node_poses"] = np.asarray(topomap.node_poses, np.float64).tolist()
  tmp = workdir / f".tmp-{TRAIN_ROUTE_JSON}"
  tmp.write_text(json.dumps(rec) + "\n")
  os.replace(tmp, workdir / TRAIN_ROUTE_JSON)


def _read_train_route(workdir: pathlib.Path) -> dict:
  """`train_route.json`, else the route named by `results.json`, else `{}` (older runs)."""
  for name in (TRAIN_ROUTE_JSON, "results.json"):
    path = workdir / name
    if not path.exists():
      continue
    try:
      rec = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
      raise ConfigError(path, f"cannot read the run's training route: {e}") from None
    if rec.get("route"):
      return rec
  return {}


def evaluate_workdir(workdir, *, route=None, eval_run: str = "query_run",
                     query_conditions: str | None = None) -> dict:
  """Evaluates a trained workdir's latest checkpoint on another run, route or condition.

  Args:
    workdir: a finished (or checkpointed) training workdir.
    route: a route folder; default: the training route, or with `query_conditions` the default
      ViZDoom route of the run's `route_kwargs` rendered with that query condition
      (`"clean"`, `"monsters"`, `"light"`, `"both"`).
    eval_run: the traversal to evaluate on.

  Place predictions are looked up in the training route's topological map (the classes the
  network learned). Writes `results_<route>_<run>.json` and the predictions beside the
  training results; returns the results.
  """
  from jtopo import inference
  from jtopo.data import keyframes
  from jtopo.data import route as route_lib

  workdir = pathlib.Path(workdir).absolute()
  recorded = workdir_lib.read_config(workdir)  # config.json with the recorded changes
  if not recorded:
    raise ConfigError(workdir / workdir_lib.CONFIG_JSON, "missing: not a training workdir")
  config = ml_collections.ConfigDict(recorded)
  config.image_hw = tuple(config.image_hw)
  net = inference.load(workdir)
  task, depth = net.task, net.meta.get("inputs", "image") == "depth"
  trained_on = _read_train_route(workdir)
  if trained_on:
    train_route = route_lib.Route.open(trained_on["route"])
  else:
    train_route = route_lib.Route.open(config.route) if config.route else resolve_route(config)
  if route is not None:
    eval_route = route_lib.Route.open(route)
  elif query_conditions is not None:
    from jtopo.data import vizdoom

    if config.route:
      raise ConfigError(workdir / "config.json", f"query conditions render the default ViZDoom "
                        f"route, but this run trained on {config.route}; render that route's "
                        f"conditions with experiments.make_routes and pass it as the route",
                        key="route")
    kw = dict(config.route_kwargs, query_conditions=query_conditions, progress=False)
    eval_route = vizdoom.default_route(**kw)
  else:
    eval_route = train_route
  with config.unlocked():
    config.eval_run = eval_run
    config.data_dir = ""
  ds = open_data(config, eval_route)
  source = _source(ds, task, eval_run, "eval_run")
  node_poses = None
  if task == "place":
    if "node_poses" in trained_on:
      node_poses = np.asarray(trained_on["node_poses"], np.float64)
    else:
      node_poses = keyframes.TopologicalMap.load(train_route).node_poses
  trainer = steps.Trainer(net.model_def, optax.identity(),
                          steps.make_loss_fn(task, config.loss, config.beta))
  state = steps.TrainState(step=jax.numpy.asarray(net.step), params=net.state["params"],
                           model_state=net.state["model_state"], opt_state=())
  state = jax.device_put(state, trainer.replicated)
  name = "".join(c if c.isalnum() or c in "-_" else "_" for c in eval_route.name)
  tag = f"{name}_{eval_run}" + (f"_{query_conditions}" if query_conditions else "")
  out = _evaluate(config, trainer, state, source, ds, eval_route, workdir, task, depth,
                  node_poses=node_poses, tag=tag)
  out.update(method=config.method, model=config.model, task=task,
             route=os.fspath(eval_route.root), route_name=eval_route.name, eval_run=eval_run,
             query_conditions=query_conditions or eval_route.meta.get("query_conditions"),
             train_steps=net.step, num_params=net.meta.get("num_params", 0))
  if is_main_process():
    path = workdir / f"results_{tag}.json"
    path.write_text(json.dumps(out, indent=2, sort_keys=True, default=str) + "\n")
  return out


def _write_csv(path: pathlib.Path, header: str, rows: np.ndarray):
  tmp = path.with_name(f".tmp-{path.name}")
  np.savetxt(tmp, rows, delimiter=",", header=header, comments="", fmt="%.9g")
  os.replace(tmp, path)
