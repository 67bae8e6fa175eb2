"""Validation against ground truth while training (train.py --val_list / validation.py).

One tiny run (64x32, validation every 2 steps on 4 frames of the synthetic test list, one of them
with an unreadable depth PNG) serves most tests: steps 0 -> 2, stopped, then resumed 2 -> 4.
"""

import dataclasses
import os
import re
import sys

import numpy as np
import pytest
import tensorflow as tf

from tests.evaluation import fake_test_set
from tests.test_train import make_experiment
from vid2depth_indoor import checkpoints
from vid2depth_indoor import config as config_lib
from vid2depth_indoor import train_lib
from vid2depth_indoor import validation
from vid2depth_indoor.data import format as data_format
from vid2depth_indoor.evaluation import depth as depth_eval
from vid2depth_indoor.evaluation import rgbd

VAL_FRAMES = 4
LINE = re.compile(r'val step (\d+) \| AbsRel (\S+) \(constant (\S+)\) \| RMSE (\S+) \((\S+)\) \| '
                  r'd<1\.25 (\S+) \((\S+)\) \| best (\S+) at (\d+) \| (\d+) frames, \S+ s$')


def val_experiment(data_dir, run_dir, val_list, **overrides):
  train = dict(train_steps=4, summary_freq=100, save_freq=4, val_list=str(val_list), val_freq=2,
               val_max_frames=VAL_FRAMES)
  train.update(overrides)
  return make_experiment(data_dir, run_dir, **train)


def chosen_frames(val_list):
  """The frames validation should use, derived here independently of validation.py."""
  frames = [f for f in rgbd.load_test_frames(str(val_list))[1] if f.depth_path]
  picks = np.unique(np.round(np.linspace(0, len(frames) - 1, VAL_FRAMES)).astype(int))
  return [frames[i] for i in picks]


@pytest.fixture(scope='module')
def val_list(synthetic_data_dir, module_tmp):
  """The synthetic test list, with the depth PNG of one validation frame missing."""
  dataset_dir, lines = data_format.read_test_list(str(synthetic_data_dir / 'test.txt'))
  with_depth = [i for i, line in enumerate(lines) if line.depth_path]
  broken = with_depth[len(with_depth) - 1]  # The last frame is always chosen.
  lines[broken] = dataclasses.replace(lines[broken], depth_path='depth/missing.png')
  path = module_tmp('val_list') / 'test.txt'
  data_format.write_test_list(str(path), dataset_dir, lines)
  return path


@pytest.fixture(scope='module')
def val_run(synthetic_data_dir, val_list, module_tmp):
  """Steps 0 -> 2 (stopped there, as if interrupted), then a resumed run 2 -> 4."""
  run_dir = module_tmp('val_run') / 'run'
  first, resumed = [], []
  experiment = val_experiment(synthetic_data_dir, run_dir, val_list)
  train_lib.train(experiment, log=first.append, max_steps_this_run=2)
  first_history = validation.read_history(str(run_dir / validation.HISTORY_FILENAME))
  train_lib.train(experiment, log=resumed.append)
  tf.keras.backend.clear_session()
  return run_dir, first + resumed, experiment, resumed, first_history


def val_lines(logs):
  return [LINE.match(line) for line in logs if line.startswith('val step')]


@pytest.mark.slow  # val_run: two tiny trainings, over 30 s on 2 cores.
def test_console_line_per_validation_with_constant(val_run):
  logs = val_run[1]
  matches = val_lines(logs)
  assert all(matches), [l for l in logs if l.startswith('val step')]
  assert [int(m.group(1)) for m in matches] == [2, 4]
  # The constant's figures are the same on every line (scored once per run).
  assert len({(m.group(3), m.group(5), m.group(7)) for m in matches}) == 1
  assert all(int(m.group(10)) == VAL_FRAMES - 1 for m in matches)
  # The unreadable depth PNG is reported by the evaluation library, in one line per run.
  left_out = [l for l in val_run[3] if 'left out' in l]
  assert len(left_out) == 1 and 'missing_ground_truth 1' in left_out[0], left_out
  assert any(l.startswith(f'validating on {VAL_FRAMES} of the') for l in logs)


@pytest.mark.slow  # val_run: two tiny trainings, over 30 s on 2 cores.
def test_constant_equals_independent_evaluation(val_run, val_list):
  run_dir, logs = val_run[:2]
  summary, _ = depth_eval.evaluate_predictions(chosen_frames(val_list),
                                               depth_eval.ConstantPrediction(),
                                               config_lib.EvalConfig(), name='constant')
  assert summary.frames_used == VAL_FRAMES - 1
  history = validation.read_history(str(run_dir / validation.HISTORY_FILENAME))
  assert [row.step for row in history] == [2, 4]
  for row in history:
    for name, value in summary.errors.items():
      assert row.constant[name] == pytest.approx(value, rel=1e-5), name
  assert float(val_lines(logs)[0].group(3)) == pytest.approx(summary.errors['abs_rel'], abs=5e-4)


@pytest.mark.slow  # val_run: two tiny trainings, over 30 s on 2 cores.
def test_event_file_holds_val_scalars(val_run):
  run_dir = val_run[0]
  scalars = {}
  for name in os.listdir(run_dir):
    if name.startswith('events.out.tfevents'):
      for event in tf.compat.v1.train.summary_iterator(str(run_dir / name)):
        for value in event.summary.value:
          if value.tag.startswith('val/'):
            scalars[(value.tag, event.step)] = float(tf.make_ndarray(value.tensor))
  history = validation.read_history(str(run_dir / validation.HISTORY_FILENAME))
  for row in history:
    for tag, expected in (('val/abs_rel', row.errors['abs_rel']), ('val/rmse', row.errors['rmse']),
                          ('val/a1', row.errors['a1']),
                          ('val/constant_abs_rel', row.constant['abs_rel']),
                          ('val/constant_a1', row.constant['a1'])):
      assert scalars[(tag, row.step)] == pytest.approx(expected, rel=1e-5), (tag, row.step)


@pytest.mark.slow  # val_run: two tiny trainings, over 30 s on 2 cores.
def test_best_checkpoint_loads_and_scores_the_best_of_the_history(val_run, val_list):
  run_dir, _, experiment = val_run[:3]
  history = validation.read_history(str(run_dir / validation.HISTORY_FILENAME))
  best = validation.best_row(history)
  best_dir = run_dir / validation.BEST_DIRNAME
  model, loaded, path = checkpoints.load_trained_model(str(best_dir))
  assert path.endswith(f'model-{best.step}')
  assert loaded.data == experiment.data

  def depth_fn(image):
    unit = tf.cast(image[None], tf.float32) / 255.0
    return model.predict_depth(unit, training=False).numpy()[0, ..., 0]

  d = experiment.data
  summary, _ = depth_eval.evaluate_predictions(
      chosen_frames(val_list), depth_eval.image_predict_fn(depth_fn, d.img_height, d.img_width),
      config_lib.EvalConfig())
  assert summary.errors['abs_rel'] == pytest.approx(best.errors['abs_rel'], rel=1e-4)


@pytest.mark.slow  # val_run: two tiny trainings, over 30 s on 2 cores.
def test_learning_curve_is_a_png(val_run):
  pytest.importorskip('matplotlib')
  from PIL import Image
  path = val_run[0] / validation.CURVE_FILENAME
  with open(path, 'rb') as f:
    assert f.read(8) == b'\x89PNG\r\n\x1a\n'
  with Image.open(path) as image:
    image.verify()


@pytest.mark.slow  # val_run: two tiny trainings, over 30 s on 2 cores.
def test_resume_keeps_history_and_best(val_run):
  run_dir, _, _, resumed, first_history = val_run
  assert [row.step for row in first_history] == [2]
  assert any(l.startswith('resuming from') for l in resumed)
  first_best = first_history[0]
  assert any(f'best so far {first_best.errors["abs_rel"]:.3f} at step 2' in l for l in resumed)
  history = validation.read_history(str(run_dir / validation.HISTORY_FILENAME))
  assert [row.step for row in history] == [2, 4]
  assert history[0] == first_best
  best = validation.best_row(history)
  last = val_lines(resumed)[-1]
  assert int(last.group(1)) == 4
  assert (float(last.group(8)), int(last.group(9))) == (
      pytest.approx(best.errors['abs_rel'], abs=5e-4), best.step)
  assert tf.train.latest_checkpoint(str(run_dir / validation.BEST_DIRNAME)).endswith(
      f'model-{best.step}')


class _ConstantDepthModel(tf.Module):
  """Stands in for the trained model: depth 2 m everywhere (Validator needs predict_depth)."""

  def __init__(self):
    super().__init__()
    self.depth = tf.Variable(2.0)

  def predict_depth(self, image, training=False):
    assert training is False
    return tf.ones_like(image[..., :1]) * self.depth


def test_learning_curve_fallback_says_once_without_matplotlib(synthetic_data_dir, val_list,
                                                             tmp_path, monkeypatch):
  monkeypatch.setitem(sys.modules, 'matplotlib.figure', None)  # `import` now fails.
  experiment = val_experiment(synthetic_data_dir, tmp_path, val_list)
  d = experiment.data
  logs = []
  validator = validation.Validator(
      _ConstantDepthModel(),
      validation.load_validation_set(str(val_list), VAL_FRAMES, d.img_height, d.img_width),
      experiment, str(tmp_path), tf.summary.create_file_writer(str(tmp_path)),
      tf.Variable(0, dtype=tf.int64), logs.append)
  for step in (2, 4):
    row = validator.validate(step)
    # A constant prediction scores exactly the constant baseline.
    assert row.errors['abs_rel'] == pytest.approx(row.constant['abs_rel'], rel=1e-5)
  assert logs.count(validation.NO_MATPLOTLIB) == 1
  assert not (tmp_path / validation.CURVE_FILENAME).exists()
  assert len(validation.read_history(str(tmp_path / validation.HISTORY_FILENAME))) == 2


def _check_one_line_error(experiment, *expected):
  with pytest.raises(train_lib.TrainingError) as info:
    train_lib.train(experiment, log=lambda _: None)
  message = str(info.value)
  assert '\n' not in message
  for text in expected:
    assert text in message, message
  checkpoint_dir = experiment.train.checkpoint_dir
  assert not os.path.exists(checkpoint_dir) or tf.train.latest_checkpoint(checkpoint_dir) is None


def test_missing_val_list_is_one_line_error_before_training(synthetic_data_dir, tmp_path):
  missing = tmp_path / 'nowhere' / 'test.txt'
  _check_one_line_error(val_experiment(synthetic_data_dir, tmp_path / 'run', missing),
                        str(missing), 'no such file', '--val_list')


def test_val_list_without_depth_is_one_line_error(synthetic_data_dir, tmp_path):
  fake = fake_test_set.write(str(tmp_path / 'fake'))
  _, lines = data_format.read_test_list(fake.test_list)
  no_depth = tmp_path / 'no_depth.txt'
  data_format.write_test_list(str(no_depth), fake.dataset_dir,
                              [line for line in lines if line.depth_path is None])
  _check_one_line_error(val_experiment(synthetic_data_dir, tmp_path / 'run', no_depth),
                        str(no_depth), 'ground-truth depth')


def test_spread_evenly():
  assert validation.spread_evenly(15, 4) == [0, 5, 9, 14]
  assert validation.spread_evenly(3, 8) == [0, 1, 2]
  assert validation.spread_evenly(5, 0) == [0, 1, 2, 3, 4]
  assert validation.spread_evenly(5, 1) == [2]
