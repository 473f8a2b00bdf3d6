"""VONet (Section 3.1): `python -m experiments.vonet --config experiments/configs/vonet.py:quick`.

Variants: `smoke`, `quick`, `paper` (see `common.py`), each also with `varied` (`quick,varied`:
the mapping run and four training traversals, `common.varied_protocol`) and `rgbd`
(`quick,rgbd`: the RGB-D VONet, `vonet_rgbd`, which reads each frame's depth image beside it, as
the paper's Seq-1; the route needs depth, which the quick default route has). Every field can
be overridden, e.g. `--config.beta=1 --config.model_kwargs.growth_rate=8`.
"""

from experiments.configs import common

RGBD = "rgbd"  # the config token of the RGB-D VONet


def get_config(arg: str = "quick"):
  variant, rest = common.parse_arg(arg)
  varied, rest = common.take_protocol(rest)
  rgbd = RGBD in rest
  rest = [t for t in rest if t != RGBD]
  if rest:
    raise ValueError(f"vonet config takes only a variant {common.VARIANTS}, "
                     f"{common.VARIED!r} and {RGBD!r}, got {arg!r}")
  c = common.base("vonet_rgbd", "VONet RGB-D", variant) if rgbd else common.base(
      "vonet", "VONet", variant)
  k = c.model_kwargs
  # The paper's VONet: 7x7 and 5x5 convolutions, three dense blocks with transitions, a
  # fusion dense block, SPP and split translation/rotation heads (jtopo.models.VONet defaults).
  k.stem_features = (32, 64)
  k.block_layers = (4, 4, 4)
  k.fusion_layers = 4
  k.growth_rate = 16
  k.spp_levels = (1, 2, 4)
  k.hidden = 256
  k.head_hidden = 128
  k.dropout = 0.2
  # A jtopo option (jtopo.models.VONet, `fc_norm`): BatchNorm on the SPP vector, which keeps
  # the first FC layer's ELU units out of saturation. The paper has no such layer and its batch
  # statistics are noisy at batch 8, so it is off.
  k.fc_norm = False
  # How the images are standardised (jtopo.models.layers.normalize_image): "image", each image
  # by its own mean and std per channel, so that dusk and fog reach the network as a change of
  # contrast rather than of everything; or "dataset" (ImageNet statistics). With "image"
  # VONet's t % is 7-33 points lower on three maps (docs/results.md, Tables 1-2).
  k.input_norm = "image"
  # A jtopo option (jtopo.models.VONet, `correlation`): the radius (rows, columns) of a cost
  # volume of the two frames' stem features, or None for the paper's network.
  k.correlation = None
  k.correlation_features = 32
  if variant == "smoke":
    k.stem_features = (4, 8)
    k.block_layers = (1, 1, 1)
    k.fusion_layers = 1
    k.growth_rate = 4
    k.spp_levels = (1, 2)
    k.hidden = 16
    k.head_hidden = 8
  elif variant == "quick":
    k.stem_features = (16, 32)
    k.block_layers = (2, 2, 2)
    k.fusion_layers = 2
    k.growth_rate = 12
    k.hidden = 128
    k.head_hidden = 64
    # The CPU demo's recipe of every VO network (common.vo_quick says why).
    common.vo_quick(c)
  if rgbd:
    # The depth channel's scale: the rendered routes' depth buffer ends at 14.5 m (their
    # median depth is 4.5 m).
    k.max_depth_m = 15.0
    if variant == "smoke":
      c.route_kwargs.depth = True
  if varied:
    common.varied_protocol(c, variant, places=False)
  return c

