"""What a traversal sees: monsters, light, colour, fog and sensor noise (`Conditions`).

`CONDITIONS` names the query run's settings: `clean`, `monsters`, `light` (dusk: darker, a warm
colour cast, fog at 20 m, noise) and `both`.
"""

from __future__ import annotations

import dataclasses
import functools

import cv2
import numpy as np

from jtopo.errors import ConfigError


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


def resolve_conditions(c, key: str = "conditions") -> Conditions:
  """The `Conditions` of a name of `CONDITIONS`, a `Conditions` or a dict of its fields.

  `key` names the setting in the `ConfigError` of an unknown name."""
  if isinstance(c, Conditions):
    return c
  if isinstance(c, dict):
    return Conditions(**c)
  if c not in CONDITIONS:
    raise ConfigError(None, f"unknown conditions {c!r}; valid names: {', '.join(CONDITIONS)}",
                      key=key)
  return CONDITIONS[c]

