"""TensorFlow Lite export of the depth model and of the ELWF pipeline (tf.lite.TFLiteConverter).

The .tflite has ONE signature `depth`: input `image` uint8 [1, H, W, 3] -> outputs `depth` and
`disparity` float32 [1, H, W, 1] (tflite_runner.py runs it), whatever the quantisation:

- 'none': float32, the SavedModel's graph (the frozen, batch-norm-folded convs) as is;
- 'float16': float16 weights (half the file), computed in float32 (or float16 where the
  delegate can);
- 'dynamic_range': int8 weights, activations quantised on the fly by the hybrid kernels;
- 'int8': full integer: int8 weights and activations inside, calibrated on representative
  frames (--representative_data: a folder of images or a gen_data test.txt, resized with
  format.resize_image); the uint8 input is cast and quantised in the graph and the outputs
  dequantised, so the interface stays uint8 in, float32 out (depth = 1 / disparity is computed
  after the dequantisation).

The size check of the SavedModel's signature is not needed: the input shape is fixed. The
file is written atomically (temp file + os.replace) with `<file>.json` beside it recording what
made it (checkpoint or members, quantisation, size, options). bfloat16 is refused (TFLite has
no bfloat16 kernels); the median filter is refused (the project's native op; TFLite lacks it).
"""

import datetime
import glob
import json
import os
import tempfile
from typing import Callable, List, Optional, Sequence

import numpy as np
import tensorflow as tf

from vid2depth_indoor import config as config_lib
from vid2depth_indoor import export_lib
from vid2depth_indoor.data import format as format_lib
from vid2depth_indoor.tflite_options import (  # pylint: disable=unused-import
    TFLiteExportError, check_options, check_pipeline_filter, settings_path)
from vid2depth_indoor.tflite_runner import INPUT, QUANTIZATIONS, SIGNATURE

IMAGE_EXTENSIONS = ('.png', '.jpg', '.jpeg', '.bmp', '.ppm', '.tif', '.tiff')
DEFAULT_REPRESENTATIVE_FRAMES = 100
LogFn = Callable[[str], None]


def representative_frames(source: str, width: int, height: int,
                          max_frames: int = DEFAULT_REPRESENTATIVE_FRAMES) -> np.ndarray:
  """uint8 [N, height, width, 3]: up to max_frames frames, evenly spread, of a folder or test.txt.

  Raises:
    TFLiteExportError: no images there, or one cannot be read.
  """
  if os.path.isdir(source):
    paths = sorted(p for p in glob.glob(os.path.join(source, '*'))
                   if os.path.splitext(p)[1].lower() in IMAGE_EXTENSIONS)
  elif source.endswith('.txt'):
    try:
      dataset_dir, entries = format_lib.read_test_list(source)
    except format_lib.FormatError as e:
      raise TFLiteExportError(str(e)) from e
    paths = [os.path.join(dataset_dir, e.rgb_path) for e in entries]
  else:
    raise TFLiteExportError(f'--representative_data={source}: expected a folder of images or '
                            'a gen_data test.txt')
  if not paths:
    raise TFLiteExportError(f'--representative_data={source}: no images there (looked for '
                            f'{", ".join(IMAGE_EXTENSIONS)})')
  if max_frames > 0 and len(paths) > max_frames:
    paths = [paths[i] for i in np.linspace(0, len(paths) - 1, max_frames).round().astype(int)]
  frames = []
  for path in paths:
    try:
      rgb = format_lib.read_image(path)  # The one reader: as gen_data reads it.
    except format_lib.FormatError as e:
      raise TFLiteExportError(str(e)) from None
    frames.append(format_lib.resize_image(rgb, width, height))
  return np.stack(frames)


def convert(depth_fn: Callable[[tf.Tensor], dict], height: int, width: int, quantization: str,
            representative: Optional[np.ndarray] = None, track: Sequence = ()) -> bytes:
  """The .tflite bytes of depth_fn (uint8 [1, H, W, 3] -> {'depth', 'disparity'}).

  Args:
    depth_fn: traced once at batch 1, H x W.
    height: H.
    width: W.
    quantization: one of QUANTIZATIONS.
    representative: uint8 [N, H, W, 3] calibration frames ('int8' only).
    track: objects depth_fn's graph captures (loaded SavedModels), saved with it.
  """

  @tf.function(input_signature=[tf.TensorSpec([1, height, width, 3], tf.uint8, name=INPUT)],
               autograph=False)
  def depth(image):
    disparity = depth_fn(image)['disparity']
    if quantization == 'int8':
      # TensorFlow Lite has an int8 DIV (which fails on a zero point of the divisor, and would
      # quantise depth's 0.1..100 range to 256 levels) but no int8 POW: so this reciprocal
      # runs in float32, on the dequantised disparity.
      return {'depth': tf.pow(disparity, -1.0), 'disparity': disparity}
    return {'depth': 1.0 / disparity, 'disparity': disparity}

  module = tf.Module()
  module.members = list(track)
  concrete = depth.get_concrete_function()
  # Through a SavedModel with the one signature: the converter then names the .tflite's
  # signature, its input and its outputs as ours.
  with tempfile.TemporaryDirectory(prefix='tflite-') as staging:
    tf.saved_model.save(module, staging, signatures={SIGNATURE: concrete})
    converter = tf.lite.TFLiteConverter.from_saved_model(staging, signature_keys=[SIGNATURE])
    if quantization == 'float16':
      converter.optimizations = [tf.lite.Optimize.DEFAULT]
      converter.target_spec.supported_types = [tf.float16]
    elif quantization == 'dynamic_range':
      converter.optimizations = [tf.lite.Optimize.DEFAULT]
    elif quantization == 'int8':
      if representative is None or not len(representative):
        raise TFLiteExportError('int8 quantisation needs representative frames')
      frames = np.asarray(representative, np.uint8)

      def dataset():
        for frame in frames:
          yield {INPUT: frame[None]}

      converter.optimizations = [tf.lite.Optimize.DEFAULT]
      converter.representative_dataset = dataset
      # Every op that has an int8 kernel runs in int8; the input cast (uint8 -> float, then
      # quantised) and depth = 1 / disparity (after the dequantisation) stay float, so the
      # interface stays uint8 in, float32 out.
      converter.target_spec.supported_ops = [tf.lite.OpsSet.TFLITE_BUILTINS_INT8,
                                             tf.lite.OpsSet.TFLITE_BUILTINS]
    elif quantization != 'none':
      raise TFLiteExportError(f'quantization={quantization!r} is not one of '
                              f'{", ".join(QUANTIZATIONS)}')
    try:
      return converter.convert()
    except Exception as e:  # pylint: disable=broad-except
      first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
      raise TFLiteExportError(f'TensorFlow Lite conversion failed: {first}') from e


def write_tflite(content: bytes, tflite_path: str, settings: dict,
                 overwrite: bool = False) -> dict:
  """Writes the .tflite and its `<file>.json` atomically (temp file + os.replace each).

  Returns:
    The settings as written (with size_bytes, written, tensorflow added).
  """
  if os.path.exists(tflite_path) and not overwrite:
    raise TFLiteExportError(f'{tflite_path} exists; remove it or pass --overwrite')
  parent = os.path.dirname(os.path.abspath(tflite_path))
  os.makedirs(parent, exist_ok=True)
  settings = dict(settings, size_bytes=len(content),
                  written=datetime.datetime.now().isoformat(timespec='seconds'),
                  tensorflow=tf.__version__)
  for path, data in ((tflite_path, content),
                     (settings_path(tflite_path),
                      (json.dumps(settings, indent=2, sort_keys=True) + '\n').encode())):
    handle, staging = tempfile.mkstemp(prefix='.' + os.path.basename(path) + '-', dir=parent)
    try:
      with os.fdopen(handle, 'wb') as f:
        f.write(data)
      os.replace(staging, path)
    except BaseException:
      if os.path.exists(staging):
        os.remove(staging)
      raise
  return settings


def _calibration(quantization: str, representative_data: str, width: int, height: int,
                 max_frames: int, log: LogFn):
  if quantization != 'int8':
    return None, {}
  frames = representative_frames(representative_data, width, height, max_frames)
  log(f'calibrating int8 on {len(frames)} frames of {representative_data}')
  return frames, {'representative_data': os.path.abspath(representative_data),
                  'representative_frames': int(len(frames))}


def export_model(model, experiment: config_lib.ExperimentConfig,
                 export: config_lib.ExportConfig, tflite_path: str, quantization: str = 'none',
                 representative_data: str = '', overwrite: bool = False,
                 checkpoint: str = '', max_frames: int = DEFAULT_REPRESENTATIVE_FRAMES,
                 log: LogFn = print) -> dict:
  """A built model's depth network as a .tflite (see the module doc); returns the settings."""
  check_options(tflite_path, quantization, representative_data, export.precision, overwrite)
  export_lib.check_export_options(export)
  height, width = experiment.data.img_height, experiment.data.img_width
  frames, calibration = _calibration(quantization, representative_data, width, height,
                                     max_frames, log)
  content = convert(export_lib.depth_function(model, export), height, width, quantization,
                    frames)
  settings = dict(kind='model', checkpoint=os.path.abspath(checkpoint) if checkpoint else '',
                  quantization=quantization, img_height=height, img_width=width,
                  batch_norm=export.batch_norm, fold_batch_norm=export.fold_batch_norm,
                  config=json.loads(experiment.to_json()), **calibration)
  return write_tflite(content, tflite_path, settings, overwrite=overwrite)


def export_pipeline(members: Sequence, ensemble: config_lib.EnsembleConfig, tflite_path: str,
                    quantization: str = 'none', representative_data: str = '',
                    overwrite: bool = False,
                    max_frames: int = DEFAULT_REPRESENTATIVE_FRAMES,
                    log: LogFn = print) -> dict:
  """The ELWF (or pp) + filter pipeline of SavedModel members as ONE .tflite; the settings.

  Raises:
    TFLiteExportError: filter 'median' (refused: see the message), or the options above.
  """
  from vid2depth_indoor import ensemble as ensemble_lib  # pylint: disable=import-outside-toplevel
  check_pipeline_filter(ensemble)
  check_options(tflite_path, quantization, representative_data, None, overwrite)
  ensemble_lib.check_members(members, ensemble)
  height, width = members[0].height, members[0].width
  frames, calibration = _calibration(quantization, representative_data, width, height,
                                     max_frames, log)

  def depth_fn(image):
    disparity = ensemble_lib.combine_members(members, image, ensemble)
    return {'depth': 1.0 / disparity, 'disparity': disparity}

  track = [m.source.module for m in members if getattr(m.source, 'module', None) is not None]
  content = convert(depth_fn, height, width, quantization, frames, track=track)
  description = ensemble_lib.pipeline_description(members, ensemble)
  settings = dict(kind='pipeline', quantization=quantization, img_height=height,
                  img_width=width, members=[os.path.abspath(m.name) for m in members],
                  pipeline=description, **calibration)
  return write_tflite(content, tflite_path, settings, overwrite=overwrite)


def describe(tflite_path: str, num_threads: int = 1) -> List[str]:
  """Lines `signature depth: image uint8[1, H, W, 3] -> depth float32[...], ...`."""
  from vid2depth_indoor import tflite_runner  # pylint: disable=import-outside-toplevel
  table = tflite_runner.TFLiteDepthModel(tflite_path, num_threads=num_threads).describe()
  inputs = ', '.join(f'{k} {d}{list(s)}' for k, (d, s) in sorted(table['inputs'].items()))
  outputs = ', '.join(f'{k} {d}{list(s)}' for k, (d, s) in sorted(table['outputs'].items()))
  return [f'  signature {SIGNATURE}: {inputs} -> {outputs}']

