"""evaluate_predictions on a tiny fake test set: bad frames reported and counted, never averaged."""

import csv
import math

import numpy as np
import pytest

from tests.evaluation import fake_test_set
from vid2depth_indoor.config import EvalConfig
from vid2depth_indoor.evaluation import depth, metrics, rgbd, tables

CONFIG = EvalConfig.for_dataset('tum')


@pytest.fixture()
def fake(tmp_path):
  return fake_test_set.write(str(tmp_path))


@pytest.fixture()
def frames(fake):
  return rgbd.load_test_frames(fake.test_list)[1]


def hand_errors(gt: np.ndarray, pred: np.ndarray, scale=None):
  """Independent re-derivation of one frame: resize, mask, scale, clamp, errors."""
  pred = metrics.resize_prediction(pred, *gt.shape)
  mask = (gt > CONFIG.min_depth) & (gt < CONFIG.max_depth)
  g, p = gt[mask].astype(np.float64), pred[mask].astype(np.float64)
  factor = np.median(g) / np.median(p) if scale is None else scale
  return metrics.compute_errors(g, np.clip(p * factor, CONFIG.min_depth, CONFIG.max_depth))


def test_bad_frames_are_reported_and_counted(fake, frames):
  summary, rows = depth.evaluate_predictions(frames, fake.pred_dir, CONFIG, 'model')
  assert {row.timestamp: row.status for row in rows} == fake_test_set.EXPECTED_STATUS
  assert summary.frames_used == 3 and summary.frames_skipped == 6
  assert summary.skipped == {s: 1 for s in fake_test_set.EXPECTED_STATUS.values() if s != 'ok'}
  for row in rows:
    assert (row.status == 'ok') == bool(row.errors)
    if row.status != 'ok':
      assert row.detail  # a reason for the reader
  # The averages are those of the good frames only.
  per_frame = [hand_errors(fake.gt[t], fake.pred[t]) for t in fake_test_set.GOOD]
  for key in metrics.METRIC_NAMES:
    assert summary.errors[key] == pytest.approx(np.mean([e[key] for e in per_frame]))


def test_size_mismatch_message_names_both_sizes(fake, frames):
  _, rows = depth.evaluate_predictions(frames, fake.pred_dir, CONFIG, 'model')
  row = next(r for r in rows if r.timestamp == 't4')
  assert '12x8' in row.detail and '6x4' in row.detail


def test_expected_size_from_config(fake, frames):
  # Declaring the model resolution as 8x12 turns the 4x6 frames into mismatches instead.
  config = EvalConfig.for_dataset('tum', img_height=8, img_width=12)
  _, rows = depth.evaluate_predictions(frames, fake.pred_dir, config, 'model')
  statuses = {row.timestamp: row.status for row in rows}
  assert statuses['t0'] == 'size_mismatch' and statuses['t4'] == 'ok'


def test_mapping_and_callable_sources_agree_with_folder(fake, frames):
  from_dir, _ = depth.evaluate_predictions(frames, fake.pred_dir, CONFIG)
  from_map, _ = depth.evaluate_predictions(frames, fake.pred, CONFIG)
  calls = []

  def predict_fn(frame):
    calls.append(frame.timestamp)
    return fake.pred.get(frame.timestamp)

  from_fn, _ = depth.evaluate_predictions(frames, predict_fn, CONFIG)
  assert from_map.errors == from_dir.errors == from_fn.errors
  assert from_fn.frames_used == 3 and len(calls) == len(frames)


def test_scaling_none_and_gt_mean(fake, frames):
  none, _ = depth.evaluate_predictions(frames, fake.pred_dir, CONFIG, scaling='none')
  expected = [hand_errors(fake.gt[t], fake.pred[t], scale=1.0) for t in fake_test_set.GOOD]
  assert none.errors['abs_rel'] == pytest.approx(np.mean([e['abs_rel'] for e in expected]))

  gt_mean, rows = depth.evaluate_predictions(frames, fake.pred_dir, CONFIG, scaling='gt_mean')
  gt_medians, pred_medians = [], []
  for t in fake_test_set.GOOD:
    gt = fake.gt[t]
    mask = (gt > CONFIG.min_depth) & (gt < CONFIG.max_depth)
    gt_medians.append(np.median(gt[mask]))
    pred_medians.append(np.median(metrics.resize_prediction(fake.pred[t], *gt.shape)[mask]))
  factor = np.mean(gt_medians) / np.mean(pred_medians)
  assert gt_mean.global_scale == pytest.approx(factor)
  assert all(r.scale == pytest.approx(factor) for r in rows if r.status == 'ok')
  expected = [hand_errors(fake.gt[t], fake.pred[t], scale=factor) for t in fake_test_set.GOOD]
  assert gt_mean.errors['rmse'] == pytest.approx(np.mean([e['rmse'] for e in expected]))


def test_gt_mean_runs_a_predict_fn_once_per_frame(fake, frames):
  calls = []

  def predict_fn(frame):
    calls.append(frame.timestamp)
    return fake.pred.get(frame.timestamp)

  depth.evaluate_predictions(frames, predict_fn, CONFIG, scaling='gt_mean')
  good_calls = [t for t in calls if t in fake_test_set.GOOD]
  assert sorted(good_calls) == sorted(fake_test_set.GOOD)


def test_constant_baseline_is_the_per_image_median(fake, frames):
  summary, rows = depth.evaluate_constant_baseline(frames, EvalConfig.for_dataset(
      'tum', scaling='none'))
  assert summary.method == depth.CONSTANT_BASELINE_NAME and summary.scaling == 'median'
  usable = [t for t in fake.gt if t != 't6']
  assert summary.frames_used == len(usable)
  expected = []
  for t in usable:
    gt = fake.gt[t]
    g = gt[(gt > CONFIG.min_depth) & (gt < CONFIG.max_depth)].astype(np.float64)
    expected.append(metrics.compute_errors(g, np.full_like(g, np.median(g))))
  assert summary.errors['abs_rel'] == pytest.approx(np.mean([e['abs_rel'] for e in expected]))


def test_evaluate_methods_puts_the_baseline_first(fake, frames):
  summaries, rows = depth.evaluate_methods(frames, {'a': fake.pred_dir}, CONFIG)
  assert [s.method for s in summaries] == [depth.CONSTANT_BASELINE_NAME, 'a']
  assert len(rows) == 2 * len(frames)


def test_frame_csv(fake, frames, tmp_path):
  _, rows = depth.evaluate_predictions(frames, fake.pred_dir, CONFIG, 'model')
  path = str(tmp_path / 'out' / 'frames.csv')
  depth.write_frame_csv(path, rows)
  with open(path) as f:
    read = list(csv.DictReader(f))
  assert tuple(read[0]) == depth.CSV_COLUMNS
  assert [r['status'] for r in read] == list(fake_test_set.EXPECTED_STATUS.values())
  assert read[3]['abs_rel'] == '' and float(read[0]['abs_rel']) == pytest.approx(
      rows[0].errors['abs_rel'], abs=1e-6)


def test_depth_table_columns_and_rows(fake, frames):
  summaries, _ = depth.evaluate_methods(frames, {'model': fake.pred_dir}, CONFIG)
  text = tables.depth_table(summaries)
  lines = text.splitlines()
  header = lines[0].split()
  assert header[:8] == ['Method', 'RMSE', 'AbsRel', 'SqRel', 'RMSE(log)', 'd<1.25',
                        'd<1.25^2', 'd<1.25^3']
  assert lines[2].startswith(depth.CONSTANT_BASELINE_NAME)
  model = lines[3].split()
  assert model[0] == 'model' and model[-3:] == ['3', '/', '6']
  assert float(model[2]) == pytest.approx(summaries[1].errors['abs_rel'], abs=5e-4)
  markdown = tables.depth_table(summaries, markdown=True)
  assert markdown.splitlines()[0].startswith('| Method')
  assert 'missing_prediction: 1' in tables.skipped_note(summaries)


def test_depth_table_dataset_column(fake, frames):
  summaries, _ = depth.evaluate_methods(frames, {}, CONFIG)
  lines = tables.depth_table(summaries, dataset='TUM-freiburg3').splitlines()
  assert lines[0].split()[:3] == ['Method', 'Dataset', 'RMSE']
  assert 'TUM-freiburg3' in lines[2]


def test_image_predict_fn_resizes_the_colour_image(fake, frames):
  seen = []

  def depth_fn(image):
    seen.append((image.shape, image.dtype))
    return np.full(image.shape[:2] + (1,), 2.0, np.float32)

  summary, _ = depth.evaluate_predictions(frames, depth.image_predict_fn(depth_fn, 4, 6), CONFIG)
  assert seen[0] == ((4, 6, 3), np.uint8)
  assert summary.frames_used == 7  # every frame with valid ground truth


def test_table_shows_dash_for_a_method_without_frames():
  summary = depth.DepthSummary('empty', metrics.mean_errors([]), 0, 4, {'missing_prediction': 4},
                               'median')
  row = tables.depth_table([summary]).splitlines()[2].split()
  assert row[1:8] == ['-'] * 7 and math.isnan(summary.errors['rmse'])


def test_missing_prediction_folder_is_a_clear_error(tmp_path, frames):
  with pytest.raises(rgbd.FormatError, match='prediction folder not found'):
    depth.evaluate_predictions(frames, str(tmp_path / 'nope'), CONFIG)


def test_unreadable_prediction_file(fake, frames):
  with open(f'{fake.pred_dir}/t0.npy', 'w') as f:
    f.write('not numpy')
  _, rows = depth.evaluate_predictions(frames, fake.pred_dir, CONFIG)
  assert rows[0].status == 'unreadable_prediction' and 't0.npy' in rows[0].detail
