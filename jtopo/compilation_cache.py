"""The persistent XLA compilation cache, on by default in experiments and tests.

Compiling a DenseNet train step on a 2-core CPU takes tens of seconds; with the cache a second
run of the same step loads the executable from disk instead.
"""

from __future__ import annotations

import os

DEFAULT_DIR = os.path.join(os.path.expanduser("~"), ".cache", "jtopo", "jax")


def enable_compilation_cache(path: str | None = None) -> str:
  """Turns on JAX's persistent compilation cache and returns its directory.

  The directory is `path`, else `$JTOPO_JAX_CACHE`, else `~/.cache/jtopo/jax`. Every
  compilation is cached (no minimum compile time), so small test graphs benefit too.
  Setting `JTOPO_JAX_CACHE=off` disables it (to measure cold compiles).
  """
  import jax

  path = path or os.environ.get("JTOPO_JAX_CACHE", DEFAULT_DIR)
  if path == "off":
    jax.config.update("jax_enable_compilation_cache", False)
    return ""
  os.makedirs(path, exist_ok=True)
  jax.config.update("jax_enable_compilation_cache", True)
  jax.config.update("jax_compilation_cache_dir", path)
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
  jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
  return path
