"""Experiment configs: big_vision-style config files and typed `field=value` overrides.

A config file is a Python file with `get_config(arg: str) -> ml_collections.ConfigDict`;
`"experiments/configs/vonet.py:quick"` calls it with `arg="quick"`. Overrides are
`"field=value"` strings (`"beta=1"`, `"model_kwargs.growth_rate=8"`, `"image_hw=(48,64)"`,
`"train_runs=map_run,train_run_1"` for a tuple of names),
the same that `--config.field=value` passes on the command line; each is checked against the
existing field: an unknown field or a value of the wrong type is a `ConfigError` naming the key.

>>> import ml_collections
>>> c = ml_collections.ConfigDict({"beta": 10.0, "image_hw": (96, 128), "name": "x"})
>>> apply_overrides(c, ["beta=1", "image_hw=64,48"]).beta, c.image_hw
(1.0, (64, 48))
>>> apply_overrides(c, ["betta=1"])  # doctest: +ELLIPSIS
Traceback (most recent call last):
...
jtopo.errors.ConfigError: ...[betta]: unknown config field; known fields: beta, image_hw, name
"""

from __future__ import annotations

import ast
import importlib.util
import json
import pathlib
from typing import Iterable, Sequence

import ml_collections

from jtopo import atomic
from jtopo.errors import ConfigError


def _installed_experiments_file(path: str) -> pathlib.Path | None:
  """`experiments/configs/x.py` inside the installed `experiments` package, if it is there.

  The experiments ship with jtopo, so `--config experiments/configs/vonet.py:quick` works from
  any working directory, not only from a checkout's root.
  """
  p = pathlib.Path(path)
  if p.is_absolute() or not p.parts or p.parts[0] != "experiments":
    return None
  spec = importlib.util.find_spec("experiments")
  if spec is None or not spec.submodule_search_locations:
    return None
  candidate = pathlib.Path(list(spec.submodule_search_locations)[0]).parent / p
  return candidate if candidate.is_file() else None


def load_config_file(spec: str) -> ml_collections.ConfigDict:
  """`"path/to/file.py[:arg]"` -> `get_config(arg)` of that file (`arg` defaults to "").

  A relative `experiments/...` path that is not under the working directory is read from the
  installed `experiments` package.
  """
  path, _, arg = str(spec).partition(":")
  p = pathlib.Path(path)
  if not p.is_file():
    p = _installed_experiments_file(path)
  if p is None:
    raise ConfigError(path, "config file not found")
  name = "jtopo_config_" + "".join(c if c.isalnum() else "_" for c in str(p.absolute()))
  mod_spec = importlib.util.spec_from_file_location(name, p)
  module = importlib.util.module_from_spec(mod_spec)
  try:
    mod_spec.loader.exec_module(module)
  except SyntaxError as e:
    raise ConfigError(path, f"invalid Python: {e.msg}", line=e.lineno) from None
  if not hasattr(module, "get_config"):
    raise ConfigError(path, "defines no get_config(arg)")
  try:
    config = module.get_config(arg)
  except ValueError as e:  # a variant the file does not know: its own message says which
    raise ConfigError(path, f"get_config({arg!r}): {e}", key="config") from None
  if not isinstance(config, ml_collections.ConfigDict):
    raise ConfigError(path, f"get_config({arg!r}) returned {type(config).__name__}, expected "
                      f"an ml_collections.ConfigDict")
  return config


def _parse_value(key: str, text: str, current):
  """Parses `text` as a value of the type of `current` (the field's present value)."""
  bare = False
  try:
    value = ast.literal_eval(text)
  except (ValueError, SyntaxError):
    value, bare = text, True  # a bare word: a string
  if isinstance(current, bool):
    if isinstance(value, str) and value.lower() in ("true", "false"):
      return value.lower() == "true"
    if isinstance(value, bool) or value in (0, 1):
      return bool(value)
  elif isinstance(current, int):
    if isinstance(value, int) and not isinstance(value, bool):
      return value
  elif isinstance(current, float):
    if isinstance(value, (int, float)) and not isinstance(value, bool):
      return float(value)
  elif isinstance(current, str):
    return text
  elif isinstance(current, (tuple, list)):
    if bare and "," in value:  # bare words: `map_run,train_run_1` is two names
      value = tuple(w.strip() for w in value.split(",") if w.strip())
    if isinstance(value, (int, float, str)) and not isinstance(value, bool):
      value = (value,)
    if isinstance(value, (tuple, list)):
      if current and value:
        proto = current[0]
        if isinstance(proto, (int, float)) and not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
          raise ConfigError(None, f"expected a sequence of numbers like {tuple(current)}, got "
                            f"{text!r}", key=key)
        if isinstance(proto, float):
          value = [float(v) for v in value]
      return type(current)(value)
  elif current is None:
    return value
  else:
    raise ConfigError(None, f"field of type {type(current).__name__} cannot be overridden from "
                      f"the command line", key=key)
  raise ConfigError(None, f"expected a value of type {type(current).__name__} (like "
                    f"{current!r}), got {text!r}", key=key)


def apply_overrides(config: ml_collections.ConfigDict,
                    overrides: Iterable[str]) -> ml_collections.ConfigDict:
  """Applies `"a.b=value"` overrides in place (and returns `config`).

  Raises:
    ConfigError: a malformed override, an unknown field or a value of the wrong type.
  """
  for item in overrides:
    key, sep, text = str(item).partition("=")
    key = key.strip()
    if not sep or not key:
      raise ConfigError(None, f"override {item!r} is not of the form field=value", key=key or None)
    parts = key.split(".")
    node = config
    for i, part in enumerate(parts):
      fields = sorted(node.keys()) if isinstance(node, ml_collections.ConfigDict) else []
      if part not in fields:
        where = ".".join(parts[:i])
        raise ConfigError(None, "unknown config field; known fields"
                          + (f" of {where}" if where else "") + ": " + ", ".join(fields),
                          key=key)
      if i < len(parts) - 1:
        node = node[part]
    current = node[parts[-1]]
    if isinstance(current, ml_collections.ConfigDict):
      raise ConfigError(None, f"is a group of fields ({', '.join(sorted(current.keys()))}); "
                        "override one of them", key=key)
    value = _parse_value(key, text.strip(), current)
    with config.unlocked():
      try:
        node[parts[-1]] = value
      except (TypeError, ValueError) as e:
        raise ConfigError(None, f"{e}", key=key) from None
  return config


def load(spec: str, overrides: Sequence[str] = ()) -> ml_collections.ConfigDict:
  """`load_config_file(spec)` followed by `apply_overrides(config, overrides)`."""
  return apply_overrides(load_config_file(spec), overrides)


def to_dict(config) -> dict:
  """A JSON-able plain dict of a ConfigDict (tuples become lists)."""
  if isinstance(config, ml_collections.ConfigDict):
    config = config.to_dict()
  return json.loads(json.dumps(config, default=lambda o: list(o) if isinstance(o, tuple)
                               else str(o)))


def write_json(config, path) -> pathlib.Path:
  """Writes the resolved config as JSON, atomically."""
  path = pathlib.Path(path)
  atomic.write_text(path, json.dumps(to_dict(config), indent=2, sort_keys=True) + "\n")
  return path


def split_argv(argv: Sequence[str], prefix: str = "--config.") -> tuple[list[str], list[str]]:
  """Separates `--config.field=value` arguments (returned as `field=value`) from the rest."""
  rest, overrides = [], []
  it = iter(argv)
  for a in it:
    if a.startswith(prefix):
      body = a[len(prefix):]
      if "=" not in body:  # `--config.field value`
        body = f"{body}={next(it, '')}"
      overrides.append(body)
    else:
      rest.append(a)
  return rest, overrides
