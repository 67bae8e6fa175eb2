"""Exports a checkpoint directory as a SavedModel (signatures `depth`, `egomotion`).

  python vid2depth_indoor/export.py --checkpoint_dir=<train.py's --checkpoint_dir> \
      --export_dir=<new folder> [--batch_norm=inference|batch_stats] \
      [--precision=float32|bfloat16]

The SavedModel (export_lib.py; INTERFACES.md "SavedModels"): `depth` (also `serving_default`)
takes `image` uint8 [B, H, W, 3] and returns `depth` and `disparity` float32 [B, H, W, 1];
`egomotion` takes `image_stack` uint8 [B, H, W, 3S] and returns `egomotion` float32
[B, S-1, 6]; the training config is the asset assets/config.json. Stock TensorFlow ops only.

Batch norm runs in inference mode (moving statistics, folded into the conv weights) unless
--batch_norm=batch_stats (the statistics of each batch, as vid2depth's own inference did).
An export option not given on the command line comes from the checkpoint's config.json (a
trained run says inference; an imported vid2depth checkpoint records batch_stats); the program
prints what it used. --precision=bfloat16 runs the convolutions in bfloat16 (about twice as fast
on CPUs with AMX; scripts/bench_inference.py measures speed and the depth difference).

TensorFlow Lite (tflite_export.py), with or without --export_dir:

  python vid2depth_indoor/export.py --checkpoint_dir=C --tflite_path=depth.tflite \
      [--tflite_quantization=none|float16|dynamic_range|int8] \
      [--representative_data=<image folder | gen_data test.txt>] [--overwrite]

writes the `depth` signature alone as a .tflite (input `image` uint8 [1, H, W, 3]; outputs
`depth`, `disparity` float32 [1, H, W, 1], for every quantisation) and `<file>.json` beside it
with the settings that made it. int8 is calibrated on up to --representative_frames frames of
--representative_data. --precision=bfloat16 with --tflite_path is refused (no bfloat16 in
TensorFlow Lite); --overwrite also covers the .tflite.
"""

import os
import sys

if __package__ in (None, ''):
  # `python vid2depth_indoor/export.py`: make the repository root importable, not this folder.
  sys.path[0] = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

from absl import app
from absl import flags
from absl import logging

from vid2depth_indoor import app_flags
from vid2depth_indoor import config as config_lib
from vid2depth_indoor import cpu_path
from vid2depth_indoor import output_dirs
from vid2depth_indoor import startup
from vid2depth_indoor import tflite_options

FLAGS = flags.FLAGS

_EXPORT_FIELDS = ('batch_norm', 'fold_batch_norm', 'jit_compile')
flags.DEFINE_string('checkpoint_dir', None, 'Checkpoint directory written by train.py (or by '
                    'import_vid2depth.py); its latest checkpoint is exported.')
flags.DEFINE_string('export_dir', None, 'Folder for the SavedModel (must be absent or empty).')
flags.DEFINE_bool('overwrite', False, 'Replace an existing SavedModel at --export_dir (refused '
                  'while the folder holds anything beside the SavedModel) and an existing '
                  '--tflite_path.')
flags.DEFINE_string('tflite_path', None, 'Also (or, without --export_dir, only) write the depth '
                    'signature as a TensorFlow Lite file here (e.g. depth.tflite), with its '
                    'settings in <file>.json.')
flags.DEFINE_enum('tflite_quantization', 'none', ['none', 'float16', 'dynamic_range', 'int8'],
                  'Quantisation of --tflite_path: none (float32), float16 (weights), '
                  'dynamic_range (int8 weights), int8 (full integer, needs '
                  '--representative_data).')
flags.DEFINE_string('representative_data', '', 'int8 calibration frames: a folder of images or a '
                    'gen_data test.txt (resized with format.resize_image).')
flags.DEFINE_integer('representative_frames', 100, 'At most this many calibration frames, '
                     'evenly spread over --representative_data.')
app_flags.define_flags(config_lib.ExportConfig, _EXPORT_FIELDS)
# ExportConfig.precision has its own choices (ModelConfig's precision flag is mixed_bfloat16).
flags.DEFINE_enum('precision', config_lib.field_default(config_lib.ExportConfig, 'precision'),
                  config_lib.EXPORT_PRECISIONS,
                  config_lib.field_doc(config_lib.ExportConfig, 'precision'))
flags.mark_flags_as_required(['checkpoint_dir'])


def explicit_export_options() -> dict:
  """The export options given on the command line; the others come from the checkpoint."""
  return {name: FLAGS[name].value for name in _EXPORT_FIELDS + ('precision',)
          if FLAGS[name].present}


def early_config(checkpoint_dir: str):
  """config.json of `checkpoint_dir`, or None where it is missing beside a checkpoint (the
  config stored in the checkpoint is used then: export_lib.load_checkpoint checks config.json
  against it either way); fail()s on an unreadable config.json or a folder with neither."""
  if not os.path.lexists(os.path.join(checkpoint_dir, config_lib.CONFIG_FILENAME)) and (
      os.path.isfile(os.path.join(checkpoint_dir, 'checkpoint'))):
    return None
  try:
    return config_lib.load_config(checkpoint_dir)
  except config_lib.ConfigError as e:
    app_flags.fail(str(e))


def main(argv):
  logging.set_verbosity(logging.WARNING)  # TensorFlow's INFO lines would bury the summary.
  app_flags.reject_extra_arguments(argv)
  if not FLAGS.export_dir and not FLAGS.tflite_path:
    app_flags.fail('nothing to do: give --export_dir (a SavedModel) and/or --tflite_path '
                   '(a TensorFlow Lite file)')
  if os.path.isfile(FLAGS.checkpoint_dir):
    app_flags.fail(f'--checkpoint_dir={FLAGS.checkpoint_dir} is a file; pass the folder that '
                   'train.py (or import_vid2depth.py) wrote')
  if not os.path.isdir(FLAGS.checkpoint_dir):
    app_flags.fail(f'--checkpoint_dir={FLAGS.checkpoint_dir}: no such directory')
  if FLAGS.representative_frames < 1:
    app_flags.fail(f'--representative_frames={FLAGS.representative_frames} must be at least 1')
  try:  # No output is an input, holds one, or is the other output.
    output_dirs.check_distinct(
        [('--export_dir', FLAGS.export_dir or ''), ('--tflite_path', FLAGS.tflite_path or '')],
        [('--checkpoint_dir', FLAGS.checkpoint_dir),
         ('--representative_data', FLAGS.representative_data)])
  except output_dirs.OutputDirError as e:
    app_flags.fail(str(e))
  experiment = early_config(FLAGS.checkpoint_dir)  # Before TensorFlow: fails fast.
  if FLAGS.export_dir:
    try:  # Before TensorFlow, as the other refusals.
      output_dirs.check_saved_model_dir(FLAGS.export_dir, FLAGS.overwrite)
    except output_dirs.OutputDirError as e:
      app_flags.fail(str(e))
  if FLAGS.tflite_path:
    precision = FLAGS.precision if FLAGS['precision'].present else (
        experiment or config_lib.ExperimentConfig()).export.precision
    tflite_checks = dict(tflite_path=FLAGS.tflite_path, quantization=FLAGS.tflite_quantization,
                         representative_data=FLAGS.representative_data, precision=precision,
                         overwrite=FLAGS.overwrite)
    # Refusals (bfloat16, int8 without calibration data, an existing file) before the
    # checkpoint is loaded, and before TensorFlow.
    try:
      tflite_options.check_options(**tflite_checks)
    except tflite_options.TFLiteExportError as e:
      app_flags.fail(str(e))
  elif FLAGS['tflite_quantization'].present or FLAGS.representative_data:
    app_flags.fail('--tflite_quantization and --representative_data need --tflite_path')
  cpu_path.choose('export', experiment and experiment.data.img_height * experiment.data.img_width)
  startup.import_tensorflow()  # Without Keras' optional scipy and matplotlib.
  # TensorFlow is imported only once the flags are known to be good: --help stays fast.
  from vid2depth_indoor import export_lib  # pylint: disable=import-outside-toplevel
  from vid2depth_indoor import tflite_export  # pylint: disable=import-outside-toplevel
  try:
    had_config = experiment is not None
    model, experiment, export, path = export_lib.load_checkpoint(
        FLAGS.checkpoint_dir, log=print, **explicit_export_options())
    if FLAGS.tflite_path and not had_config:  # The precision of the checkpoint's own config.
      tflite_options.check_options(**dict(tflite_checks, precision=export.precision))
    print(f'exporting {path} ({experiment.data.img_width}x{experiment.data.img_height}, '
          f'seq_length {experiment.data.seq_length}) with batch_norm={export.batch_norm}, '
          f'precision={export.precision}, fold_batch_norm={export.fold_batch_norm}, '
          f'jit_compile={export.jit_compile}')
    if FLAGS.export_dir:
      export_dir = export_lib.export_saved_model(model, experiment, FLAGS.export_dir,
                                                 export=export, overwrite=FLAGS.overwrite)
      signatures = export_lib.describe_signatures(export_dir)
      for name in sorted(signatures):
        inputs = ', '.join(f'{k} {d}{list(s)}'
                           for k, (d, s) in signatures[name]['inputs'].items())
        outputs = ', '.join(f'{k} {d}{list(s)}'
                            for k, (d, s) in signatures[name]['outputs'].items())
        print(f'  signature {name}: {inputs} -> {outputs}')
      print(f'wrote SavedModel {export_dir}')
    if FLAGS.tflite_path:
      settings = tflite_export.export_model(
          model, experiment, export, FLAGS.tflite_path, FLAGS.tflite_quantization,
          FLAGS.representative_data, overwrite=FLAGS.overwrite, checkpoint=path,
          max_frames=FLAGS.representative_frames)
      for line in tflite_export.describe(FLAGS.tflite_path):
        print(line)
      print(f'wrote TensorFlow Lite model {FLAGS.tflite_path} ({FLAGS.tflite_quantization}, '
            f'{settings["size_bytes"] / 2**20:.1f} MiB; settings in '
            f'{tflite_export.settings_path(FLAGS.tflite_path)})')
  except (export_lib.ExportError, config_lib.ConfigError, tflite_export.TFLiteExportError) as e:
    app_flags.fail(str(e))


def run():
  app.run(main, argv=app_flags.expand_flagfiles(sys.argv))


if __name__ == '__main__':
  run()
