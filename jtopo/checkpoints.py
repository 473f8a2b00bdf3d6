"""Orbax checkpoints of a workdir, shared by training (resume) and inference (`load`).

```
<workdir>/checkpoints/<step>/
  model/   params + model_state (BatchNorm statistics)        what inference needs
  train/   step + optimiser state                             what resuming also needs
  meta/    JSON: format_version, model name and kwargs, task, parameter shapes, the run's
           config and its training time up to this step
  data/    the training data iterator's position (Grain iterator state, one file a process)
  jtopo_sha256.json   the SHA-256 of every file above, written when the step is complete
```

Orbax writes each step into a temporary folder and renames it when complete, so a run killed
at any moment (even during a save) leaves only complete checkpoints; `latest_step()` sees only
those. With `async_save=True` (Orbax's asynchronous checkpointer) `save`
returns once the arrays are copied to the host and the files are written in the background; the
manifest below is written when the write completes (at the next `save`, `wait()` or `close()`),
so a run killed in between leaves its latest step complete but without a manifest. The manager keeps the last `max_to_keep` steps and, besides them, the best one (lowest
`best_metric`, e.g. the training loss since the previous save).

Orbax does not notice most damaged array files (flipped bytes restore as other numbers), and
reports the others with pages of TensorStore detail. So every restore first checks the step's
files against `jtopo_sha256.json`: a damaged step is a one-line `CheckpointError` that names
the intact earlier steps and how to resume from one (`resume_step`).

This module never imports the training loop: `load(workdir)` rebuilds the network from the
checkpoint's own metadata and restores only `model/`.

>>> # ckpts = Checkpoints(workdir + "/checkpoints", meta=checkpoint_meta(...))
>>> # ckpts.save(step, state, data_iter=it, metrics={"loss": 0.3})
>>> # state = ckpts.restore(abstract_state, data_iter=it)      # latest step
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import logging
import os
import pathlib
import shutil
import threading
import time
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp
from orbax.checkpoint import checkpoint_managers as ocm

from jtopo import atomic, pure
from jtopo.errors import CheckpointError

FORMAT_VERSION = 1
CHECKPOINT_DIR = "checkpoints"
# Where a resume from an earlier step moves the later steps (damaged or abandoned).
SET_ASIDE_DIR = "checkpoints_set_aside"
ITEMS = ("model", "train", "meta", "data")
# Orbax writes step N into `N<TMP_SUFFIX>` and renames it when complete.
TMP_SUFFIX = ".orbax-checkpoint-tmp"
MANIFEST = "jtopo_sha256.json"


def saved_steps(directory) -> list[int]:
  """The complete steps in a checkpoint folder (its folders named by a step number)."""
  directory = pathlib.Path(directory)
  if not directory.is_dir():
    return []
  return sorted(int(p.name) for p in directory.iterdir() if p.is_dir() and p.name.isdigit())


def _file_digests(step_dir: pathlib.Path) -> dict[str, str]:
  out = {}
  for path in sorted(step_dir.rglob("*")):
    if path.is_file() and path.name != MANIFEST:
      h = hashlib.sha256()
      with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
          h.update(block)
      out[path.relative_to(step_dir).as_posix()] = h.hexdigest()
  return out


def write_manifest(step_dir) -> None:
  """Records the SHA-256 of every file of a complete step (`MANIFEST`, written atomically)."""
  step_dir = pathlib.Path(step_dir)
  atomic.write_text(step_dir / MANIFEST,
                    json.dumps(_file_digests(step_dir), indent=1, sort_keys=True) + "\n")


def verify_step(step_dir) -> str | None:
  """What is wrong with a step's files (a missing, changed or unreadable one), or None when
  they match its manifest or the step has none (nothing to check against)."""
  step_dir = pathlib.Path(step_dir)
  try:
    want = json.loads((step_dir / MANIFEST).read_text())
  except FileNotFoundError:
    return None
  except (OSError, ValueError) as e:
    return f"{MANIFEST} is unreadable ({e})"
  try:
    have = _file_digests(step_dir)
  except OSError as e:
    return f"a file cannot be read ({e.strerror or e})"
  for name, digest in sorted(want.items()):
    if name not in have:
      return f"{name} is missing"
    if have[name] != digest:
      return f"{name} differs from the file that was saved"
  return None


def set_aside_steps_after(directory, step: int, dest) -> list[int]:
  """Moves the steps after `step` from `directory` into `dest` (kept, out of the resume's way);
  returns them. Only process 0 moves (the folder is shared)."""
  later = [s for s in saved_steps(directory) if s > step]
  if jax.process_index() != 0 or not later:
    return later
  dest = pathlib.Path(dest)
  dest.mkdir(parents=True, exist_ok=True)
  for s in later:
    target = dest / str(s)
    n = 1
    while target.exists():
      target, n = dest / f"{s}.{n}", n + 1
    os.rename(pathlib.Path(directory) / str(s), target)
  return later


def read_step_meta(directory, step: int) -> dict | None:
  """The metadata of a saved step whose files are intact, or None where it cannot be read
  (a damaged step is reported by the restore, with the steps to fall back to)."""
  directory = pathlib.Path(directory)
  if verify_step(directory / str(step)) is not None:
    return None
  ckpts = Checkpoints(directory, read_only=True, keep_best=False)
  try:
    return ckpts.read_meta(step)
  except CheckpointError:
    return None
  finally:
    ckpts.close()


def _remove_partial_steps(directory: pathlib.Path, step: int | None = None) -> None:
  """Deletes the temporary folders of unfinished saves (of `step`, or of every step).

  A save that failed (full disk) or was killed leaves `N.orbax-checkpoint-tmp`; Orbax does not
  remove it on the next start, and a later save of the same step then fails on it. Only
  process 0 deletes: the folder is shared by all processes.
  """
  if jax.process_index() != 0 or not directory.is_dir():
    return
  pattern = f"{step}{TMP_SUFFIX}*" if step is not None else f"*{TMP_SUFFIX}*"
  for tmp in directory.glob(pattern):
    shutil.rmtree(tmp, ignore_errors=True)


def checkpoint_meta(model_name: str, model_kwargs: dict, task: str, params,
                    extra: dict | None = None) -> dict:
  """The JSON metadata stored with every checkpoint (checked on restore)."""
  return {"format_version": FORMAT_VERSION, "model": model_name,
          "model_kwargs": _jsonable(model_kwargs), "task": task,
          "num_params": pure.count_params(params), "param_shapes": pure.flat_shapes(params),
          **(extra or {})}


def _jsonable(x):
  return json.loads(json.dumps(x, default=lambda o: o.tolist() if hasattr(o, "tolist") else
                               list(o) if isinstance(o, (tuple, set)) else str(o)))


def _is_grain_iterator(it) -> bool:
  try:
    import grain
  except ImportError:  # pragma: no cover - grain is a dependency
    return False
  return isinstance(it, (grain.DatasetIterator, grain.DataLoaderIterator))


class Checkpoints:
  """An Orbax `CheckpointManager` over `<directory>/<step>/{model,train,meta,data}`.

  Args:
    directory: the checkpoint folder (made absolute, created if missing).
    meta: `checkpoint_meta(...)` of the model being trained (checked against every restore).
    max_to_keep: how many of the latest steps to keep.
    keep_best: also keep the step with the lowest `best_metric` among the saved metrics.
    best_metric: the metrics key that ranks checkpoints (lower is better).
    async_save: write in the background (see the module's docstring); a write error is then
      raised by the next `save`, `wait()` or `close()`.
  """

  def __init__(self, directory, *, meta: dict | None = None, max_to_keep: int = 3,
               keep_best: bool = True, best_metric: str = "loss", read_only: bool = False,
               async_save: bool = False):
    self.directory = pathlib.Path(directory).absolute()
    self.meta = meta
    self.async_save = async_save
    self._in_flight: int | None = None  # the step an asynchronous save is writing
    policies = [ocm.LatestN(n=max_to_keep)]
    if keep_best:
      # BestN sorts by the metric (descending with reverse=True) and keeps the tail: the lowest.
      policies.append(ocm.BestN(get_metric_fn=lambda m: float(m[best_metric]), reverse=True,
                                n=1, keep_checkpoints_without_metrics=False))
    options = ocp.CheckpointManagerOptions(
        preservation_policy=ocm.AnyPreservationPolicy(policies), create=not read_only,
        enable_async_checkpointing=async_save, read_only=read_only,
        cleanup_tmp_directories=not read_only)
    try:
      if not read_only:
        self.directory.mkdir(parents=True, exist_ok=True)
        _remove_partial_steps(self.directory)
      self.manager = ocp.CheckpointManager(self.directory, options=options, item_names=ITEMS)
    except OSError as e:
      raise CheckpointError(self.directory, f"cannot open the checkpoint folder: "
                            f"{e.strerror or e}") from None

  def all_steps(self) -> list[int]:
    return sorted(self.manager.all_steps())

  def latest_step(self) -> int | None:
    return self.manager.latest_step()

  def save(self, step: int, state, *, data_iter=None, metrics: dict | None = None,
           meta: dict | None = None) -> bool:
    """Saves `state` (a `TrainState`) as `step`; `data_iter` with get_state/set_state.

    `meta` adds fields of this step alone (e.g. the training time so far) to its metadata.

    Raises:
      CheckpointError: when the folder cannot be written (e.g. a full disk); the checkpoints
        saved before stay intact.
    """
    if self.meta is None:
      raise ValueError("Checkpoints(meta=...) is required to save")
    items = {
        "model": ocp.args.StandardSave({"params": state.params,
                                        "model_state": state.model_state}),
        "train": ocp.args.StandardSave({"step": state.step, "opt_state": state.opt_state}),
        "meta": ocp.args.JsonSave({**self.meta, **_jsonable(meta or {})}),
    }
    if data_iter is not None:
      items["data"] = self._data_save(data_iter)
    if metrics is not None:
      metrics = {k: float(v) for k, v in metrics.items()}
    self.wait()
    step = int(step)
    _remove_partial_steps(self.directory, step)
    before = set(threading.enumerate())
    try:
      saved = self.manager.save(step, args=ocp.args.Composite(**items), metrics=metrics,
                                force=True)
      if saved and self.async_save:
        self._in_flight = step
      else:
        self._finish(step if saved else None)
    except OSError as e:
      self._failed(step, e, before)
    return saved

  def wait(self) -> None:
    """Waits for an asynchronous save in progress and writes its manifest (no-op otherwise).

    Raises:
      CheckpointError: the save failed (e.g. a full disk); the earlier checkpoints are intact.
    """
    if self._in_flight is None:
      return
    step, self._in_flight = self._in_flight, None
    before = set(threading.enumerate())
    try:
      self._finish(step)
    except OSError as e:
      self._failed(step, e, before)

  def _finish(self, step: int | None) -> None:
    self.manager.wait_until_finished()
    if step is not None and jax.process_index() == 0:
      write_manifest(self.directory / str(step))

  def _failed(self, step: int, e: OSError, before: set) -> None:
    # The first failing item raises while Orbax's threads still write the others: let them
    # end before deleting what they wrote, else they recreate the half-written step.
    for t in set(threading.enumerate()) - before:
      _join_thread(t, timeout_s=30.0)
    _remove_partial_steps(self.directory, step)
    raise CheckpointError(self.directory / str(step), f"writing the checkpoint failed: "
                          f"{e.strerror or e}; the earlier checkpoints "
                          f"{self.all_steps()} are intact") from None

  @staticmethod
  def _data_save(it):
    if _is_grain_iterator(it):
      import grain
      return grain.checkpoint.CheckpointSave(it)
    return ocp.args.JsonSave(_jsonable(it.get_state()))

  def read_meta(self, step: int) -> dict:
    path = self.directory / str(step) / "meta"
    try:
      meta = self.manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
    except Exception as e:  # orbax raises many kinds for a damaged folder
      raise CheckpointError(path, f"cannot read the checkpoint metadata: {e}") from None
    meta = meta["meta"]
    if not isinstance(meta, dict) or "format_version" not in meta:
      raise CheckpointError(path, "not a jtopo checkpoint (no format_version)",
                            key="format_version")
    return meta

  def check(self, step: int, expected: dict | None = None) -> dict:
    """Reads step `step`'s metadata and checks it against `expected` (default `self.meta`).

    Raises:
      CheckpointError: a newer format, another model, or a parameter of another shape, naming
        the key.
    """
    meta = self.read_meta(step)
    path = self.directory / str(step) / "meta"
    if int(meta["format_version"]) > FORMAT_VERSION:
      raise CheckpointError(path, f"written in checkpoint format {meta['format_version']}, "
                            f"newer than this jtopo reads ({FORMAT_VERSION}); upgrade jtopo",
                            key="format_version")
    expected = self.meta if expected is None else expected
    if expected is None:
      return meta
    saved, want = meta.get("param_shapes", {}), expected["param_shapes"]
    other = (f"the checkpoint holds model {meta.get('model')!r}, this run builds "
             f"{expected['model']!r}")
    for key in sorted(set(saved) | set(want)):
      if key not in saved:
        raise CheckpointError(path, f"parameter missing from the checkpoint ({other})",
                              key=f"params/{key}")
      if key not in want:
        raise CheckpointError(path, f"parameter the model does not have ({other})",
                              key=f"params/{key}")
      if list(saved[key]) != list(want[key]):
        raise CheckpointError(path, f"parameter has shape {saved[key]} in the checkpoint, the "
                              f"model expects {want[key]} ({other})", key=f"params/{key}")
    if meta.get("task") != expected.get("task"):
      raise CheckpointError(path, f"task {meta.get('task')!r} in the checkpoint, this run is "
                            f"{expected.get('task')!r}", key="task")
    return meta

  def intact_steps(self, before: int | None = None) -> list[int]:
    """The saved steps (before `before`) whose files match their manifest, latest first."""
    steps = [s for s in self.all_steps() if before is None or s < before]
    return [s for s in reversed(steps) if (self.directory / str(s) / MANIFEST).exists()
            and verify_step(self.directory / str(s)) is None]

  def damaged(self, step: int, problem: str, fallback: str) -> CheckpointError:
    """The one-line error of a damaged step: what is wrong, which earlier steps are intact
    and `fallback`, a format string of how to use one (`{step}` is the latest intact)."""
    intact = self.intact_steps(before=step)
    if intact:
      how = (f"the intact earlier checkpoints are steps {', '.join(map(str, intact))}; "
             + fallback.format(step=intact[0]))
    else:
      how = (f"no earlier checkpoint is intact; move {self.directory} away to train from "
             f"the start")
    return CheckpointError(self.directory / str(step), f"checkpoint step {step} is damaged "
                           f"({problem}); {how}")

  def verify(self, step: int, fallback: str = "resume from one with --resume_step={step}"):
    """Raises `damaged(...)` when step `step`'s files do not match its manifest."""
    problem = verify_step(self.directory / str(step))
    if problem is not None:
      raise self.damaged(step, problem, fallback)

  def _restore(self, step: int, args, fallback: str):
    """`manager.restore` with Orbax's failure reduced to one line (its asyncio tasks log
    every failed array, with the TensorStore spec, at ERROR)."""
    try:
      with _quiet_asyncio():
        return self.manager.restore(step, args=args)
    except Exception as e:  # orbax raises many kinds for a damaged folder
      reason = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
      reason = reason.split(" See full TensorStore details")[0].split(" [tensorstore_spec")[0]
      raise self.damaged(step, f"cannot restore: {reason[:200]}", fallback) from None

  def restore(self, abstract_state, *, step: int | None = None, data_iter=None,
              fallback: str = "resume from one with --resume_step={step}"):
    """Restores a `TrainState` like `abstract_state` (and `data_iter`'s position in place).

    `step` defaults to the latest complete checkpoint. A damaged step raises the one-line
    `CheckpointError` of `damaged` (with `fallback`: how to use an intact earlier step).
    """
    step = self.latest_step() if step is None else step
    if step is None:
      raise CheckpointError(self.directory, "no checkpoint to restore")
    self.verify(step, fallback)
    self.check(step)
    items = {
        "model": ocp.args.StandardRestore({"params": abstract_state.params,
                                           "model_state": abstract_state.model_state}),
        "train": ocp.args.StandardRestore({"step": abstract_state.step,
                                           "opt_state": abstract_state.opt_state}),
    }
    has_data = data_iter is not None and (self.directory / str(step) / "data").exists()
    grain_data = has_data and _is_grain_iterator(data_iter)
    if grain_data:
      import grain
      items["data"] = grain.checkpoint.CheckpointRestore(data_iter)
    elif has_data:
      items["data"] = ocp.args.JsonRestore()
    out = self._restore(step, ocp.args.Composite(**items), fallback)
    if has_data and not grain_data:
      data_iter.set_state(out["data"])
    return dataclasses.replace(abstract_state, step=out["train"]["step"],
                               params=out["model"]["params"],
                               model_state=out["model"]["model_state"],
                               opt_state=out["train"]["opt_state"])

  def restore_model(self, params_like, model_state_like, *, step: int | None = None,
                    fallback: str = "load one with step={step}"):
    """Restores only `model/` (params, model_state) as numpy-backed arrays."""
    step = self.latest_step() if step is None else step
    if step is None:
      raise CheckpointError(self.directory, "no checkpoint to restore")
    # Replicated over this program's devices: without a target sharding Orbax would use the
    # saving run's topology, and a checkpoint written by a 2-process run would not load here.
    replicated = jax.sharding.NamedSharding(
        jax.sharding.Mesh(np.asarray(jax.devices()), ("replica",)), jax.sharding.PartitionSpec())
    abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype,
                                                           sharding=replicated),
                            {"params": params_like, "model_state": model_state_like})
    out = self._restore(step, ocp.args.Composite(model=ocp.args.StandardRestore(abstract)),
                        fallback)
    return out["model"]["params"], out["model"]["model_state"]

  def close(self):
    self.wait()
    self.manager.wait_until_finished()
    self.manager.close()


@contextlib.contextmanager
def _quiet_asyncio():
  logger = logging.getLogger("asyncio")
  level = logger.level
  logger.setLevel(logging.CRITICAL)
  try:
    yield
  finally:
    logger.setLevel(level)


@dataclasses.dataclass
class Loaded:
  """A trained network loaded from a workdir: the static `model_def` and its two pytrees."""
  model_def: pure.ModelDef
  params: Any
  model_state: Any
  meta: dict
  step: int

  @property
  def state(self) -> dict:
    """`{"params", "model_state"}`: the pytree `jtopo.inference` functions take."""
    return {"params": self.params, "model_state": self.model_state}


def load(workdir, *, step: int | None = None) -> Loaded:
  """Loads the latest (or `step`'s) trained network of a workdir, for inference.

  Rebuilds the network from the checkpoint metadata with `jtopo.models.build_model` and restores
  only the parameters and model state (no optimiser, no data, no training code).

  Raises:
    CheckpointError: no checkpoint, a newer format, or parameters that do not fit the model.
  """
  from jtopo import models  # the models package, not the training loop

  root = pathlib.Path(workdir).absolute()
  directory = root / CHECKPOINT_DIR if (root / CHECKPOINT_DIR).is_dir() else root
  if not directory.is_dir():
    raise CheckpointError(root, "no checkpoints folder: not a trained workdir")
  ckpts = Checkpoints(directory, read_only=True, keep_best=False)
  try:
    step = ckpts.latest_step() if step is None else step
    if step is None:
      raise CheckpointError(directory, "holds no complete checkpoint")
    ckpts.verify(step, "load one with load(workdir, step={step})")
    meta = ckpts.check(step, expected=None)
    try:
      model = models.init_model(meta["model"], seed=0, **meta["model_kwargs"])
    except (TypeError, ValueError, KeyError) as e:
      raise CheckpointError(directory / str(step) / "meta", f"cannot rebuild the model: {e}",
                            key="model") from None
    model_def, params, model_state = pure.split_model(model, meta["task"],
                                                      meta.get("inputs", "image"))
    ckpts.check(step, expected={"model": meta["model"], "task": meta["task"],
                                "param_shapes": pure.flat_shapes(params)})
    params, model_state = ckpts.restore_model(params, model_state, step=step,
                                              fallback="load one with load(workdir, step={step})")
  finally:
    ckpts.close()
  return Loaded(model_def, params, model_state, meta, int(step))


def _join_thread(t: threading.Thread, timeout_s: float) -> None:
  """`t.join(timeout_s)`, also for a thread that `threading.enumerate` lists while it is still
  starting (its `join` raises until it runs)."""
  deadline = time.monotonic() + timeout_s
  while True:
    try:
      t.join(timeout=max(0.0, deadline - time.monotonic()))
      return
    except RuntimeError:  # started by Orbax but not yet running
      if time.monotonic() >= deadline:
        return
      time.sleep(0.01)
