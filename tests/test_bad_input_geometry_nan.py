"""Issue 12: no silent wrong results from NaN/Inf geometry or diverged weights.

Bad intrinsics (a flag or a `_cam.txt`) are refused where they are read; a non-finite loss term
or gradient stops training before the optimizer applies it, and no checkpoint with a NaN/Inf
variable is saved, exported or resumed from; inference programs refuse non-finite depth.
All runs are tiny (64x32, a few steps) on the session's synthetic data.
"""

import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
import tensorflow as tf

from gen_data.common import GenDataError
from tests.conftest import REPO_ROOT
from tests.gen_data import fakes
from tests.test_ensemble import fake_member_dir
from tests.test_train import make_experiment
from vid2depth_indoor import checkpoints
from vid2depth_indoor import config as config_lib
from vid2depth_indoor import model as model_lib
from vid2depth_indoor import train_lib
from vid2depth_indoor.data import format as data_format
from vid2depth_indoor.data import reader
from vid2depth_indoor.geometry import intrinsics as intrinsics_lib


def run_program(name, *args):
  return subprocess.run([sys.executable, str(REPO_ROOT / name), *map(str, args)],
                        capture_output=True, text=True, timeout=600, cwd=REPO_ROOT,
                        env=dict(os.environ, PYTHONPATH=''))


def one_line_error(result):
  """The program failed with exactly one `error:` line and no traceback; that line."""
  assert result.returncode != 0, result.stdout[-2000:]
  assert 'Traceback' not in result.stderr, result.stderr[-3000:]
  errors = [line for line in result.stderr.splitlines() if 'error' in line]
  assert len(errors) == 1, result.stderr[-3000:]
  return errors[0]


# ----------------------------------------------------------------------------------------------
# 1. Intrinsics are checked where they are read.


def test_gen_data_refuses_nan_intrinsics_flag(tmp_path):
  seq = fakes.write_sequence(tmp_path / 'seq', 12)
  result = run_program('gen_data/gen_data.py', f'--dataset_dir={seq}',
                       f'--data_dir={tmp_path / "out"}', '--intrinsics=nan,50,32,24',
                       '--img_width=32', '--img_height=16')
  line = one_line_error(result)
  assert '--intrinsics' in line and 'non-finite' in line and 'fx,fy,cx,cy' in line
  assert not (tmp_path / 'out').exists()


@pytest.mark.parametrize('intrinsics, needle', [('50,-50,32,24', 'focal lengths must be positive'),
                                                ('50,50,32,inf', 'non-finite'),
                                                ('50,50,500,24', 'principal point')])
def test_gen_data_refuses_bad_intrinsics(tmp_path, intrinsics, needle):
  seq = fakes.write_sequence(tmp_path / 'seq', 12)
  with pytest.raises(GenDataError, match=needle) as info:
    fakes.generate(seq, tmp_path / 'out', intrinsics=intrinsics)
  assert f'--intrinsics={intrinsics!r}' in str(info.value)
  assert not (tmp_path / 'out' / data_format.TRAIN_LIST_NAME).exists()


@pytest.mark.parametrize('line, needle', [
    ('nan,0.,32.,0.,50.,16.,0.,0.,1.', 'non-finite'),
    ('-50.,0.,32.,0.,50.,16.,0.,0.,1.', 'focal lengths must be positive'),
    ('50.,0.,100.,0.,50.,16.,0.,0.,1.', 'principal point')])
def test_reader_refuses_bad_cam_file_naming_it(synthetic_data_dir, tmp_path, line, needle):
  data_dir = tmp_path / 'data'
  shutil.copytree(synthetic_data_dir, data_dir)
  folder, frame_id = (data_dir / data_format.TRAIN_LIST_NAME).read_text().split('\n')[0].split()
  cam = data_format.snippet_paths(str(data_dir), folder, frame_id)[1]
  with open(cam, 'w') as f:
    f.write(line)
  config = config_lib.DataConfig(data_dir=str(data_dir), img_height=32, img_width=64)
  with pytest.raises(reader.DataError) as info:
    reader.load_examples(config)
  message = str(info.value)
  assert cam in message and needle in message and 'gen_data' in message
  assert '\n' not in message


# ----------------------------------------------------------------------------------------------
# 2. The training guard covers gradients and variables.


def nan_intrinsics_batch(batch_size=2, height=32, width=64, nan=True):
  """Smooth random frames; K with fx = NaN (the issue's --intrinsics=nan,...) unless nan=False."""
  rng = np.random.default_rng(0)
  small = rng.uniform(0, 1, (batch_size, height // 8, width // 8, 9)).astype(np.float32)
  stack = tf.clip_by_value(tf.image.resize(small, [height, width]), 0, 1)
  k = data_format.intrinsics_matrix(np.nan if nan else 0.8 * width, 1.1 * height, width / 2,
                                    height / 2)
  k = tf.constant(np.tile(k[None], [batch_size, 1, 1]).astype(np.float32))
  pyramid = intrinsics_lib.intrinsics_pyramid(k, config_lib.NUM_SCALES)
  return {'image_stack': stack, 'intrinsics': pyramid,
          'intrinsics_inv': intrinsics_lib.invert_intrinsics(pyramid)}


def test_train_step_applies_no_update_when_a_gradient_is_not_finite(synthetic_data_dir, tmp_path):
  experiment = make_experiment(synthetic_data_dir, tmp_path / 'run')
  model = train_lib.build_model(experiment)
  optimizer = model_lib.make_optimizer(experiment.train)
  model.compile(optimizer=optimizer)
  optimizer.build(model.trainable_variables)
  before = [np.array(v) for v in model.trainable_variables]
  moments = [np.array(v) for v in optimizer.variables]
  step = tf.function(model.train_step)
  terms, _, _, gradients_finite = step(nan_intrinsics_batch())
  assert not np.all(gradients_finite.numpy()) or not all(
      np.isfinite(float(v)) for v in terms.values())
  assert int(optimizer.iterations.numpy()) == 0
  for v, old in zip(model.trainable_variables, before):
    np.testing.assert_array_equal(np.array(v), old, err_msg=v.path)
  for v, old in zip(optimizer.variables, moments):
    np.testing.assert_array_equal(np.array(v), old, err_msg=v.path)
  # A finite batch through the same traced step is applied.
  terms, _, _, gradients_finite = step(nan_intrinsics_batch(nan=False))
  assert np.all(gradients_finite.numpy()) and all(np.isfinite(float(v)) for v in terms.values())
  assert int(optimizer.iterations.numpy()) == 1


@pytest.fixture(scope='module')
def diverged_run(synthetic_data_dir, module_tmp):
  """A run whose gradients become NaN at step 3 while every loss term stays finite.

  Returns (checkpoint dir, experiment, the TrainingDivergedError message).
  """
  run_dir = module_tmp('diverged') / 'run'
  original = model_lib.total_loss.compute_losses
  calls = tf.Variable(0.0)

  @tf.custom_gradient
  def nan_gradient_from_third_call(total):
    def grad(upstream):  # Forward unchanged; backward times NaN from the third call on.
      return upstream * tf.where(calls >= 3, tf.constant(np.nan), tf.constant(1.0))
    return tf.identity(total), grad

  def poisoned(*args, **kwargs):
    out = original(*args, **kwargs)
    calls.assign_add(1.0)
    return out._replace(total=nan_gradient_from_third_call(out.total))

  experiment = make_experiment(synthetic_data_dir, run_dir, train_steps=10, save_freq=1)
  with pytest.MonkeyPatch.context() as patch:
    patch.setattr(model_lib.total_loss, 'compute_losses', poisoned)
    with pytest.raises(train_lib.TrainingDivergedError) as info:
      train_lib.train(experiment, log=lambda _: None)
  return str(run_dir), experiment, str(info.value)


def test_nan_gradient_stops_before_update_naming_variable_and_last_finite_checkpoint(
    diverged_run):
  run_dir, _, message = diverged_run
  assert message.startswith('step 3: the gradient of ') and 'kernel' in message
  assert 'every loss term is finite' in message and '\n' not in message
  assert 'last finite checkpoint is ' + os.path.join(run_dir, 'model-2') in message
  latest = tf.train.latest_checkpoint(run_dir)
  assert latest.endswith('model-2')
  stored = tf.train.load_checkpoint(latest)
  assert int(stored.get_tensor('optimizer/_iterations/.ATTRIBUTES/VARIABLE_VALUE')) == 2
  for path in tf.train.get_checkpoint_state(run_dir).all_model_checkpoint_paths:
    assert checkpoints.first_non_finite_tensor(path) is None, path


def test_save_refuses_non_finite_variables(synthetic_data_dir, tmp_path):
  experiment = make_experiment(synthetic_data_dir, tmp_path / 'run')
  model = train_lib.build_model(experiment)
  optimizer = model_lib.make_optimizer(experiment.train)
  optimizer.build(model.trainable_variables)
  checkpoint = train_lib.make_checkpoint(model, optimizer, tf.Variable(0, dtype=tf.int64))
  manager = tf.train.CheckpointManager(checkpoint, str(tmp_path / 'run'), max_to_keep=5,
                                       checkpoint_name='model')
  verified = set()
  first = train_lib.save_finite(manager, 1, model, optimizer, verified)
  kernel = model.depth_net.trainable_variables[0]
  kernel.assign(tf.fill(kernel.shape, np.nan))
  with pytest.raises(train_lib.TrainingDivergedError) as info:
    train_lib.save_finite(manager, 2, model, optimizer, verified)
  assert repr(kernel.path) in str(info.value) and first in str(info.value)
  assert tf.train.latest_checkpoint(str(tmp_path / 'run')) == first


@pytest.fixture(scope='module')
def nan_checkpoint_dir(diverged_run, module_tmp):
  """diverged_run's directory plus model-3 with a NaN kernel (as the old code saved one)."""
  run_dir, experiment, _ = diverged_run
  directory = str(module_tmp('nan_ckpt') / 'run')
  shutil.copytree(run_dir, directory)
  experiment = config_lib.replace(
      experiment, train=config_lib.replace(experiment.train, checkpoint_dir=directory))
  model = train_lib.build_model(experiment)
  optimizer = model_lib.make_optimizer(experiment.train)
  optimizer.build(model.trainable_variables)
  step = tf.Variable(0, dtype=tf.int64)
  checkpoint = train_lib.make_checkpoint(model, optimizer, step)
  manager = tf.train.CheckpointManager(checkpoint, directory, max_to_keep=5,
                                       checkpoint_name='model')
  train_lib.restore_for_resume(checkpoint, model, manager.latest_checkpoint, lambda _: None)
  kernel = model.depth_net.trainable_variables[0]
  kernel.assign(tf.fill(kernel.shape, np.nan))
  step.assign(3)
  manager.save(checkpoint_number=3)
  return directory, experiment, kernel.path


def test_export_refuses_checkpoint_with_nan_variable(nan_checkpoint_dir, tmp_path):
  directory, _, _ = nan_checkpoint_dir
  line = one_line_error(run_program('vid2depth_indoor/export.py', f'--checkpoint_dir={directory}',
                                    f'--export_dir={tmp_path / "sm"}'))
  assert os.path.join(directory, 'model-3') in line and 'NaN/Inf' in line
  assert 'kernel' in line and os.path.join(directory, 'model-2') in line
  assert not (tmp_path / 'sm' / 'saved_model.pb').exists()


def test_resume_refuses_nan_checkpoint_naming_last_finite_one(nan_checkpoint_dir):
  directory, experiment, kernel_path = nan_checkpoint_dir
  with pytest.raises(train_lib.TrainingDivergedError) as info:
    train_lib.train(experiment, log=lambda _: None)
  message = str(info.value)
  assert message.startswith(os.path.join(directory, 'model-3'))
  assert 'last finite checkpoint is ' + os.path.join(directory, 'model-2') in message
  assert tf.train.latest_checkpoint(directory).endswith('model-3')  # Nothing new was saved.


# ----------------------------------------------------------------------------------------------
# 3. Inference refuses non-finite outputs.


@pytest.fixture(scope='module')
def nan_member_dir(module_tmp):
  """A SavedModel whose depth signature has a NaN variable (disparity NaN everywhere)."""
  return fake_member_dir(module_tmp('nan_member') / 'member', offset=float('nan'),
                         gain=0.5, slope=0.01)


def test_elwf_inference_fails_on_non_finite_depth(nan_member_dir, tmp_path):
  from PIL import Image  # pylint: disable=import-outside-toplevel
  folder = tmp_path / 'images'
  folder.mkdir()
  Image.fromarray(fakes.frame_image(0)).save(folder / 'frame_0.png')
  out = tmp_path / 'out'
  line = one_line_error(run_program('vid2depth_indoor/elwf_inference.py',
                                    f'--model_dirs={nan_member_dir}', f'--input={folder}',
                                    f'--output_dir={out}', '--filter=none', '--depth_png'))
  assert 'frame frame_0' in line and 'NaN/Inf' in line
  assert not (out / 'depth_png' / 'frame_0.png').exists()
  assert not (out / 'frame_0.npy').exists()


def test_stream_fails_on_non_finite_depth(nan_member_dir, tmp_path):
  cv2 = pytest.importorskip('cv2')
  path = str(tmp_path / 'input.avi')
  writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*'MJPG'), 15.0, (64, 32))
  for t in range(2):
    writer.write(np.full((32, 64, 3), 40 * t, np.uint8))
  writer.release()
  line = one_line_error(run_program('vid2depth_indoor/stream.py', f'--input={path}',
                                    f'--model_dirs={nan_member_dir}',
                                    f'--arrays_dir={tmp_path / "arrays"}', '--batch_size=1'))
  assert 'frame 000000' in line and 'NaN/Inf' in line
  assert not (tmp_path / 'arrays' / '000000.npy').exists()
