"""Fields every training config shares, with their defaults (checked by `jtopo.train.checks`).

Variants (the `arg` of `get_config`): `smoke` (tests: seconds, a tiny network, a few steps; the
tests pass a tiny route with `--config.route=...`), `quick` (the CPU demo: minutes on the
default ViZDoom route) and `paper` (the paper's settings: 512x384 input, beta = 10, Adam 1e-3
x0.99 every 2 epochs, batch 2, 100 epochs).
"""

from __future__ import annotations

import ml_collections

VARIANTS = ("smoke", "quick", "paper")
# The fields of `jtopo.data.augment.Augmentation` (a test checks the two lists agree).
AUGMENTATION_FIELDS = ("brightness", "contrast", "saturation", "colour", "darken", "gamma",
                       "haze", "noise_std", "erase", "scale")


# The varied protocol (`varied` in a config arg, e.g. `locnet.py:quick,varied`): the mapping run
# and this many training traversals of the default route, `train_run_1..N`.
VARIED_TRAIN_RUNS = 4
VARIED = "varied"
PLACES_LABEL_SIGMA_M = 0.75  # the varied protocol's soft place targets
PLACES_QUICK_STEPS = 2880  # the quick place recipe's 40 epochs of the default mapping run


def take_protocol(rest: list[str]) -> tuple[bool, list[str]]:
  """`(whether rest names the varied protocol, the other tokens)`."""
  return VARIED in rest, [t for t in rest if t != VARIED]


def varied_protocol(c: ml_collections.ConfigDict, variant: str, places: bool) -> None:
  """Trains on the mapping run and `VARIED_TRAIN_RUNS` training traversals (the default route
  renders them; a route of one's own needs `make_routes --train-runs 4`), with the step budget
  of the mapping-run protocol; place networks also learn soft targets over the key-frames
  (`label_sigma_m`, `jtopo.train.losses.soft_place_targets`). The quick VO recipe counts steps
  already; the quick place recipe's 40 epochs become the 2,880 steps they are on the default
  route; the `paper` variant keeps its epochs (five times the steps)."""
  c.train_runs = ("map_run",) + tuple(f"train_run_{k}" for k in range(1, VARIED_TRAIN_RUNS + 1))
  if places:
    c.label_sigma_m = PLACES_LABEL_SIGMA_M
    if variant == "quick":
      c.num_steps = PLACES_QUICK_STEPS  # num_steps > 0 overrides num_epochs


def parse_arg(arg: str, default_variant: str = "quick") -> tuple[str, list[str]]:
  """`"quick"` or `"deepvo,quick"` -> (variant, the other comma-separated tokens)."""
  tokens = [t.strip() for t in (arg or "").split(",") if t.strip()]
  variants = [t for t in tokens if t in VARIANTS]
  if len(variants) > 1:
    raise ValueError(f"config arg {arg!r} names several variants {variants}")
  return (variants[0] if variants else default_variant), [t for t in tokens if t not in VARIANTS]


def base(model: str, method: str, variant: str) -> ml_collections.ConfigDict:
  c = ml_collections.ConfigDict()
  c.model = model              # a key of jtopo.models.MODELS
  c.method = method            # the name in the paper's tables
  c.model_kwargs = ml_collections.ConfigDict()
  # Loss: "eq1" (Eq. 1, ||dx_hat - dx|| + beta ||dr_hat - dr||), "l2" (DeepVO), "xent" (places).
  c.loss = "eq1"
  c.beta = 10.0
  # Optimiser (Section 4): VONet Adam 1e-3 x0.99 every two epochs.
  c.optimizer = "adam"
  c.learning_rate = 1e-3
  c.lr_decay = 0.99
  c.lr_decay_epochs = 2.0
  c.momentum = 0.9
  c.nesterov = True
  c.grad_clip_norm = 0.0       # 0: off (the paper does not clip)
  c.batch_size = 2
  c.eval_batch_size = 8
  c.num_epochs = 100
  c.num_steps = 0              # > 0 overrides num_epochs
  c.image_hw = (384, 512)      # network input (height, width)
  # Jitter of the training images. `preset`: "default" (photometric), "places" (also haze,
  # noise, occluders, off-path crops), "conditions" (places without the crops, for VO) or
  # "none"; the other keys, None for the preset's value, override a field of
  # `jtopo.data.augment.Augmentation`, e.g. `--config.augmentation.haze=0.3`.
  c.augmentation = ml_collections.ConfigDict(
      {"preset": "default", **{name: None for name in AUGMENTATION_FIELDS}})
  c.lr_schedule = "staircase"  # or "cosine": to zero over the run
  # VO training pairs (jtopo.data.pipeline.VOPairs): frame gaps, and whether each pair is also
  # shown reversed and mirrored; (1,), False, False: the training run's consecutive pairs, as
  # in the paper.
  c.pair_gaps = (1,)
  c.pair_reverse = False
  c.pair_mirror = False
  # Each training image's camera turned about its vertical axis by an angle in [-d, d] degrees
  # (jtopo.data.pipeline `turn_deg`): a VO pair's two cameras each by its own angle, the
  # target moved with them; a place's view, the same place. 0: off, as in the paper.
  c.turn_deg = 0.0
  # Place targets (jtopo.train.losses.soft_place_targets): 0 for one-hot labels (the paper),
  # else the std in metres of the Gaussian over the key-frames' distances to the labelled one.
  c.label_sigma_m = 0.0
  c.seed = 0
  # Data: a route folder; empty -> the default ViZDoom route with `route_kwargs`
  # (jtopo.sim.default_route, rendered on first use).
  c.route = ""
  c.route_kwargs = ml_collections.ConfigDict({"size": (512, 384)})
  c.data_dir = ""              # TFDS data_dir; empty -> "<route>.tfds" beside the route
  # The runs trained on, concatenated: the mapping run alone is the paper's protocol; routes
  # rendered with training runs (`make_routes --train-runs N`) add `train_run_1..N`, e.g.
  # `--config.train_runs=map_run,train_run_1,train_run_2` (the default route then renders the
  # training runs named, with random conditions unless `route_kwargs` holds others).
  # Key-frames, and so the place classes, come from `map_run` whatever is listed.
  c.train_runs = ("map_run",)
  c.eval_run = "query_run"
  c.eval_lengths_m = ()        # KITTI segment lengths; empty -> scaled to the route
  # Key-frame selection (`jtopo.data.keyframes.select_keyframes`; these are its defaults, the
  # paper's 1 m spacing), e.g. `--config.keyframe_kwargs.min_spacing_m=3.0`.
  c.keyframe_kwargs = ml_collections.ConfigDict(
      {"d_th_m": 1.5, "min_spacing_m": 1.0, "min_corr": 0.7, "descriptor_hw": (12, 16)})
  c.log_every_steps = 50
  c.checkpoint_every_steps = 1000
  c.keep_checkpoints = 3
  # Orbax's asynchronous checkpointer: a save returns once the arrays are copied to the host
  # and is written while training goes on. Off by default: a synchronous save is complete, with
  # its SHA-256 manifest, before the next step trains (docs/reliability.md).
  c.async_checkpointing = False
  c.worker_count = 0           # Grain worker processes (0: threads only)
  c.progress = True
  if variant == "smoke":
    c.num_epochs = 0
    c.num_steps = 4
    c.batch_size = 2
    c.eval_batch_size = 4
    c.image_hw = (24, 32)
    c.route_kwargs = ml_collections.ConfigDict({"frames": 24, "size": (64, 48)})
    c.log_every_steps = 1
    c.checkpoint_every_steps = 2
    c.keep_checkpoints = 2
    c.progress = False
  elif variant == "quick":
    c.batch_size = 8
    c.eval_batch_size = 16
    c.image_hw = (96, 128)
    # Depth too: the classical ORB RGB-D odometry of Table 5 needs it (the RGB is the same).
    c.route_kwargs = ml_collections.ConfigDict({"size": (128, 96), "depth": True})
    c.log_every_steps = 10
    c.checkpoint_every_steps = 200
  elif variant != "paper":
    raise ValueError(f"unknown variant {variant!r}; known: {VARIANTS}")
  return c


def vo_quick(c: ml_collections.ConfigDict) -> None:
  """The VO networks' CPU demo (VONet, DeepVO, cnnBspp, DepthVO alike): 8,000 steps of batch 8
  (about 15 minutes for VONet), Adam from 3e-4 with a cosine decay, no dropout, and pairs at
  frame gaps 0, 1 and 2, each also mirrored left to right (`jtopo.data.pipeline.VOPairs`).

  Why: at batch 8 and a CPU's step budget, the paper's recipe (consecutive pairs, dropout, Adam
  at 1e-3) ends every VO network at one constant prediction, the ELU units of its first FC layer
  at -1 for every input. Without dropout the training losses fall further; gaps 0-2 show
  standing still and a double step beside the mapping run's one speed; mirroring gives as many
  turns each way; and VONet's training loss falls below the best constant prediction's after
  about 3,500 steps, so 8,000 steps leave it room to learn (docs/results.md, Tables 1-2).
  """
  c.num_epochs = 0
  c.num_steps = 8000
  c.learning_rate = 3e-4
  c.lr_schedule = "cosine"
  c.pair_gaps = (0, 1, 2)
  c.pair_mirror = True
  c.model_kwargs.dropout = 0.0


def places_optimizer(c: ml_collections.ConfigDict) -> None:
  """LocNet's optimiser (Section 4): SGD with Nesterov momentum at 0.01, no decay.

  Also the place classifiers' augmentation (`Augmentation.places`): the networks learn the
  places from one clean traversal and must recognise them in other light, haze and company.
  """
  c.augmentation.preset = "places"
  c.loss = "xent"
  c.optimizer = "sgd"
  c.learning_rate = 0.01
  c.momentum = 0.9
  c.nesterov = True
  c.lr_decay = 1.0


def places_quick(c: ml_collections.ConfigDict) -> None:
  """The place classifiers' CPU demo: 48x64 input, 40 epochs, SGD+Nesterov from 0.02 with a
  cosine decay (the paper's constant 0.01 learns too slowly for a 20-minute run)."""
  c.image_hw = (48, 64)
  c.num_epochs = 40
  c.learning_rate = 0.02
  c.lr_schedule = "cosine"
