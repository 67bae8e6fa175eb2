"""--dataset_name=video: an image folder or a video file, with an optional depth folder."""

import cv2
import numpy as np
import pytest
from PIL import Image

from gen_data.common import GenDataError
from tests.gen_data import fakes
from vid2depth_indoor.data import format as data_format


def _depth(path):
  Image.fromarray(np.full((48, 64), 1500, np.uint16)).save(path)


def test_image_folder_with_matching_depth(tmp_path):
  frames, depth = tmp_path / 'rec' / 'color', tmp_path / 'rec' / 'depth'
  frames.mkdir(parents=True)
  depth.mkdir()
  for i in range(1, 25):  # natural order: frame_2 comes before frame_10
    Image.fromarray(fakes.frame_image(i)).save(frames / f'frame_{i}.png')
    if i != 4:
      _depth(depth / f'frame_{i}.png')
  summary, _ = fakes.generate(frames, tmp_path / 'out', dataset_name='video',
                              depth_dir=str(depth), depth_scale=1000.0)
  stamps = ['%.6f' % (i / 30) for i in range(24)]  # i / fps without numeric names
  assert fakes.read_lines(tmp_path / 'out' / 'train.txt') == [
      f'color {stamps[5]}', f'color {stamps[10]}', f'color {stamps[15]}']
  dataset_dir, tests = data_format.read_test_list(str(tmp_path / 'out' / 'test.txt'))
  assert dataset_dir == str(frames)
  assert tests[0].timestamp == stamps[1] and tests[0].rgb_path == 'frame_2.png'
  assert tests[0].depth_path == '../depth/frame_2.png'
  assert tests[2].rgb_path == 'frame_4.png' and tests[2].depth_path is None
  assert summary.num_test == 19 and summary.num_test_with_depth == 18
  # The strip of the first snippet is frames 1, 6, 11 (source names), resized.
  with Image.open(tmp_path / 'out' / 'color' / f'{stamps[5]}.jpg') as im:
    strip = np.asarray(im).astype(float)
  ref = np.concatenate([data_format.resize_image(fakes.frame_image(i), 32, 16)
                        for i in (1, 6, 11)], axis=1).astype(float)
  luma = np.array([0.299, 0.587, 0.114])
  assert np.abs(strip @ luma - ref @ luma).mean() < 4


def test_numeric_file_names_are_timestamps(tmp_path):
  frames = tmp_path / 'rec'
  frames.mkdir()
  for i in range(12):
    Image.fromarray(fakes.frame_image(i)).save(frames / ('%.3f.png' % (100 + i * 0.04)))
  fakes.generate(frames, tmp_path / 'out', dataset_name='video')
  assert fakes.read_lines(tmp_path / 'out' / 'train.txt') == ['rec 100.200']


def test_video_file_extracts_test_frames(tmp_path):
  path = str(tmp_path / 'clip.avi')
  writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*'MJPG'), 25.0, (64, 48))
  if not writer.isOpened():
    pytest.skip('this OpenCV build cannot write MJPG AVI files')
  for i in range(24):
    writer.write(np.ascontiguousarray(fakes.frame_image(i)[..., ::-1]))
  writer.release()
  depth = tmp_path / 'depth'
  depth.mkdir()
  for i in range(24):
    _depth(depth / f'{i:04d}.png')
  out = tmp_path / 'out'
  summary, _ = fakes.generate(path, out, dataset_name='video', depth_dir=str(depth),
                              depth_scale=1000.0)
  stamps = ['%.6f' % (i / 25.0) for i in range(24)]  # the file's 25 fps
  assert fakes.read_lines(out / 'train.txt') == [f'clip {stamps[i]}' for i in (5, 10, 15)]
  dataset_dir, tests = data_format.read_test_list(str(out / 'test.txt'))
  assert dataset_dir == str(out) and summary.num_test == 19
  assert tests[0].rgb_path == f'video_frames/{stamps[1]}.png'
  assert tests[0].depth_path == '../depth/0001.png'  # matched by position
  extracted = data_format.read_image(str(out / tests[0].rgb_path)).astype(float)
  assert extracted.shape == (48, 64, 3)
  assert np.abs(extracted - fakes.frame_image(1)).mean() < 10  # MJPG-compressed frame 1


def test_video_needs_intrinsics(tmp_path):
  (tmp_path / 'rec').mkdir()
  with pytest.raises(GenDataError, match='--intrinsics'):
    fakes.generate(tmp_path / 'rec', tmp_path / 'out', dataset_name='video', intrinsics='')
  with pytest.raises(GenDataError, match='no .png/.jpg images'):
    fakes.generate(tmp_path / 'rec', tmp_path / 'out', dataset_name='video')
