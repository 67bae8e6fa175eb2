"""Tests of geometry.projection: grid, back-projection, projection and vid2depth's inverse warp."""

import numpy as np
import pytest
import tensorflow as tf

from tests.geometry import numpy_reference
from vid2depth_indoor import geometry
from vid2depth_indoor.geometry import projection
from vid2depth_indoor.geometry import transforms

H, W = 32, 64
FX, FY, CX, CY = 40.0, 38.0, 31.3, 15.6


def _intrinsics(batch=2):
  k = np.array([[FX, 0, CX], [0, FY, CY], [0, 0, 1]], np.float32)
  k = np.tile(k, (batch, 1, 1))
  return tf.constant(k), geometry.invert_intrinsics(tf.constant(k))


def test_pixel_grid_is_integer_and_row_major():
  grid = projection.pixel_grid(3, 4).numpy()
  assert grid.shape == (3, 4, 3)
  np.testing.assert_array_equal(grid[2, 1], [1, 2, 1])
  flat = grid.reshape(-1, 3)
  np.testing.assert_array_equal(flat[1 * 4 + 3], [3, 1, 1])  # index y*W + x


def test_backproject_hand_values():
  k, k_inv = _intrinsics(1)
  depth = np.full((1, H, W, 1), 2.0, np.float32)
  depth[0, 5, 7, 0] = 3.0
  cloud = projection.backproject(depth, k_inv).numpy()
  np.testing.assert_allclose(cloud[0, 5, 7], [(7 - CX) / FX * 3, (5 - CY) / FY * 3, 3], rtol=1e-6)
  np.testing.assert_allclose(cloud[0, 0, 0], [-CX / FX * 2, -CY / FY * 2, 2], rtol=1e-6)
  np.testing.assert_array_equal(projection.get_cloud(depth, k_inv).numpy(), cloud)


def test_backproject_then_project_is_the_grid():
  k, k_inv = _intrinsics(2)
  depth = np.random.default_rng(0).uniform(0.1, 10, (2, H, W, 1)).astype(np.float32)
  coords = projection.project(projection.backproject(depth, k_inv), k).numpy()
  grid = projection.pixel_grid(H, W).numpy()[..., :2]
  np.testing.assert_allclose(coords, np.broadcast_to(grid, coords.shape), atol=1e-4)
  # Also for [B, N, 3] point lists.
  points = np.array([[[1.0, -0.5, 2.0]], [[0.0, 0.0, 4.0]]], np.float32)
  np.testing.assert_allclose(projection.project(points, k).numpy(),
                             [[[FX * 0.5 + CX, -FY * 0.25 + CY]], [[CX, CY]]], rtol=1e-6)


def _ramp_image(batch=1):
  xs = np.arange(W, dtype=np.float32)
  ys = np.arange(H, dtype=np.float32)
  ramp = 0.01 * xs[None, :] + 0.02 * ys[:, None]
  return np.tile(np.stack([ramp, 2 * ramp, 1 - ramp], axis=-1)[None], (batch, 1, 1, 1))


def test_identity_motion_warps_an_image_onto_itself():
  k, k_inv = _intrinsics(2)
  image = np.random.default_rng(1).uniform(size=(2, H, W, 3)).astype(np.float32)
  depth = np.random.default_rng(2).uniform(0.5, 5, (2, H, W, 1)).astype(np.float32)
  warped, mask = projection.inverse_warp(image, depth, tf.zeros([2, 6]), k, k_inv)
  valid = mask.numpy()[..., 0] == 1
  # Everything except (at most) the last row and column, which vid2depth's rule masks.
  assert valid[:, :H - 1, :W - 1].all()
  np.testing.assert_allclose(warped.numpy()[valid], image[valid], atol=1e-4)


@pytest.mark.parametrize('tx', [0.05, -0.1])
def test_x_translation_shifts_by_fx_t_over_z(tx):
  # A fronto-parallel plane at depth z: the target pixel x reads the source at x + fx*tx/z.
  k, k_inv = _intrinsics(1)
  z = 1.6
  shift = FX * tx / z  # 1.25 px or -2.5 px
  image = _ramp_image()
  depth = np.full((1, H, W, 1), z, np.float32)
  ego = np.array([[tx, 0, 0, 0, 0, 0]], np.float32)
  warped, mask = projection.inverse_warp(image, depth, ego, k, k_inv)
  xs = np.arange(W) + shift
  expected_valid = (np.floor(xs) >= 0) & (np.floor(xs) + 1 <= W - 1)
  np.testing.assert_array_equal(mask[0, 0, :, 0].numpy() == 1, expected_valid)
  expected = image[0, :, :, 0] + 0.01 * shift  # the ramp is linear, so bilinear is exact
  got = warped[0, :H - 1, :, 0].numpy()
  np.testing.assert_allclose(got[:, expected_valid], expected[:H - 1, expected_valid], atol=1e-5)


@pytest.mark.parametrize('tx', [0.4, -0.6])
def test_border_padding_clamps_into_the_image_and_keeps_every_pixel(tx):
  # A fronto-parallel plane shifted by fx*tx/z = 10 px or -15 px: the pixels whose sample falls
  # outside read the nearest column (the ramp's first or last value), and none is masked.
  k, k_inv = _intrinsics(1)
  z = 1.6
  shift = FX * tx / z
  image = _ramp_image()
  depth = np.full((1, H, W, 1), z, np.float32)
  ego = tf.constant([[tx, 0, 0, 0, 0, 0]], tf.float32)
  warped, mask = projection.inverse_warp(image, depth, ego, k, k_inv, padding='border')
  np.testing.assert_array_equal(mask.numpy(), 1.0)
  xs = np.clip(np.arange(W) + shift, 0, W - 1)  # Hand-derived: clamp, then the linear ramp.
  expected = 0.01 * xs[None, :] + 0.02 * np.arange(H, dtype=np.float32)[:, None]
  np.testing.assert_allclose(warped[0, :, :, 0].numpy(), expected, atol=1e-5)
  # Where the sample is clamped, no gradient pushes the coordinate (so the depth) further out.
  depth_t = tf.constant(depth)
  with tf.GradientTape() as tape:
    tape.watch(depth_t)
    out, _ = projection.inverse_warp(image, depth_t, ego, k, k_inv, padding='border')
    total = tf.reduce_sum(out)
  grad = tape.gradient(total, depth_t).numpy()[0, :, :, 0]
  outside = (np.arange(W) + shift < 0) | (np.arange(W) + shift > W - 1)
  assert outside.any() and (~outside).any()
  # (y carries a float32-rounding-sized gradient: pure x motion leaves y = ray_v / ray_w.)
  assert np.abs(grad[:, outside]).max() < 1e-6
  assert np.abs(grad[:, ~outside]).max() > 1e-2
  # The original ('zeros') masks exactly those pixels instead.
  _, zeros_mask = projection.inverse_warp(image, depth, ego, k, k_inv)
  assert (zeros_mask.numpy()[0, :, outside, 0] == 0).all()
  with pytest.raises(ValueError, match="padding='wrap' is not one of"):
    projection.inverse_warp(image, depth, ego, k, k_inv, padding='wrap')


@pytest.mark.parametrize('rule', ['original', 'inclusive'])
def test_inverse_warp_matches_numpy_reference(rule):
  rng = np.random.default_rng(3)
  k, k_inv = _intrinsics(2)
  image = rng.uniform(size=(2, H, W, 3)).astype(np.float32)
  depth = rng.uniform(1.0, 4.0, (2, H, W, 1)).astype(np.float32)
  ego = np.array([[0.05, -0.03, 0.1, 0.02, -0.04, 0.03],
                  [-0.1, 0.02, -0.05, -0.03, 0.05, -0.02]], np.float32)
  warped, mask = projection.inverse_warp(image, depth, ego, k, k_inv, rule)
  for b in range(2):
    ref, ref_mask = numpy_reference.inverse_warp(
        image[b], depth[b, ..., 0], numpy_reference.egomotion_matrix(ego[b]), k[b].numpy(), rule)
    agree = mask[b, ..., 0].numpy() == ref_mask
    assert agree.mean() > 0.999  # float32 rounding may flip a pixel lying on an integer
    np.testing.assert_allclose(warped[b].numpy()[ref_mask == 1 & agree], ref[ref_mask == 1 & agree],
                               atol=1e-4)
    assert ref_mask.mean() > 0.5


def test_vector_and_matrix_egomotion_agree():
  rng = np.random.default_rng(4)
  k, k_inv = _intrinsics(2)
  image = rng.uniform(size=(2, H, W, 3)).astype(np.float32)
  depth = rng.uniform(1.0, 4.0, (2, H, W, 1)).astype(np.float32)
  ego = rng.uniform(-0.05, 0.05, (2, 6)).astype(np.float32)
  a = projection.inverse_warp(image, depth, ego, k, k_inv)
  b = projection.inverse_warp(image, depth, transforms.egomotion_vec_to_mat(ego), k, k_inv)
  np.testing.assert_allclose(a[0].numpy(), b[0].numpy(), atol=1e-6)
  np.testing.assert_array_equal(a[1].numpy(), b[1].numpy())


def test_warp_gradients_float64():
  rng = np.random.default_rng(5)
  h, w = 6, 8
  k = np.array([[[7.0, 0, 3.6], [0, 6.5, 2.4], [0, 0, 1]]])
  k_inv = np.linalg.inv(k)
  image = tf.constant(rng.uniform(size=(1, h, w, 3)))
  depth = tf.constant(rng.uniform(2.0, 3.0, (1, h, w, 1)))
  ego = tf.constant([[0.013, -0.021, 0.017, 0.011, -0.007, 0.009]], tf.float64)
  warp = tf.function(lambda d, e: projection.inverse_warp(image, d, e, k, k_inv)[0])
  theoretical, numerical = tf.test.compute_gradient(warp, [depth, ego], delta=1e-6)
  for t, n in zip(theoretical, numerical):
    np.testing.assert_allclose(t, n, atol=1e-5)


def test_dynamic_batch_and_bad_inputs():
  k, k_inv = _intrinsics(1)
  fn = tf.function(projection.inverse_warp, input_signature=[
      tf.TensorSpec([None, H, W, 3]), tf.TensorSpec([None, H, W, 1]), tf.TensorSpec([None, 6]),
      tf.TensorSpec([None, 3, 3]), tf.TensorSpec([None, 3, 3])])
  for batch in (1, 3):
    warped, mask = fn(tf.ones([batch, H, W, 3]), tf.ones([batch, H, W, 1]), tf.zeros([batch, 6]),
                      tf.tile(k, [batch, 1, 1]), tf.tile(k_inv, [batch, 1, 1]))
    assert warped.shape == (batch, H, W, 3) and mask.shape == (batch, H, W, 1)
  with pytest.raises(geometry.GeometryInputError, match='bfloat16'):
    projection.inverse_warp(tf.ones([1, H, W, 3], tf.bfloat16), tf.ones([1, H, W, 1]),
                            tf.zeros([1, 6]), k, k_inv)
  with pytest.raises(ValueError, match='inverse_warp'):
    projection.inverse_warp(tf.ones([1, H, W, 3]), tf.ones([1, H, W + 1, 1]), tf.zeros([1, 6]),
                            k, k_inv)
  with pytest.raises(ValueError, match='inverse_warp: egomotion'):
    projection.inverse_warp(tf.ones([1, H, W, 3]), tf.ones([1, H, W, 1]), tf.zeros([1, 7]),
                            k, k_inv)
