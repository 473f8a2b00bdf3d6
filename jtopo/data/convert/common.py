"""What the converters share: images, intrinsics, frame selection, camera and world frames."""

from __future__ import annotations

import io
import os
import re
from typing import Sequence

import cv2
import numpy as np

from jtopo.data import route as route_lib
from jtopo.errors import ConfigError, ImageError, PoseFileError

# Body axes (x forward, y left, z up) in camera-optical coordinates (x right, y down, z forward).
_R_CAM_BODY = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


def open_text(path) -> io.StringIO:
  """A dataset's text file (a pose list, a calibration) for reading, decoded as UTF-8.

  Raises:
    PoseFileError: naming the file where it is missing, a folder, or not text, and the line
      of a byte that is not UTF-8.
  """
  path = os.fspath(path)
  try:
    with open(path, "rb") as f:
      data = f.read()
  except FileNotFoundError:
    raise PoseFileError(path, "file not found") from None
  except IsADirectoryError:
    raise PoseFileError(path, "is a directory, expected a text file") from None
  except OSError as e:
    raise PoseFileError(path, f"cannot read the file: {e.strerror or e}") from None
  try:
    return io.StringIO(data.decode("utf-8-sig"))
  except UnicodeDecodeError as e:
    line = data.count(b"\n", 0, e.start) + 1
    column = e.start - data.rfind(b"\n", 0, e.start)
    raise PoseFileError(path, f"not UTF-8 text (byte 0x{data[e.start]:02X} at column {column})",
                        line=line) from None


def read_image(path, *, gray_ok: bool = True) -> np.ndarray:
  """`uint8 [H, W]` (gray) or `[H, W, 3]` RGB from an image file, with located errors."""
  img = route_lib.read_8bit(path, from_16bit=True)
  if img.ndim == 2:
    return img if gray_ok else cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
  if img.shape[2] == 4:
    return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
  return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def resize(img: np.ndarray, size: tuple[int, int] | None) -> np.ndarray:
  if size is None or (img.shape[1], img.shape[0]) == tuple(size):
    return img
  return cv2.resize(img, tuple(size), interpolation=cv2.INTER_AREA)


def scaled_intrinsics(fx, fy, cx, cy, width, height, size) -> dict:
  """Intrinsics of a `width x height` camera, rescaled to `size` (pixel centres aligned)."""
  if size is None:
    size = (width, height)
  sx, sy = size[0] / width, size[1] / height
  return {"fx": float(fx * sx), "fy": float(fy * sy), "cx": float((cx + 0.5) * sx - 0.5),
          "cy": float((cy + 0.5) * sy - 0.5), "width": int(size[0]), "height": int(size[1])}


def frame_selection(n: int, frames, key: str = "frames") -> np.ndarray:
  """Indices `[M]` of the frames to convert: all, a `slice`, `(start, stop[, step])` or a list.

  Raises:
    ConfigError naming `key`: a zero step, or indices outside the `n` frames.
  """
  if frames is None:
    return np.arange(n)
  if not isinstance(frames, slice):
    frames = list(frames)
    if len(frames) in (2, 3) and all(isinstance(v, (int, np.integer)) or v is None
                                     for v in frames) and not isinstance(frames[0], list):
      frames = slice(*frames)
  if isinstance(frames, slice):
    if frames.step == 0:
      raise ConfigError(None, "the step of a frame range must not be 0", key=key)
    return np.arange(n)[frames]
  idx = np.asarray(frames, np.int64)
  if idx.size and (idx.min() < 0 or idx.max() >= n):
    raise ConfigError(None, f"frames {frames} are not all among the {n} frames", key=key)
  return idx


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


def write_traversal(writer: route_lib.RouteWriter, name: str, images: Sequence, se2: np.ndarray,
                     stamps: np.ndarray, *, size=None, depths: Sequence | None = None,
                     depth_scale: float = 1.0, frame_ids: Sequence[int] | None = None):
  """Writes one traversal from image paths, `[N, 3]` SE(2) poses and `[N]` timestamps."""
  if not np.all(np.isfinite(se2)):
    bad = int(np.nonzero(~np.all(np.isfinite(se2), axis=1))[0][0])
    raise PoseFileError(images[bad], f"non-finite pose {se2[bad]}", frame=bad)
  with writer.traversal(name, depth=depths is not None) as t:
    hw = None
    for i, path in enumerate(images):
      img = resize(read_image(path), size)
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


def natural_key(s: str):
  return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", s)]
