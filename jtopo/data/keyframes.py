"""Key-frame selection and the topological map (paper Section 3.2).

The paper builds LocNet's classes from the mapping run: frames are clustered by image-to-image
correlation so that visually similar, nearby frames form one place; clusters are kept within a
distance threshold `d_th`, and the key-frames (one per place) are at least 1 m apart. The result
is a "hash table" node id -> SE(2) pose, and every frame of either run is labelled with its place:
the nearest node.

How it is done here (one streaming pass over the mapping run, so memory stays bounded by the
descriptor size, not the route length):
  1. Each frame becomes a descriptor: grayscale, area-downsampled to `descriptor_hw`,
     zero-mean and unit-norm, so the dot product of two descriptors is their normalised
     cross-correlation (NCC) in [-1, 1].
  2. Frames are visited in order. A frame joins the open cluster while its NCC with the cluster's
     mean descriptor is at least `min_corr` and it lies within `d_th_m` of the cluster's first
     frame; otherwise the cluster closes and the frame opens the next one.
  3. The key-frame of a closed cluster is its visual medoid: the member most correlated with the
     cluster's mean descriptor.
  4. Key-frames are accepted greedily in route order, dropping any candidate closer than
     `min_spacing_m` to an accepted one (the FLOC setting is 1 m), so every pair of nodes is at
     least `min_spacing_m` apart, also where the route passes a place twice.
  5. Every frame of every run gets the label of its nearest node (translation distance).

>>> import numpy as np
>>> tm = TopologicalMap(node_poses=np.array([[0.0, 0, 0], [2.0, 0, 0]]),
...                     node_frames=np.array([0, 20]), labels={}, fingerprint="", params={})
>>> tm.nearest_node(np.array([[0.4, 0.1, 0.0], [1.6, 0.0, 0.0]]))[0].tolist()
[0, 1]
"""

from __future__ import annotations

import dataclasses
import hashlib
import inspect
import json
import os
import pathlib

import cv2
import numpy as np
from scipy import spatial

from jtopo import atomic
from jtopo.data import route as route_lib
from jtopo.errors import ArgumentError, RouteError

TOPOMAP_JSON = "topomap.json"
TOPOMAP_VERSION = 1


def route_fingerprint(route: route_lib.Route) -> str:
  """A digest of what a route's derived data depends on: names, poses, frame files.

  It hashes `route.json`'s identity fields, every traversal's `poses.csv` and the sizes of its
  frame files (a stat per frame: re-rendered frames of another size change it, without
  reading 100,000 images).
  """
  h = hashlib.sha256()
  h.update(json.dumps({"name": route.name, "source": route.source,
                       "traversals": list(route.traversals)}, sort_keys=True).encode())
  for name, trav in route.traversals.items():
    h.update(name.encode())
    h.update((trav.root / route_lib.POSES_CSV).read_bytes())
    sizes = np.fromiter((os.stat(trav.rgb_path(i)).st_size for i in range(len(trav))),
                        np.int64, count=len(trav))
    h.update(sizes.tobytes())
    h.update(b"depth" if trav.has_depth else b"nodepth")
  return h.hexdigest()


def frame_descriptor(rgb: np.ndarray, descriptor_hw: tuple[int, int] = (12, 16)) -> np.ndarray:
  """`uint8 [H, W, 3]` RGB -> `float32 [h * w]` zero-mean, unit-norm grayscale descriptor.

  The dot product of two descriptors is the normalised cross-correlation of the downsampled
  images. A constant image (no texture) maps to the zero vector: it correlates with nothing.
  """
  gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
  h, w = descriptor_hw
  small = cv2.resize(gray, (w, h), interpolation=cv2.INTER_AREA).astype(np.float32).ravel()
  small -= small.mean()
  norm = float(np.linalg.norm(small))
  return small / norm if norm > 1e-6 else np.zeros_like(small)


@dataclasses.dataclass
class TopologicalMap:
  """The paper's topological map of a route.

  Attributes:
    node_poses: `float64 [K, 3]` SE(2) pose `(x_m, y_m, yaw_rad)` of node k (its key-frame's
      pose); node ids are `0 .. K-1` in route order.
    node_frames: `int64 [K]` index (into the mapping run) of each node's key-frame.
    labels: run name -> `int32 [N]` node id of every frame of that run (its nearest node).
    fingerprint: `route_fingerprint` of the route the map was made from.
    params: the selection parameters (`d_th_m`, `min_spacing_m`, `min_corr`, ...).
  """
  node_poses: np.ndarray
  node_frames: np.ndarray
  labels: dict[str, np.ndarray]
  fingerprint: str
  params: dict

  @property
  def num_nodes(self) -> int:
    return len(self.node_poses)

  def hash_table(self) -> dict[int, tuple[float, float, float]]:
    """node id -> `(x_m, y_m, yaw_rad)`: the paper's lookup from a LocNet class to a pose."""
    return {k: tuple(float(v) for v in p) for k, p in enumerate(self.node_poses)}

  def nearest_node(self, poses: np.ndarray, chunk: int = 65536):
    """Nearest node by translation for poses `[N, 3]` -> (`int32 [N]` ids, `float64 [N]` m)."""
    poses = np.asarray(poses, np.float64)
    tree = spatial.cKDTree(self.node_poses[:, :2])
    ids = np.empty(len(poses), np.int32)
    dist = np.empty(len(poses), np.float64)
    for s in range(0, len(poses), chunk):  # chunks bound the query's temporaries
      d, i = tree.query(poses[s:s + chunk, :2])
      ids[s:s + chunk], dist[s:s + chunk] = i, d
    return ids, dist

  def best_in_place(self, distances: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distances `[N, F]` of N frames to the F mapping frames (lower is better) -> the
    smallest over each node's place `[N, K]` and the mapping frame it is to `int64 [N, K]`.

    A node's place is its key-frame and the mapping frames labelled with it (LocNet's class).

    >>> tm = TopologicalMap(node_poses=np.zeros((2, 3)), node_frames=np.array([0, 2]),
    ...                     labels={"map_run": np.array([0, 0, 1, 1])}, fingerprint="",
    ...                     params={})
    >>> d, f = tm.best_in_place(np.array([[5.0, 1.0, 3.0, 4.0]]))
    >>> d.tolist(), f.tolist()
    ([[1.0, 3.0]], [[1, 2]])
    """
    d = np.asarray(distances)
    place = np.asarray(self.labels["map_run"])[None, :] == np.arange(self.num_nodes)[:, None]
    place[np.arange(self.num_nodes), self.node_frames] = True  # the key-frame, always
    best = np.stack([np.flatnonzero(cols)[d[:, cols].argmin(1)] for cols in place], 1)
    return d[np.arange(len(d))[:, None], best], best

  def to_json(self) -> dict:
    return {
        "format_version": TOPOMAP_VERSION,
        "fingerprint": self.fingerprint,
        "params": self.params,
        "nodes": [{"id": k, "frame_index": int(f), "pose": [float(v) for v in p]}
                  for k, (f, p) in enumerate(zip(self.node_frames, self.node_poses))],
        "labels": {run: np.asarray(lab).astype(int).tolist() for run, lab in self.labels.items()},
    }

  def save(self, route_dir) -> pathlib.Path:
    """Writes `<route_dir>/topomap.json` atomically (a crash never leaves half a map)."""
    path = pathlib.Path(route_dir) / TOPOMAP_JSON
    atomic.write_text(path, json.dumps(self.to_json()) + "\n")
    return path

  @staticmethod
  def load(route: route_lib.Route | str | os.PathLike,
           fingerprint: str | None = None) -> "TopologicalMap":
    """Reads `<route>/topomap.json` and checks it was made from this very route.

    Args:
      route: a `Route` (its fingerprint is computed) or a route folder.
      fingerprint: the route's fingerprint, if already known (skips the recomputation).

    Raises:
      RouteError: the file is missing or malformed, or it belongs to another route (or to an
        earlier version of this one).
    """
    if not isinstance(route, route_lib.Route):
      route = route_lib.Route.open(route)
    path = route.root / TOPOMAP_JSON
    if not path.exists():
      raise RouteError(path, "no topological map: run select_keyframes(...).save(route) first")
    try:
      obj = json.loads(path.read_text())
      version = obj["format_version"]
      nodes = obj["nodes"]
      node_poses = np.array([n["pose"] for n in nodes], np.float64).reshape(-1, 3)
      node_frames = np.array([n["frame_index"] for n in nodes], np.int64)
      labels = {run: np.asarray(v, np.int32) for run, v in obj["labels"].items()}
      stored_fp, params = obj["fingerprint"], obj["params"]
    except json.JSONDecodeError as e:
      raise RouteError(path, f"invalid JSON: {e.msg}", line=e.lineno) from None
    except (KeyError, TypeError, ValueError) as e:
      raise RouteError(path, f"malformed topological map ({type(e).__name__}: {e})") from None
    if version > TOPOMAP_VERSION:
      raise RouteError(path, f"format_version {version} is newer than this jtopo reads",
                       key="format_version")
    fp = fingerprint if fingerprint is not None else route_fingerprint(route)
    if stored_fp != fp:
      raise RouteError(path, "was made from another route (or before the route changed): its "
                       "fingerprint does not match this route's; select key-frames again",
                       key="fingerprint")
    for run, trav in route.traversals.items():
      if run not in labels or len(labels[run]) != len(trav):
        raise RouteError(path, f"labels of run {run!r} do not match its {len(trav)} frames",
                         key="labels")
      if len(labels[run]) and (labels[run].min() < 0 or labels[run].max() >= len(node_poses)):
        raise RouteError(path, f"labels of run {run!r} name nodes outside 0..{len(nodes) - 1}",
                         key="labels")
    return TopologicalMap(node_poses=node_poses, node_frames=node_frames, labels=labels,
                          fingerprint=stored_fp, params=params)


SELECTION_DEFAULTS = {"d_th_m": 1.5, "min_spacing_m": 1.0, "min_corr": 0.7,
                      "descriptor_hw": (12, 16)}
"""The defaults of `select_keyframes`' selection arguments (the configs' `keyframe_kwargs`)."""


def check_selection_args(**kwargs) -> None:
  """Raises `ArgumentError` naming the first of `select_keyframes`' arguments out of range.

  >>> check_selection_args(min_spacing_m=-1.0)
  Traceback (most recent call last):
  jtopo.errors.ArgumentError: must be a finite number >= 0 (metres), got -1.0
  """
  for name, v in kwargs.items():
    if name not in SELECTION_DEFAULTS:
      raise ArgumentError(name, f"is not a key-frame selection argument; known: "
                          f"{', '.join(SELECTION_DEFAULTS)}")
    if name == "descriptor_hw":
      if not (isinstance(v, (tuple, list)) and len(v) == 2 and all(
          isinstance(x, (int, np.integer)) and not isinstance(x, bool) and 1 <= x <= 1024
          for x in v)):
        raise ArgumentError(name, f"must be (height, width) in pixels, each in [1, 1024], "
                            f"got {v!r}")
      continue
    if isinstance(v, bool) or not isinstance(v, (int, float, np.number)) or not np.isfinite(v):
      raise ArgumentError(name, f"must be a finite number, got {v!r}")
    if name == "d_th_m" and not v > 0:
      raise ArgumentError(name, f"must be a positive number (metres), got {v!r}")
    if name == "min_spacing_m" and not v >= 0:
      raise ArgumentError(name, f"must be a finite number >= 0 (metres), got {v!r}")
    if name == "min_corr" and not -1 <= v <= 1:
      raise ArgumentError(name, f"must be in [-1, 1], got {v!r}")


def select_keyframes(route: route_lib.Route, *, d_th_m: float = 1.5, min_spacing_m: float = 1.0,
                     min_corr: float = 0.7, descriptor_hw: tuple[int, int] = (12, 16),
                     map_run: str = "map_run") -> TopologicalMap:
  """Selects key-frames on the mapping run and labels every frame of every run.

  Args:
    route: the route.
    d_th_m: a cluster holds frames within this distance of its first frame (paper's d_th).
    min_spacing_m: minimum distance between any two key-frames (1 m in the paper).
    min_corr: minimum NCC of a frame with its cluster's mean descriptor.
    descriptor_hw: `(h, w)` of the downsampled grayscale descriptor.
    map_run: the traversal that defines the places.

  Returns:
    A `TopologicalMap` with nodes sorted in route order and labels for every run.

  >>> import tempfile, numpy as np
  >>> from jtopo.data.route import Route, RouteWriter
  >>> root = tempfile.mkdtemp()
  >>> with RouteWriter(root, name="line") as w:
  ...   with w.traversal("map_run") as t:
  ...     for i in range(30):
  ...       t.add(np.full((8, 8, 3), i * 8, np.uint8), (0.25 * i, 0.0, 0.0), timestamp_s=i)
  >>> tm = select_keyframes(Route.open(root))
  >>> bool(np.all(np.diff(tm.node_poses[:, 0]) >= 1.0)), tm.labels["map_run"].shape
  (True, (30,))
  """
  check_selection_args(d_th_m=d_th_m, min_spacing_m=min_spacing_m, min_corr=min_corr,
                       descriptor_hw=descriptor_hw)
  trav = route[map_run]
  poses = trav.poses

  # Steps 2-3: one pass; only the open cluster's descriptors are held.
  candidates: list[int] = []
  members: list[np.ndarray] = []
  member_idx: list[int] = []
  mean = None

  def close_cluster():
    m = np.stack(members)
    centre = m.mean(axis=0)
    candidates.append(member_idx[int(np.argmax(m @ centre))])

  for i in range(len(trav)):
    desc = frame_descriptor(trav.load_rgb(i), descriptor_hw)
    if members:
      unit_mean = mean / max(float(np.linalg.norm(mean)), 1e-6)
      near = np.hypot(*(poses[i, :2] - poses[member_idx[0], :2])) <= d_th_m
      if not (near and float(desc @ unit_mean) >= min_corr):
        close_cluster()
        members, member_idx, mean = [], [], None
    members.append(desc)
    member_idx.append(i)
    mean = desc.copy() if mean is None else mean + desc
  close_cluster()

  # Step 4: greedy spacing. A grid of cell min_spacing_m makes each check O(1) neighbours.
  kept: list[int] = []
  grid: dict[tuple[int, int], list[int]] = {}
  cell = max(min_spacing_m, 1e-9)
  for c in candidates:
    xy = poses[c, :2]
    gx, gy = int(np.floor(xy[0] / cell)), int(np.floor(xy[1] / cell))
    ok = True
    for dx in (-1, 0, 1):
      for dy in (-1, 0, 1):
        for k in grid.get((gx + dx, gy + dy), ()):
          if np.hypot(*(poses[k, :2] - xy)) < min_spacing_m:
            ok = False
    if ok:
      kept.append(c)
      grid.setdefault((gx, gy), []).append(c)

  node_frames = np.asarray(kept, np.int64)
  tm = TopologicalMap(node_poses=poses[node_frames].copy(), node_frames=node_frames, labels={},
                      fingerprint=route_fingerprint(route),
                      params={"d_th_m": d_th_m, "min_spacing_m": min_spacing_m,
                              "min_corr": min_corr, "descriptor_hw": list(descriptor_hw),
                              "map_run": map_run, "num_clusters": len(candidates)})
  # Step 5.
  for run, t in route.traversals.items():
    tm.labels[run] = tm.nearest_node(t.poses)[0]
  return tm


def load_or_select(route: route_lib.Route, **kwargs) -> TopologicalMap:
  """Loads `<route>/topomap.json` if it matches the route and the selection's parameters
  (`kwargs` of `select_keyframes`, its defaults for the others), else selects anew.

  A map made with other parameters, or from another version of the route, is replaced.
  """
  fp = route_fingerprint(route)
  path = route.root / TOPOMAP_JSON
  wanted = {name: p.default for name, p in inspect.signature(select_keyframes).parameters.items()
            if p.default is not inspect.Parameter.empty}
  wanted.update(kwargs)
  if path.exists():
    try:
      tm = TopologicalMap.load(route, fingerprint=fp)
      if all(_same(tm.params.get(k), v) for k, v in wanted.items()):
        return tm
    except RouteError:
      pass  # stale or damaged: selected again and overwritten below
  tm = select_keyframes(route, **kwargs)
  tm.save(route.root)
  return tm


def _same(a, b) -> bool:
  if isinstance(b, tuple):
    b = list(b)
  return a == b
