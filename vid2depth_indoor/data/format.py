"""Formats and numpy helpers shared by gen_data, the reader, ELWF, streaming and evaluation.

No TensorFlow here: gen_data imports this module in forked workers.

Convention (INTERFACES.md): pixel (0, 0) is the centre of the top-left pixel; x right, y down,
z forward. Intrinsics are [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] in pixels.
"""

from __future__ import annotations

import dataclasses
import os
from typing import List, Optional, Sequence, Tuple

import numpy as np
from PIL import Image


class FormatError(ValueError):
  """A file does not have the format this project expects (the message names the file)."""


# ----------------------------------------------------------------------------------------------
# Images and intrinsics.


def resize_image(image: np.ndarray, width: int, height: int) -> np.ndarray:
  """The one image resize of the project: PIL bilinear on uint8, as the original gen_data.

  Args:
    image: uint8 [H, W, 3] (or [H, W]).
    width: output width.
    height: output height.

  Returns:
    uint8 [height, width, 3] (or [height, width]).
  """
  if image.dtype != np.uint8:
    raise FormatError(f'resize_image expects uint8, got {image.dtype}')
  if image.shape[1] == width and image.shape[0] == height:
    return image
  return np.asarray(Image.fromarray(image).resize((width, height), Image.BILINEAR))


def scale_intrinsics(intrinsics: np.ndarray, sx: float, sy: float) -> np.ndarray:
  """Scales intrinsics for an image resized by (sx, sy): fx, cx by sx; fy, cy by sy.

  The original's formulas, with no half-pixel term (INTERFACES.md).

  Args:
    intrinsics: float [..., 3, 3].
    sx: new width / old width.
    sy: new height / old height.

  Returns:
    float64 [..., 3, 3].
  """
  out = np.array(intrinsics, dtype=np.float64, copy=True)
  out[..., 0, 0] *= sx
  out[..., 0, 2] *= sx
  out[..., 1, 1] *= sy
  out[..., 1, 2] *= sy
  return out


def flip_intrinsics(intrinsics: np.ndarray, width: int) -> np.ndarray:
  """Intrinsics of a horizontally flipped W-wide frame: cx -> W - 1 - cx (INTERFACES.md).

  A pixel x maps to W - 1 - x; fx, fy and cy are unchanged.
  """
  out = np.array(intrinsics, dtype=np.float64, copy=True)
  out[..., 0, 2] = (width - 1) - out[..., 0, 2]
  return out


def flip_egomotion(egomotion: np.ndarray) -> np.ndarray:
  """True ego-motion of a flipped snippet: (tx, ty, tz, rx, ry, rz) -> (-tx, ty, tz, rx, -ry, -rz).

  Mirroring x negates x-translation and the rotations about the y and z axes (INTERFACES.md).
  The same map undoes it, so it also mirrors a flipped-trained model's motion back.
  """
  return np.asarray(egomotion) * np.array([-1, 1, 1, 1, -1, -1], dtype=np.float64)


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
  return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)


# ----------------------------------------------------------------------------------------------
# Depth PNGs.


def read_depth_png(path: str, depth_scale: float) -> np.ndarray:
  """Reads a 16-bit depth PNG as metres (value / depth_scale; 0 = no reading stays 0).

  Raises:
    FormatError: the file is missing, unreadable or not 16-bit.
  """
  try:
    with Image.open(path) as im:
      mode = im.mode
      data = np.asarray(im)
  except (OSError, ValueError) as e:
    raise FormatError(f'{path}: cannot read depth PNG ({e})') from e
  if data.dtype not in (np.uint16, np.int32) or mode not in ('I;16', 'I;16B', 'I;16L', 'I'):
    raise FormatError(f'{path}: depth PNG must be 16-bit (mode {mode}, dtype {data.dtype}); '
                      'export depth as uint16 PNG (metres x depth_scale)')
  return data.astype(np.float32) / np.float32(depth_scale)


# ----------------------------------------------------------------------------------------------
# The test list (INTERFACES.md): `<data_dir>/test.txt`.

TEST_LIST_NAME = 'test.txt'
_DATASET_DIR_PREFIX = '# dataset_dir='


@dataclasses.dataclass(frozen=True)
class TestFrame:
  """One line of test.txt.

  Attributes:
    timestamp: the rgb timestamp as written in rgb.txt (a string, so file names round-trip).
    rgb_path: path relative to the dataset dir.
    depth_path: path relative to the dataset dir, or None ('-').
    pose: (tx, ty, tz, qx, qy, qz, qw) camera to world, or None ('-').
  """
  timestamp: str
  rgb_path: str
  depth_path: Optional[str]
  pose: Optional[Tuple[float, ...]]


def write_test_list(path: str, dataset_dir: str, frames: Sequence[TestFrame]) -> None:
  """Writes test.txt atomically: a `# dataset_dir=` header, then one line per frame."""
  lines = [_DATASET_DIR_PREFIX + os.path.abspath(dataset_dir)]
  for fr in frames:
    pose = '-' if fr.pose is None else ' '.join(repr(float(v)) for v in fr.pose)
    lines.append(f'{fr.timestamp} {fr.rgb_path} {fr.depth_path or "-"} {pose}')
  tmp = path + '.tmp'
  with open(tmp, 'w') as f:
    f.write('\n'.join(lines) + '\n')
  os.replace(tmp, path)


def read_test_list(path: str) -> Tuple[str, List[TestFrame]]:
  """Reads test.txt; returns (absolute dataset dir, frames).

  Raises:
    FormatError: missing header, or a line that is not `<ts> <rgb> <depth|-> <7 numbers|->`.
  """
  if not os.path.exists(path):
    raise FormatError(f'{path}: no test list here; run gen_data (it writes test.txt)')
  with open(path) as f:
    lines = [ln.rstrip('\n') for ln in f]
  if not lines or not lines[0].startswith(_DATASET_DIR_PREFIX):
    raise FormatError(f'{path}: first line must be "{_DATASET_DIR_PREFIX}<path>"')
  dataset_dir = lines[0][len(_DATASET_DIR_PREFIX):].strip()
  frames = []
  for number, line in enumerate(lines[1:], start=2):
    if not line.strip() or line.startswith('#'):
      continue
    fields = line.split()
    if len(fields) == 4 and fields[3] == '-':
      pose = None
    elif len(fields) == 10:
      try:
        pose = tuple(float(v) for v in fields[3:])
      except ValueError as e:
        raise FormatError(f'{path}:{number}: bad pose ({e})') from e
    else:
      raise FormatError(f'{path}:{number}: expected "<timestamp> <rgb> <depth|-> '
                        f'<tx ty tz qx qy qz qw|->", got {line!r}')
    frames.append(TestFrame(timestamp=fields[0], rgb_path=fields[1],
                            depth_path=None if fields[2] == '-' else fields[2], pose=pose))
  return dataset_dir, frames
