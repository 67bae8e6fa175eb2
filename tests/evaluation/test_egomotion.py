"""Poses, vid2depth's motion convention, ATE and RPE on hand-built trajectories."""

import math

import numpy as np
import pytest

from vid2depth_indoor.evaluation import egomotion as ego


def random_rotation(rng) -> np.ndarray:
  q = rng.standard_normal(4)
  return ego.quaternion_to_matrix(q / np.linalg.norm(q))


def test_quaternion_known_rotation():
  theta = 0.3
  q = [0.0, 0.0, math.sin(theta / 2), math.cos(theta / 2)]  # about z, scalar last
  expected = np.array([[math.cos(theta), -math.sin(theta), 0],
                       [math.sin(theta), math.cos(theta), 0], [0, 0, 1]])
  np.testing.assert_allclose(ego.quaternion_to_matrix(q), expected, atol=1e-12)
  np.testing.assert_allclose(ego.matrix_to_quaternion(expected), q, atol=1e-12)


def test_quaternion_round_trip():
  rng = np.random.default_rng(0)
  for _ in range(20):
    r = random_rotation(rng)
    q = ego.matrix_to_quaternion(r)
    assert q[3] >= 0
    np.testing.assert_allclose(ego.quaternion_to_matrix(q), r, atol=1e-12)
  with pytest.raises(ego.PoseError, match='zero norm'):
    ego.quaternion_to_matrix([0, 0, 0, 0])


def test_euler_is_rx_ry_rz():
  rx, ry, rz = 0.1, -0.2, 0.3
  c, s = math.cos, math.sin
  rot_x = np.array([[1, 0, 0], [0, c(rx), -s(rx)], [0, s(rx), c(rx)]])
  rot_y = np.array([[c(ry), 0, s(ry)], [0, 1, 0], [-s(ry), 0, c(ry)]])
  rot_z = np.array([[c(rz), -s(rz), 0], [s(rz), c(rz), 0], [0, 0, 1]])
  np.testing.assert_allclose(ego.euler_to_matrix(rx, ry, rz), rot_x @ rot_y @ rot_z)
  np.testing.assert_allclose(ego.matrix_to_euler(rot_x @ rot_y @ rot_z), (rx, ry, rz))
  vec = np.array([0.1, -0.2, 0.3, rx, ry, rz])
  np.testing.assert_allclose(ego.matrix_to_egomotion(ego.egomotion_to_matrix(vec)), vec)


def test_snippet_ground_truth_maps_camera_k_plus_1_into_camera_k():
  rng = np.random.default_rng(1)
  g0 = np.eye(4)
  g0[:3, :3] = random_rotation(rng)
  g0[:3, 3] = [1.0, 2.0, 3.0]
  motion = np.array([0.05, -0.02, 0.1, 0.01, 0.03, -0.02])
  g1 = g0 @ ego.egomotion_to_matrix(motion)
  poses = np.stack([ego.matrix_to_pose(g0), ego.matrix_to_pose(g1)])
  np.testing.assert_allclose(ego.snippet_egomotion_from_poses(poses)[0], motion, atol=1e-9)
  # A point seen in camera 1 lands, through the motion, on its camera-0 coordinates.
  p1 = np.array([0.3, -0.1, 2.0, 1.0])
  world = g1 @ p1
  p0 = np.linalg.inv(g0) @ world
  np.testing.assert_allclose(ego.egomotion_to_matrix(motion) @ p1, p0, atol=1e-9)


def test_pose_matrix_round_trip():
  pose = np.array([0.1, 0.2, 0.3, 0.0, 0.8617, -0.5072, -0.0145])
  back = ego.matrix_to_pose(ego.pose_to_matrix(pose))
  np.testing.assert_allclose(back[:3], pose[:3])
  q = pose[3:] / np.linalg.norm(pose[3:])
  np.testing.assert_allclose(np.abs(back[3:] @ q), 1.0, atol=1e-12)  # same rotation (+-q)


def test_unflip_egomotion_mirrors_x():
  np.testing.assert_array_equal(ego.unflip_egomotion([[1, 2, 3, 4, 5, 6]]),
                                [[-1, 2, 3, 4, -5, -6]])


def test_snippet_ate_scale_and_offset_vanish():
  rng = np.random.default_rng(2)
  gt = np.concatenate([np.zeros((1, 3)), rng.standard_normal((4, 3))])  # starts at the origin
  pred = 0.5 * gt + np.array([0.3, -0.2, 1.0])
  out = ego.snippet_ate(gt, pred)
  assert out['scale'] == pytest.approx(2.0)
  assert out['ate_sfmlearner'] == pytest.approx(0.0, abs=1e-12)
  assert out['ate_rmse'] == pytest.approx(0.0, abs=1e-12)


def test_snippet_ate_sfmlearner_figure_is_not_an_rmse():
  # Orthogonal motion: the best scale is 0, every error is the ground truth itself (0 and 1 m).
  gt = np.array([[0.0, 0, 0], [1, 0, 0]])
  pred = np.array([[0.0, 0, 0], [0, 1, 0]])
  out = ego.snippet_ate(gt, pred)
  assert out['scale'] == 0.0
  assert out['ate_sfmlearner'] == pytest.approx(math.sqrt(1.0) / 2)
  assert out['ate_rmse'] == pytest.approx(math.sqrt(1.0 / 2))


def test_absolute_trajectory_error_alignment():
  rng = np.random.default_rng(3)
  gt = rng.standard_normal((30, 3))
  rotation = random_rotation(rng)
  est = (gt - np.array([1.0, 2.0, 3.0])) @ rotation.T * 0.25  # est = 0.25 R (gt - c)
  with_scale = ego.absolute_trajectory_error(gt, est, with_scale=True)
  assert with_scale['rmse'] == pytest.approx(0.0, abs=1e-9)
  assert with_scale['scale'] == pytest.approx(4.0)
  rigid = ego.absolute_trajectory_error(gt, est, with_scale=False)
  assert rigid['rmse'] > 0.1 and rigid['scale'] == 1.0
  # A pure offset is removed by the rigid alignment too.
  assert ego.absolute_trajectory_error(gt, gt + 5.0)['rmse'] == pytest.approx(0.0, abs=1e-9)


def test_umeyama_recovers_similarity():
  rng = np.random.default_rng(4)
  model = rng.standard_normal((10, 3))
  rotation = random_rotation(rng)
  data = 1.7 * model @ rotation.T + np.array([0.1, 0.2, 0.3])
  s, r, t = ego.align_umeyama(model, data, with_scale=True)
  assert s == pytest.approx(1.7)
  np.testing.assert_allclose(r, rotation, atol=1e-9)
  np.testing.assert_allclose(t, [0.1, 0.2, 0.3], atol=1e-9)


def test_rpe_hand_built_motions():
  # Ground truth: 1 m along x per frame. Estimate: 1.1 m and an extra 0.1 rad about z.
  gt = ego.egomotion_to_matrix(np.array([[1.0, 0, 0, 0, 0, 0]] * 3))
  est = ego.egomotion_to_matrix(np.array([[1.1, 0, 0, 0, 0, 0.1]] * 3))
  errors = ego.motion_errors(gt, est)
  # T_est T_gt^-1 = [Rz(0.1), (1.1 - Rz(0.1) [1, 0, 0])]: translation 1.1 - (cos 0.1, sin 0.1).
  expected = math.hypot(1.1 - math.cos(0.1), math.sin(0.1))
  np.testing.assert_allclose(errors['trans'], expected, atol=1e-12)
  np.testing.assert_allclose(errors['rot'], 0.1, atol=1e-12)
  # Translation only: 0.1 m each, and no rotation; scale 1/1.1 removes it.
  est = ego.egomotion_to_matrix(np.array([[1.1, 0, 0, 0, 0, 0]] * 3))
  np.testing.assert_allclose(ego.motion_errors(gt, est)['trans'], 0.1, atol=1e-12)
  np.testing.assert_allclose(ego.motion_errors(gt, est, scale=1 / 1.1)['trans'], 0, atol=1e-12)


def test_motion_errors_equal_tum_rpe_on_chained_trajectories():
  rng = np.random.default_rng(5)
  gt_motion = ego.egomotion_to_matrix(rng.normal(0, 0.1, (6, 6)))
  est_motion = ego.egomotion_to_matrix(rng.normal(0, 0.1, (6, 6)))
  start = np.eye(4)
  start[:3, :3] = random_rotation(rng)
  gt_poses = np.einsum('ij,kjl->kil', start, ego.trajectory_from_motions(gt_motion))
  est_poses = ego.trajectory_from_motions(est_motion)
  tum = ego.relative_pose_error(gt_poses, est_poses, delta=1, scale=0.7)
  ours = ego.motion_errors(gt_motion, est_motion, scale=0.7)
  np.testing.assert_allclose(ours['trans'], tum['trans'], atol=1e-12)
  np.testing.assert_allclose(ours['rot'], tum['rot'], atol=1e-12)


def test_relative_pose_error_of_identical_trajectories_is_zero():
  rng = np.random.default_rng(6)
  poses = ego.trajectory_from_motions(ego.egomotion_to_matrix(rng.normal(0, 0.2, (9, 6))))
  out = ego.relative_pose_error(poses, poses, delta=3)
  assert out['trans'].shape == (7,)
  np.testing.assert_allclose(out['trans'], 0, atol=1e-12)
  np.testing.assert_allclose(out['rot'], 0, atol=1e-6)


def _snippet(rng, length=3):
  g = np.eye(4)
  poses = [ego.matrix_to_pose(g)]
  for _ in range(length - 1):
    g = g @ ego.egomotion_to_matrix(np.concatenate([rng.normal(0, 0.05, 3),
                                                    rng.normal(0, 0.02, 3)]))
    poses.append(ego.matrix_to_pose(g))
  return np.array(poses)


def test_evaluate_snippets_perfect_flipped_and_missing():
  rng = np.random.default_rng(7)
  poses = [_snippet(rng) for _ in range(4)]
  truth = [ego.snippet_egomotion_from_poses(p) * [0.3, 0.3, 0.3, 1, 1, 1] for p in poses]
  summary, rows = ego.evaluate_snippets(poses, truth, 'scaled truth')
  assert summary.snippets_used == 4 and summary.snippets_skipped == 0
  assert summary.ate_sfmlearner_mean == pytest.approx(0.0, abs=1e-9)
  assert summary.rpe_trans_rmse == pytest.approx(0.0, abs=1e-9)
  assert summary.rpe_rot_rmse_deg == pytest.approx(0.0, abs=1e-6)
  assert all(r['scale'] == pytest.approx(1 / 0.3) for r in rows)

  mirrored = [ego.unflip_egomotion(t) for t in truth]
  flipped, _ = ego.evaluate_snippets(poses, mirrored, 'flipped', flipped=True)
  assert flipped.ate_sfmlearner_mean == pytest.approx(0.0, abs=1e-9)
  unmirrored, _ = ego.evaluate_snippets(poses, mirrored, 'not unflipped')
  assert unmirrored.rpe_rot_rmse_deg > 0.1

  partial, rows = ego.evaluate_snippets([poses[0], None, poses[2]],
                                        [truth[0], truth[1], None])
  assert partial.snippets_used == 1
  assert partial.skipped == {'missing_ground_truth': 1, 'missing_prediction': 1}
  bad, _ = ego.evaluate_snippets([poses[0]], [np.zeros((3, 6))])
  assert bad.skipped == {'bad_shape': 1}
