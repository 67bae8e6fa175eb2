"""Depth error metrics and the per-image steps of the evaluation protocol (numpy only).

The protocol (INTERFACES.md, "Predictions and evaluation"), in this order, per image:
  1. resize the prediction to the ground truth's resolution (`resize_prediction`: bilinear, as
     SfMLearner's evaluation does with cv2.INTER_LINEAR; fine for the smooth predicted depth,
     and never applied to ground truth);
  2. mask the ground truth to the dataset's depth range (`valid_mask`: min_depth < gt <
     max_depth, which also drops the zeros that mean "no reading");
  3. scale the prediction (`median_scaling_factor` per image by default; see
     vid2depth_indoor.evaluation.depth for the whole-set 'gt_mean' factor and 'none');
  4. clamp the prediction to [min_depth, max_depth];
  5. `compute_errors` on the masked pixels; the set's figure is the mean over images.
`evaluate_depth_map` runs steps 1-5 for one image.

`compute_errors` is SfMLearner's `compute_errors` (kitti_eval/depth_evaluation_utils.py), with
each delta threshold computed on its own: the indoor paper's tables show one value for all three
deltas in every row, an artefact this code must not repeat.
"""

from __future__ import annotations

from typing import Dict, Optional, Sequence

import cv2
import numpy as np

METRIC_NAMES = ('abs_rel', 'sq_rel', 'rmse', 'rmse_log', 'a1', 'a2', 'a3')
"""Keys of compute_errors' dict, SfMLearner's order."""

DELTA_THRESHOLDS = (1.25, 1.25 ** 2, 1.25 ** 3)
"""Thresholds of a1, a2, a3 on max(gt / pred, pred / gt)."""


class EvaluationError(ValueError):
  """Inputs the metrics cannot be computed on (the message names the value and the fix)."""


def compute_errors(gt: np.ndarray, pred: np.ndarray) -> Dict[str, float]:
  """SfMLearner's depth errors over already-masked, already-scaled depths.

  abs_rel = mean(|g - p| / g), sq_rel = mean((g - p)^2 / g), rmse = sqrt(mean((g - p)^2)),
  rmse_log = sqrt(mean((ln g - ln p)^2)), and a1, a2, a3 = the fraction of pixels with
  max(g / p, p / g) below 1.25, 1.25^2 and 1.25^3 respectively. Computed in float64.

  Args:
    gt: float [N], metres, > 0 (the valid ground-truth pixels).
    pred: float [N], metres, > 0 (the scaled, clamped prediction at those pixels).

  Returns:
    {'abs_rel', 'sq_rel', 'rmse', 'rmse_log', 'a1', 'a2', 'a3'}: Python floats.

  Raises:
    EvaluationError: shapes differ, N is 0, or a value is not finite and > 0.
  """
  gt = np.asarray(gt, dtype=np.float64)
  pred = np.asarray(pred, dtype=np.float64)
  if gt.ndim != 1 or gt.shape != pred.shape:
    raise EvaluationError(f'compute_errors needs two 1-D arrays of one length (the masked '
                          f'pixels), got gt {gt.shape} and pred {pred.shape}')
  if gt.size == 0:
    raise EvaluationError('compute_errors got no pixels: the valid mask is empty')
  for name, values in (('gt', gt), ('pred', pred)):
    if not np.all(np.isfinite(values) & (values > 0)):
      raise EvaluationError(f'compute_errors: {name} must be finite and > 0 everywhere '
                            '(mask the ground truth and clamp the prediction first)')
  ratio = np.maximum(gt / pred, pred / gt)
  diff = gt - pred
  errors = {
      'abs_rel': np.mean(np.abs(diff) / gt),
      'sq_rel': np.mean(diff ** 2 / gt),
      'rmse': np.sqrt(np.mean(diff ** 2)),
      'rmse_log': np.sqrt(np.mean((np.log(gt) - np.log(pred)) ** 2)),
  }
  for key, threshold in zip(('a1', 'a2', 'a3'), DELTA_THRESHOLDS):
    errors[key] = np.mean(ratio < threshold)
  return {key: float(errors[key]) for key in METRIC_NAMES}


def median_scaling_factor(gt: np.ndarray, pred: np.ndarray) -> float:
  """Per-image median scaling: median(gt) / median(pred) over the valid pixels.

  Args:
    gt: float [N], metres, the valid ground-truth pixels.
    pred: float [N], the (unscaled) prediction at those pixels, > 0.

  Returns:
    The factor that gives the prediction the ground truth's median.

  Raises:
    EvaluationError: no pixels, or a non-positive prediction median.
  """
  gt = np.asarray(gt, dtype=np.float64)
  pred = np.asarray(pred, dtype=np.float64)
  if gt.size == 0 or gt.shape != pred.shape:
    raise EvaluationError(f'median scaling needs equal, non-empty pixel sets, got gt '
                          f'{gt.shape} and pred {pred.shape}')
  pred_median = float(np.median(pred))
  if not pred_median > 0:
    raise EvaluationError(f'median scaling: the prediction median is {pred_median}, not > 0')
  return float(np.median(gt)) / pred_median


def valid_mask(gt: np.ndarray, min_depth: float, max_depth: float) -> np.ndarray:
  """Ground-truth pixels inside the depth range: min_depth < gt < max_depth (SfMLearner's strict
  inequalities; with min_depth > 0 this also drops the zeros that mean "no reading").

  Args:
    gt: float [H, W], metres.
    min_depth: metres, > 0.
    max_depth: metres.

  Returns:
    bool [H, W].
  """
  gt = np.asarray(gt)
  with np.errstate(invalid='ignore'):
    return np.isfinite(gt) & (gt > min_depth) & (gt < max_depth)


def resize_prediction(pred: np.ndarray, height: int, width: int) -> np.ndarray:
  """Resizes a predicted depth map to the ground truth's resolution (protocol step 1).

  Bilinear (cv2.INTER_LINEAR, half-pixel centres, as SfMLearner's evaluation): adequate for the
  smooth predicted depth. A different aspect ratio is expected and fine (the paper's 320x192
  predictions of 640x480 frames): gen_data resized each axis on its own, and so does this.

  Args:
    pred: float [h, w], metres.
    height: ground-truth height H.
    width: ground-truth width W.

  Returns:
    float32 [H, W].
  """
  pred = np.asarray(pred, dtype=np.float32)
  if pred.ndim != 2:
    raise EvaluationError(f'resize_prediction expects [h, w], got shape {pred.shape}')
  if pred.shape == (height, width):
    return pred
  return cv2.resize(pred, (int(width), int(height)), interpolation=cv2.INTER_LINEAR)


def evaluate_depth_map(gt: np.ndarray, pred: np.ndarray, min_depth: float, max_depth: float,
                       scale: Optional[float] = None) -> Dict[str, float]:
  """Protocol steps 1-5 for one image.

  Args:
    gt: float [H, W], metres; 0 = no reading.
    pred: float [h, w], metres, finite and > 0, at any resolution.
    min_depth: metres: mask and clamp range.
    max_depth: metres.
    scale: the factor to apply, or None for per-image median scaling.

  Returns:
    compute_errors' dict plus 'scale' (the factor used) and 'valid_pixels'.

  Raises:
    EvaluationError: an empty valid mask or a non-positive prediction median.
  """
  gt = np.asarray(gt, dtype=np.float32)
  pred = resize_prediction(pred, gt.shape[0], gt.shape[1])
  mask = valid_mask(gt, min_depth, max_depth)
  if not mask.any():
    raise EvaluationError(f'no ground-truth pixel lies in ({min_depth}, {max_depth}) m')
  gt_valid = gt[mask]
  pred_valid = pred[mask].astype(np.float64)
  factor = median_scaling_factor(gt_valid, pred_valid) if scale is None else float(scale)
  pred_valid = np.clip(pred_valid * factor, min_depth, max_depth)
  errors = compute_errors(gt_valid, pred_valid)
  errors['scale'] = factor
  errors['valid_pixels'] = int(mask.sum())
  return errors


def mean_errors(per_image: Sequence[Dict[str, float]]) -> Dict[str, float]:
  """The set's figures: each metric averaged over images (NaN for an empty set).

  Args:
    per_image: compute_errors dicts, one per image.

  Returns:
    {metric: mean} for METRIC_NAMES.
  """
  if not per_image:
    return {key: float('nan') for key in METRIC_NAMES}
  return {key: float(np.mean([errors[key] for errors in per_image])) for key in METRIC_NAMES}
