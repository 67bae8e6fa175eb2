"""The 3D (ICP) loss of one (target, source) frame pair at one scale (vid2depth; paper eq. 4).

vid2depth aligns the target frame's cloud, moved by the predicted ego-motion, to the source
frame's cloud with ICP. What ICP still has to correct is the error: the correction's 6-vector
(transform) penalises the ego-motion, the per-point residual penalises the target depth.
losses/total.py calls icp_loss_terms for every pair and each native scale and weights it 1/2^s.

The ICP op's gradient is the original's deliberate approximation (ops/icp.py): d cloud_target
= -d residual and d egomotion = -d transform; the source cloud is a constant (the op gives it no
gradient, and it is wrapped in stop_gradient here so that no other path gives it one either).
"""

from typing import Dict

import tensorflow as tf

from vid2depth_indoor.geometry import checks
from vid2depth_indoor.ops import icp as icp_op


def icp_loss_terms(cloud_target: tf.Tensor, cloud_source: tf.Tensor, egomotion: tf.Tensor,
                   decomposition: str = 'original') -> Dict[str, tf.Tensor]:
  """vid2depth's ICP loss pieces for one pair at one scale (unweighted).

  Args:
    cloud_target: float32 [B, H, W, 3] (or [B, N, 3]), the target frame's cloud from its
      predicted depth (get_cloud), metres; ICP's source p, through which the gradient reaches
      the depth network.
    cloud_source: float32, same shape, the source frame's cloud; ICP's target q (a constant).
    egomotion: float32 [B, 6], [tx, ty, tz, rx, ry, rz] target -> source for this pair.
    decomposition: 'original' (vid2depth's Euler read-back, exact only near the identity) or
      'exact' (LossConfig.icp_decomposition).

  Returns:
    {'transform_loss': float32 scalar, mean |transform|;
     'residual_loss': float32 scalar, mean |residual|;
     'transform': float32 [B, 6], ICP's correction;
     'residual': float32 with the shape of cloud_target}.

  Raises:
    GeometryInputError: an input is not float32/float64 (bfloat16 network outputs must be cast
      first) or the dtypes differ.
    ValueError: inconsistent shapes.
  """
  cloud_target = checks.check_float('cloud_target', cloud_target)
  cloud_source = checks.check_float('cloud_source', cloud_source)
  egomotion = checks.check_float('egomotion', egomotion)
  checks.check_same_dtype('icp_loss_terms', [('cloud_target', cloud_target),
                                             ('cloud_source', cloud_source),
                                             ('egomotion', egomotion)])
  if cloud_target.shape.rank == 3:
    cloud_spec = ('B', 'N', 3)
  else:
    cloud_spec = ('B', 'H', 'W', 3)
  checks.check_shapes('icp_loss_terms', [(cloud_target, cloud_spec), (cloud_source, cloud_spec),
                                         (egomotion, ('B', 6))])
  transform, residual = icp_op.icp(cloud_target, egomotion, tf.stop_gradient(cloud_source),
                                   decomposition=decomposition)
  return {
      'transform_loss': tf.reduce_mean(tf.abs(transform)),
      'residual_loss': tf.reduce_mean(tf.abs(residual)),
      'transform': transform,
      'residual': residual,
  }
