"""Topometric fusion of visual odometry and place recognition (Section 3.3 of the paper).

C = F + B + lambda * S + O over a sliding window: F and B pull matched poses to their nodes
(robustly), S is a LOESS smoothness residual of the correction, O (ours) keeps the VO's shape.
See `tracking` for the odometry's tracking failures, `placefilter` for the discrete filter over
the map's nodes that decides the matches, `cost` for the terms, `solver` for the jitted
sliding-window optimisation with the online odometry calibration, `relocalize` for the
window's re-localization, `paper` for the paper's literal procedure, `streaming` for the
per-frame localizer.

>>> import numpy as np
>>> from jtopo import topometric
>>> inc = np.tile([1.0, 0.0, 0.0], (19, 1))
>>> nodes = np.array([[10.0, 0.5, 0.0]])
>>> r = topometric.fuse_offline(inc, nodes, detections=([10], [0], [0.9]))
>>> r.poses.shape
(20, 3)
"""

from jtopo.topometric import (cost, inputs, loess, matching, paper, placefilter, relocalize,
                              solver, streaming, tracking)
from jtopo.topometric.cost import FusionParams, Window, cost_terms, topometric_cost
from jtopo.topometric.inputs import (Detections, Nodes, read_detections_csv, read_nodes_csv,
                                     write_detections_csv, write_nodes_csv)
from jtopo.topometric.loess import loess_smooth, smoother_matrix
from jtopo.topometric.matching import Matches, matches_from_detections, matches_from_probs
from jtopo.topometric.placefilter import (PlaceGraph, build_graph, filter_places,
                                          observations_from_detections, observations_from_probs)
from jtopo.topometric.solver import (FusionResult, fuse_batch, fuse_matches, fuse_offline,
                                     fuse_places, prepare_inputs)
from jtopo.topometric.streaming import StreamingLocalizer

__all__ = [
    "cost", "inputs", "loess", "matching", "paper", "placefilter", "relocalize", "solver",
    "streaming", "tracking",
    "FusionParams", "Window", "cost_terms", "topometric_cost",
    "Detections", "Nodes", "read_detections_csv", "read_nodes_csv", "write_detections_csv",
    "write_nodes_csv",
    "loess_smooth", "smoother_matrix",
    "Matches", "matches_from_detections", "matches_from_probs",
    "PlaceGraph", "build_graph", "filter_places", "observations_from_detections",
    "observations_from_probs",
    "FusionResult", "fuse_batch", "fuse_matches", "fuse_offline", "fuse_places", "prepare_inputs",
    "StreamingLocalizer",
]
