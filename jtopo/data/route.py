"""The route folder: the one on-disk format every renderer and converter writes.

```
<route>/
  route.json            name, source, metres_per_unit, intrinsics, traversals, complete
  <traversal>/          e.g. map_run/, query_run/, train_run_1/
    rgb/000000.png ...  frames in order (8-bit RGB, stored as PNG)
    depth/000000.png    optional (16-bit, millimetres)
    poses.csv           frame,timestamp_s,x_m,y_m,yaw_rad
```

`RouteWriter` writes `route.json` with `"complete": false` first and flips it to `true` only
after every traversal is closed, so an interrupted rendering is never read as a finished route:
`Route.open` refuses it.

>>> import tempfile, numpy as np
>>> root = tempfile.mkdtemp()
>>> with RouteWriter(root, name="demo", source="synthetic") as w:
...   with w.traversal("map_run") as t:
...     for i in range(3):
...       t.add(np.zeros((8, 8, 3), np.uint8), (i * 1.0, 0.0, 0.0), timestamp_s=i * 0.1)
>>> route = Route.open(root)
>>> len(route["map_run"]), route["map_run"].image_size
(3, (8, 8))
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import pathlib
import shutil
import tempfile
from typing import Any, Iterator

import cv2
import numpy as np

from jtopo import atomic
from jtopo import poses as poses_lib
from jtopo.errors import ImageError, PoseFileError, RouteError

FORMAT_VERSION = 1
ROUTE_JSON = "route.json"
POSES_CSV = "poses.csv"
# Extra training traversals are named `train_run_1`, `train_run_2`, ... (`Route.train_run_names`).
TRAIN_RUN_PREFIX = "train_run_"


def frame_name(frame: int) -> str:
  return f"{int(frame):06d}.png"


def read_8bit(path, *, from_16bit: bool = False) -> np.ndarray:
  """An image file as OpenCV decodes it (grey `[H, W]` or BGR(A) `[H, W, C]`), `uint8`.

  With `from_16bit`, 16-bit images keep their top 8 bits (some datasets store 16-bit colour);
  otherwise anything but 8 bits is an `ImageError`, as are a missing or undecodable file.
  """
  path = os.fspath(path)
  if not os.path.exists(path):
    raise ImageError(path, "missing frame: file not found")
  img = cv2.imread(path, cv2.IMREAD_UNCHANGED)
  if img is None:
    raise ImageError(path, "cannot decode the image (corrupt or truncated file?)")
  if from_16bit and img.dtype == np.uint16:
    img = (img >> 8).astype(np.uint8)
  if img.dtype != np.uint8:
    raise ImageError(path, f"expected an 8-bit image, got {img.dtype}")
  return img


def read_rgb(path, expected_hw: tuple[int, int] | None = None) -> np.ndarray:
  """Decodes an 8-bit image file to RGB `uint8 [H, W, 3]`, with clear errors."""
  path = os.fspath(path)
  img = read_8bit(path)
  if img.ndim == 2:
    img = cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
  elif img.shape[2] == 3:
    img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
  elif img.shape[2] == 4:
    img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
  else:
    raise ImageError(path, f"expected 1, 3 or 4 channels, got {img.shape[2]}")
  if expected_hw is not None and img.shape[:2] != tuple(expected_hw):
    raise ImageError(path, f"frame is {img.shape[1]}x{img.shape[0]} (WxH), expected "
                     f"{expected_hw[1]}x{expected_hw[0]} like the rest of the route")
  return img


def read_depth_m(path, expected_hw: tuple[int, int] | None = None) -> np.ndarray:
  """Decodes a 16-bit millimetre depth PNG to metres, `float32 [H, W]` (0 = no depth)."""
  path = os.fspath(path)
  if not os.path.exists(path):
    raise ImageError(path, "missing depth frame: file not found")
  d = cv2.imread(path, cv2.IMREAD_UNCHANGED)
  if d is None:
    raise ImageError(path, "cannot decode the depth image (corrupt or truncated file?)")
  if d.ndim != 2 or d.dtype != np.uint16:
    raise ImageError(path, f"expected a 1-channel 16-bit depth PNG, got {d.dtype} "
                     f"{d.shape}")
  if expected_hw is not None and d.shape != tuple(expected_hw):
    raise ImageError(path, f"depth is {d.shape[1]}x{d.shape[0]}, expected "
                     f"{expected_hw[1]}x{expected_hw[0]}")
  return d.astype(np.float32) / 1000.0


def _write_png(path: pathlib.Path, img: np.ndarray):
  if not cv2.imwrite(os.fspath(path), img):
    raise ImageError(path, "cannot write the image (disk full or not writable?)")


# The camera-to-SE(2) conventions a route can declare (`Route.camera_se2`).
CAMERA_SE2 = ("kitti", "flu")

@dataclasses.dataclass
class Traversal:
  """One run along a route (`map_run`, `query_run`, ...).

  Attributes:
    root: the traversal folder.
    name: its name.
    trajectory: frames, timestamps and SE(2) poses from `poses.csv`.
    has_depth: whether `depth/` holds a depth frame for every frame.
    image_size: `(width, height)` of the frames (read from the first frame).
  """
  root: pathlib.Path
  name: str
  trajectory: poses_lib.RouteTrajectory
  has_depth: bool
  image_size: tuple[int, int]

  def __len__(self) -> int:
    return len(self.trajectory)

  @property
  def poses(self) -> np.ndarray:
    """`[N, 3]` float64 SE(2) poses (x_m, y_m, yaw_rad)."""
    return self.trajectory.poses

  @property
  def frames(self) -> np.ndarray:
    return self.trajectory.frames

  def rgb_path(self, i: int) -> pathlib.Path:
    """The image file of the i-th frame (index into the run, not the frame id)."""
    return self.root / "rgb" / frame_name(self.frames[i])

  def depth_path(self, i: int) -> pathlib.Path:
    return self.root / "depth" / frame_name(self.frames[i])

  def load_rgb(self, i: int) -> np.ndarray:
    """`uint8 [H, W, 3]` RGB of the i-th frame; a frame of another size is an ImageError."""
    w, h = self.image_size
    return read_rgb(self.rgb_path(i), (h, w))

  def load_depth_m(self, i: int) -> np.ndarray:
    """`float32 [H, W]` depth in metres of the i-th frame."""
    if not self.has_depth:
      raise RouteError(self.root, "this traversal has no depth/ folder")
    w, h = self.image_size
    return read_depth_m(self.depth_path(i), (h, w))

  def iter_rgb(self) -> Iterator[np.ndarray]:
    for i in range(len(self)):
      yield self.load_rgb(i)

  def validate_images(self):
    """Decodes every frame (and depth frame): raises on the first missing/corrupt/odd one."""
    for i in range(len(self)):
      self.load_rgb(i)
      if self.has_depth:
        self.load_depth_m(i)


def _load_traversal(route_root: pathlib.Path, name: str, min_frames: int = 1) -> Traversal:
  root = route_root / name
  if not root.is_dir():
    raise RouteError(route_root / ROUTE_JSON, f"lists traversal {name!r} but {root} is missing",
                     key="traversals")
  csv = root / POSES_CSV
  if not csv.exists():
    raise RouteError(csv, "missing poses file")
  traj = poses_lib.read_route_csv(csv)
  if len(traj) < min_frames:
    raise RouteError(csv, f"has {len(traj)} frame(s) (frame {int(traj.frames[0])}); at least "
                     f"{min_frames} needed (consecutive-frame pairs need 2)")
  rgb = root / "rgb"
  if not rgb.is_dir():
    raise RouteError(rgb, "missing frame folder")
  on_disk = sorted(p.name for p in rgb.iterdir() if p.suffix == ".png")
  expected = [frame_name(f) for f in traj.frames]
  if on_disk != expected:
    missing = sorted(set(expected) - set(on_disk))
    extra = sorted(set(on_disk) - set(expected))
    parts = []
    if missing:
      parts.append(f"{len(missing)} frame(s) listed in {POSES_CSV} are missing (first: "
                   f"{missing[0]})")
    if extra:
      parts.append(f"{len(extra)} frame(s) have no row in {POSES_CSV} (first: {extra[0]})")
    raise RouteError(rgb, "; ".join(parts) + f": {len(traj)} poses, {len(on_disk)} frames")
  depth_dir = root / "depth"
  has_depth = depth_dir.is_dir()
  if has_depth:
    on_disk_d = sorted(p.name for p in depth_dir.iterdir() if p.suffix == ".png")
    if on_disk_d != expected:
      raise RouteError(depth_dir, f"has {len(on_disk_d)} depth frames for {len(expected)} "
                       "frames: every frame needs one")
  first = read_rgb(rgb / expected[0])
  h, w = first.shape[:2]
  return Traversal(root=root, name=name, trajectory=traj, has_depth=has_depth,
                   image_size=(w, h))


@dataclasses.dataclass
class Route:
  """A route folder: its metadata and traversals.

  Attributes:
    root: the folder.
    name, source: as in `route.json` (`source` e.g. "vizdoom:freedoom2/MAP01", "kitti:06").
    metres_per_unit: the scale used to convert the source's units to metres.
    intrinsics: `{"fx", "fy", "cx", "cy", "width", "height"}` or None when unknown.
    traversals: name -> `Traversal`, in the order of `route.json`.
    meta: the whole `route.json` (extra fields of renderers and converters).
  """
  root: pathlib.Path
  name: str
  source: str
  metres_per_unit: float
  intrinsics: dict | None
  traversals: dict[str, Traversal]
  meta: dict

  def __getitem__(self, name: str) -> Traversal:
    if name not in self.traversals:
      raise RouteError(self.root / ROUTE_JSON, f"no traversal {name!r}; this route has "
                       f"{list(self.traversals)}", key="traversals")
    return self.traversals[name]

  @property
  def camera_se2(self) -> str:
    """How a camera motion maps to the route's SE(2) poses: `"kitti"` or `"flu"`.

    `"kitti"`: x = the camera's forward (z) axis, y = its right (x) axis, the projection the
    KITTI converter uses for the ground truth. `"flu"`: x forward, y left, yaw counter-
    clockwise (a right-handed z-up world, as ViZDoom's). `route.json` may state it as
    `camera_se2`; without it ViZDoom routes are `"flu"` and all others `"kitti"`.
    """
    value = self.meta.get("camera_se2")
    if value is None:
      return "flu" if self.source.startswith("vizdoom") else "kitti"
    if value not in CAMERA_SE2:
      raise RouteError(self.root / ROUTE_JSON, f"unknown camera_se2 {value!r}; known: "
                       f"{', '.join(CAMERA_SE2)}", key="camera_se2")
    return value

  @property
  def map_run(self) -> Traversal:
    return self["map_run"]

  @property
  def query_run(self) -> Traversal:
    return self["query_run"]

  @property
  def train_run_names(self) -> list[str]:
    """The extra training traversals `train_run_1..N` by index (`map_run` is not one).

    Key-frames and place classes come from `map_run` alone; these runs only add examples.
    """
    index = {name: int(name[len(TRAIN_RUN_PREFIX):]) for name in self.traversals
             if name.startswith(TRAIN_RUN_PREFIX) and name[len(TRAIN_RUN_PREFIX):].isdigit()}
    return sorted(index, key=index.get)

  @staticmethod
  def open(path, *, validate_images: bool = False, min_frames: int = 1) -> "Route":
    """Opens and checks a route folder.

    Checks `route.json` (present, complete, known version), each traversal's `poses.csv`
    against its frames (one frame a row, no missing or extra frame, depth for every frame),
    and decodes the first frame of each. With `validate_images=True` every frame is decoded.
    `min_frames` refuses shorter traversals (2 for anything built on consecutive pairs).

    Raises:
      RouteError, PoseFileError, ImageError: naming the file (and line or frame).
    """
    root = pathlib.Path(path).absolute()
    meta = read_route_json(root)
    traversals = {}
    for name in meta["traversals"]:
      t = _load_traversal(root, name, min_frames)
      if validate_images:
        t.validate_images()
      traversals[name] = t
    return Route(root=root, name=meta["name"], source=meta.get("source", ""),
                 metres_per_unit=float(meta.get("metres_per_unit", 1.0)),
                 intrinsics=meta.get("intrinsics"), traversals=traversals, meta=meta)


def _number(v) -> bool:
  return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _check_fields(path: pathlib.Path, meta: dict) -> None:
  """The optional fields of `route.json`: of the right type where present (`RouteError`)."""
  if not all(isinstance(t, str) and t for t in meta["traversals"]):
    raise RouteError(path, f"expected a list of traversal names, got {meta['traversals']!r}"[:200],
                     key="traversals")
  version = meta.get("format_version", FORMAT_VERSION)
  if isinstance(version, bool) or not isinstance(version, int):
    raise RouteError(path, f"expected an integer, got {version!r}"[:200], key="format_version")
  if "source" in meta and not isinstance(meta["source"], str):
    raise RouteError(path, f"expected a string, got {meta['source']!r}"[:200], key="source")
  mpu = meta.get("metres_per_unit", 1.0)
  if not (_number(mpu) and mpu > 0):
    raise RouteError(path, f"expected a positive number, got {mpu!r}"[:200],
                     key="metres_per_unit")
  check_intrinsics(meta.get("intrinsics"), path)


def read_route_json(root) -> dict:
  """Reads and checks `<root>/route.json`."""
  root = pathlib.Path(root)
  path = root / ROUTE_JSON
  if not root.is_dir():
    raise RouteError(root, "route folder not found")
  if not path.exists():
    raise RouteError(path, "missing: not a route folder (or rendering never started)")
  try:
    meta = json.loads(path.read_text(encoding="utf-8"))
  except json.JSONDecodeError as e:
    raise RouteError(path, f"invalid JSON: {e.msg}", line=e.lineno) from None
  except UnicodeDecodeError as e:
    raise RouteError(path, f"not UTF-8 text ({e.reason} at byte {e.start})") from None
  except OSError as e:
    raise RouteError(path, f"cannot read the file: {e.strerror or e}") from None
  if not isinstance(meta, dict):
    raise RouteError(path, "expected a JSON object")
  for key, typ in (("name", str), ("traversals", list), ("complete", bool)):
    if key not in meta:
      raise RouteError(path, "missing required field", key=key)
    if not isinstance(meta[key], typ):
      raise RouteError(path, f"expected {typ.__name__}, got {type(meta[key]).__name__}", key=key)
  _check_fields(path, meta)
  version = meta.get("format_version", FORMAT_VERSION)
  if version > FORMAT_VERSION:
    raise RouteError(path, f"format_version {version} is newer than this jtopo reads "
                     f"({FORMAT_VERSION}); upgrade jtopo", key="format_version")
  if not meta["complete"]:
    raise RouteError(path, "route is incomplete (writing was interrupted); render or convert "
                     "it again", key="complete")
  if not meta["traversals"]:
    raise RouteError(path, "route has no traversals", key="traversals")
  return meta


def check_intrinsics(k, path=None) -> None:
  """Refuses pinhole intrinsics that no camera has: `fx`, `fy` finite and positive, `cx`, `cy`
  finite, `width`, `height` (where given) positive integers. None (unknown) is accepted.

  Raises:
    RouteError naming `path` and the field (`intrinsics.fx`, ...).
  """
  if k is None:
    return
  if not isinstance(k, dict):
    raise RouteError(path, f"expected an object with fx, fy, cx, cy (or null), got "
                     f"{type(k).__name__} {k!r:.40}", key="intrinsics")
  for name in ("fx", "fy", "cx", "cy", "width", "height"):
    if name not in k:
      if name in ("width", "height"):
        continue
      raise RouteError(path, "missing field (the intrinsics need fx, fy, cx, cy)",
                       key=f"intrinsics.{name}")
    v = k[name]
    ok = isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v)
    if name in ("fx", "fy"):
      ok = ok and v > 0
      want = "a finite focal length in pixels > 0"
    elif name in ("cx", "cy"):
      want = "a finite principal point coordinate in pixels"
    else:
      ok = ok and float(v).is_integer() and v > 0
      want = "a positive integer number of pixels"
    if not ok:
      raise RouteError(path, f"expected {want}, got {v!r}", key=f"intrinsics.{name}")


def _write_json_atomic(path: pathlib.Path, obj: Any):
  atomic.write_text(path, json.dumps(obj, indent=2, sort_keys=True) + "\n")


class TraversalWriter:
  """Appends frames to one traversal; `close()` (or leaving the `with`) writes `poses.csv`."""

  def __init__(self, root: pathlib.Path, name: str, depth: bool):
    self.root = root
    self.name = name
    self.depth = depth
    (root / "rgb").mkdir(parents=True, exist_ok=False)
    if depth:
      (root / "depth").mkdir()
    self._frames: list[int] = []
    self._stamps: list[float] = []
    self._poses: list[tuple[float, float, float]] = []
    self._hw: tuple[int, int] | None = None
    self.closed = False

  def __len__(self):
    return len(self._frames)

  def add(self, rgb: np.ndarray, pose_m_rad, timestamp_s: float, depth_m: np.ndarray | None = None,
          frame: int | None = None):
    """Writes one frame.

    Args:
      rgb: `uint8 [H, W, 3]` RGB (or `[H, W]` gray).
      pose_m_rad: `(x_m, y_m, yaw_rad)` in the world frame.
      timestamp_s: strictly increasing.
      depth_m: `float [H, W]` depth in metres (required iff the traversal has depth).
      frame: the frame id; defaults to the next index.
    """
    frame = len(self._frames) if frame is None else int(frame)
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim not in (2, 3):
      raise ValueError(f"frame {frame}: expected uint8 [H, W, 3] RGB, got {rgb.dtype} "
                       f"{rgb.shape}")
    if self._hw is None:
      self._hw = rgb.shape[:2]
    elif rgb.shape[:2] != self._hw:
      raise ImageError(self.root / "rgb" / frame_name(frame),
                       f"frame is {rgb.shape[1]}x{rgb.shape[0]}, the traversal's frames are "
                       f"{self._hw[1]}x{self._hw[0]}")
    pose = tuple(float(v) for v in pose_m_rad)
    if len(pose) != 3 or not np.all(np.isfinite(pose)):
      raise PoseFileError(self.root / POSES_CSV, f"non-finite or malformed pose {pose_m_rad}",
                          frame=frame)
    # What `Route.open` refuses is never written: a finished route always opens.
    stamp = float(timestamp_s)
    if not np.isfinite(stamp):
      raise PoseFileError(self.root / POSES_CSV, f"non-finite timestamp {timestamp_s}",
                          frame=frame)
    if self._frames and frame <= self._frames[-1]:
      raise PoseFileError(self.root / POSES_CSV, f"frame id {frame} after {self._frames[-1]} "
                          "(must be strictly increasing)", frame=frame)
    if self._stamps and stamp <= self._stamps[-1]:
      raise PoseFileError(self.root / POSES_CSV, f"timestamp {stamp!r} after "
                          f"{self._stamps[-1]!r} (must be strictly increasing)", frame=frame)
    if (self.depth) != (depth_m is not None):
      raise ValueError(f"frame {frame}: depth must be given iff the traversal has depth")
    img = rgb if rgb.ndim == 2 else cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    _write_png(self.root / "rgb" / frame_name(frame), img)
    if depth_m is not None:
      mm = np.clip(np.round(np.asarray(depth_m, np.float64) * 1000.0), 0, 65535).astype(np.uint16)
      _write_png(self.root / "depth" / frame_name(frame), mm)
    self._frames.append(frame)
    self._stamps.append(stamp)
    self._poses.append(pose)

  def close(self):
    if self.closed:
      return
    if not self._frames:
      raise RouteError(self.root, "a traversal needs at least one frame")
    poses_lib.write_route_csv(self.root / POSES_CSV, poses_lib.RouteTrajectory(
        np.asarray(self._frames, np.int64), np.asarray(self._stamps, np.float64),
        np.asarray(self._poses, np.float64)))
    self.closed = True

  def __enter__(self):
    return self

  def __exit__(self, exc_type, *_):
    if exc_type is None:
      self.close()


def check_out_dir(root, overwrite: bool) -> bool:
  """Checks that a route folder can be written at `root`; True if it replaces a route.

  Raises:
    RouteError: `root` is a file or lies under one, cannot be created, is a folder that is not
      a route, or is a route and `overwrite` is false.
  """
  root = pathlib.Path(root).absolute()
  if root.exists() and not root.is_dir():
    raise RouteError(root, "is a file, not a route folder")
  parent = next(p for p in root.parents if p.exists())
  if not parent.is_dir():
    raise RouteError(root, f"cannot create the route folder: {parent} is a file")
  if not os.access(parent if not root.exists() else root, os.W_OK | os.X_OK):
    raise RouteError(root, "cannot create the route folder: permission denied")
  if not root.exists() or not any(root.iterdir()):
    return False
  if not overwrite:
    raise RouteError(root, "exists and is not empty (pass overwrite=True to replace it)")
  if not (root / ROUTE_JSON).exists():
    raise RouteError(root, "refusing to overwrite a folder that is not a route folder")
  if not os.access(root.parent, os.W_OK | os.X_OK):
    raise RouteError(root, f"cannot replace the route: {root.parent} is not writable")
  return True


def _swap_in(new: pathlib.Path, root: pathlib.Path):
  """Replaces the route folder `root` by the complete route folder `new` (a sibling)."""
  old = pathlib.Path(tempfile.mkdtemp(prefix=f".{root.name}.old-", dir=root.parent))
  try:
    os.rename(root, old / "route")
    try:
      os.rename(new, root)
    except BaseException:
      os.rename(old / "route", root)
      raise
  finally:
    shutil.rmtree(old, ignore_errors=True)


class RouteWriter:
  """Writes a route folder; the route counts as complete only after `finish()`.

  A new route is written in place, marked incomplete until `finish()`. A route that
  `overwrite` replaces is written into a hidden sibling folder and swapped in by `finish()`:
  until then, and when writing fails (`abort()`, or an exception leaving the `with`), the old
  route stays as it was.

  Args:
    root: the route folder to create.
    name, source, metres_per_unit, intrinsics: as in `Route`.
    overwrite: replace an existing route folder (else an existing route folder is an error).
    meta: extra fields for `route.json` (renderer settings, conditions, seeds).
  """

  def __init__(self, root, *, name: str, source: str = "", metres_per_unit: float = 1.0,
               intrinsics: dict | None = None, overwrite: bool = False,
               meta: dict | None = None):
    self.target = pathlib.Path(root).absolute()
    check_intrinsics(intrinsics, self.target / ROUTE_JSON)
    self.replacing = check_out_dir(self.target, overwrite)
    if self.replacing:
      # Same file system as the target, so the swap is two renames.
      self.root = pathlib.Path(tempfile.mkdtemp(prefix=f".{self.target.name}.new-",
                                                dir=self.target.parent))
    else:
      self.root = self.target
      try:
        self.root.mkdir(parents=True, exist_ok=True)
      except OSError as e:
        raise RouteError(self.root, f"cannot create the route folder: {e.strerror}") from None
    self.meta = dict(meta or {})
    self.meta.update(name=name, source=source, metres_per_unit=float(metres_per_unit),
                     intrinsics=intrinsics, traversals=[], complete=False,
                     format_version=FORMAT_VERSION)
    _write_json_atomic(self.root / ROUTE_JSON, self.meta)
    self._open: list[TraversalWriter] = []

  def traversal(self, name: str, depth: bool = False) -> TraversalWriter:
    if name in self.meta["traversals"]:
      raise ValueError(f"traversal {name!r} was already written")
    w = TraversalWriter(self.root / name, name, depth)
    self.meta["traversals"].append(name)
    self._open.append(w)
    return w

  def finish(self):
    """Closes the traversals, marks the route complete and, when replacing, swaps it in."""
    for w in self._open:
      w.close()
    self.meta["complete"] = True
    _write_json_atomic(self.root / ROUTE_JSON, self.meta)
    if self.replacing:
      _swap_in(self.root, self.target)
      self.root, self.replacing = self.target, False

  def abort(self):
    """Gives up: a route being replaced is left as it was (the new one is removed); a new
    route stays marked incomplete, so `Route.open` refuses it."""
    if self.replacing:
      shutil.rmtree(self.root, ignore_errors=True)
      self.root, self.replacing = self.target, False

  def __enter__(self):
    return self

  def __exit__(self, exc_type, *_):
    if exc_type is None:
      self.finish()
    else:
      self.abort()
