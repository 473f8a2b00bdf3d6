"""Grids of config overrides run into sub-workdirs, with one comparison table.

An ablation is a list of overrides, not a copy of a config:

  python -m experiments.sweep --config experiments/configs/vonet.py:quick \
      --sweep beta=1,10,100 [--sweep learning_rate=1e-3,3e-4] [--config.field=value] \
      [--workdir runs/sweep_beta]

runs the Cartesian product of the `--sweep` values, each into `<workdir>/<field>-<value>_...`,
writes `<workdir>/sweep.json` and prints one table. Each run calls the config's entry point:
`config.entry` (`"package.module:function"`, called as `function(config, workdir) -> dict`) if
the config has that field, else `jtopo.train.train_and_evaluate`, so other experiments (e.g. the
topometric fusion, whose parameters need no retraining) sweep the same way. A sub-workdir that
already holds results of the same config is resumed like any workdir (training checkpoints),
so rerunning an interrupted sweep continues it.
"""

from __future__ import annotations

import importlib
import itertools
import json
import os
import pathlib
import re
import time
from typing import Callable, Sequence

from jtopo import atomic, configs, tables
from jtopo.errors import ConfigError, JtopoError


def split_values(text: str) -> list[str]:
  """Splits `"1,10,(24,32)"` on the commas outside brackets: `["1", "10", "(24,32)"]`."""
  out, depth, cur = [], 0, ""
  for ch in text:
    if ch in "([{":
      depth += 1
    elif ch in ")]}":
      depth -= 1
    if ch == "," and depth == 0:
      out.append(cur.strip())
      cur = ""
    else:
      cur += ch
  if cur.strip():
    out.append(cur.strip())
  return out


def parse_sweeps(items: Sequence[str]) -> list[tuple[str, list[str]]]:
  """`["beta=1,10", "seed=0,1"]` -> `[("beta", ["1", "10"]), ("seed", ["0", "1"])]`."""
  out = []
  for item in items:
    key, sep, vals = str(item).partition("=")
    values = split_values(vals)
    if not sep or not key.strip() or not values:
      raise ConfigError(None, f"--sweep {item!r} is not of the form field=v1,v2,...",
                        key=key.strip() or None)
    out.append((key.strip(), values))
  keys = [k for k, _ in out]
  if len(set(keys)) != len(keys):
    raise ConfigError(None, "a field is swept twice", key=next(k for k in keys
                                                             if keys.count(k) > 1))
  return out


def grid(sweeps: Sequence[tuple[str, list[str]]]) -> list[list[str]]:
  """The Cartesian product as lists of `field=value` overrides."""
  keys = [k for k, _ in sweeps]
  return [[f"{k}={v}" for k, v in zip(keys, combo)]
          for combo in itertools.product(*[vals for _, vals in sweeps])]


def run_name(overrides: Sequence[str]) -> str:
  """A folder name for a run: `beta=1`, `seed=0` -> `beta-1_seed-0`."""
  name = "_".join(o.replace("=", "-") for o in overrides)
  return re.sub(r"[^A-Za-z0-9._-]+", "", name.replace(",", "x")) or "base"


def resolve_entry(config) -> Callable:
  """`config.entry` ("module:function") or `jtopo.train.train_and_evaluate`."""
  spec = config.get("entry", "") if hasattr(config, "get") else ""
  if not spec:
    from jtopo.train import train_and_evaluate
    return train_and_evaluate
  module, _, fn = str(spec).partition(":")
  try:
    return getattr(importlib.import_module(module), fn)
  except (ImportError, AttributeError) as e:
    raise ConfigError(None, f"entry {spec!r} cannot be imported: {e}", key="entry") from None


def check_config(config) -> None:
  """Checks a grid point's config as its entry point would before any work: the `check_config`
  of the entry's module (`jtopo.train.checks` for `train_and_evaluate`), if it has one."""
  entry = resolve_entry(config)
  module = importlib.import_module(entry.__module__)
  if entry.__name__ == "train_and_evaluate":
    from jtopo.train import checks
    module = checks
  check = getattr(module, "check_config", None)
  if check is not None:
    check(config)


def run_sweep(config_spec: str, sweeps: Sequence[str], workdir, *,
              base_overrides: Sequence[str] = (), say=print) -> dict:
  """Runs the grid; returns (and writes to `<workdir>/sweep.json`) all runs' results.

  A run that fails with a `JtopoError` is recorded with its message and the sweep goes on;
  `ConfigError`s in the overrides are raised before anything runs.
  """
  parsed = parse_sweeps(sweeps)
  workdir = pathlib.Path(workdir).absolute()
  runs = []
  plans = []
  for combo in grid(parsed):
    config = configs.load(config_spec, list(base_overrides) + combo)  # checks every field first
    try:
      check_config(config)  # and every value, before any run trains
    except ConfigError as e:
      raise ConfigError(e.path, f"{e.reason} (grid point {' '.join(combo)})",
                        key=e.key) from None
    plans.append((combo, config))
  from jtopo.train import workdir as workdir_lib
  workdir_lib.check_folder(workdir, "--workdir")
  try:
    workdir.mkdir(parents=True, exist_ok=True)
  except OSError as e:
    raise ConfigError(workdir, f"cannot create the folder: {e.strerror or e}",
                      key="--workdir") from None
  for i, (combo, config) in enumerate(plans):
    sub = workdir / run_name(combo)
    say(f"[sweep {i + 1}/{len(plans)}] {' '.join(combo)} -> {sub}")
    entry = resolve_entry(config)
    t0 = time.time()
    row = {"overrides": dict(o.split("=", 1) for o in combo), "workdir": os.fspath(sub)}
    try:
      results = entry(config, sub)
      row["results"] = dict(results or {})
    except JtopoError as e:
      row["error"] = str(e)
      say(f"[sweep {i + 1}/{len(plans)}] failed: {e}")
    row["wall_time_s"] = time.time() - t0
    runs.append(row)
  out = {"config": config_spec, "base_overrides": list(base_overrides),
         "sweep": {k: v for k, v in parsed}, "runs": runs}
  atomic.write_text(workdir / "sweep.json",
                    json.dumps(out, indent=2, sort_keys=True, default=str) + "\n")
  say("\n" + format_sweep(out))
  return out


def format_sweep(sweep: dict) -> str:
  """One comparison table: the swept fields, then each run's headline numbers."""
  from jtopo.train import evaluation

  keys = list(sweep["sweep"])
  ok = [dict(r["results"], overrides=r["overrides"]) for r in sweep["runs"] if "results" in r]
  failed = [r for r in sweep["runs"] if "error" in r]
  if ok and all(r.get("task") in ("vo", "place") for r in ok):
    text = evaluation.format_tables(ok, extra_columns=keys)
  elif ok:
    numeric = [k for k in ok[0] if k != "overrides" and isinstance(ok[0][k], (int, float))
               and not isinstance(ok[0][k], bool) and all(k in r for r in ok)]
    rows = [[r["overrides"][k] for k in keys] + [f"{r[k]:.4g}" for k in numeric] for r in ok]
    text = tables.format_table(keys + numeric, rows, rule=True)
  else:
    text = "no run finished"
  for r in failed:
    text += f"\nFAILED {r['overrides']}: {r['error']}"
  return text
