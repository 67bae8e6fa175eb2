"""The training list (`<data_dir>/train.txt`) and its snippets, checked without TensorFlow.

reader.py builds the tf.data pipeline on these checks (every snippet, then every strip
decoded); train.py runs `check_start` before TensorFlow loads, so a wrong --data_dir or image
size is refused in a fraction of a second instead of after TensorFlow's start-up.
"""

import os
from typing import List, Tuple

import numpy as np
from PIL import Image

from vid2depth_indoor.config import DataConfig
from vid2depth_indoor.data import format as data_format


class DataError(ValueError):
  """The training data cannot be read as configured (the message names the file and the fix)."""


def list_path(config: DataConfig) -> str:
  return os.path.join(config.data_dir, data_format.TRAIN_LIST_NAME)


def read_entries(config: DataConfig) -> List[Tuple[str, str]]:
  """(folder, frame id) of every line of train.txt; DataError if it is missing or empty."""
  path = list_path(config)
  if not config.data_dir:
    raise DataError('DataConfig.data_dir is empty; pass the gen_data output folder '
                    '(--data_dir)')
  try:
    entries = data_format.read_split_list(path)
  except data_format.FormatError as e:
    raise DataError(str(e)) from None
  if not entries:
    raise DataError(f'{path}: no snippets listed; rerun gen_data (its log says why none were '
                    'written)')
  return entries


def steps_per_epoch(config: DataConfig) -> int:
  """Lines of train.txt // batch size (vid2depth's steps_per_epoch)."""
  return len(read_entries(config)) // config.batch_size


def check_snippet(config: DataConfig, folder: str, frame_id: str) -> Tuple[str, np.ndarray]:
  """(strip path, K [3, 3]) of one snippet, its size and cam file checked against the
  config (DataError naming the strip and the fix otherwise)."""
  jpg, cam = data_format.snippet_paths(config.data_dir, folder, frame_id)
  want = (config.seq_length * config.img_width, config.img_height)
  try:
    with Image.open(jpg) as im:
      size = im.size
  except OSError as e:
    raise DataError(f'{jpg}: cannot read this snippet ({e}); rerun gen_data') from None
  if size != want:
    raise DataError(
        f'{jpg}: strip is {size[0]}x{size[1]} but the config expects {want[0]}x{want[1]} '
        f'(seq_length={config.seq_length} x img_width={config.img_width}, '
        f'img_height={config.img_height}); pass matching --img_height/--img_width/'
        '--seq_length or regenerate the data with gen_data')
  try:  # Checked here, where it is read: a NaN K would silently mask every pixel.
    return jpg, data_format.read_cam_file(cam, config.img_width, config.img_height)
  except data_format.FormatError as e:
    raise DataError(f'{jpg}: cannot read this snippet ({e}); rerun gen_data') from None


def check_start(config: DataConfig) -> None:
  """train.txt and its first snippet: the usual mistakes (a wrong --data_dir, sizes that do not
  match the data) in milliseconds. The training pipeline checks every snippet again."""
  folder, frame_id = read_entries(config)[0]
  check_snippet(config, folder, frame_id)
