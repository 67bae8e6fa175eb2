"""Ground truth of an RGB-D test set: frames, depth maps in metres, colour images, poses.

Frames come from
  - a gen_data test list (`load_test_frames`, `load_test_blocks`: `<data_dir>/test.txt`,
    INTERFACES.md), the usual source; one block per source sequence, each headed by its
    sequence folder, which `dataset_dir` can override when a one-block list's data has moved;
  - a TUM association file (`frames_from_associations`: the output of TUM's associate.py,
    `rgb_ts rgb_path depth_ts depth_path` per line, paths relative to the sequence folder);
  - every frame of a sequence's depth.txt (`frames_from_depth_list`: no colour, no pose; enough
    for prediction-free baselines such as the constant depth).
Depth PNGs are read with vid2depth_indoor.data.format.read_depth_png (value / depth_scale,
0 = no reading). Nothing here imports TensorFlow.
"""

from __future__ import annotations

import dataclasses
import os
from typing import List, Optional, Tuple

import numpy as np

from vid2depth_indoor.data import format as data_format

FormatError = data_format.FormatError


@dataclasses.dataclass(frozen=True)
class EvalFrame:
  """One test frame with absolute paths.

  Attributes:
    timestamp: the rgb timestamp as written in rgb.txt; predictions are `<timestamp>.npy`.
    rgb_path: absolute path of the colour image, or None.
    depth_path: absolute path of the 16-bit depth PNG, or None (frame not evaluable).
    pose: (tx, ty, tz, qx, qy, qz, qw), camera to world, or None.
  """
  timestamp: str
  rgb_path: Optional[str]
  depth_path: Optional[str]
  pose: Optional[Tuple[float, ...]] = None

  def load_depth(self, depth_scale: float) -> np.ndarray:
    """Ground-truth depth: float32 [H, W], metres, 0 = no reading.

    Raises:
      FormatError: no depth path, or the PNG is missing, unreadable or not 16-bit.
    """
    if self.depth_path is None:
      raise FormatError(f'frame {self.timestamp}: no ground-truth depth in the test list')
    return data_format.read_depth_png(self.depth_path, depth_scale)

  def load_rgb(self) -> np.ndarray:
    """The colour image (model input and previews): uint8 [H, W, 3], as format.read_image.

    Raises:
      FormatError: no rgb path, or the image is missing or unreadable.
    """
    if self.rgb_path is None:
      raise FormatError(f'frame {self.timestamp}: no colour image in the frame list')
    return data_format.read_image(self.rgb_path)  # The one reader: as gen_data reads it.


def _join(dataset_dir: str, path: Optional[str]) -> Optional[str]:
  if path is None:
    return None
  return path if os.path.isabs(path) else os.path.join(dataset_dir, path)


def load_test_blocks(test_list: str, dataset_dir: Optional[str] = None
                     ) -> List[Tuple[str, List[EvalFrame]]]:
  """The blocks of a gen_data test list: per source sequence, (its folder, its frames).

  test.txt holds one block per sequence gen_data was given (INTERFACES.md); each block's paths
  are relative to its own `# dataset_dir=` header.

  Args:
    test_list: `<data_dir>/test.txt`, or its folder.
    dataset_dir: the sequence folder, overriding the header; only for a one-block list.

  Returns:
    [(absolute sequence folder, frames in list order with absolute paths)], in file order.

  Raises:
    FormatError: the list is missing or malformed, a sequence folder does not exist, or
      dataset_dir is given for a list of several blocks.
  """
  if os.path.isdir(test_list):
    test_list = os.path.join(test_list, data_format.TEST_LIST_NAME)
  blocks = data_format.read_test_blocks(test_list)
  if dataset_dir and len(blocks) > 1:
    raise FormatError(f'{test_list}: --dataset_dir overrides the folder of a one-sequence test '
                      f'list, but this one has {len(blocks)} blocks (sequences); drop '
                      '--dataset_dir and fix each block\'s "# dataset_dir=" line instead')
  out = []
  for block in blocks:
    root = dataset_dir or block.dataset_dir
    if not os.path.isdir(root):
      raise FormatError(f'{test_list}: the sequence folder {root} does not exist; pass its new '
                        'location (evaluate.py --dataset_dir)' if len(blocks) == 1 else
                        f'{test_list}: the sequence folder {root} does not exist; fix that '
                        'block\'s "# dataset_dir=" line')
    frames = [EvalFrame(timestamp=line.timestamp, rgb_path=_join(root, line.rgb_path),
                        depth_path=_join(root, line.depth_path), pose=line.pose)
              for line in block.frames]
    _check_frames_in(frames, test_list, root, block.dataset_dir)
    out.append((root, frames))
  return out


def _check_frames_in(frames: List[EvalFrame], test_list: str, root: str, header: str) -> None:
  """Refuses a block none of whose listed files is in its sequence folder (FormatError).

  That is a list of another sequence (e.g. --dataset_dir naming another folder than the one
  the list was made from), not frames to skip one by one.
  """
  listed = [p for f in frames for p in (f.rgb_path, f.depth_path) if p is not None]
  if not listed or any(os.path.exists(p) for p in listed):
    return
  first = next(f for f in frames if f.rgb_path or f.depth_path)
  missing = (f'{test_list}: its {len(frames)} frames are not in the sequence {root} (no '
             f'{first.rgb_path or first.depth_path} there, nor any other file the list names)')
  if os.path.realpath(header) != os.path.realpath(root):
    raise FormatError(f'{missing}; the list was made from {header}: evaluate it against that '
                      f'folder (drop --dataset_dir), or use the test.txt gen_data wrote for {root}')
  raise FormatError(f'{missing}; rerun gen_data on the sequence, or pass its new location '
                    '(evaluate.py --dataset_dir)')


def load_test_frames(test_list: str,
                     dataset_dir: Optional[str] = None) -> Tuple[str, List[EvalFrame]]:
  """Frames of a gen_data test list, every block's (load_test_blocks), in list order.

  Args:
    test_list: `<data_dir>/test.txt`, or its folder.
    dataset_dir: the sequence folder, overriding the list's `# dataset_dir=` header (one-block
      lists only).

  Returns:
    (the first block's sequence folder, all frames in list order, absolute paths).

  Raises:
    FormatError: as load_test_blocks.
  """
  blocks = load_test_blocks(test_list, dataset_dir)
  return blocks[0][0], [frame for _, frames in blocks for frame in frames]


def _data_lines(path: str) -> List[Tuple[int, List[str]]]:
  if not os.path.exists(path):
    raise FormatError(f'{path}: file not found')
  out = []
  with open(path) as f:
    for number, line in enumerate(f, start=1):
      # TUM's tools accept commas and tabs as separators and skip '#' lines.
      fields = line.replace(',', ' ').replace('\t', ' ').split()
      if fields and not fields[0].startswith('#'):
        out.append((number, fields))
  return out


def frames_from_associations(path: str, dataset_dir: Optional[str] = None) -> List[EvalFrame]:
  """Frames of a TUM association file (`rgb_ts rgb_path depth_ts depth_path` lines).

  Args:
    path: the association file (associate.py rgb.txt depth.txt > associations.txt).
    dataset_dir: folder the paths are relative to (default: the file's folder).

  Returns:
    Frames keyed by their rgb timestamps, without poses.

  Raises:
    FormatError: a line does not have the four fields.
  """
  root = dataset_dir or os.path.dirname(os.path.abspath(path))
  frames = []
  for number, fields in _data_lines(path):
    if len(fields) < 4:
      raise FormatError(f'{path}:{number}: expected "rgb_ts rgb_path depth_ts depth_path" '
                        f'(TUM associate.py output), got {" ".join(fields)!r}')
    frames.append(EvalFrame(timestamp=fields[0], rgb_path=_join(root, fields[1]),
                            depth_path=_join(root, fields[3])))
  if not frames:
    raise FormatError(f'{path}: no frames listed')
  return frames


def frames_from_depth_list(dataset_dir: str) -> List[EvalFrame]:
  """Every frame of `<dataset_dir>/depth.txt`, keyed by its depth timestamp (no colour, no pose).

  Raises:
    FormatError: depth.txt is missing, malformed or empty.
  """
  path = os.path.join(dataset_dir, 'depth.txt')
  frames = []
  for number, fields in _data_lines(path):
    if len(fields) < 2:
      raise FormatError(f'{path}:{number}: expected "timestamp filename"')
    frames.append(EvalFrame(timestamp=fields[0], rgb_path=None,
                            depth_path=_join(dataset_dir, fields[1])))
  if not frames:
    raise FormatError(f'{path}: no depth frames listed')
  return frames
