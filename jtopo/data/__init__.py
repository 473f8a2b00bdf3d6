"""Routes on disk and the data that feeds training.

* `route`: the route folder (`Route`, `RouteWriter`), the one format everything converts to;
* `convert`: KITTI, TUM RGB-D, Cambridge Landmarks and FLOC-like layouts -> route folders;
* `keyframes`: key-frame selection and the topological map (paper Section 3.2);
* `tfds_builders`: TFDS (ArrayRecord) datasets of VO pairs and places over a route;
* `pipeline`: the Grain loaders that feed training and evaluation.

The converters and datasets are imported on first use (TFDS is a slow import). Routes are
rendered by `jtopo.sim`.
"""

import importlib

from jtopo.data.route import Route, RouteWriter, Traversal, read_depth_m, read_rgb

_LAZY = {
    "convert_kitti": "jtopo.data.convert", "convert_tum": "jtopo.data.convert",
    "convert_cambridge": "jtopo.data.convert", "convert_floc": "jtopo.data.convert",
    "TopologicalMap": "jtopo.data.keyframes", "select_keyframes": "jtopo.data.keyframes",
    "build_datasets": "jtopo.data.tfds_builders", "open_datasets": "jtopo.data.tfds_builders",
    "vo_dataset": "jtopo.data.pipeline", "place_dataset": "jtopo.data.pipeline",
    "vo_eval_dataset": "jtopo.data.pipeline", "place_eval_dataset": "jtopo.data.pipeline",
    "make_iterator": "jtopo.data.pipeline",
}

__all__ = ["Route", "RouteWriter", "Traversal", "read_depth_m", "read_rgb", *_LAZY]


def __getattr__(name):
  if name in _LAZY:
    return getattr(importlib.import_module(_LAZY[name]), name)
  raise AttributeError(f"module 'jtopo.data' has no attribute {name!r}")
