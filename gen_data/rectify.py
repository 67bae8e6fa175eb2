"""Weak rectification (Bian et al. 2020): remove the rotation between a source frame and its target.

"Unsupervised Depth Learning in Challenging Indoor Video: Weak Rectification to Rescue": hand-held
indoor video rotates a lot relative to how far it moves, and the rotation (which carries no depth
information) dominates the photometric loss. Each non-middle frame i of a snippet is warped by
the homography of the rotation taking it to the middle (target) frame m's orientation, so that
afterwards the pair differs by a translation only.

Convention: pixel (0, 0) is the centre of the top-left pixel; x right, y down, z forward
(INTERFACES.md). R_mi is the rotation part of the rigid motion from camera i to camera m,
X_m = R_mi X_i + t_mi. H = K R_mi K^-1 maps a pixel of frame i to where a camera at i's position
with m's orientation sees the same ray; the warped image is I'(H p) = I(p). From TUM poses
(camera to world, R_wc), R_mi = R_wm^T R_wi. A `_rot.txt` file holds R_mi per frame of a strip.

No TensorFlow here (gen_data forks workers). OpenCV's parallel functions (SIFT, warps) run only
in worker processes or before any fork (see pipeline.py).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Dict, Hashable, Optional, Sequence, Tuple

import cv2
import numpy as np

from vid2depth_indoor.evaluation.egomotion import quaternion_to_matrix

# Border fill of the warp: the nearest edge pixel. A black border would be an image edge that
# exists in no view, and the photometric loss would try to explain it with depth; replicated
# pixels are close to the true colours for the few pixels (about f * angle) that a rotation of a
# degree or two leaves uncovered.
BORDER_MODE = cv2.BORDER_REPLICATE

# Estimation settings (estimate_rotation).
RATIO_TEST = 0.8  # Lowe's ratio: best match distance < RATIO_TEST * second best.
MAX_FEATURES = 2000  # SIFT keypoints per image.
ESSENTIAL_THRESHOLD_PX = 1.0  # RANSAC epipolar distance (pixels) of findEssentialMat.
ROTATION_THRESHOLD_PX = 1.5  # reprojection error (pixels) of the pure-rotation model.
MIN_INLIERS = 30  # fewer inliers than this: identity (counted as a fall-back).
PURE_ROTATION_SHARE = 0.9  # pure rotation explains >= this share of E's inliers: use it.
_ROTATION_RANSAC_ITERATIONS = 256
_FAR_POINTS = 1e6  # recoverPose's distanceThresh, in baselines: no point counts as too far.


def rotation_homography(intrinsics: np.ndarray, rotation: np.ndarray) -> np.ndarray:
  """The homography H = K R K^-1 of a pure camera rotation R.

  Args:
    intrinsics: K, float [3, 3], pixels.
    rotation: R_mi, float [3, 3] (X_m = R_mi X_i + t).

  Returns:
    float64 [3, 3]: homogeneous pixels of frame i to those of a camera at i's position with m's
    orientation.
  """
  k = np.asarray(intrinsics, dtype=np.float64)
  r = np.asarray(rotation, dtype=np.float64)
  if k.shape != (3, 3) or r.shape != (3, 3):
    raise ValueError(f'rotation_homography: K and R must be [3, 3], got {k.shape}, {r.shape}')
  return k @ r @ np.linalg.inv(k)


def residual_parallax(points_i: np.ndarray, points_m: np.ndarray, intrinsics: np.ndarray,
                      rotation: np.ndarray) -> np.ndarray:
  """Per match, the image motion that the rotation R_mi leaves unexplained, in pixels.

  |p_m - H p_i| with H = K R_mi K^-1 (rotation_homography): after weak rectification a pair
  differs by this much, the parallax of the translation, which is what carries the depth (for a
  point at depth Z and a sideways translation t, f t / Z).

  Args:
    points_i: float [M, 2], pixels (x, y) in frame i.
    points_m: float [M, 2], the same points in frame m.
    intrinsics: K, float [3, 3].
    rotation: R_mi, float [3, 3].

  Returns:
    float64 [M].
  """
  a = np.asarray(points_i, dtype=np.float64).reshape(-1, 2)
  b = np.asarray(points_m, dtype=np.float64).reshape(-1, 2)
  if a.shape != b.shape:
    raise ValueError(f'residual_parallax: {a.shape[0]} points in frame i, {b.shape[0]} in m')
  h = np.c_[a, np.ones(len(a))] @ rotation_homography(intrinsics, rotation).T
  return np.linalg.norm(b - h[:, :2] / h[:, 2:], axis=1)


def rectify_image(image: np.ndarray, intrinsics: np.ndarray, rotation: np.ndarray) -> np.ndarray:
  """Warps a frame by K R K^-1 (bilinear; borders replicate the nearest edge pixel).

  Args:
    image: uint8 [H, W, 3] (or [H, W]) at the resolution K describes.
    intrinsics: K, float [3, 3].
    rotation: R_mi, float [3, 3].

  Returns:
    uint8, the shape of image: the frame as seen with the target's orientation. The identity
    returns the input unchanged.
  """
  if np.array_equal(np.asarray(rotation, dtype=np.float64), np.eye(3)):
    return image
  h, w = image.shape[:2]
  return cv2.warpPerspective(image, rotation_homography(intrinsics, rotation), (w, h),
                             flags=cv2.INTER_LINEAR, borderMode=BORDER_MODE)


def rotation_from_poses(pose_target: Sequence[float], pose_source: Sequence[float]) -> np.ndarray:
  """R_mi = R_wm^T R_wi from two TUM poses (tx, ty, tz, qx, qy, qz, qw), camera to world.

  Args:
    pose_target: the target (middle) frame m's pose.
    pose_source: frame i's pose.

  Returns:
    float64 [3, 3].
  """
  r_wm = quaternion_to_matrix(np.asarray(pose_target, dtype=np.float64)[3:7])
  r_wi = quaternion_to_matrix(np.asarray(pose_source, dtype=np.float64)[3:7])
  return r_wm.T @ r_wi


def rotation_angle(rotation: np.ndarray) -> float:
  """Angle of a rotation matrix in radians, arccos((trace - 1) / 2) clipped to [0, pi]."""
  cos = (np.trace(np.asarray(rotation, dtype=np.float64)) - 1.0) / 2.0
  return float(math.acos(min(1.0, max(-1.0, cos))))


def grey(image: np.ndarray) -> np.ndarray:
  """uint8 [H, W, 3] RGB -> uint8 [H, W] luma (BT.601 weights, as cv2.COLOR_RGB2GRAY)."""
  if image.ndim == 2:
    return image
  luma = image.astype(np.float32) @ np.array([0.299, 0.587, 0.114], dtype=np.float32)
  return np.clip(np.rint(luma), 0, 255).astype(np.uint8)


@dataclasses.dataclass(frozen=True)
class Features:
  """SIFT keypoints of one grey image.

  Attributes:
    points: float32 [N, 2], pixel coordinates (x, y).
    descriptors: float32 [N, 128], or None when N == 0.
  """
  points: np.ndarray
  descriptors: Optional[np.ndarray]


def detect_features(image: np.ndarray, max_features: int = MAX_FEATURES) -> Features:
  """SIFT keypoints and descriptors of a uint8 image ([H, W] grey or [H, W, 3] RGB)."""
  keypoints, descriptors = cv2.SIFT_create(nfeatures=max_features).detectAndCompute(
      grey(image), None)
  points = np.array([k.pt for k in keypoints], dtype=np.float32).reshape(-1, 2)
  return Features(points, descriptors if len(keypoints) else None)


def match_features(a: Features, b: Features,
                   ratio: float = RATIO_TEST) -> Tuple[np.ndarray, np.ndarray]:
  """Ratio-test nearest-neighbour matches: (points in a, points in b), float32 [M, 2] each."""
  empty = np.zeros((0, 2), np.float32)
  if a.descriptors is None or b.descriptors is None or len(b.points) < 2:
    return empty, empty
  pairs = cv2.BFMatcher(cv2.NORM_L2).knnMatch(a.descriptors, b.descriptors, k=2)
  good = [p[0] for p in pairs if len(p) == 2 and p[0].distance < ratio * p[1].distance]
  if not good:
    return empty, empty
  return (a.points[[m.queryIdx for m in good]], b.points[[m.trainIdx for m in good]])


def _bearings(points: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
  """Unit rays float64 [N, 3] of pixels [N, 2] (K^-1 [x, y, 1], normalised)."""
  homogeneous = np.concatenate([points.astype(np.float64), np.ones((len(points), 1))], axis=1)
  rays = homogeneous @ np.linalg.inv(intrinsics).T
  return rays / np.linalg.norm(rays, axis=1, keepdims=True)


def fit_rotation(rays_a: np.ndarray, rays_b: np.ndarray) -> np.ndarray:
  """Least-squares R with rays_b ~ R rays_a (Kabsch): [..., N, 3] each -> [..., 3, 3]."""
  h = np.einsum('...ni,...nj->...ij', rays_a, rays_b)  # sum of a b^T
  u, _, vt = np.linalg.svd(h)
  d = np.sign(np.linalg.det(np.swapaxes(vt, -1, -2) @ np.swapaxes(u, -1, -2)))
  fix = np.broadcast_to(np.eye(3), h.shape).copy()
  fix[..., 2, 2] = d
  return np.swapaxes(vt, -1, -2) @ fix @ np.swapaxes(u, -1, -2)


def _pure_rotation_ransac(rays_a: np.ndarray, rays_b: np.ndarray,
                          max_angle: float) -> Tuple[np.ndarray, np.ndarray]:
  """2-point RANSAC of rays_b = R rays_a, refined on the inliers: (R, inlier mask [N])."""
  n = len(rays_a)
  rng = np.random.default_rng(0)
  pick = rng.integers(0, n, size=(_ROTATION_RANSAC_ITERATIONS, 2))
  pick = pick[pick[:, 0] != pick[:, 1]]
  models = fit_rotation(rays_a[pick], rays_b[pick])  # [K, 3, 3]
  cos = np.einsum('kij,nj,ni->kn', models, rays_a, rays_b)
  counts = (cos > math.cos(max_angle)).sum(axis=1)
  best = models[int(np.argmax(counts))]
  for _ in range(2):  # refine on the inliers, re-select
    inliers = (rays_b * (rays_a @ best.T)).sum(axis=1) > math.cos(max_angle)
    if inliers.sum() < 3:
      break
    best = fit_rotation(rays_a[inliers], rays_b[inliers])
  inliers = (rays_b * (rays_a @ best.T)).sum(axis=1) > math.cos(max_angle)
  return best, inliers


@dataclasses.dataclass(frozen=True)
class RotationEstimate:
  """R_mi estimated from a pair of images.

  Attributes:
    rotation: float64 [3, 3], R_mi (identity when method is 'fallback').
    method: 'essential' (cv2.findEssentialMat + recoverPose), 'rotation' (the pure-rotation
      model: the views show too little parallax for an essential matrix) or 'fallback' (too few
      inliers: identity).
    matches: ratio-test matches.
    inliers: inliers of the chosen model (of the better model for a fall-back).
    translation: 'essential' only: the unit direction of t_mi (recoverPose's), float64 [3];
      None otherwise (a pure rotation or a fall-back determines none).
    length: 'essential' only: |t_mi| in units of frame m's mean inverse depth, the scale of
      LossConfig.disp_normalization='mean' (a map divided by its mean disparity has depths
      whose harmonic mean is 1): the mean over the inliers of |t_mi| / Z_m, Z_m the depth in
      frame m of the inlier triangulated with a unit baseline (points behind m count 0). The
      mean runs over the matched features, not every pixel; None where translation is None.
  """
  rotation: np.ndarray
  method: str
  matches: int
  inliers: int
  translation: Optional[np.ndarray] = None
  length: Optional[float] = None


def normalised_length(rotation: np.ndarray, translation: np.ndarray,
                      points_i: np.ndarray) -> float:
  """|t_mi| in units of frame m's mean inverse depth, from points triangulated in frame i.

  Args:
    rotation: R_mi, float [3, 3].
    translation: t_mi, float [3], the unit baseline of the triangulation.
    points_i: float [N, 3], the points in frame i (X_m = R_mi X_i + t_mi), N >= 1.

  Returns:
    mean over the points of max(|t_mi| / Z_m, 0).
  """
  points_m = np.asarray(points_i, np.float64) @ np.asarray(rotation, np.float64).T + translation
  with np.errstate(divide='ignore', invalid='ignore'):
    inverse = np.linalg.norm(translation) / points_m[:, 2]
  return float(np.mean(np.where(np.isfinite(inverse), np.maximum(inverse, 0.0), 0.0)))


def estimate_rotation(source: Features, target: Features,
                      intrinsics: np.ndarray) -> RotationEstimate:
  """R_mi (X_m = R_mi X_i + t) of source frame i and target frame m from their features.

  Matches SIFT features (ratio test), fits an essential matrix with RANSAC
  (cv2.findEssentialMat, ESSENTIAL_THRESHOLD_PX) and decomposes it with cv2.recoverPose (the
  cheirality test over every inlier, however far). A pair
  with almost no parallax (a pure rotation or a distant scene) leaves the essential matrix's
  translation undetermined and its decomposition unreliable; a pure-rotation model (2-point
  RANSAC over the rays, Kabsch) is therefore fitted too, and chosen when it explains at least
  PURE_ROTATION_SHARE of the essential matrix's inliers (model selection as in ORB-SLAM's
  initialisation). Fewer than MIN_INLIERS inliers: identity, method 'fallback'.

  Args:
    source: features of frame i (detect_features on the source-resolution image).
    target: features of frame m.
    intrinsics: K at that resolution, float [3, 3].

  Returns:
    The RotationEstimate. OpenCV's RANSAC is seeded per call, so the result depends on the
    images only.
  """
  k = np.asarray(intrinsics, dtype=np.float64)
  pts_i, pts_m = match_features(source, target)
  matches = len(pts_i)
  if matches < max(MIN_INLIERS, 5):
    return RotationEstimate(np.eye(3), 'fallback', matches, 0)
  cv2.setRNGSeed(0)
  e_inliers, e_good, r_e, t_e = 0, 0, np.eye(3), None
  e_mask = e_points = None
  try:
    essential, mask = cv2.findEssentialMat(pts_i, pts_m, k, method=cv2.RANSAC, prob=0.999,
                                           threshold=ESSENTIAL_THRESHOLD_PX)
    if essential is not None and essential.shape[0] >= 3:
      essential = essential[:3]  # the 5-point solver may return several stacked solutions
      e_inliers = int(mask.sum())
      # recoverPose's default distance threshold (50 baselines) counts a point farther away
      # as failing the cheirality test; frames a fraction of a second apart move a centimetre
      # or two in front of a scene metres deep, so nearly all points lie beyond it.
      e_good, r_e, t_e, e_mask, e_points = cv2.recoverPose(essential, pts_i, pts_m, k,
                                                           distanceThresh=_FAR_POINTS,
                                                           mask=mask.copy())
      e_good = int(e_good)
  except cv2.error:
    # The 5-point solver's polynomial degenerates on (near) parallax-free matches (OpenCV
    # asserts in solvePoly): no essential matrix; the pure-rotation model below still applies.
    e_inliers, e_good, r_e, t_e = 0, 0, np.eye(3), None
    e_mask = e_points = None
  focal = 0.5 * (k[0, 0] + k[1, 1])
  r_rot, rot_mask = _pure_rotation_ransac(_bearings(pts_i, k), _bearings(pts_m, k),
                                          ROTATION_THRESHOLD_PX / focal)
  rot_inliers = int(rot_mask.sum())
  if rot_inliers >= MIN_INLIERS and rot_inliers >= PURE_ROTATION_SHARE * e_inliers:
    return RotationEstimate(r_rot, 'rotation', matches, rot_inliers)
  if e_good >= MIN_INLIERS:
    t_e = np.asarray(t_e, dtype=np.float64).ravel()
    t_e = t_e / np.linalg.norm(t_e)
    r_e = np.asarray(r_e, dtype=np.float64)
    # recoverPose's points: homogeneous [4, N] in frame i, those passing cheirality in its mask.
    good = np.asarray(e_mask).ravel() > 0
    homogeneous = np.asarray(e_points, dtype=np.float64)[:, good]
    with np.errstate(divide='ignore', invalid='ignore'):  # w = 0: a point at infinity, 0
      points_i = (homogeneous[:3] / homogeneous[3:]).T
    return RotationEstimate(r_e, 'essential', matches, e_good, t_e,
                            normalised_length(r_e, t_e, points_i))
  return RotationEstimate(np.eye(3), 'fallback', matches, max(e_good, rot_inliers))


class PairEstimator:
  """estimate_rotation over frames of one sequence, detecting each frame's features once.

  Frames are keyed by any hashable (gen_data: the frame index); images are the source-resolution
  frames (undistorted where the sequence is) that K describes.
  """

  def __init__(self, intrinsics: np.ndarray):
    self.intrinsics = np.asarray(intrinsics, dtype=np.float64)
    self._features: Dict[Hashable, Features] = {}
    self._pairs: Dict[Tuple[Hashable, Hashable], RotationEstimate] = {}

  def features(self, key: Hashable, image: np.ndarray) -> Features:
    if key not in self._features:
      self._features[key] = detect_features(image)
    return self._features[key]

  def forget(self, key: Hashable) -> None:
    """Drops a frame's features and pair estimates (a frame no snippet needs any more)."""
    self._features.pop(key, None)
    self._pairs = {p: e for p, e in self._pairs.items() if key not in p}

  def estimate(self, source_key: Hashable, source: np.ndarray, target_key: Hashable,
               target: np.ndarray) -> RotationEstimate:
    """R_mi of source frame i and target frame m (cached per pair)."""
    pair = (source_key, target_key)
    if pair not in self._pairs:
      self._pairs[pair] = estimate_rotation(self.features(source_key, source),
                                            self.features(target_key, target), self.intrinsics)
    return self._pairs[pair]
