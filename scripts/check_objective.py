#!/usr/bin/env python
"""Does the training loss prefer the true depth to a constant one on this RGB-D sequence?

  .venv/bin/python scripts/check_objective.py --dataset_dir=<TUM-layout sequence> \
      [--intrinsics=fx,fy,cx,cy | --camera=freiburg3] [--img_width=160 --img_height=96] \
      [--sample_every=5] [--loss_mode=paper] [--smooth_weight=0.15] \
      [--smooth_normalization=none] [--max_snippets=0]

No training: on the sequence's training snippets (frames --sample_every apart, as gen_data makes
them) it evaluates the loss the model trains with (losses/total.py, the 3D loss left out) with
the ground-truth ego-motion, once with disparities from the ground-truth depth and once with a
constant disparity, and prints the photometric gain of the true depth, the smoothness it costs
per unit of mean disparity, the break-even mean disparity below which the true depth lowers the
objective, and the mean disparity a freshly initialised depth net starts at. If the start is
above the break-even, a constant depth is the better solution at the net's starting scale: the
collapse short runs show (README, "Learning"). Theory and caveats:
vid2depth_indoor/evaluation/objective.py.
"""

import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
  sys.path.insert(0, ROOT)
os.environ.setdefault('TF_CPP_MIN_LOG_LEVEL', '2')

import io  # pylint: disable=wrong-import-position

from absl import app  # pylint: disable=wrong-import-position
from absl import flags  # pylint: disable=wrong-import-position
from absl import logging  # pylint: disable=wrong-import-position

from vid2depth_indoor import app_flags  # pylint: disable=wrong-import-position
from vid2depth_indoor import config as config_lib  # pylint: disable=wrong-import-position

FLAGS = flags.FLAGS
_LOSS_FLAGS = ('loss_mode', 'reconstr_weight', 'ssim_weight', 'smooth_weight', 'ssim_mask_pool',
               'mask_edge_rule', 'inverse_motion', 'smooth_normalization')

flags.DEFINE_string('dataset_dir', '', 'TUM-layout RGB-D sequence (rgb.txt, depth.txt, '
                    'groundtruth.txt).')
app_flags.define_flags(config_lib.GenDataConfig, ('camera', 'intrinsics', 'sample_every',
                                                  'depth_scale', 'max_difference'))
app_flags.define_flags(config_lib.DataConfig, ('img_height', 'img_width', 'seq_length'))
app_flags.define_flags(config_lib.LossConfig, _LOSS_FLAGS)
flags.DEFINE_integer('max_snippets', 0, 'Evaluate at most this many snippets, evenly spread '
                     '(0: every one).')
flags.DEFINE_string('mean_disparities', '0.2,1,5', 'Mean disparities at which to print the '
                    'objective difference (the depth net starts near 5).')


def _source_intrinsics(frames):
  """K at the source resolution, by gen_data's rules: --intrinsics as given, or a --camera
  preset, which only frames of the preset's size may use."""
  from gen_data import tum  # pylint: disable=import-outside-toplevel
  from vid2depth_indoor.data import format as data_format  # pylint: disable=import-outside-toplevel
  k, _, is_preset = tum.camera_intrinsics(FLAGS.camera, FLAGS.intrinsics)
  width, height = data_format.image_size(frames[0].rgb_file)
  tum.check_preset_size(FLAGS.camera, is_preset, width, height, FLAGS.dataset_dir)
  tum.check_source_intrinsics(k, FLAGS.camera, FLAGS.intrinsics, width, height, FLAGS.dataset_dir)
  return k


def main(argv):
  logging.set_verbosity(logging.WARNING)
  app_flags.reject_extra_arguments(argv)
  if not FLAGS.dataset_dir:
    app_flags.fail('--dataset_dir is required (a TUM-layout sequence with depth and poses)')
  if FLAGS.sample_every < 1 or FLAGS.seq_length < 2 or FLAGS.max_snippets < 0:
    app_flags.fail('--sample_every must be >= 1, --seq_length >= 2 and --max_snippets >= 0')
  try:
    disparities = [float(v) for v in FLAGS.mean_disparities.split(',') if v.strip()]
  except ValueError:
    app_flags.fail(f'--mean_disparities={FLAGS.mean_disparities!r}: give numbers such as 0.2,1,5')
  from gen_data import common  # pylint: disable=import-outside-toplevel
  from gen_data import tum  # pylint: disable=import-outside-toplevel
  from vid2depth_indoor.evaluation import objective  # pylint: disable=import-outside-toplevel
  try:
    loss = app_flags.section_from_flags(config_lib.LossConfig, _LOSS_FLAGS)
    config_lib.check_image_size(FLAGS.img_height, FLAGS.img_width)
    reporter = common.Reporter(prefix='check_objective', err=io.StringIO(), quiet=True)
    frames = tum.load_tum_sequence(FLAGS.dataset_dir, FLAGS.max_difference, reporter).frames
    intrinsics = _source_intrinsics(frames)
    print(f'check_objective: {FLAGS.dataset_dir}: {len(frames)} frames; snippets of '
          f'{FLAGS.seq_length} frames {FLAGS.sample_every} apart at '
          f'{FLAGS.img_width}x{FLAGS.img_height}; {loss.loss_mode} loss (reconstr '
          f'{loss.reconstr_weight}, ssim {loss.ssim_weight}, smooth {loss.smooth_weight}, '
          f'smooth_normalization {loss.smooth_normalization}); 3D loss not included', flush=True)
    report = objective.objective_report(
        frames, intrinsics, loss, FLAGS.img_width, FLAGS.img_height, FLAGS.seq_length,
        FLAGS.sample_every, FLAGS.depth_scale, FLAGS.max_snippets,
        model=config_lib.ModelConfig(), log=lambda line: print(f'  {line}', flush=True))
  except (config_lib.ConfigError, tum.SequenceError, objective.FormatError) as e:
    app_flags.fail(str(e))
  print_report(report, disparities)


def print_report(report, disparities) -> None:
  share = 100.0 * report.gain / report.photometric_constant if report.photometric_constant else 0
  per = ' x mean disparity' if report.normalization == 'none' else ' (any mean disparity)'
  print(f'{report.snippets} snippets evaluated, {report.skipped} skipped (no depth or pose)')
  print(f'  reconstruction + SSIM, true depth        {report.photometric_true:.4f}')
  print(f'  reconstruction + SSIM, constant depth    {report.photometric_constant:.4f}')
  print(f'  photometric gain of the true depth (G)   {report.gain:.4f} ({share:.1f}%)')
  print(f'  smoothness cost of the true depth        {report.smooth_unit:.4f}{per}')
  if report.break_even is not None:
    print(f'  break-even mean disparity (D* = G/S1)    {report.break_even:.3f}')
  start = report.start_disparity
  if start is not None:
    print(f'  depth net\'s starting mean disparity      {start:.3f}')
  print('  | mean disparity | objective(constant) - objective(true) | preferred |')
  print('  | --- | --- | --- |')
  for d in sorted(set(disparities + ([start] if start is not None else []))):
    advantage = report.advantage(d)
    label = 'true depth' if advantage > 0 else 'constant'
    print(f'  | {d:.3f}{" (start)" if d == start else ""} | {advantage:+.4f} | {label} |')
  if report.gain <= 0:
    verdict = ('the true depth does not even lower the photometric terms: this data (or its '
               'ground truth) gives the loss no depth signal')
  elif start is not None and report.advantage(start) <= 0:
    where = (f'only below mean disparity {report.break_even:.3f}'
             if report.break_even is not None else 'at no scale')
    verdict = (f'at the depth net\'s starting scale a CONSTANT depth has the lower objective; '
               f'the true depth pays {where}. Expect a short run to collapse to a constant '
               'depth; a lower --smooth_weight'
               + (' (or --smooth_normalization=mean)' if report.normalization == 'none' else '')
               + ' moves the balance')
  else:
    at = start if start is not None else 1.0
    margin = report.advantage(at)
    share = 100.0 * margin / report.photometric_constant
    verdict = (f'the objective prefers the true depth at mean disparity {at:.3f} (the depth '
               f'net\'s start{"" if start is not None else ", not measured"}), by {margin:.4f} '
               f'({share:.1f}% of the constant depth\'s photometric terms)')
  print(f'verdict: {verdict}')


def run():
  app.run(main, argv=app_flags.expand_flagfiles(sys.argv))


if __name__ == '__main__':
  run()
