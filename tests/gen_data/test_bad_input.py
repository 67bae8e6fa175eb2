"""Bad input: one-line errors naming the file and the fix, warnings for what can be skipped."""

import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from gen_data.common import GenDataError
from tests.gen_data import fakes

REPO = pathlib.Path(__file__).resolve().parents[2]


def _run_script(*args):
  env = dict(os.environ, PYTHONPATH='')
  return subprocess.run([sys.executable, str(REPO / 'gen_data' / 'gen_data.py'), *args],
                        capture_output=True, text=True, cwd=REPO, env=env, timeout=300)


def _assert_one_line_error(result, *needles):
  assert result.returncode != 0
  assert 'Traceback' not in result.stderr
  errors = [ln for ln in result.stderr.splitlines() if 'error' in ln]
  assert len(errors) == 1, result.stderr
  for needle in needles:
    assert needle in errors[0], errors[0]


def test_missing_rgb_txt(tmp_path):
  (tmp_path / 'seq').mkdir()
  result = _run_script(f'--dataset_dir={tmp_path / "seq"}', f'--data_dir={tmp_path / "out"}')
  _assert_one_line_error(result, 'rgb.txt', 'dataset_name=video')


def test_missing_flags_are_usage_errors(tmp_path):
  result = _run_script(f'--data_dir={tmp_path}')
  assert result.returncode != 0 and 'dataset_dir' in result.stderr
  assert 'Traceback' not in result.stderr


def test_too_few_frames(tmp_path):
  seq = fakes.write_sequence(tmp_path / 'seq', 8)
  result = _run_script(f'--dataset_dir={seq}', f'--data_dir={tmp_path / "out"}',
                       f'--intrinsics={fakes.FAKE_INTRINSICS}')
  _assert_one_line_error(result, '8 readable frames', 'spans 11', '--sample_every')


def test_depth_not_16_bit(tmp_path):
  seq = fakes.write_sequence(tmp_path / 'seq', 12, depth_bits=8)
  result = _run_script(f'--dataset_dir={seq}', f'--data_dir={tmp_path / "out"}',
                       f'--intrinsics={fakes.FAKE_INTRINSICS}')
  _assert_one_line_error(result, 'depth/', '16-bit PNG')


def test_preset_intrinsics_need_640x480(tmp_path):
  seq = fakes.write_sequence(tmp_path / 'seq', 12)
  with pytest.raises(GenDataError, match='640x480.*--intrinsics'):
    fakes.generate(seq, tmp_path / 'out', intrinsics='')


def test_truncated_frame_is_dropped_before_indexing(tmp_path):
  seq = fakes.write_sequence(tmp_path / 'seq', 30)
  names = fakes.stamps(seq)
  bad = seq / 'rgb' / f'{names[12]}.png'
  bad.write_bytes(bad.read_bytes()[:100])
  summary, reporter = fakes.generate(seq, tmp_path / 'out')
  assert summary.num_listed == 30 and summary.num_frames == 29
  assert list(summary.dropped) == [f'rgb/{names[12]}.png']
  assert any('unreadable' in w and names[12] in w for w in reporter.warnings)
  # Indexing skips it: the readable frames' index 15 is source frame 16.
  readable = names[:12] + names[13:]
  assert fakes.read_lines(tmp_path / 'out' / 'train.txt') == [
      f'seq {readable[i]}' for i in (5, 10, 15, 20)]
  # ... and it is not a test frame either.
  assert names[12] not in (tmp_path / 'out' / 'test.txt').read_text()


def test_frame_of_another_size_drops_its_snippets(tmp_path):
  # Passes the integrity check but cannot share the sequence's intrinsics.
  seq = fakes.write_sequence(tmp_path / 'seq', 31)
  names = fakes.stamps(seq)
  Image.fromarray(np.zeros((24, 32, 3), np.uint8)).save(seq / 'rgb' / f'{names[10]}.png')
  summary, reporter = fakes.generate(seq, tmp_path / 'out', num_threads=2)
  # Training frames 0, 5, ..., 30; frame 10 is in the snippets with targets 5, 10 and 15.
  assert fakes.read_lines(tmp_path / 'out' / 'train.txt') == [
      f'seq {names[i]}' for i in (20, 25)]
  assert '32x24' in summary.dropped[f'rgb/{names[10]}.png']
  assert any('snippets are dropped' in w for w in reporter.warnings)


def test_unpaired_depth_and_rgb_are_warned_about(tmp_path):
  seq = fakes.write_sequence(tmp_path / 'seq', 12, skip_depth=[3], extra_depth=[5.0])
  summary, reporter = fakes.generate(seq, tmp_path / 'out')
  names = fakes.stamps(seq)
  assert any('no depth frame' in w and names[3] in w for w in reporter.warnings)
  assert any('no rgb frame' in w and 'depth/1005.000000.png' in w for w in reporter.warnings)
  line = [ln for ln in fakes.read_lines(tmp_path / 'out' / 'test.txt') if ln.startswith(names[3])]
  assert line[0].split()[2] == '-'
  assert summary.num_test == 9 and summary.num_test_with_depth == 8  # frames 0, 5, 10 train


def test_all_frames_unreadable_is_fatal(tmp_path):
  seq = fakes.write_sequence(tmp_path / 'seq', 12)
  for p in (seq / 'rgb').iterdir():
    p.write_bytes(b'')
  with pytest.raises(GenDataError, match='0 readable frames'):
    fakes.generate(seq, tmp_path / 'out')


def test_sequence_folder_with_spaces_and_accents_is_listed(tmp_path):
  seq = fakes.write_sequence(tmp_path / 'sp ace é' / 'seq é x', 12)
  fakes.generate(seq, tmp_path / 'da ta ü', sample_every=2)
  from vid2depth_indoor.data import format as data_format  # pylint: disable=import-outside-toplevel
  entries = data_format.read_split_list(str(tmp_path / 'da ta ü' / 'train.txt'))
  assert entries and {folder for folder, _ in entries} == {'seq é x'}
  for folder, frame_id in entries:
    assert (tmp_path / 'da ta ü' / folder / f'{frame_id}.jpg').is_file()
  root, frames = data_format.read_test_list(str(tmp_path / 'da ta ü' / 'test.txt'))
  assert root == str(seq) and all((seq / f.depth_path).is_file() for f in frames)


def test_folder_name_train_txt_cannot_hold_is_refused_first(tmp_path):
  seq = fakes.write_sequence(tmp_path / 'seq ', 12)  # A trailing space (the flag's value is
  # stripped at its ends, so the folder is named with a trailing slash).
  result = _run_script(f'--dataset_dir={seq}/', f'--data_dir={tmp_path / "out"}',
                       f'--intrinsics={fakes.FAKE_INTRINSICS}')
  _assert_one_line_error(result, "'seq '", 'rename the folder')
  assert not (tmp_path / 'out').exists() or not any((tmp_path / 'out').rglob('*.jpg'))


def test_frame_path_with_a_space_is_refused_before_writing(tmp_path):
  images = tmp_path / 'images'
  images.mkdir()
  for i in range(12):
    Image.fromarray(fakes.frame_image(i)).save(images / f'frame {i:02d}.png')
  with pytest.raises(GenDataError, match=r'frame 00.png: test.txt lists frames by their path'):
    fakes.generate(images, tmp_path / 'out', dataset_name='video', sample_every=2)
  assert not list((tmp_path / 'out').rglob('*.jpg')) and \
      not (tmp_path / 'out' / 'train.txt').exists()


def test_depth_of_another_size_than_its_colour_frame_is_left_out(tmp_path, capsys):
  seq = fakes.write_sequence(tmp_path / 'seq', 12)
  depth_lines = fakes.read_lines(seq / 'depth.txt')
  names = fakes.stamps(seq)
  # Frame 3 is a test frame (sample_every 5: training frames 0, 5, 10); its depth at 32x24.
  small = seq / depth_lines[3].split()[1]
  Image.fromarray(np.full((24, 32), 10000, np.uint16)).save(small)
  summary, reporter = fakes.generate(seq, tmp_path / 'out', quiet=False)
  assert summary.num_test_depth_wrong_size == 1
  assert '; 1 test depth maps left out (not the size of their colour frame)' in \
      capsys.readouterr().out
  assert summary.num_test == 9 and summary.num_test_with_depth == 8
  warning = [w for w in reporter.warnings if 'not the size of their colour frame' in w]
  assert len(warning) == 1 and '32x24' in warning[0] and '64x48' in warning[0]
  line = [ln for ln in fakes.read_lines(tmp_path / 'out' / 'test.txt')
          if ln.startswith(names[3])]
  assert line[0].split()[2] == '-' and len(line[0].split()) == 10  # Its pose is kept.


def test_video_depth_of_another_size_than_the_video_is_left_out(tmp_path):
  import cv2  # pylint: disable=import-outside-toplevel
  path = str(tmp_path / 'clip.avi')
  writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*'MJPG'), 25.0, fakes.FAKE_SIZE)
  if not writer.isOpened():
    pytest.skip('this OpenCV build cannot write MJPG AVI files')
  for i in range(12):
    writer.write(np.ascontiguousarray(fakes.frame_image(i)[..., ::-1]))
  writer.release()
  depth = tmp_path / 'depth'
  depth.mkdir()
  for i in range(12):  # Frame 1 is a test frame (training frames 0, 5, 10): its depth 32x24.
    shape = (24, 32) if i == 1 else (48, 64)
    Image.fromarray(np.full(shape, 1500, np.uint16)).save(depth / f'{i:04d}.png')
  summary, reporter = fakes.generate(path, tmp_path / 'out', dataset_name='video',
                                     depth_dir=str(depth), depth_scale=1000.0)
  assert summary.num_test_depth_wrong_size == 1 and summary.num_test == 9
  assert summary.num_test_with_depth == 8
  warning = [w for w in reporter.warnings if 'not the size of their colour frame' in w]
  assert len(warning) == 1 and '0001.png' in warning[0] and '32x24' in warning[0]
  from vid2depth_indoor.data import format as data_format  # pylint: disable=import-outside-toplevel
  _, tests = data_format.read_test_list(str(tmp_path / 'out' / 'test.txt'))
  assert tests[0].depth_path is None and tests[1].depth_path == '../depth/0002.png'
