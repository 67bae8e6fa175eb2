"""Augmentation keeps images and intrinsics consistent (spec section 2), and the ELWF flip.

Convention checked: pixel (0, 0) is the centre of the top-left pixel. The intrinsics formulas
carry no half-pixel term (INTERFACES.md), so after an area resize by a size ratio r a feature
at x appears at (x + 0.5) * r - 0.5 in the image while the intrinsics put it at x * sx: the two
differ by 0.5 * (r - 1) (at most 0.075 px for r <= 1.15) plus x * (sx - r), where r = W'/W with
W' = int(W * sx) truncated (below 1 px, growing to the right edge).
"""

import numpy as np
import pytest
import tensorflow as tf

from vid2depth_indoor.data import augment

HEIGHT, WIDTH = 32, 64
K = np.array([[40.0, 0.0, 31.3], [0.0, 38.0, 15.6], [0.0, 0.0, 1.0]], np.float32)
CENTROID_TOL = 0.04  # px: the blob centroid estimate itself


def _blob_image(points, sigma=1.6):
  """[H, W, 3] with one Gaussian blob per pixel position; returns (image, positions)."""
  y, x = np.mgrid[0:HEIGHT, 0:WIDTH].astype(np.float64)
  image = np.zeros((HEIGHT, WIDTH), np.float64)
  for u, v in points:
    image += np.exp(-((x - u) ** 2 + (y - v) ** 2) / (2 * sigma ** 2))
  return np.repeat(image[..., None], 3, axis=2).astype(np.float32)


def _project(k, point):
  p = np.asarray(point, np.float64)
  uvw = np.asarray(k, np.float64) @ p
  return uvw[:2] / uvw[2]


def _centroid(image, near, radius=5):
  """Intensity-weighted centroid of the blob around `near` (x, y) in channel 0."""
  x0, y0 = int(round(near[0])), int(round(near[1]))
  win = image[max(y0 - radius, 0):y0 + radius + 1, max(x0 - radius, 0):x0 + radius + 1, 0]
  win = np.asarray(win, np.float64)
  win = np.maximum(win - 0.02, 0)  # ignore far tails of neighbours
  ys, xs = np.mgrid[max(y0 - radius, 0):y0 + radius + 1, max(x0 - radius, 0):x0 + radius + 1]
  ys, xs = ys[:win.shape[0], :win.shape[1]], xs[:win.shape[0], :win.shape[1]]
  return np.array([(xs * win).sum() / win.sum(), (ys * win).sum() / win.sum()])


# Project to about (12, 8), (32, 16) and (52, 24): blobs far enough apart not to overlap.
POINTS_3D = [(-0.965, -0.4, 2.0), (0.02625, 0.0158, 1.5), (1.294, 0.5526, 2.5)]


@pytest.mark.parametrize('sx,sy,ox,oy', [(1.0625, 1.125, 2, 1),  # W*sx, H*sy are integers
                                         (1.149, 1.07, 5, 2)])  # truncated sizes
def test_scale_crop_projection_consistency(sx, sy, ox, oy):
  points = [_project(K, p) for p in POINTS_3D]
  image = _blob_image(points)
  scaled, k_scaled = augment.scale_stack(tf.constant(image), tf.constant(K), tf.constant(sx),
                                         tf.constant(sy))
  cropped, k_aug = augment.crop_stack(scaled, k_scaled, oy, ox, HEIGHT, WIDTH)
  cropped, k_aug = cropped.numpy(), k_aug.numpy()
  new_w, new_h = int(WIDTH * sx), int(HEIGHT * sy)
  assert scaled.shape[:2] == (new_h, new_w)
  rx, ry = new_w / WIDTH, new_h / HEIGHT
  for point, (u, v) in zip(POINTS_3D, points):
    predicted = _project(k_aug, point)  # through the augmented intrinsics
    # Where the resize really puts it (pixel-centre mapping of an area resize).
    actual = np.array([(u + 0.5) * rx - 0.5 - ox, (v + 0.5) * ry - 0.5 - oy])
    found = _centroid(cropped, actual)
    np.testing.assert_allclose(found, actual, atol=CENTROID_TOL)
    bound = np.array([0.5 * (rx - 1) + u * abs(sx - rx), 0.5 * (ry - 1) + v * abs(sy - ry)])
    assert np.all(np.abs(found - predicted) <= bound + CENTROID_TOL), (found, predicted, bound)
    assert np.all(bound <= [0.075 + u / WIDTH, 0.075 + v / HEIGHT])


def test_random_scale_crop_stays_within_the_stated_tolerance():
  points = [_project(K, p) for p in POINTS_3D]
  image = tf.constant(_blob_image(points))
  for i in range(12):
    out, k_aug = augment.random_scale_crop(image, tf.constant(K), tf.constant([7, i]), HEIGHT,
                                           WIDTH)
    out, k_aug = out.numpy(), k_aug.numpy()
    assert out.shape == (HEIGHT, WIDTH, 3)
    sx, sy = k_aug[0, 0] / K[0, 0], k_aug[1, 1] / K[1, 1]
    assert 1.0 <= sx <= 1.15 and 1.0 <= sy <= 1.15
    for point, (u, v) in zip(POINTS_3D, points):
      predicted = _project(k_aug, point)
      if not (6 <= predicted[0] <= WIDTH - 7 and 6 <= predicted[1] <= HEIGHT - 7):
        continue  # cropped away
      found = _centroid(out, predicted)
      tol = np.array([0.075 + u / WIDTH, 0.075 + v / HEIGHT]) + CENTROID_TOL
      assert np.all(np.abs(found - predicted) <= tol), (i, found, predicted)


def test_flip_mirrors_pixels_and_intrinsics():
  point = (0.3, -0.1, 2.0)
  u, v = _project(K, point)
  image = _blob_image([(u, v)])
  flipped, k_flip = augment.flip_stack(tf.constant(image), tf.constant(K))
  flipped, k_flip = flipped.numpy(), k_flip.numpy()
  assert k_flip[0, 2] == pytest.approx(WIDTH - 1 - K[0, 2])
  np.testing.assert_array_equal(k_flip[[0, 1, 1], [0, 1, 2]], K[[0, 1, 1], [0, 1, 2]])
  mirrored = _project(k_flip, (-point[0], point[1], point[2]))
  np.testing.assert_allclose(mirrored, [WIDTH - 1 - u, v], atol=1e-4)
  np.testing.assert_allclose(_centroid(flipped, mirrored), mirrored, atol=CENTROID_TOL)
  np.testing.assert_array_equal(flipped, image[:, ::-1])


def test_color_augment_is_shared_by_all_frames():
  rng = np.random.default_rng(0)
  frame = rng.uniform(0.05, 0.6, (8, 10, 3)).astype(np.float32)
  strip = np.concatenate([frame] * 3, axis=1)
  for i in range(5):
    out = augment.color_augment(tf.constant(strip), tf.constant([1, i])).numpy()
    assert out.min() >= 0.0 and out.max() <= 1.0
    np.testing.assert_array_equal(out[:, :10], out[:, 10:20])
    np.testing.assert_array_equal(out[:, :10], out[:, 20:])
    # Recover the draws from two unclipped pixels of channel 0: y = x**g * b * c.
    x, y = frame[..., 0].ravel(), out[:, :10, 0].ravel()
    keep = y < 0.999
    lx, ly = np.log(x[keep]), np.log(y[keep])
    gamma = np.polyfit(lx, ly, 1)[0]
    assert 0.8 - 1e-3 <= gamma <= 1.2 + 1e-3


def test_unpack_strip_layout():
  strip = np.arange(2 * 12 * 3, dtype=np.float32).reshape(2, 12, 3)
  stack = augment.unpack_strip(tf.constant(strip), 3).numpy()
  assert stack.shape == (2, 4, 9)
  for i in range(3):
    np.testing.assert_array_equal(stack[..., 3 * i:3 * i + 3], strip[:, 4 * i:4 * i + 4])
