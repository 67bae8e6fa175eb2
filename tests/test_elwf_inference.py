"""The ELWF program (vid2depth_indoor/elwf_inference.py) on image folders, test lists and videos.

Members are the fake SavedModels of test_ensemble (known outputs), so the written predictions
are checked against numpy, on frames resized with format.resize_image.
"""

import os
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from tests.conftest import REPO_ROOT, startup_line
from tests.test_ensemble import A, B, HEIGHT, WIDTH, member_dirs  # pylint: disable=unused-import
from vid2depth_indoor.data import format as format_lib

PROGRAM = REPO_ROOT / 'vid2depth_indoor' / 'elwf_inference.py'


def run_program(*args):
  result = subprocess.run([sys.executable, str(PROGRAM), *map(str, args)], capture_output=True,
                          text=True, timeout=600, cwd=REPO_ROOT)
  return result


def expected_elwf_depth(image):
  """ELWF of the fake members in mirror mode on one resized frame: float64 [H, W]."""
  red = image[..., 0] / 255.0
  x = np.arange(image.shape[1])[None, :]
  disparity = ((A['offset'] + A['gain'] * red + A['slope'] * x) +
               (B['offset'] + B['gain'] * red + B['slope'] * (image.shape[1] - 1 - x))) / 2
  return 1.0 / disparity


def random_frames(count, height=48, width=80, seed=0):
  rng = np.random.default_rng(seed)
  return [rng.integers(0, 256, (height, width, 3), dtype=np.uint8) for _ in range(count)]


def test_image_folder(member_dirs, tmp_path):
  frames = random_frames(5)
  folder = tmp_path / 'images'
  folder.mkdir()
  names = [f'frame_{i}' for i in range(5)]
  for name, frame in zip(names, frames):
    Image.fromarray(frame).save(folder / f'{name}.png')
  out = tmp_path / 'out'
  pipeline_dir = tmp_path / 'pipeline'
  result = run_program(f'--model_dirs={",".join(member_dirs)}', f'--input={folder}',
                       f'--output_dir={out}', '--filter=none', '--batch_size=2',
                       f'--export_dir={pipeline_dir}')
  assert result.returncode == 0, result.stderr[-3000:]
  assert 'frames/s' in result.stdout
  assert startup_line('elwf_inference', HEIGHT * WIDTH) in \
      result.stdout.splitlines()
  assert sorted(p for p in os.listdir(out) if p.endswith('.npy')) == [n + '.npy' for n in names]
  for name, frame in zip(names, frames):
    depth = np.load(out / f'{name}.npy')
    assert depth.shape == (HEIGHT, WIDTH) and depth.dtype == np.float32
    resized = format_lib.resize_image(frame, WIDTH, HEIGHT)
    np.testing.assert_allclose(depth, expected_elwf_depth(resized), rtol=1e-5)
    preview = np.asarray(Image.open(out / 'preview' / f'{name}.png'))
    assert preview.shape == (HEIGHT, WIDTH, 3)
  # The exported pipeline gives the same predictions as the program.
  from vid2depth_indoor import export_lib  # pylint: disable=import-outside-toplevel
  loaded = export_lib.load(str(pipeline_dir))
  resized = np.stack([format_lib.resize_image(f, WIDTH, HEIGHT) for f in frames])
  np.testing.assert_allclose(loaded.depth(resized)['depth'][..., 0],
                             np.stack([np.load(out / f'{n}.npy') for n in names]), rtol=1e-6)


def write_rgbd_sequence(root, count, depth_metres):
  """A tiny TUM-like sequence with a test.txt: frames, 16-bit depth (metres x 5000)."""
  (root / 'rgb').mkdir(parents=True)
  (root / 'depth').mkdir()
  entries = []
  for i, frame in enumerate(random_frames(count, seed=1)):
    stamp = f'{100 + i * 0.1:.6f}'
    Image.fromarray(frame).save(root / 'rgb' / f'{stamp}.png')
    depth = np.full(frame.shape[:2], depth_metres * 5000, np.uint16)
    depth[:, :10] = 0  # No reading: left out of the scaling.
    Image.fromarray(depth).save(root / 'depth' / f'{stamp}.png')
    entries.append(format_lib.TestFrame(stamp, f'rgb/{stamp}.png', f'depth/{stamp}.png',
                                        None if i else (0, 0, 0, 0, 0, 0, 1)))
  test_list = root / 'test.txt'
  format_lib.write_test_list(str(test_list), str(root), entries)
  return test_list, [e.timestamp for e in entries]


def test_test_list_with_depth_pngs(member_dirs, tmp_path):
  test_list, stamps = write_rgbd_sequence(tmp_path / 'seq', 3, depth_metres=2.0)
  out = tmp_path / 'out'
  result = run_program(f'--model_dirs={",".join(member_dirs)}', f'--input={test_list}',
                       f'--output_dir={out}', '--filter=none', '--depth_png', '--nopreview')
  assert result.returncode == 0, result.stderr[-3000:]
  assert '3 scaled to ground-truth medians' in result.stdout
  assert not (out / 'preview').exists()
  for stamp in stamps:
    depth = np.load(out / f'{stamp}.npy')
    assert depth.shape == (HEIGHT, WIDTH)
    png = np.asarray(Image.open(out / 'depth_png' / f'{stamp}.png'))
    assert png.dtype == np.uint16 and png.shape == (HEIGHT, WIDTH)
    # Scaled so that its median where ground truth exists is the ground truth's, 2 m.
    valid = np.arange(WIDTH) >= 10 * WIDTH / 80
    metres = png[:, valid] / 5000.0
    assert abs(np.median(metres) - 2.0) < 2e-3
    np.testing.assert_allclose(png / png.max(), depth / depth.max(), atol=2e-3)


def test_video(member_dirs, tmp_path):
  import cv2  # pylint: disable=import-outside-toplevel
  path = str(tmp_path / 'clip.avi')
  writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*'MJPG'), 10.0, (80, 48))
  for frame in random_frames(6, seed=2):
    writer.write(frame)
  writer.release()
  out = tmp_path / 'out'
  result = run_program(f'--model_dirs={",".join(member_dirs)}', f'--input={path}',
                       f'--output_dir={out}', '--filter=max', '--filter_size=3',
                       '--batch_size=4', '--max_frames=5')
  assert result.returncode == 0, result.stderr[-3000:]
  names = sorted(p for p in os.listdir(out) if p.endswith('.npy'))
  assert names == [f'{i:06d}.npy' for i in range(5)]
  assert np.load(out / names[0]).shape == (HEIGHT, WIDTH)


def test_bad_inputs_are_one_line_errors(member_dirs, tmp_path):
  empty = tmp_path / 'empty'
  empty.mkdir()
  result = run_program(f'--model_dirs={",".join(member_dirs)}', f'--input={empty}',
                       f'--output_dir={tmp_path / "out"}', '--filter=none')
  assert result.returncode == 1 and 'no images here' in result.stderr
  assert 'Traceback' not in result.stderr
  result = run_program(f'--model_dirs={tmp_path / "missing"}', f'--input={empty}',
                       f'--output_dir={tmp_path / "out"}')
  assert result.returncode == 1 and 'no such directory' in result.stderr
  result = run_program(f'--model_dirs={member_dirs[0]},{member_dirs[1]}', '--combine=pp',
                       f'--export_dir={tmp_path / "pp"}', '--filter=none')
  assert result.returncode == 1 and 'ONE model' in result.stderr
