"""The training input pipeline over gen_data output (vid2depth's reader.py as tf.data).

make_dataset yields dicts:
  'image_stack':    float32 [B, H, W, 3S] in [0, 1]; frame i at channels 3i..3i+2
  'intrinsics':     float32 [B, num_scales, 3, 3]; scale s has fx, fy, cx, cy / 2**s
  'intrinsics_inv': float32 [B, num_scales, 3, 3]
Training: the (strip, camera) pairs are reshuffled every epoch and repeated, decoded in
parallel, mixed in a shuffle buffer, colour- then scale/crop-augmented (spec section 2), flipped
if DataConfig.flip_images, batched with drop_remainder and prefetched. Everything random is
seeded from DataConfig.seed (stateless draws keyed by the element's position), so two runs with
the same config give the same batches. training=False: one pass in train.txt order, no
augmentation (the flip, a property of the model being trained, still applies), the last
partial batch kept.

Camera files are parsed and every strip's size is checked (JPEG headers only) when the dataset
is built, so a bad data_dir fails at once with one line naming the file, not mid-training.
"""

import os
from typing import List, Tuple

import numpy as np
from PIL import Image
import tensorflow as tf

from vid2depth_indoor.config import NUM_SCALES, DataConfig
from vid2depth_indoor.data import augment
from vid2depth_indoor.data import format as data_format
from vid2depth_indoor.geometry.intrinsics import intrinsics_pyramid, invert_intrinsics


class DataError(ValueError):
  """The training data cannot be read as configured (the message names the file and the fix)."""


def _list_path(config: DataConfig) -> str:
  return os.path.join(config.data_dir, data_format.TRAIN_LIST_NAME)


def _read_entries(config: DataConfig) -> List[Tuple[str, str]]:
  path = _list_path(config)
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
  return len(_read_entries(config)) // config.batch_size


def load_examples(config: DataConfig) -> Tuple[List[str], np.ndarray]:
  """Strip paths and their intrinsics, checked against the config.

  Returns:
    (jpg paths [N], float32 [N, 3, 3]).

  Raises:
    DataError: missing or empty train.txt, a missing or malformed file, or a strip whose size
      is not (img_height, seq_length * img_width).
  """
  entries = _read_entries(config)
  want = (config.seq_length * config.img_width, config.img_height)
  paths, cams = [], []
  for folder, frame_id in entries:
    jpg, cam = data_format.snippet_paths(config.data_dir, folder, frame_id)
    try:
      with Image.open(jpg) as im:
        size = im.size
      cams.append(data_format.read_cam_file(cam))
    except (OSError, data_format.FormatError) as e:
      raise DataError(f'{jpg}: cannot read this snippet ({e}); rerun gen_data') from None
    if size != want:
      raise DataError(
          f'{jpg}: strip is {size[0]}x{size[1]} but the config expects {want[0]}x{want[1]} '
          f'(seq_length={config.seq_length} x img_width={config.img_width}, '
          f'img_height={config.img_height}); pass matching --img_height/--img_width/'
          '--seq_length or regenerate the data with gen_data')
    paths.append(jpg)
  return paths, np.stack(cams).astype(np.float32)


def _decode(path: tf.Tensor, intrinsics: tf.Tensor, height: int, strip_width: int):
  image = tf.io.decode_jpeg(tf.io.read_file(path), channels=3)
  return tf.ensure_shape(image, [height, strip_width, 3]), intrinsics


def make_dataset(config: DataConfig, num_scales: int = NUM_SCALES,
                 training: bool = True) -> tf.data.Dataset:
  """The tf.data pipeline over `<data_dir>/train.txt`.

  Args:
    config: data location, sizes, batch size, augmentation and seed.
    num_scales: scales of the intrinsics pyramid.
    training: shuffle, repeat and augment (True), or one ordered pass without augmentation.

  Returns:
    A dataset of {'image_stack': float32 [B, H, W, 3S], 'intrinsics': float32
    [B, num_scales, 3, 3], 'intrinsics_inv': float32 [B, num_scales, 3, 3]}.

  Raises:
    DataError: see load_examples; also fewer snippets than one training batch.
  """
  paths, cams = load_examples(config)
  count = len(paths)
  if training and count < config.batch_size:
    raise DataError(f'{_list_path(config)}: {count} snippets, fewer than batch_size='
                    f'{config.batch_size}; generate more (lower --sample_every) or lower '
                    '--batch_size')
  height, width, seq = config.img_height, config.img_width, config.seq_length
  parallel = config.num_parallel_calls or tf.data.AUTOTUNE
  ds = tf.data.Dataset.from_tensor_slices((tf.constant(paths), tf.constant(cams)))
  if training:
    # Reshuffle the file pairs every epoch (the original's seeded filename queues), forever.
    ds = ds.shuffle(count, seed=config.seed, reshuffle_each_iteration=True).repeat()
  ds = ds.map(lambda p, k: _decode(p, k, height, seq * width), num_parallel_calls=parallel,
              deterministic=True)
  if training:
    # The original's shuffle_batch buffer (min_after_dequeue 2000). Capped at one epoch of
    # examples: the file order is already reshuffled every epoch, and a buffer of uint8 strips
    # larger than the data set only costs memory and start-up time.
    ds = ds.shuffle(min(config.shuffle_buffer, count), seed=config.seed + 1)
  base_seed = tf.constant([config.seed, 0], tf.int64)

  def prepare(index, image, intrinsics):
    strip = tf.image.convert_image_dtype(image, tf.float32)  # uint8 -> [0, 1]
    if training and config.augment:
      seeds = tf.random.experimental.stateless_split(
          tf.random.experimental.stateless_fold_in(base_seed, index), num=2)
      strip = augment.color_augment(strip, seeds[0])
      stack = augment.unpack_strip(strip, seq)
      stack, intrinsics = augment.random_scale_crop(stack, intrinsics, seeds[1], height, width)
    else:
      stack = augment.unpack_strip(strip, seq)
    if config.flip_images:
      stack, intrinsics = augment.flip_stack(stack, intrinsics)
    return tf.ensure_shape(stack, [height, width, 3 * seq]), intrinsics

  ds = ds.enumerate().map(lambda i, item: prepare(i, *item), num_parallel_calls=parallel,
                          deterministic=True)
  ds = ds.batch(config.batch_size, drop_remainder=training)

  def pyramid(stack, intrinsics):
    mats = intrinsics_pyramid(intrinsics, num_scales)
    return {'image_stack': stack, 'intrinsics': mats, 'intrinsics_inv': invert_intrinsics(mats)}

  return ds.map(pyramid, num_parallel_calls=parallel).prefetch(tf.data.AUTOTUNE)
