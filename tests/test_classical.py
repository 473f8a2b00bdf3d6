"""Classical baselines: ORB VO and place recognition on REAL KITTI frames, RGB-D VO on a
rendered scene with exact depth (the KITTI clips carry no depth), HOG known answers."""

from __future__ import annotations

import functools

import cv2
import numpy as np
import pytest

from jtopo import geometry, metrics, poses
from jtopo.models import classical as C
from tests.conftest import require_shared


@functools.lru_cache(maxsize=None)
def _kitti_clip(name):
  root = require_shared("data", "kitti_clips", name)
  files = sorted((root / "image_l").glob("*.png"))
  frames = tuple(cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) for f in files)
  P0 = np.loadtxt(root / "calib.txt")[0].reshape(3, 4)
  T, _ = poses.read_kitti(root / "poses.txt")
  return frames, (P0[0, 0], P0[1, 1], P0[0, 2], P0[1, 2]), T


def kitti_clip(name):
  # Skips (or fails under JTOPO_REQUIRE_SHARED=1) before the cache sees the call.
  require_shared("data", "kitti_clips", name)
  return _kitti_clip(name)


# Measured (2026-12-14): 06 0.63 % / 0.014 deg/m, the turn 1.57 % / 0.014 deg/m.
@pytest.mark.parametrize("clip,max_t_percent", [("kitti06_0000_0050", 1.5),
                                                ("kitti_turn_51", 3.0)])
def test_mono_orb_vo_with_gt_scale_on_kitti(clip, max_t_percent):
  frames, intrinsics, T = kitti_clip(clip)
  gt = geometry.se3_to_se2(T)
  inc, info = C.orb_mono_vo(frames, intrinsics, C.step_lengths(T), return_info=True)
  assert inc.shape == (len(frames) - 1, 3)
  assert not info["failed"].any() and info["inliers"].min() >= 50
  gt_inc = np.asarray(geometry.increments(gt))
  # Heading per step within 0.5 degrees, forward motion within 5 cm of the (given) length.
  assert np.max(np.abs(geometry.angle_diff(inc[:, 2], gt_inc[:, 2]))) < np.radians(0.5)
  assert np.max(np.abs(inc[:, 0] - gt_inc[:, 0])) < 0.05
  est = np.asarray(geometry.accumulate(inc, gt[0]))
  res = metrics.kitti_errors(gt, est, lengths=(10, 20, 30, 40), step=1)
  assert res.t_err_percent < max_t_percent, res
  assert res.r_err_deg_per_m < 0.05, res
  # The turn clip's ~98 degrees must be recovered.
  total_yaw = np.degrees(np.sum(inc[:, 2]))
  gt_yaw = np.degrees(np.sum(gt_inc[:, 2]))
  assert abs(total_yaw - gt_yaw) < 2.0, (total_yaw, gt_yaw)


def test_mono_vo_needs_one_length_per_step():
  frames = [np.zeros((32, 32), np.uint8)] * 3
  with pytest.raises(ValueError, match="step lengths"):
    C.orb_mono_vo(frames, (30, 30, 16, 16), [1.0])


def _query_run(frames, seed):
  # The second traversal: other frames of the route, darker, with sensor noise.
  rng = np.random.default_rng(seed)
  out = []
  for f in frames:
    g = f.astype(np.float32) * 0.7 + 10 + rng.normal(0, 4, f.shape)
    out.append(np.clip(g, 0, 255).astype(np.uint8))
  return out


@pytest.mark.parametrize("clip", ["kitti06_0000_0050", "kitti_turn_51"])
@pytest.mark.parametrize("method", ["hog", "seqslam"])
def test_place_recognition_on_kitti(clip, method):
  frames, _, T = kitti_clip(clip)
  map_frames, query = list(frames[0::2]), _query_run(frames[1::2], 0)
  if method == "hog":
    pred = C.hog_nearest_neighbour(map_frames, query)
  else:
    pred = C.seqslam(map_frames, query, seq_len=5)
  assert pred.shape == (len(query),)
  # Query frame 2i+1 lies between map frames i and i+1 (2i and 2i+2 of the clip, ~1.2 m away).
  xyz = T[:, :3, 3]
  dist_m = np.linalg.norm(xyz[0::2][pred] - xyz[1::2], axis=1)
  accuracy = np.mean(dist_m < 1.5)
  assert accuracy >= 0.9, (accuracy, pred)


def test_hog_known_answers():
  h, w = 64, 128
  vertical_edge = np.zeros((h, w), np.uint8)
  vertical_edge[:, w // 2:] = 200  # gradient along x: orientation 0 deg
  d = C.hog_descriptor(vertical_edge, size=(w, h)).reshape(-1, 9)
  energy = d.sum(0)
  assert energy[[0, 8]].sum() > 0.99 * energy.sum()  # 0 deg sits between bins 8 and 0
  horizontal_edge = vertical_edge.T.copy()  # gradient along y: 90 deg, bin 4's centre
  d = C.hog_descriptor(cv2.resize(horizontal_edge, (w, h)), size=(w, h)).reshape(-1, 9)
  assert d.sum(0)[4] > 0.99 * d.sum()
  assert C.hog_descriptor(vertical_edge, size=(w, h)).shape == (7 * 15 * 4 * 9,)
  # Brightness and contrast changes leave HOG unchanged up to clipping (block normalisation).
  rng = np.random.default_rng(0)
  img = rng.integers(0, 120, (h, w)).astype(np.uint8)
  a, b = C.hog_descriptor(img), C.hog_descriptor((img * 2 + 5).astype(np.uint8))
  np.testing.assert_allclose(a, b, atol=1e-3)


# --- RGB-D: a rendered box room with exact depth ----------------------------------------------

def _texture(seed, n=96, scale=8):
  rng = np.random.default_rng(seed)
  t = rng.integers(0, 256, (n, n)).astype(np.uint8)
  t = cv2.resize(t, (n * scale, n * scale), interpolation=cv2.INTER_NEAREST)
  return cv2.GaussianBlur(t, (3, 3), 0).astype(np.float32)


def _render_room(pose_se2, intrinsics, size=(320, 240)):
  """Grey image and depth of a camera (x right, y down, z forward) at SE(2) `pose_se2` (KITTI
  axes: (z, x, yaw)) inside a textured 8 m x 20 m room (floor, ceiling, three walls)."""
  w, h = size
  fx, fy, cx, cy = intrinsics
  u, v = np.meshgrid(np.arange(w) + 0.0, np.arange(h) + 0.0)
  rays = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], -1)  # camera, z = 1
  Tw = geometry.se2_to_se3(np.asarray(pose_se2, np.float64))
  R, o = Tw[:3, :3], Tw[:3, 3]
  d = rays @ R.T
  # planes: (axis, coordinate, texture axes, seed)
  planes = [(1, 1.5, (0, 2), 1), (1, -2.0, (0, 2), 2), (2, 12.0, (0, 1), 3),
            (0, -4.0, (2, 1), 4), (0, 4.0, (2, 1), 5)]
  best_t = np.full((h, w), np.inf)
  img = np.zeros((h, w), np.float32)
  for axis, c, (a1, a2), seed in planes:
    with np.errstate(divide="ignore", invalid="ignore"):
      t = (c - o[axis]) / d[..., axis]
    t = np.where(np.isfinite(t), t, -1.0)  # rays parallel to the plane never hit it
    hit = (t > 0) & (t < best_t)
    p = o + np.maximum(t, 0.0)[..., None] * d
    tex = _texture(seed)
    px = np.mod(p[..., a1] * 60.0, tex.shape[1] - 1).astype(np.float32)
    py = np.mod(p[..., a2] * 60.0, tex.shape[0] - 1).astype(np.float32)
    val = cv2.remap(tex, px, py, cv2.INTER_LINEAR)
    img = np.where(hit, val, img)
    best_t = np.where(hit, t, best_t)
  depth = best_t.astype(np.float32)  # rays have camera z = 1, so t is the depth along z
  return np.clip(img, 0, 255).astype(np.uint8), depth


def test_rgbd_orb_pnp_vo_is_metric_on_a_rendered_room():
  intrinsics = (250.0, 250.0, 160.0, 120.0)
  gt_inc = np.array([[0.30, 0.02, np.radians(2.0)], [0.25, -0.03, np.radians(-3.0)],
                     [0.35, 0.00, np.radians(1.5)], [0.20, 0.05, np.radians(4.0)]])
  pose_list = [np.array([-6.0, 0.0, 0.0])]
  for inc in gt_inc:
    pose_list.append(np.asarray(geometry.compose(pose_list[-1], inc)))
  rendered = [_render_room(p, intrinsics) for p in pose_list]
  frames, depths = [r[0] for r in rendered], [r[1] for r in rendered]
  est, info = C.orb_rgbd_vo(frames, depths, intrinsics, return_info=True)
  assert est.shape == (4, 3)
  assert not info["failed"].any()
  np.testing.assert_allclose(est[:, :2], gt_inc[:, :2], atol=0.02)  # metres, no GT scale
  np.testing.assert_allclose(est[:, 2], gt_inc[:, 2], atol=np.radians(0.3))
  # Depth in the wrong unit (mm read as m would be 1000x; here 2x) scales the estimate.
  est2 = C.orb_rgbd_vo(frames, [2 * d for d in depths], intrinsics)
  np.testing.assert_allclose(est2[:, :2], 2 * gt_inc[:, :2], atol=0.05)
  # A route whose SE(2) frame has y to the left ("flu", e.g. ViZDoom) gets the mirror image.
  flu = C.orb_rgbd_vo(frames, depths, intrinsics, axes="flu")
  np.testing.assert_allclose(flu, est * [1.0, -1.0, -1.0], atol=1e-12)


def _textured_frames(n, seed):
  rng = np.random.default_rng(seed)
  return [cv2.GaussianBlur(rng.integers(0, 255, (48, 64), dtype=np.uint8), (5, 5), 1.5)
          for _ in range(n)]


def test_hog_distances_agree_with_the_nearest_neighbour():
  map_frames = _textured_frames(6, 0)
  query = _query_run(map_frames[::-1], 1)
  d = C.hog_distances(map_frames, query)
  assert d.shape == (6, 6) and d.dtype == np.float64 and np.all(d >= 0)
  np.testing.assert_array_equal(np.argmin(d, 1), C.hog_nearest_neighbour(map_frames, query))
  np.testing.assert_array_equal(np.argmin(d, 1), np.arange(6)[::-1])
  self_d = C.hog_distances(map_frames, map_frames)
  np.testing.assert_allclose(np.diag(self_d), 0.0, atol=1e-3)
  np.testing.assert_allclose(self_d, self_d.T, atol=1e-4)


def test_seqslam_scores_are_lowest_on_the_matching_sequence():
  map_frames = _textured_frames(20, 2)
  query = _query_run(map_frames[5:15], 3)  # query frame i is map frame i + 5
  s = C.seqslam_scores(map_frames, query, seq_len=4, velocities=[1.0])
  assert s.shape == (10, 20)
  np.testing.assert_array_equal(np.argmin(s, 1), np.arange(10) + 5)
  np.testing.assert_array_equal(C.seqslam(map_frames, query, seq_len=4, velocities=[1.0]),
                                np.arange(10) + 5)


def test_place_probabilities_known_answer():
  # One node 2 below the K - 1 others, which lie at the median: each of them weighs 1/K^2
  # of the best, so p_best = 1 / (1 + (K - 1) / K^2).
  K = 10
  nodes, p = C.place_probabilities(np.array([[3.0] * 4 + [1.0] + [3.0] * 5]), top_k=5)
  assert nodes[0, 0] == 4
  np.testing.assert_allclose(p[0, 0], 1.0 / (1.0 + (K - 1) / K**2))
  np.testing.assert_allclose(p[0, 1:], p[0, 0] / K**2)
  np.testing.assert_allclose(p.sum(), 1.0 / (1.0 + (K - 1) / K**2) * (1 + 4 / K**2))
  # A node halfway between the best and the median weighs 1/K of the best.
  _, p = C.place_probabilities(np.array([[0.0, 1.0] + [2.0] * 8]), top_k=3)
  np.testing.assert_allclose(p[0, 1] / p[0, 0], 1 / K)
  np.testing.assert_allclose(p[0, 2] / p[0, 0], 1 / K**2)


def test_place_probabilities_rules():
  rng = np.random.default_rng(0)
  d = rng.uniform(0, 5, (50, 30))
  nodes, p = C.place_probabilities(d)
  assert nodes.shape == p.shape == (50, 5)
  assert np.all((p >= 0) & (p <= 1)) and np.all(p.sum(1) <= 1.0)
  assert np.all(np.diff(p, axis=1) <= 0)
  np.testing.assert_array_equal(nodes, np.argsort(d, 1, kind="stable")[:, :5])
  # Scale-free: the rule sees only the frame's own distances.
  n2, p2 = C.place_probabilities(7.0 * d + 3.0)
  np.testing.assert_array_equal(n2, nodes)
  np.testing.assert_allclose(p2, p)
  # Every node alike: uniform; one node: certain; fewer nodes than top_k: all of them.
  np.testing.assert_allclose(C.place_probabilities(np.ones((2, 8)))[1], 1 / 8)
  np.testing.assert_allclose(C.place_probabilities(np.array([[4.0]]))[1], [[1.0]])
  n3, p3 = C.place_probabilities(np.array([[2.0, 1.0, 3.0]]))
  assert n3.tolist() == [[1, 0, 2]]
  np.testing.assert_allclose(p3.sum(), 1.0)
  with pytest.raises(ValueError, match="finite"):
    C.place_probabilities(np.array([[1.0, np.nan]]))
