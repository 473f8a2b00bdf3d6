"""Per-frame latency of the full localizer: VONet + LocNet + one streaming fusion step.

    python -m experiments.benchmarks.localizer_latency              # 128x96, batch 1
    python -m experiments.benchmarks.localizer_latency --vonet paper --frames 40

A frame is what a robot does when a new image arrives: VONet on (previous, current) image,
LocNet on the current image, and `StreamingLocalizer.step` with the decoded VO increment and the
place probabilities. Networks run in eval mode through the pure boundary (`jax.jit` of
`pure.apply_model`), batch 1, as deployed. The fusion step solves its window every `stride`
frames and only propagates in between, so its median and its worst frame are both reported.
The target: under 50 ms per frame (20 Hz).
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from experiments.benchmarks import common

TARGET_MS = 50.0


def build(vonet_variant: str, locnet_variant: str, hw, num_places: int):
  """Jitted `vo(prev, cur) -> [1, 4]`, `places(img) -> [1, K]` and a `StreamingLocalizer`."""
  import jax  # pylint: disable=g-import-not-at-top
  from jtopo import models, pure  # pylint: disable=g-import-not-at-top
  from jtopo.topometric import streaming  # pylint: disable=g-import-not-at-top
  from experiments.benchmarks import train_throughput as tt  # pylint: disable=g-import-not-at-top
  vo_kw, _ = tt.model_kwargs(f"vonet:{vonet_variant}")
  loc_kw, _ = tt.model_kwargs(f"locnet:{locnet_variant}")
  depth = "locnet121"
  vo_def, vo_p, vo_s = pure.split_model(models.init_model("vonet", **vo_kw), "vo")
  loc_def, loc_p, loc_s = pure.split_model(
      models.init_model(depth, num_places=num_places, **loc_kw), "place")

  @jax.jit
  def vo(prev, cur):
    return pure.apply_model(vo_def, vo_p, vo_s, (prev, cur), train=False)[0]

  @jax.jit
  def places(img):
    return jax.nn.softmax(pure.apply_model(loc_def, loc_p, loc_s, (img,), train=False)[0], -1)

  t = np.linspace(0, 2 * np.pi, num_places, endpoint=False)
  nodes = np.stack([20 * np.cos(t), 20 * np.sin(t), t + np.pi / 2], -1)
  loc = streaming.StreamingLocalizer(nodes)
  return vo, places, loc, {"vonet_params": pure.count_params(vo_p),
                           "locnet_params": pure.count_params(loc_p)}


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  common.add_common_args(p, "localizer_latency")
  p.add_argument("--image-hw", default="96x128", help="HxW of the camera frames")
  p.add_argument("--vonet", default="quick", help="VONet config variant (architecture)")
  p.add_argument("--locnet", default="paper", help="LocNet config variant (LocNet-121)")
  p.add_argument("--places", type=int, default=200, help="map nodes (LocNet classes)")
  p.add_argument("--frames", type=int, default=None, help="timed frames (median reported)")
  args = p.parse_args(argv)
  import jax  # pylint: disable=g-import-not-at-top
  import jtopo  # pylint: disable=g-import-not-at-top
  from jtopo import geometry  # pylint: disable=g-import-not-at-top
  jtopo.enable_compilation_cache()
  hw = tuple(int(v) for v in args.image_hw.lower().split("x"))
  vonet_v, locnet_v = ("smoke", "smoke") if args.quick else (args.vonet, args.locnet)
  frames = args.frames or args.repeats or (6 if args.quick else 40)
  vo, places, loc, info = build(vonet_v, locnet_v, hw, args.places)
  rng = np.random.default_rng(0)
  images = [jax.device_put(rng.uniform(0, 1, (1, *hw, 3)).astype(np.float32))
            for _ in range(4)]
  times = {"vonet": [], "locnet": [], "fusion": [], "frame": []}

  def frame(i):
    prev, cur = images[i % 4], images[(i + 1) % 4]
    t0 = time.perf_counter()
    pred = vo(prev, cur)
    inc = np.asarray(geometry.euler6_decode(np.asarray(pred, np.float64)))[0]
    t1 = time.perf_counter()
    probs = np.asarray(places(cur))[0]
    t2 = time.perf_counter()
    loc.step(inc, probs)
    t3 = time.perf_counter()
    return t1 - t0, t2 - t1, t3 - t2, t3 - t0

  t0 = time.perf_counter()
  for i in range(2 * loc.params.stride):  # compiles, and runs both branches of the fusion step
    frame(i)
  warmup_s = time.perf_counter() - t0
  for i in range(frames):
    for k, dt in zip(times, frame(i)):
      times[k].append(dt * 1e3)
  row = {"image_hw": list(hw), "vonet": vonet_v, "locnet": f"121:{locnet_v}",
         "places": args.places, "frames": frames, "stride": loc.params.stride,
         "warmup_s": warmup_s, **info}
  for k, v in times.items():
    row[f"{k}_ms"] = common.median(v)
    row[f"{k}_max_ms"] = float(max(v))
  row["frame_hz"] = 1e3 / row["frame_ms"]
  row["meets_target"] = row["frame_ms"] < TARGET_MS
  common.print_table([dict(row, image_hw="x".join(map(str, hw)))], [
      ("image_hw", "HxW", "s"), ("vonet_ms", "VONet ms", ".1f"), ("locnet_ms", "LocNet ms", ".1f"),
      ("fusion_ms", "fusion ms", ".2f"), ("fusion_max_ms", "fusion max", ".1f"),
      ("frame_ms", "frame ms", ".1f"), ("frame_max_ms", "frame max", ".1f"),
      ("frame_hz", "Hz", ".1f")],
      title=f"localizer latency per frame, batch 1 (median of {frames}; target < "
            f"{TARGET_MS:.0f} ms)")
  path = common.write_json(args.json, {"benchmark": "localizer_latency",
                                       "target_ms": TARGET_MS, "results": [row]})
  print(f"wrote {path}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
