"""Ground-truth frame lists and loading (test.txt, TUM associations, depth.txt)."""

import os
import shutil

import numpy as np
import pytest

from tests.evaluation import fake_test_set
from vid2depth_indoor.evaluation import rgbd


@pytest.fixture()
def fake(tmp_path):
  return fake_test_set.write(str(tmp_path))


def test_load_test_frames(fake):
  root, frames = rgbd.load_test_frames(fake.test_list)
  assert root == os.path.abspath(fake.dataset_dir)
  assert [f.timestamp for f in frames] == list(fake_test_set.EXPECTED_STATUS)
  first = frames[0]
  assert first.depth_path == os.path.join(root, 'depth', 't0.png')
  assert first.pose == (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)
  np.testing.assert_array_equal(first.load_depth(5000.0), fake.gt['t0'])
  assert first.load_rgb().shape == fake_test_set.GT_SHAPE + (3,)
  assert frames[7].depth_path is None
  with pytest.raises(rgbd.FormatError, match='no ground-truth depth'):
    frames[7].load_depth(5000.0)
  # The folder works as well as the file.
  assert rgbd.load_test_frames(fake.data_dir)[1] == frames


def test_moved_sequence_needs_dataset_dir(fake, tmp_path):
  moved = str(tmp_path / 'moved')
  shutil.move(fake.dataset_dir, moved)
  with pytest.raises(rgbd.FormatError, match='does not exist'):
    rgbd.load_test_frames(fake.test_list)
  _, frames = rgbd.load_test_frames(fake.test_list, dataset_dir=moved)
  np.testing.assert_array_equal(frames[1].load_depth(5000.0), fake.gt['t1'])


def test_missing_depth_png_is_a_format_error(fake):
  _, frames = rgbd.load_test_frames(fake.test_list)
  os.remove(frames[0].depth_path)
  with pytest.raises(rgbd.FormatError, match='t0.png'):
    frames[0].load_depth(5000.0)


def test_frames_from_associations(fake, tmp_path):
  path = tmp_path / 'associations.txt'
  path.write_text('# rgb depth\n1.0 rgb/t0.png 1.01 depth/t0.png\n'
                  '2.0,rgb/t1.png,2.01,depth/t1.png\n')
  frames = rgbd.frames_from_associations(str(path), fake.dataset_dir)
  assert [f.timestamp for f in frames] == ['1.0', '2.0']
  np.testing.assert_array_equal(frames[1].load_depth(5000.0), fake.gt['t1'])
  path.write_text('1.0 rgb/t0.png\n')
  with pytest.raises(rgbd.FormatError, match=':1: expected'):
    rgbd.frames_from_associations(str(path), fake.dataset_dir)


def test_frames_from_depth_list(fake):
  with open(os.path.join(fake.dataset_dir, 'depth.txt'), 'w') as f:
    f.write('# depth maps\n0.5 depth/t0.png\n0.6 depth/t2.png\n')
  frames = rgbd.frames_from_depth_list(fake.dataset_dir)
  assert [(f.timestamp, f.rgb_path) for f in frames] == [('0.5', None), ('0.6', None)]
  np.testing.assert_array_equal(frames[1].load_depth(5000.0), fake.gt['t2'])


def test_missing_depth_list(tmp_path):
  with pytest.raises(rgbd.FormatError, match='depth.txt: file not found'):
    rgbd.frames_from_depth_list(str(tmp_path))
