"""Cambridge Landmarks -> route folders: `map_run` from the train split, `query_run` from test."""

from __future__ import annotations

import os
import pathlib

import numpy as np

from jtopo import geometry
from jtopo import poses as poses_lib
from jtopo.data import route as route_lib
from jtopo.data.convert.common import open_text, camera_to_body, level_world, natural_key, write_traversal
from jtopo.errors import PoseFileError

CAMBRIDGE_FIELDS = ("image", "X", "Y", "Z", "W", "P", "Q", "R")


def read_cambridge_split(path) -> tuple[list[str], np.ndarray]:
  """Reads `dataset_train.txt` / `dataset_test.txt` of a Cambridge Landmarks scene.

  Three header lines, then `seqN/frameNNNNN.png X Y Z W P Q R`: the camera centre in the
  world and the orientation quaternion (w first) of the world-to-camera rotation (the
  VisualSFM/NVM convention the dataset was made with: x_cam = R (X - C)).

  Returns:
    `(image names [N], camera-to-world poses [N, 4, 4])` (optical camera axes).
  """
  path = os.fspath(path)
  if not os.path.exists(path):
    raise PoseFileError(path, "file not found")
  names, poses = [], []
  with open_text(path) as f:
    lines = f.read().splitlines()
  for lineno, raw in enumerate(lines, start=1):
    if lineno <= 3 or not raw.strip():
      continue  # "Visual Landmark Dataset V1", the column names, a blank line
    parts = raw.split()
    if len(parts) != 8:
      raise PoseFileError(path, f"expected 'image X Y Z W P Q R', got {len(parts)} fields",
                          line=lineno)
    v = np.asarray(poses_lib.parse_floats(path, lineno, parts[1:], CAMBRIDGE_FIELDS[1:],
                                          first_column=2))
    qn = np.linalg.norm(v[3:])
    if abs(qn - 1.0) > 0.01:
      raise PoseFileError(path, f"quaternion has norm {qn:.4f}, expected 1", line=lineno)
    R_cw = geometry.quat_to_rotation(v[3:], "wxyz")
    T = np.eye(4)
    T[:3, :3] = R_cw.T
    T[:3, 3] = v[:3]
    names.append(parts[0])
    poses.append(T)
  if not names:
    raise PoseFileError(path, "contains no poses")
  return names, np.stack(poses)


def convert_cambridge(scene, out, *, size=None, level: bool = True, fps: float = 2.0,
                      overwrite: bool = False) -> route_lib.Route:
  """Converts a Cambridge Landmarks scene: `map_run` from train, `query_run` from test.

  The structure-from-motion world has no known up axis, so by default (`level=True`) it is
  rotated to make the mean camera up axis +z before dropping z. Frames keep the file order
  (sequence, then frame number); timestamps are `index / fps` (the dataset has none).
  """
  scene = pathlib.Path(scene)
  size = None if size is None else tuple(int(v) for v in size)
  splits = []
  for split, name in (("train", "map_run"), ("test", "query_run")):
    names, T = read_cambridge_split(scene / f"dataset_{split}.txt")
    order = sorted(range(len(names)), key=lambda i: natural_key(names[i]))
    splits.append((name, [names[i] for i in order], camera_to_body(T[order])))
  rot = np.eye(3)
  if level:
    # One rotation for both splits (levelled together), so the runs share the world frame.
    allT = np.concatenate([s[2] for s in splits])
    _, rot = level_world(allT)
  with route_lib.RouteWriter(out, name=f"cambridge-{scene.name}",
                             source=f"cambridge:{scene.name}", metres_per_unit=1.0,
                             intrinsics=None, overwrite=overwrite,
                             meta={"converter": {"dataset": "cambridge_landmarks",
                                                 "scene": os.fspath(scene),
                                                 "levelling_rotation": rot.tolist()}}) as w:
    for name, names, T in splits:
      T = T.copy()
      T[:, :3, :3] = rot @ T[:, :3, :3]
      T[:, :3, 3] = T[:, :3, 3] @ rot.T
      se2 = geometry.se3_to_se2(T, "z_up")
      write_traversal(w, name, [scene / n for n in names], se2, np.arange(len(names)) / fps,
                       size=size)
  return route_lib.Route.open(out)
