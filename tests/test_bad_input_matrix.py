"""Issue 12: the bad-input matrix: every program x every class of bad input, one line each.

Each case in CASES is a real bad input for one program (a missing or damaged file or folder, a
wrong size, an unknown flag, a bad flag value such as a negative size or NaN, a path under an
existing file, an empty list, a non-finite timestamp). Each must end the program with a non-zero
exit, no traceback, and exactly one line on stderr once TensorFlow's and absl's log noise is
dropped, and that line must name the offending file, flag or value.

Speed: the cases run as subprocesses on one small module fixture (a 12-frame 64x48 sequence, its
gen_data output at 64x32, damaged copies of both), several at a time (the first test that needs
a result runs every selected case). Almost all fail before TensorFlow is imported (about 0.5 s
each); the few that cannot (checkpoints, SavedModels, the training pre-scan) import it. The
SavedModel signatures are called in-process with wrong shapes and dtypes on one tiny export.
"""

import concurrent.futures
import os
import re
import subprocess
import sys
import time

import numpy as np
import pytest
from PIL import Image

from tests.conftest import REPO_ROOT
from tests.gen_data import fakes
from vid2depth_indoor import config as config_lib

# ----------------------------------------------------------------------------------------------
# The one-line rule.

_NOISE = re.compile(
    r'^(WARNING: All log messages before absl::InitializeLog'  # absl's C++ logging preamble
    r'|[IWEF]\d{4} [\d:.]+\s+\d+ \S+:\d+\]'  # absl C++ log lines (I0000 00:00:17... file.cc:12])
    r'|\d{4}-\d\d-\d\d \d\d:\d\d:\d\d\.\d+: [IWEF] '  # TensorFlow's C++ log lines
    r'|To enable the following instructions'  # TensorFlow's CPU feature note
    r'|=== Source Location Trace: ===|external/\S+:\d+$'  # TensorFlow status traces
    r'|Pass --helpshort or --helpfull to see help on flags\.$'  # absl's hint after a flag error
    r'|\[ WARN:\d)')  # OpenCV's own warnings


def error_lines(stderr: str):
  """stderr without blank lines and without TensorFlow / absl / OpenCV log noise."""
  return [line for line in stderr.splitlines() if line.strip() and not _NOISE.match(line)]


def check_one_line_error(result, fragments):
  """Non-zero exit, no traceback, exactly one line on stderr naming every fragment."""
  assert result.returncode not in (0, None), (result.returncode, result.stderr[-3000:])
  assert 'Traceback' not in result.stderr, result.stderr[-3000:]
  lines = error_lines(result.stderr)
  assert len(lines) == 1, result.stderr[-3000:]
  assert 'error' in lines[0].lower(), lines[0]
  for fragment in fragments:
    assert fragment in lines[0], (fragment, lines[0])
  return lines[0]


# ----------------------------------------------------------------------------------------------
# One world of inputs, good and bad, for the whole module.

G, Y = 'gen_data/gen_data.py', 'gen_data/synthetic.py'
T, E, L = 'vid2depth_indoor/train.py', 'vid2depth_indoor/export.py', \
    'vid2depth_indoor/elwf_inference.py'
S, V = 'vid2depth_indoor/stream.py', 'vid2depth_indoor/evaluate.py'
P, M = 'vid2depth_indoor/predict_egomotion.py', 'vid2depth_indoor/import_vid2depth.py'
I = f'--intrinsics={fakes.FAKE_INTRINSICS}'
SIZE = ('--img_width=64', '--img_height=32')
TINY = SIZE + ('--batch_size=2', '--train_steps=1')


def _edit_lines(path, index, text):
  lines = path.read_text().splitlines()
  lines[index] = text
  path.write_text('\n'.join(lines) + '\n')


def _copy_tree(src, dst):
  import shutil  # pylint: disable=import-outside-toplevel
  shutil.copytree(src, dst)
  return dst


@pytest.fixture(scope='module')
def world(module_tmp):
  """{name: path} of the inputs the cases refer to as {name}."""
  root = module_tmp('matrix')
  w = {'out': str(root / 'out'), 'nope': str(root / 'does_not_exist')}
  w['no_tensorflow'] = _no_tensorflow(root / 'no_tensorflow')
  seq = fakes.write_sequence(root / 'seq', 12)
  data = root / 'data'
  fakes.generate(seq, data, img_width=64, img_height=32, sample_every=2)
  (root / 'afile').write_text('not a folder\n')
  (root / 'empty').mkdir()
  (root / 'zero_bytes').write_bytes(b'')
  w.update(seq=seq, data=data, afile=root / 'afile', empty=root / 'empty',
           zero_bytes=root / 'zero_bytes')

  # Sequences with one bad line each.
  for name, list_name, index, text in (
      ('seq_nan_time', 'rgb.txt', 6, 'nan rgb/x.png'),
      ('seq_word_time', 'rgb.txt', 6, 'soon rgb/x.png'),
      ('seq_nan_pose', 'groundtruth.txt', 6, '1000.03 nan 0 0 0 0 0 1'),
      ('seq_short_pose', 'groundtruth.txt', 6, '1000.03 0 0 0 0 0 1'),
      ('seq_zero_quaternion', 'groundtruth.txt', 6, '1000.03 0 0 0 0 0 0 0')):
    path = _copy_tree(seq, root / name)
    _edit_lines(path / list_name, index, text)
    w[name] = path
  w['seq_no_frames'] = root / 'seq_no_frames'
  w['seq_no_frames'].mkdir()
  (w['seq_no_frames'] / 'rgb.txt').write_text('# color images\n# file: x\n# timestamp filename\n')

  # gen_data outputs with one damage each (the training pre-scan reads them).
  for name in ('data_empty_list', 'data_bad_list', 'data_missing_strip', 'data_corrupt_strip',
               'data_bad_cam'):
    w[name] = _copy_tree(data, root / name)
  (w['data_empty_list'] / 'train.txt').write_text('')
  (w['data_bad_list'] / 'train.txt').write_text('one_field\n')
  with open(w['data_missing_strip'] / 'train.txt', 'a') as f:
    f.write('seq 999.000000\n')
  strips = sorted((w['data_corrupt_strip'] / 'seq').glob('*.jpg'))
  strips[0].write_bytes(b'not a jpeg')
  w['corrupt_strip'] = strips[0]
  cams = sorted((w['data_bad_cam'] / 'seq').glob('*_cam.txt'))
  cams[0].write_text('nan,1,2\n')
  w['bad_cam'] = cams[0]

  # Test lists and prediction folders.
  test_list = data / 'test.txt'
  w['test_list'] = test_list
  w['empty_test_list'] = root / 'empty_test.txt'
  w['empty_test_list'].write_text(test_list.read_text().splitlines()[0] + '\n')
  w['bad_test_list'] = root / 'bad_test.txt'
  w['bad_test_list'].write_text('garbage line\n')
  w['preds'] = root / 'preds'
  w['preds'].mkdir()
  stamps = [line.split()[0] for line in test_list.read_text().splitlines()[1:]]
  for stamp in stamps[:2]:
    np.save(w['preds'] / f'{stamp}.npy', np.ones((32, 64), np.float32))

  # Images and a video.
  w['images'] = root / 'images'
  w['images'].mkdir()
  for i in range(2):
    Image.fromarray(fakes.frame_image(i, (64, 32))).save(w['images'] / f'f{i}.png')
  import cv2  # pylint: disable=import-outside-toplevel
  w['video'] = root / 'clip.avi'
  writer = cv2.VideoWriter(str(w['video']), cv2.VideoWriter_fourcc(*'MJPG'), 10.0, (64, 32))
  for i in range(3):
    writer.write(fakes.frame_image(i, (64, 32)))
  writer.release()

  # Checkpoint folders (config.json only, or a damaged one) and SavedModel stand-ins.
  w['ckpt'] = root / 'ckpt'
  config_lib.save_config(config_lib.ExperimentConfig(
      data=config_lib.DataConfig(img_height=32, img_width=64)), str(w['ckpt']))
  for name, text in (('cfg_corrupt', '{not json'), ('cfg_empty', ''),
                     ('cfg_unknown', '{"bogus": {}}'),
                     ('cfg_bad_value', '{"data": {"img_width": -5}}')):
    w[name] = root / name
    w[name].mkdir()
    (w[name] / 'config.json').write_text(text)
  w['cfg_folder'] = root / 'cfg_folder'
  (w['cfg_folder'] / 'config.json').mkdir(parents=True)
  w['pb_stub'] = root / 'pb_stub'  # Enough for the checks made before a SavedModel is loaded.
  w['pb_stub'].mkdir()
  (w['pb_stub'] / 'saved_model.pb').write_bytes(b'')
  w['pb_corrupt'] = root / 'pb_corrupt'
  w['pb_corrupt'].mkdir()
  (w['pb_corrupt'] / 'saved_model.pb').write_bytes(b'\x0a\xff\xff\xff garbage')
  w['flagfile_missing'] = root / 'missing.flags'

  # Outputs that are inputs, and folders of other owners (output_dirs.py), each its own copy:
  # on code without these checks the cases would write into them.
  w['nest'] = root / 'nest'
  _copy_tree(seq, w['nest'] / 'seq')
  w['model_stub'] = root / 'model_stub'
  w['model_stub'].mkdir()
  w['test_list_copy'] = root / 'test_copy.txt'
  w['test_list_copy'].write_text(test_list.read_text())
  w['video_copy'] = root / 'clip_copy.avi'
  w['video_copy'].write_bytes(w['video'].read_bytes())
  from vid2depth_indoor import output_dirs  # pylint: disable=import-outside-toplevel
  for name, program, names in (('elwf_preds', 'elwf_inference', [f'{i:06d}' for i in range(4)]),
                               ('user_preds', 'elwf_inference', ['f0', 'f1', 'precious'])):
    w[name] = root / name  # As today's elwf_inference leaves them: a record, no files record.
    w[name].mkdir()
    for stem in names:
      np.save(w[name] / f'{stem}.npy', np.ones((2, 2), np.float32))
    source = str(w['video'] if name == 'elwf_preds' else w['images'])
    output_dirs.write_record(str(w[name]), 'elwf_inference.json', program,
                             {'input': source}, complete=True, frames=len(names))
  # A user's precious.npy among a program's outputs (its record, no files record), and a
  # user's notes.txt beside a SavedModel: --overwrite must refuse, never delete them.
  for name, program, record, own in (
      ('stream_arrays', 'stream', 'stream.json', '000000.npy'),
      ('ego_out', 'predict_egomotion', 'egomotion.json', '1000.000000.npy')):
    w[name] = root / name
    w[name].mkdir()
    for stem in (own, 'precious.npy'):
      np.save(w[name] / stem, np.ones((2, 2), np.float32))
    output_dirs.write_record(str(w[name]), record, program, {'filter': 'max'}, complete=True)
  w['sm_notes'] = root / 'sm_notes'
  (w['sm_notes'] / 'variables').mkdir(parents=True)
  (w['sm_notes'] / 'saved_model.pb').write_bytes(b'an earlier export')
  (w['sm_notes'] / 'notes.txt').write_text('mine\n')

  # Paths and ground truth that name the real cause (issue 32): a sequence folder whose name
  # train.txt cannot hold (a trailing space), another sequence than the list's, predictions of
  # another sequence, truncated ground truth, a SavedModel where a training checkpoint belongs.
  w['seq_trailing_space'] = _copy_tree(seq, root / 'trailing' / 'seq ')
  w['seq_other'] = fakes.write_sequence(root / 'seq_other', 12, start=2000.0)
  w['preds_other'] = root / 'preds_other'
  w['preds_other'].mkdir()
  for stamp in fakes.stamps(w['seq_other'])[:3]:
    np.save(w['preds_other'] / f'{stamp}.npy', np.ones((32, 64), np.float32))
  w['seq_truncated_depth'] = _copy_tree(seq, root / 'seq_truncated_depth')
  for png in (w['seq_truncated_depth'] / 'depth').glob('*.png'):
    png.write_bytes(png.read_bytes()[:60])  # The header survives, the pixels do not.
  w['saved_model'] = root / 'saved_model'
  (w['saved_model'] / 'variables').mkdir(parents=True)
  (w['saved_model'] / 'saved_model.pb').write_bytes(b'')
  (w['saved_model'] / 'variables' / 'variables.index').write_bytes(b'')
  _checkpoint_cases(root, w)
  yield {k: str(v) for k, v in w.items()}
  while _HELD_LOCKS:  # The module's lock goes with it.
    _HELD_LOCKS.pop().release()


_HELD_LOCKS = []  # The world's lock on {locked}, held by this process while the module runs.


def _checkpoint_cases(root, w):
  """Checkpoints that know their config, and a locked checkpoint folder (issue 32): a
  config.json edited to another size than the checkpoint's stored config, one written before
  checkpoints stored theirs with its config.json gone, a folder this process holds the lock on."""
  import tensorflow as tf  # pylint: disable=import-outside-toplevel
  from vid2depth_indoor import checkpoints  # pylint: disable=import-outside-toplevel
  from vid2depth_indoor import run_lock  # pylint: disable=import-outside-toplevel
  experiment = config_lib.ExperimentConfig(data=config_lib.DataConfig(
      data_dir=str(w['data']), img_height=32, img_width=64, batch_size=2))
  model = checkpoints.build_model(experiment)
  step = tf.Variable(1, dtype=tf.int64)
  for name, stores_config in (('ckpt_resized', True), ('ckpt_resized_train', True),
                              ('ckpt_old', False)):
    w[name] = root / name
    objects = dict(model=model, step=step)
    if stores_config:
      objects[checkpoints.CONFIG_ATTRIBUTE] = checkpoints.config_variable(experiment)
      config_lib.save_config(config_lib.replace(
          experiment, data=config_lib.replace(experiment.data, img_height=64)), str(w[name]))
    tf.train.CheckpointManager(tf.train.Checkpoint(**objects), str(w[name]), max_to_keep=1,
                               checkpoint_name='model').save(checkpoint_number=1)
  w['locked'] = root / 'locked'
  w['locked'].mkdir()
  _HELD_LOCKS.append(run_lock.DirectoryLock(str(w['locked'])).acquire())
  w['holder_pid'] = os.getpid()


# ----------------------------------------------------------------------------------------------
# The table: (id, program, arguments, fragments the one error line must contain). `{name}` is a
# path of the world fixture; TF marks the cases that import TensorFlow before failing.

TF = 'tf'
CASES = [
    # gen_data/gen_data.py
    ('gen_data-missing_dataset_dir', G, ['--dataset_dir={nope}', '--data_dir={out}'], ['{nope}']),
    ('gen_data-dataset_dir_is_a_file', G, ['--dataset_dir={afile}', '--data_dir={out}'],
     ['{afile}', 'not a folder']),
    ('gen_data-folder_without_rgb_txt', G, ['--dataset_dir={empty}', '--data_dir={out}'],
     ['rgb.txt']),
    ('gen_data-no_frames_listed', G, ['--dataset_dir={seq_no_frames}', '--data_dir={out}', I],
     ['rgb.txt', 'no "timestamp filename" lines']),
    ('gen_data-nan_timestamp', G, ['--dataset_dir={seq_nan_time}', '--data_dir={out}', I],
     ['rgb.txt:7', "'nan'", 'not finite']),
    ('gen_data-word_timestamp', G, ['--dataset_dir={seq_word_time}', '--data_dir={out}', I],
     ['rgb.txt:7', "'soon'"]),
    ('gen_data-nan_pose', G, ['--dataset_dir={seq_nan_pose}', '--data_dir={out}', I],
     ['groundtruth.txt:7', 'non-finite']),
    ('gen_data-short_pose_line', G, ['--dataset_dir={seq_short_pose}', '--data_dir={out}', I],
     ['groundtruth.txt:7']),
    ('gen_data-zero_quaternion', G, ['--dataset_dir={seq_zero_quaternion}', '--data_dir={out}',
                                     I], ['groundtruth.txt:7', 'quaternion']),
    ('gen_data-data_dir_under_a_file', G, ['--dataset_dir={seq}', '--data_dir={afile}/sub', I],
     ['--data_dir', 'is a file, not a folder']),
    ('gen_data-data_dir_is_a_file', G, ['--dataset_dir={seq}', '--data_dir={afile}', I],
     ['--data_dir={afile}', 'is a file']),
    ('gen_data-unknown_flag', G, ['--dataset_dir={seq}', '--data_dir={out}', '--bogus_flag=1'],
     ['bogus_flag']),
    ('gen_data-positional_argument', G, ['--dataset_dir={seq}', '--data_dir={out}', 'stray'],
     ['unexpected arguments', 'stray']),
    ('gen_data-missing_data_dir_flag', G, ['--dataset_dir={seq}'], ['--data_dir']),
    ('gen_data-folder_name_lists_cannot_hold', G, ['--dataset_dir={seq_trailing_space}/',
                                                   '--data_dir={out}', I],
     ["'seq '", 'train.txt cannot list', 'rename the folder']),
    ('gen_data-missing_flagfile', G, ['--flagfile={flagfile_missing}'], ['{flagfile_missing}']),
    ('gen_data-negative_width', G, ['--dataset_dir={seq}', '--data_dir={out}',
                                    '--img_width=-5'], ['--img_width=-5']),
    ('gen_data-zero_height', G, ['--dataset_dir={seq}', '--data_dir={out}', '--img_height=0'],
     ['--img_height=0']),
    ('gen_data-width_not_a_number', G, ['--dataset_dir={seq}', '--data_dir={out}',
                                        '--img_width=wide'], ['--img_width=wide']),
    ('gen_data-nan_max_difference', G, ['--dataset_dir={seq}', '--data_dir={out}',
                                        '--max_difference=nan'], ['max_difference=nan']),
    ('gen_data-inf_depth_scale', G, ['--dataset_dir={seq}', '--data_dir={out}',
                                     '--depth_scale=inf'], ['depth_scale=inf']),
    ('gen_data-zero_test_fraction', G, ['--dataset_dir={seq}', '--data_dir={out}',
                                        '--test_fraction=0'], ['test_fraction=0']),
    ('gen_data-nan_intrinsics', G, ['--dataset_dir={seq}', '--data_dir={out}',
                                    '--intrinsics=nan,50,32,24'], ['--intrinsics', 'non-finite']),
    ('gen_data-three_intrinsics', G, ['--dataset_dir={seq}', '--data_dir={out}',
                                      '--intrinsics=50,50,32'], ['--intrinsics=']),
    ('gen_data-zero_snippet_stride', G, ['--dataset_dir={seq}', '--data_dir={out}', I,
                                         '--snippet_stride=0'], ['snippet_stride']),
    ('gen_data-snippet_longer_than_sequence', G, ['--dataset_dir={seq}', '--data_dir={out}', I,
                                                  '--seq_length=30'], ['--seq_length=30']),
    ('gen_data-seq_length_one', G, ['--dataset_dir={seq}', '--data_dir={out}', '--seq_length=1'],
     ['--seq_length=1']),
    ('gen_data-unreadable_video', G, ['--dataset_name=video', '--dataset_dir={afile}',
                                      '--data_dir={out}', I], ['{afile}', 'OpenCV cannot open']),
    ('gen_data-empty_image_folder', G, ['--dataset_name=video', '--dataset_dir={empty}',
                                        '--data_dir={out}', I], ['{empty}', 'no .png/.jpg']),
    ('gen_data-missing_depth_dir', G, ['--dataset_name=video', '--dataset_dir={video}',
                                       '--data_dir={out}', I, '--depth_dir={nope}'],
     ['--depth_dir={nope}']),
    ('gen_data-data_dir_is_dataset_dir', G, ['--dataset_dir={nest}/seq', '--data_dir={nest}/seq',
                                             I], ['--data_dir', '--dataset_dir', 'is the input']),
    ('gen_data-data_dir_contains_dataset_dir', G, ['--dataset_dir={nest}/seq',
                                                   '--data_dir={nest}', I],
     ['--data_dir={nest}', '--dataset_dir', 'contains the input']),

    # gen_data/synthetic.py
    ('synthetic-unknown_flag', Y, ['--output_dir={out}', '--bogus_flag'], ['bogus_flag']),
    ('synthetic-missing_output_dir', Y, [], ['--output_dir']),
    ('synthetic-output_under_a_file', Y, ['--output_dir={afile}/seq', '--num_frames=2'],
     ['--output_dir', 'is a file, not a folder']),
    ('synthetic-output_is_a_file', Y, ['--output_dir={afile}', '--num_frames=2'],
     ['--output_dir={afile}', 'is a file']),
    ('synthetic-zero_frames', Y, ['--output_dir={out}', '--num_frames=0'], ['--num_frames=0']),
    ('synthetic-too_small', Y, ['--output_dir={out}', '--width=8'], ['--width=8']),
    ('synthetic-width_not_a_number', Y, ['--output_dir={out}', '--width=wide'], ['--width=wide']),
    ('synthetic-nan_fps', Y, ['--output_dir={out}', '--fps=nan'], ['fps=nan']),
    ('synthetic-inf_groundtruth_rate', Y, ['--output_dir={out}', '--groundtruth_rate=inf'],
     ['groundtruth_rate=inf']),
    ('synthetic-inf_speed', Y, ['--output_dir={out}', '--speed=inf'], ['speed=inf']),
    ('synthetic-negative_seed', Y, ['--output_dir={out}', '--seed=-1'], ['seed=-1']),
    ('synthetic-tiny_fps', Y, ['--output_dir={out}', '--num_frames=2', '--fps=1e-9'],
     ['fps=1e-09', 'ground-truth poses']),
    ('synthetic-negative_workers', Y, ['--output_dir={out}', '--num_workers=-1'],
     ['--num_workers=-1']),
    ('synthetic-positional_argument', Y, ['--output_dir={out}', 'stray'], ['stray']),

    # vid2depth_indoor/train.py
    ('train-unknown_flag', T, ['--data_dir={data}', '--checkpoint_dir={out}', '--bogus_flag=1'],
     ['bogus_flag']),
    ('train-missing_checkpoint_dir', T, ['--data_dir={data}'], ['--checkpoint_dir']),
    ('train-missing_data_dir', T, ['--checkpoint_dir={out}'], ['--data_dir']),
    ('train-no_train_list', T, ['--data_dir={empty}', '--checkpoint_dir={out}'],
     ['{empty}/train.txt', 'gen_data']),
    ('train-size_not_the_data', T, ['--data_dir={data}', '--checkpoint_dir={out}',
                                    '--img_width=128', '--img_height=32'],
     ['strip is 192x32', '384x32', '--img_width']),
    ('train-positional_argument', T, ['--data_dir={data}', '--checkpoint_dir={out}', 'stray'],
     ['stray']),
    ('train-missing_flagfile', T, ['--flagfile={flagfile_missing}'], ['{flagfile_missing}']),
    ('train-width_not_divisible', T, ['--data_dir={data}', '--checkpoint_dir={out}',
                                      '--img_width=60', '--img_height=32'], ['60x32']),
    ('train-negative_width', T, ['--data_dir={data}', '--checkpoint_dir={out}',
                                 '--img_width=-64'], ['-64x']),
    ('train-nan_learning_rate', T, ['--data_dir={data}', '--checkpoint_dir={out}',
                                    '--learning_rate=nan'], ['learning_rate=nan']),
    ('train-inf_learning_rate', T, ['--data_dir={data}', '--checkpoint_dir={out}',
                                    '--learning_rate=inf'], ['learning_rate=inf']),
    ('train-inf_smooth_weight', T, ['--data_dir={data}', '--checkpoint_dir={out}',
                                    '--smooth_weight=inf'], ['smooth_weight=inf']),
    ('train-negative_ssim_weight', T, ['--data_dir={data}', '--checkpoint_dir={out}',
                                       '--ssim_weight=-1'], ['ssim_weight=-1']),
    ('train-beta1_above_one', T, ['--data_dir={data}', '--checkpoint_dir={out}', '--beta1=1.5'],
     ['beta1=1.5']),
    ('train-zero_batch', T, ['--data_dir={data}', '--checkpoint_dir={out}', '--batch_size=0'],
     ['batch_size=0']),
    ('train-negative_parallel_calls', T, ['--data_dir={data}', '--checkpoint_dir={out}',
                                          '--num_parallel_calls=-5'], ['num_parallel_calls=-5']),
    ('train-nan_disp_scaling', T, ['--data_dir={data}', '--checkpoint_dir={out}',
                                   '--disp_scaling=nan'], ['disp_scaling=nan']),
    ('train-unknown_loss_mode', T, ['--data_dir={data}', '--checkpoint_dir={out}',
                                    '--loss_mode=bogus'], ['--loss_mode=bogus']),
    ('train-negative_steps', T, ['--data_dir={data}', '--checkpoint_dir={out}',
                                 '--train_steps=-1'], ['train_steps=-1']),
    ('train-translation_length_without_direction', T, [
        '--data_dir={data}', '--checkpoint_dir={out}', '--translation_length=estimated'],
     ['translation_length=estimated', '--translation_direction=estimated']),
    ('train-translation_lengths_missing', T, [
        '--data_dir={data}', '--checkpoint_dir={out}', '--translation_direction=estimated',
        '--translation_length=estimated', *TINY],
     ['_trans.txt', '--rectify=estimated', '--translation_length=estimated'], TF),
    ('train-corrupt_strip', T, ['--data_dir={data_corrupt_strip}', '--checkpoint_dir={out}',
                                *TINY], ['{corrupt_strip}'], TF),
    ('train-pretrained_ckpt_is_a_saved_model', T, ['--data_dir={data}', '--checkpoint_dir={out}',
                                                   '--pretrained_ckpt={saved_model}', *TINY],
     ['--pretrained_ckpt={saved_model}', 'exported SavedModel', 'training checkpoint folder']),
    ('train-pretrained_ckpt_is_saved_model_variables', T, [
        '--data_dir={data}', '--checkpoint_dir={out}',
        '--pretrained_ckpt={saved_model}/variables/variables', *TINY],
     ['{saved_model} is an exported SavedModel', 'training checkpoint folder']),
    ('train-nan_cam_file', T, ['--data_dir={data_bad_cam}', '--checkpoint_dir={out}', *TINY],
     ['{bad_cam}'], TF),
    ('train-checkpoint_dir_in_use', T, ['--data_dir={data}', '--checkpoint_dir={locked}', *TINY],
     ['--checkpoint_dir={locked}', 'in use by another training', 'process {holder_pid}']),
    ('train-config_json_disagrees_with_checkpoint', T, ['--data_dir={data}',
                                                        '--checkpoint_dir={ckpt_resized_train}',
                                                        *TINY],
     ['{ckpt_resized_train}/config.json', 'img_height=64', 'img_height=32'], TF),
    ('train-checkpoint_dir_is_data_dir', T, ['--data_dir={data}', '--checkpoint_dir={data}'],
     ['--checkpoint_dir={data}', '--data_dir', 'is the input']),
    ('train-checkpoint_dir_is_val_list', T, ['--data_dir={data}', '--val_list={test_list_copy}',
                                             '--checkpoint_dir={test_list_copy}'],
     ['--checkpoint_dir={test_list_copy}', '--val_list', 'is the input']),

    # vid2depth_indoor/export.py
    ('export-unknown_flag', E, ['--checkpoint_dir={ckpt}', '--bogus_flag=1'], ['bogus_flag']),
    ('export-missing_checkpoint_dir_flag', E, ['--export_dir={out}'], ['--checkpoint_dir']),
    ('export-missing_checkpoint_dir', E, ['--checkpoint_dir={nope}', '--export_dir={out}'],
     ['--checkpoint_dir={nope}']),
    ('export-checkpoint_dir_is_a_file', E, ['--checkpoint_dir={afile}', '--export_dir={out}'],
     ['--checkpoint_dir={afile}', 'is a file']),
    ('export-no_config', E, ['--checkpoint_dir={empty}', '--export_dir={out}'],
     ['{empty}/config.json']),
    ('export-corrupt_config', E, ['--checkpoint_dir={cfg_corrupt}', '--export_dir={out}'],
     ['{cfg_corrupt}/config.json', 'not a valid']),
    ('export-empty_config', E, ['--checkpoint_dir={cfg_empty}', '--export_dir={out}'],
     ['{cfg_empty}/config.json']),
    ('export-unknown_config_section', E, ['--checkpoint_dir={cfg_unknown}', '--export_dir={out}'],
     ['{cfg_unknown}/config.json', 'bogus']),
    ('export-bad_config_value', E, ['--checkpoint_dir={cfg_bad_value}', '--export_dir={out}'],
     ['{cfg_bad_value}/config.json', '-5x']),
    ('export-config_is_a_folder', E, ['--checkpoint_dir={cfg_folder}', '--export_dir={out}'],
     ['{cfg_folder}/config.json']),
    ('export-nothing_to_do', E, ['--checkpoint_dir={ckpt}'], ['--export_dir', '--tflite_path']),
    ('export-tflite_bfloat16', E, ['--checkpoint_dir={ckpt}', '--tflite_path={out}/d.tflite',
                                   '--precision=bfloat16'], ['--precision=bfloat16', 'float16']),
    ('export-tflite_int8_without_data', E, ['--checkpoint_dir={ckpt}',
                                            '--tflite_path={out}/d.tflite',
                                            '--tflite_quantization=int8'],
     ['--tflite_quantization=int8', '--representative_data']),
    ('export-tflite_exists', E, ['--checkpoint_dir={ckpt}', '--tflite_path={afile}'],
     ['{afile}', '--overwrite']),
    ('export-export_dir_under_a_file', E, ['--checkpoint_dir={ckpt}',
                                           '--export_dir={afile}/sm'],
     ['--export_dir', 'is a file, not a folder']),
    ('export-zero_representative_frames', E, ['--checkpoint_dir={ckpt}', '--export_dir={out}',
                                              '--representative_frames=0'],
     ['--representative_frames=0']),
    ('export-unknown_batch_norm', E, ['--checkpoint_dir={ckpt}', '--export_dir={out}',
                                      '--batch_norm=bogus'], ['--batch_norm=bogus']),
    ('export-positional_argument', E, ['--checkpoint_dir={ckpt}', '--export_dir={out}', 'stray'],
     ['stray']),
    ('export-export_dir_is_checkpoint_dir', E, ['--checkpoint_dir={ckpt}', '--export_dir={ckpt}',
                                                '--overwrite'],
     ['--export_dir={ckpt}', '--checkpoint_dir', 'is the input']),
    ('export-overwrite_with_a_users_file', E, ['--checkpoint_dir={ckpt}',
                                               '--export_dir={sm_notes}', '--overwrite'],
     ['{sm_notes}', 'notes.txt']),
    ('export-tflite_path_is_export_dir', E, ['--checkpoint_dir={ckpt}', '--export_dir={out}',
                                             '--tflite_path={out}'],
     ['--export_dir', '--tflite_path', 'the same path']),
    ('export-float16_with_representative_data', E, [
        '--checkpoint_dir={ckpt}', '--tflite_path={out}.tflite', '--tflite_quantization=float16',
        '--representative_data={images}'],
     ['--representative_data={images}', 'int8 only', '--tflite_quantization=float16']),
    ('export-no_checkpoint_in_folder', E, ['--checkpoint_dir={ckpt}', '--export_dir={out}'],
     ['{ckpt}', 'no checkpoint'], TF),
    ('export-config_json_disagrees_with_checkpoint', E, ['--checkpoint_dir={ckpt_resized}',
                                                         '--export_dir={out}'],
     ['{ckpt_resized}/config.json', 'img_height=64', 'img_height=32', 'put back'], TF),
    ('export-old_checkpoint_without_config_json', E, ['--checkpoint_dir={ckpt_old}',
                                                      '--export_dir={out}'],
     ['{ckpt_old}/config.json', 'stores no config', 'put back'], TF),

    # vid2depth_indoor/elwf_inference.py (the model folder is only checked to exist first)
    ('elwf-unknown_flag', L, ['--model_dirs={empty}', '--bogus_flag=1'], ['bogus_flag']),
    ('elwf-missing_model_dirs', L, ['--input={images}', '--output_dir={out}'], ['--model_dirs']),
    ('elwf-missing_model_dir', L, ['--model_dirs={nope}', '--input={images}',
                                   '--output_dir={out}'], ['{nope}']),
    ('elwf-model_dir_is_a_file', L, ['--model_dirs={afile}', '--input={images}',
                                     '--output_dir={out}'], ['{afile}']),
    ('elwf-nothing_to_do', L, ['--model_dirs={empty}'], ['--input']),
    ('elwf-missing_input', L, ['--model_dirs={empty}', '--input={nope}', '--output_dir={out}'],
     ['--input={nope}']),
    ('elwf-empty_image_folder', L, ['--model_dirs={empty}', '--input={empty}',
                                    '--output_dir={out}'], ['{empty}', 'no images']),
    ('elwf-empty_test_list', L, ['--model_dirs={empty}', '--input={empty_test_list}',
                                 '--output_dir={out}'], ['{empty_test_list}', 'no frames']),
    ('elwf-bad_test_list', L, ['--model_dirs={empty}', '--input={bad_test_list}',
                               '--output_dir={out}'], ['{bad_test_list}']),
    ('elwf-unreadable_video', L, ['--model_dirs={empty}', '--input={afile}',
                                  '--output_dir={out}'], ['{afile}', 'OpenCV cannot open']),
    ('elwf-input_without_output_dir', L, ['--model_dirs={empty}', '--input={images}'],
     ['--output_dir']),
    ('elwf-output_dir_is_a_file', L, ['--model_dirs={empty}', '--input={images}',
                                      '--output_dir={afile}'], ['--output_dir={afile}']),
    ('elwf-output_dir_under_a_file', L, ['--model_dirs={empty}', '--input={images}',
                                         '--output_dir={afile}/out'],
     ['--output_dir', 'is a file, not a folder']),
    ('elwf-output_dir_of_unrecorded_predictions', L, ['--model_dirs={empty}', '--input={images}',
                                                      '--output_dir={preds}'],
     ['{preds}', '--overwrite']),
    ('elwf-zero_filter_size', L, ['--model_dirs={empty}', '--input={images}',
                                  '--output_dir={out}', '--filter_size=0'], ['filter_size=0']),
    ('elwf-zero_batch', L, ['--model_dirs={empty}', '--input={images}', '--output_dir={out}',
                            '--batch_size=0'], ['batch_size=0']),
    ('elwf-nan_preview_percentile', L, ['--model_dirs={empty}', '--input={images}',
                                        '--output_dir={out}', '--preview_percentile=nan'],
     ['preview_percentile=nan']),
    ('elwf-negative_max_frames', L, ['--model_dirs={empty}', '--input={images}',
                                     '--output_dir={out}', '--max_frames=-1'],
     ['--max_frames=-1']),
    ('elwf-nan_depth_scale', L, ['--model_dirs={empty}', '--input={images}',
                                 '--output_dir={out}', '--depth_png', '--depth_scale=nan'],
     ['--depth_scale=nan']),
    ('elwf-negative_depth_scale', L, ['--model_dirs={empty}', '--input={images}',
                                      '--output_dir={out}', '--depth_png', '--depth_scale=-1'],
     ['--depth_scale=-1']),
    ('elwf-pp_with_two_models', L, ['--model_dirs={empty},{empty}', '--combine=pp',
                                    '--input={images}', '--output_dir={out}'], ['--combine=pp']),
    ('elwf-unknown_filter', L, ['--model_dirs={empty}', '--filter=mean'], ['--filter=mean']),
    ('elwf-tflite_median', L, ['--model_dirs={empty}', '--tflite_path={out}/e.tflite',
                               '--filter=median'], ['MedianFilter2D', '--filter=max']),
    ('elwf-positional_argument', L, ['--model_dirs={empty}', 'stray'], ['stray']),
    ('elwf-output_dir_is_input', L, ['--model_dirs={model_stub}', '--input={images}',
                                     '--output_dir={images}'],
     ['--output_dir={images}', '--input', 'is the input']),
    ('elwf-output_dir_is_a_model_dir', L, ['--model_dirs={model_stub}', '--input={images}',
                                           '--output_dir={model_stub}'],
     ['--output_dir', '--model_dirs', 'is the input']),
    ('elwf-export_dir_in_output_dir', L, ['--model_dirs={model_stub}', '--input={images}',
                                          '--output_dir={out}', '--export_dir={out}/sm'],
     ['--output_dir', '--export_dir', 'contains']),
    ('elwf-overwrite_with_a_users_npy', L, ['--model_dirs={model_stub}', '--input={images}',
                                            '--output_dir={user_preds}', '--filter=none',
                                            '--overwrite'],
     ['{user_preds}', 'precious.npy', 'did not write']),
    ('elwf-float16_with_representative_data', L, [
        '--model_dirs={empty}', '--tflite_path={out}.tflite', '--filter=none',
        '--tflite_quantization=float16', '--representative_data={images}'],
     ['--representative_data={images}', 'int8 only', '--tflite_quantization=float16']),
    ('elwf-missing_flagfile', L, ['--flagfile={flagfile_missing}'], ['{flagfile_missing}']),
    ('elwf-corrupt_saved_model', L, ['--model_dirs={pb_corrupt}', '--input={images}',
                                     '--output_dir={out}', '--filter=none'],
     ['{pb_corrupt}/saved_model.pb', 'corrupt'], TF),

    # vid2depth_indoor/stream.py
    ('stream-unknown_flag', S, ['--input={video}', '--bogus_flag=1'], ['bogus_flag']),
    ('stream-no_input', S, ['--model_dirs={empty}'], ['--input']),
    ('stream-missing_video', S, ['--input={nope}', '--model_dirs={empty}'], ['--input={nope}']),
    ('stream-input_is_a_folder', S, ['--input={empty}', '--model_dirs={empty}'],
     ['--input={empty}']),
    ('stream-no_model', S, ['--input={video}'], ['--model_dirs', '--pipeline_dir']),
    ('stream-two_kinds_of_model', S, ['--input={video}', '--model_dirs={empty}',
                                      '--pipeline_dir={empty}'], ['--pipeline_dir']),
    ('stream-missing_model_dir', S, ['--input={video}', '--model_dirs={nope}'], ['{nope}']),
    ('stream-missing_tflite', S, ['--input={video}', '--tflite_path={nope}'],
     ['--tflite_path={nope}']),
    ('stream-zero_batch', S, ['--input={video}', '--model_dirs={empty}', '--batch_size=0'],
     ['batch_size=0']),
    ('stream-negative_threads', S, ['--input={video}', '--model_dirs={empty}', '--threads=-1'],
     ['--threads=-1']),
    ('stream-negative_max_frames', S, ['--input={video}', '--model_dirs={empty}',
                                       '--max_frames=-1'], ['--max_frames=-1']),
    ('stream-nan_fps', S, ['--input={video}', '--model_dirs={empty}', '--fps=nan',
                           '--output_video={out}.avi'], ['--fps=nan']),
    ('stream-negative_fps', S, ['--input={video}', '--model_dirs={empty}', '--fps=-5',
                                '--output_video={out}.avi'], ['--fps=-5']),
    ('stream-zero_queue', S, ['--input={video}', '--model_dirs={empty}', '--queue_size=0'],
     ['queue_size=0']),
    ('stream-output_video_is_a_folder', S, ['--input={video}', '--model_dirs={empty}',
                                            '--output_video={empty}'],
     ['--output_video={empty}']),
    ('stream-output_video_under_a_file', S, ['--input={video}', '--model_dirs={empty}',
                                             '--output_video={afile}/x.avi'],
     ['--output_video', 'is a file, not a folder']),
    ('stream-arrays_dir_under_a_file', S, ['--input={video}', '--model_dirs={empty}',
                                           '--arrays_dir={afile}/arrays'],
     ['--arrays_dir', 'is a file, not a folder']),
    ('stream-pp_with_two_models', S, ['--input={video}', '--model_dirs={empty},{empty}',
                                      '--combine=pp'], ['--combine=pp']),
    ('stream-positional_argument', S, ['--input={video}', '--model_dirs={empty}', 'stray'],
     ['stray']),
    ('stream-output_video_is_input', S, ['--input={video_copy}', '--model_dirs={model_stub}',
                                         '--output_video={video_copy}'],
     ['--output_video={video_copy}', '--input', 'is the input']),
    ('stream-output_video_in_arrays_dir', S, ['--input={video}', '--model_dirs={model_stub}',
                                              '--arrays_dir={out}', '--output_video={out}/v.avi'],
     ['--arrays_dir', '--output_video', 'contains']),
    ('stream-overwrite_with_a_users_npy', S, ['--input={video}', '--model_dirs={model_stub}',
                                              '--arrays_dir={stream_arrays}', '--overwrite'],
     ['{stream_arrays}', 'precious.npy', 'did not write']),
    ('stream-arrays_dir_of_elwf_predictions', S, ['--input={video}', '--model_dirs={model_stub}',
                                                  '--arrays_dir={elwf_preds}', '--overwrite'],
     ['{elwf_preds}', 'holds 4 elwf_inference output files']),
    ('stream-not_a_tflite_model', S, ['--input={video}', '--tflite_path={afile}'],
     ['{afile}', 'not a TensorFlow Lite model'], TF),

    # vid2depth_indoor/evaluate.py
    ('evaluate-unknown_flag', V, ['--test_list={test_list}', '--bogus_flag=1'], ['bogus_flag']),
    ('evaluate-no_frames_given', V, ['--predictions={preds}'], ['--test_list']),
    ('evaluate-missing_test_list', V, ['--test_list={nope}', '--predictions={preds}'],
     ['{nope}']),
    ('evaluate-folder_without_test_list', V, ['--test_list={empty}', '--predictions={preds}'],
     ['{empty}/test.txt']),
    ('evaluate-empty_test_list', V, ['--test_list={empty_test_list}', '--predictions={preds}'],
     ['{empty_test_list}', 'no frames']),
    ('evaluate-bad_test_list', V, ['--test_list={bad_test_list}', '--predictions={preds}'],
     ['{bad_test_list}']),
    ('evaluate-zero_byte_test_list', V, ['--test_list={zero_bytes}', '--predictions={preds}'],
     ['{zero_bytes}']),
    ('evaluate-missing_predictions', V, ['--test_list={test_list}', '--predictions={nope}'],
     ['--predictions', '{nope}']),
    ('evaluate-predictions_is_a_file', V, ['--test_list={test_list}', '--predictions={afile}'],
     ['--predictions', '{afile}']),
    ('evaluate-nan_min_depth', V, ['--test_list={test_list}', '--predictions={preds}',
                                   '--min_depth=nan'], ['min_depth=nan']),
    ('evaluate-inf_max_depth', V, ['--test_list={test_list}', '--predictions={preds}',
                                   '--max_depth=inf'], ['max_depth=inf']),
    ('evaluate-min_above_max_depth', V, ['--test_list={test_list}', '--predictions={preds}',
                                         '--min_depth=5', '--max_depth=1'],
     ['min_depth=5.0', 'max_depth=1.0']),
    ('evaluate-zero_depth_scale', V, ['--test_list={test_list}', '--predictions={preds}',
                                      '--depth_scale=0'], ['depth_scale=0']),
    ('evaluate-inf_depth_scale', V, ['--test_list={test_list}', '--predictions={preds}',
                                     '--depth_scale=inf'], ['depth_scale=inf']),
    ('evaluate-negative_height', V, ['--test_list={test_list}', '--predictions={preds}',
                                     '--img_height=-1', '--img_width=64'], ['img_height=-1']),
    ('evaluate-unknown_scaling', V, ['--test_list={test_list}', '--scaling=bogus'],
     ['--scaling=bogus']),
    ('evaluate-csv_under_a_file', V, ['--test_list={test_list}', '--predictions={preds}',
                                      '--output_csv={afile}/x.csv'],
     ['--output_csv', 'is a file, not a folder']),
    ('evaluate-markdown_under_a_file', V, ['--test_list={test_list}', '--predictions={preds}',
                                           '--markdown={afile}/x.md'],
     ['--markdown', 'is a file, not a folder']),
    ('evaluate-csv_is_a_folder', V, ['--test_list={test_list}', '--predictions={preds}',
                                     '--output_csv={empty}'], ['--output_csv={empty}']),
    ('evaluate-name_used_twice', V, ['--test_list={test_list}', '--predictions=a={preds},a={preds}'],
     ['--predictions', "'a'"]),
    ('evaluate-name_missing', V, ['--test_list={test_list}', '--predictions==x'],
     ['--predictions', "'=x'"]),
    ('evaluate-missing_egomotion_predictions', V, ['--test_list={test_list}',
                                                   '--egomotion_predictions={nope}'],
     ['--egomotion_predictions', '{nope}']),
    ('evaluate-negative_egomotion_stride', V, ['--test_list={test_list}',
                                               '--egomotion_stride=-2',
                                               '--egomotion_predictions={preds}'],
     ['--egomotion_stride=-2']),
    ('evaluate-unknown_flipped_name', V, ['--test_list={test_list}', '--flipped_egomotion=x'],
     ['--flipped_egomotion', "'x'"]),
    ('evaluate-test_list_and_associations', V, ['--test_list={test_list}',
                                                '--associations={bad_test_list}'],
     ['--test_list', '--associations']),
    ('evaluate-missing_associations', V, ['--associations={nope}', '--predictions={preds}'],
     ['{nope}']),
    ('evaluate-bad_associations', V, ['--associations={bad_test_list}', '--predictions={preds}'],
     ['{bad_test_list}:1']),
    ('evaluate-sequence_without_depth_list', V, ['--dataset_dir={empty}',
                                                 '--predictions={preds}'], ['{empty}/depth.txt']),
    ('evaluate-positional_argument', V, ['--test_list={test_list}', 'stray'], ['stray']),
    ('evaluate-list_of_another_sequence', V, ['--test_list={test_list}',
                                              '--dataset_dir={seq_other}',
                                              '--predictions={preds}'],
     ['{test_list}', 'frames are not in the sequence {seq_other}', 'made from {seq}']),
    ('evaluate-predictions_of_another_sequence', V, ['--test_list={test_list}',
                                                     '--predictions={preds_other}'],
     ['preds_other: 0 of 6 frames evaluated', 'missing_prediction: 6', 'another sequence']),
    ('evaluate-all_ground_truth_unreadable', V, ['--test_list={test_list}',
                                                 '--dataset_dir={seq_truncated_depth}'],
     ['0 of 6 frames evaluated', 'unreadable_ground_truth: 6']),
    ('evaluate-csv_is_test_list', V, ['--test_list={test_list_copy}', '--predictions={preds}',
                                      '--output_csv={test_list_copy}'],
     ['--output_csv={test_list_copy}', '--test_list', 'is the input']),
    ('evaluate-markdown_is_csv', V, ['--test_list={test_list}', '--predictions={preds}',
                                     '--output_csv={out}.csv', '--markdown={out}.csv'],
     ['--output_csv', '--markdown', 'the same path']),

    # vid2depth_indoor/predict_egomotion.py ({pb_stub} passes the checks made before loading)
    ('egomotion-unknown_flag', P, ['--model_dir={pb_stub}', '--bogus_flag=1'], ['bogus_flag']),
    ('egomotion-missing_model_dir_flag', P, ['--dataset_dir={seq}', '--output_dir={out}'],
     ['--model_dir']),
    ('egomotion-missing_model_dir', P, ['--model_dir={nope}', '--dataset_dir={seq}',
                                        '--output_dir={out}'], ['--model_dir={nope}']),
    ('egomotion-model_dir_is_a_file', P, ['--model_dir={afile}', '--dataset_dir={seq}',
                                          '--output_dir={out}'], ['--model_dir={afile}']),
    ('egomotion-not_a_saved_model', P, ['--model_dir={empty}', '--dataset_dir={seq}',
                                        '--output_dir={out}'], ['{empty}', 'saved_model.pb']),
    ('egomotion-missing_dataset_dir', P, ['--model_dir={pb_stub}', '--dataset_dir={nope}',
                                          '--output_dir={out}'], ['--dataset_dir={nope}']),
    ('egomotion-folder_without_rgb_txt', P, ['--model_dir={pb_stub}', '--dataset_dir={empty}',
                                             '--output_dir={out}'], ['{empty}/rgb.txt']),
    ('egomotion-no_frames_listed', P, ['--model_dir={pb_stub}', '--dataset_dir={seq_no_frames}',
                                       '--output_dir={out}'], ['{seq_no_frames}/rgb.txt']),
    ('egomotion-nan_timestamp', P, ['--model_dir={pb_stub}', '--dataset_dir={seq_nan_time}',
                                    '--output_dir={out}'], ['rgb.txt:7', "'nan'"]),
    ('egomotion-output_holds_predictions', P, ['--model_dir={pb_stub}', '--dataset_dir={seq}',
                                               '--output_dir={preds}'],
     ['--output_dir={preds}', '--overwrite']),
    ('egomotion-output_is_a_file', P, ['--model_dir={pb_stub}', '--dataset_dir={seq}',
                                       '--output_dir={afile}'], ['--output_dir={afile}']),
    ('egomotion-zero_sample_every', P, ['--model_dir={pb_stub}', '--dataset_dir={seq}',
                                        '--output_dir={out}', '--sample_every=0'],
     ['--sample_every=0']),
    ('egomotion-seq_length_one', P, ['--model_dir={pb_stub}', '--dataset_dir={seq}',
                                     '--output_dir={out}', '--seq_length=1'], ['--seq_length=1']),
    ('egomotion-negative_batch', P, ['--model_dir={pb_stub}', '--dataset_dir={seq}',
                                     '--output_dir={out}', '--batch_size=-3'],
     ['--batch_size=-3']),
    ('egomotion-negative_height', P, ['--model_dir={pb_stub}', '--dataset_dir={seq}',
                                      '--output_dir={out}', '--img_height=-1'],
     ['--img_height=-1']),
    ('egomotion-positional_argument', P, ['--model_dir={pb_stub}', 'stray'], ['stray']),
    ('egomotion-overwrite_with_a_users_npy', P, ['--model_dir={pb_stub}', '--dataset_dir={seq}',
                                                 '--output_dir={ego_out}', '--overwrite'],
     ['{ego_out}', 'precious.npy', 'did not write']),
    ('egomotion-output_dir_is_dataset_dir', P, ['--model_dir={pb_stub}',
                                                '--dataset_dir={nest}/seq',
                                                '--output_dir={nest}/seq'],
     ['--output_dir', '--dataset_dir', 'is the input']),
    ('egomotion-corrupt_saved_model', P, ['--model_dir={pb_corrupt}', '--dataset_dir={seq}',
                                          '--output_dir={out}'],
     ['{pb_corrupt}/saved_model.pb', 'corrupt'], TF),

    # vid2depth_indoor/import_vid2depth.py
    ('import-unknown_flag', M, ['--checkpoint={nope}', '--bogus_flag=1'], ['bogus_flag']),
    ('import-missing_checkpoint_flag', M, ['--output_dir={out}'], ['--checkpoint']),
    ('import-missing_output_dir_flag', M, ['--checkpoint={nope}'], ['--output_dir']),
    ('import-width_not_divisible', M, ['--checkpoint={nope}', '--output_dir={out}',
                                       '--img_width=100'], ['100x128']),
    ('import-zero_height', M, ['--checkpoint={nope}', '--output_dir={out}', '--img_height=0'],
     ['x0 ']),
    ('import-seq_length_one', M, ['--checkpoint={nope}', '--output_dir={out}', '--seq_length=1'],
     ['seq_length=1']),
    ('import-unknown_networks', M, ['--checkpoint={nope}', '--output_dir={out}',
                                    '--networks=all'], ['--networks=all']),
    ('import-positional_argument', M, ['--checkpoint={nope}', '--output_dir={out}', 'stray'],
     ['stray']),
    ('import-output_dir_holds_checkpoint', M, ['--checkpoint={ckpt}/model-1',
                                               '--output_dir={ckpt}'],
     ['--output_dir={ckpt}', '--checkpoint', 'contains the input']),
    ('import-missing_checkpoint', M, ['--checkpoint={nope}/model-1', '--output_dir={out}'],
     ['{nope}/model-1', 'not a readable TF checkpoint'], TF),
    ('import-checkpoint_is_a_text_file', M, ['--checkpoint={afile}', '--output_dir={out}'],
     ['{afile}', 'not a readable TF checkpoint'], TF),
]

CASE_IDS = [case[0] for case in CASES]
assert len(set(CASE_IDS)) == len(CASE_IDS), 'duplicate case ids'
PROGRAMS = sorted({case[1] for case in CASES})


def _fill(text, world, case_id):
  out = os.path.join(world['out'], case_id)  # Every case its own (never created) output path.
  return text.format(**dict(world, out=out))


NO_TENSORFLOW = 'imported TensorFlow, but the case table says it is refused before TensorFlow'


def _no_tensorflow(root):
  """A folder whose `tensorflow` package raises on import. On PYTHONPATH it shadows the real
  one, so a case listed as refused before TensorFlow fails loudly (a traceback naming
  NO_TENSORFLOW) if its program imports TensorFlow after all, instead of only taking longer."""
  (root / 'tensorflow').mkdir(parents=True)
  (root / 'tensorflow' / '__init__.py').write_text(f'raise RuntimeError({NO_TENSORFLOW!r})\n')
  return str(root)


def _refused_before_tensorflow(case) -> bool:
  """Whether the table lists the case as refused before TensorFlow (TF, a fifth item, marks
  the others)."""
  return len(case) < 5


def _run(case, world):
  case_id, program, args = case[:3]
  argv = [_fill(a, world, case_id) for a in args]
  env = dict(os.environ,
             PYTHONPATH=world['no_tensorflow'] if _refused_before_tensorflow(case) else '',
             TF_CPP_MIN_LOG_LEVEL='2', CUDA_VISIBLE_DEVICES='')
  start = time.perf_counter()
  result = subprocess.run([sys.executable, str(REPO_ROOT / program), *argv], capture_output=True,
                          text=True, timeout=300, cwd=REPO_ROOT, env=env)
  result.seconds = time.perf_counter() - start
  return result


@pytest.fixture(scope='module')
def results(request, world):
  """{case id: CompletedProcess} of the selected cases, run a few at a time on first use."""
  selected = {item.callspec.params['case'][0] for item in request.session.items
              if getattr(item, 'callspec', None) and 'case' in item.callspec.params
              and item.module is request.module}
  cases = [case for case in CASES if case[0] in selected]
  workers = max(2, min(4, os.cpu_count() or 2))
  with concurrent.futures.ThreadPoolExecutor(workers) as pool:
    # The TensorFlow cases first: they are the long ones.
    order = sorted(cases, key=_refused_before_tensorflow)
    futures = {case[0]: pool.submit(_run, case, world) for case in order}
    done = {case_id: future.result() for case_id, future in futures.items()}
  if os.environ.get('VID2DEPTH_MATRIX_TIMES'):
    with open(os.environ['VID2DEPTH_MATRIX_TIMES'], 'w') as f:
      for case_id, result in sorted(done.items(), key=lambda kv: -kv[1].seconds):
        f.write(f'{result.seconds:6.1f} {case_id}\n')
  return done


@pytest.mark.parametrize('case', CASES, ids=CASE_IDS)
def test_bad_input_is_one_line(case, world, results):
  case_id, program, _, fragments = case[:4]
  assert NO_TENSORFLOW not in results[case_id].stderr, (case_id, results[case_id].stderr[-3000:])
  line = check_one_line_error(results[case_id], [_fill(f, world, case_id) for f in fragments])
  if _refused_before_tensorflow(case):  # No output was written at its output path (at
    # most the settings and files records of a run that stopped early, which the next run
    # replaces).
    target = _fill('{out}', world, case_id)
    written = [os.path.join(d, n) for d, _, names in os.walk(target) for n in names
               if not n.endswith(('.json', '.files'))]
    assert not written, (program, line, written)


def test_every_program_and_class_is_covered():
  """The table reaches every program, and each program at least an unknown flag and a bad
  path; a case that could not fail would be a defect, so each names something to look for."""
  assert set(PROGRAMS) == {G, Y, T, E, L, S, V, P, M}
  for program in PROGRAMS:
    ids = [c[0] for c in CASES if c[1] == program]
    assert any(i.endswith('unknown_flag') for i in ids), program
    assert any(i.endswith('positional_argument') for i in ids), program
    assert any('missing' in i for i in ids), program
  assert all(case[3] for case in CASES)


# ----------------------------------------------------------------------------------------------
# The SavedModel signatures, in-process, with wrong shapes and dtypes.

@pytest.fixture(scope='module')
def loaded(module_tmp):
  """A tiny 64x32, seq_length 3 export, loaded. TensorFlow is imported here, not at module
  level: once it is loaded, conftest's per-test clean-up costs about 0.6 s a test."""
  from vid2depth_indoor import export_lib  # pylint: disable=import-outside-toplevel
  from vid2depth_indoor import train_lib  # pylint: disable=import-outside-toplevel
  experiment = config_lib.ExperimentConfig(
      data=config_lib.DataConfig(img_height=32, img_width=64, seq_length=3))
  model = train_lib.build_model(experiment)
  export_dir = export_lib.export_saved_model(model, experiment,
                                             str(module_tmp('sm') / 'sm'))
  return export_lib.load(export_dir)


def _u8(*shape):
  return np.zeros(shape, np.uint8)


# (id, call, expected text of the first line of the error). The wrappers raise ExportError; the
# raw signatures raise TensorFlow's errors.
SIGNATURE_CASES = [
    ('depth-float32', lambda m: m.depth(np.zeros((1, 32, 64, 3), np.float32)), 'float32'),
    ('depth-no_batch_axis', lambda m: m.depth(_u8(32, 64, 3)), 'batch axis'),
    ('depth-wrong_width', lambda m: m.depth(_u8(1, 32, 80, 3)), '[B, 32, 64, 3]'),
    ('depth-four_channels', lambda m: m.depth(_u8(1, 32, 64, 4)), '[B, 32, 64, 3]'),
    ('egomotion-six_channels', lambda m: m.egomotion(_u8(1, 32, 64, 6)), '[B, 32, 64, 9]'),
    ('egomotion-float64', lambda m: m.egomotion(np.zeros((1, 32, 64, 9))), 'float64'),
    ('raw_depth-float32', lambda m: m.signature('depth')(
        image=_tf().zeros((1, 32, 64, 3), _tf().float32)), 'uint8'),
    ('raw_depth-four_channels', lambda m: m.signature('depth')(image=_tf().zeros(
        (1, 32, 64, 4), _tf().uint8)), '3'),
    ('raw_depth-wrong_height', lambda m: m.signature('depth')(image=_tf().zeros(
        (1, 48, 64, 3), _tf().uint8)), 'uint8 [B, 32, 64, 3]'),
    ('raw_egomotion-wrong_width', lambda m: m.signature('egomotion')(image_stack=_tf().zeros(
        (1, 32, 80, 9), _tf().uint8)), '[B, 32, 64, 9]'),
    ('raw_depth-no_batch_axis', lambda m: m.signature('depth')(image=_tf().zeros(
        (32, 64, 3), _tf().uint8)), 'a batch axis is missing'),
    ('raw_egomotion-no_batch_axis', lambda m: m.signature('egomotion')(image_stack=_tf().zeros(
        (32, 64, 9), _tf().uint8)), 'a batch axis is missing'),
    ('raw_egomotion-int32', lambda m: m.signature('egomotion')(image_stack=_tf().zeros(
        (1, 32, 64, 9), _tf().int32)), 'uint8'),
]


def _tf():
  import tensorflow as tf  # pylint: disable=import-outside-toplevel
  return tf


@pytest.mark.parametrize('call, expected', [c[1:] for c in SIGNATURE_CASES],
                         ids=[c[0] for c in SIGNATURE_CASES])
def test_saved_model_signature_refuses(loaded, call, expected):  # pylint: disable=redefined-outer-name
  """The wrappers' ExportError is one line naming the expected input; TensorFlow's own error
  (the raw signature) names it in its first line or in the argument check."""
  tf = _tf()
  from vid2depth_indoor import export_lib  # pylint: disable=import-outside-toplevel
  with pytest.raises((export_lib.ExportError, TypeError, ValueError,
                      tf.errors.InvalidArgumentError)) as refused:
    call(loaded)
  error = refused.value
  message = getattr(error, 'message', None) or str(error)
  first = message.strip().splitlines()[0]  # What the programs print (one line).
  assert expected in message, message[:2000]
  if isinstance(error, export_lib.ExportError):
    assert '\n' not in str(error) and expected in first, str(error)
