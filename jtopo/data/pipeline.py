"""Grain input pipelines for VONet and LocNet over the TFDS sources of `tfds_builders`.

Training:  `MapDataset.source` (of one run, or of several: `concat_sources`) -> equal-size
shard -> seeded shuffle (a new order each epoch) -> repeat -> OpenCV decode + resize ->
photometric augmentation (train only, seeded per example) -> fixed-shape batches
(`drop_remainder=True`, so a jitted step compiles once).
Evaluation: the same decode, in order, every example once, the last batch padded and marked
by a `valid` mask.

`make_iterator(ds, worker_count)` turns a dataset into an iterator (optionally fed by worker
processes) whose `get_state()` / `set_state()` checkpoint the position: a resumed run continues
with the very batches an uninterrupted run would have seen.

Batches (numpy; `B` = batch_size, `(H, W)` = image_hw):
  * VO: `img_prev`, `img_cur` float32 `[B, H, W, 3]` in [0, 1], `target` float32 `[B, 4]`
    (Euler6 `[dx, dy, sin, cos]` of I_{t-1} -> I_t), `frame` int32 `[B]` (id of I_t); with
    `depth=True` also `depth_prev`, `depth_cur` float32 `[B, H, W, 1]` in metres (0 = none).
  * Places: `image` float32 `[B, H, W, 3]`, `label` int32 `[B]`, `pose` float32 `[B, 3]`,
    `frame` int32 `[B]`; with `depth=True` also `depth` float32 `[B, H, W, 1]`.
  * Eval variants add `valid` bool `[B]` (False on the padding of the last batch).

>>> import numpy as np, cv2
>>> png = cv2.imencode(".png", np.zeros((8, 8, 3), np.uint8))[1].tobytes()
>>> src = [{"image": png, "label": i, "pose": np.zeros(3), "frame": i} for i in range(5)]
>>> it = make_iterator(place_eval_dataset(src, batch_size=2, image_hw=(4, 4)))
>>> [b["valid"].tolist() for b in it]
[[True, True], [True, True], [True, False]]
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import cv2
import grain
import numpy as np

from jtopo import geometry
from jtopo.data import augment
from jtopo.errors import ArgumentError, ImageError

VO_KEYS = ("img_prev", "img_cur", "target", "frame_cur")
VO_DEPTH_KEYS = ("depth_prev", "depth_cur")
PLACE_KEYS = ("image", "label", "pose", "frame")
# The largest `turn_deg` of `vo_dataset` and `place_dataset`. The strip a turned camera sees
# and the image does not, filled by reflection, is `fx * tan(turn)` columns: an eighth of a
# 90-degree view at 15 degrees.
MAX_TURN_DEG = 15.0


def decode_rgb(data: bytes, image_hw: tuple[int, int], frame: Any = None) -> np.ndarray:
  """PNG/JPEG bytes -> `float32 [H, W, 3]` RGB in [0, 1], resized to `image_hw = (H, W)`."""
  img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
  if img is None:
    raise ImageError(None, "cannot decode the image bytes of this example (corrupt data "
                     "source?)", frame=frame)
  img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
  img = _resize(img, image_hw, cv2.INTER_AREA, cv2.INTER_LINEAR)
  return img.astype(np.float32) * np.float32(1.0 / 255.0)


def decode_depth_m(data: bytes, image_hw: tuple[int, int], frame: Any = None) -> np.ndarray:
  """16-bit millimetre PNG bytes -> `float32 [H, W, 1]` metres, resized to `image_hw`."""
  d = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
  if d is None or d.ndim != 2 or d.dtype != np.uint16:
    raise ImageError(None, "cannot decode the depth bytes of this example as a 16-bit "
                     "1-channel PNG", frame=frame)
  # Nearest neighbour: averaging across a depth edge invents surfaces that are not there.
  d = _resize(d, image_hw, cv2.INTER_NEAREST, cv2.INTER_NEAREST)
  return (d.astype(np.float32) * np.float32(1e-3))[..., None]


def _resize(img, image_hw, down, up):
  h, w = image_hw
  if img.shape[:2] == (h, w):
    return img
  interp = down if h < img.shape[0] and w < img.shape[1] else up
  return cv2.resize(img, (w, h), interpolation=interp)


# The transforms are classes (not closures) so that worker processes can pickle them.
class _DecodeVO(grain.transforms.Map):

  def __init__(self, image_hw, depth):
    self.image_hw, self.depth = tuple(image_hw), depth

  def map(self, ex):
    frame = int(ex["frame_cur"])
    out = {"img_prev": decode_rgb(ex["img_prev"], self.image_hw, frame),
           "img_cur": decode_rgb(ex["img_cur"], self.image_hw, frame),
           "target": np.asarray(ex["target"], np.float32),
           "frame": np.int32(frame)}
    if self.depth:
      out["depth_prev"] = decode_depth_m(ex["depth_prev"], self.image_hw, frame)
      out["depth_cur"] = decode_depth_m(ex["depth_cur"], self.image_hw, frame)
    if ex.get("mirror", False):  # a VOPairs mirror image: its target is mirrored already
      for k in ("img_prev", "img_cur", "depth_prev", "depth_cur"):
        if k in out:
          out[k] = np.ascontiguousarray(out[k][:, ::-1])
    return out


class _DecodePlace(grain.transforms.Map):

  def __init__(self, image_hw, depth):
    self.image_hw, self.depth = tuple(image_hw), depth

  def map(self, ex):
    frame = int(ex["frame"])
    out = {"image": decode_rgb(ex["image"], self.image_hw, frame),
           "label": np.int32(ex["label"]),
           "pose": np.asarray(ex["pose"], np.float32),
           "frame": np.int32(frame)}
    if self.depth:
      out["depth"] = decode_depth_m(ex["depth"], self.image_hw, frame)
    return out


class _Augment(grain.transforms.RandomMap):
  """Jitters the RGB fields of an example with one draw for all of them.

  A VO pair gets the same jitter on both frames: the change models another day or camera, and a
  brightness jump between consecutive frames would be a cue unrelated to motion.
  """

  def __init__(self, keys: Sequence[str], aug: augment.Augmentation):
    self.keys, self.aug = tuple(keys), aug

  def random_map(self, ex, rng: np.random.Generator):
    p = self.aug.sample(rng)
    ex = dict(ex)
    for k in self.keys:
      ex[k] = augment.apply_jitter(ex[k], p)
    if "crop" in p and "depth" in ex:  # the same view of the depth image
      ex["depth"] = augment.crop(ex["depth"][..., 0], p["crop"], cv2.INTER_NEAREST)[..., None]
    return ex


class _Turn(grain.transforms.RandomMap):
  """A turn augmentation: angles up to `max_rad` (radians) of a camera of `intrinsics`."""

  def __init__(self, max_rad: float, intrinsics: dict):
    self.max_rad, self.intrinsics = float(max_rad), dict(intrinsics)


class _TurnPair(_Turn):
  """Turns each camera of a decoded VO pair about its vertical axis by its own random angle in
  `[-max_rad, max_rad]` (`augment.turn_view`) and moves the pair's target with them, exactly.

  With the first camera turned by `u` and the second by `v`, the motion between them is the
  pair's `(t, dθ)` seen from the turned first camera: `(R(-u) t, dθ - u + v)`. So a pair gains
  turns the route never made, and headings off its direction of travel (a side component of
  `t`), from the same two places. Depth images turn with their cameras (`augment.turn_depth`).
  """

  def random_map(self, ex, rng: np.random.Generator):
    u, v = rng.uniform(-self.max_rad, self.max_rad, size=2)
    ex = dict(ex)
    ex["img_prev"] = augment.turn_view(ex["img_prev"], u, self.intrinsics)
    ex["img_cur"] = augment.turn_view(ex["img_cur"], v, self.intrinsics)
    if "depth_prev" in ex:
      ex["depth_prev"] = augment.turn_depth(ex["depth_prev"], u, self.intrinsics)
      ex["depth_cur"] = augment.turn_depth(ex["depth_cur"], v, self.intrinsics)
    dx, dy, s, c = (float(x) for x in ex["target"])
    cu, su = np.cos(u), np.sin(u)
    dth = np.arctan2(s, c) - u + v
    ex["target"] = np.array([cu * dx + su * dy, -su * dx + cu * dy, np.sin(dth), np.cos(dth)],
                            np.float32)
    return ex


class _TurnView(_Turn):
  """Turns a decoded place example's camera about its vertical axis by a random angle in
  `[-max_rad, max_rad]` (`augment.turn_view`): the same place seen with another heading, so
  its label stays; a depth image turns with it (`augment.turn_depth`)."""

  def random_map(self, ex, rng: np.random.Generator):
    ex = dict(ex)
    yaw = rng.uniform(-self.max_rad, self.max_rad)
    ex["image"] = augment.turn_view(ex["image"], yaw, self.intrinsics)
    if "depth" in ex:
      ex["depth"] = augment.turn_depth(ex["depth"], yaw, self.intrinsics)
    return ex


class _AddValid(grain.transforms.MapWithIndex):

  def __init__(self, n: int):
    self.n = n

  def map_with_index(self, index, ex):
    ex = dict(ex)
    ex["valid"] = np.bool_(index < self.n)
    return ex


def _derived_seeds(seed: int) -> tuple[int, int, int]:
  # Grain shuffles epoch e with `seed + e`, so seeds 0 and 1 would share orders one epoch
  # apart; SeedSequence gives unrelated streams for shuffling, augmentation and turns.
  s = np.random.SeedSequence(int(seed)).generate_state(3)
  return int(s[0]), int(s[1]), int(s[2])


def _check_args(source, batch_size, image_hw, shard_index, shard_count, keys):
  if not (isinstance(batch_size, (int, np.integer)) and batch_size > 0):
    raise ArgumentError("batch_size", f"batch_size must be a positive int, got {batch_size!r}")
  if (len(image_hw) != 2 or not all(isinstance(v, (int, np.integer)) and v > 0
                                    for v in image_hw)):
    raise ArgumentError("image_hw", f"image_hw must be (height, width) of positive ints, got "
                      f"{image_hw!r}")
  if not (0 <= shard_index < shard_count):
    raise ArgumentError("shard_index", f"need 0 <= shard_index < shard_count, got {shard_index}, "
                      f"{shard_count}")
  if len(source) == 0:
    raise ArgumentError("source", "the data source is empty")
  missing = [k for k in keys if k not in source[0]]
  if missing:
    raise ArgumentError(missing[0], f"the data source's examples lack {missing} (has "
                        f"{sorted(source[0])}); for depth, build the route with depth")


def _train_dataset(source, decode, aug_keys, *, batch_size, seed, train, num_epochs,
                   shard_index, shard_count, augmentation, turn=None):
  ds = grain.MapDataset.source(source)
  # Equal-size shards (the few examples past a multiple of shard_count are left out), so every
  # host has the same number of batches and no host waits for another at an epoch's end.
  per_shard = len(ds) // shard_count
  if per_shard < batch_size:
    raise ArgumentError("batch_size", f"a shard holds {per_shard} examples, fewer than batch_size "
                      f"{batch_size}: no full batch")
  ds = ds[:per_shard * shard_count][shard_index::shard_count]
  shuffle_seed, aug_seed, turn_seed = _derived_seeds(seed)
  ds = ds.shuffle(seed=shuffle_seed).repeat(num_epochs).map(decode)
  if train and turn is not None:
    ds = ds.random_map(turn, seed=turn_seed)
  if train and augmentation is not None:
    ds = ds.random_map(_Augment(aug_keys, augmentation), seed=aug_seed)
  return ds.batch(batch_size, drop_remainder=True)


def _eval_dataset(source, decode, *, batch_size, shard_index, shard_count):
  ds = grain.MapDataset.source(source)
  n = len(ds)
  # Every shard gets ceil(n / count) slots, padded to whole batches, so all hosts run the same
  # number of steps; padding repeats the shard's last example with valid=False.
  idx = list(range(shard_index, n, shard_count))
  slots = math.ceil(math.ceil(n / shard_count) / batch_size) * batch_size
  real = len(idx)
  idx += [idx[-1] if idx else n - 1] * (slots - real)
  ds = ds.slice(idx).map(decode).map_with_index(_AddValid(real))
  return ds.batch(batch_size, drop_remainder=True)


def check_pair_gaps(gaps) -> tuple[int, ...]:
  """`gaps` as a tuple; `ArgumentError [pair_gaps]` unless they are distinct ints >= 0."""
  gaps = tuple(gaps) if isinstance(gaps, (tuple, list)) else (gaps,)
  if not gaps or any(not isinstance(k, (int, np.integer)) or isinstance(k, bool) or k < 0
                     for k in gaps) or len(set(gaps)) != len(gaps):
    raise ArgumentError("pair_gaps",
                        f"pair gaps must be distinct non-negative ints, got {gaps!r}")
  return gaps


class VOPairs:
  """Pairs `(I_i, I_{i+k})` of one run's frames for every gap `k` of `gaps`, optionally also
  reversed and mirrored: an index transform, each frame stored once.

  `frames` is a random-access source of a run's frames in sequence order, examples with
  `image`, `pose` `[3]`, `frame` (and `depth`), as `tfds_builders.build_datasets(...).frames[run]`;
  or another `VOPairs`, whose frames are then paired anew. `build_datasets(...).vo[run]` is
  `VOPairs(frames[run])`, the consecutive pairs.

  A mapping run driven at one speed along one path teaches a network the run, not the motion:
  every consecutive pair moves about the same distance, and each place's turn can be told from
  one image alone. Gaps give other distances (`k = 0`, the same frame twice, is standing
  still; `k = 2` twice the step), and a reversed pair (`I_{i+k}`, `I_i`) has the opposite
  motion for the same two images, so only a comparison of the two frames predicts it (gap 0
  is not reversed: it would be the same pair).

  With `mirror`, every pair is also shown mirrored left to right: the same motion in a mirrored
  world, `[dx, -dy, -sin dθ, cos dθ]` (exact for a camera whose principal point is the image
  centre, as rendered routes have). A mirrored place turns the other way, so it too stops a
  network from telling the turn from one image, without asking it for the sign of `dx`.

  Examples: `img_prev`, `img_cur` (the frames' `image`), `pose_*`, `frame_*` (and `depth_*`)
  of the two frames, `target` (Euler6) and `rel_pose` (`geometry.vo_targets_np`); with
  `mirror` also `mirror` (True on a mirrored copy: the decoder flips its images; poses stay
  the route's). Index order: gap by gap (in `gaps` order), forward pairs of a gap first, then
  its reversed ones; with `mirror` the mirrored copies of all of them follow.

  >>> frames = [{"image": f"{i}", "frame": i, "pose": np.array([i, 0.0, 0.0])} for i in range(4)]
  >>> pairs = VOPairs(frames, gaps=(2,), reverse=True)
  >>> len(pairs), pairs[0]["img_prev"], pairs[0]["img_cur"], pairs[0]["target"].tolist()
  (4, '0', '2', [2.0, 0.0, 0.0, 1.0])
  >>> pairs[2]["img_prev"], pairs[2]["img_cur"], float(pairs[2]["target"][0])
  ('2', '0', -2.0)
  """

  _FIELDS = {"image": "img", "depth": "depth", "pose": "pose", "frame": "frame"}

  def __init__(self, frames, gaps: Sequence[int] = (1,), reverse: bool = False,
               mirror: bool = False):
    gaps = check_pair_gaps(gaps)
    frames = frames.frames if isinstance(frames, VOPairs) else frames
    n = len(frames)
    if max(gaps) >= n:
      raise ArgumentError("pair_gaps", f"gap {max(gaps)} is longer than the run ({n} frames)")
    self.frames, self.gaps, self.reverse, self.mirror = frames, gaps, bool(reverse), bool(mirror)
    # A gap-k pair starts at frame i in [0, n - 1 - k]. A gap-0 pair reversed is itself, so it
    # is not repeated.
    self._counts = [(n - k) * (2 if reverse and k else 1) for k in gaps]
    self._starts = np.cumsum([0] + self._counts)

  def __len__(self) -> int:
    return int(self._starts[-1]) * (2 if self.mirror else 1)

  def _frame(self, i: int) -> dict:
    """Frame `i`'s fields under their pair names (`image` -> `img`, ...)."""
    ex = self.frames[i]
    return {name: ex[key] for key, name in self._FIELDS.items() if key in ex}

  def __getitem__(self, index):
    index = int(index)
    if not 0 <= index < len(self):
      raise IndexError(f"pair {index} of {len(self)}")
    unmirrored = int(self._starts[-1])
    mirrored = index >= unmirrored
    index -= unmirrored if mirrored else 0
    g = int(np.searchsorted(self._starts, index, side="right")) - 1
    k, j = self.gaps[g], index - int(self._starts[g])
    forward = len(self.frames) - k
    backward = j >= forward  # (never for k = 0)
    i = j - forward if backward else j
    a, b = self._frame(i), self._frame(i + k)
    if backward:
      a, b = b, a
    target, rel = geometry.vo_targets_np(a["pose"], b["pose"])
    if mirrored:
      target, rel = target * [1, -1, -1, 1], rel * [1, -1, -1]
    out = {"target": target.astype(np.float32), "rel_pose": rel.astype(np.float32)}
    if self.mirror:
      out["mirror"] = mirrored
    for key, v in a.items():
      out[f"{key}_prev"] = v
    for key, v in b.items():
      out[f"{key}_cur"] = v
    return out


def concat_sources(sources: Sequence):
  """Several random-access sources as one: the examples of `sources[0]`, then `sources[1]`...

  This is how training takes several runs (`map_run`, `train_run_1`, ...): each run's source
  (its VO pairs, `VOPairs` of its frames, or its places) is made alone, so that no pair spans two
  runs, and the shuffle of `vo_dataset` / `place_dataset` mixes the runs in every epoch. A
  single source is returned as it is.

  >>> both = concat_sources([[{"frame": 0}, {"frame": 1}], [{"frame": 0}]])
  >>> len(both), [both[i]["frame"] for i in range(len(both))]
  (3, [0, 1, 0])
  """
  sources = list(sources)
  if not sources:
    raise ArgumentError("source", "no source to concatenate")
  if len(sources) == 1:
    return sources[0]
  return grain.MapDataset.concatenate([grain.MapDataset.source(s) for s in sources])


def vo_dataset(source, *, batch_size: int, image_hw: tuple[int, int], seed: int,
               train: bool, num_epochs: int | None = None, shard_index: int = 0,
               shard_count: int = 1, depth: bool = False,
               augmentation: augment.Augmentation | None = augment.Augmentation(),
               turn_deg: float = 0.0, intrinsics: dict | None = None) -> grain.MapDataset:
  """Batches of VO pairs for training (`train=True`: augmented) or validation.

  Args:
    source: a split of `tfds_builders.build_datasets(...).vo` (any random-access sequence of
      VO-pair example dicts).
    batch_size: examples a batch, per host (`B`).
    image_hw: `(H, W)` the images are resized to.
    seed: data-order seed; the same seed gives the same batches.
    train: apply the photometric `augmentation`.
    num_epochs: passes over the data; None repeats forever.
    shard_index, shard_count: this host's shard (e.g. `jax.process_index()`, `process_count()`).
    depth: add `depth_prev`, `depth_cur` `[B, H, W, 1]`.
    augmentation: the jitter ranges (None: no augmentation even in training).
    turn_deg: in training, turn each camera of a pair by its own angle in `[-turn_deg,
      turn_deg]` degrees and the target with them (`_TurnPair`, `augment.turn_view`); 0: off.
    intrinsics: the route's pinhole intrinsics (`Route.intrinsics`), needed for `turn_deg`.

  Returns:
    A `grain.MapDataset` of batches (see the module docstring); iterate with `make_iterator`.

  Raises:
    ArgumentError: bad arguments, or a source without the needed fields (`arg` names them).
  """
  keys = VO_KEYS + (VO_DEPTH_KEYS if depth else ())
  _check_args(source, batch_size, image_hw, shard_index, shard_count, keys)
  if train and augmentation is not None and augmentation.geometric:
    raise ArgumentError("augmentation.scale", "VO pairs take photometric augmentation only: a "
                        "crop (scale > 0) would change the pair's apparent motion")
  turn = _turn(_TurnPair, turn_deg, intrinsics, image_hw) if train else None
  return _train_dataset(source, _DecodeVO(image_hw, depth), ("img_prev", "img_cur"),
                        batch_size=batch_size, seed=seed, train=train, num_epochs=num_epochs,
                        shard_index=shard_index, shard_count=shard_count,
                        augmentation=augmentation, turn=turn)


def check_turn(turn_deg, intrinsics) -> float:
  """The `turn_deg` of `vo_dataset` and `place_dataset` in degrees, checked with the
  `intrinsics` it needs.

  Raises:
    ArgumentError [turn_deg]: not a number in `[0, MAX_TURN_DEG]`.
    ArgumentError [intrinsics]: a turn without a camera's `fx, fy, cx, cy, width, height`.
  """
  if (isinstance(turn_deg, bool) or not isinstance(turn_deg, (int, float))
      or not 0 <= turn_deg <= MAX_TURN_DEG):
    raise ArgumentError("turn_deg", f"turn_deg must be a number of degrees in [0, "
                        f"{MAX_TURN_DEG:g}], got {turn_deg!r}")
  if turn_deg and (not isinstance(intrinsics, dict) or any(
      k not in intrinsics for k in ("fx", "fy", "cx", "cy", "width", "height"))):
    raise ArgumentError("intrinsics", "turning the cameras needs the route's pinhole "
                        f"intrinsics (fx, fy, cx, cy, width, height), got {intrinsics!r}")
  return float(turn_deg)


def _turn(kind, turn_deg, intrinsics, image_hw):
  """The turn augmentation `kind` (`_TurnPair`, `_TurnView`) of `turn_deg`, None for 0."""
  if not check_turn(turn_deg, intrinsics):
    return None
  return kind(math.radians(turn_deg), augment.scale_intrinsics(intrinsics, image_hw))


def place_dataset(source, *, batch_size: int, image_hw: tuple[int, int], seed: int,
                  train: bool, num_epochs: int | None = None, shard_index: int = 0,
                  shard_count: int = 1, depth: bool = False,
                  augmentation: augment.Augmentation | None = augment.Augmentation(),
                  turn_deg: float = 0.0, intrinsics: dict | None = None) -> grain.MapDataset:
  """Batches of labelled frames for LocNet; arguments as in `vo_dataset`.

  `source` is a split of `build_datasets(...).places`. `turn_deg` turns each training image's
  camera by an angle in `[-turn_deg, turn_deg]` degrees (`_TurnView`): the same place.
  """
  keys = PLACE_KEYS + (("depth",) if depth else ())
  _check_args(source, batch_size, image_hw, shard_index, shard_count, keys)
  turn = _turn(_TurnView, turn_deg, intrinsics, image_hw) if train else None
  return _train_dataset(source, _DecodePlace(image_hw, depth), ("image",),
                        batch_size=batch_size, seed=seed, train=train, num_epochs=num_epochs,
                        shard_index=shard_index, shard_count=shard_count,
                        augmentation=augmentation, turn=turn)


def vo_eval_dataset(source, *, batch_size: int, image_hw: tuple[int, int],
                    shard_index: int = 0, shard_count: int = 1,
                    depth: bool = False) -> grain.MapDataset:
  """Every VO pair once, in order, unaugmented; the last batch padded (`valid` bool `[B]`).

  Sharded, host `i` gets pairs `i, i + count, ...`.
  """
  keys = VO_KEYS + (VO_DEPTH_KEYS if depth else ())
  _check_args(source, batch_size, image_hw, shard_index, shard_count, keys)
  return _eval_dataset(source, _DecodeVO(image_hw, depth), batch_size=batch_size,
                       shard_index=shard_index, shard_count=shard_count)


def place_eval_dataset(source, *, batch_size: int, image_hw: tuple[int, int],
                       shard_index: int = 0, shard_count: int = 1,
                       depth: bool = False) -> grain.MapDataset:
  """Every frame of a run once, in order, for inference; padded like `vo_eval_dataset`."""
  keys = PLACE_KEYS + (("depth",) if depth else ())
  _check_args(source, batch_size, image_hw, shard_index, shard_count, keys)
  return _eval_dataset(source, _DecodePlace(image_hw, depth), batch_size=batch_size,
                       shard_index=shard_index, shard_count=shard_count)


def make_iterator(ds: grain.MapDataset, worker_count: int = 0, *, read_threads: int = 4,
                  prefetch_batches: int = 8, worker_buffer_size: int = 2):
  """An iterator over `ds` whose position is checkpointable.

  Args:
    ds: a dataset from `vo_dataset`, `place_dataset` or the eval variants.
    worker_count: worker processes decoding batches (0: threads in this process only).
    read_threads: threads per process that compute batches ahead.
    prefetch_batches: batches each process computes ahead.
    worker_buffer_size: batches each worker process holds ready.

  Returns:
    A `grain.DatasetIterator`: `next(it)` gives a batch dict; `it.get_state()` returns a small
    JSON-able dict, and `it.set_state(state)` on a fresh iterator of the same dataset resumes
    right after the last batch taken when the state was saved.
  """
  if worker_count < 0:
    raise ArgumentError("worker_count", f"worker_count must be >= 0, got {worker_count}")
  it_ds = ds.to_iter_dataset(grain.ReadOptions(num_threads=read_threads,
                                               prefetch_buffer_size=prefetch_batches))
  if worker_count > 0:
    it_ds = it_ds.mp_prefetch(grain.MultiprocessingOptions(
        num_workers=worker_count, per_worker_buffer_size=worker_buffer_size))
  return iter(it_ds)
