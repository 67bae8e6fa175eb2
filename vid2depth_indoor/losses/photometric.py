"""Masked L1 photometric reconstruction loss (paper eq. 2; vid2depth's reconstr_loss)."""

from typing import Dict, Tuple

import tensorflow as tf

from vid2depth_indoor.geometry import checks


@tf.autograph.experimental.do_not_convert
def reconstruction_loss(warped: tf.Tensor, target: tf.Tensor,
                        mask: tf.Tensor) -> Tuple[Dict[str, tf.Tensor], Dict[str, tf.Tensor]]:
  """mean(|warped - target| * mask) over all B*H*W*C elements (vid2depth).

  Masked pixels count as zeros in the mean's denominator, as in the original, so the loss also
  shrinks when fewer pixels are valid.

  Args:
    warped: float32 [B, H, W, C], the source frame warped into the target camera.
    target: float32 [B, H, W, C], the target frame.
    mask: float32 [B, H, W, 1], 1 where the warp is valid (no gradient), else 0.

  Returns:
    terms: {'reconstr': float32 scalar}, unweighted.
    maps: {'error': float32 [B, H, W, C], the unmasked L1 error}.
  """
  warped = checks.check_float('warped', warped)
  target = checks.check_float('target', target)
  mask = checks.check_float('mask', mask)
  checks.check_same_dtype('reconstruction_loss',
                          [('warped', warped), ('target', target), ('mask', mask)])
  checks.check_shapes('reconstruction_loss', [('warped', warped, ('B', 'H', 'W', 'C')),
                                              ('target', target, ('B', 'H', 'W', 'C')),
                                              ('mask', mask, ('B', 'H', 'W', 1))])
  error = tf.abs(warped - target)  # [B, H, W, C]
  return {'reconstr': tf.reduce_mean(error * mask)}, {'error': error}
