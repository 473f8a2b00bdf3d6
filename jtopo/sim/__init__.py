"""The route simulator: traversals of one route through a Freedoom map, rendered by ViZDoom.

The paper trains and tests on two traversals of one campus route recorded months apart
(FLOC). No public dataset has that, so jtopo renders its own: `make_route` plans a long,
collision-free loop through a map's open space (from the map's own walls and sectors, read
from the WAD), then teleports the ViZDoom player along it:

* `map_run`: the mapping run, at constant speed along the loop's centre line.
* `query_run`: another speed (varying smoothly), another frame spacing, a smooth lateral offset
  and heading jitter, and other conditions: Doom's monsters walking about (`monsters`), and/or
  a photometric change of light and weather (darker, colour-shifted, fog, sensor noise:
  `light`), see `CONDITIONS`.
* `train_run_1..N` (optional, `train_runs=N`): more traversals to train on, each with its own
  seed, from which its speed, frame spacing, wandering and conditions are drawn from ranges
  that cover both runs' values (`train_run_settings`). The query run stays unseen: its seed
  and trajectory are its own.

Poses are the engine's own report after each move, converted to metres with
`METRES_PER_UNIT` (32 map units = 1 m, so the 41-unit eye height is 1.28 m). A frame where the
engine does not put the camera where it was sent (a monster in the way, a door, a lift) is
retried and, failing that, refused and counted in `route.json`.

What is where:

* `wad`: the Doom world's units and player, WAD files, `load_map`, `open_doors_wad`;
* `planner`: `free_space` (walkable cells, wall clearance) and `plan_route` (the loop);
* `conditions`: what a run sees, `Conditions` and the named `CONDITIONS`;
* `trajectory`: how a run moves, `RunSpec`, `MAP_RUN`, `QUERY_RUN`, the training-run draws
  and `run_trajectory`;
* `camera`: the engine as a camera, `DoomCamera`, `pose_error` and `capture_frames`;
* `render`: `RouteSpec`, `make_route`, the cached `default_route` and `survey_map`.

>>> route = make_route("/tmp/jtopo-demo-route", frames=20, size=(64, 48), overwrite=True,
...                    progress=False)  # doctest: +SKIP
>>> len(route.map_run), route.intrinsics["fx"]  # doctest: +SKIP
(20, 32.0)
"""

from jtopo.sim.camera import (DEPTH_MAX_LEVEL, HFOV_DEG, PIXEL_ASPECT, SETTLE_TICS, Capture,
                              DoomCamera, capture_frames, depth_to_metres, doom_intrinsics,
                              pose_error)
from jtopo.sim.conditions import CONDITIONS, Conditions
from jtopo.sim.planner import FreeSpace, RoutePlan, floors_under, free_space, plan_route
from jtopo.sim.render import (BRIGHT_MAPS, DARK_MAPS, DEFAULT_MAP, DEFAULT_ROUTE,
                              RENDERER_VERSION, RouteSpec, default_route, make_route,
                              route_key, routes_cache_dir, survey_map)
from jtopo.sim.trajectory import (MAP_RUN, MAX_TURN_DEG_PER_S, QUERY_RUN, TRAIN_CONDITIONS,
                                  TRAIN_HEADING_STD_DEG, TRAIN_LATERAL_STD_M,
                                  TRAIN_SPEED_JITTER, TRAIN_STEP_M, RunSpec, run_trajectory,
                                  train_run_name, train_run_seed, train_run_settings)
from jtopo.sim.wad import (EYE_HEIGHT_UNITS, METRES_PER_UNIT, PLAYER_RADIUS_UNITS, TICRATE,
                           WADS, MapGeometry, load_map, map_names, open_doors_wad, wad_path)

__all__ = [
    # the world and its maps
    "METRES_PER_UNIT", "TICRATE", "EYE_HEIGHT_UNITS", "PLAYER_RADIUS_UNITS", "WADS",
    "wad_path", "map_names", "MapGeometry", "load_map", "open_doors_wad",
    # the planner
    "FreeSpace", "free_space", "floors_under", "RoutePlan", "plan_route",
    # conditions and trajectories
    "Conditions", "CONDITIONS", "RunSpec", "MAP_RUN", "QUERY_RUN", "TRAIN_CONDITIONS",
    "TRAIN_STEP_M", "TRAIN_SPEED_JITTER", "TRAIN_LATERAL_STD_M", "TRAIN_HEADING_STD_DEG",
    "MAX_TURN_DEG_PER_S", "train_run_name", "train_run_seed", "train_run_settings",
    "run_trajectory",
    # the camera
    "SETTLE_TICS", "HFOV_DEG", "PIXEL_ASPECT", "DEPTH_MAX_LEVEL", "Capture", "DoomCamera",
    "doom_intrinsics", "depth_to_metres", "pose_error", "capture_frames",
    # rendering
    "RENDERER_VERSION", "BRIGHT_MAPS", "DARK_MAPS", "DEFAULT_MAP", "RouteSpec", "DEFAULT_ROUTE",
    "make_route", "default_route", "route_key", "routes_cache_dir", "survey_map",
]
