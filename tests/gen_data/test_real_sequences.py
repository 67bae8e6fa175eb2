"""gen_data on the real RGB-D sequences in ../shared/data (fr3 and 7-Scenes)."""

import numpy as np
from PIL import Image

from tests.gen_data import fakes
from vid2depth_indoor.data import format as data_format


def _reference_strip(dataset_dir, rgb_paths, width, height):
  frames = []
  for p in rgb_paths:
    with Image.open(dataset_dir / p) as im:
      frames.append(np.asarray(Image.fromarray(np.asarray(im.convert('RGB'))).resize(
          (width, height), Image.BILINEAR)))
  return np.concatenate(frames, axis=1).astype(float)


LUMA = np.array([0.299, 0.587, 0.114])


def _luma_error(strip, ref):
  """Mean absolute luminance difference (JPEG's 4:2:0 chroma is coarser)."""
  return float(np.abs(strip @ LUMA - ref @ LUMA).mean())


def test_fr3_long_office_household(fr3_dir, tmp_path):
  summary, _ = fakes.generate(fr3_dir, tmp_path, intrinsics='', camera='freiburg3',
                              img_width=320, img_height=192, num_threads=2)
  rgb = [ln.split()[1] for ln in fakes.read_lines(fr3_dir / 'rgb.txt')]
  stamps = [ln.split()[0] for ln in fakes.read_lines(fr3_dir / 'rgb.txt')]
  folder = fr3_dir.name
  # 16 frames at one in five: training frames 0, 5, 10, 15 -> targets 5 and 10.
  assert fakes.read_lines(tmp_path / 'train.txt') == [f'{folder} {stamps[5]}',
                                                      f'{folder} {stamps[10]}']
  cam = (tmp_path / folder / f'{stamps[5]}_cam.txt').read_text()
  assert cam == '267.700000,0.,160.050000,0.,215.680000,99.040000,0.,0.,1.'
  with Image.open(tmp_path / folder / f'{stamps[5]}.jpg') as im:
    strip = np.asarray(im).astype(float)
  ref = _reference_strip(fr3_dir, [rgb[0], rgb[5], rgb[10]], 320, 192)
  assert strip.shape == ref.shape == (192, 960, 3)
  own = _luma_error(strip, ref)
  assert own < 2.5  # PIL JPEG at quality 75 of a real photo
  # ... and closer to these frames than to the frames 4 later (0.13 s of slow camera motion).
  assert _luma_error(strip, _reference_strip(fr3_dir, [rgb[4], rgb[9], rgb[14]], 320, 192)) > own
  dataset_dir, tests = data_format.read_test_list(str(tmp_path / 'test.txt'))
  assert dataset_dir == str(fr3_dir)
  assert [t.timestamp for t in tests] == [s for i, s in enumerate(stamps) if i % 5]
  assert all(t.depth_path is not None for t in tests)
  assert (fr3_dir / tests[0].depth_path).exists() and (fr3_dir / tests[0].rgb_path).exists()
  # Mocap starts after frame 1: frame 1 (a test frame) has no pose within 20 ms, frame 2 has.
  assert tests[0].timestamp == stamps[1] and tests[0].pose is None
  assert tests[1].pose is not None and summary.num_test_with_pose == 11


def test_seven_scenes_redkitchen(seven_scenes_dir, tmp_path):
  summary, _ = fakes.generate(seven_scenes_dir, tmp_path, intrinsics='585,585,320,240',
                              img_width=320, img_height=192, num_threads=2)
  assert summary.num_train == 38 and summary.num_test == 160
  assert summary.num_test_with_depth == 160 and summary.num_test_with_pose == 160
  first = fakes.read_lines(tmp_path / 'train.txt')[0].split()
  cam = (tmp_path / first[0] / f'{first[1]}_cam.txt').read_text()
  # 585 * 320/640, 320 * 320/640, 585 * 192/480, 240 * 192/480.
  assert cam == '292.500000,0.,160.000000,0.,234.000000,96.000000,0.,0.,1.'
  rgb = [ln.split()[1] for ln in fakes.read_lines(seven_scenes_dir / 'rgb.txt')]
  with Image.open(tmp_path / first[0] / f'{first[1]}.jpg') as im:
    strip = np.asarray(im).astype(float)
  ref = _reference_strip(seven_scenes_dir, [rgb[0], rgb[5], rgb[10]], 320, 192)
  assert _luma_error(strip, ref) < 2.5
