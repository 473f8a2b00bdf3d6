"""The paper's baselines: `--config experiments/configs/baselines.py:<method>,<variant>`.

Methods: `deepvo` (Mohanty et al.: Siamese AlexNet, plain L2 loss with equal weights),
`cnnbspp` (Melekhov et al.: Siamese AlexNet + SPP, the beta-weighted loss of Eq. 1),
`depthvo` (after Nicolai et al.: depth images; needs a route with depth), `resnet34`,
`resnet50`, `resnet101`, `resnet152` (place classifiers compared with LocNet in Tables 3-4).
VO baselines train like VONet (Adam 1e-3 x0.99 every two epochs), classifiers like LocNet
(SGD, Nesterov momentum, 0.01), so the tables compare networks, not schedules. `varied` in the
arg (`resnet34,quick,varied`) trains on the varied protocol (`common.varied_protocol`).
"""

from experiments.configs import common

METHODS = {"deepvo": "DeepVO", "cnnbspp": "cnnBspp", "depthvo": "DepthVO",
           "resnet34": "ResNet-34", "resnet50": "ResNet-50", "resnet101": "ResNet-101",
           "resnet152": "ResNet-152"}
# AlexNet streams: five convolutions; these are torchvision's widths, narrower below for CPU.
ALEXNET_WIDTHS = (64, 192, 384, 256, 256)


def get_config(arg: str = "deepvo,quick"):
  variant, rest = common.parse_arg(arg)
  varied, rest = common.take_protocol(rest)
  if len(rest) != 1 or rest[0] not in METHODS:
    raise ValueError(f"baselines config needs one method of {sorted(METHODS)} (and a variant, "
                     f"and {common.VARIED!r}), got {arg!r}")
  name = rest[0]
  c = _method_config(name, variant)
  if varied:
    common.varied_protocol(c, variant, places=name.startswith("resnet"))
  return c


def _method_config(name: str, variant: str):
  c = common.base(name, METHODS[name], variant)
  k = c.model_kwargs
  if name != "depthvo":
    k.input_norm = "dataset"  # or "image": as VONet's config
  if name.startswith("resnet"):
    common.places_optimizer(c)
    c.batch_size = 16
    if variant == "smoke":
      k.widths = (4, 8, 8, 8)
      k.stage_blocks = (1, 1, 1, 1)
      c.batch_size = 4
      c.image_hw = (32, 32)
    elif variant == "quick":
      common.places_quick(c)
    return c
  if name == "deepvo":
    c.loss = "l2"  # equal weights on translation and rotation (Mohanty et al.)
    k.hidden = (1024, 128)
    k.pool_size = 6
  elif name == "cnnbspp":
    k.spp_levels = (1, 2, 4)
    k.hidden = 1024
    k.head_hidden = 128
  else:  # depthvo
    c.route_kwargs.depth = True
    k.widths = (32, 64, 128)
    k.hidden = 256
  k.dropout = 0.5 if name != "depthvo" else 0.3
  k.fc_norm = False  # as VONet's config: the option of a BatchNorm before the first FC layer
  if variant == "smoke":
    c.image_hw = (64, 64) if name != "depthvo" else (24, 32)
    if name == "depthvo":
      k.widths = (4, 8, 8)
      k.hidden = 16
    else:
      k.widths = (4, 8, 8, 8, 8)
      if name == "deepvo":
        k.hidden = (16, 8)
        k.pool_size = 2
      else:
        k.spp_levels = (1, 2)
        k.hidden = 16
        k.head_hidden = 8
  elif variant == "quick":
    common.vo_quick(c)  # VONet's quick recipe: the tables compare networks, not schedules
    if name != "depthvo":
      k.widths = (32, 96, 128, 96, 96)
      if name == "deepvo":
        k.hidden = (256, 64)
      else:
        k.hidden = 256
        k.head_hidden = 64
  elif variant == "paper" and name != "depthvo":
    k.widths = ALEXNET_WIDTHS
  return c
