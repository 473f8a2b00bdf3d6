"""End to end (paper Section 3.3, Table 5): `python -m experiments.topometric
--config experiments/configs/topometric.py:quick [--config.fusion.lambda_smooth=0.5 ...]`.

VONet, LocNet and the other learned VO (none by default; `--config.vo_baselines=deepvo,cnnbspp`,
or `vonet_rgbd` for the RGB-D VONet on a route with depth) are the configs of `vonet.py`,
`locnet.py` and `baselines.py` for the same variant (override them as `--config.vonet.beta=1` or
`--config.baseline_configs.vonet_rgbd.seed=1`); `fusion` holds `jtopo.topometric.FusionParams`
fields (the defaults are the tuned default-mode values).
Networks train in `networks_dir/<name>-<config digest>` (default `<workdir>/../networks`), or
in `workdirs.<name>` when given (e.g. `--config.workdirs.vonet=runs/vonet_quick`), and are
reused when finished: sweeping fusion parameters never retrains them.
"""

import dataclasses

import ml_collections

from jtopo import topometric

from experiments.configs import baselines, common, locnet, vonet

# The learned VO that can be fused beside VONet; none is trained by default.
VO_BASELINES = ("deepvo", "cnnbspp", "vonet_rgbd")


def get_config(arg: str = "quick"):
  variant, rest = common.parse_arg(arg)
  varied, rest = common.take_protocol(rest)
  if rest:
    raise ValueError(f"topometric config takes only a variant {common.VARIANTS} and "
                     f"{common.VARIED!r}, got {arg!r}")
  # `quick,varied`: every network trains on the varied protocol (common.varied_protocol).
  net_arg = f"{variant},{common.VARIED}" if varied else variant
  c = ml_collections.ConfigDict()
  c.variant = variant
  c.entry = "jtopo.localization:run_topometric"  # what experiments.sweep calls for each grid point
  c.vonet = vonet.get_config(net_arg)
  # VONet standardises its images with the dataset's statistics here. With each image's own
  # (VONet's default) its odometry is better, but its step lengths vary more (halved over
  # stretches of the default route's `both` run) and the fused trajectories are worse: VONet +
  # LocNet 2.0x and 58 % within 2 m against 3.3x and 79 % (docs/results.md, Table 5).
  c.vonet.model_kwargs.input_norm = "dataset"
  c.locnet = locnet.get_config(net_arg)
  # Learned VO baselines trained and fused beside VONet, e.g. `--config.vo_baselines=deepvo,cnnbspp`.
  c.vo_baselines = ()
  others = {name: baselines.get_config(f"{name},{net_arg}") for name in ("deepvo", "cnnbspp")}
  # The RGB-D VONet (vonet.py's `rgbd`) keeps each image's own statistics: the depth gives its
  # steps their length.
  others["vonet_rgbd"] = vonet.get_config(f"{net_arg},{vonet.RGBD}")
  c.baseline_configs = ml_collections.ConfigDict(others)
  c.networks_dir = ""
  # Explicit workdirs of finished `experiments.vonet` / `locnet` / `baselines` runs to reuse.
  c.workdirs = ml_collections.ConfigDict({name: "" for name in ("vonet", "locnet") +
                                          VO_BASELINES})
  c.eval_lengths_m = ()
  # The learned VO rows from each network's predictions averaged with those of the mirrored
  # pairs (`jtopo.inference.mirror_averaged`), evaluated from its checkpoint.
  c.vo_mirror_average = False
  # Table 5's "verified" rows (routes with depth): LocNet's and HOG's candidates verified by
  # ORB RGB-D PnP against the mapping frame of each candidate's place nearest in HOG, the
  # fusion matching the measured poses.
  c.verify_places = True
  # jtopo.topometric.FusionParams, starting from its tuned default-mode values.
  c.fusion = ml_collections.ConfigDict(
      {f.name: f.default for f in dataclasses.fields(topometric.FusionParams)})
  return c
