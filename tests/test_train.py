"""Training loop: steps, checkpoints, resume after a kill, NaN guard, precision, batch-norm mode.

All runs are tiny (64x32, batch 2, a few steps) on the session's synthetic gen_data output.
"""

import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import tensorflow as tf

from tests.conftest import REPO_ROOT, startup_line
from vid2depth_indoor import config as config_lib
from vid2depth_indoor import model as model_lib
from vid2depth_indoor import train_lib

# Keras 3 stores the optimizer's step counter as `_iterations`.
ITERATIONS_KEY = 'optimizer/_iterations/.ATTRIBUTES/VARIABLE_VALUE'


def make_experiment(data_dir, checkpoint_dir, **train_overrides):
  train = dict(checkpoint_dir=str(checkpoint_dir), train_steps=2, summary_freq=1, save_freq=2)
  train.update(train_overrides)
  return config_lib.ExperimentConfig(
      data=config_lib.DataConfig(data_dir=str(data_dir), img_height=32, img_width=64,
                                 batch_size=2),
      train=config_lib.TrainConfig(**train))


@pytest.fixture(scope='module')
def three_steps(synthetic_data_dir, module_tmp):
  """(experiment, result, log lines) of one 3-step run with batch-norm recalibration.

  Shared by the tests of what a finished run leaves behind (files, resume state, recalibrated
  statistics): each would otherwise trace its own train step, about 25 s each here.
  """
  logs = []
  experiment = make_experiment(synthetic_data_dir, module_tmp('three_steps') / 'run',
                               train_steps=3, save_freq=3, recalibrate_bn_steps=12)
  result = train_lib.train(experiment, log=logs.append)
  return experiment, result, logs


def test_three_steps_write_checkpoint_config_and_summaries(three_steps):
  experiment, result, logs = three_steps
  run_dir = experiment.train.checkpoint_dir
  assert (result.start_step, result.final_step) == (0, 3)
  assert result.last_checkpoint.endswith('model-3')
  assert tf.train.latest_checkpoint(run_dir) == result.last_checkpoint
  # The config beside the checkpoints reads back to the same experiment.
  assert config_lib.load_config(run_dir) == experiment
  assert any(name.startswith('events.out.tfevents') for name in os.listdir(run_dir))
  assert {'total', 'reconstr', 'ssim', 'smooth'} <= set(result.last_terms)
  assert all(np.isfinite(v) for v in result.last_terms.values())
  # Every loss term is weighted exactly once (the default weights, no ICP).
  w = experiment.loss
  t = result.last_terms
  expected = w.reconstr_weight * t['reconstr'] + w.ssim_weight * t['ssim'] + (
      w.smooth_weight * t['smooth'])
  assert t['total'] == pytest.approx(expected, rel=1e-5)
  assert any('step 3/3' in line and 'steps/s' in line and 'ETA' in line for line in logs)


def test_vid2depth_mode_trains_a_step(synthetic_data_dir, tmp_path):
  experiment = make_experiment(synthetic_data_dir, tmp_path / 'run', train_steps=1)
  experiment = config_lib.replace(
      experiment, loss=config_lib.LossConfig(loss_mode='vid2depth', smooth_weight=0.05))
  result = train_lib.train(experiment, log=lambda _: None)
  assert result.final_step == 1
  assert all(np.isfinite(v) for v in result.last_terms.values())


def test_zero_steps_with_cosine_decay_write_the_initial_checkpoint(synthetic_data_dir, tmp_path):
  """--train_steps=0 (a model as initialised, as paper_experiments' tests use) with the recipe's
  cosine decay: the step-0 checkpoint and its config, no error about the schedule's length."""
  experiment = make_experiment(synthetic_data_dir, tmp_path / 'run', train_steps=0,
                               learning_rate_decay='cosine')
  result = train_lib.train(experiment, log=lambda _: None)
  assert (result.start_step, result.final_step) == (0, 0)
  assert result.last_checkpoint.endswith('model-0')
  assert config_lib.load_config(str(tmp_path / 'run')) == experiment


def _optimizer_values(optimizer):
  return {v.path: np.array(v) for v in optimizer.variables}


def test_restore_for_resume_restores_step_weights_and_adam_moments(three_steps, tmp_path):
  experiment = three_steps[0]
  path = tf.train.latest_checkpoint(experiment.train.checkpoint_dir)
  stored = tf.train.load_checkpoint(path)
  names = stored.get_variable_to_shape_map()

  model = train_lib.build_model(experiment)
  optimizer = model_lib.make_optimizer(experiment.train)
  optimizer.build(model.trainable_variables)
  step = tf.Variable(0, dtype=tf.int64)
  checkpoint = train_lib.make_checkpoint(model, optimizer, step)
  train_lib.restore_for_resume(checkpoint, model, path, log=lambda _: None)
  assert int(step.numpy()) == 3
  assert int(optimizer.iterations.numpy()) == 3
  # Adam's moments come back exactly: writing the restored objects again gives the same tensors
  # under the same keys as the file they came from.
  again = tf.train.load_checkpoint(checkpoint.write(str(tmp_path / 'again')))
  optimizer_keys = [k for k in names if k.startswith('optimizer/') and 'VARIABLE_VALUE' in k]
  moments = [k for k in optimizer_keys if stored.get_tensor(k).dtype == np.float32]
  assert len(moments) >= 2 * len(model.trainable_variables)
  assert sum(float(np.abs(stored.get_tensor(k)).sum()) > 0 for k in moments) > len(moments) // 2
  for key in optimizer_keys + ['step/.ATTRIBUTES/VARIABLE_VALUE']:
    np.testing.assert_array_equal(again.get_tensor(key), stored.get_tensor(key), err_msg=key)
  kernel = model.depth_net.trainable_variables[0]
  assert np.abs(np.array(kernel)).sum() > 0


@pytest.mark.slow
def test_killed_run_resumes_at_last_saved_step(synthetic_data_dir, tmp_path):
  run_dir = tmp_path / 'run'
  cmd = [sys.executable, str(REPO_ROOT / 'vid2depth_indoor' / 'train.py'),
         f'--data_dir={synthetic_data_dir}', f'--checkpoint_dir={run_dir}', '--img_height=32',
         '--img_width=64', '--batch_size=2', '--summary_freq=1', '--save_freq=2',
         '--train_steps=100000']
  env = dict(os.environ, TF_CPP_MIN_LOG_LEVEL='2')
  proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
  try:
    deadline = time.time() + 600
    while time.time() < deadline:
      latest = tf.train.latest_checkpoint(str(run_dir)) if run_dir.exists() else None
      if latest and int(latest.rsplit('-', 1)[1]) >= 4:
        break
      assert proc.poll() is None, proc.stdout.read().decode()
      time.sleep(0.5)
    else:
      pytest.fail('no checkpoint at step >= 4 within 10 minutes')
  finally:
    proc.send_signal(signal.SIGKILL)  # No chance to save: only the files on disk survive.
    proc.wait()
  saved_path = tf.train.latest_checkpoint(str(run_dir))
  saved_step = int(saved_path.rsplit('-', 1)[1])
  saved_iterations = tf.train.load_checkpoint(saved_path).get_tensor(
      ITERATIONS_KEY)
  assert int(saved_iterations) == saved_step

  # The resumed run is stopped with SIGTERM (kill, Slurm, docker stop): it saves as Ctrl-C does.
  resumed = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                             text=True)
  lines = []
  for line in resumed.stdout:
    lines.append(line)
    if line.startswith(f'step {saved_step + 1}/'):
      resumed.send_signal(signal.SIGTERM)
      break
  output = ''.join(lines) + resumed.communicate(timeout=600)[0]
  # On a failure show where it went wrong, not only the tail (an abort's tail is its list of
  # extension modules).
  fatal = output.find('Fatal Python error')
  assert resumed.returncode == 130, output[max(0, fatal - 3000):fatal + 3000] if fatal >= 0 \
      else output[-3000:]
  # The signal is honoured between steps, not inside one: the stop comes after the step.
  assert 'SIGTERM: stopping after this step and saving a checkpoint' in output
  assert output.splitlines()[0] == startup_line('train', 64 * 32)
  assert f'resuming from {saved_path} at step {saved_step}' in output
  stopped = re.search(r'interrupted at step (\d+); saving a checkpoint', output)
  assert stopped and int(stopped.group(1)) > saved_step, output[-2000:]
  assert 'rerun the same command to resume' in output
  final_path = tf.train.latest_checkpoint(str(run_dir))
  assert final_path.endswith(f'model-{stopped.group(1)}')
  assert int(tf.train.load_checkpoint(final_path).get_tensor(ITERATIONS_KEY)) == int(
      stopped.group(1))


def test_nan_loss_stops_naming_step_and_term_and_keeps_last_checkpoint(
    synthetic_data_dir, tmp_path, monkeypatch):
  original = model_lib.total_loss.compute_losses
  calls = tf.Variable(0)

  def poisoned(*args, **kwargs):
    out = original(*args, **kwargs)
    calls.assign_add(1)
    nan = tf.where(calls >= 3, tf.constant(np.nan), tf.constant(0.0))
    terms = dict(out.terms, ssim=out.terms['ssim'] + nan)
    return out._replace(total=out.total + nan, terms=terms)

  monkeypatch.setattr(model_lib.total_loss, 'compute_losses', poisoned)
  experiment = make_experiment(synthetic_data_dir, tmp_path / 'run', train_steps=10, save_freq=1)
  with pytest.raises(train_lib.TrainingDivergedError) as info:
    train_lib.train(experiment, log=lambda _: None)
  message = str(info.value)
  assert 'step 3' in message and "'ssim'" in message and "'total'" in message
  assert 'model-2' in message
  assert tf.train.latest_checkpoint(str(tmp_path / 'run')).endswith('model-2')


def test_mixed_bfloat16_runs_networks_in_bf16_and_losses_in_float32(synthetic_data_dir,
                                                                    tmp_path):
  experiment = make_experiment(synthetic_data_dir, tmp_path / 'run', train_steps=2)
  experiment = config_lib.replace(experiment,
                                  model=config_lib.ModelConfig(precision='mixed_bfloat16'))
  result = train_lib.train(experiment, log=lambda _: None)
  assert all(np.isfinite(v) for v in result.last_terms.values())
  model = train_lib.build_model(experiment)
  convs = [l for l in model.depth_net._flatten_layers() if isinstance(l, tf.keras.layers.Conv2D)]
  assert convs and all(l.compute_dtype == 'bfloat16' for l in convs)
  assert all(v.dtype == tf.float32 for v in model.trainable_variables)
  outputs = model(tf.zeros([1, 32, 64, 9]), training=False)
  assert all(d.dtype == tf.float32 for frame in outputs.disparities for d in frame)
  assert outputs.egomotion.dtype == tf.float32
  # The policy is restored afterwards: nothing else in the process turns bfloat16.
  assert tf.keras.mixed_precision.global_policy().name == 'float32'


def test_batch_norm_recalibration_closes_train_inference_gap(three_steps):
  _, result, logs = three_steps
  before, after = result.batch_norm_gap_before, result.batch_norm_gap_after
  assert any(line.startswith('batch-norm recalibrated over 12 batches') for line in logs), logs
  print(f'train-mode vs inference-mode disparity gap: {before:.3f} before, {after:.3f} after')
  # After 3 steps at decay 0.999 the moving statistics are still near their initial (0, 1).
  assert before > 0.05
  assert after < 0.5 * before


def _run_train_cli(*args):
  return subprocess.run([sys.executable, '-m', 'vid2depth_indoor.train', *args],
                        capture_output=True, text=True, timeout=300,
                        env=dict(os.environ, TF_CPP_MIN_LOG_LEVEL='3'), cwd=REPO_ROOT)


# A missing train.txt and strips of another size than the flags are cases of
# tests/test_bad_input_matrix.py (refused before TensorFlow loads).


def test_cli_rejects_unsupported_size_and_unknown_flag(tmp_path):
  proc = _run_train_cli(f'--data_dir={tmp_path}', f'--checkpoint_dir={tmp_path}/c',
                        '--img_height=30')
  assert proc.returncode == 1 and 'divisible by 16' in proc.stderr
  proc = _run_train_cli(f'--data_dir={tmp_path}', f'--checkpoint_dir={tmp_path}/c',
                        '--no_such_flag=1')
  assert proc.returncode != 0 and 'no_such_flag' in proc.stderr


def test_flagfiles_parse_including_nested_flipped_ones(tmp_path):
  flagdir = REPO_ROOT / 'vid2depth_indoor' / 'flagfiles'
  names = sorted(p.name for p in flagdir.glob('*.flags'))
  assert {'tum_paper.flags', 'tum_paper_flipped.flags', 'tum_vid2depth.flags',
          'tum_vid2depth_flipped.flags', 'synthetic_demo.flags',
          'synthetic_demo_flipped.flags'} <= set(names)
  from vid2depth_indoor import app_flags
  paper = app_flags.expand_flagfiles(['x', f'--flagfile={flagdir / "tum_paper_flipped.flags"}'])
  assert '--flip_images' in paper and '--loss_mode=paper' in paper and '--icp_weight=0.1' in paper
  v2d = app_flags.expand_flagfiles(['x', f'--flagfile={flagdir / "tum_vid2depth.flags"}'])
  assert '--loss_mode=vid2depth' in v2d and '--smooth_weight=0.05' in v2d


def test_first_signal_asks_to_stop_between_steps_and_a_second_stops_at_once():
  code = ('import signal\n'
          'from vid2depth_indoor import train, train_lib\n'
          'assert not train_lib.STOP_REQUESTED.is_set()\n'
          'train._interrupt(signal.SIGTERM, None)\n'
          'assert train_lib.STOP_REQUESTED.is_set()\n'
          'try:\n'
          '  train._interrupt(signal.SIGINT, None)\n'
          '  raise SystemExit("the second signal did not interrupt")\n'
          'except KeyboardInterrupt:\n'
          '  print("second: interrupted")\n')
  result = subprocess.run([sys.executable, '-c', code], cwd=REPO_ROOT, capture_output=True,
                          text=True, timeout=300)
  assert result.returncode == 0, result.stderr[-2000:]
  assert 'second: interrupted' in result.stdout
  assert result.stderr.count('SIGTERM: stopping after this step and saving a checkpoint') == 1
