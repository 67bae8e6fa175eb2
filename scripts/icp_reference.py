"""An independent numpy/scipy reference for vid2depth's ICP op, plus test-scene helpers.

The reference follows the semantics of the `Icp` op (spec section 6; PCL 1.8's
IterativeClosestPoint with the defaults vid2depth ran) with different machinery:
scipy.spatial.cKDTree for the exact nearest neighbours, numpy's SVD for the rigid (Kabsch)
estimation, scipy's Rotation for the 'exact' Euler read-back, all in float64.

  p' = M(ego) p, M = Translation(t) Rx(rx) Ry(ry) Rz(rz);  F = I;
  repeat: match each finite point of F p' to its nearest finite point of q; fewer than 3 matches
  aborts; rigid increment T by SVD; F = T F; stop after 10 increments, when T is exactly the
  identity, or when the mean squared match distance changed by < 1e-12;
  residual = q[match] - F p' for the last search's matches (0 for unmatched points);
  transform = [F's translation, Euler angles of F's rotation] by the chosen decomposition.

Also here (numpy only) the scenes the tests and scripts/bench_icp.py align: synthetic indoor
depth maps, back-projection to organised clouds, and rendering a cloud into a moved camera.
Tests import this module with scripts/ on sys.path.
"""

import dataclasses
from typing import Dict, Optional, Tuple

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

MAX_ITERATIONS = 10
MSE_THRESHOLD_ABSOLUTE = 1e-12
MIN_CORRESPONDENCES = 3
DECOMPOSITIONS = ('original', 'exact')

# Stop reasons (the names of PCL's convergence states).
ITERATIONS = 'iterations'
TRANSFORM = 'transform'
ABSOLUTE_MSE = 'absolute_mse'
NO_CORRESPONDENCES = 'no_correspondences'


# ----------------------------------------------------------------------------------------------
# 6-vectors and 4x4 transforms.


def ego_to_matrix(ego: np.ndarray) -> np.ndarray:
  """4x4 M for ego = [tx, ty, tz, rx, ry, rz]: Translation(t) * Rx(rx) * Ry(ry) * Rz(rz).

  scipy's intrinsic 'XYZ' Euler sequence is that product (an independent construction of the
  op's AngleAxis chain).
  """
  ego = np.asarray(ego, dtype=np.float64)
  m = np.eye(4)
  m[:3, :3] = Rotation.from_euler('XYZ', ego[3:6]).as_matrix()
  m[:3, 3] = ego[:3]
  return m


def matrix_to_ego(f: np.ndarray, decomposition: str = 'original') -> np.ndarray:
  """[tx, ty, tz, rx, ry, rz] of a 4x4 transform.

  Args:
    f: float [4, 4].
    decomposition: 'original' (vid2depth's formulas after column normalisation; they invert
      Rz.Ry.Rx, so they are exact only near the identity) or 'exact' (the inverse of the
      Rx.Ry.Rz composition, via scipy).

  Returns:
    float64 [6].
  """
  if decomposition not in DECOMPOSITIONS:
    raise ValueError(f'decomposition={decomposition!r} must be one of {DECOMPOSITIONS}')
  f = np.asarray(f, dtype=np.float64)
  r = f[:3, :3] / np.linalg.norm(f[:3, :3], axis=0, keepdims=True)
  if decomposition == 'original':
    angles = [np.arctan2(r[2, 1], r[2, 2]),
              np.arctan2(-r[2, 0], np.hypot(r[2, 1], r[2, 2])),
              np.arctan2(r[1, 0], r[0, 0])]
  else:
    angles = Rotation.from_matrix(r).as_euler('XYZ')
  return np.concatenate([f[:3, 3], angles])


def transform_points(f: np.ndarray, points: np.ndarray) -> np.ndarray:
  """f applied to float [..., 3] points."""
  return points @ f[:3, :3].T + f[:3, 3]


def kabsch(source: np.ndarray, target: np.ndarray) -> np.ndarray:
  """The rigid 4x4 T minimising sum |T source_i - target_i|^2 (no scale, no reflection)."""
  cs = source.mean(axis=0)
  ct = target.mean(axis=0)
  h = (source - cs).T @ (target - ct)
  u, _, vt = np.linalg.svd(h)
  d = np.sign(np.linalg.det(u) * np.linalg.det(vt))
  r = vt.T @ np.diag([1.0, 1.0, d if d != 0 else 1.0]) @ u.T
  t = np.eye(4)
  t[:3, :3] = r
  t[:3, 3] = ct - r @ cs
  return t


# ----------------------------------------------------------------------------------------------
# ICP.


@dataclasses.dataclass
class AlignResult:
  """One item's ICP result.

  Attributes:
    transform: float64 [6].
    residual: float64 [N, 3].
    matrix: float64 [4, 4], the final F.
    iterations: increments applied.
    reason: why it stopped (ITERATIONS, TRANSFORM, ABSOLUTE_MSE, NO_CORRESPONDENCES).
    match: int64 [N], index into q of each source point's match, -1 for none.
  """
  transform: np.ndarray
  residual: np.ndarray
  matrix: np.ndarray
  iterations: int
  reason: str
  match: np.ndarray


def align(p: np.ndarray, ego: np.ndarray, q: np.ndarray, decomposition: str = 'original',
          max_iterations: int = MAX_ITERATIONS) -> AlignResult:
  """ICP of one item, as the op.

  Args:
    p: float [N, 3] source cloud (before ego).
    ego: float [6].
    q: float [M, 3] target cloud.
    decomposition: 'original' or 'exact'.
    max_iterations: PCL's maximum number of increments.

  Returns:
    AlignResult.
  """
  p = np.asarray(p, dtype=np.float64).reshape(-1, 3)
  q = np.asarray(q, dtype=np.float64).reshape(-1, 3)
  with np.errstate(invalid='ignore'):  # Non-finite points stay non-finite, and unmatched.
    source = transform_points(ego_to_matrix(ego), p)
  finite_source = np.flatnonzero(np.isfinite(source).all(axis=1))
  finite_target = np.flatnonzero(np.isfinite(q).all(axis=1))
  tree = cKDTree(q[finite_target]) if finite_target.size else None
  f = np.eye(4)
  previous_mse = np.finfo(np.float64).max
  match = np.full(len(p), -1, dtype=np.int64)
  iterations = 0
  while True:
    moved = transform_points(f, source[finite_source])
    match[:] = -1
    if tree is not None and finite_source.size:
      distance, nearest = tree.query(moved, k=1)
      match[finite_source] = finite_target[nearest]
    else:
      distance = np.zeros(0)
    if finite_source.size < MIN_CORRESPONDENCES or tree is None:
      reason = NO_CORRESPONDENCES
      break
    increment = kabsch(moved, q[match[finite_source]])
    f = increment @ f
    iterations += 1
    if iterations >= max_iterations:
      reason = ITERATIONS
      break
    cos_angle = 0.5 * (np.trace(increment[:3, :3]) - 1.0)
    if cos_angle >= 1.0 and np.sum(increment[:3, 3] ** 2) <= 0.0:
      reason = TRANSFORM
      break
    mse = float(np.mean(distance ** 2))
    if abs(mse - previous_mse) < MSE_THRESHOLD_ABSOLUTE:
      reason = ABSOLUTE_MSE
      break
    previous_mse = mse
  residual = np.zeros_like(source)
  matched = match >= 0
  residual[matched] = q[match[matched]] - transform_points(f, source[matched])
  return AlignResult(matrix_to_ego(f, decomposition), residual, f, iterations, reason, match)


def icp(p: np.ndarray, ego_motion: np.ndarray, q: np.ndarray,
        decomposition: str = 'original') -> Tuple[np.ndarray, np.ndarray]:
  """The op's batched interface in numpy.

  Args:
    p: float [B, N, 3] or [B, H, W, 3].
    ego_motion: float [B, 6].
    q: float [B, M, 3] or [B, H', W', 3].
    decomposition: 'original' or 'exact'.

  Returns:
    transform float64 [B, 6], residual float64 with the shape of p.
  """
  p = np.asarray(p)
  transforms, residuals = [], []
  for b in range(p.shape[0]):
    result = align(p[b].reshape(-1, 3), ego_motion[b], np.asarray(q[b]).reshape(-1, 3),
                   decomposition)
    transforms.append(result.transform)
    residuals.append(result.residual.reshape(p.shape[1:]))
  return np.stack(transforms), np.stack(residuals)


# ----------------------------------------------------------------------------------------------
# Scenes: synthetic indoor depth, back-projection, rendering into a moved camera.

# TUM freiburg3 intrinsics (640x480), the paper's camera.
FR3_INTRINSICS = (535.4, 539.2, 320.1, 247.6)


def intrinsics(height: int, width: int,
               source: Tuple[float, float, float, float] = FR3_INTRINSICS) -> np.ndarray:
  """3x3 K of the 640x480 camera `source` (fx, fy, cx, cy) scaled to width x height."""
  fx, fy, cx, cy = source
  sx, sy = width / 640.0, height / 480.0
  return np.array([[fx * sx, 0, cx * sx], [0, fy * sy, cy * sy], [0, 0, 1]], dtype=np.float64)


def synthetic_depth(height: int, width: int, roughness: float = 0.0,
                    seed: int = 0) -> np.ndarray:
  """A room-like depth map in metres: a slanted back wall, a floor, a box and smooth bumps.

  Args:
    height, width: size.
    roughness: standard deviation (m) of independent per-pixel noise added on top; > 0 makes a
      rough surface on which each point's true partner is its nearest neighbour under motions
      smaller than the point spacing.
    seed: noise seed.

  Returns:
    float64 [height, width], > 0.
  """
  rng = np.random.default_rng(seed)
  y, x = np.mgrid[0:height, 0:width].astype(np.float64)
  u = x / max(width - 1, 1)
  v = y / max(height - 1, 1)
  depth = 3.2 + 0.6 * u - 0.3 * v  # Slanted back wall.
  floor = 1.1 / np.maximum(v - 0.45, 1e-3)  # Floor plane seen from 1.1 m above.
  depth = np.where(v > 0.45, np.minimum(depth, floor), depth)
  box = (u > 0.15) & (u < 0.4) & (v > 0.35) & (v < 0.75)
  depth = np.where(box, np.minimum(depth, 2.0 + 0.2 * u), depth)
  for cu, cv, amplitude, radius in ((0.7, 0.3, -0.25, 0.12), (0.55, 0.6, 0.15, 0.08),
                                    (0.3, 0.15, 0.1, 0.1)):
    depth += amplitude * np.exp(-((u - cu) ** 2 + (v - cv) ** 2) / (2 * radius ** 2))
  if roughness > 0:
    depth += rng.normal(scale=roughness, size=depth.shape)
  return np.maximum(depth, 0.3)


def backproject(depth: np.ndarray, k: np.ndarray) -> np.ndarray:
  """Organised cloud X = depth * K^-1 [x, y, 1] (x right, y down, z forward).

  Args:
    depth: float [H, W] (metres).
    k: float [3, 3].

  Returns:
    float64 [H, W, 3].
  """
  height, width = depth.shape
  y, x = np.mgrid[0:height, 0:width].astype(np.float64)
  rays = np.stack([x, y, np.ones_like(x)], axis=-1) @ np.linalg.inv(k).T
  return rays * depth[..., None]


def render_depth(points: np.ndarray, k: np.ndarray, height: int, width: int) -> np.ndarray:
  """Depth map of a cloud seen by camera K (points in its frame): z-buffer, holes filled.

  Each point lands on its nearest pixel, the closest one wins; pixels nothing landed on take the
  depth of the nearest pixel that got one, so the result is a complete depth map of the same
  surface sampled on a different grid (what the next frame of a video sees).

  Args:
    points: float [N, 3] in the camera's frame.
    k: float [3, 3].
    height, width: image size.

  Returns:
    float64 [height, width].
  """
  from scipy import ndimage  # pylint: disable=import-outside-toplevel
  points = points[points[:, 2] > 1e-6]
  uvw = points @ k.T
  u = np.rint(uvw[:, 0] / uvw[:, 2]).astype(np.int64)
  v = np.rint(uvw[:, 1] / uvw[:, 2]).astype(np.int64)
  inside = (u >= 0) & (u < width) & (v >= 0) & (v < height)
  depth = np.full(height * width, np.inf)
  np.minimum.at(depth, v[inside] * width + u[inside], points[inside, 2])
  depth = depth.reshape(height, width)
  holes = ~np.isfinite(depth)
  if holes.all():
    raise ValueError('render_depth: no point lands inside the image')
  if holes.any():
    _, (iy, ix) = ndimage.distance_transform_edt(holes, return_indices=True)
    depth = depth[iy, ix]
  return depth


def frame_pair(depth_target: np.ndarray, k: np.ndarray,
               motion: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
  """Clouds of one scene from two cameras, as the 3D loss sees a (target, source) pair.

  Args:
    depth_target: float [H, W] depth of the target frame.
    k: float [3, 3].
    motion: float [6] true ego-motion target -> source: a target-frame point X appears at
      M(motion) X in the source camera's frame.

  Returns:
    (cloud_target, cloud_source): float64 [H, W, 3] each; the source cloud is the scene
    re-rendered in the moved camera, so its points are not the target's points moved.
  """
  height, width = depth_target.shape
  cloud_target = backproject(depth_target, k)
  moved = transform_points(ego_to_matrix(motion), cloud_target.reshape(-1, 3))
  depth_source = render_depth(moved, k, height, width)
  return cloud_target, backproject(depth_source, k)


def pose_error(transform: np.ndarray, motion: np.ndarray,
               points: Optional[np.ndarray] = None) -> Dict[str, float]:
  """How far an 'exact' 6-vector is from the true motion.

  Args:
    transform: float [6], the estimate.
    motion: float [6], the truth.
    points: optional float [..., 3]: the cloud the motion acts on.

  Returns:
    {'translation': m, 'rotation': rad} of the relative transform, plus, with points,
    'points': the RMS distance (m) between the points moved by the estimate and by the truth;
    that one does not mix up the near-equivalent moves (a sideways shift and a turn about the
    vertical axis look alike for a distant wall), which split the 6-DoF error arbitrarily.
  """
  estimate, truth = ego_to_matrix(transform), ego_to_matrix(motion)
  error = np.linalg.inv(truth) @ estimate
  angle = np.arccos(np.clip((np.trace(error[:3, :3]) - 1.0) / 2.0, -1.0, 1.0))
  result = {'translation': float(np.linalg.norm(error[:3, 3])), 'rotation': float(angle)}
  if points is not None:
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    points = points[np.isfinite(points).all(axis=1)]
    gap = transform_points(estimate, points) - transform_points(truth, points)
    result['points'] = float(np.sqrt(np.mean(np.sum(gap ** 2, axis=1))))
  return result


def downsample_nearest(depth: np.ndarray, factor: int) -> np.ndarray:
  """Every factor-th pixel of a depth map (nearest; depth is never interpolated)."""
  return depth[::factor, ::factor]


def fill_holes(depth: np.ndarray, valid: Optional[np.ndarray] = None) -> np.ndarray:
  """Replaces invalid depth (0 or non-finite) with the nearest valid pixel's depth."""
  from scipy import ndimage  # pylint: disable=import-outside-toplevel
  if valid is None:
    valid = np.isfinite(depth) & (depth > 0)
  if not valid.any():
    raise ValueError('fill_holes: the depth map has no valid pixel')
  _, (iy, ix) = ndimage.distance_transform_edt(~valid, return_indices=True)
  return depth[iy, ix]
