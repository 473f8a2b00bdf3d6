"""The Doom world: its units and player, the Freedoom WADs, map geometry and door patching.

A map is read straight from its WAD lumps (VERTEXES, LINEDEFS, SIDEDEFS, SECTORS, THINGS), so
the planner sees the same walls and sectors the engine renders. `open_doors_wad` writes a PWAD
with every manual door of a map open for good, for the engine and the planner alike.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import os
import pathlib
import struct
import tempfile

import numpy as np
import vizdoom

from jtopo import atomic
from jtopo.errors import ConfigError

METRES_PER_UNIT = 1.0 / 32.0
TICRATE = 35  # Doom's fixed game clock, tics per second
EYE_HEIGHT_UNITS = 41.0
PLAYER_RADIUS_UNITS = 16.0

WADS = ("freedoom1", "freedoom2")


def wad_path(wad: str) -> pathlib.Path:
  """The file of a Freedoom WAD shipped with vizdoom (`"freedoom1"` or `"freedoom2"`)."""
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


def check_map(wad: str, map_name: str) -> str:
  """The upper-case name of `map_name` in `wad`; a `ConfigError` listing the maps if absent."""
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


_MAP_LUMPS = ("THINGS", "LINEDEFS", "SIDEDEFS", "VERTEXES", "SEGS", "SSECTORS", "NODES",
              "SECTORS", "REJECT", "BLOCKMAP", "BEHAVIOR", "TEXTMAP")


def _map_lumps(wad: str, map_name: str) -> list[tuple[str, bytes]]:
  """The lumps after a map's marker, in WAD order (THINGS, LINEDEFS, ... BLOCKMAP)."""
  path = wad_path(wad)
  m = check_map(wad, map_name)
  data, lumps = _wad_directory(os.fspath(path))
  start = [name for name, _, _ in lumps].index(m)
  out = []
  for name, pos, size in lumps[start + 1:start + 12]:
    if name not in _MAP_LUMPS or any(name == n for n, _ in out):
      break
    out.append((name, data[pos:pos + size]))
  return out


# Doors a player opens by pressing USE on them (the door is the line's back sector):
# DR (open, wait, close) 1, 26-28, 117 and D1 (open, stay) 31-34, 118.
_MANUAL_DOORS = frozenset({1, 26, 27, 28, 31, 32, 33, 34, 117, 118})
_SECTOR_DTYPE = np.dtype([("floor", "<i2"), ("ceil", "<i2"), ("ftex", "S8"), ("ctex", "S8"),
                          ("light", "<i2"), ("special", "<i2"), ("tag", "<i2")])
_LINEDEF_DTYPE = np.dtype([("v1", "<u2"), ("v2", "<u2"), ("flags", "<u2"), ("special", "<u2"),
                           ("tag", "<u2"), ("front", "<u2"), ("back", "<u2")])
_SIDEDEF_DTYPE = np.dtype([("xo", "<i2"), ("yo", "<i2"), ("up", "S8"), ("lo", "S8"),
                           ("mid", "S8"), ("sector", "<u2")])


def _line_sectors(ldefs: np.ndarray, sidedefs: bytes) -> tuple[np.ndarray, np.ndarray]:
  """`int64 [L]` front and back sector of each linedef (-1 where the line has no such side)."""
  side_sector = np.frombuffer(sidedefs, _SIDEDEF_DTYPE)["sector"].astype(np.int64)

  def sector_of(side):
    side = side.astype(np.int64)
    return np.where(side == 0xFFFF, -1, side_sector[np.minimum(side, len(side_sector) - 1)])

  return sector_of(ldefs["front"]), sector_of(ldefs["back"])


def _open_doors(lump: dict[str, bytes]) -> tuple[bytes, bytes, int]:
  """SECTORS and LINEDEFS lumps with every manual door open for good, and the door count.

  A door sector's ceiling goes to where Doom opens it (4 units under the lowest neighbouring
  ceiling) and its lines lose their special, so neither the camera nor a monster closes it.
  """
  secs = np.frombuffer(lump["SECTORS"], _SECTOR_DTYPE).copy()
  ldefs = np.frombuffer(lump["LINEDEFS"], _LINEDEF_DTYPE).copy()
  front, back = _line_sectors(ldefs, lump["SIDEDEFS"])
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
  m = check_map(wad, map_name)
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
  atomic.write_bytes(out, struct.pack("<4sii", b"PWAD", len(body), offset) + b"".join(payload)
                     + b"".join(directory))
  return out


def load_map(wad: str = "freedoom2", map_name: str = "MAP01", *,
             open_doors: bool = False) -> MapGeometry:
  """Reads a map's VERTEXES, LINEDEFS, SIDEDEFS, SECTORS and THINGS lumps from the WAD.

  With `open_doors`, the geometry of `open_doors_wad` (manual doors open).
  """
  path = wad_path(wad)
  m = check_map(wad, map_name)
  lump = dict(_map_lumps(wad, map_name))
  if open_doors and "SECTORS" in lump and "LINEDEFS" in lump and "SIDEDEFS" in lump:
    lump["SECTORS"], lump["LINEDEFS"], _ = _open_doors(lump)
  need = ("THINGS", "LINEDEFS", "SIDEDEFS", "VERTEXES", "SECTORS")
  missing = [n for n in need if n not in lump]
  if missing or "TEXTMAP" in lump:
    raise ConfigError(path, f"map {m} is not in the Doom format (missing {missing})", key="map")
  verts = np.frombuffer(lump["VERTEXES"], np.dtype([("x", "<i2"), ("y", "<i2")]))
  ldefs = np.frombuffer(lump["LINEDEFS"], _LINEDEF_DTYPE)
  secs = np.frombuffer(lump["SECTORS"], _SECTOR_DTYPE)
  things = np.frombuffer(lump["THINGS"], np.dtype(
      [("x", "<i2"), ("y", "<i2"), ("angle", "<i2"), ("type", "<i2"), ("flags", "<i2")]))
  front, back = _line_sectors(ldefs, lump["SIDEDEFS"])
  starts = things[things["type"] == 1]
  if len(starts) == 0:
    raise ConfigError(path, f"map {m} has no player start", key="map")
  return MapGeometry(
      vertices=np.stack([verts["x"], verts["y"]], -1).astype(np.float64),
      lines=np.stack([ldefs["v1"], ldefs["v2"]], -1).astype(np.int64),
      line_flags=ldefs["flags"].astype(np.int64),
      line_special=ldefs["special"].astype(np.int64),
      front_sector=front,
      back_sector=back,
      floor=secs["floor"].astype(np.float64),
      ceiling=secs["ceil"].astype(np.float64),
      light=secs["light"].astype(np.float64),
      special=secs["special"].astype(np.int64),
      player_start=(float(starts[0]["x"]), float(starts[0]["y"]), float(starts[0]["angle"])))

