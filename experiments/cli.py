"""What the argparse entry points share: argument types that refuse what no path can be."""

from __future__ import annotations

import argparse


def path(text: str) -> str:
  """The argparse type of a file or folder flag: any path but the empty string.

  An empty `--out ""` would otherwise name the working directory.

  >>> path("runs/r1")
  'runs/r1'
  >>> path("")
  Traceback (most recent call last):
  argparse.ArgumentTypeError: expected a path, got an empty string
  """
  if not text.strip():
    raise argparse.ArgumentTypeError("expected a path, got an empty string")
  return text


def _parsers(parser: argparse.ArgumentParser):
  yield parser
  for action in parser._actions:
    if isinstance(action, argparse._SubParsersAction):
      for sub in action.choices.values():
        yield from _parsers(sub)


def as_flag(error, parser: argparse.ArgumentParser, **aliases: str):
  """A `ConfigError` whose key is a setting with a flag, with the key spelled as the flag
  (`[train_runs]` -> `[--train-runs]`); any other error as it is. `aliases` maps settings
  whose flag has another name (`map_name="--map"`)."""
  from jtopo.errors import ConfigError

  flags = {a.dest: max(a.option_strings, key=len) for p in _parsers(parser)
           for a in p._actions if a.option_strings}
  flags.update(aliases)
  if isinstance(error, ConfigError) and error.key in flags:
    return ConfigError(error.path, error.reason, key=flags[error.key])
  return error
