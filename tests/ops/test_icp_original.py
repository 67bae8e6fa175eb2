"""A port of vid2depth's ops/icp_test.py (spec section 6) to our op.

Same clouds where they can be rebuilt: the fixed 5-point small cloud, a 50-point truncated
normal cloud (sigma 1; drawn with numpy, seed 11, since TF1's seeded op stream cannot be
replayed), the organised 10x10 grid z = sin(x^2 + y^2). The original's 1568-point LiDAR test
file is not ours to copy: its translation cases run on a 1568-point truncated normal cloud
instead, and its ego-motion cases (where the ego-motion undoes the motion exactly, so any cloud
will do) on a depth-map-derived cloud of 56x28 = 1568 points. Tolerances are the original's.
"""

import sys

import numpy as np
import pytest
import tensorflow as tf
from scipy import stats

from tests.conftest import REPO_ROOT, require_op_library

sys.path.insert(0, str(REPO_ROOT / 'scripts'))
import icp_reference as ref  # pylint: disable=wrong-import-position

SMALL_CLOUD = np.array([[[0.352222, -0.151883, -0.106395],
                         [-0.397406, -0.473106, 0.292602],
                         [-0.731898, 0.667105, 0.441304],
                         [-0.734766, 0.854581, -0.0361733],
                         [-0.4607, -0.277468, -0.916762]]], np.float32)
IDENTITY = np.zeros((1, 6), np.float32)
TX = 0  # Index of tx in the 6-vector (the kernel's order; its doc string says otherwise).


@pytest.fixture(scope='module')
def icp():
  require_op_library('icp')
  from vid2depth_indoor.ops import icp as icp_module  # pylint: disable=import-outside-toplevel

  def run(p, ego, q):
    transform, residual = icp_module.icp(tf.constant(p, tf.float32), tf.constant(ego, tf.float32),
                                         tf.constant(q, tf.float32))
    return transform.numpy(), residual.numpy()
  return run


def _truncated_normal(n, seed=11):
  return stats.truncnorm.rvs(-2.0, 2.0, size=(1, n, 3), random_state=seed).astype(np.float32)


def _organized_cloud():
  res, scale = 10, 7
  cloud = np.zeros((1, res, res, 3), np.float32)
  for i in range(res):
    for j in range(res):
      y = scale / 2 - scale * (res - i) / res
      x = scale / 2 - scale * (res - j) / res
      cloud[0, i, j] = (x, y, np.sin(x * x + y * y))
  return cloud


def _depth_cloud():
  height, width = 28, 56
  cloud = ref.backproject(ref.synthetic_depth(height, width), ref.intrinsics(height, width))
  return cloud.reshape(1, -1, 3).astype(np.float32)


def _transform_cloud(cloud, ego):
  """icp_util.batch_transform_cloud_xyz: [Rx Ry Rz | t] applied to every point."""
  return ref.transform_points(ref.ego_to_matrix(ego), cloud).astype(np.float32)


def test_translate_small_cloud(icp):
  transform, residual = icp(SMALL_CLOUD, IDENTITY, SMALL_CLOUD + [0.1, 0, 0])
  assert transform[0, TX] == pytest.approx(0.1, abs=1e-6)
  np.testing.assert_allclose(residual, 0.0, atol=1e-4)


def test_translate_random_cloud(icp):
  cloud = _truncated_normal(50)
  transform, residual = icp(cloud, IDENTITY, cloud + [0.1, 0, 0])
  assert transform[0, TX] == pytest.approx(0.1, abs=1e-4)
  np.testing.assert_allclose(residual, 0.0, atol=1e-4)


def test_rotate_random_cloud(icp):
  cloud = _truncated_normal(50)
  target = _transform_cloud(cloud, [0, 0, 0, np.pi / 32, np.pi / 64, np.pi / 24])
  _, residual = icp(cloud, IDENTITY, target)
  np.testing.assert_allclose(residual, 0.0, atol=1e-4)


def test_translate_organized_cloud(icp):
  cloud = _organized_cloud()
  transform, residual = icp(cloud, IDENTITY, cloud + [0.1, 0, 0])
  assert residual.shape == cloud.shape
  assert transform[0, TX] == pytest.approx(0.1, abs=1e-4)
  np.testing.assert_allclose(residual, 0.0, atol=1e-4)


def test_rotate_organized_cloud(icp):
  cloud = _organized_cloud()
  target = _transform_cloud(cloud, [0, 0, 0, np.pi / 16, np.pi / 32, np.pi / 12])
  _, residual = icp(cloud, IDENTITY, target)
  np.testing.assert_allclose(residual, 0.0, atol=1e-4)


def test_translate_lidar_sized_cloud(icp):
  cloud = _truncated_normal(1568)
  transform, residual = icp(cloud, IDENTITY, cloud + [0.1, 0, 0])
  assert transform[0, TX] == pytest.approx(0.1, abs=1e-4)
  np.testing.assert_allclose(residual, 0.0, atol=1e-4)


def test_translate_cloud_undone_by_ego_motion(icp):
  cloud = _depth_cloud()
  ego = np.array([[0.2, 0, 0, 0, 0, 0]], np.float32)
  transform, residual = icp(cloud, ego, cloud + [0.2, 0, 0])
  np.testing.assert_allclose(transform, 0.0, atol=1e-4)
  np.testing.assert_allclose(residual, 0.0, atol=1e-4)


def test_rotate_cloud_undone_by_ego_motion(icp):
  cloud = _depth_cloud()
  ego = np.array([[0, 0, 0, np.pi / 16, np.pi / 32, np.pi / 12]], np.float32)
  transform, residual = icp(cloud, ego, _transform_cloud(cloud, ego[0]))
  np.testing.assert_allclose(transform, 0.0, atol=1e-4)
  np.testing.assert_allclose(residual, 0.0, atol=1e-3)


def test_no_change(icp):
  cloud = _truncated_normal(1568)
  transform, residual = icp(cloud, IDENTITY, cloud)
  assert transform[0, TX] == pytest.approx(0.0, abs=1e-4)
  np.testing.assert_allclose(residual, 0.0, atol=1e-4)


def test_translate_batch_of_two(icp):
  cloud = np.tile(_truncated_normal(1568), (2, 1, 1))
  transform, residual = icp(cloud, np.tile(IDENTITY, (2, 1)), cloud + [0.1, 0, 0])
  for b in range(2):
    assert transform[b, TX] == pytest.approx(0.1, abs=1e-4)
  np.testing.assert_allclose(residual, 0.0, atol=1e-4)
