"""Pose files: KITTI 3x4, TUM and the route CSV, read with errors that name the file and line.

* KITTI: one pose a line, the 12 numbers of the row-major 3x4 camera-to-world matrix, or 13
  with a leading timestamp in seconds (the layout of `../shared/data/kitti_gt/`).
* TUM: `timestamp tx ty tz qx qy qz qw`, `#` comments allowed.
* Route CSV (`poses.csv` of a route folder): header `frame,timestamp_s,x_m,y_m,yaw_rad`.

SE(3) poses are returned as float64 `[N, 4, 4]` numpy arrays, SE(2) poses as `[N, 3]`.

>>> import tempfile, os, numpy as np
>>> path = os.path.join(tempfile.mkdtemp(), "poses.csv")
>>> write_route_csv(path, RouteTrajectory(np.arange(2), np.array([0.0, 0.1]),
...                                       np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.1]])))
>>> read_route_csv(path).poses[1].tolist()
[1.0, 0.0, 0.1]
"""

from __future__ import annotations

import dataclasses
import math
from typing import Iterator, Sequence

import numpy as np

from jtopo import atomic, geometry
from jtopo.errors import PoseFileError

ROUTE_CSV_HEADER = ("frame", "timestamp_s", "x_m", "y_m", "yaw_rad")
FORMATS = ("kitti", "tum", "route")

# Max |R Rᵀ - I| accepted in a pose file. KITTI prints 6 significant digits (error ~1e-6);
# a matrix off by more than this is not a rotation.
ROTATION_TOL = 1e-3

# Largest position and angle a pose file may hold: beyond them, float32 arithmetic (the networks,
# the fusion) overflows to inf and NaN. 1e8 m is well past any georeferenced coordinate.
MAX_ABS_M = 1e8
MAX_ABS_RAD = 1e6
LIMITS = {"x_m": MAX_ABS_M, "y_m": MAX_ABS_M, "yaw_rad": MAX_ABS_RAD, "tx": MAX_ABS_M,
          "ty": MAX_ABS_M, "tz": MAX_ABS_M}
"""The bound of each named column, by its name in the file's header or documentation."""


@dataclasses.dataclass(frozen=True)
class RouteTrajectory:
  """A trajectory in the route CSV format.

  Attributes:
    frames: `[N]` int64 frame indices, strictly increasing.
    timestamps_s: `[N]` float64 seconds, strictly increasing.
    poses: `[N, 3]` float64 SE(2) poses `(x_m, y_m, yaw_rad)` in the world frame.
  """
  frames: np.ndarray
  timestamps_s: np.ndarray
  poses: np.ndarray

  def __post_init__(self):
    n = len(self.poses)
    if np.shape(self.poses) != (n, 3) or len(self.frames) != n or len(self.timestamps_s) != n:
      raise ValueError("frames [N], timestamps_s [N] and poses [N, 3] must have one row a frame, "
                       f"got {np.shape(self.frames)}, {np.shape(self.timestamps_s)}, "
                       f"{np.shape(self.poses)}")

  def __len__(self):
    return len(self.poses)


def _lines(path) -> Iterator[tuple[int, list[str]]]:
  """Yields (1-based line number, fields) for each non-blank, non-comment line."""
  for lineno, fields, _ in _lines_text(path):
    yield lineno, fields


def _lines_text(path) -> Iterator[tuple[int, list[str], str]]:
  """`_lines` with each line's text as written (for messages that quote it)."""
  try:
    # utf-8-sig: a byte-order mark (as spreadsheet programs write) is not part of the header.
    with open(path, "r", encoding="utf-8-sig") as f:
      for lineno, raw in enumerate(f, start=1):
        text = raw.strip()
        if not text or text.startswith("#"):
          continue
        yield lineno, text.replace(",", " ").split(), text
  except FileNotFoundError:
    raise PoseFileError(path, "file not found") from None
  except IsADirectoryError:
    raise PoseFileError(path, "is a directory, expected a pose file") from None
  except UnicodeDecodeError as e:
    raise PoseFileError(path, f"not a text file ({e.reason} at byte {e.start})") from None
  except OSError as e:
    raise PoseFileError(path, f"cannot read the file: {e.strerror or e}") from None


# Frame ids and other integers are int64 everywhere; float notation (`12.0`, `1e3`) is exact only
# below 2**53, the integers float64 holds exactly.
INT_LIMIT = 2**63
FLOAT_EXACT_LIMIT = 2**53


def parse_int(text: str) -> int:
  """The int64 that `text` writes, or ValueError whose message says why `text` is not one.

  Integer notation (`12`, `-3`) is read exactly; float notation (`12.0`, `1e3`) only below
  2**53, where a float64 is exact. The message completes a sentence starting with the text:

  >>> parse_int("9007199254740993"), parse_int("1e3")
  (9007199254740993, 1000)
  >>> parse_int("1e300")
  Traceback (most recent call last):
  ValueError: is out of range (integers are int64, below 2^63 in magnitude)
  """
  try:
    value = int(text)
  except ValueError:
    try:
      v = float(text)
    except ValueError:
      raise ValueError("is not an integer") from None
    if not math.isfinite(v) or v != int(v):
      raise ValueError("is not an integer") from None
    value = int(v)
    if FLOAT_EXACT_LIMIT <= abs(value) < INT_LIMIT:
      raise ValueError("is not exact in float notation above 2^53: write it as an integer")
  if abs(value) >= INT_LIMIT:
    raise ValueError("is out of range (integers are int64, below 2^63 in magnitude)")
  return value


def parse_floats(path, lineno: int, fields: Sequence[str], names=None,
                 first_column: int = 1) -> list[float]:
  """The finite floats of one line's `fields`, or `PoseFileError` naming line and column.

  `names` (optional) label the columns in messages; `first_column` is the 1-based column of
  `fields[0]` in the line (for lines whose first fields are not numbers).
  """
  values = []
  for col, text in enumerate(fields):
    name = f" ({names[col]})" if names else ""
    try:
      v = float(text)
    except ValueError:
      raise PoseFileError(path, f"column {col + first_column}{name}: {text!r} is not a number",
                          line=lineno) from None
    if not math.isfinite(v):
      raise PoseFileError(path, f"column {col + first_column}{name}: {text} is not finite",
                          line=lineno)
    limit = LIMITS.get(names[col]) if names else None
    if limit is not None and abs(v) > limit:
      raise PoseFileError(path, f"column {col + first_column}{name}: {text} is beyond "
                          f"{limit:g} in magnitude", line=lineno)
    values.append(v)
  return values


def _check_rotation(path, lineno: int, R: np.ndarray, tol: float):
  with np.errstate(over="ignore", invalid="ignore"):
    err = np.abs(R @ R.T - np.eye(3)).max()
  if not err <= tol:  # NaN too: entries so large that R Rᵀ overflows
    raise PoseFileError(path, f"rotation is not orthonormal (max |R Rᵀ - I| = {err:.3g} > {tol})",
                        line=lineno)
  det = np.linalg.det(R)
  if det < 0:
    raise PoseFileError(path, f"rotation has determinant {det:.3f}, a reflection", line=lineno)


def check_increasing(path, linenos, values, what: str):
  """Raises `PoseFileError` at the line of the first value not above the one before it."""
  values = np.asarray(values)
  bad = np.nonzero(np.diff(values) <= 0)[0]
  if len(bad):
    i = bad[0] + 1
    kind = "duplicate" if values[i] == values[i - 1] else "unsorted"
    # .item(): the message prints plain numbers (`0.99995`), not numpy reprs.
    raise PoseFileError(path, f"{kind} {what}: {values[i].item()!r} after "
                        f"{values[i - 1].item()!r} (must be strictly increasing)",
                        line=linenos[i])


def read_timestamps(path) -> np.ndarray:
  """Reads a timestamps file (KITTI's `times.txt`): one finite number of seconds a line,
  strictly increasing; returns them `[N]` float64."""
  stamps, linenos = [], []
  for lineno, fields in _lines(path):
    if len(fields) != 1:
      raise PoseFileError(path, f"expected 1 column (a timestamp in seconds), got {len(fields)}",
                          line=lineno)
    stamps += parse_floats(path, lineno, fields, ("timestamp",))
    linenos.append(lineno)
  _require_rows(path, len(stamps))
  check_increasing(path, linenos, stamps, "timestamp")
  return np.asarray(stamps, np.float64)


def _require_rows(path, n: int):
  if n == 0:
    raise PoseFileError(path, "contains no poses")


def read_kitti(path, *, rotation_tol: float = ROTATION_TOL):
  """Reads a KITTI pose file.

  Returns:
    `(poses, timestamps_s)`: `[N, 4, 4]` float64 camera-to-world matrices and `[N]` timestamps
    when the file has 13 columns, else `None`.
  """
  rows, linenos, ncols = [], [], None
  for lineno, fields in _lines(path):
    if len(fields) not in (12, 13):
      raise PoseFileError(path, f"expected 12 columns (3x4 pose) or 13 (timestamp + pose), got "
                          f"{len(fields)}", line=lineno)
    if ncols is None:
      ncols = len(fields)
    elif len(fields) != ncols:
      raise PoseFileError(path, f"expected {ncols} columns like the lines before, got "
                          f"{len(fields)}", line=lineno)
    rows.append(parse_floats(path, lineno, fields))
    for col in range(len(fields) - 9, len(fields), 4):  # the translation, t_x t_y t_z
      if abs(rows[-1][col]) > MAX_ABS_M:
        raise PoseFileError(path, f"column {col + 1}: {fields[col]} (a translation) is beyond "
                            f"{MAX_ABS_M:g} in magnitude", line=lineno)
    linenos.append(lineno)
  _require_rows(path, len(rows))
  data = np.asarray(rows, np.float64)
  stamps = None
  if ncols == 13:
    stamps, data = data[:, 0], data[:, 1:]
    check_increasing(path, linenos, stamps, "timestamp")
  poses = np.tile(np.eye(4), (len(data), 1, 1))
  poses[:, :3, :] = data.reshape(-1, 3, 4)
  for lineno, T in zip(linenos, poses):
    _check_rotation(path, lineno, T[:3, :3], rotation_tol)
  return poses, stamps


def write_kitti(path, poses, timestamps_s=None):
  """Writes `[N, 4, 4]` or `[N, 3, 4]` poses as KITTI lines (13 columns with timestamps)."""
  poses = np.asarray(poses, np.float64)
  if poses.ndim != 3 or poses.shape[1:] not in ((3, 4), (4, 4)):
    raise ValueError(f"KITTI poses must have shape [N, 3, 4] or [N, 4, 4], got {poses.shape}")
  flat = poses[:, :3, :].reshape(len(poses), 12)
  lines = []
  for i, row in enumerate(flat):
    vals = ([float(timestamps_s[i])] if timestamps_s is not None else []) + row.tolist()
    lines.append(" ".join(f"{v:.9e}" for v in vals))
  atomic.write_text(path, "\n".join(lines) + "\n")


TUM_COLUMNS = ("timestamp", "tx", "ty", "tz", "qx", "qy", "qz", "qw")


def read_tum(path):
  """Reads a TUM trajectory `timestamp tx ty tz qx qy qz qw`.

  Returns:
    `(timestamps_s [N], poses [N, 4, 4])`.
  """
  stamps, poses, linenos = [], [], []
  for lineno, fields in _lines(path):
    if len(fields) != 8:
      raise PoseFileError(path, f"expected 8 columns (timestamp tx ty tz qx qy qz qw), got "
                          f"{len(fields)}", line=lineno)
    v = parse_floats(path, lineno, fields, TUM_COLUMNS)
    qn = math.sqrt(sum(c * c for c in v[4:]))
    if abs(qn - 1.0) > ROTATION_TOL * 10:
      raise PoseFileError(path, f"quaternion has norm {qn:.4f}, expected 1", line=lineno)
    T = np.eye(4)
    T[:3, :3] = geometry.quat_to_rotation(v[4:], "xyzw")
    T[:3, 3] = v[1:4]
    stamps.append(v[0])
    poses.append(T)
    linenos.append(lineno)
  _require_rows(path, len(poses))
  check_increasing(path, linenos, stamps, "timestamp")
  return np.asarray(stamps), np.stack(poses)


def write_tum(path, timestamps_s, poses):
  """Writes `[N]` timestamps and `[N, 4, 4]` poses as a TUM trajectory."""
  poses = np.asarray(poses, np.float64)
  q = geometry.rotation_to_quat(poses[:, :3, :3], "xyzw")
  lines = ["# timestamp tx ty tz qx qy qz qw"]
  for t, T, qq in zip(timestamps_s, poses, q):
    vals = [float(t)] + T[:3, 3].tolist() + qq.tolist()
    lines.append(" ".join(f"{v:.9f}" for v in vals))
  atomic.write_text(path, "\n".join(lines) + "\n")


def read_route_csv(path) -> RouteTrajectory:
  """Reads a route CSV `frame,timestamp_s,x_m,y_m,yaw_rad` (header line required)."""
  frames, stamps, poses, linenos = [], [], [], []
  header_seen = False
  for lineno, fields, text in _lines_text(path):
    if not header_seen:
      if tuple(fields) != ROUTE_CSV_HEADER:
        raise PoseFileError(path, f"expected the header {','.join(ROUTE_CSV_HEADER)!r}, got "
                            f"{text[:80]!r}", line=lineno)
      header_seen = True
      continue
    if len(fields) != 5:
      raise PoseFileError(path, f"expected 5 columns ({','.join(ROUTE_CSV_HEADER)}), got "
                          f"{len(fields)}", line=lineno)
    try:
      frame = parse_int(fields[0])
    except ValueError as e:
      reason = "is not a non-negative integer" if str(e) == "is not an integer" else str(e)
      raise PoseFileError(path, f"column 1 (frame): {fields[0]!r} {reason}",
                          line=lineno) from None
    if frame < 0:
      raise PoseFileError(path, f"column 1 (frame): {fields[0]!r} is not a non-negative integer",
                          line=lineno)
    v = parse_floats(path, lineno, fields[1:], ROUTE_CSV_HEADER[1:], first_column=2)
    frames.append(frame)
    stamps.append(v[0])
    poses.append(v[1:])
    linenos.append(lineno)
  if not header_seen:
    raise PoseFileError(path, "is empty: expected the header "
                        f"{','.join(ROUTE_CSV_HEADER)!r} and one row a frame")
  _require_rows(path, len(poses))
  check_increasing(path, linenos, frames, "frame")
  check_increasing(path, linenos, stamps, "timestamp_s")
  return RouteTrajectory(np.asarray(frames, np.int64), np.asarray(stamps, np.float64),
                         np.asarray(poses, np.float64).reshape(-1, 3))


def write_route_csv(path, traj: RouteTrajectory):
  """Writes a route CSV atomically (a crash never leaves a half-written file)."""
  poses = np.asarray(traj.poses, np.float64)
  if not np.all(np.isfinite(poses)):
    bad = int(np.nonzero(~np.all(np.isfinite(poses), axis=1))[0][0])
    raise PoseFileError(path, f"refusing to write a non-finite pose at row {bad}: {poses[bad]}")
  lines = [",".join(ROUTE_CSV_HEADER)]
  for f, t, (x, y, yaw) in zip(traj.frames, traj.timestamps_s, poses):
    lines.append(f"{int(f)},{float(t):.6f},{x:.6f},{y:.6f},{yaw:.9f}")
  atomic.write_text(path, "\n".join(lines) + "\n")


# The SE(3) embedding of SE(2) poses that each export format gets by default: KITTI's camera
# frame (z forward, x right, y down), TUM's z-up world.
EXPORT_AXES = {"kitti": "kitti", "tum": "z_up", "route": None}


def write_trajectory(path, traj: RouteTrajectory, fmt: str, *, axes: str | None = None):
  """Writes a route trajectory as `fmt`: `"route"` (the route CSV), `"kitti"` or `"tum"`.

  KITTI files get 12 columns (no timestamps, one line a frame, as evo and the devkit read them),
  TUM files `timestamp tx ty tz qx qy qz qw`. The SE(2) poses are embedded in SE(3) by
  `geometry.se2_to_se3(poses, axes)`; `axes` defaults to `EXPORT_AXES[fmt]`: `"kitti"` puts
  `(x_m, y_m, yaw_rad)` at `(t_z, t_x)` and a rotation about y, `"z_up"` at `(t_x, t_y)` and a
  rotation about z. `read_trajectory` and `geometry.se3_to_se2(T, axes)` give the poses back.

  >>> import tempfile, os, numpy as np
  >>> traj = RouteTrajectory(np.arange(2), np.array([0.0, 0.1]),
  ...                        np.array([[0.0, 0.0, 0.0], [1.0, 2.0, 0.5]]))
  >>> path = os.path.join(tempfile.mkdtemp(), "est.txt")
  >>> write_trajectory(path, traj, "tum")
  >>> T, stamps = read_trajectory(path, "tum")
  >>> np.round(geometry.se3_to_se2(T, "z_up")[1], 6).tolist(), stamps.tolist()
  ([1.0, 2.0, 0.5], [0.0, 0.1])
  """
  if fmt not in FORMATS:
    raise ValueError(f"unknown pose format {fmt!r}; known: {FORMATS}")
  if fmt == "route":
    write_route_csv(path, traj)
    return
  poses = np.asarray(traj.poses, np.float64)
  if not np.all(np.isfinite(poses)):
    bad = int(np.nonzero(~np.all(np.isfinite(poses), axis=1))[0][0])
    raise PoseFileError(path, f"refusing to write a non-finite pose at row {bad}: {poses[bad]}")
  T = geometry.se2_to_se3(poses, axes or EXPORT_AXES[fmt])
  if fmt == "kitti":
    write_kitti(path, T)
  else:
    write_tum(path, traj.timestamps_s, T)


def guess_format(path) -> str:
  """Guesses `kitti`, `tum` or `route` from the first data line of a pose file."""
  for lineno, fields in _lines(path):
    if tuple(fields) == ROUTE_CSV_HEADER:
      return "route"
    if len(fields) in (12, 13):
      return "kitti"
    if len(fields) == 8:
      return "tum"
    raise PoseFileError(path, f"cannot tell the pose format from {len(fields)} columns "
                        "(KITTI has 12 or 13, TUM 8, the route CSV a header); pass --format",
                        line=lineno)
  raise PoseFileError(path, "contains no poses")


def read_trajectory(path, fmt: str | None = None, *, axes="kitti"):
  """Reads any supported pose file.

  Returns:
    `(poses, timestamps_s)` with `poses` `[N, 4, 4]` for KITTI and TUM files, and `[N, 3]`
    SE(2) for route CSVs. `timestamps_s` may be `None` (12-column KITTI files).
  """
  fmt = fmt or guess_format(path)
  if fmt == "kitti":
    return read_kitti(path)
  if fmt == "tum":
    stamps, poses = read_tum(path)
    return poses, stamps
  if fmt == "route":
    t = read_route_csv(path)
    return t.poses, t.timestamps_s
  raise ValueError(f"unknown pose format {fmt!r}; known: {FORMATS}")


def kitti_to_route(poses_se3, timestamps_s=None, axes="kitti") -> RouteTrajectory:
  """Projects SE(3) poses to a route trajectory (frames 0..N-1; 10 Hz stamps when absent)."""
  se2 = geometry.se3_to_se2(np.asarray(poses_se3, np.float64), axes)
  n = len(se2)
  stamps = np.arange(n) * 0.1 if timestamps_s is None else np.asarray(timestamps_s, np.float64)
  return RouteTrajectory(np.arange(n, dtype=np.int64), stamps, se2)
