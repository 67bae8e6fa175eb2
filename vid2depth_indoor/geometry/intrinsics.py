"""Camera intrinsics on the TensorFlow side: inversion and the multi-scale pyramid.

The numpy side (scaling to a new image size, horizontal flip) lives in
vid2depth_indoor/data/format.py, shared with gen_data, which imports no TensorFlow.
"""

import tensorflow as tf


@tf.autograph.experimental.do_not_convert
def invert_intrinsics(intrinsics: tf.Tensor) -> tf.Tensor:
  """Inverse of pinhole intrinsics in closed form.

  Args:
    intrinsics: float32 [..., 3, 3], [[fx, 0, cx], [0, fy, cy], [0, 0, 1]].

  Returns:
    float32 [..., 3, 3], [[1/fx, 0, -cx/fx], [0, 1/fy, -cy/fy], [0, 0, 1]] (vid2depth inverts
    the matrix numerically; for this structure the two agree to rounding).
  """
  fx = intrinsics[..., 0, 0]
  fy = intrinsics[..., 1, 1]
  cx = intrinsics[..., 0, 2]
  cy = intrinsics[..., 1, 2]
  zero = tf.zeros_like(fx)
  one = tf.ones_like(fx)
  rows = [tf.stack([1.0 / fx, zero, -cx / fx], axis=-1),
          tf.stack([zero, 1.0 / fy, -cy / fy], axis=-1),
          tf.stack([zero, zero, one], axis=-1)]
  return tf.stack(rows, axis=-2)


@tf.autograph.experimental.do_not_convert
def intrinsics_pyramid(intrinsics: tf.Tensor, num_scales: int) -> tf.Tensor:
  """Intrinsics of each scale s = 0..num_scales-1: fx, fy, cx, cy divided by 2**s.

  No half-pixel term, as vid2depth's reader (spec section 2, step 7).

  Args:
    intrinsics: float32 [..., 3, 3] at full resolution.
    num_scales: number of scales.

  Returns:
    float32 [..., num_scales, 3, 3].
  """
  fx = intrinsics[..., 0, 0]
  fy = intrinsics[..., 1, 1]
  cx = intrinsics[..., 0, 2]
  cy = intrinsics[..., 1, 2]
  zero = tf.zeros_like(fx)
  one = tf.ones_like(fx)
  scales = []
  for s in range(num_scales):
    f = 1.0 / (2.0 ** s)
    scales.append(tf.stack([tf.stack([fx * f, zero, cx * f], axis=-1),
                            tf.stack([zero, fy * f, cy * f], axis=-1),
                            tf.stack([zero, zero, one], axis=-1)], axis=-2))
  return tf.stack(scales, axis=-3)
