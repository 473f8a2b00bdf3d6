"""Rendering routes: the capture loop, `make_route`, the cached `default_route`, `survey_map`.

A route is described by a `RouteSpec`; `make_route` plans the loop, walks every run along it
and renders the runs two at a time (one engine each) into a route folder. `default_route`
keeps rendered routes in a cache keyed by every setting. `survey_map` measures what a map
offers a route with the same capture loop.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import hashlib
import json
import math
import os
import pathlib
import shutil
import tempfile
import threading
from typing import NamedTuple

import cv2
import numpy as np
from tqdm import tqdm

from jtopo.data import route as route_lib
from jtopo.errors import ConfigError, RouteError
from jtopo.sim.camera import (DEPTH_MAX_LEVEL, DEPTH_OFFSET_UNITS, DEPTH_SCALE_UNITS,
                              SETTLE_TICS, DoomCamera, capture_frames, doom_intrinsics,
                              parse_size)
from jtopo.sim.conditions import Conditions, resolve_conditions
from jtopo.sim.planner import FreeSpace, RoutePlan, free_space, plan_route
from jtopo.sim.trajectory import (MAP_RUN, QUERY_RUN, TRAIN_STEP_M, RunSpec, check_train_runs,
                                  resolve_train_conditions, run_trajectory, train_run_name,
                                  train_run_settings)
from jtopo.sim.wad import (EYE_HEIGHT_UNITS, METRES_PER_UNIT, TICRATE, MapGeometry, check_map,
                           load_map)

# The most frames a run may have: 100k frames of 128x96 RGB are 3.7 GB of poses and PNGs in
# memory while rendering, hours of rendering; beyond that a request is a typo.
MAX_FRAMES = 100_000

# Renderer version: part of the `default_route` cache key, bump it when the output changes.
RENDERER_VERSION = 2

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


@dataclasses.dataclass(frozen=True)
class RouteSpec:
  """What a rendered route holds: the map, the route's length, the frames and every run.

  `make_route` starts from `RouteSpec()` and `default_route` from `DEFAULT_ROUTE`; both take
  any field as a keyword argument too.

  Attributes:
    wad, map_name: the map (`map_names(wad)` lists them; see `BRIGHT_MAPS`, `DARK_MAPS`).
    frames: frames of the mapping run (the query run covers the same stretch of the loop
      with its own spacing). Mutually exclusive with `length_m`.
    length_m: length of the route in metres (laps of the loop repeat beyond one lap).
      Default (neither given): one lap.
    size: `(width, height)` or `"WxH"`, 4:3.
    depth: write `depth/` (16-bit millimetres) for every run.
    seed: seeds the plan, the query run's wandering, noise and monster behaviour: the same
      seed and settings give byte-identical folders.
    query_conditions, map_conditions: a name of `CONDITIONS` or a `Conditions`.
    map_run, query_run: how each run moves (`MAP_RUN`, `QUERY_RUN`).
    open_doors: render the map with its manual doors open for good (`open_doors_wad`), so
      the route can pass between rooms; False renders the map as shipped.
    train_runs: the number of training runs `train_run_1..N` (0: none).
    train_conditions: `"random"` (drawn per run) or a name of `CONDITIONS` (or a
      `Conditions`) for every training run; see `TRAIN_CONDITIONS`.
  """
  wad: str = "freedoom2"
  map_name: str = "MAP01"
  frames: int | None = None
  length_m: float | None = None
  size: tuple[int, int] | str = (128, 96)
  depth: bool = False
  seed: int = 0
  query_conditions: str | Conditions = "both"
  map_conditions: str | Conditions = "clean"
  map_run: RunSpec = MAP_RUN
  query_run: RunSpec = QUERY_RUN
  open_doors: bool = True
  train_runs: int = 0
  train_conditions: str | Conditions = "random"

  def replace(self, **settings) -> RouteSpec:
    """The spec with the given fields replaced (a `TypeError` names an unknown one)."""
    return dataclasses.replace(self, **settings) if settings else self

  def checked(self) -> RouteSpec:
    """The spec with every setting checked and in canonical form.

    The size becomes a `(width, height)` pair, the conditions `Conditions` (the training
    runs' `"random"` stays), the map name its upper-case name in the WAD.

    Raises:
      ConfigError: for the first bad setting, naming it.
    """
    frames, length_m, seed = self.frames, self.length_m, self.seed
    if frames is not None and length_m is not None:
      raise ConfigError(None, "give frames or length_m, not both", key="frames")
    if frames is not None and int(frames) < 2:
      raise ConfigError(None, f"frames={frames}: a route needs at least 2 frames", key="frames")
    if frames is not None and int(frames) > MAX_FRAMES:
      raise ConfigError(None, f"frames={frames}: at most {MAX_FRAMES} frames a run",
                        key="frames")
    if length_m is not None and not (math.isfinite(float(length_m)) and float(length_m) > 0):
      raise ConfigError(None, f"length_m={length_m} must be positive and finite",
                        key="length_m")
    if length_m is not None:
      # The densest run (a training run's smallest step) has the most frames.
      spacing = min(self.map_run.spacing_m, self.query_run.spacing_m, TRAIN_STEP_M[0])
      if float(length_m) / spacing > MAX_FRAMES:
        raise ConfigError(None, f"length_m={length_m}: at most {MAX_FRAMES * spacing:g} m "
                          f"({MAX_FRAMES} frames a run at {spacing:g} m a frame)",
                          key="length_m")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
      raise ConfigError(None, f"seed={seed}: must be a non-negative integer", key="seed")
    for spec in (self.map_run, self.query_run):
      if spec.tics_per_frame < SETTLE_TICS:
        raise ConfigError(None, f"tics_per_frame={spec.tics_per_frame}: at least "
                          f"{SETTLE_TICS} so the camera settles after each teleport",
                          key="tics_per_frame")
    return dataclasses.replace(
        self, map_name=check_map(self.wad, self.map_name), size=parse_size(self.size),
        depth=bool(self.depth), seed=int(seed), open_doors=bool(self.open_doors),
        query_conditions=resolve_conditions(self.query_conditions, "query_conditions"),
        map_conditions=resolve_conditions(self.map_conditions, "map_conditions"),
        train_runs=check_train_runs(self.train_runs),
        train_conditions=resolve_train_conditions(self.train_conditions))

  def cache_key(self) -> str:
    """The `route_key` of every setting: the folder name of this route in the cache.

    The training runs' settings enter it only when there are training runs, and a run's
    motion only where it is not `MAP_RUN` / `QUERY_RUN`: a route with neither is keyed by its
    other settings alone.
    """
    s = self.checked()
    settings = dict(wad=str(s.wad), map_name=s.map_name, frames=s.frames, length_m=s.length_m,
                    size=s.size, depth=s.depth, seed=s.seed,
                    query_conditions=s.query_conditions, map_conditions=s.map_conditions,
                    open_doors=s.open_doors)
    if s.train_runs:
      settings.update(train_runs=s.train_runs, train_conditions=s.train_conditions)
    if s.map_run != MAP_RUN:
      settings.update(map_run=s.map_run)
    if s.query_run != QUERY_RUN:
      settings.update(query_run=s.query_run)
    return route_key(**settings)


DEFAULT_ROUTE = RouteSpec(wad=DEFAULT_MAP[0], map_name=DEFAULT_MAP[1])
"""The route `default_route` renders: `RouteSpec()`'s settings on `DEFAULT_MAP`."""


class _Run(NamedTuple):
  """One traversal to render.

  Attributes:
    name: the traversal's name in the route (`map_run`, `query_run`, `train_run_<k>`).
    poses_units: `[N, 3]` commanded poses `(x_units, y_units, yaw_rad)`.
    spec, cond: how it moves and what it sees.
    seed: the engine's seed (monster behaviour) and the photometric noise's.
  """
  name: str
  poses_units: np.ndarray
  spec: RunSpec
  cond: Conditions
  seed: int


def _render_run(t: route_lib.TraversalWriter, route: RouteSpec, run: _Run, *,
                geom: MapGeometry, fs: FreeSpace, bar, stop: threading.Event) -> dict:
  """Renders one traversal into `t` (own engine, own RNG); returns its route.json stats."""
  rng = np.random.default_rng([run.seed, 7])
  # One writer thread: PNG encoding and file writes overlap with the engine's rendering.
  pool = concurrent.futures.ThreadPoolExecutor(max_workers=1)
  pending: list[concurrent.futures.Future] = []
  stats = {"commanded_frames": int(len(run.poses_units)), "refused_frames": 0,
           "refusals": [], "frames_with_monsters": 0, "monsters_visible_mean": 0.0}
  visible = []
  need_depth = route.depth or run.cond.fog_m is not None
  t0 = None
  try:
    with DoomCamera(route.wad, route.map_name, size=route.size, depth=need_depth,
                    monsters=run.cond.monsters, seed=run.seed,
                    open_doors=route.open_doors) as cam:
      for k, cap, reason in capture_frames(cam, geom, fs, run.poses_units,
                                           tics_per_frame=run.spec.tics_per_frame, stop=stop):
        if bar is not None:
          bar.update(1)
        if reason is not None:
          stats["refused_frames"] += 1
          if len(stats["refusals"]) < 20:
            stats["refusals"].append({"commanded_index": k, "reason": reason})
          continue
        if t0 is None:
          t0 = cap.tic
        rgb = run.cond.apply(cap.rgb, cap.depth_m, rng)
        xu, yu, au = cap.pose_units
        pose = (xu * METRES_PER_UNIT, yu * METRES_PER_UNIT,
                float(np.angle(np.exp(1j * np.deg2rad(au)))))
        if cap.monsters_visible is not None:
          visible.append(cap.monsters_visible)
        pending.append(pool.submit(t.add, rgb, pose, (cap.tic - t0) / TICRATE,
                                   cap.depth_m if route.depth else None))
        if len(pending) > 64:
          pending.pop(0).result()
      if stop.is_set():  # the other run failed or the user interrupted: give up quietly
        return stats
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
    raise RouteError(t.root, f"every one of the {len(run.poses_units)} frames was refused: "
                     f"{stats['refusals'][:1]}")
  t.close()
  stats["frames"] = len(t)
  if visible:
    stats["frames_with_monsters"] = int(np.count_nonzero(visible))
    stats["monsters_visible_mean"] = round(float(np.mean(visible)), 4)
    stats["monsters_killed_by_teleport"] = kills
  return stats


def _plan_runs(s: RouteSpec, plan: RoutePlan) -> tuple[list[_Run], float]:
  """Every run of a checked spec in route.json order, and the route's length (units).

  The mapping and query runs walk with the streams `[seed, 1]` and `[seed, 2]` and render with
  seeds 2 seed and 2 seed + 1; training run k with its own seed (`train_run_settings`).
  """
  if s.frames is not None:
    length_units = (int(s.frames) - 1) * s.map_run.spacing_m / METRES_PER_UNIT
  elif s.length_m is not None:
    length_units = float(s.length_m) / METRES_PER_UNIT
  else:
    length_units = plan.length_units
  map_poses, _ = run_trajectory(plan, s.map_run, length_units,
                                np.random.default_rng([s.seed, 1]))
  if s.frames is not None:
    map_poses = map_poses[:int(s.frames)]
  query_poses, _ = run_trajectory(plan, s.query_run, length_units,
                                  np.random.default_rng([s.seed, 2]))
  runs = [_Run("map_run", map_poses, s.map_run, s.map_conditions, s.seed * 2),
          _Run("query_run", query_poses, s.query_run, s.query_conditions, s.seed * 2 + 1)]
  for k in range(1, s.train_runs + 1):
    run_seed, spec, cond = train_run_settings(s.seed, k, s.train_conditions)
    poses, _ = run_trajectory(plan, spec, length_units, np.random.default_rng([run_seed, 2]))
    runs.append(_Run(train_run_name(k), poses, spec, cond, run_seed))
  for run in runs:
    if len(run.poses_units) < 2:
      key = "length_m" if s.length_m is not None else "frames"
      raise ConfigError(None, f"{key}={getattr(s, key):g} gives {run.name} "
                        f"{len(run.poses_units)} frame(s) on a route of "
                        f"{length_units * METRES_PER_UNIT:.3g} m (its frames are "
                        f"{run.spec.spacing_m:.3g} m apart); every run needs at least 2 frames",
                        key=key)
  return runs, length_units


def _route_meta(s: RouteSpec, plan: RoutePlan, length_units: float, runs: list[_Run]) -> dict:
  """The renderer's part of `route.json`: its settings and each run's spec and conditions."""
  meta = {
      "renderer": {"name": "jtopo.sim", "version": RENDERER_VERSION,
                   "wad": str(s.wad), "map": s.map_name, "seed": s.seed,
                   "open_doors": s.open_doors,
                   "size": list(s.size), "depth": s.depth,
                   "loop_length_m": round(plan.length_units * METRES_PER_UNIT, 3),
                   "route_length_m": round(length_units * METRES_PER_UNIT, 3),
                   "eye_height_m": EYE_HEIGHT_UNITS * METRES_PER_UNIT,
                   "depth_calibration_units": f"z = {DEPTH_SCALE_UNITS} * D + "
                                              f"{DEPTH_OFFSET_UNITS}, D <= {DEPTH_MAX_LEVEL}"},
      "runs": {run.name: {"spec": dataclasses.asdict(run.spec),
                          "conditions": run.cond.as_dict()} for run in runs[:2]},
  }
  if s.train_runs:
    tc = s.train_conditions
    meta["renderer"].update(train_runs=s.train_runs, train_conditions=(
        tc if isinstance(tc, str) else tc.as_dict()))
    for run in runs[2:]:
      meta["runs"][run.name] = {"seed": run.seed, "spec": dataclasses.asdict(run.spec),
                                "conditions": run.cond.as_dict()}
  return meta


def make_route(out_dir, spec: RouteSpec | None = None, *, overwrite: bool = False,
               progress: bool = True, **settings) -> route_lib.Route:
  """Renders a route folder with a `map_run` and a `query_run` of one loop through a map.

  With `train_runs=N`, also N training runs `train_run_1..N` of the mapping run's stretch of
  the loop, each with its own seed (`train_run_seed`) and the speed, wandering and conditions
  drawn from it (`train_run_settings`). The mapping and query runs do not depend on them:
  they are the same files with or without training runs.

  Args:
    out_dir: the route folder to write.
    spec: what to render (default `RouteSpec()`: freedoom2 MAP01, one lap at 128x96).
    overwrite: replace an existing route folder. The new route is rendered beside it and
      swapped in when complete, so an interrupted or failed rendering keeps the old one.
    progress: show a tqdm progress bar.
    **settings: fields of `RouteSpec` that replace the spec's (`frames=40, seed=3`).

  Returns:
    The opened `Route`.

  Raises:
    ConfigError, RouteError: before any rendering, for a bad setting or an `out_dir` that
      cannot be written (a file, a folder that is not a route, an existing route without
      `overwrite`).
    KeyboardInterrupt: when interrupted. A fresh folder is left marked incomplete
      (`Route.open` refuses it); with `overwrite`, the old route is left unchanged.
  """
  s = (RouteSpec() if spec is None else spec).replace(**settings).checked()
  out_dir = pathlib.Path(out_dir).absolute()
  route_lib.check_out_dir(out_dir, overwrite)
  geom = load_map(s.wad, s.map_name, open_doors=s.open_doors)
  fs = free_space(geom)
  plan = plan_route(s.wad, s.map_name, seed=s.seed, open_doors=s.open_doors)
  runs, length_units = _plan_runs(s, plan)
  meta = _route_meta(s, plan, length_units, runs)
  bar = (tqdm(total=sum(len(run.poses_units) for run in runs), unit="frame",
              desc=f"{s.wad}/{s.map_name}") if progress else None)
  # An existing route is replaced only once the new one is complete: `RouteWriter` renders it
  # beside the old one and swaps it in at `finish()`.
  writer = None
  try:
    writer = route_lib.RouteWriter(
        out_dir, name=f"vizdoom-{s.wad}-{s.map_name}-s{s.seed}",
        source=f"vizdoom:{s.wad}/{s.map_name}", metres_per_unit=METRES_PER_UNIT,
        intrinsics=doom_intrinsics(*s.size), overwrite=overwrite,
        meta={**meta, "camera_se2": "flu"})
    # The runs are independent (own engine, own seeds): rendered two at a time, one engine
    # process each, so both CPU cores work. The output does not depend on the interleaving.
    tws = [writer.traversal(run.name, depth=s.depth) for run in runs]
    stop = threading.Event()
    with concurrent.futures.ThreadPoolExecutor(max_workers=2) as ex:
      futures = [ex.submit(_render_run, tw, s, run, geom=geom, fs=fs, bar=bar, stop=stop)
                 for tw, run in zip(tws, runs)]
      try:
        for run, f in zip(runs, futures):
          writer.meta["runs"][run.name]["stats"] = f.result()
      except BaseException:
        stop.set()
        for f in futures:
          f.cancel()  # the runs not started yet
        raise
    writer.finish()
  except BaseException:
    if writer is not None:
      writer.abort()
    raise
  finally:
    if bar is not None:
      bar.close()
  return route_lib.Route.open(out_dir)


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


def default_route(spec: RouteSpec | None = None, *, cache_dir=None, progress: bool = True,
                  **settings) -> route_lib.Route:
  """The cached default route: rendered on first use, opened (quickly) afterwards.

  The route is `spec` (default `DEFAULT_ROUTE`) with `settings` (fields of `RouteSpec`)
  replaced. The folder is `<cache_dir>/<RouteSpec.cache_key()>` (`cache_dir` defaults to
  `routes_cache_dir()`), the key a hash of every setting, so two settings never share a
  folder. Rendering goes to a temporary folder renamed into place when complete, so a crash
  or a second process never leaves a half route under the key.
  """
  s = (DEFAULT_ROUTE if spec is None else spec).replace(**settings).checked()
  key = s.cache_key()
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
    make_route(tmp / "route", s, progress=progress)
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

  Captures `frames` clean frames spread evenly over the planned loop at 128x96, with the
  capture loop (and the refusals) of rendering.

  Returns:
    `{"wad", "map", "loop_length_m", "open_area_m2", "mean_brightness", "refused_fraction"}`;
    brightness is the mean 8-bit luma (0..255) of the frames.
  """
  geom = load_map(wad, map_name, open_doors=open_doors)
  fs = free_space(geom)
  plan = plan_route(wad, map_name, seed=seed, open_doors=open_doors)
  xy, yaw, _ = plan.at(np.linspace(0.0, plan.length_units, frames, endpoint=False))
  luma, refused = [], 0
  with DoomCamera(wad, map_name, size=(128, 96), seed=seed, open_doors=open_doors) as cam:
    for _, cap, reason in capture_frames(cam, geom, fs, np.column_stack([xy, yaw])):
      if reason is not None:
        refused += 1
        continue
      luma.append(float(cv2.cvtColor(cap.rgb, cv2.COLOR_RGB2GRAY).mean()))
  free = fs.clearance >= 40.0
  return {"wad": str(wad), "map": check_map(wad, map_name),
          "loop_length_m": round(plan.length_units * METRES_PER_UNIT, 1),
          "open_area_m2": round(float(free.sum()) * (fs.cell * METRES_PER_UNIT) ** 2, 1),
          "mean_brightness": round(float(np.mean(luma)) if luma else float("nan"), 1),
          "refused_fraction": round(refused / frames, 3)}
