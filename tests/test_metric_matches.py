"""Metric detections: place candidates verified against their key-frames, with the query's pose.

The geometric verification (`jtopo.models.classical.orb_rgbd_relative_poses`), the detection
files that carry its poses, and the default mode's use of them (the match target is the
verified pose, weighed by `metric_sigma_*`), offline and streaming.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import enable_x64

from experiments import fuse
from jtopo import geometry, poses
from jtopo.errors import FusionInputError
from jtopo.models import classical as C
from jtopo.topometric import cost, inputs, placefilter, solver, streaming
from jtopo.topometric.cost import FusionParams
from tests.test_classical import _render_room
from tests.test_topometric import N, P, _err, _place_workload, _random_window


def _metric_workload():
  """`_place_workload` with the exact pose of the query in its node's frame on the frames where
  the right node is detected at 0.9 (every 5th frame): those detections are verified."""
  truth, inc, nodes, probs = _place_workload()
  frames = np.arange(0, N, 5)
  k = np.arange(len(nodes))
  rel = np.asarray(geometry.between_np(nodes[k], truth[frames]))
  # As sparse rows: every positive probability, verified where the right node is at 0.9.
  fi, ni = np.nonzero(probs > 0)
  relative = np.full((len(fi), 3), np.nan)
  right = (fi % 5 == 0) & (ni == fi // 5)
  relative[right] = rel[ni[right]]
  return truth, inc, nodes, (fi, ni, probs[fi, ni], relative)


def test_place_terms_use_the_metric_sigmas_where_metric():
  params = FusionParams(place_sigma_m=1.0, place_sigma_yaw_rad=0.1, metric_sigma_m=0.5,
                        metric_sigma_yaw_rad=0.05, robust_scale=3.0)
  pose = jnp.array([[1.0, 0.0, 0.1]])
  target = jnp.zeros((1, 3))
  one = jnp.ones(1)
  node = cost.place_terms(pose, target, one, one, params, metric=jnp.zeros(1))
  metric = cost.place_terms(pose, target, one, one, params, metric=jnp.ones(1))
  # Node: 1 sigma in translation and in yaw; metric: 2 sigmas in each.
  assert float(node) == pytest.approx(2 * 9 * np.log(1 + 1 / 9), rel=1e-5)
  assert float(metric) == pytest.approx(2 * 9 * np.log(1 + 4 / 9), rel=1e-5)
  assert float(cost.place_terms(pose, target, one, one, params)) == pytest.approx(float(node))


def test_curvature_bound_bounds_the_hessian_with_metric_matches():
  with enable_x64():
    rng = np.random.default_rng(5)
    params = FusionParams(window=8, stride=2, metric_sigma_m=0.1, metric_sigma_yaw_rad=0.01)
    w = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), _random_window(rng, 8, np.float64))
    w = w.replace(metric=jnp.asarray(rng.uniform(size=8) < 0.5, jnp.float64))
    H = cost.window_smoother(params, jnp.float64)
    for z in (jnp.zeros((8, 3)), jnp.asarray(rng.standard_normal((8, 3)))):
      hess = jax.jit(jax.hessian(lambda zz: solver.objective(zz, w, params, H)))(z)
      eig = np.linalg.eigvalsh(np.asarray(hess).reshape(24, 24))
      assert eig.max() <= float(solver.curvature_bound(w, z, params))


def test_observations_put_verified_detections_first():
  rel = np.array([[np.nan] * 3, [0.1, 0.2, 0.3], [np.nan] * 3])
  nodes, probs, out = placefilter.observations_from_detections(
      [0, 0, 0], [4, 7, 2], [0.8, 0.0, 0.1], 2, 2, relative=rel)
  # The verified node 7 ranks first although the recogniser gave it 0; then the most probable.
  assert nodes.tolist() == [[7, 4], [-1, -1]]
  np.testing.assert_allclose(out[0, 0], [0.1, 0.2, 0.3], rtol=1e-6)
  assert np.isnan(out[0, 1]).all() and np.isnan(out[1]).all()
  p = placefilter.verified_probabilities(jnp.asarray(probs), jnp.asarray(out), FusionParams())
  np.testing.assert_allclose(np.asarray(p), [[0.9, 0.8], [0.0, 0.0]], rtol=1e-6)


def test_a_verified_match_targets_the_measured_pose():
  nodes = np.stack([np.arange(10.0) * 2.0, np.zeros(10), np.zeros(10)], -1)
  graph = placefilter.build_graph(nodes, 8)
  belief = jnp.zeros(20).at[3].set(1.0)
  obs_nodes = jnp.array([3, 5], jnp.int32)
  obs_probs = jnp.array([0.9, 0.1])
  rel = jnp.array([[0.5, -0.3, 0.2], [jnp.nan] * 3])
  target, confident, _, _, metric = placefilter.match_from_belief(
      belief, obs_nodes, obs_probs, graph, P, rel)
  assert bool(confident) and bool(metric)
  np.testing.assert_allclose(np.asarray(target), [6.5, -0.3, 0.2], atol=1e-6)
  target, _, _, _, metric = placefilter.match_from_belief(
      belief, obs_nodes, obs_probs, graph, P, rel.at[0].set(jnp.nan))
  assert not bool(metric)
  np.testing.assert_allclose(np.asarray(target), nodes[3], atol=1e-6)


def test_the_nearest_verified_key_frame_of_the_place_gives_the_pose():
  nodes = np.stack([np.arange(10) * 2.0, np.zeros(10), np.zeros(10)], 1)
  graph = placefilter.build_graph(nodes, 8)
  belief = jnp.zeros(20).at[3].set(1.0)
  # Node 3 is the best candidate; node 4 (2 m on, within filter_radius) and node 8 (far) are
  # verified too. Node 4's key-frame is nearer the query (0.4 m against 1.9 m), so its
  # measurement gives the pose, not node 3's; node 8 is another place and is never used.
  obs_nodes = jnp.array([3, 4, 8], jnp.int32)
  obs_probs = jnp.array([0.8, 0.1, 0.1])
  rel = jnp.array([[1.9, 0.3, 0.1], [-0.4, 0.1, 0.05], [0.0, 0.0, 0.0]])
  target, confident, _, state, metric = placefilter.match_from_belief(
      belief, obs_nodes, obs_probs, graph, P, rel)
  assert bool(confident) and bool(metric) and int(state) == 3
  np.testing.assert_allclose(np.asarray(target), [7.6, 0.1, 0.05], atol=1e-6)
  # Where the best candidate itself is not verified the match stays the node's.
  target, _, _, _, metric = placefilter.match_from_belief(
      belief, obs_nodes, obs_probs, graph, P, rel.at[0].set(jnp.nan))
  assert not bool(metric)
  np.testing.assert_allclose(np.asarray(target), nodes[3], atol=1e-6)


def test_metric_matches_remove_the_offset_of_the_nodes():
  """The nodes lie 0.3 m off the route: node matches leave that offset, metric ones do not."""
  truth, inc, nodes, det = _metric_workload()
  node_only = solver.fuse_offline(inc, nodes, detections=det[:3], origin=truth[0], params=P)
  metric = solver.fuse_offline(inc, nodes, detections=det, origin=truth[0], params=P)
  vo = geometry.accumulate_np(inc, truth[0])
  assert np.median(_err(metric.poses, truth)) < 0.2
  assert np.median(_err(metric.poses, truth)) < 0.25 * np.median(_err(node_only.poses, truth))
  assert np.max(_err(metric.poses, truth)) < 0.05 * np.max(_err(vo, truth))
  # The paper mode is the paper's procedure: node poses, whatever the detections carry.
  paper = solver.fuse_offline(inc, nodes, detections=det, origin=truth[0], params=P,
                              mode="paper")
  paper_nodes = solver.fuse_offline(inc, nodes, detections=det[:3], origin=truth[0], params=P,
                                    mode="paper")
  np.testing.assert_allclose(paper.poses, paper_nodes.poses)


def test_streaming_with_metric_detections_agrees_with_offline():
  truth, inc, nodes, det = _metric_workload()
  params = P.replace(filter_smooth=False)
  offline = solver.fuse_offline(inc, nodes, detections=det, origin=truth[0], params=params)
  fi, ni, p, rel = det
  loc = streaming.StreamingLocalizer(nodes, params, origin=truth[0])
  live = []
  for i in range(1, N):
    probs = np.zeros(len(nodes))
    relative = np.full((len(nodes), 3), np.nan)
    rows = fi == i
    probs[ni[rows]] = p[rows]
    relative[ni[rows]] = rel[rows]
    live.append(loc.step(inc[i - 1], probs, relative))
  np.testing.assert_allclose(np.stack(live), offline.filtered[1:], atol=1e-3)
  np.testing.assert_allclose(loc.trajectory(), offline.poses, atol=1e-3)


def test_bad_relative_poses_are_fusion_input_errors():
  truth, inc, nodes, (fi, ni, p, rel) = _metric_workload()
  half = rel.copy()
  k = int(np.nonzero(np.isfinite(rel[:, 0]))[0][0])
  half[k, 2] = np.nan
  with pytest.raises(FusionInputError, match=rf"\[relative\].*detection {k}: .* neither"):
    solver.fuse_offline(inc, nodes, detections=(fi, ni, p, half))
  with pytest.raises(FusionInputError, match=r"\[relative\].*shape \[D, 3\]"):
    solver.fuse_offline(inc, nodes, detections=(fi, ni, p, rel[:-1]))
  with pytest.raises(FusionInputError, match=r"\[detections\].*\[, relative\]"):
    solver.fuse_offline(inc, nodes, detections=(fi, ni, p, rel, rel))


def test_metric_detection_files(tmp_path):
  path = tmp_path / "det.csv"
  path.write_text("frame,node,probability,x_m,y_m,yaw_rad\n3,1,0.5,0.1,-0.2,0.05\n3,2,0.2,,,\n")
  det = inputs.read_detections_csv(path)
  assert det.frames.tolist() == [3, 3] and det.nodes.tolist() == [1, 2]
  np.testing.assert_allclose(det.relative[0], [0.1, -0.2, 0.05])
  assert np.isnan(det.relative[1]).all()
  assert inputs.read_detections_csv(_plain(tmp_path)).relative is None
  for text, line, message in [
      ("frame,node,probability,x_m,y_m,yaw_rad\n3,1,0.5,0.1,,0.05\n", 2, "give all three"),
      ("frame,node,probability,x_m,y_m,yaw_rad\n3,1,0.5,0.1,nan,0.05\n", 2, "not finite"),
      ("frame,node,probability,x_m,y_m,yaw_rad\n3,1,0.5,0.1,0.2\n", 2, "expected 6 columns"),
      ("frame,node,probability,x_m\n", 1, "or 'frame,node,probability,x_m,y_m,yaw_rad'")]:
    path.write_text(text)
    with pytest.raises(FusionInputError, match=f"det.csv:{line}: .*{message}"):
      inputs.read_detections_csv(path)


def test_detection_and_node_files_round_trip(tmp_path):
  rel = np.array([[0.1, -0.2, 0.05], [np.nan] * 3, [1.5, 0.25, -0.3]])
  inputs.write_detections_csv(tmp_path / "det.csv", [3, 3, 7], [1, 2, 0], [0.5, 0.2, 1.0], rel)
  det = inputs.read_detections_csv(tmp_path / "det.csv")
  assert det.frames.tolist() == [3, 3, 7] and det.nodes.tolist() == [1, 2, 0]
  np.testing.assert_allclose(det.probabilities, [0.5, 0.2, 1.0])
  np.testing.assert_allclose(det.relative, rel, atol=1e-6)
  inputs.write_detections_csv(tmp_path / "plain.csv", [4], [9], [0.25])
  det = inputs.read_detections_csv(tmp_path / "plain.csv")
  assert det.relative is None and det.nodes.tolist() == [9]
  nodes = np.array([[1.0, -2.0, 0.5], [3.25, 4.0, -3.0]])
  inputs.write_nodes_csv(tmp_path / "nodes.csv", nodes)
  got = inputs.read_nodes_csv(tmp_path / "nodes.csv")
  assert got.ids.tolist() == [0, 1]
  np.testing.assert_allclose(got.poses, nodes, atol=1e-6)


def _plain(tmp_path):
  path = tmp_path / "plain.csv"
  path.write_text("frame,node,probability\n3,1,0.5\n")
  return path


def test_fuse_files_uses_the_verified_poses(tmp_path):
  """The CLI's reader passes the relative poses on: the same result as the array call."""
  truth, inc, nodes, (fi, ni, p, rel) = _metric_workload()
  vo = geometry.accumulate_np(inc, truth[0])
  frames = np.arange(N) + 100
  poses.write_route_csv(tmp_path / "vo.csv", poses.RouteTrajectory(frames, frames * 0.1, vo))
  (tmp_path / "nodes.csv").write_text("node,x_m,y_m,yaw_rad\n" + "".join(
      f"{k},{x:.17g},{y:.17g},{t:.17g}\n" for k, (x, y, t) in enumerate(nodes)))
  rows = [f"{frames[f]},{n},{q:.17g}," + (",".join(f"{v:.17g}" for v in r)
                                          if np.isfinite(r).all() else ",,")
          for f, n, q, r in zip(fi, ni, p, rel)]
  (tmp_path / "det.csv").write_text("frame,node,probability,x_m,y_m,yaw_rad\n" +
                                    "\n".join(rows) + "\n")
  got = fuse.fuse_files(tmp_path / "vo.csv", tmp_path / "nodes.csv", tmp_path / "det.csv",
                        tmp_path / "out.csv", params=P)
  want = solver.fuse_offline(geometry.increments_np(vo), nodes, detections=(fi, ni, p, rel),
                             origin=vo[0], params=P)
  np.testing.assert_allclose(got.poses, want.poses, atol=1e-4)  # float32 solver


def test_verification_finds_the_relative_pose_in_a_rendered_room():
  intrinsics = (250.0, 250.0, 160.0, 120.0)
  key_poses = [np.array([-6.0, 0.0, 0.0]), np.array([-3.0, 0.5, 0.3])]
  keys = [_render_room(p, intrinsics) for p in key_poses]
  query_poses = [np.array([-5.6, 0.3, 0.05]), np.array([-5.3, 0.25, 0.1]),
                 np.array([-2.6, 0.2, 0.25])]
  queries = [_render_room(p, intrinsics)[0] for p in query_poses]
  # Frame 0 proposes key-frame 0 (right); frame 1 proposes key-frame 1 (wrong: it shows the
  # room from 2 m on and turned away) and is verified against key-frame 0 by tracking; frame 2
  # proposes nothing and tracks key-frames 0 and 1 (the previous frame's best, and the next).
  cand = np.array([[0], [1], [-1]])
  got_cand, rel, inl = C.orb_rgbd_relative_poses(queries, [k[0] for k in keys],
                                                 [k[1] for k in keys], cand, intrinsics,
                                                 track=1)
  assert got_cand.tolist() == [[0, -1, -1], [1, 0, -1], [-1, 0, 1]]
  for i, j in [(0, 0), (1, 1), (2, 2)]:
    k = got_cand[i, j]
    want = geometry.between_np(key_poses[k], query_poses[i])
    np.testing.assert_allclose(rel[i, j, :2], want[:2], atol=0.05)
    np.testing.assert_allclose(rel[i, j, 2], want[2], atol=np.radians(0.5))
    assert inl[i, j] >= 20
  # A random texture is no place of the room: not verified.
  noise = np.random.default_rng(0).integers(0, 255, queries[0].shape, dtype=np.uint8)
  _, rel, inl = C.orb_rgbd_relative_poses([noise], [keys[0][0]], [keys[0][1]], [[0]],
                                          intrinsics)
  assert np.isnan(rel).all() and not inl.any()


def test_verification_equalises_a_dark_foggy_query():
  intrinsics = (250.0, 250.0, 160.0, 120.0)
  key_pose, query_pose = np.array([-6.0, 0.0, 0.0]), np.array([-5.6, 0.3, 0.05])
  key, depth = _render_room(key_pose, intrinsics)
  # Dusk and fog: an eighth of the contrast, lifted towards a grey haze.
  query = (0.12 * _render_room(query_pose, intrinsics)[0] + 30).astype(np.uint8)
  want = geometry.between_np(key_pose, query_pose)
  _, rel, inl = C.orb_rgbd_relative_poses([query], [key], [depth], [[0]], intrinsics)
  np.testing.assert_allclose(rel[0, 0, :2], want[:2], atol=0.05)
  np.testing.assert_allclose(rel[0, 0, 2], want[2], atol=np.radians(0.5))
  # Without the equalisation too few keypoints are found to verify the place.
  _, raw, _ = C.orb_rgbd_relative_poses([query], [key], [depth], [[0]], intrinsics,
                                        contrast_clip=None)
  assert np.isnan(raw).all()


def test_main_job_verifies_the_candidates_of_a_recogniser():
  """`localization.verified_detections` (Table 5's verified rows) on a clean rendered route:
  with the nearest node as the only candidate, the verified rows give the query's pose."""
  from experiments.configs import vonet
  from jtopo import localization, sim
  from jtopo.data import keyframes
  kw = {**dict(vonet.get_config("smoke").route_kwargs), "size": (128, 96)}
  route = sim.default_route(**kw, depth=True, query_conditions="clean", progress=False)
  run = route.query_run
  topomap = keyframes.load_or_select(route)
  gt = np.asarray(run.poses)
  nearest = np.argmin(np.linalg.norm(topomap.node_poses[None, :, :2] - gt[:, None, :2],
                                     axis=-1), axis=1)
  probs = np.zeros((len(run), topomap.num_nodes))
  probs[np.arange(len(run)), nearest] = 0.8
  fi, ni, p, rel = localization.verified_detections(route, run, topomap, probs,
                                                    say=lambda *a: None)
  # The recogniser's candidates keep their probability, the tracked key-frames get 0.
  assert set(np.unique(p).tolist()) <= {0.0, 0.8}
  ok = np.isfinite(rel[:, 0])
  assert ok.sum() >= len(run) // 3
  measured = geometry.compose_np(topomap.node_poses[ni[ok]], rel[ok])
  assert np.median(np.linalg.norm(measured[:, :2] - gt[fi[ok], :2], axis=1)) < 0.3
  out = solver.fuse_offline(geometry.increments_np(gt), topomap.node_poses,
                            detections=(fi, ni, p, rel), origin=gt[0], params=P)
  assert np.median(_err(out.poses, gt)) < 0.3


def test_candidates_verified_against_a_mapping_frame_of_their_place():
  """`verified_detections(..., best_frames=)`: each candidate node verified against the given
  mapping frame of its place (here the one nearest the query's true position), the pose given
  in the node's frame; every node once a frame."""
  from experiments.configs import vonet
  from jtopo import localization, sim
  from jtopo.data import keyframes
  kw = {**dict(vonet.get_config("smoke").route_kwargs), "size": (128, 96)}
  route = sim.default_route(**kw, depth=True, query_conditions="clean", progress=False)
  run = route.query_run
  topomap = keyframes.load_or_select(route)
  gt = np.asarray(run.poses)
  map_poses = np.asarray(route.map_run.poses)
  d = np.linalg.norm(gt[:, None, :2] - map_poses[None, :, :2], axis=-1)
  _, best = topomap.best_in_place(d)
  labels = np.asarray(topomap.labels["map_run"])
  assert np.all((labels[best] == np.arange(topomap.num_nodes)) |
                (best == topomap.node_frames))  # each best frame lies in its node's place
  nearest = labels[np.argmin(d, axis=1)]
  probs = np.zeros((len(run), topomap.num_nodes))
  probs[np.arange(len(run)), nearest] = 0.8
  fi, ni, p, rel = localization.verified_detections(route, run, topomap, probs,
                                                    say=lambda *a: None, best_frames=best)
  assert len(set(zip(fi.tolist(), ni.tolist()))) == len(fi)
  assert set(np.unique(p).tolist()) <= {0.0, 0.8}
  ok = np.isfinite(rel[:, 0])
  assert ok.sum() >= len(run) // 2
  measured = geometry.compose_np(topomap.node_poses[ni[ok]], rel[ok])
  assert np.median(np.linalg.norm(measured[:, :2] - gt[fi[ok], :2], axis=1)) < 0.2


def test_main_job_writes_the_verified_detections_for_the_cli(tmp_path):
  """`localization.write_fuse_inputs` with metric detections: `places_<name>_pnp.csv`, which
  `experiments.fuse` fuses to the array call's result."""
  from jtopo import localization
  truth, inc, nodes, (fi, ni, p, rel) = _metric_workload()

  class Run:  # what write_fuse_inputs reads of a route's run
    frames = np.arange(N) + 7

    class trajectory:
      timestamps_s = np.arange(N) * 0.1

    poses = truth

  vo = geometry.accumulate_np(inc, truth[0])
  names = localization.write_fuse_inputs(tmp_path, Run, {"vo": vo}, nodes, {},
                                         verified={"hog": (fi, ni, p, rel)})
  assert {"nodes.csv", "gt.csv", "vo_vo.csv", "places_hog_pnp.csv"} <= set(names)
  det = inputs.read_detections_csv(tmp_path / "places_hog_pnp.csv")
  np.testing.assert_array_equal(det.frames, Run.frames[fi])
  np.testing.assert_allclose(det.relative, rel, atol=1e-6)
  got = fuse.fuse_files(tmp_path / "vo_vo.csv", tmp_path / "nodes.csv",
                        tmp_path / "places_hog_pnp.csv", tmp_path / "out.csv", params=P)
  want = solver.fuse_offline(inc, nodes, detections=(fi, ni, p, rel), origin=truth[0], params=P)
  np.testing.assert_allclose(got.poses, want.poses, atol=1e-3)
