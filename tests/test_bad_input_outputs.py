"""Issue 12: no silent wrong results and no lost or overwritten data (output folders, paths, disks).

Output folders record the settings that made them (vid2depth_indoor/output_dirs.py): a rerun
with the same settings rewrites them, other settings are refused with one line unless
--overwrite, which deletes only the program's own files. An impossible output path (under a
file) is one line in every program; a full disk during a checkpoint save stops training with one
line naming the last intact checkpoint; stale `model-N_temp` folders are removed on start.
Everything runs at 64x32; the programs' refusals come before TensorFlow is imported.
"""

import dataclasses
import errno
import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest
from PIL import Image

from tests.conftest import REPO_ROOT
from tests.test_ensemble import member_dirs  # pylint: disable=unused-import
from tests.test_export import tiny_model  # pylint: disable=unused-import
from tests.test_stream import video  # pylint: disable=unused-import
from vid2depth_indoor import config as config_lib
from vid2depth_indoor import output_dirs

PROGRAMS = REPO_ROOT / 'vid2depth_indoor'


def run_program(name, *args):
  return subprocess.run([sys.executable, str(PROGRAMS / f'{name}.py'), *map(str, args)],
                        capture_output=True, text=True, timeout=600, cwd=REPO_ROOT)


def assert_one_line_error(result, *fragments):
  """Exit 1, one `error:` line on stderr (no traceback) containing every fragment."""
  assert result.returncode == 1, (result.returncode, result.stderr[-3000:])
  assert 'Traceback' not in result.stderr, result.stderr[-3000:]
  lines = [line for line in result.stderr.splitlines() if line.startswith('error:')]
  assert len(lines) == 1, result.stderr[-3000:]
  for fragment in fragments:
    assert fragment in lines[0], lines[0]


def a_file(tmp_path):
  path = tmp_path / 'a_file'
  path.write_text('not a folder\n')
  return path


# ----------------------------------------------------------------------------------------------
# gen_data: --data_dir remembers its settings.

def _gen_data(sequence, data_dir, width, height, sample_every, overwrite=False):
  from gen_data import pipeline  # pylint: disable=import-outside-toplevel
  from gen_data.common import Reporter  # pylint: disable=import-outside-toplevel
  return pipeline.generate(config_lib.GenDataConfig(
      dataset_dir=str(sequence), data_dir=str(data_dir), img_width=width, img_height=height,
      seq_length=3, sample_every=sample_every, num_threads=1, overwrite=overwrite),
      Reporter(quiet=True))


def _strips(data_dir, folder):
  return sorted(n[:-4] for n in os.listdir(data_dir / folder) if n.endswith('.jpg'))


def test_gen_data_other_size_is_refused_and_overwrite_leaves_no_stale_strips(
    synthetic_sequence, tmp_path):
  from gen_data.common import GenDataError  # pylint: disable=import-outside-toplevel
  data_dir = tmp_path / 'data'
  first = _gen_data(synthetic_sequence, data_dir, 64, 32, sample_every=2)
  folder = first.folder
  before = {n: (data_dir / n).read_bytes() for n in ('train.txt', 'test.txt')}
  (data_dir / 'notes.txt').write_text('mine\n')  # Not gen_data's: must survive --overwrite.

  with pytest.raises(GenDataError) as refused:
    _gen_data(synthetic_sequence, data_dir, 96, 48, sample_every=3)
  message = str(refused.value)
  assert '\n' not in message and str(data_dir) in message and '--overwrite' in message
  for setting in ('img_width', 'img_height', 'sample_every'):
    assert setting in message
  assert {n: (data_dir / n).read_bytes() for n in before} == before  # Nothing was touched.
  assert len(_strips(data_dir, folder)) == first.num_train

  # --overwrite deletes gen_data's own files only from a folder that holds nothing else.
  with pytest.raises(GenDataError, match='notes.txt'):
    _gen_data(synthetic_sequence, data_dir, 96, 48, sample_every=3, overwrite=True)
  assert (data_dir / 'notes.txt').read_text() == 'mine\n'
  os.rename(data_dir / 'notes.txt', tmp_path / 'notes.txt')
  second = _gen_data(synthetic_sequence, data_dir, 96, 48, sample_every=3, overwrite=True)
  listed = sorted(line.split()[1] for line in (data_dir / 'train.txt').read_text().splitlines())
  assert _strips(data_dir, folder) == listed and len(listed) == second.num_train
  assert len(listed) != first.num_train  # Other frame ids: stale strips would show.
  for frame_id in listed:
    with Image.open(data_dir / folder / f'{frame_id}.jpg') as strip:
      assert strip.size == (3 * 96, 48)
  record = json.loads((data_dir / 'gen_data.json').read_text())
  assert record['settings']['img_width'] == 96 and record['complete'] is True


def test_gen_data_same_settings_rerun_still_writes(synthetic_sequence, tmp_path):
  data_dir = tmp_path / 'data'
  first = _gen_data(synthetic_sequence, data_dir, 64, 32, sample_every=2)
  train = (data_dir / 'train.txt').read_text()
  second = _gen_data(synthetic_sequence, data_dir, 64, 32, sample_every=2)
  assert second.num_train == first.num_train and (data_dir / 'train.txt').read_text() == train


def test_gen_data_output_without_a_record_is_refused(synthetic_sequence, tmp_path):
  """Files with gen_data's names but no record of gen_data writing them are not silently mixed
  in, nor counted as gen_data's (so --overwrite does not delete them either)."""
  from gen_data.common import GenDataError  # pylint: disable=import-outside-toplevel
  data_dir = tmp_path / 'data'
  data_dir.mkdir()
  (data_dir / 'train.txt').write_text('seq 1.0\n')
  for overwrite in (False, True):
    with pytest.raises(GenDataError, match='1 files that gen_data did not write'):
      _gen_data(synthetic_sequence, data_dir, 64, 32, sample_every=2, overwrite=overwrite)
  assert (data_dir / 'train.txt').read_text() == 'seq 1.0\n'



def test_gen_data_path_under_a_file(synthetic_sequence, tmp_path):
  from gen_data.common import GenDataError  # pylint: disable=import-outside-toplevel
  target = a_file(tmp_path) / 'data'
  with pytest.raises(GenDataError) as refused:
    _gen_data(synthetic_sequence, target, 64, 32, sample_every=2)
  assert '\n' not in str(refused.value) and 'is a file, not a folder' in str(refused.value)


# ----------------------------------------------------------------------------------------------
# elwf_inference: --output_dir remembers its settings.

def _image_folder(tmp_path, count=5):
  folder = tmp_path / 'images'
  folder.mkdir()
  rng = np.random.default_rng(0)
  for i in range(count):
    Image.fromarray(rng.integers(0, 256, (32, 64, 3), dtype=np.uint8)).save(
        folder / f'frame_{i}.png')
  return folder


@pytest.mark.slow  # Two runs of the program with TensorFlow: about 40 s here.
def test_elwf_inference_into_other_settings_predictions_is_refused(member_dirs, tmp_path):
  images, out = _image_folder(tmp_path), tmp_path / 'predictions'
  models = f'--model_dirs={",".join(member_dirs)}'
  first = run_program('elwf_inference', models, f'--input={images}', f'--output_dir={out}',
                      '--filter=none', '--batch_size=2')
  assert first.returncode == 0, first.stderr[-3000:]
  old = {n: (out / n).read_bytes() for n in os.listdir(out) if n.endswith('.npy')}
  assert len(old) == 5 and len(os.listdir(out / 'preview')) == 5
  (out / 'notes.txt').write_text('mine\n')

  refused = run_program('elwf_inference', models, f'--input={images}', f'--output_dir={out}',
                        '--filter=max', '--filter_size=3', '--max_frames=2', '--nopreview')
  assert_one_line_error(refused, str(out), 'filter', '--overwrite')
  assert {n: (out / n).read_bytes() for n in old} == old  # Not one file replaced.
  overwrite = ('--filter=max', '--filter_size=3', '--max_frames=2', '--nopreview',
               '--batch_size=2', '--overwrite')
  refused = run_program('elwf_inference', models, f'--input={images}', f'--output_dir={out}',
                        *overwrite)  # Its own files go only from a folder of nothing else.
  assert_one_line_error(refused, str(out), 'notes.txt', '--overwrite')
  assert {n: (out / n).read_bytes() for n in old} == old
  os.rename(out / 'notes.txt', tmp_path / 'notes.txt')

  cleared = run_program('elwf_inference', models, f'--input={images}', f'--output_dir={out}',
                        '--filter=max', '--filter_size=3', '--max_frames=2', '--nopreview',
                        '--batch_size=2', '--overwrite')
  assert cleared.returncode == 0, cleared.stderr[-3000:]
  assert sorted(n for n in os.listdir(out) if n.endswith('.npy')) == [
      'frame_0.npy', 'frame_1.npy']  # No old prediction mixed in.
  assert not (out / 'preview').exists()
  assert (tmp_path / 'notes.txt').read_text() == 'mine\n'
  record = json.loads((out / 'elwf_inference.json').read_text())
  assert record['settings']['filter'] == 'max' and record['complete'] is True


def test_elwf_inference_into_unrecorded_predictions_is_refused(member_dirs, tmp_path):
  """A folder of predictions from before the record existed (160 old files) is not mixed into."""
  images, out = _image_folder(tmp_path, count=1), tmp_path / 'predictions'
  out.mkdir()
  for i in range(160):
    np.save(out / f'{i}.npy', np.zeros((2, 2), np.float32))
  result = run_program('elwf_inference', f'--model_dirs={",".join(member_dirs)}',
                       f'--input={images}', f'--output_dir={out}', '--filter=none')
  assert_one_line_error(result, str(out), '160', '--overwrite')
  assert len(os.listdir(out)) == 160


def test_elwf_inference_output_under_a_file(member_dirs, tmp_path):
  images = _image_folder(tmp_path, count=1)
  result = run_program('elwf_inference', f'--model_dirs={",".join(member_dirs)}',
                       f'--input={images}', f'--output_dir={a_file(tmp_path) / "out"}',
                       '--filter=none')
  assert_one_line_error(result, '--output_dir', 'is a file, not a folder')


# ----------------------------------------------------------------------------------------------
# stream, export, train: an output path under a file is one line.

def test_stream_outputs_under_a_file(member_dirs, video, tmp_path):
  blocker = a_file(tmp_path)
  for flag in ('--arrays_dir', '--output_video'):
    result = run_program('stream', f'--input={video}', f'--model_dirs={member_dirs[0]}',
                         '--filter=none', f'{flag}={blocker / "sub" / "x.avi"}')
    assert_one_line_error(result, flag, 'is a file, not a folder')


def test_stream_arrays_of_other_settings_are_refused(member_dirs, video, tmp_path):
  arrays = tmp_path / 'arrays'
  arrays.mkdir()
  output_dirs.write_record(str(arrays), 'stream.json', 'stream', {'filter': 'median'})
  np.save(arrays / '000000.npy', np.zeros((2, 2), np.float32))
  result = run_program('stream', f'--input={video}', f'--model_dirs={member_dirs[0]}',
                       '--filter=none', f'--arrays_dir={arrays}')
  assert_one_line_error(result, str(arrays), 'filter', '--overwrite')
  assert np.load(arrays / '000000.npy').shape == (2, 2)


def test_export_paths_under_a_file(tmp_path):
  checkpoint_dir = tmp_path / 'run'
  config_lib.save_config(config_lib.ExperimentConfig(), str(checkpoint_dir))
  blocker = a_file(tmp_path)
  result = run_program('export', f'--checkpoint_dir={checkpoint_dir}',
                       f'--export_dir={blocker / "saved_model"}')
  assert_one_line_error(result, '--export_dir', 'is a file, not a folder')
  from vid2depth_indoor import tflite_export  # pylint: disable=import-outside-toplevel
  with pytest.raises(tflite_export.TFLiteExportError, match='is a file, not a folder'):
    tflite_export.check_options(str(blocker / 'depth.tflite'), 'none')


def test_export_saved_model_under_a_file_is_an_export_error(tiny_model, tmp_path):
  """What export.py turns into one line (ExportError), where a traceback came before."""
  from vid2depth_indoor import export_lib  # pylint: disable=import-outside-toplevel
  model, experiment = tiny_model
  with pytest.raises(export_lib.ExportError) as refused:
    export_lib.export_saved_model(model, experiment, str(a_file(tmp_path) / 'saved_model'))
  assert '\n' not in str(refused.value) and 'is a file, not a folder' in str(refused.value)


def _experiment(data_dir, checkpoint_dir, **train):
  settings = dict(checkpoint_dir=str(checkpoint_dir), train_steps=2, summary_freq=100,
                  save_freq=2)
  settings.update(train)
  return config_lib.ExperimentConfig(
      data=config_lib.DataConfig(data_dir=str(data_dir), img_height=32, img_width=64,
                                 batch_size=2),
      train=config_lib.TrainConfig(**settings))


def test_train_checkpoint_dir_under_a_file(tmp_path):
  from vid2depth_indoor import train_lib  # pylint: disable=import-outside-toplevel
  target = a_file(tmp_path) / 'run'
  with pytest.raises(train_lib.TrainingError) as refused:
    train_lib.train(_experiment(tmp_path, target), log=lambda _: None)
  message = str(refused.value)
  assert '\n' not in message and '--checkpoint_dir' in message and 'is a file' in message


def test_train_refuses_a_run_of_other_shapes_and_has_no_overwrite(tmp_path):
  """train.py keeps refusing a mismatched run (it has no --overwrite) and resumes a matching one."""
  from vid2depth_indoor import train_lib  # pylint: disable=import-outside-toplevel
  run = tmp_path / 'run'
  config_lib.save_config(_experiment(tmp_path, run), str(run))
  train_lib.check_resume_config(_experiment(tmp_path, run), str(run), log=lambda _: None)
  other = _experiment(tmp_path, run)
  other = dataclasses.replace(other, data=dataclasses.replace(other.data, img_width=96))
  # A config.json alone (a first run stopped before its first save, e.g. by the strip pre-scan)
  # protects nothing: the corrected rerun may start.
  train_lib.check_resume_config(other, str(run), log=lambda _: None)
  # A checkpoint beside it is checked against the config it stores (tests/
  # test_checkpoint_config.py); a damaged one is refused in one line, not resumed over.
  (run / 'model-1.index').write_bytes(b'')
  (run / 'checkpoint').write_text('model_checkpoint_path: "model-1"\n'
                                  'all_model_checkpoint_paths: "model-1"\n')
  with pytest.raises(train_lib.TrainingError, match='model-1: not a readable checkpoint'):
    train_lib.check_resume_config(other, str(run), log=lambda _: None)
  assert 'overwrite' not in config_lib.TrainConfig.__dataclass_fields__


# ----------------------------------------------------------------------------------------------
# Checkpoints: a full disk, and the leftovers of an interrupted save.

def _age(path, seconds):
  then = time.time() - seconds
  os.utime(path, (then, then))


@pytest.mark.slow  # A tiny training run (3 steps, 2 saves): about 60 s here.
def test_full_disk_during_checkpoint_save_names_the_last_intact_one(synthetic_data_dir, tmp_path,
                                                                     monkeypatch):
  import tensorflow as tf  # pylint: disable=import-outside-toplevel
  from vid2depth_indoor import train_lib  # pylint: disable=import-outside-toplevel
  run = tmp_path / 'run'
  run.mkdir()
  stale = run / 'model-7_temp'  # A save killed by SIGKILL in an earlier run.
  stale.mkdir()
  (stale / 'part-00000-of-00001.data-00000-of-00001').write_bytes(b'partial')
  _age(stale, 3600)
  original = tf.train.CheckpointManager.save
  calls = []

  def save(self, checkpoint_number=None, **kwargs):
    calls.append(checkpoint_number)
    if len(calls) == 2:  # The second save finds the disk full, as TensorFlow reports it.
      os.makedirs(os.path.join(self.directory, f'model-{checkpoint_number}_temp'))
      raise tf.errors.ResourceExhaustedError(None, None, 'model-2_temp/part-00000-of-00001: No '
                                             'space left on device')
    return original(self, checkpoint_number=checkpoint_number, **kwargs)

  monkeypatch.setattr(tf.train.CheckpointManager, 'save', save)
  logs = []
  with pytest.raises(train_lib.TrainingError) as stopped:
    train_lib.train(_experiment(synthetic_data_dir, run, train_steps=3, save_freq=1),
                    log=logs.append)
  message = str(stopped.value)
  assert '\n' not in message and 'No space left on device' in message
  assert f'last intact checkpoint is {run / "model-1"};' in message
  assert not stale.exists() and not (run / 'model-2_temp').exists()
  assert tf.train.latest_checkpoint(str(run)) == str(run / 'model-1')
  assert any('stale checkpoint leftover' in line for line in logs)


def test_oserror_enospc_during_save_is_one_line(tmp_path, monkeypatch):
  import tensorflow as tf  # pylint: disable=import-outside-toplevel
  from vid2depth_indoor import train_lib  # pylint: disable=import-outside-toplevel
  checkpoint = tf.train.Checkpoint(v=tf.Variable(1.0))
  manager = tf.train.CheckpointManager(checkpoint, str(tmp_path), max_to_keep=3,
                                       checkpoint_name='model')
  first = train_lib.save_checkpoint(manager, 1)

  def full(*args, **kwargs):
    (tmp_path / 'model-2.index').write_bytes(b'partial')
    raise OSError(errno.ENOSPC, 'No space left on device', str(tmp_path / 'model-2.index'))

  monkeypatch.setattr(tf.train.Checkpoint, '_write', full)
  with pytest.raises(train_lib.CheckpointSaveError) as stopped:
    train_lib.save_checkpoint(manager, 2)
  assert '\n' not in str(stopped.value) and 'the disk is full' in str(stopped.value)
  assert f'last intact checkpoint is {first};' in str(stopped.value)
  assert not (tmp_path / 'model-2.index').exists() and manager.latest_checkpoint == first


def test_stale_temp_older_than_start_is_removed_a_fresh_one_is_not(tmp_path):
  from vid2depth_indoor import train_lib  # pylint: disable=import-outside-toplevel
  stale, fresh = tmp_path / 'model-3_temp', tmp_path / 'model-5_temp'
  for path in (stale, fresh):
    path.mkdir()
    (path / 'part-00000-of-00001.index').write_bytes(b'x')
  _age(stale, 3600)
  kept = tmp_path / 'model-2.index'
  kept.write_bytes(b'intact')
  _age(kept, 3600)
  started = time.time() - 60  # fresh was written after this run started (a save in flight).
  removed = train_lib.remove_stale_temp_files(str(tmp_path), started, log=lambda _: None)
  assert removed == [str(stale)]
  assert not stale.exists() and fresh.exists() and kept.exists()
