"""Issue 32, items 6 and 7: ground truth that cannot be scored is skipped with its real reason,
and a test list is checked against the sequence it is evaluated on.

On the fake test set (tests/evaluation/fake_test_set.py: colour frames and depth maps 12x8).
"""

import os

import numpy as np
import pytest
from PIL import Image

from tests.evaluation import fake_test_set
from tests.evaluation.test_evaluate_app import run_app
from vid2depth_indoor.config import EvalConfig
from vid2depth_indoor.data.format import FormatError
from vid2depth_indoor.evaluation import depth, rgbd

CONFIG = EvalConfig.for_dataset('tum')


@pytest.fixture()
def fake(tmp_path):
  return fake_test_set.write(str(tmp_path / 'set'))


def _depth_png(fake, name):
  return os.path.join(fake.dataset_dir, 'depth', f'{name}.png')


def _rows(fake, source=None):
  frames = rgbd.load_test_frames(fake.test_list)[1]
  summary, rows = depth.evaluate_predictions(frames, source or fake.pred_dir, CONFIG, 'model')
  return summary, {row.timestamp: row for row in rows}


def test_truncated_ground_truth_is_unreadable_not_missing(fake):
  with open(_depth_png(fake, 't0'), 'rb') as f:
    head = f.read(80)  # The PNG header and part of the image data.
  with open(_depth_png(fake, 't0'), 'wb') as f:
    f.write(head)
  os.remove(_depth_png(fake, 't1'))
  summary, rows = _rows(fake)
  assert rows['t0'].status == depth.STATUS_UNREADABLE_GROUND_TRUTH == 'unreadable_ground_truth'
  assert _depth_png(fake, 't0') in rows['t0'].detail
  assert rows['t1'].status == depth.STATUS_MISSING_GROUND_TRUTH
  assert 'no such depth PNG' in rows['t1'].detail
  assert rows['t7'].status == depth.STATUS_MISSING_GROUND_TRUTH  # No depth in the list.
  assert summary.skipped['unreadable_ground_truth'] == 1
  assert summary.skipped['missing_ground_truth'] == 2


def test_ground_truth_of_another_size_than_its_colour_frame_is_skipped(fake):
  Image.fromarray(np.full((4, 6), 10000, np.uint16)).save(_depth_png(fake, 't2'))
  summary, rows = _rows(fake)
  assert rows['t2'].status == depth.STATUS_GROUND_TRUTH_SIZE == 'ground_truth_size_mismatch'
  assert '6x4' in rows['t2'].detail and '12x8' in rows['t2'].detail
  assert summary.skipped['ground_truth_size_mismatch'] == 1 and summary.frames_used == 2
  baseline, _ = depth.evaluate_constant_baseline(rgbd.load_test_frames(fake.test_list)[1],
                                                 CONFIG)
  assert baseline.skipped.get('ground_truth_size_mismatch') == 1
  # evaluate.py counts it among the skipped frames, with its reason, and still scores the rest.
  result = run_app([f'--test_list={fake.test_list}', f'--predictions=ours={fake.pred_dir}'])
  assert result.returncode == 0, result.stderr
  assert 'ground_truth_size_mismatch: 1' in result.stdout


def test_list_of_another_sequence_is_refused(fake, tmp_path):
  other = tmp_path / 'other'
  (other / 'rgb').mkdir(parents=True)
  Image.fromarray(np.zeros((8, 12, 3), np.uint8)).save(other / 'rgb' / 'x.png')
  with pytest.raises(FormatError) as refused:
    rgbd.load_test_frames(fake.test_list, str(other))
  message = str(refused.value)
  assert f'its 9 frames are not in the sequence {other}' in message
  assert f'made from {fake.dataset_dir}' in message and '\n' not in message
  # A sequence emptied where the list says it is: rerun gen_data, or point at its new place.
  for folder in ('rgb', 'depth'):
    for name in os.listdir(os.path.join(fake.dataset_dir, folder)):
      os.remove(os.path.join(fake.dataset_dir, folder, name))
  with pytest.raises(FormatError, match='rerun gen_data on the sequence'):
    rgbd.load_test_frames(fake.test_list)


def test_some_frames_missing_are_still_skipped_one_by_one(fake):
  os.remove(os.path.join(fake.dataset_dir, 'rgb', 't0.png'))
  os.remove(_depth_png(fake, 't0'))
  _, rows = _rows(fake)  # Not a list of another sequence: that frame alone is skipped.
  assert rows['t0'].status == depth.STATUS_MISSING_GROUND_TRUTH
  assert rows['t1'].status == 'ok'


def test_zero_frames_evaluated_exits_non_zero(fake, tmp_path):
  others = tmp_path / 'others'
  others.mkdir()
  for name in ('u0', 'u1'):
    np.save(others / f'{name}.npy', np.ones(fake_test_set.PRED_SHAPE, np.float32))
  result = run_app([f'--test_list={fake.test_list}', f'--predictions=ours={others}'])
  assert result.returncode == 1, result.stdout
  line = result.stderr.strip().splitlines()[-1]
  assert 'ours: 0 of 9 frames evaluated' in line and 'another sequence' in line
  assert 'Traceback' not in result.stderr
  # The tables are still printed first.
  assert any(ln.startswith('ours ') for ln in result.stdout.splitlines())
