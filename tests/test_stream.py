"""The streaming program (vid2depth_indoor/stream.py) on a short synthetic video.

A 12-frame video written with cv2.VideoWriter goes through ELWF of the fake members of
test_ensemble (from SavedModels, and as an exported pipeline); the side-by-side video is read
back with cv2 and the per-frame arrays are checked against numpy on the decoded frames.
"""

import os
import subprocess
import sys

import numpy as np
import pytest

from tests.conftest import REPO_ROOT, startup_line
from tests.test_elwf_inference import expected_elwf_depth
from tests.test_ensemble import HEIGHT, WIDTH, member_dirs  # pylint: disable=unused-import
from vid2depth_indoor.data import format as format_lib

cv2 = pytest.importorskip('cv2')

PROGRAM = REPO_ROOT / 'vid2depth_indoor' / 'stream.py'
FRAMES = 12


@pytest.fixture(scope='module')
def video(module_tmp):
  """12 frames, 80x48, moving stripes (MJPG .avi, which every OpenCV build writes)."""
  path = str(module_tmp('video') / 'input.avi')
  writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*'MJPG'), 15.0, (80, 48))
  assert writer.isOpened()
  x = np.arange(80)[None, :, None]
  for t in range(FRAMES):
    frame = np.broadcast_to(((x * 7 + t * 20) % 256), (48, 80, 3)).astype(np.uint8).copy()
    frame[..., 1] = 255 - frame[..., 0]
    writer.write(frame)
  writer.release()
  return path


def decoded_frames(path):
  """The input video as the program sees it: decoded RGB, resized to the model size."""
  return [format_lib.resize_image(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), WIDTH, HEIGHT)
          for bgr in read_video(path)]


def read_video(path):
  capture = cv2.VideoCapture(path)
  frames = []
  while True:
    ok, frame = capture.read()
    if not ok:
      break
    frames.append(frame)
  capture.release()
  return frames


def run_program(*args):
  return subprocess.run([sys.executable, str(PROGRAM), *map(str, args)], capture_output=True,
                        text=True, timeout=600, cwd=REPO_ROOT)


def check_outputs(video, output_video, arrays_dir):
  frames = read_video(output_video)
  assert len(frames) == FRAMES
  assert frames[0].shape == (HEIGHT, 2 * WIDTH, 3)  # input | depth, side by side.
  inputs = decoded_frames(video)
  assert len(inputs) == FRAMES
  for i, image in enumerate(inputs):
    depth = np.load(os.path.join(arrays_dir, f'{i:06d}.npy'))
    assert depth.shape == (HEIGHT, WIDTH) and depth.dtype == np.float32
    np.testing.assert_allclose(depth, expected_elwf_depth(image), rtol=1e-5)
    # Left panel: the input frame (through a lossy codec, so loosely).
    left = cv2.cvtColor(frames[i][:, :WIDTH], cv2.COLOR_BGR2RGB).astype(float)
    assert np.abs(left - image).mean() < 20


def test_stream_elwf_from_saved_models(member_dirs, video, tmp_path):
  output_video = str(tmp_path / 'side_by_side.avi')
  arrays_dir = str(tmp_path / 'arrays')
  result = run_program(f'--input={video}', f'--model_dirs={",".join(member_dirs)}',
                       '--filter=none', '--batch_size=4', f'--output_video={output_video}',
                       f'--arrays_dir={arrays_dir}')
  assert result.returncode == 0, result.stderr[-3000:]
  assert 'ELWF' in result.stdout and 'frames/s sustained' in result.stdout
  assert startup_line('stream', HEIGHT * WIDTH) in result.stdout.splitlines()
  assert 'latency' in result.stdout and '0 frames dropped' in result.stdout
  check_outputs(video, output_video, arrays_dir)


def test_stream_exported_pipeline_with_partial_batch(member_dirs, video, tmp_path):
  from vid2depth_indoor import config as config_lib  # pylint: disable=import-outside-toplevel
  from vid2depth_indoor import ensemble  # pylint: disable=import-outside-toplevel
  pipeline_dir = ensemble.export_pipeline(ensemble.load_members(member_dirs),
                                          config_lib.EnsembleConfig(filter='none'),
                                          str(tmp_path / 'pipeline'))
  output_video = str(tmp_path / 'side_by_side.mp4')
  arrays_dir = str(tmp_path / 'arrays')
  # 12 frames in batches of 5: 5 + 5 + 2.
  result = run_program(f'--input={video}', f'--pipeline_dir={pipeline_dir}', '--batch_size=5',
                       f'--output_video={output_video}', f'--arrays_dir={arrays_dir}')
  assert result.returncode == 0, result.stderr[-3000:]
  assert f'{FRAMES} frames in' in result.stdout
  check_outputs(video, output_video, arrays_dir)


def test_stream_errors(member_dirs, tmp_path):
  result = run_program(f'--input={tmp_path / "none.mp4"}', f'--model_dirs={member_dirs[0]}')
  assert result.returncode == 1 and 'no such video file' in result.stderr
  result = run_program('--input=0', f'--model_dirs={member_dirs[0]}', '--batch_size=9')
  assert result.returncode == 1 and '1..8' in result.stderr
  result = run_program('--input=0')
  assert result.returncode == 1 and '--model_dirs' in result.stderr


_CAMERA_SCRIPT = r'''
import queue, sys, time
import numpy as np
sys.argv = sys.argv[:1]
from vid2depth_indoor import stream

class FakeCamera:
  """20 frames, as fast as it can: frame k is filled with the value k."""
  def __init__(self):
    self.k = 0
  def read(self):
    if self.k == 20:
      return False, None
    self.k += 1
    return True, np.full((48, 80, 3), self.k - 1, np.uint8)
  def release(self):
    pass

stats = stream.Stats()
frames = queue.Queue(maxsize=3)
reader = stream.Reader(FakeCamera(), True, 64, 32, frames, 0, stats)
reader.start()
reader.join(timeout=60)
kept = []
while True:
  item = frames.get()
  if item is stream._END:
    break
  kept.append(int(item.image[0, 0, 0]))
print(stats.dropped, kept)
'''


def test_camera_reader_drops_oldest_frames():
  result = subprocess.run([sys.executable, '-c', _CAMERA_SCRIPT], capture_output=True, text=True,
                          timeout=300, cwd=REPO_ROOT)
  assert result.returncode == 0, result.stderr[-3000:]
  dropped, kept = result.stdout.strip().splitlines()[-1].split(' ', 1)
  # Nobody consumed: a live camera keeps the newest frames (and the end marker, which never
  # waits either), and counts the ones it dropped.
  assert int(dropped) == 18 and kept == '[18, 19]'
