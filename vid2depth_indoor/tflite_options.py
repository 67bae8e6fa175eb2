"""The TensorFlow Lite export's refusals, without TensorFlow.

export.py and elwf_inference.py check their --tflite_path options here before TensorFlow loads:
a refused option costs a fraction of a second instead of TensorFlow's start-up, and TensorFlow
is then imported only by startup.import_tensorflow(), after the start-up line's oneDNN choice
(an import made earlier would fix TensorFlow's settings before that choice). tflite_export.py
re-exports these names.
"""

import os
from typing import Optional

from vid2depth_indoor import config as config_lib
from vid2depth_indoor import output_dirs
from vid2depth_indoor.tflite_runner import QUANTIZATIONS


class TFLiteExportError(ValueError):
  """A .tflite that cannot be written with these options (the message says why)."""


def settings_path(tflite_path: str) -> str:
  """`<file>.json`: the settings that made a .tflite."""
  return tflite_path + '.json'


def check_options(tflite_path: str, quantization: str, representative_data: str = '',
                  precision: Optional[str] = None, overwrite: bool = False) -> None:
  """The refusals, before any work (each a one-line TFLiteExportError)."""
  if not tflite_path:
    raise TFLiteExportError('no --tflite_path given')
  if quantization not in QUANTIZATIONS:
    raise TFLiteExportError(f'--tflite_quantization={quantization} is not one of '
                            f'{", ".join(QUANTIZATIONS)}')
  if precision == 'bfloat16':
    raise TFLiteExportError('--precision=bfloat16 cannot go into a .tflite (TensorFlow Lite has '
                            'no bfloat16 kernels): use --tflite_quantization=float16 for a '
                            'smaller, faster float model')
  if quantization == 'int8' and not representative_data:
    raise TFLiteExportError('--tflite_quantization=int8 needs --representative_data (a folder of '
                            'images or a gen_data test.txt) to calibrate the activations')
  if representative_data and quantization != 'int8':  # It would be ignored without a word.
    raise TFLiteExportError(f'--representative_data={representative_data} calibrates '
                            'activations for --tflite_quantization=int8 only; '
                            f'--tflite_quantization={quantization} uses no data: drop '
                            '--representative_data, or pass --tflite_quantization=int8')
  if representative_data and not os.path.exists(representative_data):
    raise TFLiteExportError(f'--representative_data={representative_data}: no such file or '
                            'folder')
  if os.path.isdir(tflite_path):
    raise TFLiteExportError(f'--tflite_path={tflite_path} is a directory; give a file name '
                            '(e.g. depth.tflite)')
  try:
    output_dirs.check_output_file(tflite_path, '--tflite_path')  # e.g. under a file
  except output_dirs.OutputDirError as e:
    raise TFLiteExportError(str(e)) from None
  if os.path.exists(tflite_path) and not overwrite:
    raise TFLiteExportError(f'{tflite_path} exists; remove it or pass --overwrite')


def check_pipeline_filter(ensemble: config_lib.EnsembleConfig) -> None:
  """Refuses filter 'median' (one line: why, and what to use instead)."""
  if ensemble.filter == 'median':
    raise TFLiteExportError(
        '--filter=median cannot go into a .tflite: the median is the project\'s native op '
        'MedianFilter2D, which TensorFlow Lite lacks (and a stock-op median would sort '
        f'{ensemble.filter_size ** 2} values per pixel); use --filter=max or --filter=none, and '
        'median-filter the disparity output on the host (scipy.ndimage.median_filter, '
        'mode=\'reflect\') where you need it')
