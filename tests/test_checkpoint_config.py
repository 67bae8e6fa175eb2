"""Issue 32, items 3, 4 and 8: checkpoints that know their size, one training per folder, the log.

3. Every checkpoint stores the config of its weights (checkpoints.config_variable). A resume or
   an export against a deleted config.json restores it from the checkpoint or refuses; against
   a config.json edited to another size it refuses, naming the field and both values; never a
   model at another size. Checkpoints written before (no stored config) still load, with a note.
4. A lock on --checkpoint_dir for the whole run (run_lock.py): a second train.py stops before
   TensorFlow loads with one line naming the holder's process id; a lock file left by a holder
   that died (kill -9) is recognised as stale and taken over; every exit path releases it.
8. The first step's progress line has no speed (it is not measured yet; no "nan steps/s"), and
   no "SEVERE STARVATION" line from tf.data reaches the log when a step takes over 10 s.

One 2-step run at 64x32 (the module fixture) serves items 3 and 8; the CLI runs are the
programs as users start them.
"""

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time

import pytest
import tensorflow as tf

from tests.conftest import REPO_ROOT
from tests.test_bad_input_matrix import check_one_line_error
from vid2depth_indoor import checkpoints
from vid2depth_indoor import config as config_lib
from vid2depth_indoor import run_lock
from vid2depth_indoor import train_lib

ENV = dict(os.environ, TF_CPP_MIN_LOG_LEVEL='2', CUDA_VISIBLE_DEVICES='')


def _cli(program, *args, timeout=600):
  return subprocess.run([sys.executable, str(REPO_ROOT / 'vid2depth_indoor' / program), *args],
                        capture_output=True, text=True, timeout=timeout, cwd=REPO_ROOT, env=ENV)


def _experiment(data_dir, checkpoint_dir, width=64, height=32, **train):
  train = dict(dict(checkpoint_dir=str(checkpoint_dir), train_steps=2, summary_freq=1,
                    save_freq=2), **train)
  return config_lib.ExperimentConfig(
      data=config_lib.DataConfig(data_dir=str(data_dir), img_height=height, img_width=width,
                                 batch_size=2),
      train=config_lib.TrainConfig(**train))


@pytest.fixture(scope='module')
def trained(synthetic_data_dir, module_tmp):
  """(run dir, log lines) of a 2-step 64x32 run that started over a stale lock file (the one a
  holder killed with -9 leaves: its pid, no lock held)."""
  run_dir = module_tmp('trained') / 'run'
  run_dir.mkdir(parents=True)
  (run_dir / run_lock.LOCK_FILENAME).write_text('pid 999999999\nhost elsewhere\n'
                                                'started 2026-01-01T00:00:00+00:00\n')
  logs = []
  train_lib.train(_experiment(synthetic_data_dir, run_dir), log=logs.append)
  return run_dir, logs


@pytest.fixture(scope='module')
def data_128x64(synthetic_sequence, module_tmp):
  """gen_data output of the synthetic sequence at 128x64 (a run at another size)."""
  from gen_data import pipeline  # pylint: disable=import-outside-toplevel
  from gen_data.common import Reporter  # pylint: disable=import-outside-toplevel
  out = module_tmp('data_128x64') / 'data'
  pipeline.generate(config_lib.GenDataConfig(dataset_dir=str(synthetic_sequence),
                                             data_dir=str(out), img_width=128, img_height=64,
                                             seq_length=3, sample_every=2, num_threads=1),
                    Reporter(quiet=True))
  return out


def _copy_run(run_dir, dst):
  shutil.copytree(run_dir, dst)
  return dst


def _edit_config(run_dir, **data):
  path = run_dir / 'config.json'
  config = json.loads(path.read_text())
  config['data'].update(data)
  path.write_text(json.dumps(config))


# ----------------------------------------------------------------------------------------------
# 3. The config inside the checkpoint.


def test_checkpoints_store_their_config(trained):
  run_dir, _ = trained
  latest = tf.train.latest_checkpoint(str(run_dir))
  stored = checkpoints.stored_config(latest)
  assert stored is not None, 'the checkpoint stores no config'
  assert config_lib.ExperimentConfig.from_dict(stored) == config_lib.load_config(str(run_dir))
  assert (stored['data']['img_width'], stored['data']['img_height']) == (64, 32)


def test_resume_without_config_json_at_another_size_is_refused(trained, data_128x64, tmp_path):
  run_dir = _copy_run(trained[0], tmp_path / 'run')
  (run_dir / 'config.json').unlink()
  before = sorted(os.listdir(run_dir))
  result = _cli('train.py', f'--data_dir={data_128x64}', f'--checkpoint_dir={run_dir}',
                '--img_width=128', '--img_height=64', '--batch_size=2', '--train_steps=4')
  line = check_one_line_error(result, [str(run_dir), 'img_height=32', 'img_height=64'])
  assert 'resuming' not in result.stdout, result.stdout
  # Nothing was trained or written: no checkpoint, no config.json at the new size, no lock left.
  assert sorted(os.listdir(run_dir)) == before, (line, sorted(os.listdir(run_dir)))


def test_resume_with_config_json_edited_to_another_size_is_refused(trained, data_128x64,
                                                                   tmp_path):
  run_dir = _copy_run(trained[0], tmp_path / 'run')
  _edit_config(run_dir, img_width=128, img_height=64)  # As the new run's flags.
  result = _cli('train.py', f'--data_dir={data_128x64}', f'--checkpoint_dir={run_dir}',
                '--img_width=128', '--img_height=64', '--batch_size=2', '--train_steps=4')
  check_one_line_error(result, [f'{run_dir}/config.json', 'img_height=64', 'img_height=32',
                                'img_width=128', 'img_width=64'])
  assert tf.train.latest_checkpoint(str(run_dir)).endswith('model-2')
  assert not (run_dir / run_lock.LOCK_FILENAME).exists()


def test_export_with_config_json_edited_to_another_size_is_refused(trained, tmp_path):
  run_dir = _copy_run(trained[0], tmp_path / 'run')
  _edit_config(run_dir, img_height=64)
  result = _cli('export.py', f'--checkpoint_dir={run_dir}', f'--export_dir={tmp_path}/sm')
  check_one_line_error(result, [f'{run_dir}/config.json', 'img_height=64', 'img_height=32'])
  assert not (tmp_path / 'sm').exists()


def test_export_without_config_json_uses_the_checkpoints_own(trained, tmp_path):
  run_dir = _copy_run(trained[0], tmp_path / 'run')
  (run_dir / 'config.json').unlink()
  result = _cli('export.py', f'--checkpoint_dir={run_dir}', f'--export_dir={tmp_path}/sm')
  assert result.returncode == 0, result.stderr[-3000:]
  assert f'has no config.json; using the config stored in {run_dir}/model-2' in result.stdout
  exported = config_lib.load_config(str(tmp_path / 'sm' / 'assets'))
  assert (exported.data.img_width, exported.data.img_height) == (64, 32)
  assert not (run_dir / 'config.json').exists()  # The input folder is left as it was.


def _old_style_checkpoint(directory, experiment, with_config_json=True):
  """A checkpoint as written before checkpoints stored their config (model and step only)."""
  model = checkpoints.build_model(experiment)
  step = tf.Variable(3, dtype=tf.int64)
  tf.train.CheckpointManager(tf.train.Checkpoint(model=model, step=step), str(directory),
                             max_to_keep=1, checkpoint_name='model').save(checkpoint_number=3)
  if with_config_json:
    config_lib.save_config(experiment, str(directory))
  return tf.train.latest_checkpoint(str(directory))


def test_old_checkpoints_without_a_stored_config_load_with_a_note(synthetic_data_dir, tmp_path):
  experiment = _experiment(synthetic_data_dir, tmp_path / 'old')
  path = _old_style_checkpoint(tmp_path / 'old', experiment)
  assert checkpoints.stored_config(path) is None
  logs = []
  _, loaded, restored = checkpoints.load_trained_model(str(tmp_path / 'old'), log=logs.append)
  assert restored == path and loaded == experiment
  assert any('stores no config' in line and 'config.json' in line for line in logs), logs
  # A resume is checked against config.json then (and refused at another size).
  train_lib.check_resume_config(experiment, str(tmp_path / 'old'), logs.append)
  other = _experiment(synthetic_data_dir, tmp_path / 'old', width=128, height=64)
  with pytest.raises(train_lib.TrainingError, match=r'img_height=32.*img_height=64'):
    train_lib.check_resume_config(other, str(tmp_path / 'old'), logs.append)
  # Without config.json nothing tells its size: refused, never guessed.
  (tmp_path / 'old' / 'config.json').unlink()
  for call in (lambda: checkpoints.load_trained_model(str(tmp_path / 'old')),
               lambda: train_lib.check_resume_config(experiment, str(tmp_path / 'old'),
                                                     logs.append)):
    with pytest.raises(train_lib.TrainingError, match='stores no config') as info:
      call()
    assert 'put back the config.json' in str(info.value)


# ----------------------------------------------------------------------------------------------
# 4. One training per checkpoint folder.

_HOLDER = ('import sys, time\n'
           'from vid2depth_indoor import run_lock\n'
           'run_lock.DirectoryLock(sys.argv[1]).acquire()\n'
           'print("locked", flush=True)\n'
           'time.sleep(600)\n')


def _start_holder(directory):
  holder = subprocess.Popen([sys.executable, '-c', _HOLDER, str(directory)], cwd=REPO_ROOT,
                            stdout=subprocess.PIPE, text=True)
  assert holder.stdout.readline().strip() == 'locked'
  return holder


def test_second_training_in_a_locked_folder_stops_at_once_naming_the_holder(synthetic_data_dir,
                                                                            tmp_path):
  run_dir = tmp_path / 'run'
  run_dir.mkdir()
  holder = _start_holder(run_dir)
  try:
    start = time.perf_counter()
    result = _cli('train.py', f'--data_dir={synthetic_data_dir}', f'--checkpoint_dir={run_dir}',
                  '--img_width=64', '--img_height=32', '--batch_size=2', '--train_steps=1')
    seconds = time.perf_counter() - start
    check_one_line_error(result, [f'--checkpoint_dir={run_dir}', f'process {holder.pid}',
                                  'in use by another training'])
    # Stopped before TensorFlow loads or the training strips are read.
    assert 'decoding all' not in result.stdout and 'training ' not in result.stdout, result.stdout
    assert seconds < 60, seconds
    # In the library too (train_lib.train takes the lock where train.py did not).
    with pytest.raises(train_lib.TrainingError, match=f'process {holder.pid}'):
      train_lib.train(_experiment(synthetic_data_dir, run_dir), log=lambda _: None)
  finally:
    holder.kill()
    holder.wait()
  assert (run_dir / run_lock.LOCK_FILENAME).exists()  # kill -9 leaves the file: stale now.
  logs = []
  with run_lock.DirectoryLock(str(run_dir), log=logs.append):
    assert any(f'left by process {holder.pid}' in line and 'stopped' in line
               for line in logs), logs
  assert not (run_dir / run_lock.LOCK_FILENAME).exists()


def test_lock_nests_within_a_process_and_is_released_on_errors(synthetic_data_dir, tmp_path):
  run_dir = tmp_path / 'run'
  run_dir.mkdir()
  with run_lock.DirectoryLock(str(run_dir)) as outer:
    inner = run_lock.DirectoryLock(str(run_dir)).acquire()  # As train.py, then train_lib.
    inner.release()
    assert outer.held and (run_dir / run_lock.LOCK_FILENAME).exists()
    other = subprocess.run([sys.executable, '-c', _HOLDER, str(run_dir)], cwd=REPO_ROOT,
                           capture_output=True, text=True, timeout=120)
    assert other.returncode != 0 and f'process {os.getpid()}' in other.stderr
  assert not (run_dir / run_lock.LOCK_FILENAME).exists()
  # A training that stops on an error (here: another size than its checkpoint's) releases it.
  stored = _experiment(synthetic_data_dir, run_dir, width=128, height=64)
  manager = tf.train.CheckpointManager(
      tf.train.Checkpoint(model=checkpoints.build_model(stored),
                          **{checkpoints.CONFIG_ATTRIBUTE: checkpoints.config_variable(stored)}),
      str(run_dir), max_to_keep=1, checkpoint_name='model')
  manager.save(checkpoint_number=1)
  with pytest.raises(train_lib.TrainingError, match=r'img_height=64.*img_height=32'):
    train_lib.train(_experiment(synthetic_data_dir, run_dir), log=lambda _: None)
  assert not (run_dir / run_lock.LOCK_FILENAME).exists()
  # Other modules of the same pytest process may hold locks of their own folders (the bad-input
  # matrix holds one while it runs): only this folder's must be gone.
  held = run_lock._HELD  # pylint: disable=protected-access
  assert not [k for k in held if k.startswith(os.path.realpath(run_dir))], held


# ----------------------------------------------------------------------------------------------
# 8. The training log.


def test_first_step_line_has_no_speed_and_later_lines_do(trained):
  _, logs = trained
  steps = [line for line in logs if line.startswith('step ')]
  assert re.match(r'step 1/2 \| loss \d', steps[0]), steps
  assert 'nan' not in steps[0] and 'steps/s' not in steps[0] and 'ETA' not in steps[0], steps
  assert re.match(r'step 2/2 \| \d+\.\d\d steps/s \| loss .* \| ETA ', steps[1]), steps
  # The stale lock file of the fixture was recognised, taken over and removed.
  assert any('was left by process 999999999' in line for line in logs), logs
  assert not any(name == run_lock.LOCK_FILENAME for name in os.listdir(trained[0]))


_SLOW_CONSUMER = '''
import sys, time
from vid2depth_indoor import startup
tf = startup.import_tensorflow()
from vid2depth_indoor import config as config_lib, distribute
from vid2depth_indoor.data import reader
data = config_lib.DataConfig(data_dir=sys.argv[1], img_height=32, img_width=64, batch_size=2)
strategy = distribute.make_strategy(config_lib.TrainConfig(
    checkpoint_dir=sys.argv[2], distribution_strategy='mirrored', cpu_replicas=2))
iterators = [iter(reader.make_dataset(data)),
             iter(distribute.distributed_dataset(strategy, data, reader.make_dataset))]
for it in iterators:
  next(it)
time.sleep(11)  # A step slower than 10 s (the first one traces the graph).
for it in iterators:
  next(it)
  next(it)
print('consumed', flush=True)
'''


def test_a_batch_waiting_for_a_slow_step_logs_no_starvation(synthetic_data_dir, tmp_path):
  env = dict(ENV, TF_CPP_MIN_LOG_LEVEL='0')  # TensorFlow's warnings shown, as users see them.
  result = subprocess.run([sys.executable, '-c', _SLOW_CONSUMER, str(synthetic_data_dir),
                           str(tmp_path / 'c')], capture_output=True, text=True, timeout=600,
                          cwd=REPO_ROOT, env=env)
  assert result.returncode == 0 and 'consumed' in result.stdout, result.stderr[-3000:]
  assert 'STARVATION' not in result.stderr, result.stderr[-3000:]
