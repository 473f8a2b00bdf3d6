"""The KITTI odometry metric (devkit-exact), ATE and place accuracy on known answers."""

import math

import numpy as np
import pytest

from jtopo import geometry, metrics, poses


def _straight(n, step_m=1.0):
  return np.stack([np.arange(n) * step_m, np.zeros(n), np.zeros(n)], -1)


def _devkit_reference(gt, est, lengths, step=10):
  """A literal transcription of the devkit's loops (the spec), for cross-checking."""
  dist = [0.0]
  for i in range(1, len(gt)):
    dist.append(dist[-1] + np.linalg.norm(gt[i, :3, 3] - gt[i - 1, :3, 3]))
  t_errs, r_errs = [], []
  for first in range(0, len(gt), step):
    for L in lengths:
      last = -1
      for i in range(first, len(dist)):
        if dist[i] > dist[first] + L:
          last = i
          break
      if last == -1:
        continue
      dg = np.linalg.inv(gt[first]) @ gt[last]
      de = np.linalg.inv(est[first]) @ est[last]
      e = np.linalg.inv(de) @ dg
      t_errs.append(np.linalg.norm(e[:3, 3]) / L)
      r_errs.append(math.acos(max(min(0.5 * (np.trace(e[:3, :3]) - 1), 1.0), -1.0)) / L)
  return 100 * np.mean(t_errs), np.degrees(np.mean(r_errs)), len(t_errs)


def test_real_orb_slam_on_kitti_00_matches_the_devkit(shared_path):
  gt, _ = poses.read_kitti(shared_path("data", "kitti_gt", "00.txt"))
  est, _ = poses.read_kitti(shared_path("data", "kitti_gt", "KITTI_00_ORB.txt"))
  r = metrics.kitti_errors(gt, est)
  # The KITTI devkit's values for ORB-SLAM on 00: 0.699734 % and 0.0025335 deg/m.
  assert r.t_err_percent == pytest.approx(0.699734, rel=1e-4)
  assert r.r_err_deg_per_m == pytest.approx(0.0025335, rel=1e-4)
  assert len(r.per_length) == 8
  assert sum(p.num_segments for p in r.per_length) == r.num_segments


def test_vectorised_metric_equals_the_literal_devkit_loops(shared_path):
  gt, _ = poses.read_kitti(shared_path("data", "kitti_gt", "00.txt"))
  est, _ = poses.read_kitti(shared_path("data", "kitti_gt", "KITTI_00_SPTAM.txt"))
  gt, est = gt[:800], est[:800]
  r = metrics.kitti_errors(gt, est, lengths=metrics.SHORT_LENGTHS_M)
  t, rot, n = _devkit_reference(gt, est, metrics.SHORT_LENGTHS_M)
  assert r.num_segments == n
  assert r.t_err_percent == pytest.approx(t, rel=1e-12)
  assert r.r_err_deg_per_m == pytest.approx(rot, rel=1e-12)


def test_perfect_estimate_has_zero_error():
  gt = _straight(300)
  r = metrics.kitti_errors(gt, gt, lengths=(10, 50))
  assert r.t_err_percent == 0.0 and r.r_err_deg_per_m == 0.0
  assert metrics.ate(gt, gt) == 0.0


def test_pure_scale_error():
  # Frames 0.5 m apart; a segment of length L ends at the first frame beyond L, i.e. L + 0.5 m
  # of true travel, of which a 5 % scale error leaves 0.05 (L + 0.5) m of translation error.
  gt = _straight(401, 0.5)
  est = gt * [1.05, 1.0, 1.0]
  lengths = (10, 20, 40)
  r = metrics.kitti_errors(gt, est, lengths=lengths)
  # The headline value is the plain mean over segments; a start frame f has a segment of
  # length L when frame f + 2L + 1 exists.
  per_segment = [0.05 * (L + 0.5) / L for L in lengths for f in range(0, 401, 10)
                 if f + 2 * L + 1 <= 400]
  want = np.mean(per_segment) * 100
  assert r.num_segments == len(per_segment)
  assert r.t_err_percent == pytest.approx(want, rel=1e-9)
  assert r.r_err_deg_per_m == pytest.approx(0.0, abs=1e-9)
  for p in r.per_length:
    assert p.t_err_percent == pytest.approx(5.0 * (p.length_m + 0.5) / p.length_m, rel=1e-9)


def test_constant_yaw_drift():
  # The estimate turns by d radians more per frame than the truth: over a segment of k frames
  # the relative rotation error is k * d, so r_err = k d / L exactly.
  n, d = 300, 1e-3
  gt_inc = np.tile([1.0, 0.0, 0.0], (n - 1, 1))
  est_inc = gt_inc + [0.0, 0.0, d]
  gt = np.asarray(geometry.accumulate(gt_inc), np.float64)
  with_drift = np.asarray(geometry.accumulate(est_inc.astype(np.float32)), np.float64)
  r = metrics.kitti_errors(gt, with_drift, lengths=(20,))
  k = 21  # frames 1 m apart: the first frame strictly beyond 20 m is 21 frames on
  assert r.r_err_deg_per_m == pytest.approx(math.degrees(k * d / 20), rel=1e-3)


def test_se2_and_se3_inputs_agree(shared_path):
  gt3, _ = poses.read_kitti(shared_path("data", "kitti_gt", "07.txt"))
  rng = np.random.default_rng(0)
  gt2 = geometry.se3_to_se2(gt3, "kitti")
  inc = np.asarray(geometry.increments(gt2), np.float64)
  noisy = inc * (1 + 0.02 * rng.normal(size=inc.shape))
  est2 = np.asarray(geometry.accumulate(noisy, gt2[0]), np.float64)
  a = metrics.kitti_errors(gt2, est2, lengths=(100, 200))
  b = metrics.kitti_errors(geometry.se2_to_se3(gt2, "kitti"), geometry.se2_to_se3(est2, "kitti"),
                           lengths=(100, 200))
  assert a.t_err_percent == pytest.approx(b.t_err_percent, rel=1e-9)
  assert a.r_err_deg_per_m == pytest.approx(b.r_err_deg_per_m, rel=1e-6)
  assert a.r_err_deg_per_m > 0 and a.num_segments == b.num_segments > 0


def test_short_route_without_segments_is_nan_not_a_crash():
  r = metrics.kitti_errors(_straight(20), _straight(20), lengths=(100,))
  assert r.num_segments == 0 and math.isnan(r.t_err_percent)


def test_mismatched_lengths_rejected():
  with pytest.raises(ValueError, match="the same frames"):
    metrics.kitti_errors(_straight(10), _straight(11))
  with pytest.raises(ValueError, match="NaN"):
    metrics.kitti_errors(_straight(10), _straight(10) * np.nan)


def test_ate_with_and_without_alignment():
  gt = np.stack([np.cos(np.linspace(0, 3, 50)) * 10, np.sin(np.linspace(0, 3, 50)) * 10,
                 np.zeros(50)], -1)
  moved = np.asarray(geometry.compose(np.array([5.0, -2.0, 0.7]), gt), np.float64)
  assert metrics.ate(gt, moved) > 1.0
  assert metrics.ate(gt, moved, align="se2") == pytest.approx(0.0, abs=1e-4)
  offset = gt + [0.3, 0.4, 0.0]
  assert metrics.ate(gt, offset) == pytest.approx(0.5, rel=1e-9)
  T = geometry.se2_to_se3(gt, "kitti")
  T2 = geometry.se2_to_se3(moved, "kitti")
  assert metrics.ate(T, T2, align="se3") == pytest.approx(0.0, abs=1e-4)
  assert metrics.ate(T, T2, align="se2") == pytest.approx(0.0, abs=1e-4)


def test_place_accuracy_within_radius():
  gt = np.zeros((4, 2))
  pred = np.array([[0.5, 0.0], [1.0, 0.0], [1.01, 0.0], [0.0, -3.0]])
  assert metrics.place_accuracy(pred, gt) == 0.5
  assert metrics.place_accuracy(pred, gt, radius_m=5.0) == 1.0
  with pytest.raises(ValueError):
    metrics.place_accuracy(pred, gt[:3])


def test_table_has_units_in_headers():
  r = metrics.kitti_errors(_straight(300), _straight(300) * [1.01, 1, 1], lengths=(10, 20))
  table = metrics.format_kitti_table(r, ate_m=0.1)
  assert "t_err_percent" in table and "r_err_deg_per_m" in table and "length_m" in table
  d = r.as_dict()
  assert set(d) >= {"t_err_percent", "r_err_deg_per_m", "num_segments", "per_length"}


# ----------------------------------------------------------------------------------------------
# Tables 1-4: the evaluation of trained networks (`jtopo.train.evaluation`) on known answers


def _curving_run(n=120, origin=(100.0, -40.0, 0.3)):
  """A query run `[n, 3]` whose steps change length and heading frame to frame."""
  rng = np.random.default_rng(3)
  inc = np.stack([rng.uniform(0.2, 0.6, n - 1), rng.normal(0, 0.02, n - 1),
                  0.15 * np.sin(np.arange(n - 1) / 7.0)], -1)
  return np.asarray(geometry.accumulate(inc, np.asarray(origin)), np.float64)


def _true_predictions(gt):
  import jax.numpy as jnp

  local = np.asarray(gt) - np.asarray(gt)[:1] * [1, 1, 0]
  return np.asarray(geometry.euler6_encode(geometry.increments(jnp.asarray(local, jnp.float32))))


def test_vo_results_of_perfect_predictions_have_no_error():
  from jtopo.train import evaluation

  gt = _curving_run()
  res, est = evaluation.vo_results(_true_predictions(gt), gt)
  assert res["num_segments"] > 0
  assert res["t_err_percent"] < 1e-3 and res["r_err_deg_per_m"] < 1e-3
  assert res["ate_m"] < 1e-4
  np.testing.assert_allclose(est, gt, atol=1e-4)
  assert res["prediction_spread"] == pytest.approx(1.0, abs=1e-4)
  assert all(v == pytest.approx(1.0, abs=1e-6) for v in res["motion_r2"].values())


def test_vo_results_of_predictions_one_pair_off_are_wrong():
  from jtopo.train import evaluation

  gt = _curving_run()
  truth = _true_predictions(gt)
  shifted = np.concatenate([truth[1:], truth[-1:]])  # each pair given the next pair's motion
  res, _ = evaluation.vo_results(shifted, gt)
  assert res["t_err_percent"] > 1.0 and res["ate_m"] > 0.1
  assert res["motion_r2"]["dtheta"] < 0.99
  # The spread only measures variation: it cannot tell; the errors do.
  assert res["prediction_spread"] == pytest.approx(1.0, abs=0.05)


def test_place_results_of_the_true_places_are_the_share_near_their_node():
  from jtopo.train import evaluation

  rng = np.random.default_rng(5)
  nodes = np.stack([np.arange(10) * 3.0, rng.normal(0, 0.5, 10), np.zeros(10)], -1)
  frames = np.stack([rng.uniform(-1, 28, 200), rng.normal(0, 1.0, 200),
                     rng.normal(0, 0.3, 200)], -1)
  dist = np.linalg.norm(frames[:, None, :2] - nodes[None, :, :2], axis=-1)
  labels = np.argmin(dist, axis=1)
  oracle = np.eye(len(nodes))[labels]
  res = evaluation.place_results(oracle, frames, nodes, labels)
  want = float(np.mean(dist[np.arange(200), labels] <= 1.0))
  assert 0.1 < want < 0.9  # some frames lie farther than 1 m from every node
  assert res["accuracy_1m"] == pytest.approx(want, abs=1e-12)
  assert res["label_accuracy"] == 1.0 and res["mean_top_probability"] == 1.0
  assert res["accuracy_1m_percent"] == pytest.approx(100 * want)
  # One place off for every frame: the accuracy of the neighbouring nodes, not the oracle's.
  wrong = np.eye(len(nodes))[(labels + 1) % len(nodes)]
  assert evaluation.place_results(wrong, frames, nodes, labels)["accuracy_1m"] < want / 2
  # The oracle is certain and right on `want` of the frames: its calibration error is the rest.
  assert res["ece"] == pytest.approx(1.0 - want, abs=1e-6)
  dist_top = dist[np.arange(200), labels]
  assert res["accuracy_2m"] == pytest.approx(float(np.mean(dist_top <= 2.0)))
  # Certain of one place, the position between the places is that place.
  assert res["accuracy_1m_between"] == pytest.approx(want, abs=1e-12)


def test_place_results_between_the_places_scores_a_frame_between_two_key_frames():
  from jtopo.train import evaluation

  nodes = np.stack([np.arange(5) * 1.6, np.zeros(5), np.zeros(5)], -1)
  frames = np.stack([np.arange(4) * 1.6 + 0.8, np.full(4, 0.3), np.zeros(4)], -1)  # midway
  probs = np.zeros((4, 5))
  probs[np.arange(4), np.arange(4)] = 0.55
  probs[np.arange(4), np.arange(1, 5)] = 0.45
  res = evaluation.place_results(probs, frames, nodes)
  # The arg-max key-frame is 0.85 m away, the position between its neighbours 0.31 m.
  assert res["accuracy_1m"] == 1.0 and res["accuracy_1m_between"] == 1.0
  res = evaluation.place_results(probs, frames, nodes, radius_m=0.5)
  assert res["accuracy_1m"] == 0.0 and res["accuracy_1m_between"] == 1.0


def test_place_results_over_the_sequence_scores_the_frames_a_single_image_misses():
  from jtopo.train import evaluation

  # 40 places 1.5 m apart on a line, a robot 0.3 m a frame along it; every fifth frame the
  # classifier is sure of a place 30 m away.
  nodes = np.stack([np.arange(40) * 1.5, np.zeros(40), np.zeros(40)], -1)
  frames = np.stack([np.arange(180) * 0.3, np.zeros(180), np.zeros(180)], -1)
  true = np.rint(frames[:, 0] / 1.5).astype(int)
  probs = np.full((180, 40), 0.01)
  probs[np.arange(180), true] = 0.9
  bad = np.arange(5, 180, 5)
  probs[bad] = 0.01
  probs[bad, (true[bad] + 20) % 40] = 0.9
  res = evaluation.place_results(probs / probs.sum(1, keepdims=True), frames, nodes)
  assert res["accuracy_1m"] == pytest.approx(1 - len(bad) / 180)
  assert res["accuracy_1m_between"] == pytest.approx(1 - len(bad) / 180)
  assert res["accuracy_1m_sequence"] == 1.0


def test_expected_calibration_error_of_a_calibrated_and_an_overconfident_classifier():
  from jtopo.train import evaluation

  rng = np.random.default_rng(0)
  conf = rng.uniform(0.0, 1.0, 200_000)
  right = rng.uniform(size=conf.shape) < conf  # right as often as it says
  assert evaluation.expected_calibration_error(conf, right) < 0.01
  # Always 0.95 sure and right half of the time: 0.45.
  assert evaluation.expected_calibration_error(np.full(1000, 0.95),
                                               np.arange(1000) % 2 == 0) == pytest.approx(0.45)
  with pytest.raises(ValueError, match="expected two"):
    evaluation.expected_calibration_error(np.ones(3), np.ones(4))


def test_vo_results_report_the_mean_predicted_and_true_step():
  from jtopo import geometry
  from jtopo.train import evaluation

  gt = np.stack([np.arange(30) * 0.2, np.zeros(30), np.zeros(30)], -1)
  true = np.asarray(geometry.euler6_encode(geometry.increments(gt.astype(np.float32))))
  long = true * np.array([1.6, 1.6, 1, 1], np.float32)  # 60 % too long, as VONet on `both`
  res, _ = evaluation.vo_results(long, gt)
  assert res["true_mean_step_m"] == pytest.approx(0.2, abs=1e-6)
  assert res["mean_step_m"] == pytest.approx(0.32, abs=1e-5)
