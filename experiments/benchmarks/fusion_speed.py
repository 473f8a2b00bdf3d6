"""Speed of the topometric fusion: offline poses/s at 1e3..1e6 poses, streaming step latency.

    python -m experiments.benchmarks.fusion_speed --json /tmp/fusion_speed.json [--max-poses 1e6]

The workload is synthetic (a 0.8 m-a-frame trajectory winding through a bounded area, a match
every 10th frame). Offline times are the best of `--repeats` runs after one compiling run, so
they measure the solver, not XLA. Rows: the window solver from given matches with the default
parameters (t_w = 96, a solve every 24 frames), `stride32` (a solve every 32 frames), the
paper mode, and `filter+solver`, the whole default mode from detections (the place filter over
a 1,000-node loop, a detection every frame, then the solver: `topometric.fuse_places`).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from jtopo import topometric

CONFIGS = {
    "default": ("default", topometric.FusionParams()),
    "stride32": ("default", topometric.FusionParams(stride=32)),
    "paper": ("paper", topometric.FusionParams()),
}


def synthetic(n: int, seed: int = 0):
  """`[n - 1, 3]` increments, `[n, 3]` targets, `[n]` has_match of a winding trajectory."""
  rng = np.random.default_rng(seed)
  t = np.arange(n - 1)
  inc = np.stack([np.full(n - 1, 0.8), np.zeros(n - 1), 0.02 * np.sin(t / 200.0)], -1)
  inc = inc + rng.normal(0, [0.01, 0.002, 0.001], inc.shape)
  yaw = np.concatenate([[0.0], np.cumsum(inc[:, 2])])
  xy = np.concatenate([[[0.0, 0.0]], np.cumsum(
      np.stack([np.cos(yaw[:-1]), np.sin(yaw[:-1])], -1) * inc[:, :1], 0)])
  targets = np.concatenate([xy + rng.normal(0, 0.5, xy.shape), yaw[:, None]], -1)
  has = (np.arange(n) % 10) == 0
  return (jnp.asarray(inc, jnp.float32), jnp.asarray(targets, jnp.float32), jnp.asarray(has))


def time_offline(n: int, mode: str, params, repeats: int) -> dict:
  inc, tgt, has = synthetic(n)
  origin = jnp.zeros(3)
  t0 = time.perf_counter()
  out = topometric.fuse_matches(inc, tgt, has, origin, params, mode)
  out.poses.block_until_ready()
  first = time.perf_counter() - t0
  times = []
  for _ in range(repeats):
    t0 = time.perf_counter()
    out = topometric.fuse_matches(inc, tgt, has, origin, params, mode)
    out.poses.block_until_ready()
    times.append(time.perf_counter() - t0)
  best = min(times)
  assert np.isfinite(np.asarray(out.poses)).all()
  return {"poses": n, "seconds": best, "poses_per_s": n / best, "us_per_pose": best / n * 1e6,
          "first_call_seconds": first}


def loop_places(n: int, num_nodes: int = 1000, seed: int = 0):
  """A robot circling a loop of `num_nodes` nodes 1 m apart for `n` frames (0.25 m a frame),
  with a detection every frame (the right node at 0.6, a random one at 0.3)."""
  rng = np.random.default_rng(seed)
  radius = num_nodes / (2 * np.pi)
  t = np.arange(num_nodes) / radius
  nodes = np.stack([radius * np.cos(t), radius * np.sin(t), t + np.pi / 2], -1)
  inc = np.tile([0.25, 0.0, 0.25 / radius], (n - 1, 1))
  inc = inc + rng.normal(0, [0.01, 0.002, 0.001], inc.shape)
  true_node = (np.arange(n) // 4) % num_nodes
  obs_nodes = np.stack([true_node, rng.integers(0, num_nodes, n)], -1).astype(np.int32)
  obs_probs = np.tile(np.array([0.6, 0.3], np.float32), (n, 1))
  return inc, nodes, obs_nodes, obs_probs


def time_places(n: int, params, repeats: int, num_nodes: int = 1000) -> dict:
  """The whole default mode (place filter over `num_nodes` nodes + solver), jitted."""
  inc, nodes, on, op = loop_places(n, num_nodes)
  graph = topometric.build_graph(nodes, params.filter_neighbours)
  args = (jnp.asarray(inc, jnp.float32), jnp.asarray(on), jnp.asarray(op), graph,
          jnp.asarray(nodes[0], jnp.float32), params)
  t0 = time.perf_counter()
  out, _ = topometric.fuse_places(*args)
  out.poses.block_until_ready()
  first = time.perf_counter() - t0
  times = []
  for _ in range(repeats):
    t0 = time.perf_counter()
    out, _ = topometric.fuse_places(*args)
    out.poses.block_until_ready()
    times.append(time.perf_counter() - t0)
  best = min(times)
  return {"poses": n, "nodes": num_nodes, "seconds": best, "poses_per_s": n / best,
          "us_per_pose": best / n * 1e6, "first_call_seconds": first}


def time_streaming(mode: str, params, steps: int = 2000) -> dict:
  """Latency of one step: the pure jitted step, and the class (with input checks)."""
  k = 50
  nodes = np.stack([np.arange(k) * 8.0, np.zeros(k), np.zeros(k)], -1)
  loc = topometric.StreamingLocalizer(nodes, params, mode)
  probs = np.zeros(k)
  probs[3] = 0.9
  raw, cls = [], []
  for i in range(steps):
    p = probs if i % 10 == 0 else None
    t0 = time.perf_counter()
    loc.step(np.array([0.8, 0.0, 0.001]), p)
    cls.append(time.perf_counter() - t0)
  state = loc.state
  inc = jnp.array([0.8, 0.0, 0.001], jnp.float32)
  pj = jnp.asarray(probs, jnp.float32)
  rel = jnp.full((k, 3), jnp.nan, jnp.float32)  # no metric detections
  for i in range(steps):
    t0 = time.perf_counter()
    state, pose, _ = loc._step(state, inc, pj, i % 10 == 0, loc.graph, rel, False)
    pose.block_until_ready()
    raw.append(time.perf_counter() - t0)
  raw, cls = np.asarray(raw[100:]) * 1e3, np.asarray(cls[100:]) * 1e3
  # Steps that solve the window (every `stride`-th in the default mode) are the slow ones.
  return {"mode": mode, "step_ms_median": float(np.median(raw)),
          "step_ms_p99": float(np.percentile(raw, 99)), "step_ms_max": float(raw.max()),
          "class_step_ms_median": float(np.median(cls)),
          "class_step_ms_p99": float(np.percentile(cls, 99))}


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  ap.add_argument("--max-poses", type=float, default=1e6)
  ap.add_argument("--repeats", type=int, default=3)
  ap.add_argument("--json", default=None)
  args = ap.parse_args(argv)
  sizes = [n for n in (1000, 10_000, 100_000, 1_000_000) if n <= args.max_poses]
  rows = []
  print(f"device: {jax.devices()[0].device_kind}, {jax.device_count()} device(s)")
  print(f"{'config':<10} {'poses':>9} {'seconds':>9} {'poses_per_s':>12} {'us_per_pose':>12}")
  for name, (mode, params) in CONFIGS.items():
    for n in sizes:
      r = time_offline(n, mode, params, args.repeats)
      r["config"] = name
      rows.append(r)
      print(f"{name:<10} {n:>9d} {r['seconds']:>9.3f} {r['poses_per_s']:>12.0f} "
            f"{r['us_per_pose']:>12.2f}", flush=True)
  for n in sizes:
    r = time_places(n, topometric.FusionParams(), args.repeats)
    r["config"] = "filter+solver"
    rows.append(r)
    print(f"{'filter+solver':<10} {n:>9d} {r['seconds']:>9.3f} {r['poses_per_s']:>12.0f} "
          f"{r['us_per_pose']:>12.2f}   ({r['nodes']} nodes)", flush=True)
  stream = [time_streaming("default", topometric.FusionParams()),
            time_streaming("paper", topometric.FusionParams())]
  print(f"{'streaming':<10} {'median_ms':>10} {'p99_ms':>8} {'max_ms':>8} {'class_median_ms':>16}")
  for s in stream:
    print(f"{s['mode']:<10} {s['step_ms_median']:>10.3f} {s['step_ms_p99']:>8.3f} "
          f"{s['step_ms_max']:>8.3f} {s['class_step_ms_median']:>16.3f}")
  if args.json:
    pathlib.Path(args.json).write_text(json.dumps({"offline": rows, "streaming": stream},
                                                  indent=2))
  return 0


if __name__ == "__main__":
  sys.exit(main())
