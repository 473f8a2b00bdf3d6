"""Inputs of the topometric fusion: validation of arrays and the CSV files of `experiments.fuse`.

Every problem is a `FusionInputError` naming the file and line when the data came from a file
(`det.csv:7: unknown node id 12`), else the argument (`[place_probs] (frame 3): ...`).

Files:
  * odometry: a route CSV `frame,timestamp_s,x_m,y_m,yaw_rad` of absolute VO poses
    (`jtopo.poses.read_route_csv`).
  * nodes: `node,x_m,y_m,yaw_rad`, one row a node of the topological map, integer ids.
  * detections: `frame,node,probability`, zero or more rows a frame; frames without a row have
    no detection. A detection file may add `x_m,y_m,yaw_rad`: the query frame's pose in the
    node's frame, measured by geometric verification against the node's key-frame
    (`jtopo.models.classical.orb_rgbd_relative_poses`), the three fields empty where the
    detection was not verified: a *metric* detection.

>>> import os, tempfile
>>> d = tempfile.mkdtemp()
>>> with open(os.path.join(d, "nodes.csv"), "w") as f:
...   _ = f.write("node,x_m,y_m,yaw_rad\\n7,1.0,2.0,0.0\\n")
>>> read_nodes_csv(os.path.join(d, "nodes.csv")).ids.tolist()
[7]
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from jtopo import atomic, poses
from jtopo.errors import FusionInputError

NODES_HEADER = ("node", "x_m", "y_m", "yaw_rad")
DETECTIONS_HEADER = ("frame", "node", "probability")
RELATIVE_COLUMNS = ("x_m", "y_m", "yaw_rad")
METRIC_DETECTIONS_HEADER = DETECTIONS_HEADER + RELATIVE_COLUMNS


@dataclasses.dataclass(frozen=True)
class Nodes:
  """The topological map: `ids` `[K]` int64 (as in the file) and `poses` `[K, 3]` float64."""
  ids: np.ndarray
  poses: np.ndarray

  def index_of(self) -> dict[int, int]:
    return {int(i): k for k, i in enumerate(self.ids)}


@dataclasses.dataclass(frozen=True)
class Detections:
  """Sparse place-recognition output: one row a (frame, node, probability).

  Attributes:
    frames: `[D]` int64 frame numbers (as in the odometry file, or row indices).
    nodes: `[D]` int64 node ids.
    probabilities: `[D]` float64 in [0, 1].
    lines: `[D]` int64 source line numbers (0 where not from a file).
    path: the file the rows came from, if any.
    relative: `[D, 3]` float64 the query's pose in the node's frame where the detection was
      verified, NaN rows where not; None for a file without these columns.
  """
  frames: np.ndarray
  nodes: np.ndarray
  probabilities: np.ndarray
  lines: np.ndarray | None = None
  path: str | None = None
  relative: np.ndarray | None = None

  def __len__(self):
    return len(self.frames)


def _rows(path, header, *others):
  """Yields (line number, fields) after checking the header (`header` or one of `others`, which
  the fields then follow); blank and `#` lines skipped."""
  try:
    # utf-8-sig: a byte-order mark (as spreadsheet programs write) is not part of the header.
    f = open(path, "r", encoding="utf-8-sig")
  except FileNotFoundError:
    raise FusionInputError(path, "file not found") from None
  except IsADirectoryError:
    raise FusionInputError(path, "is a directory, expected a CSV file") from None
  with f:
    seen = False
    try:
      for lineno, raw in enumerate(f, start=1):
        text = raw.strip()
        if not text or text.startswith("#"):
          continue
        fields = [c.strip() for c in text.split(",")]
        if not seen:
          if tuple(fields) in others:
            header = tuple(fields)
          elif tuple(fields) != header:
            expected = " or ".join(repr(",".join(h)) for h in (header, *others))
            raise FusionInputError(path, f"expected the header {expected}, got "
                                   f"{text[:80]!r}", line=lineno)
          seen = True
          continue
        if len(fields) != len(header):
          raise FusionInputError(path, f"expected {len(header)} columns ({','.join(header)}), "
                                 f"got {len(fields)}", line=lineno)
        yield lineno, fields
    except UnicodeDecodeError as e:
      raise FusionInputError(path, f"not a text file ({e.reason} at byte {e.start})") from None
    if not seen:
      raise FusionInputError(path, f"is empty: expected the header {','.join(header)!r}")


def _int(path, lineno, name, text):
  # The odometry's frame ids are read by the same rule (`poses.parse_int`), so every frame id
  # the odometry file can hold can be named here too.
  try:
    return poses.parse_int(text)
  except ValueError as e:
    raise FusionInputError(path, f"{name}: {text!r} {e}", line=lineno) from None


def _float(path, lineno, name, text):
  try:
    v = float(text)
  except ValueError:
    raise FusionInputError(path, f"{name}: {text!r} is not a number", line=lineno) from None
  if not math.isfinite(v):
    raise FusionInputError(path, f"{name}: {text} is not finite", line=lineno)
  limit = poses.LIMITS.get(name)
  if limit is not None and abs(v) > limit:
    raise FusionInputError(path, f"{name}: {text} is beyond {limit:g} in magnitude",
                           line=lineno)
  return v


def _check_magnitude(a: np.ndarray, name: str, what: str):
  """Positions beyond `poses.MAX_ABS_M` or angles beyond `poses.MAX_ABS_RAD` (columns x, y,
  yaw of `a` `[K, 3]`): the float32 solver would turn them into inf and NaN."""
  limits = np.array([poses.MAX_ABS_M, poses.MAX_ABS_M, poses.MAX_ABS_RAD])
  bad = (np.abs(a) > limits).any(axis=1)
  if bad.any():
    i = int(np.nonzero(bad)[0][0])
    raise FusionInputError(None, f"{what} {i} is {a[i]}, beyond {poses.MAX_ABS_M:g} m or "
                           f"{poses.MAX_ABS_RAD:g} rad in magnitude", key=name)


def read_nodes_csv(path) -> Nodes:
  """Reads `node,x_m,y_m,yaw_rad` (unique integer ids, finite poses, at least one node)."""
  ids, poses, seen = [], [], {}
  for lineno, fields in _rows(path, NODES_HEADER):
    node = _int(path, lineno, "node", fields[0])
    if node in seen:
      raise FusionInputError(path, f"duplicate node id {node} (first on line {seen[node]})",
                             line=lineno)
    seen[node] = lineno
    ids.append(node)
    poses.append([_float(path, lineno, name, t) for name, t in zip(NODES_HEADER[1:], fields[1:])])
  if not ids:
    raise FusionInputError(path, "contains no nodes")
  return Nodes(np.asarray(ids, np.int64), np.asarray(poses, np.float64).reshape(-1, 3))


def read_detections_csv(path) -> Detections:
  """Reads `frame,node,probability[,x_m,y_m,yaw_rad]` (zero or more rows a frame;
  probabilities in [0, 1]; the relative pose all three fields or none)."""
  frames, nodes, probs, lines, rel = [], [], [], [], []
  metric = False
  for lineno, fields in _rows(path, DETECTIONS_HEADER, METRIC_DETECTIONS_HEADER):
    frame = _int(path, lineno, "frame", fields[0])
    node = _int(path, lineno, "node", fields[1])
    p = _float(path, lineno, "probability", fields[2])
    if not 0.0 <= p <= 1.0:
      raise FusionInputError(path, f"probability {p} is outside [0, 1]", line=lineno)
    if len(fields) > 3:
      metric = True
      given = [bool(t) for t in fields[3:]]
      if any(given) and not all(given):
        raise FusionInputError(path, "x_m,y_m,yaw_rad: give all three or none", line=lineno)
      rel.append([_float(path, lineno, name, t) for name, t in zip(RELATIVE_COLUMNS,
                                                                  fields[3:])]
                 if all(given) else [math.nan] * 3)
    frames.append(frame)
    nodes.append(node)
    probs.append(p)
    lines.append(lineno)
  return Detections(np.asarray(frames, np.int64), np.asarray(nodes, np.int64),
                    np.asarray(probs, np.float64), np.asarray(lines, np.int64), str(path),
                    np.asarray(rel, np.float64).reshape(-1, 3) if metric else None)


def write_nodes_csv(path, node_poses) -> None:
  """Writes `node,x_m,y_m,yaw_rad` with ids 0..K-1 for `node_poses` `[K, 3]`, the file
  `read_nodes_csv` reads back. Atomic."""
  lines = [",".join(NODES_HEADER)]
  lines += [f"{k},{x:.6f},{y:.6f},{yaw:.9f}"
            for k, (x, y, yaw) in enumerate(np.asarray(node_poses, np.float64))]
  atomic.write_text(path, "\n".join(lines) + "\n")


def write_detections_csv(path, frames, nodes, probabilities, relative=None) -> None:
  """Writes a detection file that `read_detections_csv` reads back: one row a detection,
  `frames[i], nodes[i], probabilities[i]` (flat arrays of equal length), and with `relative`
  `[D, 3]` the metric form (a NaN row: not verified, its fields empty). Atomic."""
  frames, nodes = np.asarray(frames).reshape(-1), np.asarray(nodes).reshape(-1)
  probabilities = np.asarray(probabilities, np.float64).reshape(-1)
  header = DETECTIONS_HEADER if relative is None else METRIC_DETECTIONS_HEADER
  lines = [",".join(header)]
  rel = None if relative is None else np.asarray(relative, np.float64).reshape(-1, 3)
  for i, (f, n, p) in enumerate(zip(frames, nodes, probabilities)):
    row = f"{int(f)},{int(n)},{float(p):.6g}"
    if rel is not None:
      row += "," + (",".join(f"{v:.6f}" for v in rel[i]) if np.isfinite(rel[i]).all() else ",,")
    lines.append(row)
  atomic.write_text(path, "\n".join(lines) + "\n")


def _where(det: Detections, i: int) -> dict:
  line = int(det.lines[i]) if det.lines is not None and det.lines[i] > 0 else None
  return {"line": line} if line is not None else {"key": f"detections[{i}]"}


def _frames_text(frame_numbers: np.ndarray, frame: int) -> str:
  """The odometry's frames for a message about `frame`, which is not one of them."""
  n, first, last = len(frame_numbers), int(frame_numbers[0]), int(frame_numbers[-1])
  if last - first + 1 == n:
    return f"frames {first}..{last}"
  k = int(np.searchsorted(frame_numbers, frame))
  near = [int(frame_numbers[j]) for j in (k - 1, k) if 0 <= j < n]
  return (f"{n} frames from {first} to {last}, not every frame; the nearest are "
          + " and ".join(map(str, near)))


def resolve_detections(det: Detections, frame_numbers, nodes: Nodes):
  """Maps detections' frame numbers and node ids to row indices, checking both exist.

  Args:
    det: the detections.
    frame_numbers: `[N]` the odometry's frame numbers (strictly increasing).
    nodes: the map.

  Returns:
    `(frame_index [D], node_index [D], probabilities [D])`, and `relative [D, 3]` after them
    for metric detections (`det.relative` not None).
  """
  frame_numbers = np.asarray(frame_numbers, np.int64)
  node_index = nodes.index_of()
  fi = np.searchsorted(frame_numbers, det.frames)
  ok = (fi < len(frame_numbers)) & (frame_numbers[np.minimum(fi, len(frame_numbers) - 1)]
                                    == det.frames)
  if not ok.all():
    i = int(np.nonzero(~ok)[0][0])
    raise FusionInputError(det.path, f"frame {int(det.frames[i])} is not in the odometry "
                           f"({_frames_text(frame_numbers, int(det.frames[i]))})",
                           **_where(det, i))
  ni = np.empty(len(det), np.int64)
  for i, n in enumerate(det.nodes.tolist()):
    k = node_index.get(n)
    if k is None:
      raise FusionInputError(det.path, f"unknown node id {n} (not in the nodes file)",
                             **_where(det, i))
    ni[i] = k
  pairs = fi * max(len(nodes.ids), 1) + ni
  uniq, first, counts = np.unique(pairs, return_index=True, return_counts=True)
  if (counts > 1).any():
    dup = uniq[counts > 1][0]
    i = int(np.nonzero(pairs == dup)[0][1])
    raise FusionInputError(det.path, f"frame {int(det.frames[i])} lists node "
                           f"{int(det.nodes[i])} twice", **_where(det, i))
  out = (fi, ni, np.asarray(det.probabilities, np.float64))
  return out if det.relative is None else out + (np.asarray(det.relative, np.float64),)


def check_increments(increments, name: str = "increments") -> np.ndarray:
  """`[N - 1, 3]` finite VO increments as float64, else FusionInputError."""
  a = np.asarray(increments)
  if a.ndim != 2 or a.shape[1] != 3:
    raise FusionInputError(None, f"must have shape [N - 1, 3], got {a.shape}", key=name)
  if not np.issubdtype(a.dtype, np.number) or np.issubdtype(a.dtype, np.complexfloating):
    raise FusionInputError(None, f"must be real numbers, got dtype {a.dtype}", key=name)
  a = a.astype(np.float64)
  bad = ~np.isfinite(a).all(axis=1)
  if bad.any():
    i = int(np.nonzero(bad)[0][0])
    raise FusionInputError(None, f"increment {i} (to frame {i + 1}) is not finite: {a[i]}",
                           key=name)
  _check_magnitude(a, name, "increment")
  return a


def check_poses(poses, name: str, shape_text: str = "[K, 3]") -> np.ndarray:
  """Finite SE(2) poses `[K, 3]` as float64, else FusionInputError."""
  a = np.asarray(poses)
  if a.ndim != 2 or a.shape[1] != 3 or not np.issubdtype(a.dtype, np.number) or \
      np.issubdtype(a.dtype, np.complexfloating):
    raise FusionInputError(None, f"must be real poses of shape {shape_text}, got {a.shape} "
                           f"{a.dtype}", key=name)
  a = a.astype(np.float64)
  bad = ~np.isfinite(a).all(axis=1)
  if bad.any():
    i = int(np.nonzero(bad)[0][0])
    raise FusionInputError(None, f"row {i} is not finite: {a[i]}", key=name)
  _check_magnitude(a, name, "row")
  return a


def check_probabilities(probs, num_frames: int, num_nodes: int, name: str = "place_probs"):
  """Dense place probabilities `[N, K]` in [0, 1] as float64, else FusionInputError."""
  a = np.asarray(probs)
  if a.shape != (num_frames, num_nodes):
    raise FusionInputError(None, f"must have shape [N, K] = ({num_frames}, {num_nodes}), got "
                           f"{a.shape}", key=name)
  if not np.issubdtype(a.dtype, np.number) or np.issubdtype(a.dtype, np.complexfloating):
    raise FusionInputError(None, f"must be real numbers, got dtype {a.dtype}", key=name)
  a = a.astype(np.float64)
  bad = ~(np.isfinite(a) & (a >= 0.0) & (a <= 1.0))
  if bad.any():
    f, k = (int(v) for v in np.argwhere(bad)[0])
    raise FusionInputError(None, f"probability of node {k} is {a[f, k]}, not in [0, 1]",
                           key=name, frame=f)
  return a


def check_relative(relative, num_detections: int) -> np.ndarray:
  """Metric detections' relative poses `[D, 3]` float64: finite rows, or all-NaN rows for the
  detections that were not verified; else FusionInputError."""
  a = np.asarray(relative)
  if a.shape != (num_detections, 3) or not np.issubdtype(a.dtype, np.number) or \
      np.issubdtype(a.dtype, np.complexfloating):
    raise FusionInputError(None, f"must be real poses of shape [D, 3] = ({num_detections}, 3), "
                           f"got {a.shape} {a.dtype}", key="relative")
  a = a.astype(np.float64)
  fin = np.isfinite(a)
  bad = ~(fin.all(axis=1) | np.isnan(a).all(axis=1))
  if bad.any():
    i = int(np.nonzero(bad)[0][0])
    raise FusionInputError(None, f"detection {i}: {a[i]} is neither a finite pose nor NaN "
                           "(not verified)", key="relative")
  _check_magnitude(np.where(np.isnan(a), 0.0, a), "relative", "detection")
  return a


def check_detections(frame_index, node_index, probabilities, num_frames: int, num_nodes: int):
  """Sparse detections given as row indices: `[D]` each, in range, probabilities in [0, 1]."""
  arrays = []
  for name, v in (("frame_index", frame_index), ("node_index", node_index),
                  ("probabilities", probabilities)):
    a = np.asarray(v)
    if a.ndim != 1:
      raise FusionInputError(None, f"must be 1-D [D], got shape {a.shape}", key=name)
    if not np.issubdtype(a.dtype, np.number) or np.issubdtype(a.dtype, np.complexfloating):
      raise FusionInputError(None, f"must be real numbers, got dtype {a.dtype}", key=name)
    arrays.append(a)
  fi, ni, p = arrays
  if not len(fi) == len(ni) == len(p):
    raise FusionInputError(None, f"frame_index, node_index and probabilities differ in length: "
                           f"{len(fi)}, {len(ni)}, {len(p)}", key="detections")
  for name, a, n in (("frame_index", fi, num_frames), ("node_index", ni, num_nodes)):
    with np.errstate(invalid="ignore"):
      whole = np.isfinite(a.astype(np.float64)) & (a == np.round(a))
    if not whole.all():
      i = int(np.nonzero(~whole)[0][0])
      raise FusionInputError(None, f"detection {i}: {a[i]} is not a whole number (a row index "
                             f"in [0, {n}))", key=name)
    bad = (a < 0) | (a >= n)
    if bad.any():
      i = int(np.nonzero(bad)[0][0])
      raise FusionInputError(None, f"detection {i}: {a[i]} is not an index in [0, {n})",
                             key=name)
  p = p.astype(np.float64)
  bad = ~(np.isfinite(p) & (p >= 0.0) & (p <= 1.0))
  if bad.any():
    i = int(np.nonzero(bad)[0][0])
    raise FusionInputError(None, f"detection {i}: probability {p[i]} is not in [0, 1]",
                           key="probabilities")
  return fi.astype(np.int64), ni.astype(np.int64), p
