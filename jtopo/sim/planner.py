"""The free-space planner: which cells of a map a player can walk, and a long loop through them.

`free_space` rasterises a map's sectors and walls into a grid with each cell's clearance from
the nearest wall; `plan_route` covers the largest open region with a smooth closed loop that
keeps to the middle of rooms and corridors.
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np
from scipy import ndimage, sparse
from scipy.sparse import csgraph

from jtopo.errors import ConfigError
from jtopo.sim.wad import PLAYER_RADIUS_UNITS, MapGeometry, load_map, wad_path

# Doom map-format facts that decide where a player can walk.
_ML_BLOCKING = 0x0001  # linedef flag: impassable
_MAX_STEP_UNITS = 24  # the tallest step a player climbs
_PLAYER_HEIGHT_UNITS = 56  # the lowest opening a player fits through
_DAMAGING_SECTORS = frozenset({4, 5, 7, 11, 16})  # nukage/lava specials (red screen, death)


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


def floors_under(geom: MapGeometry, fs: FreeSpace, x_units: float, y_units: float) -> list:
  """Floor heights (units) of the sectors within one player radius of `(x, y)`.

  Doom rests the player on the highest floor its bounding box touches, so near a step any
  of these is a correct height; anything else (a lift, a door) is not.
  """
  rad = PLAYER_RADIUS_UNITS + fs.cell
  r, c = fs.index(np.array([[x_units - rad, y_units - rad], [x_units + rad, y_units + rad]]))
  secs = np.unique(fs.sector[r[0]:r[1] + 1, c[0]:c[1] + 1])
  return geom.floor[secs[secs >= 0]].tolist()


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

