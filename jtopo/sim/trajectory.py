"""How a traversal moves: `RunSpec`, the mapping and query runs, training-run draws, the walk.

`run_trajectory` walks a `RoutePlan` at a run's smoothly varying speed, with a smooth lateral
offset and heading jitter (correlated over metres, like a person walking, never white noise).
`train_run_settings` draws a training run's motion and conditions from ranges that cover both
the mapping and the query run's values.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy import ndimage

from jtopo.data import route as route_lib
from jtopo.errors import ConfigError
from jtopo.sim.conditions import CONDITIONS, Conditions, resolve_conditions
from jtopo.sim.planner import RoutePlan
from jtopo.sim.wad import METRES_PER_UNIT, PLAYER_RADIUS_UNITS, TICRATE


@dataclasses.dataclass(frozen=True)
class RunSpec:
  """How one traversal moves along the route.

  Attributes:
    speed_mps: mean walking speed (m/s).
    tics_per_frame: game tics between frames (35 tics = 1 s; at least `camera.SETTLE_TICS`).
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
  fixed = None if conditions == "random" else resolve_train_conditions(conditions)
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
    dusk = CONDITIONS["light"].color
    kw.update(brightness=_draw(crng, TRAIN_BRIGHTNESS), gamma=_draw(crng, TRAIN_GAMMA),
              color=tuple(round(1.0 + warmth * (c - 1.0), 4) for c in dusk))
  if on[1]:
    level = _draw(crng, TRAIN_FOG_LEVEL, 1)
    kw.update(fog_m=_draw(crng, TRAIN_FOG_M, 2), fog_color=(level, level, level + 10.0))
  if on[2]:
    kw.update(noise_std=_draw(crng, TRAIN_NOISE_STD, 2))
  cond = Conditions(monsters=bool(on[3]), **kw) if fixed is None else fixed
  return run_seed, spec, cond


def resolve_train_conditions(c):
  """`"random"`, or the `Conditions` of a name of `CONDITIONS` (or of a `Conditions`)."""
  if isinstance(c, str) and c not in TRAIN_CONDITIONS:
    raise ConfigError(None, f"unknown train conditions {c!r}; valid names: "
                      f"{', '.join(TRAIN_CONDITIONS)}", key="train_conditions")
  return c if c == "random" else resolve_conditions(c)


# The most training runs a route may have (each is a full rendering of the mapping stretch).
MAX_TRAIN_RUNS = 1000


def check_train_runs(train_runs) -> int:
  """`train_runs` as an int; a `ConfigError` unless it is an integer in [0, MAX_TRAIN_RUNS]."""
  if (isinstance(train_runs, bool) or not isinstance(train_runs, (int, np.integer))
      or train_runs < 0):
    raise ConfigError(None, f"train_runs={train_runs}: must be a non-negative integer",
                      key="train_runs")
  if train_runs > MAX_TRAIN_RUNS:
    raise ConfigError(None, f"train_runs={train_runs}: at most {MAX_TRAIN_RUNS} training runs",
                      key="train_runs")
  return int(train_runs)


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

