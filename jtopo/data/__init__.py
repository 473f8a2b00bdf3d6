"""Routes on disk and the data pipelines that feed training (see `jtopo.data.route`)."""

from jtopo.data.route import Route, RouteWriter, Traversal, read_depth_m, read_rgb

__all__ = ["Route", "RouteWriter", "Traversal", "read_depth_m", "read_rgb"]
