"""TUM RGB-D -> route folders: `rgb.txt`, `depth.txt`, `groundtruth.txt`; a traversal a sequence."""

from __future__ import annotations

import math
import os
import pathlib
from typing import Sequence

import numpy as np

from jtopo import geometry
from jtopo import poses as poses_lib
from jtopo.data import route as route_lib
from jtopo.data.convert.common import (open_text, camera_to_body, level_world, read_image, scaled_intrinsics,
                                       write_traversal)
from jtopo.errors import PoseFileError, RouteError

TUM_DEPTH_PER_M = 5000.0  # TUM RGB-D depth PNGs: 16-bit, 5000 units per metre
TUM_MAX_DIFF_S = 0.02  # association tolerance (as TUM's associate.py)

# Published intrinsics of the TUM RGB-D cameras (fx, fy, cx, cy) at 640x480.
TUM_INTRINSICS = {
    "freiburg1": (517.3, 516.5, 318.6, 255.3),
    "freiburg2": (520.9, 521.0, 325.1, 249.7),
    "freiburg3": (535.4, 539.2, 320.1, 247.6),
}


def _read_tum_list(path) -> tuple[np.ndarray, list[str]]:
  """`rgb.txt` / `depth.txt`: `timestamp filename` lines, `#` comments."""
  stamps, names = [], []
  path = os.fspath(path)
  if not os.path.exists(path):
    raise PoseFileError(path, "file not found")
  with open_text(path) as f:
    for lineno, raw in enumerate(f, start=1):
      text = raw.strip()
      if not text or text.startswith("#"):
        continue
      parts = text.split()
      if len(parts) != 2:
        raise PoseFileError(path, f"expected 'timestamp filename', got {len(parts)} fields",
                            line=lineno)
      try:
        t = float(parts[0])
      except ValueError:
        raise PoseFileError(path, f"{parts[0]!r} is not a timestamp", line=lineno) from None
      if not math.isfinite(t):
        raise PoseFileError(path, f"timestamp {parts[0]} is not finite", line=lineno)
      stamps.append(t)
      names.append(parts[1])
  if not stamps:
    raise PoseFileError(path, "lists no frames")
  return np.asarray(stamps), names


def associate(a: np.ndarray, b: np.ndarray, max_diff_s: float) -> np.ndarray:
  """For each stamp of `a [N]`, the index of the nearest stamp of sorted `b [M]` within
  `max_diff_s`, or -1 (TUM's associate.py, one-to-one: a `b` stamp is used at most once)."""
  order = np.argsort(b)
  bs = b[order]
  j = np.clip(np.searchsorted(bs, a), 1, len(bs) - 1) if len(bs) > 1 else np.zeros(len(a), int)
  cand = np.stack([j - 1, j], -1) if len(bs) > 1 else j[:, None]
  d = np.abs(bs[cand] - a[:, None])
  best = cand[np.arange(len(a)), np.argmin(d, axis=1)]
  dist = np.min(d, axis=1)
  out = np.where(dist <= max_diff_s, order[best], -1)
  # One-to-one: where two stamps of `a` pick the same `b`, only the closer keeps it.
  taken = {}
  for i in np.argsort(dist):
    k = int(out[i])
    if k < 0:
      continue
    if k in taken:
      out[i] = -1
    else:
      taken[k] = i
  return out


def convert_tum(sequences: Sequence, out, *, names: Sequence[str] | None = None,
                depth: bool = True, max_diff_s: float = TUM_MAX_DIFF_S, size=None,
                level: bool = False, overwrite: bool = False) -> route_lib.Route:
  """Converts TUM RGB-D sequence folders to a route folder, one traversal a folder.

  Each RGB frame is associated with the nearest ground-truth pose and (with `depth`) depth
  frame within `max_diff_s`; RGB frames without both are skipped (counted in route.json).

  Args:
    sequences: folders holding `rgb.txt`, `depth.txt`, `groundtruth.txt`, `rgb/`, `depth/`.
    out: the route folder.
    names: traversal names (default `map_run`, `query_run`, then the folder names).
    depth: convert the depth frames (5000 units/m -> route millimetres).
    max_diff_s: association tolerance in seconds.
    size: `(width, height)` to resize to, None to keep.
    level: rotate the world so the mean camera up axis is +z (TUM's world is already z-up).
  """
  sequences = [pathlib.Path(s) for s in sequences]
  if not sequences:
    raise ValueError("give at least one TUM sequence folder")
  default = ["map_run", "query_run"] + [s.name for s in sequences[2:]]
  names = list(names) if names is not None else default[:len(sequences)]
  size = None if size is None else tuple(int(v) for v in size)
  runs, info, intr = [], {}, None
  for seq, name in zip(sequences, names):
    rgb_t, rgb_n = _read_tum_list(seq / "rgb.txt")
    gt_t, gt_T = poses_lib.read_tum(seq / "groundtruth.txt")
    gi = associate(rgb_t, gt_t, max_diff_s)
    keep = gi >= 0
    di = None
    if depth:
      d_t, d_n = _read_tum_list(seq / "depth.txt")
      di = associate(rgb_t, d_t, max_diff_s)
      keep &= di >= 0
    sel = np.nonzero(keep)[0]
    if len(sel) == 0:
      raise RouteError(seq, f"no RGB frame has a ground-truth pose{' and depth' if depth else ''}"
                       f" within {max_diff_s} s")
    T = camera_to_body(gt_T[gi[sel]])
    if level:
      T, _ = level_world(T)
    se2 = geometry.se3_to_se2(T, "z_up")
    imgs = [seq / rgb_n[i] for i in sel]
    depths = [seq / d_n[di[i]] for i in sel] if depth else None
    runs.append((name, imgs, se2, rgb_t[sel], depths))
    info[name] = {"sequence": os.fspath(seq), "frames": int(len(sel)),
                  "skipped_unassociated": int(len(rgb_t) - len(sel))}
    if intr is None:
      first = read_image(imgs[0])
      key = next((k for k in TUM_INTRINSICS if k in seq.name), None)
      if key is not None:
        # The published values are for the sensor's 640x480 frames: scale to what is written.
        intr = scaled_intrinsics(*TUM_INTRINSICS[key], 640, 480,
                                  size or (first.shape[1], first.shape[0]))
  with route_lib.RouteWriter(out, name=f"tum-{sequences[0].name}",
                             source=f"tum:{sequences[0].name}", metres_per_unit=1.0,
                             intrinsics=intr, overwrite=overwrite,
                             meta={"converter": {"dataset": "tum_rgbd", "runs": info,
                                                 "max_diff_s": max_diff_s}}) as w:
    for name, imgs, se2, stamps, depths in runs:
      write_traversal(w, name, imgs, se2, stamps, size=size, depths=depths,
                       depth_scale=TUM_DEPTH_PER_M)
  return route_lib.Route.open(out)
