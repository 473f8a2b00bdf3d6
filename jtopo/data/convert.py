"""Converters from public dataset layouts to route folders (see `jtopo.data.route`).

Every converter reads a dataset in its own published layout and writes a route folder whose
`poses.csv` holds SE(2) poses in metres: the 6-DoF camera poses are projected onto the ground
plane the way the paper treats FLOC ("drop z, keep yaw").

* KITTI odometry: `sequences/XX/image_0|image_2/*.png`, `sequences/XX/calib.txt`,
  `poses/XX.txt` (and `times.txt` if present), or a flat clip folder. `map_run` is one
  sequence (a frame range), `query_run` optionally another (or the same).
* TUM RGB-D: `<seq>/rgb.txt`, `depth.txt`, `groundtruth.txt`, `rgb/`, `depth/`; one
  traversal a sequence folder.
* Cambridge Landmarks: `<scene>/dataset_train.txt`, `dataset_test.txt`,
  `seqN/frameNNNNN.png`; `map_run` from train, `query_run` from test.
* FLOC-like: `<root>/<run>/nodes.csv` (`image,timestamp_s,x,y,z,qw,qx,qy,qz`) plus the
  images; one traversal a run folder.

Projections. KITTI poses are camera-to-world with the camera looking along +z and y down:
`(x, y, yaw) = (t_z, t_x, atan2(R02, R22))` (`geometry.se3_to_se2(T, "kitti")`). TUM,
Cambridge and FLOC give camera poses in a world whose up axis is z (TUM, FLOC) or arbitrary
(Cambridge's structure-from-motion frame): camera poses are turned into a body frame (x
forward along the optical axis, z up), the world is optionally levelled so that the mean body
up axis is +z, and `(t_x, t_y, atan2(R10, R00))` is kept (`geometry.se3_to_se2(T, "z_up")`).
"""

from __future__ import annotations

import dataclasses
import math
import os
import pathlib
import re
from typing import Sequence

import cv2
import numpy as np

from jtopo import geometry
from jtopo import poses as poses_lib
from jtopo.data import route as route_lib
from jtopo.errors import ImageError, PoseFileError, RouteError

KITTI_HZ = 10.0
TUM_DEPTH_PER_M = 5000.0  # TUM RGB-D depth PNGs: 16-bit, 5000 units per metre
TUM_MAX_DIFF_S = 0.02  # association tolerance (as TUM's associate.py)

# Body axes (x forward, y left, z up) in camera-optical coordinates (x right, y down, z forward).
_R_CAM_BODY = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])

# Published intrinsics of the TUM RGB-D cameras (fx, fy, cx, cy) at 640x480.
TUM_INTRINSICS = {
    "freiburg1": (517.3, 516.5, 318.6, 255.3),
    "freiburg2": (520.9, 521.0, 325.1, 249.7),
    "freiburg3": (535.4, 539.2, 320.1, 247.6),
}


# ---------------------------------------------------------------------------------------------
# Shared helpers


def _read_image(path, *, gray_ok: bool = True) -> np.ndarray:
  """`uint8 [H, W]` (gray) or `[H, W, 3]` RGB from an image file, with located errors."""
  path = os.fspath(path)
  if not os.path.exists(path):
    raise ImageError(path, "missing frame: file not found")
  img = cv2.imread(path, cv2.IMREAD_UNCHANGED)
  if img is None:
    raise ImageError(path, "cannot decode the image (corrupt or truncated file?)")
  if img.dtype == np.uint16:  # some datasets store 16-bit colour: keep the top 8 bits
    img = (img >> 8).astype(np.uint8)
  if img.dtype != np.uint8:
    raise ImageError(path, f"expected an 8-bit image, got {img.dtype}")
  if img.ndim == 2:
    return img if gray_ok else cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
  if img.shape[2] == 4:
    return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
  return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _resize(img: np.ndarray, size: tuple[int, int] | None) -> np.ndarray:
  if size is None or (img.shape[1], img.shape[0]) == tuple(size):
    return img
  return cv2.resize(img, tuple(size), interpolation=cv2.INTER_AREA)


def _scaled_intrinsics(fx, fy, cx, cy, width, height, size) -> dict:
  """Intrinsics of a `width x height` camera, rescaled to `size` (pixel centres aligned)."""
  if size is None:
    size = (width, height)
  sx, sy = size[0] / width, size[1] / height
  return {"fx": float(fx * sx), "fy": float(fy * sy), "cx": float((cx + 0.5) * sx - 0.5),
          "cy": float((cy + 0.5) * sy - 0.5), "width": int(size[0]), "height": int(size[1])}


def _frame_selection(n: int, frames) -> np.ndarray:
  """Indices `[M]` of the frames to convert: all, a `slice`, `(start, stop[, step])` or a list."""
  if frames is None:
    return np.arange(n)
  if isinstance(frames, slice):
    return np.arange(n)[frames]
  frames = list(frames)
  if len(frames) in (2, 3) and all(isinstance(v, (int, np.integer)) or v is None
                                   for v in frames) and not isinstance(frames[0], list):
    return np.arange(n)[slice(*frames)]
  return np.asarray(frames, np.int64)


def camera_to_body(T_wc: np.ndarray) -> np.ndarray:
  """Camera-to-world poses `[N, 4, 4]` (optical axes) -> body-to-world (x forward, z up)."""
  T = np.array(T_wc, np.float64, copy=True)
  T[:, :3, :3] = T[:, :3, :3] @ _R_CAM_BODY
  return T


def level_world(T_wb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """Rotates the world so that the mean body up axis (z) becomes +z.

  Returns:
    `(T [N, 4, 4], R [3, 3])`: the levelled poses and the rotation applied to the world.
  """
  up = T_wb[:, :3, 2].mean(0)
  norm = np.linalg.norm(up)
  if norm < 0.5:  # cameras pointing every which way: no ground plane to find
    return T_wb, np.eye(3)
  up = up / norm
  z = np.array([0.0, 0.0, 1.0])
  v, c = np.cross(up, z), float(up @ z)
  if np.linalg.norm(v) < 1e-12:
    R = np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
  else:
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    R = np.eye(3) + vx + vx @ vx / (1.0 + c)  # Rodrigues: the rotation taking up onto z
  out = np.array(T_wb, copy=True)
  out[:, :3, :3] = R @ T_wb[:, :3, :3]
  out[:, :3, 3] = T_wb[:, :3, 3] @ R.T
  return out, R


def _write_traversal(writer: route_lib.RouteWriter, name: str, images: Sequence, se2: np.ndarray,
                     stamps: np.ndarray, *, size=None, depths: Sequence | None = None,
                     depth_scale: float = 1.0, frame_ids: Sequence[int] | None = None):
  """Writes one traversal from image paths, `[N, 3]` SE(2) poses and `[N]` timestamps."""
  if not np.all(np.isfinite(se2)):
    bad = int(np.nonzero(~np.all(np.isfinite(se2), axis=1))[0][0])
    raise PoseFileError(images[bad], f"non-finite pose {se2[bad]}", frame=bad)
  with writer.traversal(name, depth=depths is not None) as t:
    hw = None
    for i, path in enumerate(images):
      img = _resize(_read_image(path), size)
      if hw is None:
        hw = img.shape[:2]
      elif img.shape[:2] != hw:
        raise ImageError(path, f"frame is {img.shape[1]}x{img.shape[0]}, the sequence's frames "
                         f"are {hw[1]}x{hw[0]}")
      depth_m = None
      if depths is not None:
        dpath = os.fspath(depths[i])
        d = cv2.imread(dpath, cv2.IMREAD_UNCHANGED) if os.path.exists(dpath) else None
        if d is None or d.ndim != 2 or d.dtype != np.uint16:
          raise ImageError(dpath, "missing, corrupt or not a 16-bit 1-channel depth PNG")
        if size is not None:
          d = cv2.resize(d, tuple(size), interpolation=cv2.INTER_NEAREST)
        depth_m = d.astype(np.float32) / depth_scale
      t.add(img, se2[i], float(stamps[i]), depth_m=depth_m,
            frame=None if frame_ids is None else int(frame_ids[i]))


# ---------------------------------------------------------------------------------------------
# KITTI odometry


def read_kitti_calib(path) -> dict[str, np.ndarray]:
  """Reads a KITTI `calib.txt`: `{"P0": [3, 4], ... }` (and `"Tr"` when present).

  Accepts the published layout (`P0: 12 numbers` a line) and unlabelled lines (taken as P0,
  P1, P2, P3 in order, as in the clips of ../shared).
  """
  path = os.fspath(path)
  if not os.path.exists(path):
    raise PoseFileError(path, "calibration file not found")
  out, unlabelled = {}, 0
  with open(path, encoding="utf-8") as f:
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


def _kitti_traversal(seq: KittiSequence, frames, size):
  T, stamps = poses_lib.read_kitti(seq.poses)
  images = sorted(seq.images.glob("*.png")) if seq.images.is_dir() else []
  if not images:
    raise RouteError(seq.images, "no .png frames")
  if len(images) != len(T):
    raise RouteError(seq.images, f"{len(images)} frames but {seq.poses} has {len(T)} poses "
                     "(one a frame)")
  if stamps is None and seq.times is not None:
    stamps = np.loadtxt(seq.times, dtype=np.float64, ndmin=1)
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
    offset[:3, 3] = -np.linalg.solve(P[:, :3], P[:, 3])
    T = T @ offset
  idx = _frame_selection(len(T), frames)
  first = _read_image(images[idx[0]])
  intr = _scaled_intrinsics(P[0, 0], P[1, 1], P[0, 2], P[1, 2], first.shape[1],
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
  seq = find_kitti_sequence(root, sequence, camera)
  imgs, se2, stamps, idx, intr = _kitti_traversal(seq, frames, size)
  runs = [("map_run", imgs, se2, stamps, idx)]
  meta = {"converter": {"dataset": "kitti_odometry", "root": os.fspath(root),
                        "camera": camera, "map_run": {"sequence": str(sequence),
                                                      "frames": [int(idx[0]), int(idx[-1])]}}}
  if query_sequence is not None:
    qseq = find_kitti_sequence(root, query_sequence, camera)
    qi, qse2, qst, qidx, _ = _kitti_traversal(qseq, query_frames, size)
    runs.append(("query_run", qi, qse2, qst, qidx))
    meta["converter"]["query_run"] = {"sequence": str(query_sequence),
                                      "frames": [int(qidx[0]), int(qidx[-1])]}
  with route_lib.RouteWriter(out, name=f"kitti-{sequence}", source=f"kitti:{sequence}",
                             metres_per_unit=1.0, intrinsics=intr, overwrite=overwrite,
                             meta=meta) as w:
    for name, im, p, st, ids in runs:
      _write_traversal(w, name, im, p, st, size=size, frame_ids=ids)
  return route_lib.Route.open(out)


# ---------------------------------------------------------------------------------------------
# TUM RGB-D


def _read_tum_list(path) -> tuple[np.ndarray, list[str]]:
  """`rgb.txt` / `depth.txt`: `timestamp filename` lines, `#` comments."""
  stamps, names = [], []
  path = os.fspath(path)
  if not os.path.exists(path):
    raise PoseFileError(path, "file not found")
  with open(path, encoding="utf-8") as f:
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
      first = _read_image(imgs[0])
      key = next((k for k in TUM_INTRINSICS if k in seq.name), None)
      if key is not None:
        # The published values are for the sensor's 640x480 frames: scale to what is written.
        intr = _scaled_intrinsics(*TUM_INTRINSICS[key], 640, 480,
                                  size or (first.shape[1], first.shape[0]))
  with route_lib.RouteWriter(out, name=f"tum-{sequences[0].name}",
                             source=f"tum:{sequences[0].name}", metres_per_unit=1.0,
                             intrinsics=intr, overwrite=overwrite,
                             meta={"converter": {"dataset": "tum_rgbd", "runs": info,
                                                 "max_diff_s": max_diff_s}}) as w:
    for name, imgs, se2, stamps, depths in runs:
      _write_traversal(w, name, imgs, se2, stamps, size=size, depths=depths,
                       depth_scale=TUM_DEPTH_PER_M)
  return route_lib.Route.open(out)


# ---------------------------------------------------------------------------------------------
# Cambridge Landmarks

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
  with open(path, encoding="utf-8") as f:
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
    order = sorted(range(len(names)), key=lambda i: _natural_key(names[i]))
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
      _write_traversal(w, name, [scene / n for n in names], se2, np.arange(len(names)) / fps,
                       size=size)
  return route_lib.Route.open(out)


def _natural_key(s: str):
  return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", s)]


# ---------------------------------------------------------------------------------------------
# FLOC-like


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
  names, stamps, poses = [], [], []
  header = None
  with open(path, encoding="utf-8") as f:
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
  if not names:
    raise PoseFileError(path, "contains no nodes")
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
      _write_traversal(w, run, imgs, se2, stamps, size=size)
  return route_lib.Route.open(out)
