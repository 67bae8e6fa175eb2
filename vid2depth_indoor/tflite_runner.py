"""Runs a .tflite depth model (tflite_export.py's) with a TensorFlow Lite interpreter; no TensorFlow.

A .tflite written by `export.py --tflite_path` or `elwf_inference.py --tflite_path` has one
signature `depth`: input `image` uint8 [1, H, W, 3] (raw RGB pixels at the model size) ->
outputs `depth` and `disparity` float32 [1, H, W, 1], for every quantisation (int8 included:
its quantisation lives inside the graph). This module needs only numpy and an interpreter, the
first of these that imports:

- `ai_edge_litert.interpreter.Interpreter` (pip install ai-edge-litert: LiteRT, the successor
  of tflite-runtime, wheels for Linux aarch64/x86-64 and macOS);
- `tflite_runtime.interpreter.Interpreter` (pip install tflite-runtime, older ARM boards);
- `tensorflow.lite.Interpreter` (deprecated by TensorFlow in favour of LiteRT, still shipped).

So on an ARM device: copy the .tflite (and this file), install ai-edge-litert and numpy, and

    from vid2depth_indoor.tflite_runner import TFLiteDepthModel
    model = TFLiteDepthModel('depth.tflite', num_threads=4)
    depth = model.depth(image[None])['depth']   # image: uint8 [H, W, 3], resized already

XNNPACK is the interpreters' default CPU delegate for float models (none, float16, and the
float parts of the others); num_threads sets its thread pool (0: one per core).
"""

import os
import warnings
from typing import Dict

import numpy as np

SIGNATURE = 'depth'
INPUT = 'image'
OUTPUTS = ('depth', 'disparity')
QUANTIZATIONS = ('none', 'float16', 'dynamic_range', 'int8')
"""tflite_export.py's choices: float32, float16 weights, int8 weights (dynamic-range activations),
full integer (int8 weights and activations, calibrated on representative frames)."""


class TFLiteError(ValueError):
  """A .tflite that cannot be used, or an input it cannot take (the message says why)."""


def interpreter_class():
  """The first importable interpreter class: ai_edge_litert, tflite_runtime, tf.lite."""
  try:
    from ai_edge_litert.interpreter import Interpreter  # pylint: disable=import-outside-toplevel
    return Interpreter
  except ImportError:
    pass
  try:
    from tflite_runtime.interpreter import Interpreter  # pylint: disable=import-outside-toplevel
    return Interpreter
  except ImportError:
    pass
  try:
    import tensorflow as tf  # pylint: disable=import-outside-toplevel
  except ImportError:
    raise TFLiteError('no TensorFlow Lite interpreter: pip install ai-edge-litert (or '
                      'tflite-runtime, or tensorflow)') from None
  return tf.lite.Interpreter


def default_threads() -> int:
  return max(1, os.cpu_count() or 1)


def uint8_batch_problem(array: np.ndarray, height: int, width: int, channels: int,
                        what: str = 'image') -> str:
  """Why `array` is not a uint8 [B, height, width, channels] batch, with the fix; '' if it is.

  The one check of an image batch before it reaches a model, shared with export_lib (this
  module stays numpy-only so that it can be copied to a device on its own).
  """
  expected = f'uint8 [B, {height}, {width}, {channels}]'
  if array.dtype != np.uint8:
    return (f'{what} must be {expected}, got dtype {array.dtype}: pass the uint8 pixels '
            '(0..255), not floats')
  if array.ndim != 4:
    return (f'{what} must be {expected}, got shape {array.shape}: '
            + ('add the batch axis (image[None])' if array.ndim == 3 else
               'a batch of frames is 4-D'))
  if tuple(array.shape[1:]) != (height, width, channels):
    return (f'{what} must be {expected}, got shape {array.shape}: resize frames with '
            'vid2depth_indoor.data.format.resize_image to the model size')
  return ''


def check_frames(image, height: int, width: int) -> np.ndarray:
  """Python-side check of a batch (one-line errors, before the interpreter sees it).

  Args:
    image: uint8 [B, H, W, 3] (a single [H, W, 3] frame is refused: add the batch axis).
    height: expected H.
    width: expected W.

  Returns:
    The batch as a numpy uint8 array.

  Raises:
    TFLiteError: wrong dtype, rank or size.
  """
  array = np.asarray(image)
  problem = uint8_batch_problem(array, height, width, 3)
  if problem:
    raise TFLiteError(problem)
  return array


class TFLiteDepthModel:
  """A loaded .tflite depth model (or ELWF pipeline) with checked calls.

  Attributes:
    path: the .tflite file.
    height, width: the model size (from the signature's input shape).
    num_threads: the interpreter's threads.
  """

  def __init__(self, path: str, num_threads: int = 0):
    if not os.path.isfile(path):
      raise TFLiteError(f'{path}: no such file (expected a .tflite written by export.py or '
                        'elwf_inference.py --tflite_path)')
    self.path = path
    self.num_threads = int(num_threads) or default_threads()
    interpreter = interpreter_class()
    with warnings.catch_warnings():
      warnings.simplefilter('ignore')  # tf.lite.Interpreter's deprecation notice.
      try:
        self.interpreter = interpreter(model_path=path, num_threads=self.num_threads)
      except (ValueError, RuntimeError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise TFLiteError(f'{path}: not a TensorFlow Lite model ({first})') from None
    signatures = self.interpreter.get_signature_list()
    if SIGNATURE not in signatures:
      raise TFLiteError(f'{path}: no {SIGNATURE!r} signature (has {sorted(signatures)}); was it '
                        'written by export.py --tflite_path?')
    self.runner = self.interpreter.get_signature_runner(SIGNATURE)
    inputs = self.runner.get_input_details()
    outputs = self.runner.get_output_details()
    if set(inputs) != {INPUT} or not set(OUTPUTS) <= set(outputs):
      raise TFLiteError(f'{path}: the {SIGNATURE!r} signature takes {sorted(inputs)} and gives '
                        f'{sorted(outputs)}; expected {INPUT!r} -> {", ".join(OUTPUTS)}')
    spec = inputs[INPUT]
    shape = tuple(int(d) for d in spec['shape'])
    if spec['dtype'] != np.uint8 or len(shape) != 4 or shape[0] != 1 or shape[3] != 3:
      raise TFLiteError(f'{path}: input {INPUT!r} is {np.dtype(spec["dtype"]).name} {list(shape)}'
                        ', expected uint8 [1, H, W, 3]')
    self.height, self.width = shape[1], shape[2]

  def describe(self) -> Dict[str, Dict[str, tuple]]:
    """{'inputs'|'outputs': {name: (dtype name, shape)}} of the `depth` signature."""
    def table(details):
      return {k: (np.dtype(v['dtype']).name, tuple(int(d) for d in v['shape']))
              for k, v in details.items()}
    return {'inputs': table(self.runner.get_input_details()),
            'outputs': table(self.runner.get_output_details())}

  def depth(self, image) -> Dict[str, np.ndarray]:
    """{'depth', 'disparity'}: float32 [B, H, W, 1] of uint8 image [B, H, W, 3] (checked).

    The .tflite takes one frame per call: a batch runs frame by frame.
    """
    image = check_frames(image, self.height, self.width)
    results = [self.runner(image=image[i:i + 1]) for i in range(image.shape[0])]
    return {k: np.concatenate([np.asarray(r[k], np.float32) for r in results], axis=0)
            for k in OUTPUTS}

  __call__ = depth
