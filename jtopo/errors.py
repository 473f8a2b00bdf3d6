"""Exception types of jtopo.

Every error jtopo raises about data a user handed it derives from `JtopoError`, so the command
line entry points can print the message (which names the file, line, frame or key) and exit
non-zero without a traceback. A bad argument of a library function is an `ArgumentError` (a
`ValueError` naming the argument); `config_errors` turns it into the `ConfigError` of the
config key it came from.

>>> try:
...     raise PoseFileError("poses.txt", "expected 12 or 13 columns, got 3", line=7)
... except JtopoError as e:
...     print(e)
poses.txt:7: expected 12 or 13 columns, got 3
"""

from __future__ import annotations

import contextlib
import os


class JtopoError(Exception):
  """Base class of every error jtopo raises about user-supplied data or settings."""


def _where(path, line=None, key=None, frame=None) -> str:
  where = os.fspath(path) if path is not None else ""
  if line is not None:
    where += f":{line}"
  if frame is not None:
    where += f" (frame {frame})"
  if key is not None:
    where += f" [{key}]"
  return where.strip()


class LocatedError(JtopoError):
  """An error about a place in a file: `path[:line] [(frame N)] [[key]]: message`."""

  def __init__(self, path, message: str, *, line: int | None = None, key: str | None = None,
               frame: int | None = None):
    self.path = None if path is None else os.fspath(path)
    self.line = line
    self.key = key
    self.frame = frame
    # One line, whatever the message quotes (a value printed as YAML, a line of a file).
    message = " ".join(part.strip() for part in str(message).strip().splitlines())
    self.reason = message
    where = _where(path, line=line, key=key, frame=frame)
    super().__init__(f"{where}: {message}" if where else message)


class PoseFileError(LocatedError):
  """A malformed pose file (KITTI, TUM or route CSV)."""


class RouteError(LocatedError):
  """A malformed, incomplete or inconsistent route folder."""


class DataDirError(RouteError):
  """A TFDS data_dir that is missing, incomplete, corrupt or built from another route."""


class ImageError(LocatedError):
  """An image that cannot be decoded or has the wrong size or channel count."""


class ConfigError(LocatedError):
  """An unknown config field, a wrong type or an invalid value."""


class CheckpointError(LocatedError):
  """A checkpoint that cannot be restored into the requested model."""


class FusionInputError(LocatedError):
  """Malformed odometry, node or detection inputs to the topometric fusion."""


class ArgumentError(ValueError):
  """A bad argument of a library function (a data pipeline, an augmentation): `arg` names it.

  Not a `JtopoError`: the library does not know where the value came from. The config layer
  (`jtopo.train.checks.config_errors`) turns it into a `ConfigError` naming the config key.
  """

  def __init__(self, arg: str, message: str):
    super().__init__(message)
    self.arg = arg
    self.reason = message


@contextlib.contextmanager
def config_errors(**keys: str):
  """Turns an `ArgumentError` raised inside into a `ConfigError` naming the config key of the
  argument: its own name, or `keys[name]` where the config calls it otherwise."""
  try:
    yield
  except ArgumentError as e:
    raise ConfigError(None, e.reason, key=keys.get(e.arg, e.arg)) from None


class NumericalError(JtopoError):
  """A NaN or inf where a finite number is required (loss, gradients, poses)."""
