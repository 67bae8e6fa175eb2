"""The training input pipeline over gen_data output (vid2depth's reader.py as tf.data).

make_dataset yields dicts:
  'image_stack':    float32 [B, H, W, 3S] in [0, 1]; frame i at channels 3i..3i+2
  'intrinsics':     float32 [B, num_scales, 3, 3]; scale s has fx, fy, cx, cy / 2**s
  'intrinsics_inv': float32 [B, num_scales, 3, 3]
  'translation_prior': float32 [B, S-1, 3] (make_dataset(translation_priors=True) only): per
                    egomotion vector k (T_{k <- k+1}) the unit direction of its translation
                    that gen_data's essential matrices give for rectified strips (zero where
                    none is known; translation_prior_directions)
  'translation_length': float32 [B, S-1] (also translation_lengths=True): the length of that
                    translation in units of the target frame's mean inverse depth (zero where
                    unknown; translation_prior_lengths)
Training: the (strip, camera) pairs are reshuffled every epoch and repeated, decoded in
parallel, mixed in a shuffle buffer, colour- then scale/crop-augmented (spec section 2), flipped
if DataConfig.flip_images, batched with drop_remainder and computed ahead of the training step
(the last map's own parallel calls). Everything random is
seeded from DataConfig.seed (stateless draws keyed by the element's position), so two runs with
the same config give the same batches. training=False: one pass in train.txt order, no
augmentation (the flip, a property of the model being trained, still applies), the last
partial batch kept.

Camera files are parsed and every strip's size is checked (JPEG headers) when the dataset is
built, then every strip is decoded once with the training decoder (tf.io.decode_jpeg, in
parallel: about 1 ms per 960x192 strip per core), so a bad data_dir, or a strip damaged inside
an intact JPEG frame, fails at once with one line naming the file, not mid-training.
bad_strips() re-runs that decode check: the training loop uses it to name the file when a strip
becomes undecodable during training.
"""

import re
import time
from typing import Callable, List, Optional, Sequence, Tuple

import numpy as np
import tensorflow as tf

from vid2depth_indoor.config import NUM_SCALES, DataConfig
from vid2depth_indoor.data import augment
from vid2depth_indoor.data import format as data_format
from vid2depth_indoor.data.train_list import (  # pylint: disable=unused-import
    DataError, check_snippet, list_path, read_entries, steps_per_epoch)
from vid2depth_indoor.geometry.intrinsics import intrinsics_pyramid, invert_intrinsics

# The map functions are plain TensorFlow (no Python control flow on tensors), so autograph's
# source conversion would only add start-up time: about 2.5 s per training pipeline, measured.
plain = tf.autograph.experimental.do_not_convert


def translation_prior_directions(directions: np.ndarray) -> np.ndarray:
  """Per egomotion vector, the unit direction of its translation, from `_trans.txt`.

  A rectified strip's frame i has the middle frame m's orientation, so X_m = X_i' + t_mi
  (gen_data/rectify.py). Egomotion vector k is T_{k <- k+1}: for k + 1 = m its translation is
  -t_mk, for k = m it is t_m,k+1; a pair without the middle frame has no direction here.

  Args:
    directions: float [S, 3], `_trans.txt` (unit t_mi, zero where unknown; the middle's zero).

  Returns:
    float32 [S-1, 3], zero rows where unknown.
  """
  d = np.asarray(directions, dtype=np.float64)
  seq = d.shape[0]
  middle = seq // 2  # gen_data's target position (gen_data/snippets.py: target_position)
  out = np.zeros((seq - 1,) + d.shape[1:], np.float32)
  out[middle - 1] = -d[middle - 1]
  if middle + 1 < seq:
    out[middle] = d[middle + 1]
  return out


def translation_prior_lengths(lengths: np.ndarray) -> np.ndarray:
  """Per egomotion vector, its translation length, from `_trans.txt`'s lengths.

  As translation_prior_directions (the same frames, no sign: a length is the same either way
  round); the others 0 (unknown).

  Args:
    lengths: float [S] (0 where unknown; the middle's 0).

  Returns:
    float32 [S-1].
  """
  return np.abs(translation_prior_directions(np.asarray(lengths, np.float64)[:, np.newaxis]))[:, 0]


def load_translation_priors(config: DataConfig, lengths: bool = False):
  """translation_prior_directions of every snippet in the list: float32 [N, S-1, 3]; with
  lengths, also translation_prior_lengths: (directions, float32 [N, S-1]).

  Raises:
    DataError: a `_trans.txt` missing or malformed, or without lengths when they are asked
      for (naming it and the fix).
  """
  priors, sizes = [], []
  for folder, frame_id in read_entries(config):
    path = data_format.translations_path(config.data_dir, folder, frame_id)
    try:
      if lengths:
        rows = data_format.read_translation_lengths(path, config.seq_length, directions=True)
        directions = rows[:, :3]
        sizes.append(translation_prior_lengths(rows[:, 3]))
      else:
        directions = data_format.read_translations(path, config.seq_length)
    except data_format.FormatError as e:
      reader_flags = ('--translation_length=estimated' if lengths else
                      '--translation_prior_weight or --translation_direction=estimated')
      raise DataError(f'{e} ({reader_flags} reads it)') from None
    priors.append(translation_prior_directions(directions))
  directions = np.stack(priors).astype(np.float32)
  return (directions, np.stack(sizes).astype(np.float32)) if lengths else directions


def load_examples(config: DataConfig, log: Optional[Callable[[str], None]] = None
                  ) -> Tuple[List[str], np.ndarray]:
  """Strip paths and their intrinsics, checked against the config; every strip decoded once.

  Args:
    config: data location and sizes.
    log: where the decode check's progress line goes (None: silent).

  Returns:
    (jpg paths [N], float32 [N, 3, 3]).

  Raises:
    DataError: missing or empty train.txt, a missing or malformed file, a strip whose size
      is not (img_height, seq_length * img_width), or one that does not decode.
  """
  paths, cams = [], []
  for folder, frame_id in read_entries(config):
    jpg, cam = check_snippet(config, folder, frame_id)
    paths.append(jpg)
    cams.append(cam)
  _check_strips_decode(paths, config, log)
  return paths, np.stack(cams).astype(np.float32)


def _decode_strip(path: tf.Tensor, height: int, strip_width: int) -> tf.Tensor:
  """uint8 [height, strip_width, 3]: the training decoder (and the decode checks' one)."""
  image = tf.io.decode_jpeg(tf.io.read_file(path), channels=3)
  return tf.ensure_shape(image, [height, strip_width, 3])


def _decode(path: tf.Tensor, intrinsics: tf.Tensor, height: int, strip_width: int):
  return _decode_strip(path, height, strip_width), intrinsics


def undecodable_strips(paths: Sequence[str], height: int, strip_width: int
                       ) -> List[Tuple[str, str]]:
  """(path, reason) of every strip the training decoder rejects, in the order given.

  A full decode (a JPEG damaged in the middle has an intact header and end marker), in
  parallel through tf.data; the failing elements are dropped there and found by their index,
  then decoded once more, eagerly, for TensorFlow's reason.
  """
  if not paths:
    return []
  ds = tf.data.Dataset.from_tensor_slices(tf.constant(list(paths))).enumerate()
  # A pixel of each, not its shape: the static shape would let the decode be optimised away.
  ds = ds.map(plain(lambda i, p: (i, _decode_strip(p, height, strip_width)[0, 0, 0])),
              num_parallel_calls=tf.data.AUTOTUNE, deterministic=False)
  decoded = set()
  for indices, _ in ds.ignore_errors().batch(256).as_numpy_iterator():
    decoded.update(int(i) for i in indices)
  bad = []
  for i, path in enumerate(paths):
    if i in decoded:
      continue
    try:
      _decode_strip(tf.constant(path), height, strip_width)
      reason = 'decoding failed once, then succeeded (a transient read error?)'
    except tf.errors.OpError as e:
      reason = _op_error_text(e)
    bad.append((path, reason))
  return bad


def _op_error_text(error: tf.errors.OpError) -> str:
  """TensorFlow's message without its '{{function_node ...}}' prefix and '[Op:...]' suffix."""
  text = (error.message or type(error).__name__).splitlines()[0]
  text = re.sub(r'\{\{function_node [^}]*\}\}\s*', '', text)
  return re.sub(r'\s*\[Op:\w+\]$', '', text).strip() or type(error).__name__


def describe_bad_strips(bad: Sequence[Tuple[str, str]]) -> str:
  """One line naming the first bad strip, its reason, and how many more there are."""
  path, reason = bad[0]
  more = f' ({len(bad) - 1} more undecodable, e.g. {bad[1][0]})' if len(bad) > 1 else ''
  return f'{path}: this strip does not decode ({reason}){more}'


def bad_strips(config: DataConfig) -> List[Tuple[str, str]]:
  """Decode-checks every strip listed in train.txt again: (path, reason) of those that fail.

  For naming the file after the training pipeline failed to read a batch.

  Raises:
    DataError: train.txt itself is missing or empty.
  """
  paths = [data_format.snippet_paths(config.data_dir, folder, frame_id)[0]
           for folder, frame_id in read_entries(config)]
  return undecodable_strips(paths, config.img_height, config.seq_length * config.img_width)


def _check_strips_decode(paths: Sequence[str], config: DataConfig,
                         log: Optional[Callable[[str], None]]) -> None:
  """Decodes every strip once (cheap next to training: ~1 ms each); DataError on the first bad.

  A full decode rather than a flag to skip it: at ~1 ms per 960x192 strip per core, even
  100,000 snippets take under two minutes, against hours of training that a damaged strip
  would otherwise stop at its first batch.
  """
  start = time.perf_counter()
  if log is not None:
    log(f'decoding all {len(paths)} training strips once to check them ...')
  bad = undecodable_strips(paths, config.img_height, config.seq_length * config.img_width)
  if bad:
    raise DataError(describe_bad_strips(bad) + '; rerun gen_data to rewrite it, or delete its '
                    f'line from {list_path(config)}')
  if log is not None:
    log(f'all {len(paths)} training strips decode ({time.perf_counter() - start:.1f} s)')


def make_dataset(config: DataConfig, num_scales: int = NUM_SCALES,
                 training: bool = True,
                 log: Optional[Callable[[str], None]] = None,
                 translation_priors: bool = False,
                 translation_lengths: bool = False) -> tf.data.Dataset:
  """The tf.data pipeline over `<data_dir>/train.txt`.

  Args:
    config: data location, sizes, batch size, augmentation and seed.
    num_scales: scales of the intrinsics pyramid.
    training: shuffle, repeat and augment (True), or one ordered pass without augmentation.
    log: where the decode check's progress lines go (None: silent).
    translation_priors: also yield 'translation_prior' (load_translation_priors; mirrored with
      the strip under flip_images, as the egomotion is: data_format.flip_egomotion).
    translation_lengths: with translation_priors, also yield 'translation_length'
      (translation_prior_lengths; a mirror keeps them).

  Returns:
    A dataset of {'image_stack': float32 [B, H, W, 3S], 'intrinsics': float32
    [B, num_scales, 3, 3], 'intrinsics_inv': float32 [B, num_scales, 3, 3]} (and
    'translation_prior' float32 [B, S-1, 3], 'translation_length' float32 [B, S-1]).

  Raises:
    DataError: see load_examples; also fewer snippets than one training batch.
  """
  paths, cams = load_examples(config, log)
  count = len(paths)
  if training and count < config.batch_size:
    raise DataError(f'{list_path(config)}: {count} snippets, fewer than batch_size='
                    f'{config.batch_size}; generate more (lower --sample_every) or lower '
                    '--batch_size')
  height, width, seq = config.img_height, config.img_width, config.seq_length
  parallel = config.num_parallel_calls or tf.data.AUTOTUNE
  # The directions travel with their strip only when asked for (nothing extra otherwise).
  extra = ()
  if translation_priors:
    priors = load_translation_priors(config, lengths=translation_lengths)
    sizes = ()
    if translation_lengths:
      priors, sizes = priors[0], (tf.constant(priors[1]),)
    if config.flip_images:
      priors[..., 0] *= -1.0  # A mirrored strip moves mirrored: (tx, ty, tz) -> (-tx, ty, tz).
    extra = (tf.constant(priors),) + sizes
  ds = tf.data.Dataset.from_tensor_slices((tf.constant(paths), tf.constant(cams)) + extra)
  if training:
    # Reshuffle the file pairs every epoch (the original's seeded filename queues), forever.
    ds = ds.shuffle(count, seed=config.seed, reshuffle_each_iteration=True).repeat()
  ds = ds.map(plain(lambda p, k, *t: (*_decode(p, k, height, seq * width), *t)),
              num_parallel_calls=parallel, deterministic=True)
  if training:
    # The original's shuffle_batch buffer (min_after_dequeue 2000). Capped at one epoch of
    # examples: the file order is already reshuffled every epoch, and a buffer of uint8 strips
    # larger than the data set only costs memory and start-up time.
    ds = ds.shuffle(min(config.shuffle_buffer, count), seed=config.seed + 1)
  base_seed = tf.constant([config.seed, 0], tf.int64)

  def prepare(index, image, intrinsics, *prior):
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
    return (tf.ensure_shape(stack, [height, width, 3 * seq]), intrinsics, *prior)

  ds = ds.enumerate().map(plain(lambda i, item: prepare(i, *item)), num_parallel_calls=parallel,
                          deterministic=True)
  ds = ds.batch(config.batch_size, drop_remainder=training)

  def pyramid(stack, intrinsics, *prior):
    mats = intrinsics_pyramid(intrinsics, num_scales)
    batch = {'image_stack': stack, 'intrinsics': mats, 'intrinsics_inv': invert_intrinsics(mats)}
    if prior:
      batch['translation_prior'] = prior[0]
    if len(prior) > 1:
      batch['translation_length'] = prior[1]
    return batch

  # No .prefetch() after it: the parallel map already computes its batches ahead of the training
  # step, and tf.data's PrefetchDataset logs "SEVERE STARVATION: Element ... sat unconsumed for
  # N seconds!" (a C++ warning, outside Python's logging) whenever a batch waits more than 10 s
  # in its buffer: a ready batch waiting for a slow step (the first one traces the graph,
  # validation and checkpoint saves run between steps), which is no starvation at all.
  return ds.map(plain(pyramid), num_parallel_calls=parallel)
