"""Ego-motion evaluation (numpy): poses, vid2depth's motion vectors, ATE and RPE.

Conventions:
  - TUM poses `tx ty tz qx qy qz qw` are camera to world (the quaternion scalar last):
    G maps camera coordinates into world coordinates, p_world = G . p_camera.
  - vid2depth's ego-motion (spec sections 4-5): egomotion[:, k] = [tx, ty, tz, rx, ry, rz] maps
    camera-(k+1) coordinates into camera-k coordinates, T_{k<-k+1} = [R t; 0 1] with
    R = Rx(rx) . Ry(ry) . Rz(rz) and p' = R . p + t. From ground truth, T_{k<-k+1} = G_k^-1 G_{k+1}.
  - A model trained on flipped frames predicts mirrored motion; `unflip_egomotion` (the data
    format's flip_egomotion, its own inverse) maps it back: (tx, ty, tz, rx, ry, rz) ->
    (-tx, ty, tz, rx, -ry, -rz).

Metrics:
  - `snippet_ate` is SfMLearner's snippet protocol (kitti_eval/pose_evaluation_utils.py): both
    trajectories in the first frame's coordinates, the prediction shifted so that the first
    positions coincide, scaled by sum(gt . pred) / sum(pred^2); its figure, labelled
    'ate_sfmlearner', is sqrt(sum ||e_i||^2) / N, NOT a root mean square; 'ate_rmse' is the true
    RMSE sqrt(mean ||e_i||^2) after the same alignment.
  - `absolute_trajectory_error` is TUM's evaluate_ate (Horn/Umeyama alignment, rotation and
    translation; with_scale=True adds the Sim(3) scale a monocular estimate needs).
  - `relative_pose_error` is TUM's evaluate_rpe with a fixed frame delta: relative motions
    A = G_j^-1 G_i and B = E_j^-1 E_i (translation scaled), error E = B^-1 A; translational error
    ||t(E)||, rotational error arccos((trace R(E) - 1) / 2). `motion_errors` gives the same for
    vid2depth's T_{k<-k+1} directly (TUM's A for the pair (k, k+1) is T_{k<-k+1}^-1).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from vid2depth_indoor.data.format import flip_egomotion


class PoseError(ValueError):
  """A pose or trajectory that cannot be evaluated (the message says which and why)."""


# ----------------------------------------------------------------------------------------------
# Rotations and poses.


def quaternion_to_matrix(quaternion: np.ndarray) -> np.ndarray:
  """Rotation matrix of a quaternion (qx, qy, qz, qw), normalised first.

  Args:
    quaternion: float [..., 4], scalar last (TUM's order).

  Returns:
    float64 [..., 3, 3].

  Raises:
    PoseError: a quaternion of (near) zero norm.
  """
  q = np.asarray(quaternion, dtype=np.float64)
  if q.shape[-1] != 4:
    raise PoseError(f'a quaternion has 4 values (qx, qy, qz, qw), got shape {q.shape}')
  norm = np.linalg.norm(q, axis=-1, keepdims=True)
  if np.any(norm < 1e-12):
    raise PoseError('a quaternion has zero norm (TUM marks missing poses this way)')
  x, y, z, w = np.moveaxis(q / norm, -1, 0)
  return np.stack([
      np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
      np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
      np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
  ], -2)


def matrix_to_quaternion(rotation: np.ndarray) -> np.ndarray:
  """Quaternion (qx, qy, qz, qw) of a rotation matrix, with qw >= 0.

  Args:
    rotation: float [3, 3], orthonormal, det +1.

  Returns:
    float64 [4].
  """
  r = np.asarray(rotation, dtype=np.float64)
  if r.shape != (3, 3):
    raise PoseError(f'matrix_to_quaternion expects [3, 3], got {r.shape}')
  trace = np.trace(r)
  # Shepperd's method: divide by the largest of the four candidate magnitudes for stability.
  if trace > 0:
    s = 2.0 * math.sqrt(trace + 1.0)
    q = [(r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, s / 4]
  elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
    s = 2.0 * math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
    q = [s / 4, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s, (r[2, 1] - r[1, 2]) / s]
  elif r[1, 1] > r[2, 2]:
    s = 2.0 * math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
    q = [(r[0, 1] + r[1, 0]) / s, s / 4, (r[1, 2] + r[2, 1]) / s, (r[0, 2] - r[2, 0]) / s]
  else:
    s = 2.0 * math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
    q = [(r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, s / 4, (r[1, 0] - r[0, 1]) / s]
  q = np.array(q)
  q /= np.linalg.norm(q)
  return -q if q[3] < 0 else q


def pose_to_matrix(pose: Sequence[float]) -> np.ndarray:
  """4x4 camera-to-world matrix of a TUM pose (tx, ty, tz, qx, qy, qz, qw).

  Args:
    pose: float [..., 7].

  Returns:
    float64 [..., 4, 4].
  """
  p = np.asarray(pose, dtype=np.float64)
  if p.shape[-1] != 7:
    raise PoseError(f'a TUM pose has 7 values (tx ty tz qx qy qz qw), got shape {p.shape}')
  out = np.zeros(p.shape[:-1] + (4, 4))
  out[..., :3, :3] = quaternion_to_matrix(p[..., 3:])
  out[..., :3, 3] = p[..., :3]
  out[..., 3, 3] = 1.0
  return out


def matrix_to_pose(matrix: np.ndarray) -> np.ndarray:
  """TUM pose (tx, ty, tz, qx, qy, qz, qw) of a 4x4 rigid transform: float64 [7]."""
  m = np.asarray(matrix, dtype=np.float64)
  return np.concatenate([m[:3, 3], matrix_to_quaternion(m[:3, :3])])


def euler_to_matrix(rx: float, ry: float, rz: float) -> np.ndarray:
  """R = Rx(rx) . Ry(ry) . Rz(rz), vid2depth's composition (Rz applied first): float64 [3, 3]."""
  cx, sx, cy, sy, cz, sz = (math.cos(rx), math.sin(rx), math.cos(ry), math.sin(ry),
                            math.cos(rz), math.sin(rz))
  rot_x = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
  rot_y = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
  rot_z = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
  return rot_x @ rot_y @ rot_z


def matrix_to_euler(rotation: np.ndarray) -> Tuple[float, float, float]:
  """(rx, ry, rz) with R = Rx . Ry . Rz, ry in [-pi/2, pi/2] (the exact inverse of
  euler_to_matrix away from gimbal lock).

  From R = Rx Ry Rz: R02 = sin ry, R12 = -sin rx cos ry, R22 = cos rx cos ry,
  R01 = -cos ry sin rz, R00 = cos ry cos rz.
  """
  r = np.asarray(rotation, dtype=np.float64)
  ry = math.atan2(r[0, 2], math.hypot(r[0, 0], r[0, 1]))
  rx = math.atan2(-r[1, 2], r[2, 2])
  rz = math.atan2(-r[0, 1], r[0, 0])
  return rx, ry, rz


def egomotion_to_matrix(egomotion: np.ndarray) -> np.ndarray:
  """4x4 transforms of vid2depth motion vectors [tx, ty, tz, rx, ry, rz].

  Args:
    egomotion: float [..., 6].

  Returns:
    float64 [..., 4, 4]: [[Rx Ry Rz, t], [0, 0, 0, 1]].
  """
  e = np.asarray(egomotion, dtype=np.float64)
  if e.shape[-1] != 6:
    raise PoseError(f'an ego-motion vector has 6 values [tx ty tz rx ry rz], got {e.shape}')
  flat = e.reshape(-1, 6)
  out = np.tile(np.eye(4), (flat.shape[0], 1, 1))
  for i, (tx, ty, tz, rx, ry, rz) in enumerate(flat):
    out[i, :3, :3] = euler_to_matrix(rx, ry, rz)
    out[i, :3, 3] = (tx, ty, tz)
  return out.reshape(e.shape[:-1] + (4, 4))


def matrix_to_egomotion(matrix: np.ndarray) -> np.ndarray:
  """vid2depth motion vectors [tx, ty, tz, rx, ry, rz] of rigid transforms.

  Args:
    matrix: float [..., 4, 4].

  Returns:
    float64 [..., 6].
  """
  m = np.asarray(matrix, dtype=np.float64)
  flat = m.reshape(-1, 4, 4)
  out = np.zeros((flat.shape[0], 6))
  for i, t in enumerate(flat):
    out[i, :3] = t[:3, 3]
    out[i, 3:] = matrix_to_euler(t[:3, :3])
  return out.reshape(m.shape[:-2] + (6,))


def invert_rigid(matrix: np.ndarray) -> np.ndarray:
  """Inverse of rigid transforms [R t; 0 1] -> [R^T, -R^T t; 0 1]: float64 [..., 4, 4]."""
  m = np.asarray(matrix, dtype=np.float64)
  out = np.zeros_like(m)
  rt = np.swapaxes(m[..., :3, :3], -1, -2)
  out[..., :3, :3] = rt
  out[..., :3, 3] = -np.einsum('...ij,...j->...i', rt, m[..., :3, 3])
  out[..., 3, 3] = 1.0
  return out


# ----------------------------------------------------------------------------------------------
# Snippets: ground truth in vid2depth's convention, trajectories.


def snippet_motions_from_poses(poses: np.ndarray) -> np.ndarray:
  """Ground-truth T_{k<-k+1} = G_k^-1 G_{k+1} of a snippet: float64 [S-1, 4, 4].

  Args:
    poses: float [S, 7], TUM camera-to-world poses of the snippet's frames in order.
  """
  g = pose_to_matrix(np.asarray(poses, dtype=np.float64))
  if g.ndim != 3 or g.shape[0] < 2:
    raise PoseError(f'a snippet needs at least 2 poses [S, 7], got {np.shape(poses)}')
  return np.einsum('kij,kjl->kil', invert_rigid(g[:-1]), g[1:])


def snippet_egomotion_from_poses(poses: np.ndarray) -> np.ndarray:
  """Ground-truth ego-motion of a snippet as the model predicts it: float64 [S-1, 6]."""
  return matrix_to_egomotion(snippet_motions_from_poses(poses))


def unflip_egomotion(egomotion: np.ndarray) -> np.ndarray:
  """Mirrors a flipped-trained model's motion back: (-tx, ty, tz, rx, -ry, -rz)."""
  return flip_egomotion(egomotion)


def trajectory_from_motions(motions: np.ndarray) -> np.ndarray:
  """Camera-k to camera-0 transforms of a snippet: P_0 = I, P_{k+1} = P_k T_{k<-k+1}.

  Args:
    motions: float [S-1, 4, 4].

  Returns:
    float64 [S, 4, 4]; the positions [:, :3, 3] are in the first camera's coordinates.
  """
  out = [np.eye(4)]
  for motion in np.asarray(motions, dtype=np.float64):
    out.append(out[-1] @ motion)
  return np.stack(out)


def trajectory_from_poses(poses: np.ndarray) -> np.ndarray:
  """The same for ground truth: G_0^-1 G_k, float64 [S, 4, 4]."""
  g = pose_to_matrix(np.asarray(poses, dtype=np.float64))
  return np.einsum('ij,kjl->kil', invert_rigid(g[0]), g)


# ----------------------------------------------------------------------------------------------
# ATE.


def _check_xyz(gt_xyz, est_xyz) -> Tuple[np.ndarray, np.ndarray]:
  gt = np.asarray(gt_xyz, dtype=np.float64)
  est = np.asarray(est_xyz, dtype=np.float64)
  if gt.ndim != 2 or gt.shape[1] != 3 or gt.shape != est.shape or gt.shape[0] < 1:
    raise PoseError(f'trajectories must both be [N, 3] with N >= 1, got {gt.shape} and '
                    f'{est.shape}')
  return gt, est


def snippet_ate(gt_xyz: np.ndarray, pred_xyz: np.ndarray) -> Dict[str, float]:
  """SfMLearner's snippet ATE and the true RMSE after the same alignment.

  Args:
    gt_xyz: float [N, 3], ground-truth positions (first camera's coordinates).
    pred_xyz: float [N, 3], predicted positions (same frame).

  Returns:
    {'ate_sfmlearner': sqrt(sum ||e||^2) / N (SfMLearner's figure, not an RMSE),
     'ate_rmse': sqrt(mean ||e||^2), 'scale': the least-squares scale}.
  """
  gt, pred = _check_xyz(gt_xyz, pred_xyz)
  pred = pred + (gt[0] - pred[0])  # the first frames coincide
  denominator = float(np.sum(pred ** 2))
  scale = float(np.sum(gt * pred)) / denominator if denominator > 0 else 0.0
  error = pred * scale - gt
  squared = np.sum(error ** 2, axis=1)
  return {'ate_sfmlearner': float(np.sqrt(np.sum(squared)) / gt.shape[0]),
          'ate_rmse': float(np.sqrt(np.mean(squared))), 'scale': scale}


def align_umeyama(model: np.ndarray, data: np.ndarray,
                  with_scale: bool = False) -> Tuple[float, np.ndarray, np.ndarray]:
  """Closed-form similarity (or rigid) alignment: data ~ s R model + t (Horn / Umeyama 1991).

  The rotation is TUM evaluate_ate's SVD solution with its reflection correction; the scale
  (with_scale) is Umeyama's trace(D S) / var(model).

  Args:
    model: float [N, 3], the points to move (the estimate).
    data: float [N, 3], the target (ground truth).
    with_scale: also estimate s (else s = 1).

  Returns:
    (s, R float64 [3, 3], t float64 [3]).
  """
  data, model = _check_xyz(data, model)
  mu_m, mu_d = model.mean(0), data.mean(0)
  mc, dc = model - mu_m, data - mu_d
  covariance = dc.T @ mc / model.shape[0]
  u, d, vt = np.linalg.svd(covariance)
  s_mat = np.eye(3)
  if np.linalg.det(u) * np.linalg.det(vt) < 0:
    s_mat[2, 2] = -1
  rotation = u @ s_mat @ vt
  scale = 1.0
  if with_scale:
    variance = float(np.mean(np.sum(mc ** 2, axis=1)))
    if variance <= 0:
      raise PoseError('align_umeyama: the estimate has no extent, its scale is undefined')
    scale = float(np.sum(d * np.diag(s_mat))) / variance
  translation = mu_d - scale * rotation @ mu_m
  return scale, rotation, translation


def statistics(values: np.ndarray) -> Dict[str, float]:
  """rmse, mean, median, std, min, max of per-pose errors (TUM's verbose output)."""
  v = np.asarray(values, dtype=np.float64)
  if v.size == 0:
    return {k: float('nan') for k in ('rmse', 'mean', 'median', 'std', 'min', 'max')}
  return {'rmse': float(np.sqrt(np.mean(v ** 2))), 'mean': float(np.mean(v)),
          'median': float(np.median(v)), 'std': float(np.std(v)), 'min': float(np.min(v)),
          'max': float(np.max(v))}


def absolute_trajectory_error(gt_xyz: np.ndarray, est_xyz: np.ndarray,
                              with_scale: bool = False) -> Dict[str, float]:
  """TUM's ATE: align the estimate (rigidly, or with scale), then per-pose distances.

  Args:
    gt_xyz: float [N, 3] ground-truth positions (associated to the estimate's stamps).
    est_xyz: float [N, 3] estimated positions.
    with_scale: Sim(3) alignment (monocular estimates).

  Returns:
    statistics() of ||s R est_i + t - gt_i|| plus 'scale'.
  """
  gt, est = _check_xyz(gt_xyz, est_xyz)
  scale, rotation, translation = align_umeyama(est, gt, with_scale=with_scale)
  aligned = scale * est @ rotation.T + translation
  out = statistics(np.linalg.norm(aligned - gt, axis=1))
  out['scale'] = scale
  return out


# ----------------------------------------------------------------------------------------------
# RPE.


def _rotation_angle(rotation: np.ndarray) -> np.ndarray:
  trace = np.trace(rotation, axis1=-2, axis2=-1)
  return np.arccos(np.clip((trace - 1.0) / 2.0, -1.0, 1.0))


def relative_pose_error(gt_poses: np.ndarray, est_poses: np.ndarray, delta: int = 1,
                        scale: float = 1.0) -> Dict[str, np.ndarray]:
  """TUM evaluate_rpe over frame pairs (i, i + delta) of two associated trajectories.

  Args:
    gt_poses: float [N, 4, 4], ground truth camera to world.
    est_poses: float [N, 4, 4], the estimate at the same stamps.
    delta: frames between the poses of a pair (TUM's --fixed_delta --delta_unit=f).
    scale: factor on the estimate's relative translations (TUM's --scale).

  Returns:
    {'trans': [P] metres, 'rot': [P] radians}, one entry per pair.
  """
  gt = np.asarray(gt_poses, dtype=np.float64)
  est = np.asarray(est_poses, dtype=np.float64)
  if gt.shape != est.shape or gt.ndim != 3 or gt.shape[1:] != (4, 4):
    raise PoseError(f'relative_pose_error needs two [N, 4, 4] trajectories, got {gt.shape} '
                    f'and {est.shape}')
  if delta < 1:
    raise PoseError(f'delta={delta} must be >= 1')
  first, second = np.arange(gt.shape[0] - delta), np.arange(delta, gt.shape[0])
  rel_gt = np.einsum('kij,kjl->kil', invert_rigid(gt[second]), gt[first])
  rel_est = np.einsum('kij,kjl->kil', invert_rigid(est[second]), est[first])
  rel_est[:, :3, 3] *= scale
  error = np.einsum('kij,kjl->kil', invert_rigid(rel_est), rel_gt)
  return {'trans': np.linalg.norm(error[:, :3, 3], axis=1),
          'rot': _rotation_angle(error[:, :3, :3])}


def motion_errors(gt_motions: np.ndarray, est_motions: np.ndarray,
                  scale: float = 1.0) -> Dict[str, np.ndarray]:
  """RPE of vid2depth motions T_{k<-k+1} (TUM semantics, delta one frame).

  TUM's relative motion of the pair (k, k+1) is G_{k+1}^-1 G_k = T_{k<-k+1}^-1, so the error is
  B^-1 A = T_est T_gt^-1, the same as relative_pose_error on the chained trajectories.

  Args:
    gt_motions: float [M, 4, 4].
    est_motions: float [M, 4, 4] (translation multiplied by scale first).
    scale: factor on the estimated translations (a monocular model's unknown scale).

  Returns:
    {'trans': [M] metres, 'rot': [M] radians}.
  """
  gt = np.asarray(gt_motions, dtype=np.float64)
  est = np.array(est_motions, dtype=np.float64)
  if gt.shape != est.shape or gt.ndim != 3 or gt.shape[1:] != (4, 4):
    raise PoseError(f'motion_errors needs two [M, 4, 4] arrays, got {gt.shape} and {est.shape}')
  est[:, :3, 3] *= scale
  error = np.einsum('kij,kjl->kil', est, invert_rigid(gt))
  return {'trans': np.linalg.norm(error[:, :3, 3], axis=1),
          'rot': _rotation_angle(error[:, :3, :3])}


# ----------------------------------------------------------------------------------------------
# Snippet sets.


@dataclasses.dataclass
class EgomotionSummary:
  """A method's ego-motion figures over a set of snippets.

  Attributes:
    method: the prediction set's name.
    ate_sfmlearner_mean: mean over snippets of SfMLearner's sqrt(sum ||e||^2) / N (metres).
    ate_sfmlearner_std: its standard deviation over snippets.
    ate_rmse_mean: mean over snippets of the true ATE RMSE (same alignment).
    rpe_trans_rmse: RMSE of the translational RPE over every motion of every snippet, with each
      snippet's predicted translations scaled by its ATE scale (metres).
    rpe_rot_rmse_deg: RMSE of the rotational RPE (degrees; scale-free).
    snippets_used: snippets evaluated.
    snippets_skipped: snippets without a prediction or ground truth.
    skipped: {reason: count}.
  """
  method: str
  ate_sfmlearner_mean: float
  ate_sfmlearner_std: float
  ate_rmse_mean: float
  rpe_trans_rmse: float
  rpe_rot_rmse_deg: float
  snippets_used: int
  snippets_skipped: int
  skipped: Dict[str, int]


def evaluate_snippets(gt_poses: Sequence[Optional[np.ndarray]],
                      pred_egomotion: Sequence[Optional[np.ndarray]], name: str = 'prediction',
                      flipped: bool = False) -> Tuple[EgomotionSummary, List[Dict[str, object]]]:
  """Evaluates predicted snippet ego-motion against ground-truth poses.

  Args:
    gt_poses: per snippet, float [S, 7] TUM poses of its frames (None: no ground truth).
    pred_egomotion: per snippet, float [S-1, 6] vid2depth motion vectors (None: no prediction).
    name: the method's name.
    flipped: the model was trained on flipped frames; its motions are mirrored back first.

  Returns:
    (summary, one dict per snippet: index, status, ate_sfmlearner, ate_rmse, scale).
  """
  if len(gt_poses) != len(pred_egomotion):
    raise PoseError(f'{len(gt_poses)} ground-truth snippets but {len(pred_egomotion)} predicted')
  rows, ates, rmses, trans, rots = [], [], [], [], []
  skipped: Dict[str, int] = {}
  for index, (poses, pred) in enumerate(zip(gt_poses, pred_egomotion)):
    status = 'ok'
    if poses is None:
      status = 'missing_ground_truth'
    elif pred is None:
      status = 'missing_prediction'
    else:
      poses = np.asarray(poses, dtype=np.float64)
      pred = np.asarray(pred, dtype=np.float64)
      if pred.shape != (poses.shape[0] - 1, 6):
        status = 'bad_shape'
      elif not (np.all(np.isfinite(pred)) and np.all(np.isfinite(poses))):
        status = 'non_finite'
    if status != 'ok':
      skipped[status] = skipped.get(status, 0) + 1
      rows.append({'index': index, 'status': status})
      continue
    if flipped:
      pred = unflip_egomotion(pred)
    gt_motion = snippet_motions_from_poses(poses)
    pred_motion = egomotion_to_matrix(pred)
    ate = snippet_ate(trajectory_from_motions(gt_motion)[:, :3, 3],
                      trajectory_from_motions(pred_motion)[:, :3, 3])
    errors = motion_errors(gt_motion, pred_motion, scale=ate['scale'])
    ates.append(ate['ate_sfmlearner'])
    rmses.append(ate['ate_rmse'])
    trans.extend(errors['trans'])
    rots.extend(errors['rot'])
    rows.append({'index': index, 'status': 'ok', **ate})
  nan = float('nan')
  summary = EgomotionSummary(
      method=name,
      ate_sfmlearner_mean=float(np.mean(ates)) if ates else nan,
      ate_sfmlearner_std=float(np.std(ates)) if ates else nan,
      ate_rmse_mean=float(np.mean(rmses)) if rmses else nan,
      rpe_trans_rmse=statistics(np.array(trans))['rmse'],
      rpe_rot_rmse_deg=math.degrees(statistics(np.array(rots))['rmse']) if rots else nan,
      snippets_used=len(ates), snippets_skipped=sum(skipped.values()), skipped=skipped)
  return summary, rows
