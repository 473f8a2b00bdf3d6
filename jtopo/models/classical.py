"""Classical (non-learned) localisation baselines: the "traditional vision-based localization"
the paper's abstract compares against (Section 4), with OpenCV and numpy only.

Odometry, returning SE(2) increments `[N-1, 3]` = `(dx_m, dy_m, dyaw_rad)` of frame t in frame
t-1's SE(2) frame (what `jtopo.geometry.increments` gives for the ground truth):
  * `orb_mono_vo`: ORB matches + essential matrix (RANSAC) + `recoverPose`. Monocular VO has no
    scale, so each step's length is taken from the ground truth: an OPTIMISTIC baseline (it is
    told how far it moved), labelled as such in every table.
  * `orb_rgbd_vo`: ORB matches, the previous frame's keypoints back-projected with its depth,
    PnP + RANSAC against the current frame's keypoints: metric, no ground truth.

Geometric verification of places: `orb_rgbd_relative_poses`, the same PnP between a query frame
and a candidate key-frame with depth, gives the query's pose relative to the key-frame.

Place recognition, returning the index of the predicted map frame for every query frame `[Nq]`:
  * `hog_nearest_neighbour`: HOG descriptors (Dalal & Triggs; computed here with numpy, OpenCV 5
    has no HOGDescriptor) and the nearest map frame by Euclidean distance.
  * `seqslam`: SeqSLAM (Milford & Wyeth 2012): patch-normalised thumbnails, a difference matrix
    with local contrast enhancement, and the best constant-velocity sequence ending at each
    query frame.

Frames are numpy `uint8` `[H, W, 3]` (RGB) or `[H, W]` (grey); depth is float32 `[H, W]` in
metres (0 = invalid); intrinsics are `(fx, fy, cx, cy)` of the frames as given. Camera frames are
OpenCV's (x right, y down, z forward); `axes` says how they project to SE(2) (default "kitti":
`(t_z, t_x, atan2(R02, R22))`, see `jtopo.geometry.se3_to_se2`).
"""

from __future__ import annotations

from typing import Sequence

import cv2
import numpy as np

from jtopo import geometry

# --- odometry --------------------------------------------------------------------------------


def _gray(img: np.ndarray) -> np.ndarray:
  img = np.asarray(img)
  if img.ndim == 3 and img.shape[2] == 3:
    return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
  if img.ndim == 3 and img.shape[2] == 1:
    return img[..., 0]
  if img.ndim != 2:
    raise ValueError(f"expected a frame [H, W], [H, W, 1] or [H, W, 3], got {img.shape}")
  return img


def _as_uint8(img: np.ndarray) -> np.ndarray:
  img = np.asarray(img)
  if img.dtype == np.uint8:
    return img
  if np.issubdtype(img.dtype, np.floating) and img.max(initial=0) <= 1.0:
    img = img * 255.0
  return np.clip(img, 0, 255).astype(np.uint8)


def _camera_matrix(intrinsics: Sequence[float]) -> np.ndarray:
  fx, fy, cx, cy = (float(v) for v in intrinsics)
  return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], np.float64)


class _OrbMatcher:
  """ORB keypoints with Lowe's ratio test on Hamming distances.

  `contrast_clip`: where not None, each frame's grey levels are first equalised by CLAHE
  (contrast-limited adaptive histogram equalisation, 4x4 tiles, this clip limit), so a dark or
  foggy frame yields keypoints and descriptors comparable with a clean one's.
  """

  def __init__(self, n_features: int, ratio: float, contrast_clip: float | None = None):
    self.n_features = n_features
    self._orbs = {}
    self.matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
    self.ratio = ratio
    self._clahe = (None if contrast_clip is None else
                   cv2.createCLAHE(clipLimit=float(contrast_clip), tileGridSize=(4, 4)))

  def _orb(self, shape):
    # ORB's default 31-pixel patch and border leave almost no detection area in small frames
    # (0 keypoints in a 128x96 ViZDoom frame): below 240 pixels use a 15-pixel patch and
    # 3 pyramid levels.
    small = min(shape[:2]) < 240
    if small not in self._orbs:
      kw = dict(edgeThreshold=15, patchSize=15, nlevels=3, fastThreshold=7) if small else {}
      self._orbs[small] = cv2.ORB_create(nfeatures=self.n_features, **kw)
    return self._orbs[small]

  def detect(self, img):
    gray = _gray(_as_uint8(img))
    if self._clahe is not None:
      gray = self._clahe.apply(np.ascontiguousarray(gray))
    kps, desc = self._orb(gray.shape).detectAndCompute(gray, None)
    pts = np.array([k.pt for k in kps], np.float64).reshape(-1, 2)
    return pts, desc

  def match(self, a, b) -> tuple[np.ndarray, np.ndarray]:
    (pa, da), (pb, db) = a, b
    if da is None or db is None or len(da) < 2 or len(db) < 2:
      return np.zeros((0, 2)), np.zeros((0, 2))
    ia, ib = [], []
    for pair in self.matcher.knnMatch(da, db, k=2):
      if len(pair) == 2 and pair[0].distance < self.ratio * pair[1].distance:
        ia.append(pair[0].queryIdx)
        ib.append(pair[0].trainIdx)
    return pa[ia], pb[ib]


def _increment(R_cur_prev: np.ndarray, t_cur_prev: np.ndarray, axes) -> np.ndarray:
  """SE(2) pose of the current camera in the previous one's frame, from X_cur = R X_prev + t.

  `axes`: as `geometry.se3_to_se2`, or `"flu"` (x forward, y left, yaw counter-clockwise:
  KITTI's projection mirrored; a route's `camera_se2`).
  """
  T = np.eye(4)
  T[:3, :3] = R_cur_prev.T
  T[:3, 3] = -R_cur_prev.T @ np.asarray(t_cur_prev, np.float64).reshape(3)
  if axes == "flu":
    return geometry.se3_to_se2(T, "kitti") * np.array([1.0, -1.0, -1.0])
  return geometry.se3_to_se2(T, axes)


def _track(frames: list, orb: _OrbMatcher, estimate, axes, return_info: bool):
  """The frame-to-frame loop both ORB VOs share.

  `estimate(t, pa, pb)` turns the matched points of frames t-1 and t into
  `(R_cur_prev, t_cur_prev, inliers)`, or None when the step fails; a failed step repeats
  the previous increment (constant velocity) and is flagged in `info["failed"]`.
  """
  out = np.zeros((len(frames) - 1, 3))
  inliers = np.zeros(len(frames) - 1, np.int64)
  failed = np.zeros(len(frames) - 1, bool)
  prev = orb.detect(frames[0])
  for t in range(1, len(frames)):
    cur = orb.detect(frames[t])
    pa, pb = orb.match(prev, cur)
    est = estimate(t, pa, pb)
    if est is None:
      failed[t - 1] = True
      out[t - 1] = out[t - 2] if t >= 2 else 0.0
    else:
      R, tvec, inliers[t - 1] = est
      out[t - 1] = _increment(R, tvec, axes)
    prev = cur
  return (out, {"inliers": inliers, "failed": failed}) if return_info else out


def orb_mono_vo(frames: Sequence[np.ndarray], intrinsics: Sequence[float],
                step_lengths_m: Sequence[float], *, n_features: int = 3000, ratio: float = 0.8,
                ransac_px: float = 1.0, axes="kitti", return_info: bool = False):
  """Monocular ORB + essential-matrix VO with the step lengths taken from ground truth.

  OPTIMISTIC: monocular VO cannot observe scale; here each step's translation is rescaled to the
  ground-truth length `step_lengths_m[t]` (e.g. `norm(increments(gt)[:, :2])`), so only the
  direction of motion and the rotation are estimated.

  Args:
    frames: N frames `[H, W]` / `[H, W, 3]`, uint8 (or float in [0, 1]).
    intrinsics: `(fx, fy, cx, cy)` in pixels.
    step_lengths_m: `[N-1]` ground-truth distances between consecutive frames.
    return_info: also return `{"inliers": [N-1], "failed": [N-1] bool}`.

  Returns:
    `[N-1, 3]` SE(2) increments. A step with fewer than 8 inlier matches (no texture, no motion)
    repeats the previous increment (constant velocity), flagged in `info["failed"]`.
  """
  frames = list(frames)
  steps = np.asarray(step_lengths_m, np.float64).reshape(-1)
  if len(steps) != len(frames) - 1:
    raise ValueError(f"need {len(frames) - 1} step lengths for {len(frames)} frames, got "
                     f"{len(steps)}")
  K = _camera_matrix(intrinsics)

  def estimate(t, pa, pb):
    if len(pa) < 8:
      return None
    # USAC_ACCURATE (graph-cut RANSAC with local optimisation): plain RANSAC picks a
    # sideways-motion solution on some KITTI steps; this one does not (measured on seq. 06).
    E, mask = cv2.findEssentialMat(pa, pb, K, method=cv2.USAC_ACCURATE, prob=0.999,
                                   threshold=ransac_px)
    if E is None or E.shape[0] < 3:
      return None
    E = E[:3]  # several solutions come stacked; recoverPose's chirality check picks one
    n, R, tvec, mask = cv2.recoverPose(E, pa, pb, K, mask=mask)
    if n < 8:
      return None
    return R, tvec.reshape(3) / max(np.linalg.norm(tvec), 1e-12) * steps[t - 1], int(n)

  return _track(frames, _OrbMatcher(n_features, ratio), estimate, axes, return_info)


def _pnp_pose(pa, pb, depth, intrinsics, *, min_depth_m: float, max_depth_m: float,
              ransac_px: float, max_step_m: float, min_inliers: int = 6):
  """`(R, t, inliers)` with `X_b = R X_a + t`, from keypoints `pa` of a frame with `depth` and
  their matches `pb` in another frame (PnP + RANSAC, refined on the inliers), or None.

  None where fewer than `min_inliers` keypoints with a valid depth agree, or where the solution
  moves farther than `max_step_m` (a degenerate PnP of a few, nearly collinear inliers).
  """
  need = max(6, min_inliers)
  if len(pa) < need:
    return None
  K = _camera_matrix(intrinsics)
  fx, fy, cx, cy = (float(v) for v in intrinsics)
  d = np.asarray(depth, np.float64)
  u = np.clip(np.round(pa[:, 0]).astype(int), 0, d.shape[1] - 1)
  v = np.clip(np.round(pa[:, 1]).astype(int), 0, d.shape[0] - 1)
  z = d[v, u]
  keep = (z > min_depth_m) & (z < max_depth_m)
  X = np.stack([(pa[keep, 0] - cx) * z[keep] / fx, (pa[keep, 1] - cy) * z[keep] / fy,
                z[keep]], -1)
  pb_k = pb[keep]
  if len(X) < need:
    return None
  found, rvec, tvec, idx = cv2.solvePnPRansac(
      X, pb_k, K, None, iterationsCount=200, reprojectionError=ransac_px,
      confidence=0.999, flags=cv2.SOLVEPNP_EPNP)
  if not found or idx is None or len(idx) < need:
    return None
  idx = idx.reshape(-1)
  # Refine on the inliers (Levenberg-Marquardt from the RANSAC pose).
  rvec, tvec = cv2.solvePnPRefineLM(X[idx], pb_k[idx], K, None, rvec, tvec)
  R, _ = cv2.Rodrigues(rvec)
  # A degenerate PnP solution (few, nearly collinear inliers) can jump by kilometres.
  if not (np.all(np.isfinite(tvec)) and np.linalg.norm(tvec) <= max_step_m):
    return None
  return R, tvec, len(idx)


def orb_rgbd_vo(frames: Sequence[np.ndarray], depths: Sequence[np.ndarray],
                intrinsics: Sequence[float], *, n_features: int = 3000, ratio: float = 0.8,
                min_depth_m: float = 0.1, max_depth_m: float = 40.0, ransac_px: float = 2.0,
                max_step_m: float = 3.0, axes="kitti", return_info: bool = False):
  """RGB-D ORB VO: back-project the previous frame's keypoints, PnP + RANSAC on the current one.

  Metric (depth gives scale), no ground truth used.

  Args:
    frames: N frames `[H, W]` / `[H, W, 3]`.
    depths: N depth maps `[H, W]` float32 in metres, aligned with the frames; 0 is invalid.
    intrinsics: `(fx, fy, cx, cy)`.
    min_depth_m, max_depth_m: depths outside are not used (noisy or invalid).
    max_step_m: a PnP step longer than this is refused (a degenerate solution).
    return_info: also return `{"inliers": [N-1], "failed": [N-1] bool}`.

  Returns:
    `[N-1, 3]` SE(2) increments; a step with fewer than 6 PnP inliers repeats the previous one.
  """
  frames, depths = list(frames), list(depths)
  if len(frames) != len(depths):
    raise ValueError(f"got {len(frames)} frames but {len(depths)} depth maps")
  pnp = dict(min_depth_m=min_depth_m, max_depth_m=max_depth_m, ransac_px=ransac_px,
             max_step_m=max_step_m)

  def estimate(t, pa, pb):
    return _pnp_pose(pa, pb, depths[t - 1], intrinsics, **pnp)

  return _track(frames, _OrbMatcher(n_features, ratio), estimate, axes, return_info)


def orb_rgbd_relative_poses(query_frames: Sequence[np.ndarray],
                            key_frames: Sequence[np.ndarray], key_depths: Sequence[np.ndarray],
                            candidates, intrinsics: Sequence[float], *, track: int = 2,
                            n_features: int = 3000, ratio: float = 0.8,
                            min_depth_m: float = 0.1, max_depth_m: float = 40.0,
                            ransac_px: float = 2.0, max_distance_m: float = 4.0,
                            min_inliers: int = 20, contrast_clip: float | None = 2.0,
                            axes="kitti"):
  """Geometric verification of place candidates: each query frame's pose in a key-frame's.

  For every query frame i and candidate key-frame `candidates[i, j]` (-1: none), the key-frame's
  ORB keypoints are back-projected with its depth and PnP + RANSAC finds the query camera
  (as `orb_rgbd_vo` does between consecutive frames). A candidate with at least `min_inliers`
  inliers within `max_distance_m` of the key-frame is verified: the recogniser's place is
  right, and the pose says where the query stands and looks relative to it. Both frames are
  equalised by CLAHE first (`contrast_clip`; None: not), since a query run at dusk or in fog
  has a third of the mapping run's contrast and otherwise yields too few keypoints to verify.

  Tracking: the key-frames are in the order of the mapping run, so after a frame verified
  against key-frame k (the one with the most inliers), the next frame also tries k and the
  `track` key-frames after it (where the recogniser does not already propose them). A place
  that the recogniser misses for a stretch is then still verified as long as the images match.
  Causal: frame i uses nothing of the frames after it.

  Returns:
    `(candidates [N, M + track + 1], relative [N, M + track + 1, 3], inliers [...])`: the
    candidates tried (the given ones first, -1 where none), the SE(2) pose `(dx_m, dy_m,
    dyaw_rad)` of the query frame in each candidate key-frame's SE(2) frame, NaN where not
    verified, and the PnP inliers of the verified candidates (0 elsewhere).
  """
  given = np.asarray(candidates, np.int64)
  if given.ndim != 2 or given.shape[0] != len(query_frames):
    raise ValueError(f"candidates must be [{len(query_frames)}, M], got {given.shape}")
  if len(key_frames) != len(key_depths):
    raise ValueError(f"got {len(key_frames)} key-frames but {len(key_depths)} depth maps")
  n, m = given.shape
  extra = track + 1
  cand = np.concatenate([given, np.full((n, extra), -1, np.int64)], axis=1)
  orb = _OrbMatcher(n_features, ratio, contrast_clip)
  keys = {}
  rel = np.full(cand.shape + (3,), np.nan)
  inliers = np.zeros(cand.shape, np.int64)
  pnp = dict(min_depth_m=min_depth_m, max_depth_m=max_depth_m, ransac_px=ransac_px,
             max_step_m=max_distance_m, min_inliers=min_inliers)
  last = -1  # the key-frame the previous frame verified best against
  for i, frame in enumerate(query_frames):
    if last >= 0:
      follow = [k for k in range(last, min(last + extra, len(key_frames)))
                if k not in cand[i, :m]]
      cand[i, m:m + len(follow)] = follow
    last = -1
    if not np.any(cand[i] >= 0):
      continue
    query = orb.detect(frame)
    for j, k in enumerate(cand[i]):
      if k < 0:
        continue
      if k not in keys:
        keys[k] = orb.detect(key_frames[k])
      pa, pb = orb.match(keys[k], query)
      est = _pnp_pose(pa, pb, key_depths[k], intrinsics, **pnp)
      if est is not None:
        R, tvec, inliers[i, j] = est
        rel[i, j] = _increment(R, tvec, axes)
    if inliers[i].max() > 0:
      last = int(cand[i, np.argmax(inliers[i])])
  return cand, rel, inliers


def step_lengths(poses) -> np.ndarray:
  """`[N-1]` distances between consecutive poses (SE(2) `[N, 3]` or SE(3) `[N, 4, 4]`/`[N, 3, 4]`),
  the ground-truth scale `orb_mono_vo` needs."""
  p = np.asarray(poses, np.float64)
  xyz = p[:, :2] if p.ndim == 2 else p[:, :3, 3]
  return np.linalg.norm(np.diff(xyz, axis=0), axis=1)


# --- place recognition ------------------------------------------------------------------------


def hog_descriptor(img: np.ndarray, *, size: tuple[int, int] = (128, 64), cell: int = 8,
                   block: int = 2, bins: int = 9, clip: float = 0.2) -> np.ndarray:
  """The HOG descriptor of one frame (Dalal & Triggs 2005), computed with numpy.

  The frame is converted to grey and resized to `size = (width, height)`; gradients by central
  differences; unsigned orientations in `bins` bins over [0, 180) degrees with linear
  interpolation between neighbouring bins; magnitude-weighted histograms per `cell x cell`
  cell; `block x block` cell blocks at a one-cell stride, each L2-Hys normalised (L2, clip at
  `clip`, L2 again).

  Returns:
    float32 `[n_blocks_y * n_blocks_x * block * block * bins]`.
  """
  w, h = size
  if w % cell or h % cell:
    raise ValueError(f"HOG size {size} must be a multiple of the cell size {cell}")
  g = cv2.resize(_gray(_as_uint8(img)), (w, h), interpolation=cv2.INTER_AREA).astype(np.float32)
  gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=1)  # [-1, 0, 1]
  gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=1)
  mag = np.hypot(gx, gy)
  ang = np.mod(np.degrees(np.arctan2(gy, gx)), 180.0)
  pos = ang / (180.0 / bins) - 0.5  # bin centres at (k + 0.5) * 180 / bins
  lo = np.floor(pos).astype(np.int64)
  frac = pos - lo
  hist = np.zeros((h // cell, w // cell, bins), np.float32)
  cy, cx = np.divmod(np.arange(h * w), w)
  cy, cx = cy // cell, cx // cell
  for b_idx, weight in ((np.mod(lo, bins), 1.0 - frac), (np.mod(lo + 1, bins), frac)):
    np.add.at(hist, (cy, cx, b_idx.reshape(-1)), (mag * weight).reshape(-1))
  ny, nx = hist.shape[0] - block + 1, hist.shape[1] - block + 1
  blocks = np.stack([hist[i:i + ny, j:j + nx] for i in range(block) for j in range(block)], 2)
  blocks = blocks.reshape(ny, nx, -1)
  blocks /= np.sqrt(np.sum(blocks ** 2, -1, keepdims=True) + 1e-6)
  blocks = np.minimum(blocks, clip)
  blocks /= np.sqrt(np.sum(blocks ** 2, -1, keepdims=True) + 1e-6)
  return blocks.reshape(-1).astype(np.float32)


def _pairwise_sq_dist(a: np.ndarray, b: np.ndarray) -> np.ndarray:
  d = (a ** 2).sum(1)[:, None] + (b ** 2).sum(1)[None, :] - 2.0 * a @ b.T
  return np.maximum(d, 0.0)


def hog_distances(map_frames: Sequence[np.ndarray], query_frames: Sequence[np.ndarray],
                  **hog_kwargs) -> np.ndarray:
  """Euclidean HOG distances `[Nq, Nm]` of every query frame to every map frame (float64)."""
  m = np.stack([hog_descriptor(f, **hog_kwargs) for f in map_frames]).astype(np.float64)
  q = np.stack([hog_descriptor(f, **hog_kwargs) for f in query_frames]).astype(np.float64)
  return np.sqrt(_pairwise_sq_dist(q, m))


def hog_nearest_neighbour(map_frames: Sequence[np.ndarray], query_frames: Sequence[np.ndarray],
                          **hog_kwargs) -> np.ndarray:
  """Index of the nearest map frame (Euclidean HOG distance) for each query frame, `[Nq]`."""
  m = np.stack([hog_descriptor(f, **hog_kwargs) for f in map_frames])
  q = np.stack([hog_descriptor(f, **hog_kwargs) for f in query_frames])
  return np.argmin(_pairwise_sq_dist(q, m), axis=1)


def seqslam_thumbnail(img: np.ndarray, *, size: tuple[int, int] = (64, 32),
                      patch: int = 8) -> np.ndarray:
  """SeqSLAM's image representation: a grey thumbnail `size = (w, h)`, patch-normalised (each
  `patch x patch` patch shifted to zero mean and unit variance). Returns float32 `[h * w]`."""
  w, h = size
  g = cv2.resize(_gray(_as_uint8(img)), (w, h), interpolation=cv2.INTER_AREA).astype(np.float32)
  hp, wp = h // patch * patch, w // patch * patch
  p = g[:hp, :wp].reshape(hp // patch, patch, wp // patch, patch)
  p = (p - p.mean((1, 3), keepdims=True)) / (p.std((1, 3), keepdims=True) + 1e-3)
  return p.reshape(-1)


def seqslam_scores(map_frames: Sequence[np.ndarray], query_frames: Sequence[np.ndarray], *,
                   seq_len: int = 10, velocities: Sequence[float] | None = None,
                   enhance_window: int = 10, **thumb_kwargs) -> np.ndarray:
  """SeqSLAM's sequence scores `[Nq, Nm]` (float64, lower is better).

  1. Difference matrix `D[q, m]`: mean absolute difference of patch-normalised thumbnails.
  2. Local contrast enhancement: each entry standardised against the map entries within
     `enhance_window` of it in the same query row (so a query that resembles everything does
     not dominate).
  3. For query frame `i`, every straight line through the enhanced matrix ending at `(i, m)`
     with slope `v` map frames per query frame (`velocities`, default 0.5..2 in 16 steps, the
     speed ratio of the two runs) is scored by its mean over the last `seq_len` query frames
     (fewer at the start of the run); `scores[i, m]` is the best line's score over the slopes.
  """
  m = np.stack([seqslam_thumbnail(f, **thumb_kwargs) for f in map_frames])
  q = np.stack([seqslam_thumbnail(f, **thumb_kwargs) for f in query_frames])
  # [Nq, Nm], a few query rows at a time: the full [Nq, Nm, D] difference would not fit in memory.
  D = np.empty((len(q), len(m)), np.float32)
  for i in range(0, len(q), 16):
    D[i:i + 16] = np.abs(q[i:i + 16, None, :] - m[None, :, :]).mean(-1)
  nq, nm = D.shape
  E = np.empty_like(D)
  for j in range(nm):
    lo, hi = max(0, j - enhance_window), min(nm, j + enhance_window + 1)
    local = D[:, lo:hi]
    E[:, j] = (D[:, j] - local.mean(1)) / (local.std(1) + 1e-6)
  vel = np.linspace(0.5, 2.0, 16) if velocities is None else np.asarray(velocities, float)
  scores = np.empty((nq, nm), np.float64)
  ends = np.arange(nm)
  for i in range(nq):
    n = min(seq_len, i + 1)
    k = np.arange(n)  # steps back from query i
    best = np.full(nm, np.inf)
    for v in vel:
      cols = np.round(ends[:, None] - v * k[None, :]).astype(np.int64)  # [Nm, n]
      valid = cols >= 0
      score = np.where(valid, E[i - k[None, :], np.clip(cols, 0, nm - 1)], 0.0).sum(1)
      # Lines leaving the map at its start are scored by their covered part only.
      best = np.minimum(best, score / np.maximum(valid.sum(1), 1))
    scores[i] = best
  return scores


def seqslam(map_frames: Sequence[np.ndarray], query_frames: Sequence[np.ndarray], *,
            seq_len: int = 10, velocities: Sequence[float] | None = None,
            enhance_window: int = 10, **thumb_kwargs) -> np.ndarray:
  """SeqSLAM-style sequence matching: the predicted map index of every query frame, `[Nq]`:
  the end of the best-scoring line of `seqslam_scores` (see there for the method)."""
  return np.argmin(seqslam_scores(map_frames, query_frames, seq_len=seq_len,
                                  velocities=velocities, enhance_window=enhance_window,
                                  **thumb_kwargs), axis=1)


# --- place probabilities ----------------------------------------------------------------------


def place_probabilities(distances, top_k: int = 5) -> tuple[np.ndarray, np.ndarray]:
  """Turns per-frame distances to the K nodes into the `top_k` most probable nodes a frame.

  A softmax over all K nodes, `p_k = exp(-(d_k - d_min) / tau) / sum_j exp(-(d_j - d_min) /
  tau)`, with a per-frame temperature taken from the frame's own distances:
  `tau = (median_k d_k - d_min) / (2 ln K)`. A node at the median distance then weighs 1/K^2
  of the best node, so the half of the map that looks no better than the median carries
  together at most 1/(2K) of the best node's weight: the mass goes to the nodes that stand out
  from the bulk of the map. A frame whose best node stands out alone is confident (up to
  1 - O(1/K)), one whose best nodes look alike shares the mass among them, one where every
  node looks alike is not confident. (With `tau = (median - d_min) / ln K` the sub-median half
  alone would weigh at least half the best node, capping every probability at 2/3.) The rule
  is scale-free (HOG distances and SeqSLAM scores alike) and uses nothing but the distances. A
  frame whose distances are all equal gets 1/K for every node. The `top_k` probabilities of a
  frame sum to at most 1 (the rest of the mass is on the other nodes).

  Args:
    distances: `[N, K]` finite, lower is more similar.
    top_k: nodes kept a frame (at most K).

  Returns:
    `(nodes [N, top_k] int64, probabilities [N, top_k] float64)`, each row by decreasing
    probability.

  >>> nodes, p = place_probabilities(np.array([[0.0, 4.0, 4.0, 4.0, 9.0]]), top_k=2)
  >>> nodes.tolist(), p.round(3).tolist()
  ([[0, 1]], [[0.892, 0.036]])
  """
  d = np.asarray(distances, np.float64)
  if d.ndim != 2 or d.shape[1] < 1:
    raise ValueError(f"distances must be [N, K] with K >= 1, got {d.shape}")
  if not np.all(np.isfinite(d)):
    raise ValueError("distances must be finite")
  n, k = d.shape
  top_k = min(int(top_k), k)
  rel = d - d.min(1, keepdims=True)
  spread = np.median(rel, axis=1, keepdims=True)
  # One node (ln K = 0) or all nodes alike (spread 0): uniform, 1/K each.
  tau = np.where(spread > 0, spread, 1.0) / (2.0 * np.log(k)) if k > 1 else np.ones_like(spread)
  logits = np.where(spread > 0, -rel / tau, 0.0)
  w = np.exp(logits - logits.max(1, keepdims=True))
  p = w / w.sum(1, keepdims=True)
  order = np.argsort(-p, axis=1, kind="stable")[:, :top_k]
  return order.astype(np.int64), np.take_along_axis(p, order, axis=1)
