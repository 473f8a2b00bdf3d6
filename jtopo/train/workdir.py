"""The records of a training workdir: its lock, its config, its metrics log, the route it
trained on and its results.

* `prepare(workdir)`: the absolute workdir, created, or `ConfigError [workdir]` when it cannot
  be written.
* `lock(workdir)`: one run a workdir. Two runs on one workdir would interleave `metrics.jsonl`
  and both write checkpoint steps; the second is refused with a `ConfigError` naming the pid
  that holds the lock. The lock is an `flock` on `<workdir>/.lock` (which holds the pid and
  host of the run), so the kernel releases it when the process ends, even by SIGKILL: a lock
  left by a dead run never blocks the next one.
* `check_resume_config(workdir, config, step)`: a rerun resumes the checkpoint only with the
  config it was trained with. `config.json` is the config of the run that started the
  workdir and is never overwritten while a checkpoint exists; the fields in `CHANGEABLE` may
  differ when the rerun allows it (`--allow_config_change`), and each such change is appended
  to `config_changes.jsonl` with the step it takes effect at. `read_config(workdir)` is the
  config in force: `config.json` with the recorded changes applied.
* `trim_metrics(workdir, step)`: a run killed after its last checkpoint logged steps that its
  resumed run trains again; they are cut from `metrics.jsonl` before it does.
* `write_train_route(workdir, route, node_poses)` / `read_train_route(workdir)`:
  `train_route.json`, the route a run trained on and, for places, its classes' poses, which a
  later evaluation (`jtopo.train.reevaluation`) and `jtopo.inference.load` use.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import pathlib
import socket
import time

import jax
import ml_collections
import numpy as np
from jax.experimental import multihost_utils

from jtopo import atomic, checkpoints, configs, inference
from jtopo.data import keyframes
from jtopo.errors import ConfigError

LOCK_FILE = ".lock"
CONFIG_JSON = "config.json"
CONFIG_CHANGES = "config_changes.jsonl"
METRICS = "metrics.jsonl"
RESULTS_JSON = "results.json"
TRAIN_ROUTE_JSON = inference.TRAIN_ROUTE_JSON  # read by `inference.load`

# Fields that do not change what is trained or measured (how often to log and save, how many
# checkpoints to keep and how they are written, the progress bar, Grain's worker processes):
# they may differ on every rerun.
BOOKKEEPING = ("progress", "worker_count", "log_every_steps", "checkpoint_every_steps",
               "keep_checkpoints", "async_checkpointing")
# Fields that a resumed run may change when it allows it: the length of the run, and what the
# finished network is evaluated on. (With a cosine schedule the length also sets the learning
# rate of the remaining steps.)
CHANGEABLE = ("num_steps", "num_epochs", "eval_batch_size", "eval_run", "eval_lengths_m",
              "data_dir")


# ----------------------------------------------------------------------------- the folder

def check_folder(path: pathlib.Path, key: str) -> None:
  """`ConfigError` naming `key` where `path` is a file, or lies under one."""
  if path.exists() and not path.is_dir():
    raise ConfigError(path, "is a file, not a folder", key=key)
  above = next((p for p in path.parents if p.exists()), None)
  if above is not None and not above.is_dir():
    raise ConfigError(path, f"cannot create the folder: {above} is a file", key=key)


def remove_if_unused(path: pathlib.Path) -> None:
  """Removes the workdir `path` if it holds nothing but the lock: a run refused before it
  wrote anything leaves no folder behind."""
  try:
    entries = [e.name for e in path.iterdir()]
    if set(entries) <= {LOCK_FILE}:
      for name in entries:
        (path / name).unlink()
      path.rmdir()
  except OSError:
    pass  # another process wrote into it meanwhile: it stays


def prepare(workdir) -> pathlib.Path:
  """The absolute workdir, created; `ConfigError` if it cannot be written."""
  if not workdir:
    raise ConfigError(None, "no workdir given", key="workdir")
  path = pathlib.Path(workdir).expanduser().absolute()
  check_folder(path, "workdir")
  try:
    path.mkdir(parents=True, exist_ok=True)
    probe = path / f".write-test-{os.getpid()}"
    probe.write_text("")
    probe.unlink()
  except OSError as e:
    raise ConfigError(path, f"workdir is not writable: {e.strerror or e}", key="workdir") from None
  return path


def write_json(path: pathlib.Path, obj, **kwargs) -> None:
  """`obj` as JSON in `path`, written to a temporary name and renamed."""
  atomic.write_text(path, json.dumps(obj, **kwargs) + "\n")


# ----------------------------------------------------------------------------- the lock

@contextlib.contextmanager
def lock(workdir: pathlib.Path, enabled: bool = True):
  """Holds `<workdir>/.lock` for the duration of the block; `ConfigError` if another live run
  holds it. `enabled=False` (processes other than 0 of a multi-host run) takes no lock."""
  if not enabled:
    yield None
    return
  path = pathlib.Path(workdir) / LOCK_FILE
  fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
  try:
    try:
      fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
      holder = _read_holder(path)
      raise ConfigError(path, f"another run ({holder}) is using this workdir; wait for it to "
                        "end or stop it, or give this run another --workdir",
                        key="workdir") from None
    os.ftruncate(fd, 0)
    os.write(fd, json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                             "since": time.time()}).encode() + b"\n")
    yield path
  finally:
    os.close(fd)  # releases the flock


@contextlib.contextmanager
def exclusive(workdir: pathlib.Path):
  """`lock(workdir)` held by process 0 for the block; every process learns its outcome, so a
  refused run stops on all of them."""
  error = None
  with contextlib.ExitStack() as stack:
    if jax.process_index() == 0:
      try:
        stack.enter_context(lock(workdir))
      except ConfigError as e:
        error = e
    if jax.process_count() > 1:
      refused = bool(multihost_utils.broadcast_one_to_all(np.int32(error is not None)))
      if refused and error is None:
        error = ConfigError(workdir / LOCK_FILE, "process 0 found the workdir in use by "
                            "another run", key="workdir")
    if error is not None:
      raise error
    yield


def _read_holder(path: pathlib.Path) -> str:
  try:
    rec = json.loads(path.read_text())
    return f"pid {int(rec['pid'])} on {rec.get('host', '?')}"
  except (OSError, ValueError, KeyError, TypeError):
    return "a process that has not yet written its pid"


# ----------------------------------------------------------------------------- the config

def _flat(d: dict, prefix: str = "") -> dict:
  out = {}
  for k, v in d.items():
    key = f"{prefix}{k}"
    if isinstance(v, dict):
      out.update(_flat(v, key + "."))
    else:
      out[key] = v
  return out


def _top(key: str) -> str:
  return key.split(".", 1)[0]


def _read_json_lines(path: pathlib.Path) -> list[dict]:
  rows = []
  for n, line in enumerate(path.read_text().splitlines(), 1):
    if not line.strip():
      continue
    try:
      rows.append(json.loads(line))
    except json.JSONDecodeError as e:
      raise ConfigError(path, f"invalid JSON: {e.msg}", line=n) from None
  return rows


def read_config(workdir) -> dict:
  """The config in force in `workdir` (plain JSON values): `config.json` with the changes of
  `config_changes.jsonl` applied; `{}` when the workdir has no config.json."""
  workdir = pathlib.Path(workdir)
  path = workdir / CONFIG_JSON
  if not path.exists():
    return {}
  try:
    config = json.loads(path.read_text())
  except (OSError, json.JSONDecodeError) as e:
    raise ConfigError(path, f"cannot read the run's config: {e}") from None
  # A config.json that names its one training run as `train_run` trained on
  # `train_runs = [that run]`: the same config, so its checkpoints resume.
  if isinstance(config, dict) and "train_run" in config and "train_runs" not in config:
    config["train_runs"] = [config.pop("train_run")]
  # One without `label_sigma_m` trained on one-hot place targets, which 0 means; one without
  # `turn_deg` on views as rendered, which 0 means.
  if isinstance(config, dict) and "model" in config:
    config.setdefault("label_sigma_m", 0.0)
    config.setdefault("turn_deg", 0.0)
    # An empty `keyframe_kwargs` selected key-frames with `select_keyframes`' defaults.
    if config.get("keyframe_kwargs", {}) == {}:
      config["keyframe_kwargs"] = {k: list(v) if isinstance(v, tuple) else v
                                   for k, v in keyframes.SELECTION_DEFAULTS.items()}
  changes = workdir / CONFIG_CHANGES
  if changes.exists():
    for row in _read_json_lines(changes):
      for key, (_, new) in row.get("changes", {}).items():
        node = config
        *parents, last = key.split(".")
        for p in parents:
          node = node.setdefault(p, {})
        node[last] = new
  return config


_MISSING = object()  # a field one of the two configs does not have


def _show(v) -> str:
  return "(not recorded)" if v is _MISSING else json.dumps(v)


def config_differences(recorded: dict, config) -> dict[str, tuple]:
  """`{key: (recorded value, new value)}` over the fields outside `BOOKKEEPING`."""
  old, new = _flat(recorded), _flat(configs.to_dict(config))
  out = {}
  for key in sorted(set(old) | set(new)):
    if _top(key) in BOOKKEEPING:
      continue
    a, b = old.get(key, _MISSING), new.get(key, _MISSING)
    if a != b:
      out[key] = (a, b)
  return out


def check_resume_config(workdir: pathlib.Path, config: ml_collections.ConfigDict, step: int,
                        allow_change: bool = False,
                        checkpoint_config: dict | None = None) -> dict[str, tuple]:
  """Refuses (`ConfigError`, one line naming the keys) a resume of checkpoint `step` with a
  config that differs from the one it was trained with; returns the allowed changes (fields
  of `CHANGEABLE`, with `allow_change`), which `record_config` then appends.

  The config trained with is `checkpoint_config` (the one the checkpoint's metadata carries),
  else the workdir's config in force (`read_config`); with neither, nothing is refused.
  """
  recorded = checkpoint_config or read_config(workdir)
  if not recorded:
    return {}
  diff = config_differences(recorded, config)
  if not diff:
    return {}
  allow = bool(allow_change)
  fixed = {k: v for k, v in diff.items() if _top(k) not in CHANGEABLE}
  changeable = {k: v for k, v in diff.items() if _top(k) not in fixed}
  shown = lambda d: ", ".join(f"{k} {_show(a)} -> {_show(b)}" for k, (a, b) in d.items())
  path = workdir / CONFIG_JSON
  if not path.exists():
    path = workdir / checkpoints.CHECKPOINT_DIR / str(step) / "meta"
  if fixed:
    raise ConfigError(path, f"the checkpoint (step {step}) was trained with another config: "
                      f"{shown(fixed)}; rerun with the recorded values, or use another "
                      f"--workdir for the new config" + (
                          f" (with --allow_config_change a resume may change "
                          f"{', '.join(CHANGEABLE)})" if not allow else ""), key=_top(
                              next(iter(fixed))))
  if not allow:
    raise ConfigError(path, f"the checkpoint (step {step}) was trained with another config: "
                      f"{shown(changeable)}; pass --allow_config_change to resume with the new "
                      f"value (the change is recorded in {CONFIG_CHANGES})",
                      key=_top(next(iter(changeable))))
  return changeable


def record_config(workdir: pathlib.Path, config, step: int | None,
                  changes: dict[str, tuple]) -> None:
  """Writes `config.json` for a run without a checkpoint (`step` None), else appends the
  allowed `changes` of a resumed run to `config_changes.jsonl`."""
  workdir = pathlib.Path(workdir)
  if step is None or not (workdir / CONFIG_JSON).exists():
    configs.write_json(config, workdir / CONFIG_JSON)
    # A record of changes to a run that left no checkpoint describes nothing trained.
    (workdir / CONFIG_CHANGES).unlink(missing_ok=True)
    return
  if changes:
    row = {"step": int(step), "time": time.time(),
           "changes": {k: [None if a is _MISSING else a, None if b is _MISSING else b]
                       for k, (a, b) in changes.items()}}
    with open(workdir / CONFIG_CHANGES, "a") as f:
      f.write(json.dumps(row) + "\n")


# ----------------------------------------------------------------------------- metrics

def trim_metrics(workdir: pathlib.Path, step: int | None) -> int:
  """Drops the rows of `metrics.jsonl` after `step` (all of them when `step` is None) and a
  line cut short by a kill; returns how many were dropped. The rewrite is atomic."""
  path = pathlib.Path(workdir) / METRICS
  if not path.exists():
    return 0
  keep, dropped = [], 0
  for line in path.read_text().splitlines():
    try:
      row = json.loads(line)
      ok = step is not None and int(row["step"]) <= step
    except (json.JSONDecodeError, KeyError, TypeError, ValueError):
      ok = False
    if ok:
      keep.append(line)
    elif line.strip():
      dropped += 1
  if dropped:
    atomic.write_text(path, "".join(line + "\n" for line in keep))
  return dropped


# ----------------------------------------------------------------------------- the route

def write_train_route(workdir: pathlib.Path, route, node_poses=None) -> None:
  """Records the route a run trains on and, for places, its classes' poses `[K, 3]`.

  `config.route` may be empty (the default ViZDoom route), and the default changes with the
  renderer's version: evaluating later must use the route and key-frames trained on.
  """
  rec = {"route": os.fspath(route.root), "route_name": route.name}
  if node_poses is not None:
    rec["node_poses"] = np.asarray(node_poses, np.float64).tolist()
  write_json(pathlib.Path(workdir) / TRAIN_ROUTE_JSON, rec)


def read_results(workdir: pathlib.Path) -> dict:
  """The run's `results.json`, or `{}` where it has none (or it cannot be read)."""
  try:
    rec = json.loads((pathlib.Path(workdir) / RESULTS_JSON).read_text())
  except (OSError, json.JSONDecodeError):
    return {}
  return rec if isinstance(rec, dict) else {}


def read_train_time(workdir: pathlib.Path) -> float | None:
  """The training wall time (`train_time_s`) of the run's `results.json`, or None where the run
  has not finished (or its results cannot be read: the time is then unknown, not zero)."""
  try:
    rec = json.loads((pathlib.Path(workdir) / RESULTS_JSON).read_text())
  except (OSError, json.JSONDecodeError):
    return None
  t = rec.get("train_time_s") if isinstance(rec, dict) else None
  return float(t) if isinstance(t, (int, float)) else None


def read_train_route(workdir: pathlib.Path) -> dict:
  """`train_route.json`, else the route named by `results.json`, else `{}`."""
  for name in (TRAIN_ROUTE_JSON, RESULTS_JSON):
    path = pathlib.Path(workdir) / name
    if not path.exists():
      continue
    try:
      rec = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
      raise ConfigError(path, f"cannot read the run's training route: {e}") from None
    if rec.get("route"):
      return rec
  return {}
