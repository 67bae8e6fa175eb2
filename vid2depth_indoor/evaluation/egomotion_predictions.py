"""Ego-motion prediction folders: snippets of a sequence at a stride, written and read back.

predict_egomotion.py writes, and evaluate.py reads, a folder of
  <rgb timestamp of frame i>.npy   float32 [S-1, 6], vid2depth's vectors [tx ty tz rx ry rz] of
                                   the snippet of frames i, i+k, ..., i+(S-1)k (row j maps
                                   camera j+1 into camera j of the snippet);
  egomotion.json                   (INFO_FILENAME) {"sample_every": k, "seq_length": S,
                                   "dataset_dir", "model_dir", "img_height", "img_width",
                                   "flip_images", "snippets", "skipped", "complete"};
  egomotion.files                  the files written, one JSON string a line (output_dirs.py).
Frames are indexed in rgb.txt line order as gen_data indexes them (gen_data/tum.py: repeated
timestamps dropped; the nearest ground-truth pose within GenDataConfig.max_difference), so the
snippet starts i are every frame where i + (S-1)k exists: N frames give N - (S-1)k snippets
(the multiples of k are the training snippets' first frames; the other starts are snippets of
the same stride). Frames are decoded as gen_data decodes them (format.read_image) and resized
with format.resize_image (PIL bilinear on uint8), without undistortion (gen_data's default).
A flipped-trained model is fed the frames as they are; evaluate.py --flipped_egomotion mirrors
its motion back. TensorFlow is imported only by open_model.
"""

import dataclasses
import io
import json
import os
import re
import time
from typing import Any, Callable, Dict, List, Optional, Sequence

import numpy as np

from vid2depth_indoor import config as config_lib
from vid2depth_indoor import output_dirs
from vid2depth_indoor.data import format as format_lib
from vid2depth_indoor.evaluation import rgbd

INFO_FILENAME = 'egomotion.json'
"""Written beside the .npy files: the stride, seq_length and sequence of the folder."""

PredictFn = Callable[[np.ndarray], np.ndarray]
LogFn = Callable[[str], None]


class PredictionError(ValueError):
  """Bad input or a model that cannot be used (the message names it and the fix)."""


@dataclasses.dataclass
class EgomotionModel:
  """What predict_sequence needs of a model.

  Attributes:
    predict: uint8 [B, H, W, 3S] -> float32 [B, S-1, 6].
    height: H.
    width: W.
    seq_length: S.
    flip_images: trained on flipped frames (None: unknown, no config asset).
  """
  predict: PredictFn
  height: int
  width: int
  seq_length: int
  flip_images: Optional[bool] = None


# ----------------------------------------------------------------------------------------------
# Snippets.


def snippet_starts(num_frames: int, seq_length: int, stride: int) -> range:
  """First frames of every snippet i, i+k, ..., i+(S-1)k that fits in num_frames frames."""
  return range(max(0, num_frames - (seq_length - 1) * stride))


def snippet_frames(start: int, seq_length: int, stride: int) -> List[int]:
  """Frame indices of the snippet starting at `start`: start + j * stride, j < seq_length."""
  return [start + j * stride for j in range(seq_length)]


def load_sequence(dataset_dir: str) -> list:
  """gen_data's frames of a TUM-layout folder, in rgb.txt order (gen_data.common.Frame list).

  Raises:
    PredictionError: not a folder, no rgb.txt, no frames, or a malformed list.
  """
  # gen_data's reader, so that frame indices are gen_data's; its warnings are about depth
  # association, which ego-motion does not use: kept out of the output.
  from gen_data import common  # pylint: disable=import-outside-toplevel
  from gen_data import tum  # pylint: disable=import-outside-toplevel
  reporter = common.Reporter(prefix='vid2depth', err=io.StringIO(), quiet=True)
  max_difference = config_lib.field_default(config_lib.GenDataConfig, 'max_difference')
  try:
    return tum.load_tum_sequence(dataset_dir, max_difference, reporter).frames
  except tum.SequenceError as e:
    raise PredictionError(str(e)) from e


def eval_frames(dataset_dir: str) -> List[rgbd.EvalFrame]:
  """load_sequence as evaluation frames: rgb timestamps, paths, ground-truth poses.

  Raises:
    PredictionError: see load_sequence.
  """
  return [rgbd.EvalFrame(timestamp=f.stamp, rgb_path=f.rgb_file, depth_path=f.depth_file,
                         pose=f.pose) for f in load_sequence(dataset_dir)]


def read_info(directory: str) -> Optional[Dict[str, Any]]:
  """A folder's egomotion.json, checked, or None if it has none.

  Raises:
    PredictionError: unreadable, or sample_every / seq_length missing or invalid.
  """
  path = os.path.join(directory, INFO_FILENAME)
  if not os.path.exists(path):
    return None
  try:
    with open(path) as f:
      info = json.load(f)
  except (OSError, ValueError) as e:
    raise PredictionError(f'{path}: not readable JSON ({e}); rerun predict_egomotion.py or '
                          'delete it') from e
  if not isinstance(info, dict):
    raise PredictionError(f'{path}: expected a JSON object with sample_every and seq_length')
  for key, least in (('sample_every', 1), ('seq_length', 2)):
    value = info.get(key)
    if not isinstance(value, int) or isinstance(value, bool) or value < least:
      raise PredictionError(f'{path}: {key}={value!r} must be an integer >= {least}; rerun '
                            'predict_egomotion.py or delete the file')
  return info


PROGRAM = 'predict_egomotion'


def legacy_files(output_dir: str, info) -> List[str]:
  """The predictions of a folder written before files records existed (output_dirs.py): the
  `<rgb timestamp>.npy` beside its egomotion.json (a user's precious.npy is no timestamp)."""
  del info  # The names do not depend on it.
  return [p for p in output_dirs.files_matching(output_dir, '', ('.npy',))
          if re.fullmatch(r'\d+(\.\d+)?\.npy', os.path.basename(p))]


def check_output_dir(output_dir: str, overwrite: bool) -> output_dirs.Contents:
  """The refusals for output_dir, before anything is written (output_dirs.py's rules).

  Its own files are those egomotion.files lists (or, in a folder written before files records
  existed, the .npy beside an egomotion.json); another program's files there, a user's .npy,
  or with overwrite any file not its own, are refused; its own without overwrite too.

  Returns:
    The folder's contents (empty for an absent folder).

  Raises:
    PredictionError: the one-line refusal.
  """
  if not os.path.exists(output_dir):
    problem = output_dirs.path_problem(output_dir)  # e.g. under a file: one line, no traceback
    if problem:
      raise PredictionError(f'--output_dir={output_dir}: cannot create this folder: {problem}')
    return output_dirs.Contents([], [], {}, [])
  if not os.path.isdir(output_dir):
    raise PredictionError(f'--output_dir={output_dir}: exists and is not a folder')
  contents = output_dirs.folder_contents(output_dir, PROGRAM, INFO_FILENAME, legacy_files)
  try:
    output_dirs.check_foreign(output_dir, '--output_dir', PROGRAM, contents,
                              clearing=overwrite and bool(contents.own))
  except output_dirs.OutputDirError as e:
    raise PredictionError(str(e)) from None
  if contents.own and not overwrite:
    raise PredictionError(f'--output_dir={output_dir}: already holds {len(contents.own)} '
                          'prediction files; pass --overwrite to replace them (only this '
                          'program\'s own files), or choose a new folder (mixed runs would be '
                          'evaluated together)')
  return contents


def prepare_output_dir(output_dir: str, overwrite: bool) -> None:
  """Creates output_dir; refuses (or, with overwrite, deletes) earlier predictions in it.

  Raises:
    PredictionError: check_output_dir's refusals, or a folder that cannot be made.
  """
  contents = check_output_dir(output_dir, overwrite)
  try:
    output_dirs.make_dir(output_dir, '--output_dir')
    output_dirs.clear_owned(output_dir, contents.own + contents.own_records)
    output_dirs.make_dir(output_dir, '--output_dir')
    output_dirs.reset_files_record(output_dir, INFO_FILENAME, [])
  except output_dirs.OutputDirError as e:
    raise PredictionError(str(e)) from None


def write_info(output_dir: str, info: Dict[str, object]) -> str:
  """Writes egomotion.json (what evaluate.py needs to rebuild the snippets); returns its path."""
  path = os.path.join(output_dir, INFO_FILENAME)
  with open(path, 'w') as f:
    json.dump(info, f, indent=2, sort_keys=True)
    f.write('\n')
  return path


def predict_sequence(frames: Sequence, model: EgomotionModel, stride: int, output_dir: str,
                     batch_size: int, log: LogFn = print) -> Dict[str, object]:
  """Predicts and writes the ego-motion of every snippet of a sequence.

  Args:
    frames: the sequence's frames in order, each with `.stamp` (rgb timestamp as written) and
      `.rgb_file` (absolute image path): gen_data.common.Frame.
    model: the model and its input size.
    stride: k, frames between consecutive frames of a snippet (>= 1).
    output_dir: existing folder; gets `<stamp of the first frame>.npy`, float32 [S-1, 6].
    batch_size: snippets per model call.
    log: progress lines.

  Returns:
    {'snippets': written, 'skipped': snippets with an undecodable frame,
     'bad_frames': [paths], 'seconds': wall time}.

  Raises:
    PredictionError: the sequence is too short, or the model's output has the wrong shape.
  """
  seq_length = model.seq_length
  starts = snippet_starts(len(frames), seq_length, stride)
  if not starts:
    raise PredictionError(
        f'{len(frames)} frames: a snippet of {seq_length} frames {stride} apart needs '
        f'{(seq_length - 1) * stride + 1}; lower --sample_every or use a longer sequence')
  cache: Dict[int, Optional[np.ndarray]] = {}
  bad_frames: List[str] = []

  def frame(index: int) -> Optional[np.ndarray]:
    if index not in cache:
      try:
        image = format_lib.read_image(frames[index].rgb_file)
        cache[index] = format_lib.resize_image(image, model.width, model.height)
      except format_lib.FormatError as e:
        bad_frames.append(f'{frames[index].rgb_file} ({e})')
        cache[index] = None
    return cache[index]

  written, skipped = 0, 0
  expected = (seq_length - 1, 6)
  start_time = last_log = time.perf_counter()
  batch_starts: List[int] = []
  batch_stacks: List[np.ndarray] = []

  def flush() -> int:
    if not batch_stacks:
      return 0
    out = np.asarray(model.predict(np.stack(batch_stacks)))  # [B, S-1, 6]
    if out.shape != (len(batch_stacks),) + expected:
      raise PredictionError(f'the model returned ego-motion of shape {out.shape} for '
                            f'{len(batch_stacks)} snippets of {seq_length} frames; expected '
                            f'{(len(batch_stacks),) + expected}')
    try:  # Listed as this program's files before they are written (output_dirs.py).
      output_dirs.record_files(output_dir, INFO_FILENAME,
                               [f'{frames[first].stamp}.npy' for first in batch_starts])
    except output_dirs.OutputDirError as e:
      raise PredictionError(str(e)) from None
    for first, motion in zip(batch_starts, out):
      np.save(os.path.join(output_dir, f'{frames[first].stamp}.npy'),
              motion.astype(np.float32))
    count = len(batch_stacks)
    batch_starts.clear()
    batch_stacks.clear()
    return count

  for start in starts:
    for index in [i for i in cache if i < start]:
      del cache[index]  # Earlier frames are not in any later snippet.
    images = [frame(i) for i in snippet_frames(start, seq_length, stride)]
    if any(image is None for image in images):
      skipped += 1
      continue
    batch_starts.append(start)
    batch_stacks.append(np.concatenate(images, axis=2))  # [H, W, 3S], frames in time order
    if len(batch_stacks) == batch_size:
      written += flush()
      now = time.perf_counter()
      if now - last_log > 2.0:
        last_log = now
        log(f'{written + skipped}/{len(starts)} snippets | '
            f'{written / (now - start_time):.1f} snippets/s')
  written += flush()
  seconds = time.perf_counter() - start_time
  log(f'{written + skipped}/{len(starts)} snippets | {written / max(seconds, 1e-9):.1f} '
      'snippets/s')
  return {'snippets': written, 'skipped': skipped, 'bad_frames': bad_frames,
          'seconds': seconds}


# ----------------------------------------------------------------------------------------------
# The SavedModel.


def open_model(model_dir: str, seq_length: int = 0, height: int = 0,
               width: int = 0) -> EgomotionModel:
  """Loads a SavedModel's egomotion signature with its size and seq_length.

  Args:
    model_dir: the SavedModel folder.
    seq_length: 0, or the S the caller expects (checked against the model's).
    height: 0, or H (needed only without a config asset; else checked).
    width: 0, or W (likewise).

  Raises:
    PredictionError: not a SavedModel, no egomotion signature, or flags that contradict it.
  """
  import tensorflow as tf  # pylint: disable=import-outside-toplevel
  from vid2depth_indoor import export_lib  # pylint: disable=import-outside-toplevel
  if not os.path.isdir(model_dir):
    raise PredictionError(f'--model_dir={model_dir}: no such directory (expected a SavedModel '
                          'written by vid2depth_indoor/export.py)')
  from google.protobuf import message  # pylint: disable=import-outside-toplevel
  has_pb = os.path.exists(os.path.join(model_dir, 'saved_model.pb'))
  try:
    own_config = has_pb and export_lib.root_asset_path(model_dir, 'config_asset') is not None
  except message.DecodeError as e:  # A damaged or truncated file: one line, not a traceback.
    raise PredictionError(f'{model_dir}/saved_model.pb is corrupt ({e}); export it again') from e
  if has_pb and not own_config:
    # Not ours, or stripped of its asset: the signature still fixes S (3S input channels).
    module = tf.saved_model.load(model_dir)
    signature = module.signatures.get(export_lib.EGOMOTION_SIGNATURE)
    if signature is None:
      raise PredictionError(f'{model_dir}: no {export_lib.EGOMOTION_SIGNATURE!r} signature '
                            f'(has {sorted(module.signatures)})')
    spec = signature.structured_input_signature[1].get('image_stack')
    if spec is None:
      raise PredictionError(f'{model_dir}: the egomotion signature has no image_stack input')
    channels = spec.shape[-1]
    model_seq = channels // 3 if channels else 0
    if seq_length and model_seq and seq_length != model_seq:
      raise PredictionError(f'--seq_length={seq_length}, but {model_dir} takes {channels} '
                            f'channels ({model_seq} frames)')
    seq_length = seq_length or model_seq or 3
    if not (height and width):
      raise PredictionError(f'{model_dir} has no config asset, so its input size is unknown: '
                            'pass --img_height and --img_width (the size it was trained at)')

    def predict(stack: np.ndarray) -> np.ndarray:
      return signature(image_stack=tf.constant(stack))['egomotion'].numpy()

    return EgomotionModel(predict, height, width, seq_length)
  try:
    loaded = export_lib.load(model_dir)
  except export_lib.ExportError as e:
    raise PredictionError(str(e)) from e
  for name, given, own in (('seq_length', seq_length, loaded.seq_length),
                           ('img_height', height, loaded.height),
                           ('img_width', width, loaded.width)):
    if given and given != own:
      raise PredictionError(f'--{name}={given}, but {model_dir} was trained with {name} {own} '
                            f'(its config asset); leave --{name} out')
  try:
    loaded.signature(export_lib.EGOMOTION_SIGNATURE)  # A clear error if it is missing.
  except export_lib.ExportError as e:  # e.g. an ELWF pipeline SavedModel (depth only)
    raise PredictionError(str(e)) from e

  def predict_loaded(stack: np.ndarray) -> np.ndarray:
    try:
      return loaded.egomotion(stack)
    except export_lib.ExportError as e:
      raise PredictionError(str(e)) from e

  return EgomotionModel(predict_loaded, loaded.height, loaded.width, loaded.seq_length,
                        loaded.flipped)
