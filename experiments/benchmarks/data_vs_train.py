"""Examples/s out of the Grain training pipelines against what the train step consumes.

    python -m experiments.benchmarks.data_vs_train
    python -m experiments.benchmarks.data_vs_train --route ROUTE_DIR --workers 0,2

For VONet `quick` and LocNet-121 `quick` (their configs' batch and input size) it times the
training pipeline exactly as `train_and_evaluate` builds it (decode + resize + photometric
jitter + batching, `experiments/benchmarks/pipeline.py`'s timing) and the jtopo train step on
the same batch shape, alternately in one process, and reports `data_over_train`: how many
times faster the data comes than training eats it (the target: >= 3). The route is a
synthetic textured one unless `--route` names a real one (decode cost depends on the images
only through their size and JPEG/PNG content).
"""

from __future__ import annotations

import argparse
import pathlib
import shutil
import sys
import tempfile

from experiments.benchmarks import common

TARGET = 3.0
# name -> (jtopo network, config spec, pipeline kind)
MODELS = {
    "vonet_quick": ("vonet", "vonet:quick", "vo"),
    "locnet121_quick": ("locnet121", "locnet:quick", "place"),
}
QUICK_MODELS = {"vonet_smoke": ("vonet", "vonet:smoke", "vo")}


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  common.add_common_args(p, "data_vs_train")
  p.add_argument("--route", help="an existing route folder (else a synthetic one is made)")
  p.add_argument("--frames", type=int, default=None, help="frames of the synthetic route")
  p.add_argument("--workers", default="0", help="comma-separated Grain worker counts")
  p.add_argument("--models", default="", help=f"comma-separated subset of {sorted(MODELS)}")
  args = p.parse_args(argv)
  import jtopo  # pylint: disable=g-import-not-at-top
  from jtopo.data import tfds_builders  # pylint: disable=g-import-not-at-top
  from jtopo.data.route import Route  # pylint: disable=g-import-not-at-top
  from jtopo.train import checks, input_pipeline, tasks  # pylint: disable=g-import-not-at-top
  from experiments.benchmarks import pipeline as pipe_bench  # pylint: disable=g-import-not-at-top
  from experiments.benchmarks import train_throughput as tt  # pylint: disable=g-import-not-at-top
  jtopo.enable_compilation_cache()
  table = QUICK_MODELS if args.quick else MODELS
  keys = [k for k in args.models.split(",") if k] or list(table)
  repeats = args.repeats or (2 if args.quick else 5)
  batches = 3 if args.quick else 20
  tmp = pathlib.Path(tempfile.mkdtemp(prefix="jtopo-dvt-"))
  route = (Route.open(args.route) if args.route else
           pipe_bench.synthetic_route(tmp / "route", args.frames or (40 if args.quick else 400)))
  data = tfds_builders.build_datasets(route.root, tmp / "data")
  rows = []
  for key in keys:
    name, config_spec, kind = {**MODELS, **QUICK_MODELS}[key]
    kw, cfg = tt.model_kwargs(config_spec)
    hw, batch = tuple(cfg.image_hw), cfg.batch_size
    step, _ = tt.jtopo_side(name, hw, batch, kw, cfg)
    step()
    task = tasks.get(kind)
    source = input_pipeline.training_source(data, cfg, task, pairs=False)
    for workers in (int(v) for v in args.workers.split(",")):
      ds = task.train_dataset(source, batch_size=batch, image_hw=hw, seed=0, train=True,
                              num_epochs=None, augmentation=checks.make_augmentation(cfg))
      data_rates, train_times = [], []
      for _ in range(repeats):  # alternate so that both see the same load
        r = pipe_bench.time_pipeline(ds, batch, batches, workers, warmup=1)
        data_rates.append(r["examples_per_s"])
        train_times.extend(common.time_call(step, 2, warmup=0))
      row = {"model": key, "image_hw": list(hw), "batch": batch, "workers": workers,
             "data_examples_per_s": common.median(data_rates),
             "train_examples_per_s": batch / common.median(train_times)}
      row["data_over_train"] = row["data_examples_per_s"] / row["train_examples_per_s"]
      row["meets_target"] = row["data_over_train"] >= TARGET
      rows.append(row)
  shown = [dict(r, image_hw="x".join(map(str, r["image_hw"]))) for r in rows]
  common.print_table(shown, [
      ("model", "model", "s"), ("image_hw", "HxW", "s"), ("batch", "batch", "d"),
      ("workers", "workers", "d"), ("data_examples_per_s", "data ex/s", ".1f"),
      ("train_examples_per_s", "train ex/s", ".1f"), ("data_over_train", "data/train", ".1f")],
      title=f"Grain training pipeline vs the train step (target data/train >= {TARGET:.0f})")
  shutil.rmtree(tmp, ignore_errors=True)
  path = common.write_json(args.json, {"benchmark": "data_vs_train", "target": TARGET,
                                       "route": str(route.root), "results": rows})
  print(f"wrote {path}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
