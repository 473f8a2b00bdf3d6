"""SE(2) geometry: identities, round trips, jit/vmap/grad agreement, SE(3) projection."""

import math

import chex
import hypothesis.extra.numpy as hnp
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.spatial.transform import Rotation

from jtopo import geometry as g

finite = st.floats(-50, 50, allow_nan=False, allow_infinity=False, width=32)
angles = st.floats(-10, 10, allow_nan=False, allow_infinity=False, width=32)
pose = st.tuples(finite, finite, angles).map(lambda t: np.array(t, np.float32))


def assert_pose_close(a, b, atol=1e-4):
  a, b = np.asarray(a), np.asarray(b)
  np.testing.assert_allclose(a[..., :2], b[..., :2], atol=atol)
  np.testing.assert_allclose(np.asarray(g.angle_diff(a[..., 2], b[..., 2])), 0, atol=atol)


@settings(max_examples=60, deadline=None)
@given(pose)
def test_compose_with_inverse_is_identity(p):
  assert_pose_close(g.compose(p, g.inverse(p)), np.zeros(3), atol=2e-4)
  assert_pose_close(g.compose(g.inverse(p), p), np.zeros(3), atol=2e-4)


@settings(max_examples=60, deadline=None)
@given(pose, pose)
def test_between_inverts_compose(a, b):
  assert_pose_close(g.between(a, g.compose(a, b)), b, atol=5e-4)
  assert_pose_close(g.compose(a, g.between(a, b)), b, atol=5e-4)


@settings(max_examples=40, deadline=None)
@given(pose, pose, pose)
def test_compose_is_associative(a, b, c):
  assert_pose_close(g.compose(g.compose(a, b), c), g.compose(a, g.compose(b, c)), atol=1e-3)


def test_compose_matches_matrices():
  rng = np.random.default_rng(0)
  a, b = rng.normal(size=(2, 20, 3)) * [5, 5, 3]
  want = g.from_matrix(g.to_matrix(a) @ g.to_matrix(b))
  assert_pose_close(g.compose(a, b), want)


def test_known_compose():
  # Standing at (1, 0) facing +y, step 2 m forward: end at (1, 2) still facing +y.
  out = g.compose(jnp.array([1.0, 0.0, math.pi / 2]), jnp.array([2.0, 0.0, 0.0]))
  np.testing.assert_allclose(out, [1.0, 2.0, math.pi / 2], atol=1e-6)


@pytest.mark.parametrize("angle, wrapped", [
    (math.pi, -math.pi), (-math.pi, -math.pi), (3 * math.pi, -math.pi), (math.pi - 1e-3,
                                                                          math.pi - 1e-3),
    (2 * math.pi + 0.5, 0.5), (-2 * math.pi - 0.5, -0.5), (0.0, 0.0)])
def test_wrap_angle_at_pi(angle, wrapped):
  with jax.enable_x64(True):
    assert float(g.wrap_angle(jnp.float64(angle))) == pytest.approx(wrapped, abs=1e-12)


def test_angle_diff_has_no_jump_at_pi():
  a = jnp.array(math.pi - 0.01)
  b = jnp.array(-math.pi + 0.01)
  assert float(g.angle_diff(b, a)) == pytest.approx(0.02, abs=1e-5)
  assert float(g.angle_diff(a, b)) == pytest.approx(-0.02, abs=1e-5)


@settings(max_examples=60, deadline=None)
@given(pose)
def test_euler6_round_trip(p):
  enc = g.euler6_encode(p)
  assert enc.shape == (4,)
  np.testing.assert_allclose(float(enc[2] ** 2 + enc[3] ** 2), 1.0, atol=1e-5)
  assert_pose_close(g.euler6_decode(enc), jnp.array([p[0], p[1], g.wrap_angle(p[2])]))


def test_euler6_decode_normalises_the_sin_cos_pair():
  # A network predicting (s, c) = (3, 3) means 45 degrees, whatever the pair's length.
  out = g.euler6_decode(jnp.array([1.0, 2.0, 3.0, 3.0]))
  np.testing.assert_allclose(out, [1.0, 2.0, math.pi / 4], atol=1e-6)
  np.testing.assert_allclose(g.euler6_decode(jnp.array([[0, 0, -0.5, 0.0]]))[0, 2], -math.pi / 2,
                             atol=1e-6)


@settings(max_examples=25, deadline=None)
@given(hnp.arrays(np.float32, st.tuples(st.integers(2, 30), st.just(3)),
                  elements=st.floats(-3, 3, width=32)))
def test_increments_accumulate_round_trip(traj):
  traj = traj.copy()
  traj[:, :2] = np.cumsum(traj[:, :2], axis=0)  # a path, not a cloud
  out = g.accumulate(g.increments(traj), traj[0])
  assert out.shape == traj.shape
  assert_pose_close(out, traj, atol=2e-3)


def test_accumulate_known_square():
  # Four 1 m steps, each turning left by 90 degrees, close a unit square.
  inc = jnp.tile(jnp.array([1.0, 0.0, math.pi / 2]), (4, 1))
  traj = g.accumulate(inc)
  np.testing.assert_allclose(traj[:, :2], [[0, 0], [1, 0], [1, 1], [0, 1], [0, 0]], atol=1e-5)


def test_accumulate_rejects_bad_shapes():
  with pytest.raises(ValueError, match=r"\[N, 3\]"):
    g.accumulate(jnp.zeros((4, 4)))
  with pytest.raises(ValueError, match="3 components"):
    g.compose(jnp.zeros(4), jnp.zeros(3))


def test_jit_and_vmap_match_eager():
  rng = np.random.default_rng(1)
  a, b = jnp.asarray(rng.normal(size=(2, 16, 3)), jnp.float32)
  for fn in (g.compose, g.between):
    eager = fn(a, b)
    np.testing.assert_allclose(jax.jit(fn)(a, b), eager, atol=1e-6)
    np.testing.assert_allclose(jax.vmap(fn)(a, b), eager, atol=1e-6)
  for fn in (g.inverse, g.euler6_encode, g.wrap_angle):
    np.testing.assert_allclose(jax.jit(fn)(a), fn(a), atol=1e-6)
    np.testing.assert_allclose(jax.vmap(fn)(a), fn(a), atol=1e-6)
  enc = g.euler6_encode(a)
  np.testing.assert_allclose(jax.vmap(g.euler6_decode)(enc), g.euler6_decode(enc), atol=1e-6)
  # accumulate over a batch of trajectories.
  incs = jnp.asarray(rng.normal(size=(5, 10, 3)), jnp.float32)
  batched = jax.jit(jax.vmap(g.accumulate))(incs)
  for i in range(5):
    np.testing.assert_allclose(batched[i], g.accumulate(incs[i]), atol=1e-5)


def test_accumulate_compiles_once_per_shape():
  @jax.jit
  @chex.assert_max_traces(n=1)
  def run(incs):
    return g.accumulate(incs)

  chex.clear_trace_counter()
  for seed in range(3):
    run(jnp.asarray(np.random.default_rng(seed).normal(size=(12, 3)), jnp.float32))


def test_grad_through_compose_matches_finite_differences():
  with jax.enable_x64(True):
    a = jnp.array([0.3, -1.2, 0.7], jnp.float64)
    b = jnp.array([1.5, 0.4, -0.2], jnp.float64)
    f = lambda a: jnp.sum(g.compose(a, b)[:2] ** 2) + jnp.sin(g.between(a, b)[2])
    grad = jax.grad(f)(a)
    eps = 1e-6
    fd = [(f(a + eps * e) - f(a - eps * e)) / (2 * eps) for e in jnp.eye(3)]
    np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-8)


def _planar_camera(x, y, theta):
  """A KITTI camera pose (z forward, y down) at ground position (x, y) with heading theta."""
  R = Rotation.from_rotvec([0.0, theta, 0.0]).as_matrix()  # rotation about the camera's y axis
  T = np.eye(4)
  T[:3, :3] = R
  T[:3, 3] = [y, 0.3, x]  # t_x = lateral, t_z = forward
  return T


def test_se3_to_se2_kitti_axes():
  T = _planar_camera(4.0, -1.0, 0.3)
  np.testing.assert_allclose(g.se3_to_se2(T, "kitti"), [4.0, -1.0, 0.3], atol=1e-12)
  # numpy in, float64 out: no loss of precision for metrics and converters.
  assert g.se3_to_se2(np.stack([T, T]), "kitti").dtype == np.float64


def test_se3_to_se2_is_an_exact_embedding_of_planar_motion():
  rng = np.random.default_rng(2)
  p = rng.normal(size=(2, 3))
  Ta, Tb = (_planar_camera(*q) for q in p)
  projected_product = g.se3_to_se2(Ta @ Tb, "kitti")
  product_of_projections = g.compose(g.se3_to_se2(Ta), g.se3_to_se2(Tb))
  assert_pose_close(projected_product, product_of_projections, atol=1e-5)


def test_se3_to_se2_z_up_axes_and_round_trip():
  T = np.eye(4)
  T[:3, :3] = Rotation.from_euler("z", 1.1).as_matrix()
  T[:3, 3] = [2.0, 3.0, 9.0]
  np.testing.assert_allclose(g.se3_to_se2(T, "z_up"), [2.0, 3.0, 1.1], atol=1e-12)
  p = np.array([[1.0, 2.0, -2.5], [0.0, -4.0, 3.0]])
  for axes in ("kitti", "z_up", (1, 2)):
    np.testing.assert_allclose(g.se3_to_se2(g.se2_to_se3(p, axes), axes), p, atol=1e-12)
  with pytest.raises(ValueError, match="unknown projection"):
    g.se3_to_se2(T, "y_up_typo")


def test_quaternion_round_trip():
  R = Rotation.random(50, random_state=3).as_matrix()
  for order in ("xyzw", "wxyz"):
    q = g.rotation_to_quat(R, order)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-12)
    np.testing.assert_allclose(g.quat_to_rotation(q, order), R, atol=1e-12)
  np.testing.assert_allclose(g.rotation_to_quat(R), Rotation.from_matrix(R).as_quat() *
                             np.sign(Rotation.from_matrix(R).as_quat()[:, 3:]), atol=1e-12)
