"""KITTI odometry -> route folders (`sequences/XX/image_0|2/`, `calib.txt`, `poses/XX.txt`)."""

from __future__ import annotations

import dataclasses
import math
import os
import pathlib
import re

import numpy as np

from jtopo import geometry
from jtopo import poses as poses_lib
from jtopo.data import route as route_lib
from jtopo.data.convert.common import (open_text, frame_selection, read_image, scaled_intrinsics,
                                       write_traversal)
from jtopo.errors import ConfigError, PoseFileError, RouteError

KITTI_HZ = 10.0


def read_kitti_calib(path) -> dict[str, np.ndarray]:
  """Reads a KITTI `calib.txt`: `{"P0": [3, 4], ... }` (and `"Tr"` when present).

  Accepts the published layout (`P0: 12 numbers` a line) and unlabelled lines (taken as P0,
  P1, P2, P3 in order, as in the clips of ../shared).
  """
  path = os.fspath(path)
  if not os.path.exists(path):
    raise PoseFileError(path, "calibration file not found")
  out, unlabelled = {}, 0
  with open_text(path) as f:
    for lineno, raw in enumerate(f, start=1):
      text = raw.strip()
      if not text:
        continue
      m = re.match(r"^([A-Za-z_][A-Za-z0-9_]*)\s*:\s*(.*)$", text)
      if m:
        key, text = m.group(1), m.group(2)
      else:
        key, unlabelled = f"P{unlabelled}", unlabelled + 1
      try:
        vals = [float(v) for v in text.split()]
      except ValueError:
        raise PoseFileError(path, f"{key}: expected 12 numbers", line=lineno) from None
      if len(vals) != 12 or not all(math.isfinite(v) for v in vals):
        raise PoseFileError(path, f"{key}: expected 12 finite numbers, got {len(vals)}",
                            line=lineno)
      out[key] = np.asarray(vals, np.float64).reshape(3, 4)
  if "P0" not in out:
    raise PoseFileError(path, "no P0 projection matrix")
  return out


@dataclasses.dataclass(frozen=True)
class KittiSequence:
  """Where a KITTI sequence's files are (the published layout, or a flat clip folder)."""
  images: pathlib.Path
  poses: pathlib.Path
  calib: pathlib.Path
  times: pathlib.Path | None
  camera_key: str


def find_kitti_sequence(root, sequence: str | int | None, camera: str = "gray") -> KittiSequence:
  """Finds a sequence in `root` (`sequences/XX/...` + `poses/XX.txt`, or a flat clip folder).

  Args:
    root: the KITTI odometry root (holding `sequences/` and `poses/`), or a folder with
      `image_0/` (or `image_l/`), `poses.txt` and `calib.txt`.
    sequence: e.g. `"06"` or `6` (ignored for a flat folder).
    camera: `"gray"` (image_0, P0) or `"color"` (image_2, P2).
  """
  root = pathlib.Path(root)
  if camera not in ("gray", "color"):
    raise ValueError(f"camera must be 'gray' or 'color', got {camera!r}")
  img_dir, key = ("image_0", "P0") if camera == "gray" else ("image_2", "P2")
  if sequence is not None and (root / "sequences").is_dir():
    seq = f"{int(sequence):02d}" if str(sequence).isdigit() else str(sequence)
    sdir = root / "sequences" / seq
    if not sdir.is_dir():
      have = sorted(p.name for p in (root / "sequences").iterdir() if p.is_dir())
      raise RouteError(sdir, f"sequence {seq} not found; this root has {have}")
    times = sdir / "times.txt"
    return KittiSequence(images=sdir / img_dir, poses=root / "poses" / f"{seq}.txt",
                         calib=sdir / "calib.txt", times=times if times.exists() else None,
                         camera_key=key)
  flat = [root / img_dir] + ([root / "image_l"] if camera == "gray" else [root / "image_r"])
  for d in flat:
    if d.is_dir() and (root / "poses.txt").exists():
      times = root / "times.txt"
      return KittiSequence(images=d, poses=root / "poses.txt", calib=root / "calib.txt",
                           times=times if times.exists() else None, camera_key=key)
  raise RouteError(root, f"not a KITTI odometry root (no sequences/{sequence or 'XX'}/ and "
                   f"poses/) nor a sequence folder (no {img_dir}/ with poses.txt)")


def _show_range(frames) -> str:
  """`(0, 1)` as the `0:1` a user typed (other selections as given)."""
  if isinstance(frames, tuple) and len(frames) in (2, 3):
    return ":".join("" if v is None else str(v) for v in frames)
  return repr(frames)


def _kitti_traversal(seq: KittiSequence, frames, size, frames_flag: str):
  T, stamps = poses_lib.read_kitti(seq.poses)
  images = sorted(seq.images.glob("*.png")) if seq.images.is_dir() else []
  if not images:
    raise RouteError(seq.images, "no .png frames")
  if len(images) != len(T):
    raise RouteError(seq.images, f"{len(images)} frames but {seq.poses} has {len(T)} poses "
                     "(one a frame)")
  if stamps is None and seq.times is not None:
    stamps = poses_lib.read_timestamps(seq.times)
    if len(stamps) != len(T):
      raise PoseFileError(seq.times, f"{len(stamps)} timestamps for {len(T)} poses")
  if stamps is None:
    stamps = np.arange(len(T)) / KITTI_HZ
  calib = read_kitti_calib(seq.calib)
  if seq.camera_key not in calib:
    raise PoseFileError(seq.calib, f"no {seq.camera_key} for the chosen camera")
  P = calib[seq.camera_key]
  if seq.camera_key != "P0":
    # KITTI poses are of the left gray camera; the colour camera sits at -K⁻¹ P[:, 3] in it.
    offset = np.eye(4)
    try:
      offset[:3, 3] = -np.linalg.solve(P[:, :3], P[:, 3])
    except np.linalg.LinAlgError:
      raise PoseFileError(seq.calib, f"{seq.camera_key}'s 3x3 part is singular: not a "
                          "camera matrix") from None
    T = T @ offset
  idx = frame_selection(len(T), frames, frames_flag)
  if len(idx) < 2 and frames is None:
    raise PoseFileError(seq.poses, f"has {len(T)} pose(s); a traversal needs at least 2")
  if len(idx) < 2:
    raise ConfigError(None, f"{frames_flag} {_show_range(frames)}: selects {len(idx)} of the "
                      f"{len(T)} frames of {seq.poses}; a traversal needs at least 2")
  first = read_image(images[idx[0]])
  intr = scaled_intrinsics(P[0, 0], P[1, 1], P[0, 2], P[1, 2], first.shape[1],
                            first.shape[0], size)
  se2 = geometry.se3_to_se2(T[idx], "kitti")
  return [images[i] for i in idx], se2, stamps[idx], idx, intr


def convert_kitti(root, sequence, out, *, frames=None, query_sequence=None, query_frames=None,
                  camera: str = "gray", size=None, overwrite: bool = False) -> route_lib.Route:
  """Converts KITTI odometry sequence(s) to a route folder.

  Args:
    root: the KITTI odometry root (`sequences/`, `poses/`), or a flat clip folder.
    sequence: the sequence of `map_run` (e.g. `"06"`).
    out: the route folder to write.
    frames: which frames of it (`None` = all, `(start, stop[, step])`, a slice or a list).
    query_sequence: the sequence of `query_run` (may equal `sequence`); None: no query run.
    query_frames: its frames.
    camera: `"gray"` (image_0, P0) or `"color"` (image_2, P2).
    size: `(width, height)` to resize frames to (intrinsics follow), None to keep.
    overwrite: replace an existing route folder.
  """
  size = None if size is None else tuple(int(v) for v in size)
  if query_frames is not None and query_sequence is None:
    raise ConfigError(None, "--query-frames: selects frames of the query run, but no "
                      "--query-sequence is given, so there is no query run; pass "
                      "--query-sequence (it may be the mapping run's sequence)")
  seq = find_kitti_sequence(root, sequence, camera)
  imgs, se2, stamps, idx, intr = _kitti_traversal(seq, frames, size, "--frames")
  runs = [("map_run", imgs, se2, stamps, idx)]
  meta = {"converter": {"dataset": "kitti_odometry", "root": os.fspath(root),
                        "camera": camera, "map_run": {"sequence": str(sequence),
                                                      "frames": [int(idx[0]), int(idx[-1])]}}}
  if query_sequence is not None:
    qseq = find_kitti_sequence(root, query_sequence, camera)
    qi, qse2, qst, qidx, _ = _kitti_traversal(qseq, query_frames, size, "--query-frames")
    runs.append(("query_run", qi, qse2, qst, qidx))
    meta["converter"]["query_run"] = {"sequence": str(query_sequence),
                                      "frames": [int(qidx[0]), int(qidx[-1])]}
  with route_lib.RouteWriter(out, name=f"kitti-{sequence}", source=f"kitti:{sequence}",
                             metres_per_unit=1.0, intrinsics=intr, overwrite=overwrite,
                             meta=meta) as w:
    for name, im, p, st, ids in runs:
      write_traversal(w, name, im, p, st, size=size, frame_ids=ids)
  return route_lib.Route.open(out)
