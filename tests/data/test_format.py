"""Tests of vid2depth_indoor/data/format.py: strip layout, camera files, intrinsics, flip, I/O."""

import os

import numpy as np
import pytest
from PIL import Image

from vid2depth_indoor.data import format as data_format


def _frames(seq_length, height=4, width=5):
  rng = np.random.default_rng(0)
  return [rng.integers(0, 256, (height, width, 3), dtype=np.uint8) for _ in range(seq_length)]


def test_strip_layout_round_trip():
  frames = _frames(3)
  strip = data_format.make_strip(frames)
  assert strip.shape == (4, 15, 3)
  # Frame i occupies columns i*W .. (i+1)*W - 1, in time order.
  for i, fr in enumerate(frames):
    np.testing.assert_array_equal(strip[:, 5 * i:5 * (i + 1)], fr)
  for a, b in zip(data_format.split_strip(strip, 3), frames):
    np.testing.assert_array_equal(a, b)
  stack = data_format.strip_to_stack(strip, 3)
  assert stack.shape == (4, 5, 9)
  for i, fr in enumerate(frames):
    np.testing.assert_array_equal(stack[..., 3 * i:3 * i + 3], fr)


def test_make_strip_rejects_mismatched_frames():
  with pytest.raises(data_format.FormatError, match='frame 1'):
    data_format.make_strip([np.zeros((4, 5, 3), np.uint8), np.zeros((4, 6, 3), np.uint8)])
  with pytest.raises(data_format.FormatError, match='3 frames'):
    data_format.split_strip(np.zeros((4, 10, 3), np.uint8), 3)


def test_cam_line_is_vid2depths_exact_text():
  k = data_format.intrinsics_matrix(267.7, 215.68, 160.05, 99.04)
  assert data_format.format_cam_line(k) == (
      '267.700000,0.,160.050000,0.,215.680000,99.040000,0.,0.,1.')
  np.testing.assert_allclose(data_format.parse_cam_line(data_format.format_cam_line(k)), k)


def test_cam_parse_errors_name_the_file():
  with pytest.raises(data_format.FormatError, match='x_cam.txt'):
    data_format.parse_cam_line('1,2,3', 'x_cam.txt')


def test_fr3_intrinsics_scaled_to_320x192():
  # Hand-derived: fx*320/640, cx*320/640, fy*192/480, cy*192/480 (no half-pixel term).
  k = data_format.intrinsics_matrix(535.4, 539.2, 320.1, 247.6)
  out = data_format.scale_intrinsics(k, 320 / 640, 192 / 480)
  np.testing.assert_allclose(out, [[267.7, 0, 160.05], [0, 215.68, 99.04], [0, 0, 1]], atol=1e-9)


def test_flip_lands_on_mirrored_pixels():
  # A 3D point projected through K lands at u; the mirrored point (-X, Y, Z) projected through
  # the flipped intrinsics lands at W - 1 - u, the pixel the flipped image shows it at.
  width = 64
  k = data_format.intrinsics_matrix(50.0, 48.0, 30.3, 15.7)
  kf = data_format.flip_intrinsics(k, width)
  for point in ([0.3, -0.2, 2.0], [-1.0, 0.5, 3.5], [0.0, 0.0, 1.0]):
    p = np.asarray(point)
    u = (k @ p / p[2])[:2]
    uf = (kf @ (p * [-1, 1, 1]) / p[2])[:2]
    assert uf[0] == pytest.approx(width - 1 - u[0], abs=1e-9)
    assert uf[1] == pytest.approx(u[1], abs=1e-9)
  # And the image: a bright pixel at column c moves to column W - 1 - c.
  image = np.zeros((8, width), np.uint8)
  image[3, 10] = 255
  assert np.argwhere(image[:, ::-1] == 255).tolist() == [[3, width - 1 - 10]]


def test_flip_egomotion_is_an_involution():
  ego = np.array([0.1, -0.2, 0.3, 0.01, 0.02, -0.03])
  np.testing.assert_allclose(data_format.flip_egomotion(ego), [-0.1, -0.2, 0.3, 0.01, -0.02, 0.03])
  np.testing.assert_allclose(data_format.flip_egomotion(data_format.flip_egomotion(ego)), ego)


def test_write_snippet_and_split_list_round_trip(tmp_path):
  strip = data_format.make_strip(_frames(3, 32, 64))
  k = data_format.intrinsics_matrix(10, 11, 12, 13)
  jpg, cam = data_format.write_snippet(str(tmp_path), 'seq', '123.456', strip, k)
  assert jpg == os.path.join(str(tmp_path), 'seq', '123.456.jpg')
  with open(cam) as f:
    text = f.read()
  assert not text.endswith('\n')
  np.testing.assert_allclose(data_format.read_cam_file(cam), k)
  with Image.open(jpg) as im:
    assert im.format == 'JPEG' and im.size == (192, 32)
  entries = [('seq', '1.0'), ('seq', '2.5')]
  path = str(tmp_path / 'train.txt')
  data_format.write_split_list(path, entries)
  with open(path) as f:
    assert f.read() == 'seq 1.0\nseq 2.5\n'
  assert data_format.read_split_list(path) == entries


def test_read_image_matches_opencv_on_real_frames(fr3_dir, seven_scenes_dir):
  # The one reader decodes with PIL (strict on damaged JPEGs); on intact real frames it gives
  # the pixels of OpenCV's decoder, which gen_data used before (PNG and JPEG).
  import cv2  # pylint: disable=import-outside-toplevel
  for path in (sorted((fr3_dir / 'rgb').glob('*.png'))[:2] +
               sorted((seven_scenes_dir / 'rgb').glob('*.jpg'))[:2]):
    ours = data_format.read_image(str(path))
    ref = cv2.imdecode(np.fromfile(str(path), dtype=np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
    np.testing.assert_array_equal(ours, ref, err_msg=str(path))


def test_image_checks_catch_truncation(tmp_path, fr3_dir):
  src = sorted((fr3_dir / 'rgb').glob('*.png'))[0].read_bytes()
  good, cut, junk = tmp_path / 'good.png', tmp_path / 'cut.png', tmp_path / 'junk.png'
  good.write_bytes(src)
  cut.write_bytes(src[:len(src) // 2])
  junk.write_bytes(b'not an image at all')
  assert data_format.check_image_file(str(good)) is None
  assert 'PNG' in data_format.check_image_file(str(cut))
  assert data_format.check_image_file(str(junk)) == 'not a PNG or JPEG file'
  assert data_format.check_image_file(str(tmp_path / 'none.png')) == 'missing'
  jpg = tmp_path / 'a.jpg'
  Image.fromarray(_frames(1, 32, 32)[0]).save(jpg)
  assert data_format.check_image_file(str(jpg)) is None
  (tmp_path / 'b.jpg').write_bytes(jpg.read_bytes()[:200])
  assert 'truncated JPEG' in data_format.check_image_file(str(tmp_path / 'b.jpg'))
  with pytest.raises(data_format.FormatError, match='cut.png'):
    data_format.read_image(str(cut))


def test_depth_png_check(tmp_path):
  Image.fromarray(np.full((4, 4), 5000, np.uint16)).save(tmp_path / 'd16.png')
  Image.fromarray(np.full((4, 4), 50, np.uint8)).save(tmp_path / 'd8.png')
  assert data_format.check_depth_png(str(tmp_path / 'd16.png')) is None
  assert data_format.check_depth_png(str(tmp_path / 'd8.png')).startswith('not a 16-bit')
  assert data_format.read_depth_png(str(tmp_path / 'd16.png'), 5000.0)[0, 0] == 1.0


def test_split_list_folder_names_with_spaces_round_trip(tmp_path):
  # A sequence folder named as users name them: the frame id is the line's last field.
  for name in ('sp ace é', 'seq'):
    (tmp_path / name).mkdir()
  entries = [('sp ace é', '1000.066667'), ('sp ace é', '1000.1_s2'), ('seq', '2.5')]
  path = str(tmp_path / 'train.txt')
  data_format.write_split_list(path, entries)
  with open(path, encoding='utf-8') as f:
    assert f.read() == 'sp ace é 1000.066667\nsp ace é 1000.1_s2\nseq 2.5\n'
  assert data_format.read_split_list(path) == entries


def test_split_list_old_lines_and_stray_fields(tmp_path):
  path = tmp_path / 'train.txt'
  path.write_text('seq\t1.0\n\nseq  2.5\n')  # Any white space between two fields, as before.
  assert data_format.read_split_list(str(path)) == [('seq', '1.0'), ('seq', '2.5')]
  # More than two fields where no such folder exists stays an error naming the line.
  path.write_text('seq 1.0\nseq 2.5 extra\n')
  with pytest.raises(data_format.FormatError, match=r'train.txt:2: expected "<folder> '
                     r"<frame_id>\" .*'seq 2.5 extra'"):
    data_format.read_split_list(str(path))


@pytest.mark.parametrize('name', [' seq', 'seq ', 'se\nq', ''])
def test_split_list_refuses_folder_names_it_cannot_hold(tmp_path, name):
  with pytest.raises(data_format.FormatError, match='white space or holds a line break'):
    data_format.write_split_list(str(tmp_path / 'train.txt'), [(name, '1.0')])
  assert not (tmp_path / 'train.txt').exists()

