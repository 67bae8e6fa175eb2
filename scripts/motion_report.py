#!/usr/bin/env python
"""How much of the camera's motion gen_data's strips, its estimates and a pose network carry.

  .venv/bin/python scripts/motion_report.py --data_dir=<gen_data output of a sequence with
      groundtruth.txt> [--model_dir=<exported SavedModel>] [--max_strips=0]

Per sequence of the data_dir's train.txt, against the ground-truth motion in the strips' own
(rectified) frames: the resultant length of the true translation directions (1: the camera
always moves one way; 0: back and forth, where a pose network that learns only the mean motion
predicts none), the agreement of gen_data's essential-matrix directions (`_trans.txt`,
--rectify=estimated) and of the model's egomotion. Theory: vid2depth_indoor/evaluation/motion.py;
figures: docs/results.md, "Why TUM does not learn: the pose network".
"""

import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
  sys.path.insert(0, ROOT)
os.environ.setdefault('TF_CPP_MIN_LOG_LEVEL', '2')

from absl import app  # pylint: disable=wrong-import-position
from absl import flags  # pylint: disable=wrong-import-position

from vid2depth_indoor import app_flags  # pylint: disable=wrong-import-position

FLAGS = flags.FLAGS
flags.DEFINE_string('data_dir', '', 'gen_data output whose sequences have groundtruth.txt.')
flags.DEFINE_string('model_dir', '', 'Optional exported SavedModel to score (export.py).')
flags.DEFINE_string('plot', '', 'Optional PNG: the true (and predicted) translation direction '
                    'of each stride-1 strip along the sequence (needs matplotlib).')
flags.DEFINE_integer('max_strips', 0, 'At most this many strips per sequence, evenly spread '
                     '(0: every one).', lower_bound=0)


def main(argv):
  app_flags.reject_extra_arguments(argv)
  if not FLAGS.data_dir:
    app_flags.fail('--data_dir is required (gen_data output of a sequence with ground truth)')
  from vid2depth_indoor.data import format as data_format  # pylint: disable=import-outside-toplevel
  from vid2depth_indoor.evaluation import motion  # pylint: disable=import-outside-toplevel
  try:
    reports = motion.motion_report(FLAGS.data_dir, FLAGS.model_dir, FLAGS.max_strips,
                                   log=lambda line: print(f'motion_report: {line}', flush=True))
  except (motion.MotionReportError, data_format.FormatError) as e:
    app_flags.fail(str(e))
  print('\n'.join(motion.summary_lines(reports)))
  if FLAGS.plot:
    from vid2depth_indoor.evaluation import figures  # pylint: disable=import-outside-toplevel
    if not figures.have_matplotlib():
      app_flags.fail(f'--plot: {figures.NO_MATPLOTLIB}')
    motion.direction_plot(FLAGS.plot, reports)
    print(f'motion_report: wrote {FLAGS.plot}')


if __name__ == '__main__':
  app.run(main, argv=app_flags.expand_flagfiles(sys.argv))
