"""`train_and_evaluate(config, workdir)`: one training run of a VO or place network, then its
evaluation on the query run.

The run, in order:
  1. checks the config (`jtopo.train.checks`, a `ConfigError` naming the key) and the workdir
     (absolute, writable), takes the workdir's lock (a second run on it is refused) and, when
     the workdir holds a checkpoint, checks that the config is the one it was trained with
     (`jtopo.train.workdir`);
  2. opens the route and its datasets and makes the Grain iterator of the training runs
     (`jtopo.train.input_pipeline`);
  3. builds the network of the config's task (`jtopo.train.tasks`), splits it at the pure
     boundary (`jtopo.pure`) and compiles one `Trainer` step for the device mesh, with the
     optimiser of `jtopo.train.optim`;
  4. resumes from the latest checkpoint of the workdir if there is one (parameters, optimiser,
     step and the data iterator's position), so rerunning the same command continues the run;
     a damaged checkpoint is a one-line error naming the intact earlier steps; then cuts the
     steps after the checkpoint from `metrics.jsonl` and writes the resolved `config.json`
     (or, on a resume, records an allowed config change beside it);
  5. trains (`train_loop`) with a progress bar, writing `metrics.jsonl` and checkpoints at
     their cadence (`jtopo.train.hooks`); a NaN/inf loss or gradient stops the run with
     `NumericalError` naming the step, leaving the last good checkpoint as the latest;
     SIGTERM or Ctrl-C save a checkpoint and raise `Interrupted` (`jtopo.train.stopping`);
  6. evaluates on the query run with the task's `jtopo.inference` function, writes
     `results.json` and the predictions, and prints the paper's table.

Only process 0 writes logs, config and results; every process takes part in the steps and in
Orbax's collective checkpoint writes.
"""

from __future__ import annotations

import os
import pathlib
import signal
import sys
import time

import jax
import ml_collections
from jax.experimental import multihost_utils
from tqdm import tqdm

from jtopo import checkpoints as ckpt_lib
from jtopo import configs, models, pure
from jtopo.errors import ConfigError
from jtopo.train import checks, evaluation, hooks, input_pipeline, optim, steps, stopping, tasks
from jtopo.train import workdir as workdir_lib
from jtopo.train.stopping import Interrupted

__all__ = ["Interrupted", "train_and_evaluate", "train_loop"]


def train_and_evaluate(config: ml_collections.ConfigDict, workdir, *,
                       allow_config_change: bool = False, resume_step: int | None = None) -> dict:
  """Trains `config.model` on the route's training runs, evaluates it, returns `results.json`.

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
  checks.check_config(config)
  fresh = not pathlib.Path(workdir).expanduser().exists() if workdir else False
  workdir = workdir_lib.prepare(workdir)
  try:
    with workdir_lib.exclusive(workdir):
      return _train_and_evaluate(config, workdir, t_start, allow_config_change, resume_step)
  except BaseException:
    if fresh and jax.process_index() == 0:
      workdir_lib.remove_if_unused(workdir)
    raise


def _train_and_evaluate(config, workdir: pathlib.Path, t_start: float,
                        allow_config_change: bool, resume_step: int | None) -> dict:
  main = jax.process_index() == 0
  say = print if main else (lambda *a, **k: None)
  start, latest, config_changes, start_meta = _resume_point(workdir, config,
                                                            allow_config_change, resume_step)
  task, depth = tasks.for_model(config.model), _reads_depth(config)

  # The data: the route, its datasets, this process's training batches.
  route = input_pipeline.resolve_route(config)
  input_pipeline.check_depth(config, route, (*config.train_runs, config.eval_run))
  turn = input_pipeline.turn_options(config, route)
  ds = input_pipeline.open_data(config, route)
  train_source = input_pipeline.training_source(ds, config, task)
  eval_source = task.source(ds, config.eval_run, "eval_run")
  steps_per_epoch = input_pipeline.steps_per_epoch(config, train_source)
  total_steps = config.num_steps if config.num_steps > 0 else config.num_epochs * steps_per_epoch
  train_iter = input_pipeline.train_iterator(config, train_source, task, depth, turn)

  # The network, the optimiser and the compiled step.
  model_def, params, model_state, model_kwargs = task.init_network(config, ds)
  tx, schedule = optim.make_optimizer(config, steps_per_epoch, total_steps)
  trainer = steps.Trainer(model_def, tx, task.train_loss_fn(config, ds),
                          learning_rate=schedule)
  num_params = pure.count_params(params)

  # The checkpoints, and the state resumed from one.
  if start is not None and start != latest:
    _set_aside_after(workdir, start, say)
  # The config travels with every checkpoint: a resume is checked against it even where
  # config.json is gone.
  meta = ckpt_lib.checkpoint_meta(config.model, model_kwargs, task.name, params, extra={
      "inputs": models.spec(config.model).inputs, "image_hw": list(config.image_hw),
      "method": config.method, "config": configs.to_dict(config)})
  ckpts = ckpt_lib.Checkpoints(workdir / ckpt_lib.CHECKPOINT_DIR, meta=meta,
                               max_to_keep=config.keep_checkpoints,
                               async_save=config.async_checkpointing)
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
    workdir_lib.write_train_route(workdir, route, task.node_poses(ds))

  # Training.
  say(f"{config.method}: {config.model} ({evaluation.format_params(num_params)} parameters), "
      f"{len(train_source)} training examples of {route.name}:{'+'.join(config.train_runs)}, "
      f"{steps_per_epoch} steps/epoch, {total_steps} steps, batch {config.batch_size} on "
      f"{trainer.num_devices} device(s)")
  log = hooks.MetricsLog(workdir, enabled=main)
  if int(state.step) >= total_steps:
    say(f"already trained to step {int(state.step)} (>= {total_steps}); evaluating")
  train_time_before = _train_time_at(workdir, start, start_meta)
  state, train_time = train_loop(config, trainer, state, train_iter, ckpts=ckpts, log=log,
                                 total_steps=total_steps, steps_per_epoch=steps_per_epoch,
                                 train_time_s=train_time_before or 0.0)
  if train_time_before is None:
    train_time = None  # the time of the steps resumed from is not known: the total is not
  if trainer.num_traces["train_step"] > 1:
    raise RuntimeError(f"the train step compiled {trainer.num_traces['train_step']} times; "
                       "batches must have one static shape")

  # Evaluation on the query run, through the task's `jtopo.inference` function.
  predict = trainer.predictor(task.predict_fn(model_def))
  results = task.evaluate(predict, state.variables, eval_source, route[config.eval_run],
                          config=config, workdir=workdir, tag=config.eval_run, depth=depth,
                          node_poses=task.node_poses(ds))
  results.update(
      method=config.method, model=config.model, task=task.name, route=os.fspath(route.root),
      route_name=route.name, train_runs=list(config.train_runs), eval_run=config.eval_run,
      num_params=num_params, train_steps=int(state.step), steps_per_epoch=steps_per_epoch,
      batch_size=config.batch_size, image_hw=list(config.image_hw), seed=config.seed,
      train_time_s=train_time, wall_time_s=time.time() - t_start,
      num_devices=trainer.num_devices, compiles_train_step=trainer.num_traces["train_step"])
  if main:
    workdir_lib.write_json(workdir / workdir_lib.RESULTS_JSON, results, indent=2,
                           sort_keys=True)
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


def _reads_depth(config) -> bool:
  return models.spec(config.model).reads_depth


def _resume_point(workdir: pathlib.Path, config, allow_config_change: bool,
                  resume_step: int | None):
  """`(step to resume or None, latest saved step, allowed config changes, the step's metadata
  or None)`, checked before any data is built: the step exists, and the config is the one it
  was trained with (the one in its metadata, else `config.json`'s)."""
  saved = ckpt_lib.saved_steps(workdir / ckpt_lib.CHECKPOINT_DIR)
  latest = saved[-1] if saved else None
  start = latest
  if resume_step is not None:
    if resume_step not in saved:
      raise ConfigError(workdir / ckpt_lib.CHECKPOINT_DIR, f"no checkpoint of step "
                        f"{resume_step} to resume from; saved steps: "
                        f"{', '.join(map(str, saved)) or 'none'}", key="resume_step")
    start = resume_step
  changes, meta = {}, None
  if start is not None:
    meta = ckpt_lib.read_step_meta(workdir / ckpt_lib.CHECKPOINT_DIR, start)
    changes = workdir_lib.check_resume_config(
        workdir, config, start, allow_config_change,
        checkpoint_config=(meta or {}).get("config"))
  return start, latest, changes, meta


def _train_time_at(workdir: pathlib.Path, start: int | None, meta: dict | None) -> float | None:
  """The training time of the steps up to `start` (0 for a run from scratch): recorded in the
  step's metadata, or by a `results.json` of that very step; None where neither has it."""
  if start is None:
    return 0.0
  t = (meta or {}).get("train_time_s")
  if isinstance(t, (int, float)):
    return float(t)
  results = workdir_lib.read_results(workdir)
  if results.get("train_steps") == start and isinstance(results.get("train_time_s"),
                                                        (int, float)):
    return float(results["train_time_s"])
  return None


def _set_aside_after(workdir: pathlib.Path, step: int, say) -> None:
  """Moves the checkpoints after `step` out of the resume's way (`--resume_step`)."""
  moved = ckpt_lib.set_aside_steps_after(workdir / ckpt_lib.CHECKPOINT_DIR, step,
                                         workdir / ckpt_lib.SET_ASIDE_DIR)
  if jax.process_count() > 1:
    multihost_utils.sync_global_devices("jtopo:checkpoints-set-aside")
  say(f"moved the checkpoints of steps {', '.join(map(str, moved))} to "
      f"{workdir / ckpt_lib.SET_ASIDE_DIR}")


def train_loop(config, trainer: steps.Trainer, state: steps.TrainState, train_iter, *,
               ckpts: ckpt_lib.Checkpoints, log: hooks.MetricsLog, total_steps: int,
               steps_per_epoch: int,
               train_time_s: float = 0.0) -> tuple[steps.TrainState, float]:
  """Steps `trainer` on batches of `train_iter` from `state` until `total_steps`.

  Uses `config.{log_every_steps, checkpoint_every_steps, batch_size, progress, method}`. The
  step's metrics stay on the device until a log step, a checkpoint step or a stop
  (`hooks.PendingMetrics`), so the host does not wait for the device at every step.

  `train_time_s` is the training time of the steps before `state` (those of the runs this one
  resumes); each checkpoint records the time up to its step (`train_time_s` in its metadata).

  Returns:
    `(state, seconds)`: the state after the last step, and the training time up to it.

  Raises:
    NumericalError: a non-finite loss or gradient norm, naming the step; nothing is saved
      after the last good checkpoint.
    Interrupted: SIGTERM/SIGINT, after saving the state of the last completed step.
  """
  step = int(state.step)
  if step >= total_steps:
    return state, train_time_s
  t0 = time.time()
  saved = {}

  def step_meta() -> dict:
    # The time up to a checkpoint's step, in its metadata: a rerun resumes the count there.
    saved["train_time_s"] = train_time_s + time.time() - t0
    return dict(saved)

  bar = tqdm(total=total_steps, initial=step,
             disable=not (config.progress and jax.process_index() == 0),
             dynamic_ncols=True, desc=config.method, file=sys.stderr)
  pending = hooks.PendingMetrics()
  logs = hooks.LogCadence(log, config.log_every_steps, total_steps, config.batch_size,
                          steps_per_epoch, bar)
  saves = hooks.CheckpointCadence(ckpts, config.checkpoint_every_steps, total_steps,
                                  train_iter, step_meta)

  def fetch():
    rows = pending.fetch(saves.latest())
    logs.add(rows)
    saves.add(rows)

  # `(step, data position after it)`: a second Ctrl-C may land inside `next(train_iter)`,
  # and the checkpoint it leaves must resume with the first batch that step did not train on.
  checkpointable = hasattr(train_iter, "get_state")
  position = (step, train_iter.get_state()) if checkpointable else None
  with stopping.stop_signals(ckpts.manager) as stop:
    try:
      while step < total_steps:
        batch = next(train_iter)
        state, metrics = trainer.train_step(state, trainer.shard_batch(batch))
        if checkpointable:
          position = (step + 1, train_iter.get_state())
        step += 1
        pending.add(step, metrics)
        bar.update(1)
        if logs.due(step) or saves.due(step):
          fetch()
          if logs.due(step):
            logs.write(step)
        # Every process asks at every step: on several hosts the answer is agreed (one step
        # for all), so the collective save below starts on all of them together.
        if stop.should_stop(step):
          fetch()
          with stop.saving_checkpoint():
            saves.save(step, state)
          bar.close()
          raise Interrupted(f"{stop.reason(step)}; checkpoint saved in {ckpts.directory}; "
                            "rerun the same command to resume",
                            stop.signals[0] if stop.signals else signal.SIGTERM)
        if saves.due(step):
          with stop.saving_checkpoint():
            saves.save(step, state)
    except KeyboardInterrupt:
      # A second Ctrl-C during a step (one process only): the state in hand is the last
      # completed step, the data position the one saved after it.
      stop.saving = True  # later signals are counted, never raised
      bar.close()
      pending.fetch(saves.latest())  # a non-finite step is never saved
      step_done = int(state.step)
      if ckpts.latest_step() != step_done:
        if position is not None and position[0] == step_done:
          train_iter.set_state(position[1])
        ckpts.save(step_done, state, data_iter=train_iter, meta=step_meta())
      raise Interrupted(f"interrupted at step {step_done}; checkpoint saved in "
                        f"{ckpts.directory}; rerun the same command to resume",
                        signal.SIGINT) from None
    finally:
      # An asynchronous save still being written completes (with its manifest) before the
      # loop returns or raises; a synchronous one already has.
      ckpts.wait()
  bar.close()
  # The last step is always saved: its checkpoint and the results record the same time.
  return state, saved.get("train_time_s", train_time_s + time.time() - t0)
