"""gen_data: a TUM RGB-D sequence or an indoor video -> vid2depth training snippets + test list.

Runs as `python gen_data/gen_data.py ...`, `python -m gen_data.gen_data ...` or
`vid2depth-gen-data ...`. Flags keep vid2depth's names; defaults come from
vid2depth_indoor.config.GenDataConfig. Examples:

  python gen_data/gen_data.py --dataset_name=tum \\
      --dataset_dir=rgbd_dataset_freiburg3_long_office_household --data_dir=data/fr3 \\
      --seq_length=3 --sample_every=5 --img_width=320 --img_height=192
  python gen_data/gen_data.py --dataset_name=video --dataset_dir=xtion.mp4 \\
      --intrinsics=570.3,570.3,319.5,239.5 --depth_dir=xtion_depth --depth_scale=1000 \\
      --data_dir=data/xtion

--undistort: off by default, so freiburg1/2 frames are used as recorded (as vid2depth uses its
sources); on, they are undistorted with TUM's coefficients before resizing (the strips only:
test.txt still lists the recorded frames, to which the depth is registered).

--dataset_dir=A,B,C: several sequences, each cut into snippets on its own (its own folder under
--data_dir), one train.txt, and a test.txt block per sequence. --snippet_stride=N (or a list,
e.g. 1,2): snippet frames N training frames apart. --rectify=groundtruth|estimated: weak
rectification (Bian et al. 2020), each non-middle frame rotated to the middle frame's
orientation (gen_data/rectify.py).

--data_dir records the settings that made it (gen_data.json): rerunning with the same settings
rewrites it; a --data_dir made with other settings (size, sample_every, source, ...) is refused
with one line naming them, unless --overwrite, which first deletes gen_data's own files there
(those gen_data.files lists: train/val/test lists, strips, video test frames; and the records),
and only from a folder that holds nothing else: any other file is named and refused, never
deleted. --data_dir is never one of the --dataset_dir or --depth_dir inputs, nor holds one.

Imports no TensorFlow: it forks worker processes.
"""

import os
import sys

if __package__ in (None, ''):
  # Run as a script: sys.path[0] is gen_data/ itself, where this file's name would shadow the
  # gen_data package. Put the repository root there instead.
  _HERE = os.path.dirname(os.path.abspath(__file__))
  if sys.path and os.path.abspath(sys.path[0] or '.') == _HERE:
    sys.path[0] = os.path.dirname(_HERE)
  elif os.path.dirname(_HERE) not in sys.path:
    sys.path.insert(0, os.path.dirname(_HERE))

import dataclasses  # pylint: disable=g-import-not-at-top

from absl import app
from absl import flags

from gen_data import pipeline
from gen_data.common import GenDataError, Reporter
from vid2depth_indoor import config as config_lib
from vid2depth_indoor import output_dirs
from vid2depth_indoor.data import format as data_format

_C = config_lib.GenDataConfig


def _default(name):
  return config_lib.field_default(_C, name)


def _doc(name):
  return config_lib.field_doc(_C, name)


flags.DEFINE_enum('dataset_name', _default('dataset_name'), list(config_lib.DATASET_NAMES),
                  _doc('dataset_name'))
flags.DEFINE_string('dataset_dir', None, _doc('dataset_dir'))
flags.DEFINE_string('data_dir', None, _doc('data_dir'))
flags.DEFINE_integer('seq_length', _default('seq_length'), _doc('seq_length'), lower_bound=2)
flags.DEFINE_integer('img_height', _default('img_height'), _doc('img_height'), lower_bound=1)
flags.DEFINE_integer('img_width', _default('img_width'), _doc('img_width'), lower_bound=1)
flags.DEFINE_integer('num_threads', _default('num_threads'), _doc('num_threads'), lower_bound=0)
flags.DEFINE_integer('sample_every', _default('sample_every'), _doc('sample_every'),
                     lower_bound=1)
flags.DEFINE_enum('test_split', _default('test_split'), list(config_lib.TEST_SPLITS),
                  _doc('test_split'))
flags.DEFINE_float('test_fraction', _default('test_fraction'), _doc('test_fraction'))
flags.DEFINE_float('max_difference', _default('max_difference'), _doc('max_difference'))
flags.DEFINE_float('val_fraction', _default('val_fraction'), _doc('val_fraction'))
flags.DEFINE_enum('camera', _default('camera'), list(config_lib.CAMERAS), _doc('camera'))
flags.DEFINE_string('intrinsics', _default('intrinsics'), _doc('intrinsics'))
flags.DEFINE_bool('undistort', _default('undistort'), _doc('undistort'))
flags.DEFINE_float('depth_scale', _default('depth_scale'), _doc('depth_scale'))
flags.DEFINE_float('static_min_translation', _default('static_min_translation'),
                   _doc('static_min_translation'))
flags.DEFINE_string('depth_dir', _default('depth_dir'), _doc('depth_dir'))
flags.DEFINE_float('video_fps', _default('video_fps'), _doc('video_fps'))
flags.DEFINE_string('snippet_stride', _default('snippet_stride'), _doc('snippet_stride'))
flags.DEFINE_enum('rectify', _default('rectify'), list(_C.RECTIFY_MODES), _doc('rectify'))
flags.DEFINE_integer('jpeg_quality', _default('jpeg_quality'), _doc('jpeg_quality'))
flags.DEFINE_bool('overwrite', _default('overwrite'), _doc('overwrite'))
flags.mark_flags_as_required(['dataset_dir', 'data_dir'])

FLAGS = flags.FLAGS


def config_from_flags() -> config_lib.GenDataConfig:
  """The flags as a GenDataConfig (validated)."""
  names = [f.name for f in dataclasses.fields(_C)]
  return _C(**{name: getattr(FLAGS, name) for name in names if name in FLAGS})


def main(argv):
  if len(argv) > 1:  # One line, not absl's UsageError (which prints every flag's help first).
    print(f'gen_data: error: unexpected arguments {argv[1:]}; flags look like --name=value',
          file=sys.stderr, flush=True)
    sys.exit(1)
  try:
    config = config_from_flags()
    pipeline.generate(config, Reporter())
  except (GenDataError, config_lib.ConfigError, data_format.FormatError) as e:
    print(f'gen_data: error: {e}', file=sys.stderr, flush=True)
    sys.exit(1)
  except OSError as e:  # e.g. the disk filled up while writing the strips: one line, the file
    print(f'gen_data: error: {e.filename or FLAGS.data_dir}: '
          f'{output_dirs.describe_os_error(e)}', file=sys.stderr, flush=True)
    sys.exit(1)
  except KeyboardInterrupt:
    print('gen_data: interrupted', file=sys.stderr, flush=True)
    sys.exit(130)


def run():
  """Console-script entry point (vid2depth-gen-data)."""
  app.run(main)


if __name__ == '__main__':
  run()
