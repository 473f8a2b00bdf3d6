"""The embedded route renderer: two traversals of one route through a Freedoom map (ViZDoom).

The paper trains and tests on two traversals of one campus route recorded months apart
(FLOC). No public dataset has that, so jtopo renders its own: `make_route` plans a long,
collision-free loop through a map's open space (from the map's own walls and sectors, read
from the WAD), then teleports the ViZDoom player along it twice:

* `map_run`: the mapping run, at constant speed along the loop's centre line.
* `query_run`: another speed (varying smoothly), another frame spacing, a smooth lateral offset
  and heading jitter (correlated over metres, like a person walking, never white noise), and
  other conditions: Doom's monsters walking about (`monsters`), and/or a photometric change of
  light and weather (darker, colour-shifted, fog, sensor noise: `light`), see `CONDITIONS`.
* `train_run_1..N` (optional, `train_runs=N`): more traversals to train on, each with its own
  seed, from which its speed, frame spacing, wandering and conditions are drawn from ranges
  that cover both runs' values (`train_run_settings`). The query run stays unseen: its seed
  and trajectory are its own.

Poses are the engine's own report after each move (`warp` truncates to whole map units and
the turn is quantised, so the commanded pose is never recorded), converted to metres with
`METRES_PER_UNIT` (32 map units = 1 m, so the 41-unit eye height is 1.28 m). A frame where the
engine does not put the camera where it was sent (a monster in the way, a door, a lift) is
retried and, failing that, refused and counted in `route.json`.

Engine facts (vizdoom 1.3.2) the renderer relies on:
  * After a `warp` the eye height is restored only on the third tic: every frame advances at
    least `SETTLE_TICS` = 3 tics after its warp.
  * The horizontal field of view is 90 degrees and pixels are 1.2x taller than wide:
    `doom_intrinsics(128, 96)` is fx = 64, fy = 76.8, cx = 63.5, cy = 47.5.
  * The 8-bit depth buffer is planar depth, z = 7.13 D + 14.7 map units, linear up to
    D of about 150 (`DEPTH_MAX_LEVEL`); deeper levels are written as 0 (no depth).

>>> route = make_route("/tmp/jtopo-demo-route", frames=20, size=(64, 48), overwrite=True,
...                    progress=False)  # doctest: +SKIP
>>> len(route.map_run), route.intrinsics["fx"]  # doctest: +SKIP
(20, 32.0)
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import hashlib
import json
import math
import os
import pathlib
import shutil
import signal
import struct
import tempfile
import threading
from typing import Sequence

import cv2
import numpy as np
from scipy import ndimage, sparse
from scipy.sparse import csgraph

from jtopo.data import route as route_lib
from jtopo.errors import ConfigError, RouteError

# Renderer version: part of the `default_route` cache key, bump it when the output changes.
RENDERER_VERSION = 2

METRES_PER_UNIT = 1.0 / 32.0
TICRATE = 35  # Doom's fixed game clock, tics per second
SETTLE_TICS = 3  # tics after a warp before the eye height is restored
_RETRIES = 4  # extra settling periods (or warps) before a frame is refused
EYE_HEIGHT_UNITS = 41.0
PLAYER_RADIUS_UNITS = 16.0
HFOV_DEG = 90.0
PIXEL_ASPECT = 1.2  # Doom's 320x200 mode shown on a 4:3 screen: pixels are 1.2x taller

# Measured calibration of the 8-bit depth buffer (planar depth, map units).
DEPTH_SCALE_UNITS = 7.13
DEPTH_OFFSET_UNITS = 14.7
DEPTH_MAX_LEVEL = 150  # the buffer is linear up to here; deeper levels are unreliable

WADS = ("freedoom1", "freedoom2")

# Mean 8-bit luma of clean 128x96 frames over each map's loop (doors open), measured with
# `python -m experiments.benchmarks.maps` (vizdoom 1.3.2). Bright maps suit feature-based
# baselines; dark ones (like the paper's night-time runs) starve them.
BRIGHT_MAPS = (("freedoom1", "E1M6"),  # 65.7, 292 m loop through many distinct rooms
               ("freedoom1", "E1M5"),  # 69.9, 731 m
               ("freedoom1", "E1M9"),  # 54.7, 372 m
               ("freedoom2", "MAP29"))  # 50.4, 223 m
DARK_MAPS = (("freedoom2", "MAP02"),  # 23.9, 482 m
             ("freedoom2", "MAP18"),  # 16.5, 408 m
             ("freedoom1", "E3M7"),  # 16.8, 247 m
             ("freedoom1", "E3M2"))  # 10.3, 164 m
DEFAULT_MAP = BRIGHT_MAPS[0]  # what `default_route` renders when a config names no route

# Doom map-format facts used by the planner.
_ML_BLOCKING = 0x0001  # linedef flag: impassable
_MAX_STEP_UNITS = 24  # the tallest step a player climbs
_PLAYER_HEIGHT_UNITS = 56  # the lowest opening a player fits through
_DAMAGING_SECTORS = frozenset({4, 5, 7, 11, 16})  # nukage/lava specials (red screen, death)

# Engine 4:3 resolutions; a requested size is rendered at the smallest one at least as wide and
# resized with area averaging (same field of view, so the intrinsics just scale).
_RESOLUTIONS_4_3 = ((160, 120), (200, 150), (256, 192), (320, 240), (400, 300), (512, 384),
                    (640, 480), (800, 600), (1024, 768), (1280, 960), (1400, 1050),
                    (1600, 1200))


# ---------------------------------------------------------------------------------------------
# WAD reading


def wad_path(wad: str) -> pathlib.Path:
  """The file of a Freedoom WAD shipped with vizdoom (`"freedoom1"` or `"freedoom2"`)."""
  import vizdoom  # imported lazily: the rest of jtopo must not need the engine

  name = str(wad).removesuffix(".wad")
  if name not in WADS:
    raise ConfigError(None, f"unknown wad {wad!r}; valid names: {', '.join(WADS)}", key="wad")
  path = pathlib.Path(vizdoom.__file__).parent / f"{name}.wad"
  if not path.exists():
    raise ConfigError(path, "the vizdoom package does not ship this WAD", key="wad")
  return path


@functools.lru_cache(maxsize=4)
def _wad_directory(path: str) -> tuple[bytes, tuple[tuple[str, int, int], ...]]:
  data = pathlib.Path(path).read_bytes()
  ident, count, offset = struct.unpack_from("<4sii", data, 0)
  if ident not in (b"IWAD", b"PWAD"):
    raise ConfigError(path, f"not a WAD file (magic {ident!r})", key="wad")
  lumps = []
  for i in range(count):
    pos, size, raw = struct.unpack_from("<ii8s", data, offset + 16 * i)
    lumps.append((raw.rstrip(b"\0").decode("ascii", "replace").upper(), pos, size))
  return data, tuple(lumps)


def map_names(wad: str = "freedoom2") -> list[str]:
  """The maps of a WAD, in WAD order (`E1M1`... for freedoom1, `MAP01`... for freedoom2)."""
  _, lumps = _wad_directory(os.fspath(wad_path(wad)))
  return [name for i, (name, _, _) in enumerate(lumps[:-1]) if lumps[i + 1][0] == "THINGS"]


def _check_map(wad: str, map_name: str) -> str:
  names = map_names(wad)
  m = str(map_name).upper()
  if m not in names:
    raise ConfigError(wad_path(wad), f"unknown map {map_name!r}; valid names: "
                      f"{', '.join(names)}", key="map")
  return m


@dataclasses.dataclass(frozen=True)
class MapGeometry:
  """The 2-D geometry of a Doom-format map, in map units (x east, y north).

  Attributes:
    vertices: `float64 [V, 2]`.
    lines: `int64 [L, 2]` vertex indices of each linedef.
    line_flags, line_special: `int64 [L]`.
    front_sector, back_sector: `int64 [L]` sector of each side (-1: one-sided).
    floor, ceiling, light, special: `[S]` per-sector heights (units), light level 0..255 and
      special type.
    player_start: `(x, y, angle_deg)` of player 1's start.
  """
  vertices: np.ndarray
  lines: np.ndarray
  line_flags: np.ndarray
  line_special: np.ndarray
  front_sector: np.ndarray
  back_sector: np.ndarray
  floor: np.ndarray
  ceiling: np.ndarray
  light: np.ndarray
  special: np.ndarray
  player_start: tuple[float, float, float]


def _map_lumps(wad: str, map_name: str) -> list[tuple[str, bytes]]:
  """The lumps after a map's marker, in WAD order (THINGS, LINEDEFS, ... BLOCKMAP)."""
  path = wad_path(wad)
  m = _check_map(wad, map_name)
  data, lumps = _wad_directory(os.fspath(path))
  start = [name for name, _, _ in lumps].index(m)
  out = []
  for name, pos, size in lumps[start + 1:start + 12]:
    if name not in _MAP_LUMPS or any(name == n for n, _ in out):
      break
    out.append((name, data[pos:pos + size]))
  return out


_MAP_LUMPS = ("THINGS", "LINEDEFS", "SIDEDEFS", "VERTEXES", "SEGS", "SSECTORS", "NODES",
              "SECTORS", "REJECT", "BLOCKMAP", "BEHAVIOR", "TEXTMAP")
# Doors a player opens by pressing USE on them (the door is the line's back sector):
# DR (open, wait, close) 1, 26-28, 117 and D1 (open, stay) 31-34, 118.
_MANUAL_DOORS = frozenset({1, 26, 27, 28, 31, 32, 33, 34, 117, 118})
_SECTOR_DTYPE = np.dtype([("floor", "<i2"), ("ceil", "<i2"), ("ftex", "S8"), ("ctex", "S8"),
                          ("light", "<i2"), ("special", "<i2"), ("tag", "<i2")])
_LINEDEF_DTYPE = np.dtype([("v1", "<u2"), ("v2", "<u2"), ("flags", "<u2"), ("special", "<u2"),
                           ("tag", "<u2"), ("front", "<u2"), ("back", "<u2")])
_SIDEDEF_DTYPE = np.dtype([("xo", "<i2"), ("yo", "<i2"), ("up", "S8"), ("lo", "S8"),
                           ("mid", "S8"), ("sector", "<u2")])


def _open_doors(lump: dict[str, bytes]) -> tuple[bytes, bytes, int]:
  """SECTORS and LINEDEFS lumps with every manual door open for good, and the door count.

  A door sector's ceiling goes to where Doom opens it (4 units under the lowest neighbouring
  ceiling) and its lines lose their special, so neither the camera nor a monster closes it.
  """
  secs = np.frombuffer(lump["SECTORS"], _SECTOR_DTYPE).copy()
  ldefs = np.frombuffer(lump["LINEDEFS"], _LINEDEF_DTYPE).copy()
  side_sector = np.frombuffer(lump["SIDEDEFS"], _SIDEDEF_DTYPE)["sector"].astype(np.int64)

  def sector_of(side):
    side = side.astype(np.int64)
    return np.where(side == 0xFFFF, -1, side_sector[np.minimum(side, len(side_sector) - 1)])

  front, back = sector_of(ldefs["front"]), sector_of(ldefs["back"])
  is_door = np.isin(ldefs["special"], list(_MANUAL_DOORS)) & (back >= 0)
  doors = sorted(set(back[is_door].tolist()))
  for d in doors:
    touching = ((front == d) | (back == d)) & (front >= 0) & (back >= 0)
    around = set(front[touching].tolist()) | set(back[touching].tolist())
    around.discard(d)
    if not around:
      continue
    top = min(int(secs["ceil"][s]) for s in around) - 4
    secs["ceil"][d] = max(int(secs["ceil"][d]), top)
  ldefs["special"][is_door] = 0
  ldefs["tag"][is_door] = 0
  return secs.tobytes(), ldefs.tobytes(), len(doors)


def open_doors_wad(wad: str, map_name: str) -> pathlib.Path:
  """A PWAD replacing `map_name` with its manual doors open (see `_open_doors`), cached."""
  m = _check_map(wad, map_name)
  lumps = _map_lumps(wad, map_name)
  d = dict(lumps)
  secs, ldefs, _ = _open_doors(d)
  d["SECTORS"], d["LINEDEFS"] = secs, ldefs
  body = [(m, b"")] + [(name, d[name]) for name, _ in lumps]
  blob = b"".join(data for _, data in body)
  digest = hashlib.sha256(blob).hexdigest()[:12]
  out = pathlib.Path(tempfile.gettempdir()) / "jtopo-vizdoom" / f"{wad}-{m}-doors-{digest}.wad"
  if out.exists():
    return out
  out.parent.mkdir(parents=True, exist_ok=True)
  offset, directory, payload = 12, [], []
  for name, data in body:
    directory.append(struct.pack("<ii8s", offset if data else 0, len(data),
                                 name.encode("ascii")))
    payload.append(data)
    offset += len(data)
  tmp = out.with_name(f".{out.name}.{os.getpid()}")
  tmp.write_bytes(struct.pack("<4sii", b"PWAD", len(body), offset) + b"".join(payload)
                  + b"".join(directory))
  os.replace(tmp, out)
  return out


def load_map(wad: str = "freedoom2", map_name: str = "MAP01", *,
             open_doors: bool = False) -> MapGeometry:
  """Reads a map's VERTEXES, LINEDEFS, SIDEDEFS, SECTORS and THINGS lumps from the WAD.

  With `open_doors`, the geometry of `open_doors_wad` (manual doors open).
  """
  path = wad_path(wad)
  m = _check_map(wad, map_name)
  lump = dict(_map_lumps(wad, map_name))
  if open_doors and "SECTORS" in lump and "LINEDEFS" in lump and "SIDEDEFS" in lump:
    lump["SECTORS"], lump["LINEDEFS"], _ = _open_doors(lump)
  need = ("THINGS", "LINEDEFS", "SIDEDEFS", "VERTEXES", "SECTORS")
  missing = [n for n in need if n not in lump]
  if missing or "TEXTMAP" in lump:
    raise ConfigError(path, f"map {m} is not in the Doom format (missing {missing})", key="map")
  verts = np.frombuffer(lump["VERTEXES"], np.dtype([("x", "<i2"), ("y", "<i2")]))
  ldefs = np.frombuffer(lump["LINEDEFS"], _LINEDEF_DTYPE)
  sides = np.frombuffer(lump["SIDEDEFS"], _SIDEDEF_DTYPE)
  secs = np.frombuffer(lump["SECTORS"], _SECTOR_DTYPE)
  things = np.frombuffer(lump["THINGS"], np.dtype(
      [("x", "<i2"), ("y", "<i2"), ("angle", "<i2"), ("type", "<i2"), ("flags", "<i2")]))
  side_sector = sides["sector"].astype(np.int64)

  def sector_of(side):
    side = side.astype(np.int64)
    return np.where(side == 0xFFFF, -1, side_sector[np.minimum(side, len(sides) - 1)])

  starts = things[things["type"] == 1]
  if len(starts) == 0:
    raise ConfigError(path, f"map {m} has no player start", key="map")
  return MapGeometry(
      vertices=np.stack([verts["x"], verts["y"]], -1).astype(np.float64),
      lines=np.stack([ldefs["v1"], ldefs["v2"]], -1).astype(np.int64),
      line_flags=ldefs["flags"].astype(np.int64),
      line_special=ldefs["special"].astype(np.int64),
      front_sector=sector_of(ldefs["front"]),
      back_sector=sector_of(ldefs["back"]),
      floor=secs["floor"].astype(np.float64),
      ceiling=secs["ceil"].astype(np.float64),
      light=secs["light"].astype(np.float64),
      special=secs["special"].astype(np.int64),
      player_start=(float(starts[0]["x"]), float(starts[0]["y"]), float(starts[0]["angle"])))


# ---------------------------------------------------------------------------------------------
# Free space and route planning


@dataclasses.dataclass(frozen=True)
class FreeSpace:
  """A grid over the map: which sector each cell lies in and how far it is from a wall.

  Attributes:
    origin: `(x, y)` map units of the corner of cell (0, 0).
    cell: cell size in map units.
    sector: `int64 [H, W]` sector of each cell centre (-1 outside the map).
    clearance: `float64 [H, W]` distance (units) from the cell centre to the nearest wall, a
      line the player cannot cross (one-sided, impassable, a step over 24 units, an opening
      under 56 units, or the edge of a damaging or closed sector).
    walkable: `bool [H, W]` inside a sector the player can stand in.
  """
  origin: tuple[float, float]
  cell: float
  sector: np.ndarray
  clearance: np.ndarray
  walkable: np.ndarray

  def index(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Row and column `[N]` of points `[N, 2]` (clipped to the grid)."""
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    c = np.clip(((xy[:, 0] - self.origin[0]) / self.cell).astype(np.int64), 0,
                self.sector.shape[1] - 1)
    r = np.clip(((xy[:, 1] - self.origin[1]) / self.cell).astype(np.int64), 0,
                self.sector.shape[0] - 1)
    return r, c

  def centres(self) -> np.ndarray:
    """`[H, W, 2]` map-unit coordinates of the cell centres."""
    h, w = self.sector.shape
    xs = self.origin[0] + (np.arange(w) + 0.5) * self.cell
    ys = self.origin[1] + (np.arange(h) + 0.5) * self.cell
    return np.stack(np.meshgrid(xs, ys), -1)


def _walkable_sectors(g: MapGeometry) -> np.ndarray:
  return ((g.ceiling - g.floor >= _PLAYER_HEIGHT_UNITS)
          & ~np.isin(g.special, list(_DAMAGING_SECTORS)))


def _wall_lines(g: MapGeometry) -> np.ndarray:
  """`bool [L]`: the lines a walking player cannot cross (see `FreeSpace.clearance`)."""
  ok = _walkable_sectors(g)
  f, b = g.front_sector, g.back_sector
  two = (f >= 0) & (b >= 0)
  fs, bs = np.maximum(f, 0), np.maximum(b, 0)
  step = np.abs(g.floor[fs] - g.floor[bs])
  opening = np.minimum(g.ceiling[fs], g.ceiling[bs]) - np.maximum(g.floor[fs], g.floor[bs])
  passable = (two & ((g.line_flags & _ML_BLOCKING) == 0) & ok[fs] & ok[bs]
              & (step <= _MAX_STEP_UNITS) & (opening >= _PLAYER_HEIGHT_UNITS))
  # A line with the same sector on both sides is decoration (or a trick): never a wall.
  return ~passable & ~(two & (f == b))


def free_space(g: MapGeometry, cell: float = 16.0) -> FreeSpace:
  """Rasterises a map into sectors and wall clearance (see `FreeSpace`)."""
  lo = g.vertices.min(0) - 2 * cell
  hi = g.vertices.max(0) + 2 * cell
  w, h = (int(math.ceil(v)) for v in (hi - lo) / cell)
  fs = FreeSpace(origin=(float(lo[0]), float(lo[1])), cell=float(cell),
                 sector=np.full((h, w), -1, np.int64), clearance=np.zeros((h, w)),
                 walkable=np.zeros((h, w), bool))
  pts = fs.centres()
  p0, p1 = g.vertices[g.lines[:, 0]], g.vertices[g.lines[:, 1]]
  # Sector membership by the even-odd rule over each sector's boundary lines: a point lies in
  # sector s when a ray to +x crosses s's boundary an odd number of times (holes and nested
  # sectors come out right because an inner sector's boundary also bounds the outer one).
  for s in range(len(g.floor)):
    sel = (g.front_sector == s) ^ (g.back_sector == s)
    if not sel.any():
      continue
    a, b = p0[sel], p1[sel]
    bmin, bmax = np.minimum(a, b).min(0), np.maximum(a, b).max(0)
    (r0,), (c0,) = fs.index(bmin[None])
    (r1,), (c1,) = fs.index(bmax[None])
    sub = pts[r0:r1 + 1, c0:c1 + 1].reshape(-1, 2)
    px, py = sub[:, 0:1], sub[:, 1:2]
    ay, by = a[None, :, 1], b[None, :, 1]
    crosses = (ay > py) != (by > py)
    with np.errstate(divide="ignore", invalid="ignore"):
      xint = a[None, :, 0] + (py - ay) * (b[None, :, 0] - a[None, :, 0]) / (by - ay)
    inside = (np.count_nonzero(crosses & (xint > px), axis=1) % 2 == 1)
    block = fs.sector[r0:r1 + 1, c0:c1 + 1].reshape(-1)
    block[inside] = s
    fs.sector[r0:r1 + 1, c0:c1 + 1] = block.reshape(r1 - r0 + 1, c1 - c0 + 1)
  ok = _walkable_sectors(g)
  fs.walkable[...] = (fs.sector >= 0) & ok[np.maximum(fs.sector, 0)]
  # Clearance: walls rasterised at a quarter cell, then a Euclidean distance transform.
  sub = 4
  fine = np.ones((h * sub, w * sub), np.uint8)
  walls = _wall_lines(g)
  for (x0, y0), (x1, y1) in zip(p0[walls], p1[walls]):
    q0 = (int(round((x0 - lo[0]) / cell * sub)), int(round((y0 - lo[1]) / cell * sub)))
    q1 = (int(round((x1 - lo[0]) / cell * sub)), int(round((y1 - lo[1]) / cell * sub)))
    cv2.line(fine, q0, q1, 0, 1)
  dist = cv2.distanceTransform(fine, cv2.DIST_L2, 5) * (cell / sub)
  fs.clearance[...] = dist[sub // 2::sub, sub // 2::sub][:h, :w]
  fs.clearance[~fs.walkable] = 0.0
  return fs


@dataclasses.dataclass(frozen=True)
class RoutePlan:
  """A closed reference loop through a map, sampled every `step` map units of arc length.

  Attributes:
    xy: `float64 [M, 2]` points (map units); the loop closes from `xy[-1]` back to `xy[0]`.
    yaw: `float64 [M]` heading of the loop (radians, counter-clockwise from +x).
    clearance: `float64 [M]` wall clearance at each point (map units).
    step: arc length between samples (map units).
  """
  xy: np.ndarray
  yaw: np.ndarray
  clearance: np.ndarray
  step: float

  @property
  def length_units(self) -> float:
    return len(self.xy) * self.step

  def at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Position `[N, 2]`, heading `[N]` and clearance `[N]` at arc lengths `s` (wrapping)."""
    u = np.mod(np.asarray(s, np.float64) / self.step, len(self.xy))
    i0 = np.floor(u).astype(np.int64) % len(self.xy)
    i1 = (i0 + 1) % len(self.xy)
    f = (u - np.floor(u))[:, None]
    xy = self.xy[i0] * (1 - f) + self.xy[i1] * f
    dyaw = np.angle(np.exp(1j * (self.yaw[i1] - self.yaw[i0])))
    yaw = self.yaw[i0] + f[:, 0] * dyaw
    clr = np.minimum(self.clearance[i0], self.clearance[i1])
    return xy, yaw, clr


def _resample_closed(xy: np.ndarray, step: float) -> np.ndarray:
  closed = np.concatenate([xy, xy[:1]])
  seg = np.linalg.norm(np.diff(closed, axis=0), axis=1)
  keep = np.concatenate([[True], seg[:-1] > 1e-9])
  closed = np.concatenate([xy[keep[:len(xy)]], xy[:1]])
  s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))])
  n = max(int(s[-1] // step), 8)
  t = np.arange(n) * (s[-1] / n)
  return np.stack([np.interp(t, s, closed[:, 0]), np.interp(t, s, closed[:, 1])], -1)


def plan_route(wad: str = "freedoom2", map_name: str = "MAP01", *, seed: int = 0,
               min_clearance_units: float = 40.0, waypoints: int | None = None,
               smooth_units: float = 96.0, step: float = 1.0,
               open_doors: bool = True) -> RoutePlan:
  """Plans a long collision-free loop through a map's open space.

  On a 16-unit grid of cells at least `min_clearance_units` from every wall, the largest
  connected region is covered by far-apart waypoints (geodesic farthest-point sampling); the
  waypoints are ordered into a short closed tour (nearest neighbour, then 2-opt), joined by
  shortest paths whose cost grows near walls (so the route keeps to the middle of rooms and
  corridors), and the joined path is smoothed along its arc length (Gaussian, `smooth_units`;
  less where smoothing would cut a corner closer than one player radius to a wall).

  Args:
    wad, map_name: the map.
    seed: picks the first waypoint (so different seeds give different loops).
    min_clearance_units: least distance from a wall of the grid path (map units).
    waypoints: number of waypoints (default: grows with the free area, 6..24).
    smooth_units: smoothing scale along the path (map units).
    step: arc-length spacing of the returned samples (map units).
    open_doors: plan through the manual doors (rendered open, see `open_doors_wad`).

  Returns:
    The `RoutePlan`.
  """
  g = load_map(wad, map_name, open_doors=open_doors)
  fs = free_space(g)
  free = fs.clearance >= min_clearance_units
  labels, n = ndimage.label(free)
  if n == 0:
    raise ConfigError(wad_path(wad), f"map {map_name} has no open space {min_clearance_units} "
                      "units from the walls; lower min_clearance_units", key="map")
  sizes = np.bincount(labels.ravel())[1:]
  comp = labels == (int(np.argmax(sizes)) + 1)
  rows, cols = np.nonzero(comp)
  ncell = len(rows)
  if ncell < 40:
    raise ConfigError(wad_path(wad), f"map {map_name}: the largest open region has only "
                      f"{ncell} cells; pick another map", key="map")
  node = -np.ones(comp.shape, np.int64)
  node[rows, cols] = np.arange(ncell)
  clr = fs.clearance[rows, cols]
  # Edge cost: length x (1 + penalty near walls), so shortest paths keep to the middle.
  pref = 3.0 * min_clearance_units
  cost = 1.0 + 4.0 * np.clip((pref - clr) / pref, 0.0, 1.0)
  src, dst, wts = [], [], []
  for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):
    r2, c2 = rows + dr, cols + dc
    ok = (r2 >= 0) & (r2 < comp.shape[0]) & (c2 >= 0) & (c2 < comp.shape[1])
    ok[ok] = comp[r2[ok], c2[ok]]
    a, b = np.nonzero(ok)[0], node[r2[ok], c2[ok]]
    src.append(a)
    dst.append(b)
    wts.append(math.hypot(dr, dc) * 0.5 * (cost[a] + cost[b]))
  graph = sparse.coo_matrix((np.concatenate(wts), (np.concatenate(src), np.concatenate(dst))),
                            shape=(ncell, ncell)).tocsr()
  k = waypoints or int(np.clip(ncell // 250, 6, 24))
  rng = np.random.default_rng(seed)
  # Geodesic farthest-point sampling from a random well-cleared start cell.
  good = np.nonzero(clr >= np.percentile(clr, 75))[0]
  picks = [int(rng.choice(good))]
  mind = csgraph.dijkstra(graph, directed=False, indices=picks[0])
  for _ in range(k - 1):
    # Prefer points far from the chosen ones that also lie in the open (clearance weight).
    picks.append(int(np.argmax(np.where(np.isfinite(mind), mind, -1) * np.sqrt(clr))))
    mind = np.minimum(mind, csgraph.dijkstra(graph, directed=False, indices=picks[-1]))
  dist, pred = csgraph.dijkstra(graph, directed=False, indices=picks, return_predecessors=True)
  dmat = dist[:, picks]
  tour = _tsp_tour(dmat)
  path = []
  for i in range(len(tour)):
    a, b = tour[i], tour[(i + 1) % len(tour)]
    seg = [picks[b]]
    while seg[-1] != picks[a]:
      seg.append(int(pred[a, seg[-1]]))
    path.extend(seg[::-1][:-1])
  centres = fs.centres()
  xy = centres[rows[path], cols[path]]
  dense = _resample_closed(xy, 4.0)
  for sigma in (smooth_units, smooth_units / 2, smooth_units / 4, 0.0):
    sm = ndimage.gaussian_filter1d(dense, sigma / 4.0, axis=0, mode="wrap") if sigma else dense
    r, c = fs.index(sm)
    if np.all(fs.clearance[r, c] >= PLAYER_RADIUS_UNITS + 8.0):
      break
  fine = _resample_closed(sm, step)
  tangent = np.roll(fine, -2, axis=0) - np.roll(fine, 2, axis=0)
  yaw = np.arctan2(tangent[:, 1], tangent[:, 0])
  # Start the loop on a straight, open stretch (waypoints are often dead ends, where the loop
  # turns back on itself and the heading is undefined).
  turn = ndimage.maximum_filter1d(np.abs(np.angle(np.exp(1j * np.diff(yaw, append=yaw[:1])))),
                                  129, mode="wrap")
  r, c = fs.index(fine)
  score = fs.clearance[r, c] - 1e3 * (turn > np.deg2rad(3.0))
  start = int(np.argmax(score))
  fine, yaw = np.roll(fine, -start, axis=0), np.roll(yaw, -start)
  r, c = fs.index(fine)
  return RoutePlan(xy=fine, yaw=yaw, clearance=fs.clearance[r, c], step=float(
      np.linalg.norm(np.diff(np.concatenate([fine, fine[:1]]), axis=0), axis=1).mean()))


def _tsp_tour(d: np.ndarray) -> list[int]:
  """A short closed tour through all nodes of the distance matrix `d [K, K]`."""
  k = len(d)
  tour, left = [0], set(range(1, k))
  while left:
    nxt = min(left, key=lambda j: d[tour[-1], j])
    tour.append(nxt)
    left.remove(nxt)
  improved = True
  while improved:
    improved = False
    for i in range(1, k - 1):
      for j in range(i + 1, k):
        a, b, c, e = tour[i - 1], tour[i], tour[j], tour[(j + 1) % k]
        if d[a, c] + d[b, e] < d[a, b] + d[c, e] - 1e-9:
          tour[i:j + 1] = tour[i:j + 1][::-1]
          improved = True
  return tour


# ---------------------------------------------------------------------------------------------
# Runs and conditions


@dataclasses.dataclass(frozen=True)
class Conditions:
  """The conditions of one traversal.

  Attributes:
    monsters: Doom's own monsters on the map, walking about and chasing the (invulnerable)
      player; off renders the map with `-nomonsters`.
    brightness: gain on the linear image (1 = unchanged, <1 darker).
    gamma: exponent on the image in [0, 1] after the gain (>1 darkens the shadows).
    color: per-channel RGB gains (a colour cast, e.g. warm evening light).
    fog_m: visibility distance of fog in metres (None: no fog); uses the depth buffer.
    fog_color: RGB colour the fog fades to.
    noise_std: standard deviation of Gaussian sensor noise, in 8-bit levels.
  """
  monsters: bool = False
  brightness: float = 1.0
  gamma: float = 1.0
  color: tuple[float, float, float] = (1.0, 1.0, 1.0)
  fog_m: float | None = None
  fog_color: tuple[float, float, float] = (128.0, 128.0, 128.0)
  noise_std: float = 0.0

  @property
  def photometric(self) -> bool:
    return (self.brightness != 1.0 or self.gamma != 1.0 or tuple(self.color) != (1, 1, 1)
            or self.fog_m is not None or self.noise_std > 0)

  def apply(self, rgb: np.ndarray, depth_m: np.ndarray | None,
            rng: np.random.Generator) -> np.ndarray:
    """Applies the photometric change to `uint8 [H, W, 3]` RGB (depth `[H, W]` m for fog).

    Gain, colour and gamma act on each 8-bit value alone, so they are one lookup table a
    channel; fog blends towards `fog_color` by `exp(-depth / fog_m)`; noise is added last.
    """
    if not self.photometric:
      return rgb
    img = cv2.LUT(np.ascontiguousarray(rgb), _tone_lut(self.brightness, self.gamma,
                                                       tuple(self.color)))
    if self.fog_m is None and self.noise_std <= 0:
      return img
    out = img.astype(np.float32)
    if self.fog_m is not None:
      if depth_m is None:
        raise ValueError("fog needs the depth buffer")
      # Exponential fog: the fraction of the scene's light that survives the distance.
      keep = np.exp(np.where(depth_m > 0, depth_m, np.float32(1e3))
                    * np.float32(-1.0 / self.fog_m)).astype(np.float32)
      fog = np.empty_like(out)
      fog[...] = np.asarray(self.fog_color, np.float32)
      out = cv2.blendLinear(out, fog, keep, np.float32(1.0) - keep)
    if self.noise_std > 0:
      out += _noise(rng, out.shape, self.noise_std)
    np.rint(out, out=out)
    np.clip(out, 0, 255, out=out)
    return out.astype(np.uint8)

  def as_dict(self) -> dict:
    return dataclasses.asdict(self)


@functools.lru_cache(maxsize=16)
def _tone_lut(brightness: float, gamma: float, color: tuple[float, float, float]) -> np.ndarray:
  """`uint8 [1, 256, 3]` table: 255 (min(1, v c b / 255))^gamma for each channel gain c."""
  v = np.arange(256, dtype=np.float64)[:, None] * (np.asarray(color) * brightness)[None, :]
  out = 255.0 * np.power(np.clip(v / 255.0, 0.0, 1.0), gamma)
  return np.clip(np.rint(out), 0, 255).astype(np.uint8)[None]


@functools.lru_cache(maxsize=4)
def _noise_field(shape: tuple[int, ...]) -> np.ndarray:
  """A fixed `float32 [2H, 2W, C]` field of unit Gaussian noise (drawn once per frame size)."""
  h, w = shape[:2]
  return np.random.default_rng(list(shape)).standard_normal((2 * h, 2 * w) + tuple(shape[2:]),
                                                            dtype=np.float32)


def _noise(rng: np.random.Generator, shape: tuple[int, ...], std: float) -> np.ndarray:
  """`float32 shape` i.i.d.-looking Gaussian noise of standard deviation `std`.

  A random window of a fixed field, with a random sign: a fresh draw per pixel costs more
  than the rest of rendering at 512x384, and a window moved at random from frame to frame
  leaves no fixed pattern for odometry to lock onto.
  """
  field = _noise_field(tuple(shape))
  h, w = shape[:2]
  dy, dx, sign = rng.integers(0, h + 1), rng.integers(0, w + 1), rng.integers(0, 2)
  return field[dy:dy + h, dx:dx + w] * np.float32(std if sign else -std)


_DUSK = dict(brightness=0.6, gamma=1.2, color=(1.1, 0.95, 0.75), fog_m=20.0,
             fog_color=(70.0, 70.0, 80.0), noise_std=4.0)

CONDITIONS: dict[str, Conditions] = {
    "clean": Conditions(),
    "monsters": Conditions(monsters=True),
    "light": Conditions(**_DUSK),
    "both": Conditions(monsters=True, **_DUSK),
}
"""Named query-run conditions: unchanged, with monsters, with dusk light and fog, both."""


@dataclasses.dataclass(frozen=True)
class RunSpec:
  """How one traversal moves along the route.

  Attributes:
    speed_mps: mean walking speed (m/s).
    tics_per_frame: game tics between frames (35 tics = 1 s; at least `SETTLE_TICS`).
    speed_jitter: relative standard deviation of the smooth speed variation.
    lateral_std_m: standard deviation of the smooth sideways offset from the loop (m).
    heading_std_deg: standard deviation of the smooth heading jitter (degrees).
    correlation_m: length over which offset, heading jitter and speed stay correlated (m).
  """
  speed_mps: float
  tics_per_frame: int
  speed_jitter: float = 0.0
  lateral_std_m: float = 0.0
  heading_std_deg: float = 0.0
  correlation_m: float = 3.0

  @property
  def spacing_m(self) -> float:
    """Mean distance between frames (m)."""
    return self.speed_mps * self.tics_per_frame / TICRATE


# Mapping run: steady along the centre line, 0.26 m between frames. Query run: slower and
# unsteady, 0.19 m between frames, wandering up to about a metre off the line.
MAP_RUN = RunSpec(speed_mps=1.5, tics_per_frame=6)
QUERY_RUN = RunSpec(speed_mps=1.3, tics_per_frame=5, speed_jitter=0.15, lateral_std_m=0.35,
                    heading_std_deg=6.0, correlation_m=3.0)

# Training runs (`train_run_1..N`): each draws how it moves and what it sees from these ranges
# (uniform), which cover the mapping run's values and the query run's (in brackets). Motion:
TRAIN_STEP_M = (0.15, 0.30)  # frame spacing (map 0.257 m, query 0.186 m)
TRAIN_TICS_PER_FRAME = (5, 6)  # (map 6, query 5)
TRAIN_SPEED_JITTER = (0.0, 0.2)  # (map 0, query 0.15)
TRAIN_LATERAL_STD_M = (0.0, 0.5)  # (map 0, query 0.35 m)
TRAIN_HEADING_STD_DEG = (0.0, 8.0)  # (map 0, query 6 deg)
# Conditions ("random"): light, fog, noise and monsters are each on with probability
# `TRAIN_ASPECT_P`, else as in `clean`; when on, drawn from (clean, dusk = `both`):
TRAIN_ASPECT_P = 0.5
TRAIN_BRIGHTNESS = (0.5, 1.0)  # (1, 0.6)
TRAIN_GAMMA = (1.0, 1.3)  # (1, 1.2)
TRAIN_WARMTH = (-0.5, 1.0)  # colour cast, from cool (< 0) through none (0) to dusk's (1)
TRAIN_FOG_M = (15.0, 40.0)  # (none, 20 m)
TRAIN_FOG_LEVEL = (60.0, 140.0)  # grey level of the fog, a little bluer (70)
TRAIN_NOISE_STD = (0.0, 6.0)  # (0, 4)
TRAIN_CONDITIONS = ("random", *CONDITIONS)
"""`train_conditions` names: drawn per run (`"random"`), or one of `CONDITIONS` for every run."""


def train_run_name(index: int) -> str:
  """The traversal name of the `index`-th training run (from 1): `"train_run_<index>"`."""
  return f"{route_lib.TRAIN_RUN_PREFIX}{int(index)}"


def train_run_seed(seed: int, index: int) -> int:
  """The seed of training run `index` of a route rendered with `seed` (31 bits).

  Its own stream (`SeedSequence([seed, 3, index])`), apart from the streams `[seed, 1]` and
  `[seed, 2]` of the mapping and query runs' trajectories: no training run walks the query
  run's path.
  """
  return int(np.random.SeedSequence([int(seed), 3, int(index)]).generate_state(1)[0] >> 1)


def _draw(rng: np.random.Generator, lo_hi: tuple[float, float], digits: int = 4) -> float:
  return round(float(rng.uniform(*lo_hi)), digits)


def train_run_settings(seed: int, index: int,
                       conditions="random") -> tuple[int, RunSpec, Conditions]:
  """`(run seed, RunSpec, Conditions)` of training run `index` (from 1) of a route.

  The motion is drawn from the `TRAIN_*` ranges; the conditions too for `"random"`, else they
  are `conditions` (a name of `CONDITIONS` or a `Conditions`) for every run. The values are
  rounded to 4 digits, so that `route.json` records exactly what is rendered.

  >>> s, spec, cond = train_run_settings(0, 1)
  >>> s == train_run_settings(0, 1)[0] != train_run_settings(0, 2)[0]
  True
  >>> 0.15 <= round(spec.spacing_m, 3) <= 0.30, spec.lateral_std_m <= 0.5
  (True, True)
  """
  fixed = None if conditions == "random" else _resolve_train_conditions(conditions)
  run_seed = train_run_seed(seed, index)
  rng = np.random.default_rng([run_seed, 0])
  tics = int(rng.integers(TRAIN_TICS_PER_FRAME[0], TRAIN_TICS_PER_FRAME[1] + 1))
  step_m = float(rng.uniform(*TRAIN_STEP_M))
  spec = RunSpec(speed_mps=round(step_m * TICRATE / tics, 4), tics_per_frame=tics,
                 speed_jitter=_draw(rng, TRAIN_SPEED_JITTER),
                 lateral_std_m=_draw(rng, TRAIN_LATERAL_STD_M),
                 heading_std_deg=_draw(rng, TRAIN_HEADING_STD_DEG),
                 correlation_m=QUERY_RUN.correlation_m)
  # The conditions draw from their own stream: a fixed condition leaves the motion as drawn.
  crng = np.random.default_rng([run_seed, 1])
  on = crng.uniform(size=4) < TRAIN_ASPECT_P  # light, fog, noise, monsters
  kw = {}
  if on[0]:
    warmth = float(crng.uniform(*TRAIN_WARMTH))
    kw.update(brightness=_draw(crng, TRAIN_BRIGHTNESS), gamma=_draw(crng, TRAIN_GAMMA),
              color=tuple(round(1.0 + warmth * (c - 1.0), 4) for c in _DUSK["color"]))
  if on[1]:
    level = _draw(crng, TRAIN_FOG_LEVEL, 1)
    kw.update(fog_m=_draw(crng, TRAIN_FOG_M, 2), fog_color=(level, level, level + 10.0))
  if on[2]:
    kw.update(noise_std=_draw(crng, TRAIN_NOISE_STD, 2))
  cond = Conditions(monsters=bool(on[3]), **kw) if fixed is None else fixed
  return run_seed, spec, cond


def _smooth_noise(rng: np.random.Generator, n: int, corr_samples: float) -> np.ndarray:
  """`[n]` zero-mean, unit-variance noise correlated over about `corr_samples` samples."""
  pad = int(4 * corr_samples) + 1
  white = rng.standard_normal(n + 2 * pad)
  sm = ndimage.gaussian_filter1d(white, max(corr_samples, 1e-3), mode="nearest")[pad:pad + n]
  # Normalise by the filter's gain on white noise so the std is ~1 whatever the length.
  k = np.exp(-0.5 * (np.arange(-pad, pad + 1) / max(corr_samples, 1e-3)) ** 2)
  k /= k.sum()
  return sm / np.sqrt(np.sum(k * k))


MAX_TURN_DEG_PER_S = 120.0  # a walker turns at most this fast; faster turns happen in place


def run_trajectory(plan: RoutePlan, spec: RunSpec, length_units: float,
                   rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
  """Commanded poses of one run along the first `length_units` of the loop.

  The walker advances by its (smoothly varying) speed each frame and looks along its path
  plus a smooth heading jitter. Where the heading would change faster than
  `MAX_TURN_DEG_PER_S` (a dead end, where the loop turns back on itself) it stops and turns in
  place, so no two frames are more than one frame's worth of turning apart.

  Returns:
    `(poses [N, 3], arc [N])`: `(x_units, y_units, yaw_rad)` to send the player to and the
    arc length (units) of each frame along the loop.
  """
  dt = spec.tics_per_frame / TICRATE
  v = spec.speed_mps / METRES_PER_UNIT
  corr_units = spec.correlation_m / METRES_PER_UNIT
  # Offsets live on a dense arc-length grid (1 unit) so they are smooth in space, then the
  # frames sample them: the walker's path is the loop displaced along its normal.
  grid = np.arange(0.0, length_units + 8.0, 1.0)
  lat = spec.lateral_std_m / METRES_PER_UNIT * _smooth_noise(rng, len(grid), corr_units)
  head = np.deg2rad(spec.heading_std_deg) * _smooth_noise(rng, len(grid), corr_units)
  pxy, pyaw, pclr = plan.at(grid)
  # Room to the side: the wall clearance, and the radius of curvature (an offset beyond it
  # folds the displaced path over itself, as at a dead end where the loop turns back).
  curv = np.abs(np.gradient(np.unwrap(pyaw)))
  curv = ndimage.maximum_filter1d(ndimage.gaussian_filter1d(curv, 4.0), 65)
  room = np.minimum(np.maximum(pclr - PLAYER_RADIUS_UNITS - 8.0, 0.0), 0.5 / (curv + 1e-9))
  room = ndimage.minimum_filter1d(room, 33)
  lat = np.clip(lat, -room, room)
  # Sideways room changes quickly at doorways: smooth the clipped offset again (1 m).
  lat = np.clip(ndimage.gaussian_filter1d(lat, 32.0, mode="nearest"), -room, room)
  normal = np.stack([-np.sin(pyaw), np.cos(pyaw)], -1)
  path = pxy + lat[:, None] * normal
  d = np.gradient(path, axis=0)
  yaw_s = np.unwrap(np.arctan2(d[:, 1], d[:, 0])) + head
  n_est = int(length_units / (v * dt)) + 8
  speed = v * (1.0 + spec.speed_jitter * _smooth_noise(rng, 4 * n_est, corr_units / (v * dt)))
  speed = np.maximum(speed, 0.3 * v)
  max_turn = np.deg2rad(MAX_TURN_DEG_PER_S) * dt
  s, yaw, k = 0.0, float(yaw_s[0]), 0
  out_s, out_yaw = [], []
  while s <= length_units + 1e-9 and k < len(speed):
    out_s.append(s)
    out_yaw.append(yaw)
    nxt = s + speed[k] * dt
    k += 1
    want = float(np.interp(min(nxt, grid[-1]), grid, yaw_s))
    diff = math.remainder(want - yaw, 2 * math.pi)
    if abs(diff) > max_turn:
      yaw += math.copysign(max_turn, diff)  # turn in place this frame
    else:
      s, yaw = nxt, yaw + diff
  out_s = np.asarray(out_s)
  x = np.interp(out_s, grid, path[:, 0])
  y = np.interp(out_s, grid, path[:, 1])
  th = np.angle(np.exp(1j * np.asarray(out_yaw)))
  return np.stack([x, y, th], -1), out_s


# ---------------------------------------------------------------------------------------------
# The engine


def doom_intrinsics(width: int, height: int) -> dict:
  """Pinhole intrinsics of a `width x height` ViZDoom frame (90 deg HFOV, 1.2x tall pixels).

  >>> doom_intrinsics(128, 96)
  {'fx': 64.0, 'fy': 76.8, 'cx': 63.5, 'cy': 47.5, 'width': 128, 'height': 96}
  """
  fx = width / 2.0 / math.tan(math.radians(HFOV_DEG) / 2.0)
  return {"fx": round(fx, 9), "fy": round(fx * PIXEL_ASPECT, 9), "cx": (width - 1) / 2.0,
          "cy": (height - 1) / 2.0, "width": int(width), "height": int(height)}


def _parse_size(size) -> tuple[int, int]:
  if isinstance(size, str):
    try:
      w, h = (int(v) for v in size.lower().split("x"))
    except ValueError:
      raise ConfigError(None, f"size {size!r} is not WIDTHxHEIGHT (e.g. 128x96)",
                        key="size") from None
  else:
    w, h = (int(v) for v in size)
  if w < 8 or h < 6 or w * 3 != h * 4:
    raise ConfigError(None, f"size {w}x{h}: ViZDoom frames are 4:3 (e.g. 64x48, 128x96, "
                      "160x120, 320x240)", key="size")
  if w > _RESOLUTIONS_4_3[-1][0]:
    raise ConfigError(None, f"size {w}x{h} is larger than the largest engine resolution "
                      f"{_RESOLUTIONS_4_3[-1][0]}x{_RESOLUTIONS_4_3[-1][1]}", key="size")
  return w, h


def _engine_resolution(w: int) -> tuple[int, int]:
  return next(r for r in _RESOLUTIONS_4_3 if r[0] >= w)


def depth_to_metres(level: np.ndarray) -> np.ndarray:
  """8-bit ViZDoom depth levels `[H, W]` -> planar depth in metres (0 where unreliable)."""
  level = np.asarray(level, np.float32)
  z = (DEPTH_SCALE_UNITS * level + DEPTH_OFFSET_UNITS) * METRES_PER_UNIT
  return np.where(level <= DEPTH_MAX_LEVEL, z, 0.0).astype(np.float32)


@dataclasses.dataclass(frozen=True)
class Capture:
  """One frame from the engine, with the pose the engine reports for it.

  Attributes:
    rgb: `uint8 [H, W, 3]`.
    depth_m: `float32 [H, W]` planar depth (m; 0 = unknown) when the depth buffer is on.
    pose_units: `(x, y, angle_deg)` as reported (map units, degrees counter-clockwise).
    z_units: the player's feet height; view_height_units: eye above the feet;
      camera_z_units: the height the frame is rendered from (feet + eye height unless a low
      ceiling clips it).
    tic: the engine's episode time in tics.
    monsters_visible: number of monsters in the frame (None when monsters are off).
  """
  rgb: np.ndarray
  depth_m: np.ndarray | None
  pose_units: tuple[float, float, float]
  z_units: float
  view_height_units: float
  camera_z_units: float
  tic: int
  monsters_visible: int | None


_ENGINE_LOCK = threading.Lock()
_STOP_SIGNALS = {signal.SIGINT, signal.SIGTERM}


class DoomCamera:
  """A ViZDoom game used as a camera that is teleported from pose to pose.

  Args:
    wad, map_name: the map.
    size: `(width, height)` of the returned frames (4:3).
    depth: also return the depth buffer (metres).
    monsters: spawn the map's monsters (seeded; the player is invulnerable).
    seed: the engine's random seed (monster behaviour).
    skill: Doom skill 1..5 (more monsters at 4 and 5).
    open_doors: load the map with its manual doors open for good (`open_doors_wad`).
  """

  def __init__(self, wad: str = "freedoom2", map_name: str = "MAP01", *, size=(128, 96),
               depth: bool = False, monsters: bool = False, seed: int = 0, skill: int = 4,
               open_doors: bool = False):
    import vizdoom as vzd

    self.size = _parse_size(size)
    self.map_name = _check_map(wad, map_name)
    self.depth = depth
    self.monsters = monsters
    self._res = _engine_resolution(self.size[0])
    g = vzd.DoomGame()
    g.set_doom_game_path(os.fspath(wad_path(wad)))
    if open_doors:
      g.set_doom_scenario_path(os.fspath(open_doors_wad(wad, self.map_name)))
    g.set_doom_map(self.map_name)
    # The engine writes its settings file where it is told: keep it out of the caller's cwd.
    g.set_doom_config_path(os.path.join(tempfile.gettempdir(), f"jtopo_vizdoom_{os.getpid()}.ini"))
    g.set_doom_skill(int(skill))
    g.set_screen_resolution(getattr(vzd.ScreenResolution, f"RES_{self._res[0]}X{self._res[1]}"))
    g.set_screen_format(vzd.ScreenFormat.RGB24)
    g.set_window_visible(False)
    g.set_sound_enabled(False)
    g.set_mode(vzd.Mode.PLAYER)
    # A camera, not a player: no weapon, HUD, messages or damage/pickup flashes in the image.
    for what in ("hud", "minimal_hud", "weapon", "crosshair", "messages", "screen_flashes"):
      getattr(g, f"set_render_{what}")(False)
    g.set_depth_buffer_enabled(bool(depth))
    g.set_labels_buffer_enabled(bool(monsters))
    g.set_automap_buffer_enabled(False)
    g.set_objects_info_enabled(False)
    g.set_sectors_info_enabled(False)
    g.set_available_buttons([vzd.Button.TURN_LEFT_RIGHT_DELTA])
    gv = vzd.GameVariable
    self._vars = [gv.POSITION_X, gv.POSITION_Y, gv.POSITION_Z, gv.ANGLE, gv.VIEW_HEIGHT,
                  gv.CAMERA_POSITION_Z]
    g.set_available_game_variables(self._vars)
    g.set_episode_timeout(0)
    # Infinitely tall actors (Doom's original rule): a camera sent onto a monster stays on the
    # floor instead of landing on its head.
    g.add_game_args("+sv_cheats 1 +compat_nopassover 1" + ("" if monsters else " -nomonsters"))
    g.set_seed(int(seed) % (2 ** 31))
    # The engine process inherits the signal mask of the thread that starts it: with SIGINT
    # and SIGTERM blocked there, a Ctrl-C (sent to the whole process group) or a SIGTERM
    # reaches only Python, which stops rendering and closes the engine, instead of killing
    # the engine under a running render. A signal arriving meanwhile waits for the unblock.
    with _ENGINE_LOCK:  # two engines starting at once in one process deadlock
      mask = signal.pthread_sigmask(signal.SIG_BLOCK, _STOP_SIGNALS)
      try:
        g.init()
      finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)
    if monsters:
      g.send_game_command("god")  # monsters shoot at the camera; it must not die or flinch
    self.game = g
    # The engine ignores turn input for the first few tics of an episode: nudge until a turn
    # registers, so the first frame's heading is right the first time.
    g.advance_action(1)
    a0 = float(g.get_state().game_variables[3])
    for _ in range(16):
      g.set_action([-1.0])
      g.advance_action(1)
      if float(g.get_state().game_variables[3]) != a0:
        break
    g.set_action([0.0])
    self._angle = float(g.get_state().game_variables[3])

  def close(self):
    with _ENGINE_LOCK:
      self.game.close()

  def __enter__(self):
    return self

  def __exit__(self, *_):
    self.close()

  def _turn_to(self, angle_deg: float, tics: int):
    delta = (angle_deg - self._angle + 180.0) % 360.0 - 180.0
    # TURN_LEFT_RIGHT_DELTA turns right for positive values; Doom angles grow to the left.
    # The turn is spread over the tics so that one engine call advances the whole frame
    # (each call is a round trip to the engine process; under CPU contention they dominate).
    self.game.set_action([-delta / tics])
    self.game.advance_action(tics)
    self.game.set_action([0.0])

  def capture(self, x_units: int, y_units: int, angle_deg: float,
              tics: int = SETTLE_TICS) -> Capture:
    """Warps to `(x, y)` (whole map units), turns to `angle_deg` and grabs a frame.

    Advances `max(tics, SETTLE_TICS)` tics so the eye height has settled. The returned pose
    is what the engine reports; check it with `pose_error` before using the frame.
    """
    self.game.send_game_command(f"warp {int(x_units)} {int(y_units)}")
    self._turn_to(angle_deg, max(int(tics), SETTLE_TICS))
    return self._grab()

  def settle(self, tics: int = SETTLE_TICS) -> Capture:
    """Lets `tics` more tics pass where the camera is (e.g. the eye rising after a step)."""
    self.game.advance_action(int(tics))
    return self._grab()

  def _grab(self) -> Capture:
    g = self.game
    st = g.get_state()
    if st is None:
      raise RuntimeError("the ViZDoom episode ended unexpectedly")
    x, y, z, a, vh, cz = (float(v) for v in st.game_variables)
    self._angle = a
    rgb = st.screen_buffer
    dep = st.depth_buffer if self.depth else None
    monsters = None
    if self.monsters:
      monsters = sum(1 for lab in st.labels if _is_monster(lab.object_name))
    w, h = self.size
    if (w, h) != self._res:
      rgb = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)
      if dep is not None:
        # Nearest neighbour: averaging depth across an edge invents surfaces.
        dep = cv2.resize(dep, (w, h), interpolation=cv2.INTER_NEAREST)
    return Capture(rgb=np.ascontiguousarray(rgb),
                   depth_m=None if dep is None else depth_to_metres(dep),
                   pose_units=(x, y, a), z_units=z, view_height_units=vh, camera_z_units=cz,
                   tic=int(g.get_episode_time()), monsters_visible=monsters)

  @property
  def kills(self) -> int:
    """Monsters killed so far (a teleport onto a monster kills it)."""
    import vizdoom as vzd

    return int(self.game.get_game_variable(vzd.GameVariable.KILLCOUNT))


def floors_under(geom: MapGeometry, fs: FreeSpace, x_units: float, y_units: float) -> list:
  """Floor heights (units) of the sectors within one player radius of `(x, y)`.

  Doom rests the player on the highest floor its bounding box touches, so near a step any
  of these is a correct height; anything else (a lift, a door) is not.
  """
  rad = PLAYER_RADIUS_UNITS + fs.cell
  r, c = fs.index(np.array([[x_units - rad, y_units - rad], [x_units + rad, y_units + rad]]))
  secs = np.unique(fs.sector[r[0]:r[1] + 1, c[0]:c[1] + 1])
  return geom.floor[secs[secs >= 0]].tolist()


# Doom and Freedoom monster class names as the engine labels them.
_MONSTERS = frozenset("""Zombieman ShotgunGuy ChaingunGuy DoomImp Demon Spectre LostSoul
Cacodemon HellKnight BaronOfHell Arachnotron PainElemental Revenant Fatso Archvile Cyberdemon
SpiderMastermind WolfensteinSS CommanderKeen""".split())


def _is_monster(name: str) -> bool:
  return name in _MONSTERS


def pose_error(cap: Capture, target_units: tuple[int, int, float],
               floors_units: Sequence[float] | None = None) -> str | None:
  """Why a capture is not where it was sent (None when it is).

  Checks the reported position against the (whole-unit) target, the heading within 0.05
  degrees, the eye height (41 units: not still rising after the warp or a step; the camera not
  clipped by a closing door or a crusher), and that the
  feet rest on one of `floors_units`, the floors of the sectors under the player's radius (a
  lift or door in motion puts them elsewhere).
  """
  x, y, a = cap.pose_units
  tx, ty, ta = target_units
  if abs(x - tx) > 0.01 or abs(y - ty) > 0.01:
    return f"camera at ({x:.2f}, {y:.2f}) instead of ({tx}, {ty})"
  if abs((a - ta + 180.0) % 360.0 - 180.0) > 0.05:
    return f"heading {a:.3f} deg instead of {ta:.3f}"
  if abs(cap.view_height_units - EYE_HEIGHT_UNITS) > 0.01:
    return f"eye height {cap.view_height_units:.1f} units instead of {EYE_HEIGHT_UNITS}"
  if abs(cap.camera_z_units - cap.z_units - EYE_HEIGHT_UNITS) > 0.5:
    return (f"camera at z={cap.camera_z_units:.1f}, not {EYE_HEIGHT_UNITS} above the feet "
            f"(z={cap.z_units:.1f}): a low ceiling?")
  if floors_units is not None and not np.any(np.abs(np.asarray(floors_units) - cap.z_units)
                                             < 0.01):
    return (f"feet at z={cap.z_units:.1f}, not on a floor under the player "
            f"({sorted(set(float(f) for f in floors_units))})")
  return None


# ---------------------------------------------------------------------------------------------
# Making routes


def _resolve_conditions(c) -> Conditions:
  if isinstance(c, Conditions):
    return c
  if isinstance(c, dict):
    return Conditions(**c)
  if c not in CONDITIONS:
    raise ConfigError(None, f"unknown conditions {c!r}; valid names: {', '.join(CONDITIONS)}",
                      key="conditions")
  return CONDITIONS[c]


def _resolve_train_conditions(c):
  """`"random"`, or the `Conditions` of a name of `CONDITIONS` (or of a `Conditions`)."""
  if isinstance(c, str) and c not in TRAIN_CONDITIONS:
    raise ConfigError(None, f"unknown train conditions {c!r}; valid names: "
                      f"{', '.join(TRAIN_CONDITIONS)}", key="train_conditions")
  return c if c == "random" else _resolve_conditions(c)


def _check_train_runs(train_runs) -> int:
  if (isinstance(train_runs, bool) or not isinstance(train_runs, (int, np.integer))
      or train_runs < 0):
    raise ConfigError(None, f"train_runs={train_runs}: must be a non-negative integer",
                      key="train_runs")
  return int(train_runs)


def _render_run(t: route_lib.TraversalWriter, *, wad: str, map_name: str,
                geom: MapGeometry, fs: FreeSpace, poses_units: np.ndarray, spec: RunSpec,
                cond: Conditions, size, depth: bool, seed: int, bar,
                open_doors: bool, stop: threading.Event) -> dict:
  """Renders one traversal into `t` (own engine, own RNG); returns its route.json stats."""
  rng = np.random.default_rng([seed, 7])
  # One writer thread: PNG encoding and file writes overlap with the engine's rendering.
  pool = concurrent.futures.ThreadPoolExecutor(max_workers=1)
  pending: list[concurrent.futures.Future] = []
  stats = {"commanded_frames": int(len(poses_units)), "refused_frames": 0,
           "refusals": [], "frames_with_monsters": 0, "monsters_visible_mean": 0.0}
  visible = []
  need_depth = depth or cond.fog_m is not None
  t0 = None
  try:
    with DoomCamera(wad, map_name, size=size, depth=need_depth, monsters=cond.monsters,
                    seed=seed, open_doors=open_doors) as cam:
      for k, (x, y, yaw) in enumerate(poses_units):
        if stop.is_set():  # the other run failed or the user interrupted: give up quietly
          return stats
        target = (int(round(x)), int(round(y)), float(np.rad2deg(yaw)))
        floors = floors_under(geom, fs, *target[:2])
        # The first try waits the run's frame interval. A camera still rising after a step
        # is given more time where it is; one pushed away (a monster) is sent again.
        cap = cam.capture(*target, tics=spec.tics_per_frame)
        reason = pose_error(cap, target, floors)
        for _ in range(_RETRIES):
          if reason is None:
            break
          if reason.startswith("camera at") or reason.startswith("heading"):
            cap = cam.capture(*target)
          else:
            cap = cam.settle()
          reason = pose_error(cap, target, floors)
        if bar is not None:
          bar.update(1)
        if reason is not None:
          stats["refused_frames"] += 1
          if len(stats["refusals"]) < 20:
            stats["refusals"].append({"commanded_index": k, "reason": reason})
          continue
        if t0 is None:
          t0 = cap.tic
        rgb = cond.apply(cap.rgb, cap.depth_m, rng)
        xu, yu, au = cap.pose_units
        pose = (xu * METRES_PER_UNIT, yu * METRES_PER_UNIT,
                float(np.angle(np.exp(1j * np.deg2rad(au)))))
        if cap.monsters_visible is not None:
          visible.append(cap.monsters_visible)
        pending.append(pool.submit(t.add, rgb, pose, (cap.tic - t0) / TICRATE,
                                   cap.depth_m if depth else None))
        if len(pending) > 64:
          pending.pop(0).result()
      kills = cam.kills
    for f in pending:
      f.result()
  except Exception:
    if stop.is_set():  # interrupted or the other run failed: the caller reports why
      return stats
    raise
  finally:
    pool.shutdown(wait=True)
  if len(t) == 0:
    raise RouteError(t.root, f"every one of the {len(poses_units)} frames was refused: "
                     f"{stats['refusals'][:1]}")
  t.close()
  stats["frames"] = len(t)
  if visible:
    stats["frames_with_monsters"] = int(np.count_nonzero(visible))
    stats["monsters_visible_mean"] = round(float(np.mean(visible)), 4)
    stats["monsters_killed_by_teleport"] = kills
  return stats


def make_route(out_dir, *, wad: str = "freedoom2", map_name: str = "MAP01",
               frames: int | None = None, length_m: float | None = None, size=(128, 96),
               depth: bool = False, seed: int = 0, query_conditions="both",
               map_conditions="clean", map_run: RunSpec = MAP_RUN,
               query_run: RunSpec = QUERY_RUN, open_doors: bool = True,
               train_runs: int = 0, train_conditions="random",
               overwrite: bool = False, progress: bool = True) -> route_lib.Route:
  """Renders a route folder with a `map_run` and a `query_run` of one loop through a map.

  With `train_runs=N`, also N training runs `train_run_1..N` of the mapping run's stretch of
  the loop, each with its own seed (`train_run_seed`) and the speed, wandering and conditions
  drawn from it (`train_run_settings`). The mapping and query runs do not depend on them:
  they are the same files with or without training runs.

  Args:
    out_dir: the route folder to write.
    wad, map_name: the map (`map_names(wad)` lists them; see `BRIGHT_MAPS`, `DARK_MAPS`).
    frames: frames of the mapping run (the query run covers the same stretch of the loop
      with its own spacing). Mutually exclusive with `length_m`.
    length_m: length of the route in metres (laps of the loop repeat beyond one lap).
      Default (neither given): one lap.
    size: `(width, height)` or `"WxH"`, 4:3.
    depth: write `depth/` (16-bit millimetres) for both runs.
    seed: seeds the plan, the query run's wandering, noise and monster behaviour: the same
      seed and settings give byte-identical folders.
    query_conditions, map_conditions: a name of `CONDITIONS` or a `Conditions`.
    map_run, query_run: how each run moves (`MAP_RUN`, `QUERY_RUN`).
    train_runs: the number of training runs (0: none).
    train_conditions: `"random"` (drawn per run) or a name of `CONDITIONS` (or a
      `Conditions`) for every training run; see `TRAIN_CONDITIONS`.
    open_doors: render the map with its manual doors open for good (`open_doors_wad`), so
      the route can pass between rooms; False renders the map as shipped.
    overwrite: replace an existing route folder. The new route is rendered beside it and
      swapped in when complete, so an interrupted or failed rendering keeps the old one.
    progress: show a tqdm progress bar.

  Returns:
    The opened `Route`.

  Raises:
    ConfigError, RouteError: before any rendering, for a bad setting or an `out_dir` that
      cannot be written (a file, a folder that is not a route, an existing route without
      `overwrite`).
    KeyboardInterrupt: when interrupted. A fresh folder is left marked incomplete
      (`Route.open` refuses it); with `overwrite`, the old route is left unchanged.
  """
  if frames is not None and length_m is not None:
    raise ConfigError(None, "give frames or length_m, not both", key="frames")
  if frames is not None and int(frames) < 2:
    raise ConfigError(None, f"frames={frames}: a route needs at least 2 frames", key="frames")
  if length_m is not None and not (math.isfinite(float(length_m)) and float(length_m) > 0):
    raise ConfigError(None, f"length_m={length_m} must be positive and finite", key="length_m")
  if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
    raise ConfigError(None, f"seed={seed}: must be a non-negative integer", key="seed")
  train_runs = _check_train_runs(train_runs)
  tc = _resolve_train_conditions(train_conditions)
  out_dir = pathlib.Path(out_dir).absolute()
  replacing = _check_out_dir(out_dir, overwrite)
  size = _parse_size(size)
  mc, qc = _resolve_conditions(map_conditions), _resolve_conditions(query_conditions)
  train = [train_run_settings(seed, k, tc) for k in range(1, train_runs + 1)]
  for spec in (map_run, query_run, *(spec for _, spec, _ in train)):
    if spec.tics_per_frame < SETTLE_TICS:
      raise ConfigError(None, f"tics_per_frame={spec.tics_per_frame}: at least {SETTLE_TICS} "
                        "so the camera settles after each teleport", key="tics_per_frame")
  map_name = _check_map(wad, map_name)
  geom = load_map(wad, map_name, open_doors=open_doors)
  fs = free_space(geom)
  plan = plan_route(wad, map_name, seed=seed, open_doors=open_doors)
  if frames is not None:
    length_units = (int(frames) - 1) * map_run.spacing_m / METRES_PER_UNIT
  elif length_m is not None:
    length_units = float(length_m) / METRES_PER_UNIT
  else:
    length_units = plan.length_units
  map_poses, _ = run_trajectory(plan, map_run, length_units, np.random.default_rng([seed, 1]))
  if frames is not None:
    map_poses = map_poses[:int(frames)]
  query_poses, _ = run_trajectory(plan, query_run, length_units,
                                  np.random.default_rng([seed, 2]))
  # (name, commanded poses, spec, conditions, render seed) of every run, in route.json order.
  # The mapping and query runs render with seeds 2 seed and 2 seed + 1.
  runs = [("map_run", map_poses, map_run, mc, int(seed) * 2),
          ("query_run", query_poses, query_run, qc, int(seed) * 2 + 1)]
  for k, (run_seed, spec, cond) in enumerate(train, 1):
    poses, _ = run_trajectory(plan, spec, length_units, np.random.default_rng([run_seed, 2]))
    runs.append((train_run_name(k), poses, spec, cond, run_seed))
  meta = {
      "renderer": {"name": "jtopo.data.vizdoom", "version": RENDERER_VERSION,
                   "wad": str(wad), "map": map_name, "seed": int(seed),
                   "open_doors": bool(open_doors),
                   "size": list(size), "depth": bool(depth),
                   "loop_length_m": round(plan.length_units * METRES_PER_UNIT, 3),
                   "route_length_m": round(length_units * METRES_PER_UNIT, 3),
                   "eye_height_m": EYE_HEIGHT_UNITS * METRES_PER_UNIT,
                   "depth_calibration_units": f"z = {DEPTH_SCALE_UNITS} * D + "
                                              f"{DEPTH_OFFSET_UNITS}, D <= {DEPTH_MAX_LEVEL}"},
      "runs": {"map_run": {"spec": dataclasses.asdict(map_run), "conditions": mc.as_dict()},
               "query_run": {"spec": dataclasses.asdict(query_run),
                             "conditions": qc.as_dict()}},
  }
  if train_runs:
    meta["renderer"].update(train_runs=train_runs, train_conditions=(
        tc if isinstance(tc, str) else tc.as_dict()))
    for name, _, spec, cond, run_seed in runs[2:]:
      meta["runs"][name] = {"seed": run_seed, "spec": dataclasses.asdict(spec),
                            "conditions": cond.as_dict()}
  bar = None
  if progress:
    from tqdm import tqdm

    bar = tqdm(total=sum(len(poses) for _, poses, *_ in runs), unit="frame",
               desc=f"{wad}/{map_name}")
  # An existing route is replaced only once the new one is complete: rendered into a hidden
  # sibling folder (same file system, so the swap is two renames).
  staging = (pathlib.Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.new-", dir=out_dir.parent))
             if replacing else None)
  target = staging if replacing else out_dir
  try:
    writer = route_lib.RouteWriter(
        target, name=f"vizdoom-{wad}-{map_name}-s{seed}", source=f"vizdoom:{wad}/{map_name}",
        metres_per_unit=METRES_PER_UNIT, intrinsics=doom_intrinsics(*size),
        overwrite=overwrite, meta={**meta, "camera_se2": "flu"})
    # The runs are independent (own engine, own seeds): rendered two at a time, one engine
    # process each, so both CPU cores work. The output does not depend on the interleaving.
    tws = [writer.traversal(name, depth=depth) for name, *_ in runs]
    stop = threading.Event()
    with concurrent.futures.ThreadPoolExecutor(max_workers=2) as ex:
      futures = [ex.submit(_render_run, tw, wad=wad, map_name=map_name, geom=geom, fs=fs,
                           poses_units=poses, spec=spec, cond=cond, size=size, depth=depth,
                           seed=run_seed, bar=bar, open_doors=open_doors, stop=stop)
                 for tw, (name, poses, spec, cond, run_seed) in zip(tws, runs)]
      try:
        for (name, *_), f in zip(runs, futures):
          writer.meta["runs"][name]["stats"] = f.result()
      except BaseException:
        stop.set()
        for f in futures:
          f.cancel()  # the runs not started yet
        raise
    writer.finish()
    if replacing:
      _swap_in(staging, out_dir)
  finally:
    if bar is not None:
      bar.close()
    if staging is not None:
      shutil.rmtree(staging, ignore_errors=True)
  return route_lib.Route.open(out_dir)


def _check_out_dir(out_dir: pathlib.Path, overwrite: bool) -> bool:
  """Checks that a route folder can be written at `out_dir`; True if it replaces a route."""
  if out_dir.exists() and not out_dir.is_dir():
    raise RouteError(out_dir, "is a file, not a route folder")
  parent = next(p for p in out_dir.parents if p.exists())
  if not parent.is_dir():
    raise RouteError(out_dir, f"cannot create the route folder: {parent} is a file")
  if not os.access(parent if not out_dir.exists() else out_dir, os.W_OK | os.X_OK):
    raise RouteError(out_dir, "cannot create the route folder: permission denied")
  if not out_dir.exists() or not any(out_dir.iterdir()):
    return False
  if not overwrite:
    raise RouteError(out_dir, "exists and is not empty (pass overwrite=True to replace it)")
  if not (out_dir / route_lib.ROUTE_JSON).exists():
    raise RouteError(out_dir, "refusing to overwrite a folder that is not a route folder")
  if not os.access(out_dir.parent, os.W_OK | os.X_OK):
    raise RouteError(out_dir, f"cannot replace the route: {out_dir.parent} is not writable")
  return True


def _swap_in(new: pathlib.Path, out_dir: pathlib.Path):
  """Replaces the route folder `out_dir` by the complete route folder `new` (a sibling)."""
  old = pathlib.Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.old-", dir=out_dir.parent))
  try:
    os.rename(out_dir, old / "route")
    try:
      os.rename(new, out_dir)
    except BaseException:
      os.rename(old / "route", out_dir)
      raise
  finally:
    shutil.rmtree(old, ignore_errors=True)


def routes_cache_dir() -> pathlib.Path:
  """Where `default_route` keeps rendered routes: `$JTOPO_ROUTES` or ~/.cache/jtopo/routes."""
  env = os.environ.get("JTOPO_ROUTES")
  return pathlib.Path(env) if env else pathlib.Path.home() / ".cache" / "jtopo" / "routes"


def route_key(**settings) -> str:
  """A cache key naming every setting of a rendered route (and the renderer version)."""
  def norm(v):
    if dataclasses.is_dataclass(v):
      return dataclasses.asdict(v)
    if isinstance(v, (tuple, list)):
      return [norm(x) for x in v]
    return v

  blob = json.dumps({k: norm(v) for k, v in sorted(settings.items())} |
                    {"renderer_version": RENDERER_VERSION}, sort_keys=True)
  digest = hashlib.sha256(blob.encode()).hexdigest()[:16]
  return f"{settings.get('wad')}-{settings.get('map_name')}-{digest}"


def default_route(*, wad: str = DEFAULT_MAP[0], map_name: str = DEFAULT_MAP[1],
                  frames: int | None = None,
                  length_m: float | None = None, size=(128, 96), depth: bool = False,
                  seed: int = 0, query_conditions="both", map_conditions="clean",
                  open_doors: bool = True, train_runs: int = 0, train_conditions="random",
                  cache_dir=None, progress: bool = True) -> route_lib.Route:
  """The cached default route: rendered on first use, opened (quickly) afterwards.

  The folder is `<cache_dir>/<route_key(...)>`, the key a hash of every argument, so two
  settings never share a folder (the training runs' settings enter it only when there are
  any, so a route without them keeps its key). Rendering goes to a temporary folder renamed
  into place when complete, so a crash or a second process never leaves a half route under
  the key.
  """
  size = _parse_size(size)
  mc, qc = _resolve_conditions(map_conditions), _resolve_conditions(query_conditions)
  train_runs = _check_train_runs(train_runs)
  tc = _resolve_train_conditions(train_conditions)
  extra = {"train_runs": train_runs, "train_conditions": tc} if train_runs else {}
  key = route_key(wad=str(wad), map_name=str(map_name).upper(), frames=frames,
                  length_m=length_m, size=size, depth=bool(depth), seed=int(seed),
                  query_conditions=qc, map_conditions=mc, open_doors=bool(open_doors), **extra)
  cache = pathlib.Path(cache_dir) if cache_dir is not None else routes_cache_dir()
  final = cache / key
  if (final / route_lib.ROUTE_JSON).exists():
    try:
      return route_lib.Route.open(final)
    except Exception:  # noqa: BLE001 - a broken cached route is rendered again
      shutil.rmtree(final, ignore_errors=True)
  cache.mkdir(parents=True, exist_ok=True)
  tmp = pathlib.Path(tempfile.mkdtemp(prefix=f".{key}-", dir=cache))
  try:
    make_route(tmp / "route", wad=wad, map_name=map_name, frames=frames, length_m=length_m,
               size=size, depth=depth, seed=seed, query_conditions=qc, map_conditions=mc,
               open_doors=open_doors, train_runs=train_runs, train_conditions=tc,
               progress=progress)
    try:
      os.rename(tmp / "route", final)
    except OSError:
      if not (final / route_lib.ROUTE_JSON).exists():
        raise
  finally:
    shutil.rmtree(tmp, ignore_errors=True)
  return route_lib.Route.open(final)


def survey_map(wad: str = "freedoom2", map_name: str = "MAP01", *, frames: int = 48,
               seed: int = 0, open_doors: bool = True) -> dict:
  """Measures what a map offers a route: loop length, open area and brightness.

  Renders `frames` clean frames spread evenly over the planned loop at 128x96.

  Returns:
    `{"wad", "map", "loop_length_m", "open_area_m2", "mean_brightness", "refused_fraction"}`;
    brightness is the mean 8-bit luma (0..255) of the frames.
  """
  geom = load_map(wad, map_name, open_doors=open_doors)
  fs = free_space(geom)
  plan = plan_route(wad, map_name, seed=seed, open_doors=open_doors)
  s = np.linspace(0.0, plan.length_units, frames, endpoint=False)
  xy, yaw, _ = plan.at(s)
  luma, refused = [], 0
  with DoomCamera(wad, map_name, size=(128, 96), seed=seed, open_doors=open_doors) as cam:
    for (x, y), th in zip(xy, yaw):
      target = (int(round(x)), int(round(y)), float(np.rad2deg(th)))
      cap = cam.capture(*target)
      if pose_error(cap, target, floors_under(geom, fs, *target[:2])) is not None:
        refused += 1
        continue
      luma.append(float(cv2.cvtColor(cap.rgb, cv2.COLOR_RGB2GRAY).mean()))
  free = fs.clearance >= 40.0
  return {"wad": str(wad), "map": _check_map(wad, map_name),
          "loop_length_m": round(plan.length_units * METRES_PER_UNIT, 1),
          "open_area_m2": round(float(free.sum()) * (fs.cell * METRES_PER_UNIT) ** 2, 1),
          "mean_brightness": round(float(np.mean(luma)) if luma else float("nan"), 1),
          "refused_fraction": round(refused / frames, 3)}
