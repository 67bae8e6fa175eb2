"""vid2depth's ICP op (`Icp`, our own C++ kernel) and its gradient.

The kernel (vid2depth_indoor/ops/icp_op.cc) reproduces the original op (spec section 6): per
batch item it moves the source cloud p by the ego-motion, aligns it to the target cloud q with
point-to-point ICP (PCL 1.8's effective defaults: at most 10 iterations, exact nearest
neighbours without a distance limit, SVD estimation, absolute-MSE convergence 1e-12) and returns
the correction as a 6-vector plus the per-point residual. The library is loaded on first use
through vid2depth_indoor.ops._loader (an OpLibraryError says how to build it; nothing falls
back silently). The gradient is registered here, in the module that defines the op's Python
entry point, exactly as the original's: d p = -d residual, d ego_motion = -d transform, and q
gets none.

Convention: ego_motion and transform are [tx, ty, tz, rx, ry, rz] (metres, radians); the
ego-motion is applied as M = Translation(t) * Rx(rx) * Ry(ry) * Rz(rz), p' = M p.
"""

import threading
from typing import Tuple

import numpy as np
import tensorflow as tf

from vid2depth_indoor.ops._loader import load_op_library

DECOMPOSITIONS = ('original', 'exact')
_DTYPES = (tf.float32, tf.float64)

_library = None
_library_lock = threading.Lock()


def icp_library():
  """The loaded `icp` op library (loads it on first call).

  Raises:
    OpLibraryError: the library is missing, stale or was never built (the message says how
      to fix it).
  """
  global _library
  if _library is None:
    with _library_lock:
      if _library is None:
        _library = load_op_library('icp')
  return _library


@tf.RegisterGradient('Icp')
def _icp_grad(op: tf.Operation, grad_transform: tf.Tensor,
              grad_residual: tf.Tensor) -> Tuple[tf.Tensor, tf.Tensor, None]:
  """The original's gradient (icp_grad.py): deliberately approximate, not the true Jacobian.

  Moving a point of p along its residual shrinks the residual, and a larger ego-motion leaves
  less for ICP's correction to do: so d p = -d residual and d ego_motion = -d transform. The
  target cloud q is a constant of the loss.
  """
  del op  # The mapping does not depend on the inputs.
  return [-grad_residual, -grad_transform, None]


def _check_static_shapes(p: tf.Tensor, ego_motion: tf.Tensor, q: tf.Tensor) -> None:
  p_rank, q_rank = p.shape.rank, q.shape.rank
  if p_rank is not None and p_rank not in (3, 4):
    raise ValueError(f'icp: p must be [B, N, 3] or [B, H, W, 3], got shape {p.shape}')
  if q_rank is not None and q_rank not in (3, 4):
    raise ValueError(f'icp: q must be [B, N, 3] or [B, H, W, 3], got shape {q.shape}')
  if p_rank is not None and q_rank is not None and p_rank != q_rank:
    raise ValueError(f'icp: p and q must have the same rank, got shapes {p.shape} and {q.shape}')
  for name, cloud in (('p', p), ('q', q)):
    if cloud.shape.rank is not None and cloud.shape[-1] is not None and cloud.shape[-1] != 3:
      raise ValueError(f'icp: the last dimension of {name} must be 3 (x, y, z), got shape '
                       f'{cloud.shape}')
  if ego_motion.shape.rank is not None and (ego_motion.shape.rank != 2 or
                                            ego_motion.shape[-1] not in (None, 6)):
    raise ValueError(f'icp: ego_motion must be [B, 6], got shape {ego_motion.shape}')
  batches = {name: t.shape[0] for name, t in (('p', p), ('ego_motion', ego_motion), ('q', q))
             if t.shape.rank is not None and t.shape[0] is not None}
  if len(set(batches.values())) > 1:
    raise ValueError(f'icp: batch sizes differ: {batches}')


def _as_tensor_like(value, like: tf.Tensor) -> tf.Tensor:
  """A tensor or array keeps its dtype (a mismatch is an error); Python numbers take like's."""
  if isinstance(value, (tf.Tensor, tf.Variable, np.ndarray)):
    return tf.convert_to_tensor(value)
  return tf.convert_to_tensor(value, dtype=like.dtype)


def icp(p: tf.Tensor, ego_motion: tf.Tensor, q: tf.Tensor,
        decomposition: str = 'original') -> Tuple[tf.Tensor, tf.Tensor]:
  """Aligns p, moved by ego_motion, to q; returns the ICP correction and the residual.

  Args:
    p: float32 or float64 [B, N, 3] or organised [B, H, W, 3], source cloud (vid2depth's 3D
      loss passes the target frame's cloud here; the gradient reaches depth through it).
    ego_motion: [B, 6], same dtype, [tx, ty, tz, rx, ry, rz] applied to p first.
    q: [B, M, 3] or [B, H', W', 3] (same rank as p), same dtype, target cloud; any size.
    decomposition: how the correction's rotation becomes Euler angles: 'original' (vid2depth's
      formulas, which invert Rz.Ry.Rx: exact only near the identity) or 'exact' (the inverse
      of the Rx.Ry.Rz composition).

  Returns:
    transform: [B, 6] [tx, ty, tz, rx, ry, rz] of the correction F (applied after the
      ego-motion: F M p ~ q).
    residual: shape of p, q[match] - F M p per point for the last ICP iteration's matches,
      0 where a point has no match (non-finite points).

  Raises:
    ValueError: bad shapes, dtypes or decomposition.
    OpLibraryError: the op library is missing or stale.
  """
  if decomposition not in DECOMPOSITIONS:
    raise ValueError(f'icp: decomposition={decomposition!r} must be one of {DECOMPOSITIONS}')
  p = tf.convert_to_tensor(p)
  ego_motion = _as_tensor_like(ego_motion, p)
  q = _as_tensor_like(q, p)
  if p.dtype not in _DTYPES:
    raise ValueError(f'icp: p must be float32 or float64, got {p.dtype.name}')
  for name, t in (('ego_motion', ego_motion), ('q', q)):
    if t.dtype != p.dtype:
      raise ValueError(f'icp: {name} is {t.dtype.name} but p is {p.dtype.name}; cast them to '
                       'one dtype')
  _check_static_shapes(p, ego_motion, q)
  return icp_library().icp(p, ego_motion, q, decomposition=decomposition)
