"""Imports an original vid2depth TF1 checkpoint into vid2depth_indoor's format.

  python vid2depth_indoor/import_vid2depth.py --checkpoint=<dir>/model-199160 \
      --output_dir=<new checkpoint dir> [--img_height=128 --img_width=416] \
      [--networks=both|depth|egomotion] [--batch_norm=batch_stats|inference] [--savedmodel]

Writes our checkpoint, config.json and import_report.json into --output_dir (and a SavedModel
into <output_dir>/savedmodel with --savedmodel). The weights do not depend on the image size:
any --img_height/--img_width divisible by 16 works (vid2depth's KITTI size 128x416 by default).
seq_length is read from the checkpoint's ego-motion head.

Batch norm: the original ran batch norm with the statistics of the current batch at test time,
so --batch_norm=batch_stats is the default for imported models; --batch_norm=inference uses the
checkpoint's moving averages instead. The chosen mode is printed and stored in config.json.
Defaults come from vid2depth_indoor/config.py (ImportConfig).
"""

import os
import sys

if __package__ in (None, ''):
  # `python vid2depth_indoor/import_vid2depth.py`: make the repository root importable.
  sys.path[0] = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

from absl import app
from absl import flags

from vid2depth_indoor import app_flags
from vid2depth_indoor import config as config_lib
from vid2depth_indoor import output_dirs
from vid2depth_indoor import startup

FLAGS = flags.FLAGS

_IMPORT_FIELDS = ('checkpoint', 'output_dir', 'img_height', 'img_width', 'seq_length',
                  'batch_norm', 'savedmodel')
app_flags.define_flags(config_lib.ImportConfig, _IMPORT_FIELDS)
flags.DEFINE_enum('networks', config_lib.ImportConfig.networks, config_lib.IMPORT_NETWORKS,
                  config_lib.field_doc(config_lib.ImportConfig, 'networks'))
app_flags.define_flags(config_lib.ModelConfig, ('legacy_mode',))


def options_from_flags() -> config_lib.ImportConfig:
  """The one place where this program's flags become a config."""
  return app_flags.section_from_flags(config_lib.ImportConfig, _IMPORT_FIELDS,
                                      networks=FLAGS.networks)


def main(argv):
  app_flags.reject_extra_arguments(argv)
  try:
    options = options_from_flags()
  except config_lib.ConfigError as e:
    app_flags.fail(str(e))
  # Checked here rather than with mark_flags_as_required, which warns about the '' defaults.
  for name, example in (('checkpoint', '.../model-199160'), ('output_dir', '/path/to/new_dir')):
    if not getattr(options, name):
      app_flags.fail(f'--{name} is required (e.g. --{name}={example})')
  try:  # The new checkpoint never goes over or beside the original's files.
    output_dirs.check_distinct([('--output_dir', options.output_dir)],
                               [('--checkpoint', options.checkpoint)])
  except output_dirs.OutputDirError as e:
    app_flags.fail(str(e))
  # TensorFlow is imported only once the flags are known to be good: --help stays fast.
  startup.import_tensorflow()  # Without Keras' optional scipy and matplotlib.
  from vid2depth_indoor import checkpoint_import  # pylint: disable=import-outside-toplevel
  try:
    result = checkpoint_import.import_checkpoint(
        options.checkpoint, options.output_dir, options.img_height, options.img_width,
        seq_length=options.seq_length, export_savedmodel=options.savedmodel,
        batch_norm=options.batch_norm, networks=options.networks,
        legacy_mode=FLAGS.legacy_mode)
  except (checkpoint_import.CheckpointImportError, config_lib.ConfigError) as e:
    app_flags.fail(str(e))
  print(f'done: {result.checkpoint_path} (batch_norm={result.batch_norm}'
        + (f', SavedModel {result.savedmodel_dir}' if result.savedmodel_dir else '') + ')')


def run():
  app.run(main, argv=app_flags.expand_flagfiles(sys.argv))


if __name__ == '__main__':
  run()
