"""TFDS builders over route folders: VO pairs and places, stored as ArrayRecord.

Two datasets are built from one route folder, one split per run (`map_run`, `query_run`, any
`train_run_<k>`), in sequence order (`disable_shuffling=True`), without TensorFlow and without
the network:

* `jtopo_vo_pairs`: one example per consecutive pair (I_{t-1}, I_t) of a run:
  `img_prev`, `img_cur` (PNG bytes, exactly the route's files), `depth_prev`, `depth_cur`
  (16-bit millimetre PNG bytes, only when every run has depth), `target` float32 `[4]` =
  `euler6_encode(between(p[t-1], p[t]))` (Section 3.1), `rel_pose` float32 `[3]`,
  `frame_prev`, `frame_cur` int32 frame ids, `pose_prev`, `pose_cur` float64 `[3]`.
* `jtopo_places`: one example per frame: `image` (PNG bytes), `depth` (if any), `label` int32
  (node of the topological map, `jtopo.data.keyframes`), `pose` float64 `[3]`, `frame` int32,
  `node_distance_m` float32.

Images stay encoded: the Grain pipeline (`jtopo.data.pipeline`) decodes them with OpenCV.

`build_datasets(route_dir, data_dir)` builds both (or reuses a build of the unchanged route)
and returns their data sources; `open_datasets` only reads, and says clearly when the data_dir
is missing, corrupt or was built from another route. Each build records the route's
fingerprint and the size of every file it wrote in `jtopo_build.json`, written last: a build
without it (interrupted) is never read.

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
import hashlib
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

from jtopo import atomic, geometry
from jtopo.data import keyframes as keyframes_lib
from jtopo.data import route as route_lib
from jtopo.errors import DataDirError, ImageError, RouteError

VO_NAME = "jtopo_vo_pairs"
PLACES_NAME = "jtopo_places"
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


class _RouteBuilder(tfds.core.GeneratorBasedBuilder, skip_registration=True):
  """Shared parts of the two builders: the route, its splits, the feature dict."""

  VERSION = tfds.core.Version("1.0.0")
  RELEASE_NOTES = {"1.0.0": "First release."}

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


class JtopoVoPairs(_RouteBuilder):
  """VO pairs (I_{t-1}, I_t) of a route with their Euler6 targets, one split per run."""

  name = VO_NAME

  def _info(self):
    feats = {
        "img_prev": tfds.features.Tensor(shape=(), dtype=np.object_),
        "img_cur": tfds.features.Tensor(shape=(), dtype=np.object_),
        "target": tfds.features.Tensor(shape=(4,), dtype=np.float32),
        "rel_pose": tfds.features.Tensor(shape=(3,), dtype=np.float32),
        "frame_prev": np.int32,
        "frame_cur": np.int32,
        "pose_prev": _f64x3(),
        "pose_cur": _f64x3(),
    }
    if self.with_depth:
      feats["depth_prev"] = tfds.features.Tensor(shape=(), dtype=np.object_)
      feats["depth_cur"] = tfds.features.Tensor(shape=(), dtype=np.object_)
    return tfds.core.DatasetInfo(
        builder=self, description="Consecutive frame pairs of a jtopo route (VONet data).",
        features=tfds.features.FeaturesDict(feats), disable_shuffling=True)

  def _generate_examples(self, run):
    trav = self.route[run]
    w, h = trav.image_size
    depth = self.with_depth
    poses = trav.poses
    targets, rels = geometry.vo_targets_np(poses[:-1], poses[1:])
    n = len(trav) - 1
    # Each frame is read once and kept for the next pair: only two frames are in memory.
    prev = _read_checked(trav.rgb_path(0), (h, w), False)
    prev_d = _read_checked(trav.depth_path(0), (h, w), True) if depth else None
    for t in range(1, len(trav)):
      cur = _read_checked(trav.rgb_path(t), (h, w), False)
      ex = {
          "img_prev": prev, "img_cur": cur, "target": targets[t - 1], "rel_pose": rels[t - 1],
          "frame_prev": int(trav.frames[t - 1]), "frame_cur": int(trav.frames[t]),
          "pose_prev": poses[t - 1], "pose_cur": poses[t],
      }
      if depth:
        cur_d = _read_checked(trav.depth_path(t), (h, w), True)
        ex["depth_prev"], ex["depth_cur"] = prev_d, cur_d
        prev_d = cur_d
      yield _spread_key(t - 1, n), ex
      prev = cur


class JtopoPlaces(_RouteBuilder):
  """Frames of a route with their place labels (LocNet data), one split per run."""

  name = PLACES_NAME

  def _info(self):
    feats = {
        "image": tfds.features.Tensor(shape=(), dtype=np.object_),
        "label": np.int32,
        "pose": _f64x3(),
        "frame": np.int32,
        "node_distance_m": np.float32,
    }
    if self.with_depth:
      feats["depth"] = tfds.features.Tensor(shape=(), dtype=np.object_)
    return tfds.core.DatasetInfo(
        builder=self, description="Frames of a jtopo route labelled with their topological node.",
        features=tfds.features.FeaturesDict(feats), disable_shuffling=True)

  def _generate_examples(self, run):
    trav = self.route[run]
    w, h = trav.image_size
    tm = keyframes_lib.TopologicalMap.load(self.route)
    labels, dist = tm.nearest_node(trav.poses)
    if not np.array_equal(labels, tm.labels[run]):
      raise RouteError(self.route.root / keyframes_lib.TOPOMAP_JSON,
                       f"labels of run {run!r} are not the nearest nodes", key="labels")
    for i in range(len(trav)):
      ex = {"image": _read_checked(trav.rgb_path(i), (h, w), False), "label": int(labels[i]),
            "pose": trav.poses[i], "frame": int(trav.frames[i]),
            "node_distance_m": np.float32(dist[i])}
      if self.with_depth:
        ex["depth"] = _read_checked(trav.depth_path(i), (h, w), True)
      yield _spread_key(i, len(trav)), ex


BUILDERS = {"vo": JtopoVoPairs, "places": JtopoPlaces}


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
    vo: run -> random-access source of VO pair examples (`len`, `[i]` -> dict of numpy).
    places: run -> source of place examples (absent when not built).
    topomap: the route's topological map (labels of `places`), or None.
    route: the route.
    version_dirs: dataset kind -> the folder holding its ArrayRecord files.
  """
  vo: dict
  places: dict
  topomap: keyframes_lib.TopologicalMap | None
  route: route_lib.Route
  version_dirs: dict


def _version_dir(data_dir: pathlib.Path, kind: str, route: route_lib.Route) -> pathlib.Path:
  cls = BUILDERS[kind]
  return data_dir / cls.name / config_name(route) / str(cls.VERSION)


def _expected_stamp(kind: str, route: route_lib.Route, route_fp: str) -> dict:
  stamp = {"format_version": STAMP_VERSION, "dataset": BUILDERS[kind].name,
           "route_dir": os.fspath(route.root), "route_fingerprint": route_fp}
  if kind == "places":
    path = route.root / keyframes_lib.TOPOMAP_JSON
    stamp["topomap_sha256"] = hashlib.sha256(path.read_bytes()).hexdigest()
  return stamp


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
  for key in ("route_fingerprint", "topomap_sha256"):
    if stamp.get(key) != expected.get(key):
      what = "route" if key == "route_fingerprint" else "topological map"
      raise DataDirError(stamp_path, f"was built from another {what} (built from "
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
  """Opens the datasets of a route built earlier by `build_datasets`; builds nothing.

  Raises:
    DataDirError: the data_dir does not exist, holds no (or an interrupted, or damaged) build
      of this route, or was built from another route or topological map; names the path.
  """
  route = route_lib.Route.open(route_dir)
  return _open(route, pathlib.Path(data_dir).absolute(), kinds,
               keyframes_lib.route_fingerprint(route))


def _open(route, data_dir: pathlib.Path, kinds, route_fp) -> RouteDatasets:
  if not data_dir.is_dir():
    raise DataDirError(data_dir, "TFDS data_dir does not exist (or is not a folder); build "
                       "it with build_datasets(route_dir, data_dir)")
  out, vdirs = {}, {}
  for kind in kinds:
    vdir = _version_dir(data_dir, kind, route)
    if kind == "places" and not (route.root / keyframes_lib.TOPOMAP_JSON).exists():
      raise DataDirError(route.root / keyframes_lib.TOPOMAP_JSON, "the route has no topological "
                         "map, so no places dataset; run build_datasets(...)")
    out[kind] = _check_build(vdir, _expected_stamp(kind, route, route_fp))
    vdirs[kind] = vdir
  topomap = None
  if "places" in kinds:
    topomap = keyframes_lib.TopologicalMap.load(route, fingerprint=route_fp)
  return RouteDatasets(vo=out.get("vo", {}), places=out.get("places", {}), topomap=topomap,
                       route=route, version_dirs=vdirs)


def build_datasets(route_dir, data_dir, *, kinds=("vo", "places"), keyframe_kwargs=None,
                   rebuild: bool = False, progress: bool = False,
                   shuffle_buffer_bytes: int = SHUFFLE_BUFFER_BYTES) -> RouteDatasets:
  """Builds (or reuses) the VO-pair and places datasets of a route; returns their sources.

  Args:
    route_dir: the route folder.
    data_dir: the TFDS data_dir (created if absent).
    kinds: which datasets: `"vo"`, `"places"`.
    keyframe_kwargs: arguments of `keyframes.select_keyframes`. The places dataset uses the
      route's `topomap.json`, selected anew when it is missing, stale, or was made with values
      other than those given here (None: any valid map of this route is kept).
    rebuild: build even when an intact build of the unchanged route exists.
    progress: show TFDS's progress bars.
    shuffle_buffer_bytes: TFDS writer memory (see the module docstring).

  Returns:
    `RouteDatasets`; e.g. `build_datasets(r, d).vo["map_run"][0]["target"]`.

  Raises:
    RouteError, ImageError, PoseFileError: a bad route (naming the file and frame).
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
  for kind in kinds:
    vdir = _version_dir(data_dir, kind, route)
    expected = _expected_stamp(kind, route, route_fp)
    if not rebuild:
      try:
        _check_build(vdir, expected)
        continue  # an intact build of this very route: reuse it
      except DataDirError:
        pass
    if vdir.exists():
      shutil.rmtree(vdir)  # stale, damaged or forced: TFDS would otherwise reuse it as is
    cfg = RouteConfig(name=config_name(route), route_dir=os.fspath(route.root))
    builder = BUILDERS[kind](data_dir=os.fspath(data_dir), config=cfg,
                             file_format="array_record")
    tfds.display_progress_bar(progress)
    try:
      with _bounded_writer(shuffle_buffer_bytes):
        builder.download_and_prepare(download_config=tfds.download.DownloadConfig(
            try_download_gcs=False, compute_stats=tfds.download.ComputeStatsMode.SKIP))
    except OSError as e:  # not writable, disk full: TFDS leaves only an `incomplete.*` dir
      raise DataDirError(data_dir, f"cannot write the {BUILDERS[kind].name} build: "
                         f"{e.strerror or e}") from None
    stamp = dict(expected, files=_file_sizes(vdir))
    # Written last: its presence means the build is complete.
    atomic.write_text(vdir / STAMP, json.dumps(stamp, indent=2) + "\n")
  return _open(route, data_dir, kinds, route_fp)
