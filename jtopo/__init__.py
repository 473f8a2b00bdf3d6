"""jtopo: topometric visual localization with deep learning, in JAX.

Reproduces "Topometric Localization with Deep Learning" (Oliveira, Radwan, Burgard, Brox, 2017):
VONet (Siamese DenseNet visual odometry), LocNet (DenseNet place classification) and the
topometric fusion of the two. See README.md for the map of the package.
"""

from jtopo import errors, geometry, metrics, poses
from jtopo.compilation_cache import enable_compilation_cache
from jtopo.errors import JtopoError

__version__ = "0.1.0"

__all__ = ["errors", "geometry", "metrics", "poses", "enable_compilation_cache", "JtopoError"]
