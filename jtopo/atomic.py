"""Atomic file writes: a temporary file in the target's folder, then a rename.

A reader sees either the old file or the whole new one, never half of it: a crash or a full disk
while writing leaves the target untouched and removes the temporary file.

>>> import os, tempfile
>>> path = os.path.join(tempfile.mkdtemp(), "note.txt")
>>> write_text(path, "hello\\n")
>>> open(path).read()
'hello\\n'
>>> os.listdir(os.path.dirname(path))
['note.txt']
"""

from __future__ import annotations

import os
import secrets


def write_bytes(path, data: bytes, *, mode: int = 0o666) -> None:
  """Writes `data` to `path` atomically.

  As `open(path, "w")` would: a new file gets `mode` masked by the umask (`0o666` gives
  `0o644` under the usual umask 022), a file that exists keeps its permission bits, and a
  symbolic link is written through (its target is replaced, the link stays).
  """
  path = os.path.realpath(os.fspath(path))
  folder, name = os.path.split(path)
  tmp = os.path.join(folder, f".tmp-{os.getpid()}-{secrets.token_hex(4)}-{name}")
  try:
    keep = os.stat(path).st_mode & 0o7777
  except OSError:
    keep = None
  fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
  try:
    with os.fdopen(fd, "wb") as f:
      if keep is not None:
        os.fchmod(f.fileno(), keep)
      f.write(data)
    os.replace(tmp, path)
  except BaseException:
    if os.path.exists(tmp):
      os.unlink(tmp)
    raise


def write_text(path, text: str, *, mode: int = 0o666) -> None:
  """Writes `text` (UTF-8) to `path` atomically; see `write_bytes`."""
  write_bytes(path, text.encode("utf-8"), mode=mode)
