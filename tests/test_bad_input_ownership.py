"""--overwrite deletes only what the program wrote; an output is never one of the inputs.

Output folders keep a files record (`<program>.files`, output_dirs.py) of everything the program
wrote there; --overwrite deletes exactly those and refuses a folder that holds anything else,
and a refusal says whose the files are. A folder written before files records existed counts as
the program's only the files with its naming (and, for elwf_inference, the frame names of the
input its record names). Every program refuses an output path that is an input, contains one,
or is another output (output_dirs.check_distinct). Everything here is refused before
TensorFlow is imported (the model folders are only checked to exist first), so each program
run costs about half a second.
"""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from tests.conftest import REPO_ROOT
from tests.gen_data import fakes
from vid2depth_indoor import output_dirs

PROGRAMS = REPO_ROOT / 'vid2depth_indoor'
PROGRAM_PATHS = {'gen_data': REPO_ROOT / 'gen_data' / 'gen_data.py'}


def run_program(name, *args):
  return subprocess.run([sys.executable, str(PROGRAMS / f'{name}.py'), *map(str, args)],
                        capture_output=True, text=True, timeout=300, cwd=REPO_ROOT,
                        env=dict(os.environ, TF_CPP_MIN_LOG_LEVEL='2', CUDA_VISIBLE_DEVICES=''))


def error_line(result):
  """The one `error:` line of a refused run (exit 1, no traceback)."""
  assert result.returncode == 1, (result.returncode, result.stderr[-3000:])
  assert 'Traceback' not in result.stderr, result.stderr[-3000:]
  lines = [line for line in result.stderr.splitlines()
           if line.startswith(('error:', 'gen_data: error:'))]
  assert len(lines) == 1, result.stderr[-3000:]
  return lines[0]


def snapshot(folder):
  """{relative path: bytes} of every file under folder."""
  return {os.path.relpath(os.path.join(d, n), folder): open(os.path.join(d, n), 'rb').read()
          for d, _, names in os.walk(folder) for n in names}


def save(path, value=1.0):
  np.save(path, np.full((2, 2), value, np.float32))


@pytest.fixture
def images(tmp_path):
  """Three frames f0..f2 (an elwf_inference --input folder)."""
  from PIL import Image  # pylint: disable=import-outside-toplevel
  folder = tmp_path / 'images'
  folder.mkdir()
  for i in range(3):
    Image.fromarray(fakes.frame_image(i, (64, 32))).save(folder / f'f{i}.png')
  return folder


@pytest.fixture
def model_dir(tmp_path):
  """A folder that passes the checks made before a SavedModel is loaded."""
  path = tmp_path / 'model'
  path.mkdir()
  (path / 'saved_model.pb').write_bytes(b'')
  return path


def elwf_folder_of_today(out, images, names, frames=None):
  """A prediction folder as elwf_inference wrote it before files records: its record (settings,
  complete) and one .npy (and preview) per frame name, no elwf_inference.files."""
  out.mkdir()
  (out / 'preview').mkdir()
  for name in names:
    save(out / f'{name}.npy')
    (out / 'preview' / f'{name}.png').write_bytes(b'png')
  output_dirs.write_record(str(out), 'elwf_inference.json', 'elwf_inference',
                           {'input': str(images), 'filter': 'none'}, complete=True,
                           frames=frames or len(names))


# ----------------------------------------------------------------------------------------------
# 1. --overwrite deletes only what this program wrote.

def test_elwf_overwrite_keeps_a_users_npy_in_a_folder_of_today(images, model_dir, tmp_path):
  """Today's --overwrite deleted every .npy there, precious.npy included."""
  out = tmp_path / 'predictions'
  elwf_folder_of_today(out, images, ['f0', 'f1', 'f2'])
  save(out / 'precious.npy', 7.0)
  before = snapshot(out)
  line = error_line(run_program('elwf_inference', f'--model_dirs={model_dir}',
                                f'--input={images}', f'--output_dir={out}', '--filter=none',
                                '--overwrite'))
  assert 'precious.npy' in line and 'did not write' in line and '--output_dir' in line, line
  assert 'f0.npy' not in line, line  # Its own files (the record's input's frames) are not named.
  assert snapshot(out) == before  # Refused: nothing deleted, the user's file least of all.


def test_elwf_overwrite_deletes_only_recorded_files_and_refuses_any_other(images, model_dir,
                                                                         tmp_path):
  out = tmp_path / 'predictions'
  settings = {'input': str(images), 'filter': 'median'}
  assert output_dirs.prepare_output_dir(str(out), '--output_dir', 'elwf_inference',
                                        'elwf_inference.json', settings) == 'new'
  output_dirs.record_files(str(out), 'elwf_inference.json', ['f0.npy', 'f1.npy'])
  save(out / 'f0.npy')
  save(out / 'f1.npy')
  (out / 'notes.txt').write_text('mine\n')  # Not a prediction's name, but not its file either.
  before = snapshot(out)
  with pytest.raises(output_dirs.OutputDirError) as refused:
    output_dirs.prepare_output_dir(str(out), '--output_dir', 'elwf_inference',
                                   'elwf_inference.json', {**settings, 'filter': 'none'},
                                   overwrite=True)
  assert 'notes.txt' in str(refused.value) and '--overwrite' in str(refused.value)
  assert '\n' not in str(refused.value) and snapshot(out) == before
  os.remove(out / 'notes.txt')
  assert output_dirs.prepare_output_dir(str(out), '--output_dir', 'elwf_inference',
                                        'elwf_inference.json', {**settings, 'filter': 'none'},
                                        overwrite=True) == 'cleared'
  assert sorted(os.listdir(out)) == ['elwf_inference.files', 'elwf_inference.json']
  assert (out / 'elwf_inference.files').read_text() == ''  # A fresh files record.


def test_a_users_npy_is_never_counted_as_the_programs(images, model_dir, tmp_path):
  """Today: 'holds 1 elwf_inference output files but no readable record'."""
  out = tmp_path / 'predictions'
  out.mkdir()
  save(out / 'precious.npy', 7.0)
  line = error_line(run_program('elwf_inference', f'--model_dirs={model_dir}',
                                f'--input={images}', f'--output_dir={out}', '--filter=none'))
  assert 'precious.npy' in line and 'did not write' in line, line
  assert 'elwf_inference output files' not in line, line
  assert np.load(out / 'precious.npy')[0, 0] == 7.0


def elwf_video_predictions(tmp_path, count=160):
  """elwf_inference's 160 predictions of a video, as today's code leaves them."""
  folder = tmp_path / 'elwf'
  folder.mkdir()
  for i in range(count):
    save(folder / f'{i:06d}.npy', float(i))
  output_dirs.write_record(str(folder), 'elwf_inference.json', 'elwf_inference',
                           {'input': str(tmp_path / 'clip.avi')}, complete=True, frames=count)
  return folder


@pytest.mark.parametrize('overwrite', [False, True], ids=['plain', 'overwrite'])
def test_stream_into_elwf_predictions_says_whose_they_are(tmp_path, model_dir, overwrite):
  """Today: --overwrite deleted elwf_inference's 160 predictions (its record still said
  complete: true, frames: 160), and without it the refusal called them stream's."""
  arrays = elwf_video_predictions(tmp_path)
  video = tmp_path / 'clip.avi'
  video.write_bytes(b'not decoded: refused before')
  before = snapshot(arrays)
  line = error_line(run_program('stream', f'--input={video}', f'--model_dirs={model_dir}',
                                '--filter=none', f'--arrays_dir={arrays}',
                                *(['--overwrite'] if overwrite else [])))
  assert 'holds 160 elwf_inference output files' in line and '000000.npy' in line, line
  assert 'stream output' not in line, line
  assert snapshot(arrays) == before


def test_stream_with_a_files_record_keeps_a_users_six_digit_npy(tmp_path):
  arrays = tmp_path / 'arrays'
  output_dirs.prepare_output_dir(str(arrays), '--arrays_dir', 'stream', 'stream.json',
                                 {'filter': 'none'})
  output_dirs.record_files(str(arrays), 'stream.json', ['000000.npy'])
  save(arrays / '000000.npy')
  save(arrays / '000001.npy', 7.0)  # The user's, with the program's naming.
  with pytest.raises(output_dirs.OutputDirError, match='000001.npy'):
    output_dirs.prepare_output_dir(str(arrays), '--arrays_dir', 'stream', 'stream.json',
                                   {'filter': 'max'}, overwrite=True)
  assert np.load(arrays / '000001.npy')[0, 0] == 7.0 and (arrays / '000000.npy').exists()


def test_predict_egomotion_overwrite_keeps_a_users_npy(tmp_path):
  """Today's --overwrite deleted every .npy of --output_dir."""
  # pylint: disable-next=import-outside-toplevel
  from vid2depth_indoor.evaluation import egomotion_predictions as ego_io
  out = tmp_path / 'ego'
  out.mkdir()
  (out / 'egomotion.json').write_text(json.dumps({'sample_every': 1, 'seq_length': 3}))
  save(out / '1000.000000.npy')
  save(out / 'precious.npy', 7.0)
  with pytest.raises(ego_io.PredictionError) as refused:
    ego_io.prepare_output_dir(str(out), overwrite=True)
  assert 'precious.npy' in str(refused.value) and '\n' not in str(refused.value)
  assert sorted(os.listdir(out)) == ['1000.000000.npy', 'egomotion.json', 'precious.npy']
  os.remove(out / 'precious.npy')
  ego_io.prepare_output_dir(str(out), overwrite=True)  # Its own files only: deleted.
  assert sorted(os.listdir(out)) == ['egomotion.files']


def test_saved_model_overwrite_keeps_a_users_file(tmp_path):
  """Today --overwrite replaced the whole folder, the user's notes with it."""
  export_dir = tmp_path / 'sm'
  (export_dir / 'variables').mkdir(parents=True)
  (export_dir / 'saved_model.pb').write_bytes(b'')
  (export_dir / 'notes.txt').write_text('mine\n')
  with pytest.raises(output_dirs.OutputDirError, match='notes.txt'):
    output_dirs.check_saved_model_dir(str(export_dir), overwrite=True)
  os.remove(export_dir / 'notes.txt')
  output_dirs.check_saved_model_dir(str(export_dir), overwrite=True)  # A SavedModel alone: fine.


def test_gen_data_files_record_lists_what_it_wrote(synthetic_sequence, tmp_path):
  data_dir = tmp_path / 'data'
  fakes.generate(synthetic_sequence, data_dir, img_width=64, img_height=32, sample_every=2)
  listed = output_dirs.recorded_files(str(data_dir), 'gen_data.json')
  written = {os.path.join(d, n) for d, _, names in os.walk(data_dir) for n in names} - {
      str(data_dir / 'gen_data.json'), str(data_dir / 'gen_data.files')}
  assert written and written <= set(listed)  # Every file it wrote is its own, and listed.
  (data_dir / 'seq_notes.txt').write_text('mine\n')
  from gen_data.common import GenDataError  # pylint: disable=import-outside-toplevel
  with pytest.raises(GenDataError, match='seq_notes.txt'):
    fakes.generate(synthetic_sequence, data_dir, img_width=96, img_height=48, sample_every=2,
                   overwrite=True)
  assert (data_dir / 'seq_notes.txt').read_text() == 'mine\n'
  assert json.loads((data_dir / 'gen_data.json').read_text())['settings']['img_width'] == 64


# ----------------------------------------------------------------------------------------------
# 2. An output is never one of the inputs.

def test_stream_output_video_is_the_input(tmp_path, model_dir):
  """Today the input video was replaced (exit 0, 2 of 4 frames read)."""
  video = tmp_path / 'v.avi'
  video.write_bytes(b'the input video')
  line = error_line(run_program('stream', f'--input={video}', f'--model_dirs={model_dir}',
                                f'--output_video={video}'))
  assert '--output_video' in line and '--input' in line and str(video) in line, line
  assert video.read_bytes() == b'the input video'


def test_evaluate_output_csv_is_the_test_list(tmp_path):
  """Today the test list was replaced by the per-frame CSV."""
  test_list = tmp_path / 't.txt'
  test_list.write_text(f'# dataset_dir={tmp_path}\n1.0 rgb/1.png - -\n')
  before = test_list.read_bytes()
  for flag, value in (('--output_csv', test_list), ('--markdown', test_list),
                      ('--output_csv', tmp_path / 'link.txt')):
    if value.name == 'link.txt':
      os.symlink(test_list, value)  # The same file through a link.
    line = error_line(run_program('evaluate', f'--test_list={test_list}', f'{flag}={value}'))
    assert flag in line and '--test_list' in line, line
    assert test_list.read_bytes() == before


def test_check_distinct_relations(tmp_path):
  data = tmp_path / 'data'
  (data / 'seq').mkdir(parents=True)
  (data / 'hard').write_text('x')
  os.link(data / 'hard', tmp_path / 'hard_link')
  cases = [
      ([('--data_dir', str(data))], [('--dataset_dir', str(data / 'seq'))], 'contains the input'),
      ([('--out', str(tmp_path / 'hard_link'))], [('--in', str(data / 'hard'))], 'is the input'),
      ([('--out', str(data / 'seq' / '..'))], [('--in', str(data))], 'is the input'),
      ([('--a', str(tmp_path / 'x')), ('--b', str(tmp_path / 'x'))], [], 'the same path'),
      ([('--a', str(tmp_path / 'x')), ('--b', str(tmp_path / 'x' / 'y'))], [], '--a=' ),
  ]
  for outputs, inputs, fragment in cases:
    with pytest.raises(output_dirs.OutputDirError) as refused:
      output_dirs.check_distinct(outputs, inputs)
    message = str(refused.value)
    assert fragment in message and '\n' not in message, message
    for flag, _ in outputs[:2] + inputs[:1]:
      assert flag in message, message
  # Beside each other, or an output inside an input folder: fine.
  output_dirs.check_distinct([('--out', str(data / 'seq' / 'preds'))],
                             [('--in', str(data / 'seq'))])
  output_dirs.check_distinct([('--a', str(tmp_path / 'a')), ('--b', str(tmp_path / 'b')),
                              ('--c', '')], [('--in', str(data))])


# ----------------------------------------------------------------------------------------------
# 1, program by program: a user's file in each output folder, with --overwrite.

@pytest.fixture(scope='module')
def no_tensorflow(tmp_path_factory):
  """A folder whose `tensorflow` raises on import: on PYTHONPATH, a case that is meant to be
  refused before TensorFlow fails loudly if its program imports it after all (and, on code that
  would go on to load the model, stops it there)."""
  root = tmp_path_factory.mktemp('no_tensorflow')
  (root / 'tensorflow').mkdir()
  (root / 'tensorflow' / '__init__.py').write_text(
      'raise RuntimeError("imported TensorFlow: not refused before it")\n')
  return root


def run_before_tf(no_tf, name, *args):
  path = PROGRAM_PATHS.get(name, PROGRAMS / f'{name}.py')
  return subprocess.run(
      [sys.executable, str(path), *map(str, args)], capture_output=True, text=True,
      timeout=300, cwd=REPO_ROOT,
      env=dict(os.environ, PYTHONPATH=str(no_tf), TF_CPP_MIN_LOG_LEVEL='2',
               CUDA_VISIBLE_DEVICES=''))


def stream_arrays_of_today(arrays, video, count=3):
  """An --arrays_dir as stream.py left it before files records: stream.json (settings of
  another filter), <index %06d>.npy, no stream.files."""
  arrays.mkdir()
  for i in range(count):
    save(arrays / f'{i:06d}.npy', float(i))
  output_dirs.write_record(str(arrays), 'stream.json', 'stream',
                           {'input': str(video), 'filter': 'max'}, complete=True)


def test_stream_overwrite_keeps_a_users_npy(tmp_path, no_tensorflow, model_dir):
  """Today stream --overwrite deleted every .npy of --arrays_dir, precious.npy included."""
  video = tmp_path / 'clip.avi'
  video.write_bytes(b'not decoded: refused before')
  arrays = tmp_path / 'arrays'
  stream_arrays_of_today(arrays, video)
  save(arrays / 'precious.npy', 7.0)
  before = snapshot(arrays)
  line = error_line(run_before_tf(no_tensorflow, 'stream', f'--input={video}',
                                  f'--model_dirs={model_dir}', '--filter=none',
                                  f'--arrays_dir={arrays}', '--overwrite'))
  assert 'precious.npy' in line and 'did not write' in line and '--arrays_dir' in line, line
  assert snapshot(arrays) == before


def test_stream_never_counts_a_users_npy_as_its_own(tmp_path, no_tensorflow, model_dir):
  """Today: 'holds 1 stream output files but no readable record' for the user's own array."""
  video = tmp_path / 'clip.avi'
  video.write_bytes(b'not decoded: refused before')
  arrays = tmp_path / 'arrays'
  arrays.mkdir()
  save(arrays / '000005.npy', 7.0)  # The program's naming, but no record of the program.
  for overwrite in ([], ['--overwrite']):
    line = error_line(run_before_tf(no_tensorflow, 'stream', f'--input={video}',
                                    f'--model_dirs={model_dir}', '--filter=none',
                                    f'--arrays_dir={arrays}', *overwrite))
    assert '000005.npy' in line and 'did not write' in line, line
    assert 'stream output files' not in line, line
    assert np.load(arrays / '000005.npy')[0, 0] == 7.0


def test_predict_egomotion_cli_overwrite_keeps_a_users_npy(tmp_path, no_tensorflow,
                                                           model_dir):
  """Today predict_egomotion --overwrite deleted every .npy of --output_dir."""
  seq = fakes.write_sequence(tmp_path / 'seq', 6)
  out = tmp_path / 'ego'
  out.mkdir()
  (out / 'egomotion.json').write_text(json.dumps({'sample_every': 1, 'seq_length': 3}))
  save(out / '1000.000000.npy')
  save(out / 'precious.npy', 7.0)
  before = snapshot(out)
  line = error_line(run_before_tf(no_tensorflow, 'predict_egomotion', f'--model_dir={model_dir}',
                                  f'--dataset_dir={seq}', f'--output_dir={out}', '--overwrite'))
  assert 'precious.npy' in line and 'did not write' in line, line
  assert snapshot(out) == before


def saved_model_with_notes(folder):
  (folder / 'variables').mkdir(parents=True)
  (folder / 'saved_model.pb').write_bytes(b'an earlier export')
  (folder / 'notes.txt').write_text('mine\n')
  return snapshot(folder)


def test_export_overwrite_keeps_a_users_file_beside_the_saved_model(tmp_path, no_tensorflow):
  """Today export --overwrite replaced the whole --export_dir, the user's notes.txt with it."""
  from vid2depth_indoor import config as config_lib  # pylint: disable=import-outside-toplevel
  ckpt = tmp_path / 'ckpt'
  config_lib.save_config(config_lib.ExperimentConfig(
      data=config_lib.DataConfig(img_height=32, img_width=64)), str(ckpt))
  export_dir = tmp_path / 'sm'
  before = saved_model_with_notes(export_dir)
  line = error_line(run_before_tf(no_tensorflow, 'export', f'--checkpoint_dir={ckpt}',
                                  f'--export_dir={export_dir}', '--overwrite'))
  assert 'notes.txt' in line and '--export_dir' in line, line
  assert snapshot(export_dir) == before


def test_elwf_export_dir_overwrite_keeps_a_users_file(tmp_path, no_tensorflow, model_dir):
  """elwf_inference --export_dir --overwrite: refused before the models are even loaded."""
  export_dir = tmp_path / 'pipeline'
  before = saved_model_with_notes(export_dir)
  line = error_line(run_before_tf(no_tensorflow, 'elwf_inference', f'--model_dirs={model_dir}',
                                  '--filter=none', f'--export_dir={export_dir}', '--overwrite'))
  assert 'notes.txt' in line and '--export_dir' in line, line
  assert snapshot(export_dir) == before


def written_by(folder, program, record_name, names):
  """A folder as `program` writes it now: its settings record, its files record (one JSON
  string a line), the files. Written by hand, as the files record's format is the contract."""
  folder.mkdir()
  output_dirs.write_record(str(folder), record_name, program, {'filter': 'none'},
                           complete=True)
  (folder / (os.path.splitext(record_name)[0] + '.files')).write_text(
      ''.join(json.dumps(name) + '\n' for name in names))
  for name in names:
    save(folder / name)


@pytest.mark.parametrize('program,record_name,reader', [
    ('stream', 'stream.json', 'elwf_inference'),
    ('predict_egomotion', 'egomotion.json', 'stream'),
    ('elwf_inference', 'elwf_inference.json', 'predict_egomotion'),
])
def test_a_refusal_names_whose_files_they_are(tmp_path, no_tensorflow, model_dir, images,
                                              program, record_name, reader):
  """Another program's outputs are named as that program's, with or without --overwrite, and
  none of them is deleted."""
  folder = tmp_path / 'outputs'
  written_by(folder, program, record_name, ['000000.npy', '000001.npy'])
  video = tmp_path / 'clip.avi'
  video.write_bytes(b'not decoded: refused before')
  seq = fakes.write_sequence(tmp_path / 'seq', 6)
  args = {'elwf_inference': [f'--model_dirs={model_dir}', f'--input={images}', '--filter=none',
                             f'--output_dir={folder}'],
          'stream': [f'--input={video}', f'--model_dirs={model_dir}', '--filter=none',
                     f'--arrays_dir={folder}'],
          'predict_egomotion': [f'--model_dir={model_dir}', f'--dataset_dir={seq}',
                                f'--output_dir={folder}']}[reader]
  before = snapshot(folder)
  for overwrite in ([], ['--overwrite']):
    line = error_line(run_before_tf(no_tensorflow, reader, *args, *overwrite))
    assert f'holds 2 {program} output files' in line and '000000.npy' in line, line
    assert f'{reader} output' not in line, line
    assert snapshot(folder) == before


# ----------------------------------------------------------------------------------------------
# 2, program by program: each output flag pointed at each input (and at the other outputs).

@pytest.fixture
def inputs(tmp_path, images, model_dir):
  """{name: path} of an input of each kind the programs take."""
  from vid2depth_indoor import config as config_lib  # pylint: disable=import-outside-toplevel
  w = {'images': images, 'model': model_dir}
  w['rep'] = tmp_path / 'rep'  # int8 calibration frames
  w['rep'].mkdir()
  w['video'] = tmp_path / 'clip.avi'
  w['video'].write_bytes(b'a video: refused before it is decoded')
  w['tflite'] = tmp_path / 'model.tflite'
  w['tflite'].write_bytes(b'a TensorFlow Lite model')
  w['seq'] = fakes.write_sequence(tmp_path / 'seq', 4)
  w['test_list'] = tmp_path / 'test.txt'
  w['test_list'].write_text(f'# dataset_dir={w["seq"]}\n1.0 rgb/1.png - -\n')
  w['assoc'] = tmp_path / 'assoc.txt'
  w['assoc'].write_text('1.0 rgb/1.png 1.0 depth/1.png\n')
  for name in ('preds', 'ego', 'depth', 'data', 'tf1'):
    w[name] = tmp_path / name
    w[name].mkdir()
  save(w['preds'] / '1.000000.npy')
  (w['data'] / 'train.txt').write_text('seq 1.0\n')
  w['pre'] = tmp_path / 'pre'  # a checkpoint folder to start from
  w['ckpt'] = tmp_path / 'ckpt'
  for name in ('pre', 'ckpt'):
    config_lib.save_config(config_lib.ExperimentConfig(
        data=config_lib.DataConfig(img_height=32, img_width=64)), str(w[name]))
  w['val_list'] = tmp_path / 'val_test.txt'
  w['val_list'].write_text(w['test_list'].read_text())
  (w['tf1'] / 'model-1.index').write_bytes(b'a TF1 checkpoint')
  w['tf1_prefix'] = w['tf1'] / 'model-1'
  w['elwf_out'] = tmp_path / 'elwf_out'  # elwf_inference's --output_dir (never written here)
  return w


# program: (the arguments of a run that would start, {input flag: world name}, output flags).
# An input flag given a different set of arguments (stream's --pipeline_dir and --tflite_path
# replace --model_dirs) is listed in ALTERNATIVES.
RUNS = {
    'elwf_inference': (['--model_dirs={model}', '--input={images}', '--filter=none',
                        '--representative_data={rep}', '--output_dir={elwf_out}'],
                       {'--model_dirs': 'model', '--input': 'images',
                        '--representative_data': 'rep'},
                       ['--output_dir', '--export_dir', '--tflite_path']),
    'stream': (['--input={video}', '--model_dirs={model}', '--filter=none'],
               {'--input': 'video', '--model_dirs': 'model'},
               ['--output_video', '--arrays_dir']),
    'evaluate': (['--test_list={test_list}', '--predictions={preds}', '--dataset_dir={seq}',
                  '--egomotion_predictions={ego}'],
                 {'--test_list': 'test_list', '--predictions': 'preds', '--dataset_dir': 'seq',
                  '--egomotion_predictions': 'ego'},
                 ['--output_csv', '--markdown']),
    'predict_egomotion': (['--model_dir={model}', '--dataset_dir={seq}'],
                          {'--model_dir': 'model', '--dataset_dir': 'seq'}, ['--output_dir']),
    'export': (['--checkpoint_dir={ckpt}', '--representative_data={rep}'],
               {'--checkpoint_dir': 'ckpt', '--representative_data': 'rep'},
               ['--export_dir', '--tflite_path']),
    'train': (['--data_dir={data}', '--pretrained_ckpt={pre}', '--val_list={val_list}'],
              {'--data_dir': 'data', '--pretrained_ckpt': 'pre', '--val_list': 'val_list'},
              ['--checkpoint_dir']),
    'import_vid2depth': (['--checkpoint={tf1_prefix}'], {'--checkpoint': 'tf1_prefix'},
                         ['--output_dir']),
    'gen_data': (['--dataset_name=video', '--dataset_dir={video}', '--depth_dir={depth}',
                  f'--intrinsics={fakes.FAKE_INTRINSICS}'],
                 {'--dataset_dir': 'video', '--depth_dir': 'depth'}, ['--data_dir']),
}
ALTERNATIVES = {
    ('stream', '--pipeline_dir'): (['--input={video}', '--pipeline_dir={model}'], 'model'),
    ('stream', '--tflite_path'): (['--input={video}', '--tflite_path={tflite}'], 'tflite'),
    ('evaluate', '--associations'): (['--associations={assoc}', '--dataset_dir={seq}',
                                      '--predictions={preds}'], 'assoc'),
}


def collisions():
  """(program, arguments, input flag, its world name, output flag, also through a link)."""
  for program, (args, ins, outs) in RUNS.items():
    for i, (in_flag, name) in enumerate(ins.items()):
      for out_flag in outs:
        yield program, args, in_flag, name, out_flag, i == 0
  for (program, in_flag), (args, name) in ALTERNATIVES.items():
    for out_flag in RUNS[program][2]:
      yield program, args, in_flag, name, out_flag, False


COLLISIONS = list(collisions())


def run_refused(no_tf, program, args):
  return error_line(run_before_tf(no_tf, program, *args))


@pytest.mark.parametrize('program,args,in_flag,name,out_flag,via_link', COLLISIONS,
                         ids=[f'{c[0]}:{c[4]}={c[2]}' for c in COLLISIONS])
def test_an_output_flag_at_an_input_is_refused(tmp_path, no_tensorflow, inputs, program, args,
                                               in_flag, name, out_flag, via_link):
  """Each program, each output flag set to each of its inputs (and, for each program's first
  input, through a symbolic link to it): one line naming both flags, before TensorFlow, the
  input untouched."""
  target = inputs[name]
  argv = [a.format(**inputs) for a in args]
  before = snapshot(tmp_path)
  link = tmp_path / 'link_to_input'
  os.symlink(target, link)
  for value in (target, link) if via_link else (target,):
    line = run_refused(no_tensorflow, program, argv + [f'{out_flag}={value}'])
    assert f'{out_flag}={value}' in line and f'{in_flag}=' in line, line
    assert 'is the input' in line, line
  os.remove(link)
  assert snapshot(tmp_path) == before  # Nothing written, nothing deleted.


# (program, output flag, input flag, the world name of the input folder or file moved inside
# the output folder).
CONTAINS = [('elwf_inference', '--output_dir', '--input', 'images'),
            ('stream', '--arrays_dir', '--input', 'video'),
            ('predict_egomotion', '--output_dir', '--dataset_dir', 'seq'),
            ('export', '--export_dir', '--checkpoint_dir', 'ckpt'),
            ('train', '--checkpoint_dir', '--data_dir', 'data'),
            ('import_vid2depth', '--output_dir', '--checkpoint', 'tf1'),
            ('gen_data', '--data_dir', '--dataset_dir', 'video'),
            ('evaluate', '--output_csv', '--predictions', 'preds')]


@pytest.mark.parametrize('program,out_flag,in_flag,name', CONTAINS, ids=[c[0] for c in CONTAINS])
def test_an_output_folder_holding_an_input_is_refused(tmp_path, no_tensorflow, inputs, program,
                                                      out_flag, in_flag, name):
  """An output folder that an input lies in (its parent): refused, naming both flags."""
  args = RUNS[program][0]
  nest = tmp_path / 'nest'
  nest.mkdir()
  moved = nest / os.path.basename(inputs[name])
  os.rename(inputs[name], moved)
  world = dict(inputs, **{name: moved}, tf1_prefix=(moved if name == 'tf1' else
                                                    inputs['tf1']) / 'model-1')
  before = snapshot(tmp_path)
  line = run_refused(no_tensorflow, program, [a.format(**world) for a in args]
                     + [f'{out_flag}={nest}'])
  assert f'{out_flag}={nest}' in line and f'{in_flag}=' in line, line
  assert 'contains the input' in line, line
  assert snapshot(tmp_path) == before


OUTPUT_PAIRS = [('elwf_inference', '--output_dir', '--export_dir'),
                ('elwf_inference', '--export_dir', '--tflite_path'),
                ('elwf_inference', '--output_dir', '--tflite_path'),
                ('stream', '--arrays_dir', '--output_video'),
                ('evaluate', '--output_csv', '--markdown'),
                ('export', '--export_dir', '--tflite_path')]


@pytest.mark.parametrize('program,first,second', OUTPUT_PAIRS,
                         ids=[f'{p}:{a}={b}' for p, a, b in OUTPUT_PAIRS])
def test_two_outputs_of_one_run_are_refused(tmp_path, no_tensorflow, inputs, program, first,
                                            second):
  """Two output flags at one path, or the second inside the first: one line naming both."""
  args = [a.format(**inputs) for a in RUNS[program][0]]
  out = tmp_path / 'out'
  for value, fragment in ((out, 'the same path'), (out / 'inner', 'contains')):
    line = run_refused(no_tensorflow, program, args + [f'{first}={out}', f'{second}={value}'])
    assert first in line and second in line and fragment in line, line
    assert not out.exists()


def test_evaluate_output_at_a_file_of_the_sequence_is_refused(tmp_path, no_tensorflow):
  """--output_csv / --markdown at the sequence's rgb.txt or at one of its depth maps (inputs
  that no flag names directly) would replace it: refused, naming the flag and the input."""
  seq = fakes.write_sequence(tmp_path / 'seq', 4)
  preds = tmp_path / 'preds'
  preds.mkdir()
  depth = sorted((seq / 'depth').iterdir())[0]
  before = snapshot(seq)
  for flag, target in (('--output_csv', seq / 'rgb.txt'), ('--markdown', depth)):
    line = run_refused(no_tensorflow, 'evaluate', [f'--dataset_dir={seq}',
                                                   f'--predictions={preds}', f'{flag}={target}'])
    assert f'{flag}={target}' in line and "--dataset_dir's" in line, line
    assert 'is the input' in line, line
  assert snapshot(seq) == before
