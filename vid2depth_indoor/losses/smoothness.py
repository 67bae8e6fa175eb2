"""Edge-aware smoothness of disparity (paper eq. 5; vid2depth's depth_smoothness)."""

from typing import Dict, Tuple

import numpy as np
import tensorflow as tf

from vid2depth_indoor import config as config_lib
from vid2depth_indoor.geometry import checks


def _difference(image: tf.Tensor, kernel_shape) -> tf.Tensor:
  """f[at] - f[at + 1] along one axis, as a VALID depthwise convolution with taps (1, -1).

  Exactly the slice difference (1*a + -1*b rounds like a - b), but its gradient is a oneDNN
  convolution instead of two strided-slice gradients, about 4x cheaper on full-resolution maps.
  """
  channels = image.shape[-1]
  if channels is None:
    raise ValueError(f'smoothness: the channel count of {image.shape} must be static')
  taps = np.array([1.0, -1.0]).reshape(kernel_shape + [1, 1])
  kernel = tf.constant(np.tile(taps, [1, 1, channels, 1]), dtype=image.dtype)
  return tf.nn.depthwise_conv2d(image, kernel, strides=[1, 1, 1, 1], padding='VALID')


@tf.autograph.experimental.do_not_convert
def gradient_x(image: tf.Tensor) -> tf.Tensor:
  """Forward difference along x: f[:, :, :-1] - f[:, :, 1:] -> [B, H, W-1, C]."""
  return _difference(image, [1, 2])


@tf.autograph.experimental.do_not_convert
def gradient_y(image: tf.Tensor) -> tf.Tensor:
  """Forward difference along y: f[:, :-1] - f[:, 1:] -> [B, H-1, W, C]."""
  return _difference(image, [2, 1])


@tf.autograph.experimental.do_not_convert
def smoothness_loss(disparity: tf.Tensor, image: tf.Tensor, normalization: str = 'none'
                    ) -> Tuple[Dict[str, tf.Tensor], Dict[str, tf.Tensor]]:
  """mean|dx d * exp(-mean_c|dx I|)| + mean|dy d * exp(-mean_c|dy I|)| (vid2depth).

  On DISPARITY, unnormalised by default (vid2depth acts on the network's disparity although it
  names the function depth_smoothness); means over all elements of each difference map.

  Args:
    disparity: float32 [B, H, W, 1], the network's disparity at this scale.
    image: float32 [B, H, W, 3], the frame at the same scale, in [0, 1].
    normalization: 'none' (the original) or 'mean': d is first divided by its own spatial mean
      per image (monodepth2), so the term no longer grows with the disparity's global scale.

  Returns:
    terms: {'smooth': float32 scalar}, unweighted (the caller applies 1/2^s).
    maps: {} (nothing worth a summary).
  """
  disparity = checks.check_float('disparity', disparity)
  image = checks.check_float('image', image)
  checks.check_same_dtype('smoothness_loss', [('disparity', disparity), ('image', image)])
  checks.check_shapes('smoothness_loss', [('disparity', disparity, ('B', 'H', 'W', 1)),
                                          ('image', image, ('B', 'H', 'W', 'C'))])
  if normalization == 'mean':
    disparity = disparity / (tf.reduce_mean(disparity, axis=[1, 2], keepdims=True) + 1e-7)
  elif normalization != 'none':
    raise ValueError(f'smoothness: normalization={normalization!r} is not one of '
                     f'{", ".join(config_lib.SMOOTH_NORMALIZATIONS)}')
  weights_x = tf.exp(-tf.reduce_mean(tf.abs(gradient_x(image)), axis=3, keepdims=True))
  weights_y = tf.exp(-tf.reduce_mean(tf.abs(gradient_y(image)), axis=3, keepdims=True))
  smooth = (tf.reduce_mean(tf.abs(gradient_x(disparity) * weights_x))
            + tf.reduce_mean(tf.abs(gradient_y(disparity) * weights_y)))
  return {'smooth': smooth}, {}
