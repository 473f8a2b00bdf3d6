"""The persistent XLA compilation cache and a faster-compiling XLA setting, both on by default
in experiments and tests.

Compiling a DenseNet train step on a 2-core CPU takes tens of seconds; with the cache a second
run of the same step loads the executable from disk instead. `fast_compile_flags` lowers XLA's
backend (LLVM) optimisation level: VONet quick's cold compile went from 10.4-12.1 s to
8.6-8.9 s with no measurable change in its step time (README, Speed).
"""

from __future__ import annotations

import os

DEFAULT_DIR = os.path.join(os.path.expanduser("~"), ".cache", "jtopo", "jax")


def enable_compilation_cache(path: str | None = None) -> str:
  """Turns on JAX's persistent compilation cache and returns its directory.

  The directory is `path`, else `$JTOPO_JAX_CACHE`, else `~/.cache/jtopo/jax`. Every
  compilation is cached (no minimum compile time), so small test graphs benefit too.
  Setting `JTOPO_JAX_CACHE=off` disables it (to measure cold compiles). Also applies
  `fast_compile_flags()` (so call it before the first computation).
  """
  fast_compile_flags()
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


FAST_COMPILE_FLAGS = ("--xla_backend_optimization_level=1",)


def fast_compile_flags() -> str:
  """Adds `FAST_COMPILE_FLAGS` to `$XLA_FLAGS` (unless it sets those flags itself) and returns
  the new value; `JTOPO_XLA_DEFAULTS=off` leaves `$XLA_FLAGS` alone.

  XLA reads `$XLA_FLAGS` once, when JAX first starts its backend: call this before the first
  computation (the experiments and the tests do). Afterwards it changes nothing and says so.
  """
  current = os.environ.get("XLA_FLAGS", "")
  if os.environ.get("JTOPO_XLA_DEFAULTS", "") == "off":
    return current
  add = [f for f in FAST_COMPILE_FLAGS if f.split("=")[0] not in current]
  if not add:
    return current
  from jax._src import xla_bridge

  if xla_bridge.backends_are_initialized():
    import warnings

    warnings.warn(f"JAX's backend is already running, so {' '.join(add)} has no effect; "
                  "call jtopo.fast_compile_flags() before the first computation", stacklevel=2)
    return current
  os.environ["XLA_FLAGS"] = " ".join([current, *add]).strip()
  return os.environ["XLA_FLAGS"]
