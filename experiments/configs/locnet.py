"""LocNet (Section 3.2): `python -m experiments.locnet --config experiments/configs/locnet.py:quick`.

`arg` is a variant, optionally with the depth and the protocol: `"quick"`, `"169,paper"`,
`"quick,varied"` (the mapping run and four training traversals, soft place targets:
`common.varied_protocol`). LocNet-121/169/201 is
the paper's DenseNet with ELU, fused earlier-block features and an extra fully connected layer.
"""

from experiments.configs import common

DEPTHS = ("121", "169", "201")


def get_config(arg: str = "quick"):
  variant, rest = common.parse_arg(arg)
  varied, rest = common.take_protocol(rest)
  depth = "121"
  for t in rest:
    if t not in DEPTHS:
      raise ValueError(f"locnet config: unknown token {t!r} (depths {DEPTHS}, variants "
                       f"{common.VARIANTS})")
    depth = t
  c = common.base(f"locnet{depth}", f"LocNet-{depth}", variant)
  common.places_optimizer(c)
  k = c.model_kwargs
  k.hidden = 1024
  k.dropout = 0.2
  k.input_norm = "dataset"  # or "image": as VONet's config
  c.batch_size = 16
  if variant == "smoke":
    k.block_layers = (1, 1, 1, 1)
    k.growth_rate = 4
    k.init_features = 8
    k.hidden = 16
    c.batch_size = 4
    c.image_hw = (32, 32)
  elif variant == "quick":
    common.places_quick(c)
  if varied:
    common.varied_protocol(c, variant, places=True)
  return c
