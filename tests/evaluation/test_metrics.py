"""Depth metrics and the per-image protocol steps against hand-computed values."""

import math

import numpy as np
import pytest

from vid2depth_indoor.evaluation import metrics

# Ratios max(g/p, p/g) = 1, 2, 1.25, 1.7: below 1.25 only the first (1.25 is not < 1.25), below
# 1.25^2 = 1.5625 also 1.25, below 1.25^3 = 1.953 also 1.7: a1, a2, a3 = 1/4, 2/4, 3/4 differ.
GT = np.array([1.0, 2.0, 4.0, 1.0])
PRED = np.array([1.0, 1.0, 5.0, 1.7])


def test_compute_errors_by_hand():
  errors = metrics.compute_errors(GT, PRED)
  assert list(errors) == list(metrics.METRIC_NAMES)
  assert errors['abs_rel'] == pytest.approx((0 + 0.5 + 0.25 + 0.7) / 4)
  assert errors['sq_rel'] == pytest.approx((0 + 0.5 + 0.25 + 0.49) / 4)
  assert errors['rmse'] == pytest.approx(math.sqrt((0 + 1 + 1 + 0.49) / 4))
  logs = [0.0, math.log(2.0) ** 2, math.log(1.25) ** 2, math.log(1.7) ** 2]
  assert errors['rmse_log'] == pytest.approx(math.sqrt(sum(logs) / 4))
  # Each delta on its own threshold (the paper's tables repeat one value; we must not).
  assert (errors['a1'], errors['a2'], errors['a3']) == (0.25, 0.5, 0.75)


def test_compute_errors_perfect_prediction():
  errors = metrics.compute_errors(GT, GT)
  assert errors['abs_rel'] == errors['rmse'] == errors['rmse_log'] == 0.0
  assert errors['a1'] == errors['a2'] == errors['a3'] == 1.0


def test_compute_errors_rejects_bad_input():
  with pytest.raises(metrics.EvaluationError, match='empty'):
    metrics.compute_errors(np.array([]), np.array([]))
  with pytest.raises(metrics.EvaluationError, match='one length'):
    metrics.compute_errors(GT, PRED[:3])
  with pytest.raises(metrics.EvaluationError, match='finite and > 0'):
    metrics.compute_errors(GT, np.array([1.0, np.nan, 1.0, 1.0]))
  with pytest.raises(metrics.EvaluationError, match='finite and > 0'):
    metrics.compute_errors(np.array([0.0, 1.0, 1.0, 1.0]), PRED)


def test_median_scaling_factor():
  assert metrics.median_scaling_factor([1.0, 2.0, 3.0], [2.0, 4.0, 6.0]) == pytest.approx(0.5)
  # Even counts: numpy's median (mean of the two middle values) on both sides.
  assert metrics.median_scaling_factor([1.0, 3.0], [1.0, 1.0]) == pytest.approx(2.0)
  with pytest.raises(metrics.EvaluationError, match='not > 0'):
    metrics.median_scaling_factor([1.0, 2.0], [0.0, 0.0])


def test_valid_mask_excludes_zeros_and_out_of_range():
  gt = np.array([[0.0, 0.05, 0.1, 0.5], [9.9, 10.0, 12.0, np.nan]])
  expected = np.array([[False, False, False, True], [True, False, False, False]])
  np.testing.assert_array_equal(metrics.valid_mask(gt, 0.1, 10.0), expected)


def test_resize_prediction():
  pred = np.array([[1.0, 2.0], [3.0, 4.0]], np.float32)
  out = metrics.resize_prediction(pred, 4, 6)
  assert out.shape == (4, 6) and out.dtype == np.float32
  # Half-pixel-centre bilinear keeps the corner values and the mean of a linear ramp.
  assert out[0, 0] == 1.0 and out[-1, -1] == 4.0
  assert out.mean() == pytest.approx(2.5)
  np.testing.assert_array_equal(metrics.resize_prediction(np.full((3, 5), 7.0), 9, 2),
                                np.full((9, 2), 7.0, np.float32))


def test_evaluate_depth_map_mask_scale_clamp():
  # Valid pixels: 1.0 and 3.0 (0 = no reading, 0.05 and 12 out of range). The prediction is
  # garbage exactly at the invalid pixels, which must not matter.
  gt = np.array([[0.0, 1.0], [3.0, 12.0], [0.05, 3.0]], np.float32)
  pred = np.array([[1e6, 2.0], [2.0, 1e-6], [1e6, 6.0]], np.float32)
  result = metrics.evaluate_depth_map(gt, pred, 0.1, 10.0)
  # Median scaling: median(gt) = 3, median(pred) = 2 -> factor 1.5 -> pred 3, 3, 9.
  assert result['scale'] == pytest.approx(1.5)
  assert result['valid_pixels'] == 3
  expected = metrics.compute_errors(np.array([1.0, 3.0, 3.0]), np.array([3.0, 3.0, 9.0]))
  for key in metrics.METRIC_NAMES:
    assert result[key] == pytest.approx(expected[key])


def test_evaluate_depth_map_clamps_after_scaling():
  gt = np.array([[2.0, 4.0]], np.float32)
  pred = np.array([[100.0, 0.001]], np.float32)
  result = metrics.evaluate_depth_map(gt, pred, 0.5, 10.0, scale=1.0)
  expected = metrics.compute_errors(np.array([2.0, 4.0]), np.array([10.0, 0.5]))
  assert result['abs_rel'] == pytest.approx(expected['abs_rel'])


def test_evaluate_depth_map_resizes_to_ground_truth():
  gt = np.full((4, 6), 2.0, np.float32)
  result = metrics.evaluate_depth_map(gt, np.full((2, 3), 0.5, np.float32), 0.1, 10.0)
  assert result['scale'] == pytest.approx(4.0) and result['abs_rel'] == pytest.approx(0.0)
  assert result['valid_pixels'] == 24


def test_evaluate_depth_map_empty_mask():
  with pytest.raises(metrics.EvaluationError, match='no ground-truth pixel'):
    metrics.evaluate_depth_map(np.zeros((2, 2)), np.ones((2, 2)), 0.1, 10.0)


def test_mean_errors_averages_per_image():
  a = dict.fromkeys(metrics.METRIC_NAMES, 1.0)
  b = dict.fromkeys(metrics.METRIC_NAMES, 3.0)
  assert metrics.mean_errors([a, b]) == dict.fromkeys(metrics.METRIC_NAMES, 2.0)
  assert all(math.isnan(v) for v in metrics.mean_errors([]).values())
