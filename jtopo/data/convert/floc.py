"""FLOC-like runs -> route folders: `<run>/nodes.csv` (image, time, position, rotation), images."""

from __future__ import annotations

import os
import pathlib
from typing import Sequence

import numpy as np

from jtopo import geometry
from jtopo import poses as poses_lib
from jtopo.data import route as route_lib
from jtopo.data.convert.common import open_text, write_traversal
from jtopo.errors import PoseFileError

FLOC_HEADER = ("image", "timestamp_s", "x", "y", "z", "qw", "qx", "qy", "qz")


def read_floc_nodes(path) -> tuple[list[str], np.ndarray, np.ndarray]:
  """Reads a FLOC-like `nodes.csv`: `image,timestamp_s,x,y,z,qw,qx,qy,qz` (header required).

  One row a node: the image file (relative to the run folder), its time, the 3-D position (m)
  and the orientation quaternion (w first) of the robot body (x forward, z up) in the world.

  Returns:
    `(images [N], timestamps_s [N], body-to-world poses [N, 4, 4])`.
  """
  path = os.fspath(path)
  if not os.path.exists(path):
    raise PoseFileError(path, "file not found")
  names, stamps, poses, linenos = [], [], [], []
  header = None
  with open_text(path) as f:
    for lineno, raw in enumerate(f, start=1):
      text = raw.strip()
      if not text or text.startswith("#"):
        continue
      parts = [p.strip() for p in text.split(",")]
      if header is None:
        if tuple(parts) != FLOC_HEADER:
          raise PoseFileError(path, f"expected the header {','.join(FLOC_HEADER)!r}",
                              line=lineno)
        header = parts
        continue
      if len(parts) != len(FLOC_HEADER):
        raise PoseFileError(path, f"expected {len(FLOC_HEADER)} columns, got {len(parts)}",
                            line=lineno)
      v = np.asarray(poses_lib.parse_floats(path, lineno, parts[1:], FLOC_HEADER[1:],
                                            first_column=2))
      T = np.eye(4)
      T[:3, :3] = geometry.quat_to_rotation(v[4:], "wxyz")
      T[:3, 3] = v[1:4]
      names.append(parts[0])
      stamps.append(v[0])
      poses.append(T)
      linenos.append(lineno)
  if not names:
    raise PoseFileError(path, "contains no nodes")
  poses_lib.check_increasing(path, linenos, stamps, "timestamp_s")
  return names, np.asarray(stamps), np.stack(poses)


def convert_floc(root, out, *, runs: Sequence[str] = ("map_run", "query_run"), size=None,
                 overwrite: bool = False) -> route_lib.Route:
  """Converts a FLOC-like layout: `<root>/<run>/nodes.csv` plus its images, one run a folder.

  SE(2) as the paper does: drop z, keep yaw (the body's heading about the world z axis).
  """
  root = pathlib.Path(root)
  size = None if size is None else tuple(int(v) for v in size)
  data = []
  for run in runs:
    names, stamps, T = read_floc_nodes(root / run / "nodes.csv")
    data.append((run, [root / run / n for n in names], geometry.se3_to_se2(T, "z_up"), stamps))
  with route_lib.RouteWriter(out, name=f"floc-{root.name}", source=f"floc:{root.name}",
                             metres_per_unit=1.0, overwrite=overwrite,
                             meta={"converter": {"dataset": "floc_like",
                                                 "root": os.fspath(root)}}) as w:
    for run, imgs, se2, stamps in data:
      write_traversal(w, run, imgs, se2, stamps, size=size)
  return route_lib.Route.open(out)
