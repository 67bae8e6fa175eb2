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

FLAGS = flags.FLAGS

_EXPORT_FIELDS = ('batch_norm', 'fold_batch_norm', 'jit_compile')
flags.DEFINE_string('checkpoint_dir', None, 'Checkpoint directory written by train.py (or by '
                    'import_vid2depth.py); its latest checkpoint is exported.')
flags.DEFINE_string('export_dir', None, 'Folder for the SavedModel (must be absent or empty).')
flags.DEFINE_bool('overwrite', False, 'Replace an existing SavedModel at --export_dir.')
app_flags.define_flags(config_lib.ExportConfig, _EXPORT_FIELDS)
# ExportConfig.precision has its own choices (ModelConfig's precision flag is mixed_bfloat16).
flags.DEFINE_enum('precision', config_lib.field_default(config_lib.ExportConfig, 'precision'),
                  config_lib.EXPORT_PRECISIONS,
                  config_lib.field_doc(config_lib.ExportConfig, 'precision'))
flags.mark_flags_as_required(['checkpoint_dir', 'export_dir'])


def explicit_export_options() -> dict:
  """The export options given on the command line; the others come from the checkpoint."""
  return {name: FLAGS[name].value for name in _EXPORT_FIELDS + ('precision',)
          if FLAGS[name].present}


def main(argv):
  logging.set_verbosity(logging.WARNING)  # TensorFlow's INFO lines would bury the summary.
  app_flags.reject_extra_arguments(argv)
  if not os.path.isdir(FLAGS.checkpoint_dir):
    app_flags.fail(f'--checkpoint_dir={FLAGS.checkpoint_dir}: no such directory')
  try:
    config_lib.load_config(FLAGS.checkpoint_dir)  # Before TensorFlow: a wrong folder fails fast.
  except config_lib.ConfigError as e:
    app_flags.fail(str(e))
  # TensorFlow is imported only once the flags are known to be good: --help stays fast.
  from vid2depth_indoor import export_lib  # pylint: disable=import-outside-toplevel
  try:
    export_dir = export_lib.export_checkpoint(FLAGS.checkpoint_dir, FLAGS.export_dir,
                                              overwrite=FLAGS.overwrite,
                                              **explicit_export_options())
    signatures = export_lib.describe_signatures(export_dir)
  except (export_lib.ExportError, config_lib.ConfigError) as e:
    app_flags.fail(str(e))
  for name in sorted(signatures):
    inputs = ', '.join(f'{k} {d}{list(s)}' for k, (d, s) in signatures[name]['inputs'].items())
    outputs = ', '.join(f'{k} {d}{list(s)}' for k, (d, s) in signatures[name]['outputs'].items())
    print(f'  signature {name}: {inputs} -> {outputs}')
  print(f'wrote SavedModel {export_dir}')


def run():
  app.run(main, argv=app_flags.expand_flagfiles(sys.argv))


if __name__ == '__main__':
  run()
