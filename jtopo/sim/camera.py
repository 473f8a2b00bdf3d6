"""The engine as a camera: a ViZDoom game teleported from pose to pose (`DoomCamera`).

Engine facts (vizdoom 1.3.2) the camera relies on:
  * After a `warp` the eye height is restored only on the third tic: every frame advances at
    least `SETTLE_TICS` = 3 tics after its warp.
  * The horizontal field of view is 90 degrees and pixels are 1.2x taller than wide:
    `doom_intrinsics(128, 96)` is fx = 64, fy = 76.8, cx = 63.5, cy = 47.5.
  * The 8-bit depth buffer is planar depth, z = 7.13 D + 14.7 map units, linear up to
    D of about 150 (`DEPTH_MAX_LEVEL`); deeper levels are written as 0 (no depth).

Poses are the engine's own report after each move (`warp` truncates to whole map units and
the turn is quantised); `pose_error` says why a frame is not where the camera was sent, and
`capture_frames`, the loop that rendering and the map survey share, retries such a frame and,
failing that, refuses it.
"""

from __future__ import annotations

import dataclasses
import math
import os
import signal
import tempfile
import threading
from typing import Iterator, Sequence

import cv2
import numpy as np
import vizdoom as vzd

from jtopo.errors import ConfigError, RouteError
from jtopo.sim.planner import FreeSpace, floors_under
from jtopo.sim.wad import (EYE_HEIGHT_UNITS, METRES_PER_UNIT, MapGeometry, check_map,
                           open_doors_wad, wad_path)

SETTLE_TICS = 3  # tics after a warp before the eye height is restored
_RETRIES = 4  # extra settling periods (or warps) before a frame is refused
HFOV_DEG = 90.0
PIXEL_ASPECT = 1.2  # Doom's 320x200 mode shown on a 4:3 screen: pixels are 1.2x taller

# Measured calibration of the 8-bit depth buffer (planar depth, map units).
DEPTH_SCALE_UNITS = 7.13
DEPTH_OFFSET_UNITS = 14.7
DEPTH_MAX_LEVEL = 150  # the buffer is linear up to here; deeper levels are unreliable

# Engine 4:3 resolutions; a requested size is rendered at the smallest one at least as wide and
# resized with area averaging (same field of view, so the intrinsics just scale).
_RESOLUTIONS_4_3 = ((160, 120), (200, 150), (256, 192), (320, 240), (400, 300), (512, 384),
                    (640, 480), (800, 600), (1024, 768), (1280, 960), (1400, 1050),
                    (1600, 1200))


def doom_intrinsics(width: int, height: int) -> dict:
  """Pinhole intrinsics of a `width x height` ViZDoom frame (90 deg HFOV, 1.2x tall pixels).

  >>> doom_intrinsics(128, 96)
  {'fx': 64.0, 'fy': 76.8, 'cx': 63.5, 'cy': 47.5, 'width': 128, 'height': 96}
  """
  fx = width / 2.0 / math.tan(math.radians(HFOV_DEG) / 2.0)
  return {"fx": round(fx, 9), "fy": round(fx * PIXEL_ASPECT, 9), "cx": (width - 1) / 2.0,
          "cy": (height - 1) / 2.0, "width": int(width), "height": int(height)}


def parse_size(size) -> tuple[int, int]:
  """`(width, height)` of a size given as a pair or `"WxH"`; a `ConfigError` unless 4:3."""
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
    self.size = parse_size(size)
    self.map_name = check_map(wad, map_name)
    self.wad = wad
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
      raise RouteError(None, f"the ViZDoom episode on {self.wad}:{self.map_name} ended while "
                       "rendering (the player died or left the map); try another map or seed",
                       key="map")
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
    return int(self.game.get_game_variable(vzd.GameVariable.KILLCOUNT))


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
  clipped by a closing door or a crusher), and that the feet rest on one of `floors_units`, the
  floors of the sectors under the player's radius (a lift or door in motion puts them
  elsewhere).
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


def capture_frames(
    cam: DoomCamera, geom: MapGeometry, fs: FreeSpace, poses_units: np.ndarray, *,
    tics_per_frame: int = SETTLE_TICS, stop: threading.Event | None = None,
) -> Iterator[tuple[int, Capture, str | None]]:
  """Sends the camera to each commanded pose in turn: yields `(index, capture, refusal)`.

  `poses_units` is `[N, 3]` `(x_units, y_units, yaw_rad)`; the camera goes to the nearest whole
  map unit. `refusal` is None when the capture is where it was sent, else `pose_error`'s
  reason after `_RETRIES` more tries. The first try waits `tics_per_frame` tics; a camera
  still rising after a step is then given more time where it is, one pushed away (a monster)
  is sent again. The loop ends early once `stop` is set.
  """
  for k, (x, y, yaw) in enumerate(poses_units):
    if stop is not None and stop.is_set():
      return
    target = (int(round(x)), int(round(y)), float(np.rad2deg(yaw)))
    floors = floors_under(geom, fs, *target[:2])
    cap = cam.capture(*target, tics=tics_per_frame)
    reason = pose_error(cap, target, floors)
    for _ in range(_RETRIES):
      if reason is None:
        break
      if reason.startswith("camera at") or reason.startswith("heading"):
        cap = cam.capture(*target)
      else:
        cap = cam.settle()
      reason = pose_error(cap, target, floors)
    yield k, cap, reason
