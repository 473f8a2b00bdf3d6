"""jtopo: topometric visual localization with deep learning, in JAX.

Reproduces "Topometric Localization with Deep Learning" (Oliveira, Radwan, Burgard, Brox, 2017):
VONet (Siamese DenseNet visual odometry), LocNet (DenseNet place classification) and the
topometric fusion of the two. See README.md and docs/design.md for the map of the package.

`jtopo.inference` (trained networks as pure functions) and `jtopo.topometric` (the fusion) are
imported on first use, so `import jtopo` stays light.
"""

import importlib

from jtopo import errors, geometry, metrics, poses
from jtopo.compilation_cache import enable_compilation_cache
from jtopo.errors import JtopoError

__version__ = "0.1.0"

_LAZY_MODULES = ("inference", "topometric")

__all__ = ["errors", "geometry", "metrics", "poses", "enable_compilation_cache", "JtopoError",
           *_LAZY_MODULES]


def __getattr__(name: str):
  if name in _LAZY_MODULES:
    return importlib.import_module(f"jtopo.{name}")
  raise AttributeError(f"module 'jtopo' has no attribute {name!r}")


def __dir__():
  return sorted(set(globals()) | set(_LAZY_MODULES))
