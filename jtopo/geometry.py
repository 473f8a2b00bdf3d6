"""SE(2) geometry in `jax.numpy`: the one place where poses are composed, inverted and encoded.

A pose is an array `[..., 3]` holding `(x_m, y_m, yaw_rad)`; every function broadcasts over the
leading axes and is safe under `jax.jit`, `jax.vmap` and `jax.grad`.

Conventions:
  * `compose(a, b)` is `a ⊕ b`: the pose `b`, expressed in the frame of `a`, moved to the world.
  * `between(a, b) = inverse(a) ⊕ b`: the relative motion from `a` to `b` in `a`'s frame
    (what VONet regresses between I_{t-1} and I_t).
  * The paper's regression target (Section 3.1) is `euler6_encode(rel) = [dx, dy, sin dθ, cos dθ]`.

>>> import jax.numpy as jnp
>>> a = jnp.array([1.0, 2.0, 0.5])
>>> b = jnp.array([0.3, -0.2, 0.1])
>>> bool(jnp.allclose(between(a, compose(a, b)), b, atol=1e-6))
True
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array

# Axes (i, j) of an SE(3) pose that become SE(2)'s (x, y); yaw is the rotation in that plane.
# KITTI cameras look along +z with y down: the ground plane is (z, x), forward motion is +x.
PROJECTIONS = {
    "kitti": (2, 0),  # (x, y, θ) = (t_z, t_x, atan2(R02, R22))
    "z_up": (0, 1),  # TUM / Cambridge / FLOC world frames: (t_x, t_y, atan2(R10, R00))
}


def wrap_angle(angle):
  """Wraps angles to [-π, π).

  >>> float(wrap_angle(jnp.array(3 * jnp.pi / 2)))  # doctest: +ELLIPSIS
  -1.570796...
  """
  angle = jnp.asarray(angle)
  return jnp.mod(angle + jnp.pi, 2 * jnp.pi) - jnp.pi


def angle_diff(a, b):
  """`a - b` on the circle, in [-π, π): no jump where either crosses ±π."""
  d = jnp.asarray(a) - jnp.asarray(b)
  return jnp.arctan2(jnp.sin(d), jnp.cos(d))


def safe_norm(x, axis: int = -1):
  """The Euclidean norm of `x` over `axis`, with a gradient of 0 (not NaN) where it is 0.

  Equal to `jnp.linalg.norm(x, axis=axis)` bit for bit (NaN stays NaN). The plain norm's
  gradient at the zero vector is `0 / 0`, and a zero increment (standing still, a padded or
  empty window slot) would poison every gradient it reaches, even multiplied by 0.

  >>> import jax
  >>> [float(v) for v in jax.grad(lambda v: safe_norm(v))(jnp.zeros(2))]
  [0.0, 0.0]
  """
  sq = jnp.sum(x * x, axis=axis)
  zero = sq == 0
  return jnp.where(zero, 0.0, jnp.sqrt(jnp.where(zero, 1.0, sq)))


def _split(p):
  p = jnp.asarray(p)
  if p.shape[-1] != 3:
    raise ValueError(f"an SE(2) pose has 3 components (x, y, yaw), got shape {p.shape}")
  return p[..., 0], p[..., 1], p[..., 2]


def compose(a, b):
  """`a ⊕ b` for poses `[..., 3]` (broadcasting). The yaw is wrapped to [-π, π)."""
  ax, ay, at = _split(a)
  bx, by, bt = _split(b)
  c, s = jnp.cos(at), jnp.sin(at)
  return jnp.stack([ax + c * bx - s * by, ay + s * bx + c * by, wrap_angle(at + bt)], axis=-1)


def inverse(a):
  """The pose `a⁻¹` with `compose(a, inverse(a)) = 0`."""
  ax, ay, at = _split(a)
  c, s = jnp.cos(at), jnp.sin(at)
  return jnp.stack([-c * ax - s * ay, s * ax - c * ay, wrap_angle(-at)], axis=-1)


def between(a, b):
  """The relative pose `a⁻¹ ⊕ b` of `b` seen from `a`, `[..., 3]`."""
  ax, ay, at = _split(a)
  bx, by, bt = _split(b)
  c, s = jnp.cos(at), jnp.sin(at)
  dx, dy = bx - ax, by - ay
  return jnp.stack([c * dx + s * dy, -s * dx + c * dy, angle_diff(bt, at)], axis=-1)


def euler6_encode(rel):
  """Relative pose `[..., 3]` -> the paper's regression target `[dx, dy, sin dθ, cos dθ]`."""
  x, y, t = _split(rel)
  return jnp.stack([x, y, jnp.sin(t), jnp.cos(t)], axis=-1)


def euler6_decode(v, eps: float = 1e-12):
  """`[..., 4]` `[dx, dy, s, c]` -> relative pose `[..., 3]`.

  The (s, c) pair a network predicts is not of unit length: it is normalised first, so the
  decoded angle is `atan2(s, c)` and the encoding of the result lies on the unit circle.
  """
  v = jnp.asarray(v)
  if v.shape[-1] != 4:
    raise ValueError(f"an Euler6 vector has 4 components [dx, dy, sin, cos], got {v.shape}")
  norm = jnp.sqrt(v[..., 2] ** 2 + v[..., 3] ** 2 + eps)
  t = jnp.arctan2(v[..., 2] / norm, v[..., 3] / norm)
  return jnp.stack([v[..., 0], v[..., 1], t], axis=-1)


def increments(poses):
  """Relative motions between consecutive poses: `[N, 3]` -> `[N-1, 3]`."""
  poses = jnp.asarray(poses)
  return between(poses[..., :-1, :], poses[..., 1:, :])


def accumulate(incs, origin=None):
  """Chains relative motions into a trajectory with `lax.scan`.

  Args:
    incs: `[N, 3]` relative poses (`increments` of a trajectory, or VO predictions).
    origin: `[3]` the first pose; zeros by default.

  Returns:
    `[N + 1, 3]` absolute poses, starting with `origin`, so that
    `accumulate(increments(p), p[0]) == p`.
  """
  incs = jnp.asarray(incs)
  if incs.ndim != 2 or incs.shape[-1] != 3:
    raise ValueError(f"accumulate expects increments of shape [N, 3], got {incs.shape}")
  if origin is None:
    origin = jnp.zeros((3,), incs.dtype)
  origin = jnp.asarray(origin, incs.dtype)

  def step(pose, inc):
    nxt = compose(pose, inc)
    return nxt, nxt

  _, traj = jax.lax.scan(step, origin, incs)
  return jnp.concatenate([origin[None], traj], axis=0)


def to_matrix(p):
  """SE(2) poses `[..., 3]` -> homogeneous matrices `[..., 3, 3]`."""
  x, y, t = _split(p)
  c, s = jnp.cos(t), jnp.sin(t)
  zero, one = jnp.zeros_like(x), jnp.ones_like(x)
  return jnp.stack([
      jnp.stack([c, -s, x], -1),
      jnp.stack([s, c, y], -1),
      jnp.stack([zero, zero, one], -1),
  ], axis=-2)


def from_matrix(m):
  """Homogeneous SE(2) matrices `[..., 3, 3]` -> poses `[..., 3]`."""
  m = jnp.asarray(m)
  return jnp.stack([m[..., 0, 2], m[..., 1, 2], jnp.arctan2(m[..., 1, 0], m[..., 0, 0])], -1)


def _xp(x):
  """numpy for numpy inputs (keeps float64 on the host), jax.numpy otherwise."""
  return np if isinstance(x, np.ndarray) else jnp


def _axes(axes: str | Sequence[int]) -> tuple[int, int]:
  if isinstance(axes, str):
    if axes not in PROJECTIONS:
      raise ValueError(f"unknown projection {axes!r}; known: {sorted(PROJECTIONS)} or (i, j)")
    return PROJECTIONS[axes]
  i, j = (int(a) for a in axes)
  if i == j or not (0 <= i < 3 and 0 <= j < 3):
    raise ValueError(f"projection axes must be two distinct indices in 0..2, got {axes}")
  return i, j


def se3_to_se2(T, axes: str | Sequence[int] = "kitti"):
  """Projects SE(3) poses `[..., 3, 4]` or `[..., 4, 4]` to SE(2) `[..., 3]`.

  numpy inputs give numpy float64 outputs; jax inputs give jax outputs (jit/vmap-safe).

  With `axes = (i, j)` the SE(2) position is `(t_i, t_j)` and the yaw the rotation in the
  (i, j) plane, `atan2(R_ji, R_ii)`. For planar motion this is an exact embedding: composing
  the projected poses equals projecting the composed poses.

  Args:
    T: camera-to-world poses.
    axes: `"kitti"` (camera z forward, y down: `(t_z, t_x, atan2(R02, R22))`), `"z_up"`
      (`(t_x, t_y, atan2(R10, R00))`, TUM-style worlds), or a pair of axis indices.
  """
  i, j = _axes(axes)
  xp = _xp(T)
  T = xp.asarray(T)
  if T.shape[-2:] not in ((3, 4), (4, 4)):
    raise ValueError(f"SE(3) poses must have shape [..., 3, 4] or [..., 4, 4], got {T.shape}")
  return xp.stack([T[..., i, 3], T[..., j, 3], xp.arctan2(T[..., j, i], T[..., i, i])], -1)


def se2_to_se3(p, axes: str | Sequence[int] = "kitti"):
  """Embeds SE(2) poses `[..., 3]` as SE(3) matrices `[..., 4, 4]` (inverse of `se3_to_se2`)."""
  i, j = _axes(axes)
  if isinstance(p, np.ndarray):  # float64 stays float64 (metrics, file conversion)
    x, y, t = p[..., 0], p[..., 1], p[..., 2]
    T = np.broadcast_to(np.eye(4), x.shape + (4, 4)).copy()
    T[..., i, i], T[..., i, j], T[..., j, i], T[..., j, j] = (np.cos(t), -np.sin(t), np.sin(t),
                                                              np.cos(t))
    T[..., i, 3], T[..., j, 3] = x, y
    return T
  x, y, t = _split(p)
  c, s = jnp.cos(t), jnp.sin(t)
  T = jnp.broadcast_to(jnp.eye(4, dtype=c.dtype), x.shape + (4, 4))
  T = T.at[..., i, i].set(c).at[..., i, j].set(-s).at[..., j, i].set(s).at[..., j, j].set(c)
  return T.at[..., i, 3].set(x).at[..., j, 3].set(y)


def quat_to_rotation(q, order: str = "xyzw"):
  """Unit quaternions `[..., 4]` -> rotation matrices `[..., 3, 3]` (numpy, float64).

  `order` is `"xyzw"` (TUM) or `"wxyz"` (Cambridge Landmarks, FLOC); the quaternion is
  normalised first.
  """
  q = np.asarray(q, np.float64)
  if order == "wxyz":
    w, x, y, z = np.moveaxis(q, -1, 0)
  elif order == "xyzw":
    x, y, z, w = np.moveaxis(q, -1, 0)
  else:
    raise ValueError(f"quaternion order must be 'xyzw' or 'wxyz', got {order!r}")
  n = np.sqrt(w * w + x * x + y * y + z * z)
  w, x, y, z = w / n, x / n, y / n, z / n
  return np.stack([
      np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
      np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
      np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
  ], -2)


def rotation_to_quat(R, order: str = "xyzw"):
  """Rotation matrices `[..., 3, 3]` -> unit quaternions `[..., 4]` with w >= 0 (numpy)."""
  if order not in ("xyzw", "wxyz"):
    raise ValueError(f"quaternion order must be 'xyzw' or 'wxyz', got {order!r}")
  R = np.asarray(R, np.float64)
  g = lambda a, b: R[..., a, b]
  tr = g(0, 0) + g(1, 1) + g(2, 2)
  # Shepperd's method: take the root of the largest of 4w², 4x², 4y², 4z² for stability.
  sq = np.sqrt(np.maximum(np.stack([1 + tr, 1 + 2 * g(0, 0) - tr, 1 + 2 * g(1, 1) - tr,
                                    1 + 2 * g(2, 2) - tr], -1), 1e-300))
  a, b, c = g(2, 1) - g(1, 2), g(0, 2) - g(2, 0), g(1, 0) - g(0, 1)
  d, e, f = g(0, 1) + g(1, 0), g(0, 2) + g(2, 0), g(1, 2) + g(2, 1)
  # One candidate (x, y, z, w) per choice of pivot, each scaled by 1 / (2 r_pivot).
  cases = np.stack([
      np.stack([a, b, c, sq[..., 0] ** 2], -1) / (2 * sq[..., 0:1]),
      np.stack([sq[..., 1] ** 2, d, e, a], -1) / (2 * sq[..., 1:2]),
      np.stack([d, sq[..., 2] ** 2, f, b], -1) / (2 * sq[..., 2:3]),
      np.stack([e, f, sq[..., 3] ** 2, c], -1) / (2 * sq[..., 3:4]),
  ], -2)
  k = np.argmax(sq, -1)
  q = np.take_along_axis(cases, k[..., None, None], -2)[..., 0, :]
  q = q / np.linalg.norm(q, axis=-1, keepdims=True)
  q = np.where(q[..., 3:4] < 0, -q, q)
  return q[..., [3, 0, 1, 2]] if order == "wxyz" else q


# --- float64 numpy twins, for the host side of the fusion (georeferenced coordinates) ---------


def compose_np(a, b):
  """`compose` in float64 numpy (no jax: exact to 1e-9 m at UTM-size coordinates)."""
  a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
  c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
  t = np.mod(a[..., 2] + b[..., 2] + np.pi, 2 * np.pi) - np.pi
  return np.stack([a[..., 0] + c * b[..., 0] - s * b[..., 1],
                   a[..., 1] + s * b[..., 0] + c * b[..., 1], t], axis=-1)


def between_np(a, b):
  """`between` in float64 numpy."""
  a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
  c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
  dx, dy = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
  d = b[..., 2] - a[..., 2]
  return np.stack([c * dx + s * dy, -s * dx + c * dy, np.arctan2(np.sin(d), np.cos(d))], -1)


def vo_targets_np(a, b):
  """VONet's labels of the pairs `a -> b` (poses `[..., 3]`): `(euler6 [..., 4], rel [..., 3])`.

  `rel = between(a, b)` and `euler6 = euler6_encode(rel)`, both float32, computed as float32
  after moving each pair to the origin of `a` (translation-invariant), so routes far from the
  origin lose nothing. Numpy, no jax: the data pipelines call it per example.

  >>> t, r = vo_targets_np(np.array([5e5, 0.0, np.pi / 2]), np.array([5e5, 1.0, np.pi / 2]))
  >>> np.round(t, 6).tolist(), r.dtype.name  # 1 m along the heading: straight ahead
  ([1.0, -0.0, 0.0, 1.0], 'float32')
  """
  a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
  d = (b[..., :2] - a[..., :2]).astype(np.float32)
  at, bt = a[..., 2].astype(np.float32), b[..., 2].astype(np.float32)
  c, s = np.cos(at), np.sin(at)
  dt = np.arctan2(np.sin(bt - at), np.cos(bt - at))
  rel = np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1], dt], -1)
  euler6 = np.stack([rel[..., 0], rel[..., 1], np.sin(rel[..., 2]), np.cos(rel[..., 2])], -1)
  return euler6.astype(np.float32), rel.astype(np.float32)


def increments_np(poses):
  """`increments` in float64 numpy: `[N, 3]` -> `[N - 1, 3]`."""
  poses = np.asarray(poses, np.float64)
  return between_np(poses[:-1], poses[1:])


def accumulate_np(incs, origin=None):
  """`accumulate` in float64 numpy, vectorised (cumulative sums): `[N, 3]` -> `[N + 1, 3]`.

  >>> p = accumulate_np(np.array([[1.0, 0.0, np.pi / 2], [1.0, 0.0, 0.0]]), [5e5, 5.4e6, 0.0])
  >>> np.round(p[-1] - [5e5, 5.4e6, 0.0], 9).tolist()
  [1.0, 1.0, 1.570796327]
  """
  incs = np.asarray(incs, np.float64).reshape(-1, 3)
  origin = np.zeros(3) if origin is None else np.asarray(origin, np.float64)
  yaw = origin[2] + np.concatenate([[0.0], np.cumsum(incs[:, 2])])
  c, s = np.cos(yaw[:-1]), np.sin(yaw[:-1])
  step = np.stack([c * incs[:, 0] - s * incs[:, 1], s * incs[:, 0] + c * incs[:, 1]], -1)
  xy = origin[:2] + np.concatenate([np.zeros((1, 2)), np.cumsum(step, axis=0)])
  return np.concatenate([xy, (np.mod(yaw + np.pi, 2 * np.pi) - np.pi)[:, None]], axis=-1)
