"""Photometric and geometric augmentation of training images: light, weather, camera, occluders.

`Augmentation` holds the jitter ranges and draws one example's parameters (`sample`);
`apply_jitter` applies them to an image in [0, 1] (numpy, OpenCV), as the Grain pipelines of
`jtopo.data.pipeline` do per example.
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np

from jtopo.errors import ArgumentError



@dataclasses.dataclass(frozen=True)
class Augmentation:
  """Jitter ranges (uniform, per example): a change of light, weather, camera or occluders.

  The first four are the photometric jitter every training run gets by default. The others are
  off (0) by default; the place classifiers' configs turn them on (`places()`), so that a
  network trained on one clean traversal meets darker, hazier, noisier, occluded and slightly
  off-path views of the same places.

  Attributes:
    brightness: additive offset in [-b, b] (images are in [0, 1]).
    contrast: factor in [1 - c, 1 + c] about the image mean.
    saturation: factor in [1 - s, 1 + s] about the grey image.
    colour: per-channel gain in [1 - g, 1 + g] (a colour cast).
    darken: multiplicative exposure in [1 - d, 1].
    gamma: exponent in [1 / (1 + g), 1 + g].
    haze: blend weight in [0, h] toward a uniform grey-blue "fog" colour.
    noise_std: Gaussian pixel noise with a standard deviation in [0, n].
    erase: probability of one random rectangle (2-15 % of the image) painted a random colour.
    scale: crop of a random window of relative size in [1 - s, 1] at a random place, resized
      back (a view from slightly off the path). Geometric: places only, since it would change
      a VO pair's apparent motion (`vo_dataset` refuses it).
  """
  brightness: float = 0.2
  contrast: float = 0.2
  saturation: float = 0.2
  colour: float = 0.1
  darken: float = 0.0
  gamma: float = 0.0
  haze: float = 0.0
  noise_std: float = 0.0
  erase: float = 0.0
  scale: float = 0.0

  @classmethod
  def places(cls, **overrides) -> "Augmentation":
    """The place classifiers' ranges: photometric, haze, noise, occluders, off-path crops."""
    kw = dict(brightness=0.15, contrast=0.3, saturation=0.3, colour=0.25, darken=0.6,
              gamma=0.35, haze=0.5, noise_std=0.03, erase=0.5, scale=0.15)
    kw.update(overrides)
    return cls(**kw)

  @classmethod
  def conditions(cls, **overrides) -> "Augmentation":
    """The places ranges without the off-path crop: photometric, haze, noise and occluders,
    nothing that moves pixels, so VO pairs can use it (another day, weather or company)."""
    return cls.places(**{"scale": 0.0, **overrides})

  def __post_init__(self):
    for f in dataclasses.fields(self):
      v = getattr(self, f.name)
      if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
        raise ArgumentError(f"augmentation.{f.name}",
                            f"augmentation {f.name} must be a finite number >= 0, got {v!r}")
    for name in ("darken", "scale", "erase", "haze"):
      if getattr(self, name) >= 1:
        raise ArgumentError(f"augmentation.{name}",
                            f"augmentation {name} must be < 1, got {getattr(self, name)}")

  @property
  def geometric(self) -> bool:
    return self.scale > 0

  def sample(self, rng: np.random.Generator) -> dict:
    p = {"brightness": rng.uniform(-self.brightness, self.brightness),
         "contrast": rng.uniform(1 - self.contrast, 1 + self.contrast),
         "saturation": rng.uniform(1 - self.saturation, 1 + self.saturation),
         "gains": rng.uniform(1 - self.colour, 1 + self.colour, size=3).astype(np.float32)}
    # The optional parts draw only when on: default runs keep their random streams.
    if self.darken:
      p["exposure"] = rng.uniform(1 - self.darken, 1.0)
    if self.gamma:
      p["gamma"] = float(np.exp(rng.uniform(-np.log1p(self.gamma), np.log1p(self.gamma))))
    if self.haze:
      p["haze"] = rng.uniform(0.0, self.haze)
      p["haze_colour"] = (rng.uniform(0.2, 0.6) + rng.uniform(-0.05, 0.05, size=3)).astype(
          np.float32)
    if self.noise_std:
      p["noise_std"] = rng.uniform(0.0, self.noise_std)
      p["noise_seed"] = int(rng.integers(2**31))
    if self.erase and rng.uniform() < self.erase:
      area, aspect = rng.uniform(0.02, 0.15), float(np.exp(rng.uniform(-0.7, 0.7)))
      p["erase"] = (area, aspect, rng.uniform(), rng.uniform(),
                    rng.uniform(0, 1, size=3).astype(np.float32))
    if self.scale:
      p["crop"] = (rng.uniform(1 - self.scale, 1.0), rng.uniform(), rng.uniform())
    return p


def crop(img: np.ndarray, crop, interpolation=cv2.INTER_LINEAR) -> np.ndarray:
  """The window of relative size `s` at relative offset `(u, v)`, resized to the image size."""
  s, u, v = crop
  h, w = img.shape[:2]
  ch, cw = max(1, round(h * s)), max(1, round(w * s))
  y0, x0 = round((h - ch) * v), round((w - cw) * u)
  win = img[y0:y0 + ch, x0:x0 + cw]
  return cv2.resize(win, (w, h), interpolation=interpolation)


def erase(img: np.ndarray, erase) -> np.ndarray:
  area, aspect, u, v, colour = erase
  h, w = img.shape[:2]
  eh = min(h, max(1, round(math.sqrt(area * h * w / aspect))))
  ew = min(w, max(1, round(math.sqrt(area * h * w * aspect))))
  y0, x0 = round((h - eh) * v), round((w - ew) * u)
  img = img.copy()
  img[y0:y0 + eh, x0:x0 + ew] = colour
  return img


def apply_jitter(img: np.ndarray, p: dict) -> np.ndarray:
  """Applies sampled jitter `p` to `float32 [H, W, 3]` in [0, 1]; the result stays in [0, 1].

  In order: the crop and the erased rectangle (when drawn); contrast `c` about the mean `m`
  plus brightness `b`, saturation `s` about the grey image, channel gains `g` and exposure
  `e`, all affine in the pixel, so collapsed into one 3x4 colour matrix applied in a single
  pass (`cv2.transform`): `out = e (c s g * x + c (1 - s) g * grey(x) + (m (1 - c) + b) g)`;
  then gamma, haze (`(1 - a) x + a fog`) and noise.
  """
  if "crop" in p:
    img = crop(img, p["crop"])
  if "erase" in p:
    img = erase(img, p["erase"])
  c, b, s = float(p["contrast"]), float(p["brightness"]), float(p["saturation"])
  g = np.asarray(p["gains"], np.float64) * float(p.get("exposure", 1.0))
  m = float(np.mean(cv2.mean(img)[:3]))
  mat = np.zeros((3, 4), np.float64)
  mat[:, :3] = (c * (1 - s) * g / 3.0)[:, None]  # the grey image's share of each channel
  mat[np.arange(3), np.arange(3)] += c * s * g
  mat[:, 3] = (m * (1 - c) + b) * g
  out = cv2.transform(img, mat)
  np.clip(out, 0.0, 1.0, out=out)
  if "gamma" in p:
    np.power(out, np.float32(p["gamma"]), out=out)
  if "haze" in p:
    a = np.float32(p["haze"])
    out *= 1 - a
    out += a * np.asarray(p["haze_colour"], np.float32)
  if "noise_std" in p:
    noise = np.random.default_rng(p["noise_seed"]).standard_normal(out.shape, np.float32)
    out += np.float32(p["noise_std"]) * noise
  return np.clip(out, 0.0, 1.0, out=out)


def scale_intrinsics(intrinsics: dict, image_hw: tuple[int, int]) -> dict:
  """Pinhole `intrinsics` (`fx, fy, cx, cy, width, height`, pixel centres at integers) of the
  same camera at another image size `(H, W)`.

  >>> scale_intrinsics({"fx": 64.0, "fy": 76.8, "cx": 63.5, "cy": 47.5, "width": 128,
  ...                   "height": 96}, (48, 64))
  {'fx': 32.0, 'fy': 38.4, 'cx': 31.5, 'cy': 23.5, 'width': 64, 'height': 48}
  """
  h, w = image_hw
  sx, sy = w / intrinsics["width"], h / intrinsics["height"]
  return {"fx": intrinsics["fx"] * sx, "fy": intrinsics["fy"] * sy,
          "cx": (intrinsics["cx"] + 0.5) * sx - 0.5, "cy": (intrinsics["cy"] + 0.5) * sy - 0.5,
          "width": int(w), "height": int(h)}


def turn_view(img: np.ndarray, yaw_rad: float, intrinsics: dict) -> np.ndarray:
  """The image a pinhole camera sees from the same place turned left by `yaw_rad` about its
  vertical axis: the homography `K R K^-1` of a pure rotation, exact for any scene.

  `intrinsics` are those of `img`'s size (`scale_intrinsics`). The strip that the turned camera
  sees and `img` does not (`fx * tan(yaw)` columns at one side) is filled by reflecting the
  image at its border.
  """
  h, w = img.shape[:2]
  return cv2.warpPerspective(img, _turn_homography(yaw_rad, intrinsics), (w, h),
                             flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                             borderMode=cv2.BORDER_REFLECT_101)


def _turn_homography(yaw_rad: float, intrinsics: dict) -> np.ndarray:
  """`K R K^-1`: the pixel of the original view that a pixel of the view turned left by
  `yaw_rad` shows."""
  fx, fy, cx, cy = (float(intrinsics[k]) for k in ("fx", "fy", "cx", "cy"))
  k = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
  c, s = math.cos(yaw_rad), math.sin(yaw_rad)
  # Camera axes x right, y down, z forward. The turned camera's axes in the original's: right
  # (c, 0, s), down (0, 1, 0), forward (-s, 0, c) (a left turn looks toward -x). A pixel of
  # the turned view is the original's pixel `K R K^-1 [u, v, 1]`.
  r = np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])
  return k @ r @ np.linalg.inv(k)


def turn_depth(depth_m: np.ndarray, yaw_rad: float, intrinsics: dict) -> np.ndarray:
  """The depth image `[H, W]` or `[H, W, 1]` (metres along the optical axis, 0 where none)
  that the camera of `turn_view` sees: the same rotation, exact for any scene.

  A pixel `p'` of the turned view looks along the original camera's ray `d = R K^-1 p'`; the
  point there, at the original depth `z`, lies `z / d_z` along the turned optical axis
  (`K^-1 p'` has unit depth and `R` keeps lengths). So each turned pixel is the original's
  depth at `K R K^-1 p'` divided by `d_z = c + s (u' - cx) / fx`. The strip the original does
  not see has no depth (0), and nearest-neighbour sampling keeps depth edges sharp.

  >>> intr = {"fx": 16.0, "fy": 16.0, "cx": 15.5, "cy": 11.5, "width": 32, "height": 24}
  >>> wall = np.full((24, 32), 4.0, np.float32)  # a wall 4 m ahead, facing the camera
  >>> turned = turn_depth(wall, math.radians(10.0), intr)
  >>> round(float(turned[12, 16]), 3), float(turned[12, 0])  # farther off-axis; unseen: 0
  (4.039, 0.0)
  """
  d = np.asarray(depth_m, np.float32)
  squeeze = d.ndim == 3
  d2 = d[..., 0] if squeeze else d
  h, w = d2.shape
  c, s = math.cos(yaw_rad), math.sin(yaw_rad)
  warped = cv2.warpPerspective(d2, _turn_homography(yaw_rad, intrinsics), (w, h),
                               flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
  u = (np.arange(w, dtype=np.float64) - float(intrinsics["cx"])) / float(intrinsics["fx"])
  dz = (c + s * u).astype(np.float32)
  out = np.where(warped > 0, warped / dz[None, :], np.float32(0.0)).astype(np.float32)
  return out[..., None] if squeeze else out
