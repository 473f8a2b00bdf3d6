"""The TFDS build of a route's frames, stored as ArrayRecord, and the VO and place views of it.

One dataset, `jtopo_frames`, is built from a route folder, one split per run (`map_run`,
`query_run`, any `train_run_<k>`), in sequence order (`disable_shuffling=True`), without
TensorFlow and without the network: one example per frame, `image` (PNG bytes, exactly the
route's file), `depth` (16-bit millimetre PNG bytes, only when every run has depth), `pose`
float64 `[3]` and `frame` int32. Every frame is stored once; the training data are views of it:

* VO (`RouteDatasets.vo[run]`): the consecutive pairs (I_{t-1}, I_t) of a run,
  `jtopo.data.pipeline.VOPairs` of its frames: `img_prev`, `img_cur`, `depth_*`, `pose_*`,
  `frame_*` and the target `euler6_encode(between(p[t-1], p[t]))` (Section 3.1), `rel_pose`.
  Other gaps, reversed and mirrored pairs are the same index transform.
* Places (`RouteDatasets.places[run]`): each frame with its `label` int32 (the nearest node of
  the route's topological map, `jtopo.data.keyframes`) and `node_distance_m` float32. Labels
  come from `topomap.json` when the datasets are opened: another key-frame selection needs no
  new build.

Images stay encoded: the Grain pipeline (`jtopo.data.pipeline`) decodes them with OpenCV.

`build_datasets(route_dir, data_dir)` builds the frames (or reuses a build of the unchanged
route) and returns the views; `open_datasets` only reads, and says clearly when the data_dir is
missing, corrupt or was built from another route. Each build records the route's fingerprint
and the size of every file it wrote in `jtopo_build.json`, written last: a build without it
(interrupted) is never read.

Memory: TFDS's writer keeps up to 1 GB of examples in memory, then spills them to 1000
temporary bucket files which it sorts one at a time. Three things keep a build of any length
bounded without TensorFlow:
  * the in-memory buffer is lowered while building (`shuffle_buffer_bytes`, 64 MB);
  * with `disable_shuffling` TFDS buckets examples by their key, and small integer keys would
    all land in one bucket (read back whole): keys are spread evenly over TFDS's 128-bit key
    space, order kept, so each bucket holds about 1/1000 of the data;
  * the buckets are written through `tf.io.gfile`; when TensorFlow is absent, local files
    stand in for it (only `GFile`, `exists`, `remove` are used), and the open-file limit is
    raised for the 1000 bucket files.
Peak memory is then about `max(buffer, dataset size / 1000)` plus one example.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib.util
import json
import os
import pathlib
import re
import shutil
import types

import cv2
import numpy as np
import tensorflow_datasets as tfds
from tensorflow_datasets.core import shuffle as tfds_shuffle

from jtopo import atomic
from jtopo.data import keyframes as keyframes_lib
from jtopo.data import pipeline
from jtopo.data import route as route_lib
from jtopo.errors import DataDirError, ImageError, RouteError

FRAMES_NAME = "jtopo_frames"
STAMP = "jtopo_build.json"
STAMP_VERSION = 1
# TFDS's shuffler keeps examples in memory up to this many bytes before spilling to disk.
SHUFFLE_BUFFER_BYTES = 64 << 20
_HKEY_SPACE = 2 ** 128  # TFDS's key space: keys are bucketed by key * buckets / 2**128


@dataclasses.dataclass
class RouteConfig(tfds.core.BuilderConfig):
  """Builder config: which route folder to read."""
  route_dir: str = ""


def config_name(route: route_lib.Route) -> str:
  """The TFDS config name of a route: its name, lowercased, `[a-z0-9_]` only."""
  slug = re.sub(r"[^a-z0-9_]+", "_", route.name.lower()).strip("_")
  return slug or "route"


def _read_checked(path: pathlib.Path, hw: tuple[int, int], depth: bool) -> bytes:
  """The file's bytes, after checking that they decode to a frame of the route's size."""
  try:
    data = path.read_bytes()
  except FileNotFoundError:
    raise ImageError(path, "missing frame: file not found") from None
  # IMREAD_UNCHANGED for RGB too: IMREAD_COLOR would silently squeeze a 16-bit frame to 8 bits,
  # which `Route.open(validate_images=True)` refuses; the build must refuse it as well.
  img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
  if img is None:
    raise ImageError(path, "cannot decode the image (corrupt or truncated file?)")
  channels = 1 if img.ndim == 2 else img.shape[2]
  if not depth and (img.dtype != np.uint8 or channels not in (1, 3, 4)):
    raise ImageError(path, f"expected an 8-bit grey, RGB or RGBA frame, got {img.dtype} with "
                     f"{channels} channel(s)")
  if img.shape[:2] != tuple(hw):
    raise ImageError(path, f"frame is {img.shape[1]}x{img.shape[0]} (WxH), expected "
                     f"{hw[1]}x{hw[0]} like the rest of the route")
  if depth and (img.ndim != 2 or img.dtype != np.uint16):
    raise ImageError(path, f"expected a 1-channel 16-bit depth PNG, got {img.dtype} {img.shape}")
  return data


def _spread_key(i: int, n: int) -> int:
  # Order-preserving keys spread over TFDS's key space, so its temporary buckets share the
  # data evenly (see the module docstring).
  return i * (_HKEY_SPACE // max(n, 1))


# tf.Example stores floats as float32; poses are kept exact (metres far from the origin).
def _f64x3():
  return tfds.features.Tensor(shape=(3,), dtype=np.float64,
                              encoding=tfds.features.Encoding.BYTES)


class JtopoFrames(tfds.core.GeneratorBasedBuilder, skip_registration=True):
  """The frames of a route (image, depth, pose, frame id), one split per run."""

  name = FRAMES_NAME
  VERSION = tfds.core.Version("2.0.0")
  RELEASE_NOTES = {"2.0.0": "One example per frame: VO pairs and places are views of it."}

  # TFDS locates a builder's source through `importlib_resources`, which is not a jtopo
  # dependency (and not needed: there is no checksum file or metadata next to this module).
  @tfds.core.utils.classproperty
  @classmethod
  def code_path(cls) -> pathlib.Path:
    return pathlib.Path(__file__)

  @property
  def route(self) -> route_lib.Route:
    if getattr(self, "_route", None) is None:
      self._route = route_lib.Route.open(self.builder_config.route_dir)
    return self._route

  @property
  def with_depth(self) -> bool:
    return all(t.has_depth for t in self.route.traversals.values())

  def _split_generators(self, dl_manager):
    del dl_manager  # everything is local
    return {run: self._generate_examples(run) for run in self.route.traversals}

  def _info(self):
    feats = {"image": tfds.features.Tensor(shape=(), dtype=np.object_), "pose": _f64x3(),
             "frame": np.int32}
    if self.with_depth:
      feats["depth"] = tfds.features.Tensor(shape=(), dtype=np.object_)
    return tfds.core.DatasetInfo(
        builder=self, description="The frames of a jtopo route, in sequence order.",
        features=tfds.features.FeaturesDict(feats), disable_shuffling=True)

  def _generate_examples(self, run):
    trav = self.route[run]
    w, h = trav.image_size
    for i in range(len(trav)):
      ex = {"image": _read_checked(trav.rgb_path(i), (h, w), False), "pose": trav.poses[i],
            "frame": int(trav.frames[i])}
      if self.with_depth:
        ex["depth"] = _read_checked(trav.depth_path(i), (h, w), True)
      yield _spread_key(i, len(trav)), ex


class Places:
  """A run's frames with their place labels: `label` (nearest node) and `node_distance_m`.

  A random-access source (`len`, `[i]`) over the frames source, labels given per frame.
  """

  def __init__(self, frames, labels: np.ndarray, node_distance_m: np.ndarray):
    self.frames, self.labels, self.node_distance_m = frames, labels, node_distance_m

  def __len__(self) -> int:
    return len(self.frames)

  def __getitem__(self, i):
    ex = dict(self.frames[i])
    ex["label"] = np.int32(self.labels[i])
    ex["node_distance_m"] = np.float32(self.node_distance_m[i])
    return ex


class _NeverRaised(Exception):
  pass


# The part of `tf.io.gfile` / `tf.errors` that TFDS's temporary buckets use, on local files.
_LOCAL_TF = types.SimpleNamespace(
    io=types.SimpleNamespace(gfile=types.SimpleNamespace(
        GFile=lambda path, mode: open(os.fspath(path), mode),
        exists=lambda path: os.path.exists(os.fspath(path)),
        remove=lambda path: os.remove(os.fspath(path)))),
    errors=types.SimpleNamespace(ResourceExhaustedError=_NeverRaised))


@contextlib.contextmanager
def _bounded_writer(nbytes: int):
  """Lowers TFDS's writer buffer and lets it spill to disk without TensorFlow (see above)."""
  old_size, old_tf = tfds_shuffle.MAX_MEM_BUFFER_SIZE, tfds_shuffle.tf
  tfds_shuffle.MAX_MEM_BUFFER_SIZE = nbytes
  if importlib.util.find_spec("tensorflow") is None:
    tfds_shuffle.tf = _LOCAL_TF
  old_limit = None
  try:
    import resource  # pylint: disable=g-import-not-at-top  (POSIX only)
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    want = tfds_shuffle.BUCKETS_NUMBER + 256
    if soft != resource.RLIM_INFINITY and soft < want:
      new = want if hard == resource.RLIM_INFINITY else min(want, hard)
      resource.setrlimit(resource.RLIMIT_NOFILE, (new, hard))
      old_limit = (soft, hard)
  except (ImportError, ValueError, OSError):
    resource = None
  try:
    yield
  finally:
    tfds_shuffle.MAX_MEM_BUFFER_SIZE, tfds_shuffle.tf = old_size, old_tf
    if old_limit is not None:
      resource.setrlimit(resource.RLIMIT_NOFILE, old_limit)


@dataclasses.dataclass
class RouteDatasets:
  """The data sources of one route.

  Attributes:
    frames: run -> random-access source of the run's frames (`len`, `[i]` -> dict of numpy).
    vo: run -> its consecutive VO pairs (`pipeline.VOPairs` of `frames[run]`).
    places: run -> its frames with place labels (`Places`; empty unless "places" was asked).
    topomap: the route's topological map (the labels of `places`), or None.
    route: the route.
    version_dir: the folder holding the frames' ArrayRecord files.
  """
  frames: dict
  vo: dict
  places: dict
  topomap: keyframes_lib.TopologicalMap | None
  route: route_lib.Route
  version_dir: pathlib.Path


def _version_dir(data_dir: pathlib.Path, route: route_lib.Route) -> pathlib.Path:
  return data_dir / JtopoFrames.name / config_name(route) / str(JtopoFrames.VERSION)


def _expected_stamp(route: route_lib.Route, route_fp: str) -> dict:
  return {"format_version": STAMP_VERSION, "dataset": JtopoFrames.name,
          "route_dir": os.fspath(route.root), "route_fingerprint": route_fp}


def _file_sizes(vdir: pathlib.Path) -> dict[str, int]:
  return {p.name: p.stat().st_size for p in sorted(vdir.iterdir())
          if p.is_file() and p.name != STAMP}


def _check_build(vdir: pathlib.Path, expected: dict) -> dict:
  """Validates a built version dir against what this route expects; returns the sources."""
  stamp_path = vdir / STAMP
  if not vdir.is_dir():
    others = sorted(p.name for p in vdir.parent.parent.glob("*")) if vdir.parent.parent.is_dir() \
        else []
    raise DataDirError(vdir, "no build of this route here (found builds: "
                       f"{others or 'none'}); run build_datasets(route_dir, data_dir)")
  if not stamp_path.exists():
    raise DataDirError(vdir, f"incomplete or interrupted build: {STAMP} is missing; rebuild "
                       "with build_datasets(...)")
  try:
    stamp = json.loads(stamp_path.read_text())
    files = stamp["files"]
  except (json.JSONDecodeError, KeyError, TypeError):
    raise DataDirError(stamp_path, "corrupt build record; rebuild with build_datasets(...)") \
        from None
  key = "route_fingerprint"
  if stamp.get(key) != expected.get(key):
    raise DataDirError(stamp_path, f"was built from another route (built from "
                       f"{stamp.get('route_dir')!r}, {key} {str(stamp.get(key))[:12]}..., "
                       f"this route {expected['route_dir']!r} has "
                       f"{str(expected.get(key))[:12]}...); rebuild with build_datasets(...)",
                       key=key)
  sizes = _file_sizes(vdir)
  for name, size in files.items():
    if sizes.get(name) != size:
      raise DataDirError(vdir / name, f"corrupt build: file is {sizes.get(name, 'missing')} "
                         f"bytes, {size} were written; rebuild with build_datasets(...)")
  try:
    builder = tfds.builder_from_directory(vdir)
    sources = builder.as_data_source()
    for split, src in sources.items():
      if len(src):
        src[0], src[len(src) - 1]  # pylint: disable=pointless-statement
  except Exception as e:  # TFDS/array_record raise many types on damaged files
    raise DataDirError(vdir, f"cannot read the build ({type(e).__name__}: {e}); rebuild with "
                       "build_datasets(...)") from None
  return dict(sources)


def open_datasets(route_dir, data_dir, *, kinds=("vo", "places")) -> RouteDatasets:
  """Opens the frames of a route built earlier by `build_datasets`; builds nothing.

  `kinds` says which views are wanted: "places" needs the route's topological map.

  Raises:
    DataDirError: the data_dir does not exist, holds no (or an interrupted, or damaged) build
      of this route, was built from another route, or the route has no topological map for
      "places"; names the path.
  """
  route = route_lib.Route.open(route_dir)
  return _open(route, pathlib.Path(data_dir).absolute(), kinds,
               keyframes_lib.route_fingerprint(route))


def _open(route, data_dir: pathlib.Path, kinds, route_fp, frames=None) -> RouteDatasets:
  """The views of the build in `data_dir`; `frames`: its sources, when already checked."""
  if not data_dir.is_dir():
    raise DataDirError(data_dir, "TFDS data_dir does not exist (or is not a folder); build "
                       "it with build_datasets(route_dir, data_dir)")
  vdir = _version_dir(data_dir, route)
  if frames is None:
    frames = _check_build(vdir, _expected_stamp(route, route_fp))
  vo = {run: pipeline.VOPairs(src) for run, src in frames.items() if len(src) > 1}
  places, topomap = {}, None
  if "places" in kinds:
    if not (route.root / keyframes_lib.TOPOMAP_JSON).exists():
      raise DataDirError(route.root / keyframes_lib.TOPOMAP_JSON, "the route has no "
                         "topological map, so no places; run build_datasets(...)")
    topomap = keyframes_lib.TopologicalMap.load(route, fingerprint=route_fp)
    for run, src in frames.items():
      labels, dist = topomap.nearest_node(route[run].poses)
      if not np.array_equal(labels, topomap.labels[run]):
        raise RouteError(route.root / keyframes_lib.TOPOMAP_JSON,
                         f"labels of run {run!r} are not the nearest nodes", key="labels")
      places[run] = Places(src, labels, dist)
  return RouteDatasets(frames=frames, vo=vo, places=places, topomap=topomap, route=route,
                       version_dir=vdir)


def build_datasets(route_dir, data_dir, *, kinds=("vo", "places"), keyframe_kwargs=None,
                   rebuild: bool = False, progress: bool = False,
                   shuffle_buffer_bytes: int = SHUFFLE_BUFFER_BYTES) -> RouteDatasets:
  """Builds (or reuses) the frames dataset of a route; returns its VO and place views.

  Args:
    route_dir: the route folder.
    data_dir: the TFDS data_dir (created if absent).
    kinds: which views: `"vo"`, `"places"` (the frames are built either way).
    keyframe_kwargs: arguments of `keyframes.select_keyframes`. The places use the route's
      `topomap.json`, selected anew when it is missing, stale, or was made with values other
      than those given here (and `select_keyframes`' defaults for the others).
    rebuild: build even when an intact build of the unchanged route exists.
    progress: show TFDS's progress bars.
    shuffle_buffer_bytes: TFDS writer memory (see the module docstring).

  Returns:
    `RouteDatasets`; e.g. `build_datasets(r, d).vo["map_run"][0]["target"]`.

  Raises:
    RouteError, ImageError, PoseFileError: a bad route (naming the file and frame).
    DataDirError: `data_dir` holds the complete build of another route folder (routes of one
      map and seed have the same name): it is kept, and this route needs another data_dir.
  """
  route = route_lib.Route.open(route_dir)
  data_dir = pathlib.Path(data_dir).absolute()
  try:
    data_dir.mkdir(parents=True, exist_ok=True)
  except OSError as e:
    raise DataDirError(data_dir, f"cannot create the data_dir: {e.strerror}") from None
  route_fp = keyframes_lib.route_fingerprint(route)
  if "places" in kinds:
    keyframes_lib.load_or_select(route, **(keyframe_kwargs or {}))
  vdir = _version_dir(data_dir, route)
  expected = _expected_stamp(route, route_fp)
  _refuse_another_routes_build(vdir, expected)
  frames = None
  if not rebuild:
    try:
      frames = _check_build(vdir, expected)  # an intact build of this very route: reuse it
    except DataDirError:
      pass
  if frames is None:
    _write_build(route, data_dir, vdir, expected, progress, shuffle_buffer_bytes)
  return _open(route, data_dir, kinds, route_fp, frames)


def _refuse_another_routes_build(vdir: pathlib.Path, expected: dict) -> None:
  """Refuses to replace a complete build of another route folder (routes of one map and seed
  share the build's folder name): only a build of this folder, stale or damaged, is rebuilt.

  Raises:
    DataDirError: `vdir` holds the build of another route that still exists.
  """
  try:
    stamp = json.loads((vdir / STAMP).read_text())
    other = stamp["route_dir"]
    same_data = stamp["route_fingerprint"] == expected["route_fingerprint"]
  except (OSError, ValueError, KeyError, TypeError):
    return  # no complete build, or a damaged one: nothing of value to keep
  if same_data or other == expected["route_dir"] or not isinstance(other, str):
    return
  if not (pathlib.Path(other) / route_lib.ROUTE_JSON).exists():
    return  # the route it was built from is gone
  raise DataDirError(vdir / STAMP, f"holds the build of another route ({other}); give this "
                     f"route ({expected['route_dir']}) its own data_dir, or remove that build",
                     key="route_dir")


def _write_build(route, data_dir: pathlib.Path, vdir: pathlib.Path, expected: dict,
                 progress: bool, shuffle_buffer_bytes: int) -> None:
  """Builds the frames of `route` into `vdir` (replacing what is there), its stamp last."""
  if vdir.exists():
    shutil.rmtree(vdir)  # stale, damaged or forced: TFDS would otherwise reuse it as is
  cfg = RouteConfig(name=config_name(route), route_dir=os.fspath(route.root))
  builder = JtopoFrames(data_dir=os.fspath(data_dir), config=cfg, file_format="array_record")
  tfds.display_progress_bar(progress)
  try:
    with _bounded_writer(shuffle_buffer_bytes):
      builder.download_and_prepare(download_config=tfds.download.DownloadConfig(
          try_download_gcs=False, compute_stats=tfds.download.ComputeStatsMode.SKIP))
  except OSError as e:  # not writable, disk full: TFDS leaves only an `incomplete.*` dir
    raise DataDirError(data_dir, f"cannot write the {JtopoFrames.name} build: "
                       f"{e.strerror or e}") from None
  stamp = dict(expected, files=_file_sizes(vdir))
  # Written last: its presence means the build is complete.
  atomic.write_text(vdir / STAMP, json.dumps(stamp, indent=2) + "\n")
