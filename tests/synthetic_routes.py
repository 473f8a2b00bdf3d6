"""Small synthetic routes for the data tests: frames are smooth textures that depend on the pose.

The image at pose (x, y, yaw) is a sum of sinusoids whose phases move with the pose, so nearby
frames correlate strongly and distant ones do not, which is what key-frame clustering needs.
"""

from __future__ import annotations

import numpy as np

from jtopo.data.route import RouteWriter


def texture(x: float, y: float, yaw: float, hw=(24, 32), scene: int = 0) -> np.ndarray:
  """`uint8 [H, W, 3]` smooth texture seen from pose (x, y, yaw); `scene` picks the pattern."""
  h, w = hw
  rng = np.random.default_rng(scene)
  freqs = rng.uniform(0.5, 3.0, size=(6, 2))
  phases = rng.uniform(0, 2 * np.pi, size=(6, 3))
  yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
  yy, xx = yy / h, xx / w
  img = np.zeros((h, w, 3))
  for k in range(6):
    arg = 2 * np.pi * (freqs[k, 0] * xx + freqs[k, 1] * yy) + 1.3 * x * freqs[k, 0] \
        + 0.9 * y + 2.0 * yaw
    img += np.sin(arg[..., None] + phases[k])
  img = (img - img.min()) / (np.ptp(img) + 1e-9)
  return (img * 255).astype(np.uint8)


def path_poses(n: int, step_m: float, offset_m: float = 0.0, loop: bool = False) -> np.ndarray:
  """`[n, 3]` poses along a gentle curve (or a circle when `loop`), `step_m` apart."""
  s = np.arange(n) * step_m
  if loop:
    r = n * step_m / (2 * np.pi) * 0.8  # a bit over one lap: the route revisits its start
    t = s / r
    return np.stack([(r + offset_m) * np.cos(t), (r + offset_m) * np.sin(t),
                     np.angle(np.exp(1j * (t + np.pi / 2)))], axis=-1)
  return np.stack([s, offset_m + 0.3 * np.sin(s / 3), 0.1 * np.cos(s / 3)], axis=-1)


def make_route(root, *, n_map: int = 40, n_query: int = 30, step_m: float = 0.25,
               depth: bool = False, hw=(24, 32), name: str = "synth", loop: bool = False,
               scene: int = 0, overwrite: bool = False, n_train=(), intrinsics=None):
  """Writes a route folder with `map_run` and `query_run` (laterally offset, other spacing),
  and a training run `train_run_<k>` of `n_train[k - 1]` frames for each entry of `n_train`
  (offset to the other side, by 0.1 k m); `intrinsics` go to `route.json` (default: none)."""
  length = n_map * step_m
  runs = [("map_run", n_map, 0.0), ("query_run", n_query, 0.15)]
  runs += [(f"train_run_{k}", n, -0.1 * k) for k, n in enumerate(n_train, 1)]
  with RouteWriter(root, name=name, source="synthetic", overwrite=overwrite,
                   intrinsics=intrinsics) as w:
    for run, n, off in runs:
      with w.traversal(run, depth=depth) as t:
        for i, (x, y, yaw) in enumerate(path_poses(n, length / n, off, loop)):
          d = (np.linspace(0.5, 4.0, hw[0] * hw[1]).reshape(hw) + 0.01 * i).astype(np.float32) \
              if depth else None
          t.add(texture(x, y, yaw, hw, scene), (x, y, yaw), timestamp_s=i * 0.1, depth_m=d)
  return root
