"""Tiny fake TUM RGB-D sequences for gen_data tests (written to tmp_path)."""

import pathlib
from typing import Sequence

import numpy as np
from PIL import Image

FAKE_SIZE = (64, 48)  # width, height of the fake frames
FAKE_INTRINSICS = '50,50,32,24'  # --intrinsics for them


def frame_image(index: int, size=FAKE_SIZE) -> np.ndarray:
  """A distinct, textured uint8 RGB frame per index (so strips can be checked)."""
  # Smooth random content (a coarse random grid upsampled), so JPEG keeps it to a few levels.
  rng = np.random.default_rng(index)
  w, h = size
  coarse = rng.integers(0, 256, (max(h // 8, 2), max(w // 8, 2), 3), dtype=np.uint8)
  return np.asarray(Image.fromarray(coarse).resize((w, h), Image.BICUBIC))


def write_sequence(root: pathlib.Path, num_frames: int, fps: float = 30.0,
                   depth_offset: float = 0.003, skip_depth: Sequence[int] = (),
                   extra_depth: Sequence[float] = (), groundtruth: bool = True,
                   depth_bits: int = 16, size=FAKE_SIZE, start: float = 1000.0,
                   image_format: str = 'png') -> pathlib.Path:
  """Writes a TUM-layout sequence of num_frames tiny frames; returns its folder.

  Args:
    root: the sequence folder to create.
    num_frames: frames.
    fps: frame rate of the timestamps.
    depth_offset: seconds between each rgb stamp and its depth stamp.
    skip_depth: frame indices without a depth frame.
    extra_depth: additional depth stamps (relative to start) with no rgb partner.
    groundtruth: write groundtruth.txt (100 Hz) or not.
    depth_bits: 16 (TUM) or 8 (a wrong export).
    size: (width, height).
    start: timestamp of frame 0.
    image_format: 'png' or 'jpg'.
  """
  (root / 'rgb').mkdir(parents=True)
  (root / 'depth').mkdir()
  rgb_lines, depth_lines = [], []
  for i in range(num_frames):
    stamp = '%.6f' % (start + i / fps)
    name = f'rgb/{stamp}.{image_format}'
    Image.fromarray(frame_image(i, size)).save(root / name)
    rgb_lines.append(f'{stamp} {name}')
    if i not in skip_depth:
      dstamp = '%.6f' % (start + i / fps + depth_offset)
      _write_depth(root / f'depth/{dstamp}.png', size, depth_bits)
      depth_lines.append(f'{dstamp} depth/{dstamp}.png')
  for t in extra_depth:
    dstamp = '%.6f' % (start + t)
    _write_depth(root / f'depth/{dstamp}.png', size, depth_bits)
    depth_lines.append(f'{dstamp} depth/{dstamp}.png')
  header = "# color images\n# file: 'fake'\n# timestamp filename\n"
  (root / 'rgb.txt').write_text(header + '\n'.join(rgb_lines) + '\n')
  (root / 'depth.txt').write_text(header.replace('color images', 'depth maps') +
                                  '\n'.join(depth_lines) + '\n')
  if groundtruth:
    lines = ['%.4f %.4f 0 0 0 0 0 1' % (start + k * 0.01, 0.01 * k)
             for k in range(int(num_frames / fps * 100) + 2)]
    (root / 'groundtruth.txt').write_text('# ground truth trajectory\n# file: x\n'
                                          '# timestamp tx ty tz qx qy qz qw\n' +
                                          '\n'.join(lines) + '\n')
  return root


def _write_depth(path, size, bits):
  w, h = size
  if bits == 16:
    Image.fromarray(np.full((h, w), 10000, np.uint16)).save(path)
  else:
    Image.fromarray(np.full((h, w), 100, np.uint8)).save(path)


def stamps(root: pathlib.Path):
  return [line.split()[0] for line in (root / 'rgb.txt').read_text().splitlines()
          if line and not line.startswith('#')]


def read_lines(path: pathlib.Path, skip_comments: bool = True):
  return [ln for ln in path.read_text().splitlines()
          if ln and not (skip_comments and ln.startswith('#'))]


def generate(dataset_dir, data_dir, quiet: bool = True, **overrides):
  """Runs gen_data's pipeline in-process (one thread unless num_threads is given)."""
  from gen_data import pipeline  # pylint: disable=import-outside-toplevel
  from gen_data.common import Reporter  # pylint: disable=import-outside-toplevel
  from vid2depth_indoor.config import GenDataConfig  # pylint: disable=import-outside-toplevel
  options = dict(dataset_dir=str(dataset_dir), data_dir=str(data_dir), intrinsics=FAKE_INTRINSICS,
                 img_width=32, img_height=16, num_threads=1)
  options.update(overrides)
  reporter = Reporter(quiet=quiet)
  return pipeline.generate(GenDataConfig(**options), reporter), reporter
