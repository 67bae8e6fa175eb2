r"""The paper's experiments in one command: Table 1, Table 2, the filter figure and example frames.

  python scripts/paper_experiments.py --dataset_name=tum \
      --dataset_dir=<TUM fr3/long_office_household folder> --output_dir=<folder> \
      [--seeds=3] [--test_splits=interleaved,block] [--tables=table1,table2,filters] \
      [--train_steps=N] [--img_height=192 --img_width=320] [--batch_size=4] \
      [--precision=float32|mixed_bfloat16] [--icp_weight=0.1] [--recalibrate_bn_steps=N]

  The CPU-scale Table 1 (the indoor recipe, read from vid2depth_indoor/flagfiles/indoor_cpu.flags
  and gen_data/flagfiles/indoor_cpu.flags; 3 seeds by default; the rows differ in --loss_mode
  only; the filter comparison after ELWF; a verdict per claim of the paper in results.md):
  python scripts/paper_experiments.py --scale=cpu --dataset_dir=A,B,C \
      --intrinsics=585,585,320,240 --eval_dataset=7scenes --output_dir=<folder> \
      [--seeds=3 | --seed_list=S1,S2,S3] [--test_splits=interleaved,block --split_seeds=block:1] \
      [--train_steps=N]

  A recorded video with depth (the paper's X-tion experiment, Table 2):
  python scripts/paper_experiments.py --dataset_name=video --dataset_dir=xtion.mp4 \
      --intrinsics=fx,fy,cx,cy --depth_dir=xtion_depth --depth_scale=1000 \
      --eval_dataset=xtion --tables=table2,filters --output_dir=<folder>

Stages, per test split (--test_splits) and seed (--seeds: seed k trains with --base_seed + k; or
--seed_list), each skipped when its outputs exist with the same settings (rerun the command to
continue where it stopped; raising --train_steps resumes training; changed settings over an
existing checkpoint are an error, not a silent retrain):
  1. gen_data/gen_data.py          -> <output_dir>/data/<split>/
  2. vid2depth_indoor/train.py     -> <output_dir>/runs/<split>/seed<S>/<run>/checkpoints/
     runs: `vid2depth` (--loss_mode=vid2depth with the SAME flags and weights as ours, so the loss
     mode is the only difference), `ours` (the paper's loss), each also `_flipped`
     (--flip_images, ELWF's second member); `ours_seed2` (ours with another seed: the
     unflipped-ensemble control, which tells the flip from the mere ensemble); at --scale=paper
     also `vid2depth_defaults` (tum_vid2depth.flags, smoothness 0.05; a labelled extra row).
  3. export -> .../<run>/savedmodel/ (batch norm: --batch_norm)
  4. each run's SavedModel on the test frames, then ELWF and the filters (ensemble.py's
     functions, as elwf_inference.py) -> .../seed<S>/predictions/<method>/<timestamp>.npy
  5. evaluation (evaluate.py's protocol), mean and std over seeds, tables, verdicts.
Only the runs the chosen --tables need are trained.

Outputs in --output_dir, per split: table1_<split>.{md,csv}, table2_<split>.{md,csv},
filters_<split>.{md,csv,png}, examples_<split>.png, plus results.md (every table, the verdict
per claim of the paper and its rule, the settings, what differs from the paper) and runs.csv
(every seed's numbers). The logic lives in vid2depth_indoor/experiments/ (plan, results,
verdicts, runner); this program turns its flags into plan.ExperimentSettings.

Evaluation uses the exported SavedModels, whose batch norm runs in inference mode (moving
averages; export's default) unless --batch_norm=batch_stats; with few training steps the moving
averages are far from the data's statistics: pass --recalibrate_bn_steps (train.py re-estimates
them after training; --scale=paper). Defaults come from vid2depth_indoor/config.py and the
flagfiles.
"""

import os
import sys

if __package__ in (None, ''):
  # `python scripts/paper_experiments.py`: make the repository root importable.
  sys.path[0] = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

from absl import app
from absl import flags
from absl import logging

from vid2depth_indoor import config as config_lib
from vid2depth_indoor.experiments import plan as plan_lib
from vid2depth_indoor.experiments import runner
from vid2depth_indoor.experiments.plan import ExperimentError

FLAGS = flags.FLAGS
_G = config_lib.GenDataConfig
_DATA = config_lib.DataConfig
_ENSEMBLE = config_lib.EnsembleConfig
# Passed through to gen_data (only when given, except the ones every stage must agree on).
_GEN_DATA_PASSTHROUGH = ('camera', 'intrinsics', 'depth_dir', 'depth_scale', 'video_fps',
                         'undistort', 'max_difference', 'test_fraction', 'num_threads',
                         'static_min_translation')
_TRAIN_OVERRIDES = ('train_steps', 'batch_size', 'precision', 'icp_weight',
                    'recalibrate_bn_steps', 'learning_rate', 'save_freq', 'summary_freq')
# --scale=cpu takes these from the recipe: giving one is an error, not a silent override.
_RECIPE_OWNED = ('img_height', 'img_width', 'seq_length', 'sample_every', 'paper_flagfile',
                 'vid2depth_flagfile', 'train_flags') + tuple(
                     n for n in _TRAIN_OVERRIDES if n != 'train_steps')


def _gen_flag(kind, name: str, help_prefix: str = 'gen_data: ', extra: str = '') -> None:
  """A gen_data flag with GenDataConfig's default and help text."""
  kind(name, config_lib.field_default(_G, name),
       help_prefix + config_lib.field_doc(_G, name) + extra)


def define_flags() -> None:
  """Defines the program's flags (only when run as a program: the tests import the module)."""
  flags.DEFINE_enum('dataset_name', config_lib.field_default(_G, 'dataset_name'),
                    list(config_lib.DATASET_NAMES), config_lib.field_doc(_G, 'dataset_name'))
  flags.DEFINE_string('dataset_dir', '', 'The source: a TUM RGB-D sequence folder (also what '
                      'gen_data/synthetic.py writes), a video file or an image folder; several '
                      'sequence folders comma-separated (A,B,C: one training set, each cut '
                      'into snippets on its own, one test block each).')
  flags.DEFINE_enum('scale', 'paper', list(plan_lib.SCALES), 'paper: the paper\'s flagfiles '
                    'with this program\'s size and overrides; cpu: the indoor CPU recipe, read '
                    'from --cpu_train_flagfile and --cpu_gen_data_flagfile, every run replacing '
                    'only --loss_mode, the flip, the seed and (when given) --train_steps; '
                    'default tables table1,filters, 3 seeds, the filters after ELWF.')
  flags.DEFINE_string('cpu_train_flagfile', plan_lib.CPU_TRAIN_FLAGFILE,
                      'train.py half of the --scale=cpu recipe.')
  flags.DEFINE_string('cpu_gen_data_flagfile', plan_lib.CPU_GEN_DATA_FLAGFILE,
                      'gen_data half of the --scale=cpu recipe.')
  flags.DEFINE_string('output_dir', '', 'Where everything goes (data, runs, tables, figures).')
  flags.DEFINE_enum('camera', config_lib.field_default(_G, 'camera'), list(config_lib.CAMERAS),
                    'gen_data: ' + config_lib.field_doc(_G, 'camera'))
  _gen_flag(flags.DEFINE_string, 'intrinsics',
            extra=' A synthetic sequence\'s synthetic.json provides them when not given.')
  _gen_flag(flags.DEFINE_string, 'depth_dir')
  _gen_flag(flags.DEFINE_float, 'depth_scale', 'gen_data and evaluation: ')
  _gen_flag(flags.DEFINE_float, 'video_fps')
  _gen_flag(flags.DEFINE_bool, 'undistort')
  _gen_flag(flags.DEFINE_float, 'max_difference')
  _gen_flag(flags.DEFINE_float, 'test_fraction')
  _gen_flag(flags.DEFINE_integer, 'num_threads')
  _gen_flag(flags.DEFINE_float, 'static_min_translation')
  _gen_flag(flags.DEFINE_integer, 'sample_every')
  flags.DEFINE_list('gen_data_flags', [], 'More gen_data flags, e.g. '
                    '--gen_data_flags=--val_fraction=0.1')
  flags.DEFINE_list('test_splits', [config_lib.field_default(_G, 'test_split')],
                    'Test splits to run and report, of ' + ', '.join(config_lib.TEST_SPLITS) +
                    ' (gen_data --test_split; each split has its own training set and runs).')
  # Shared by gen_data and training.
  for name, what in (('img_height', 'height H'), ('img_width', 'width W'),
                     ('seq_length', 'snippet length S')):
    flags.DEFINE_integer(name, config_lib.field_default(_DATA, name),
                         f'Network (and gen_data) {what}.')
  # Training.
  flags.DEFINE_integer('seeds', 1, 'Repeat every training with this many seeds (--base_seed + '
                       'k); tables report mean and standard deviation (--scale=cpu: default '
                       f'{plan_lib.CPU_DEFAULT_SEEDS}).')
  flags.DEFINE_list('seed_list', [], 'The seeds themselves, e.g. 8964,8965,8966 (instead of '
                    '--seeds and --base_seed).')
  flags.DEFINE_list('split_seeds', [], 'split:n items: that test split runs only the first n '
                    'seeds, e.g. block:1 (the interleaved split with every seed, one seed on '
                    'the block split).')
  flags.DEFINE_integer('base_seed', config_lib.field_default(config_lib.TrainConfig, 'seed'),
                       'Seed of the first repetition.')
  flags.DEFINE_list('tables', list(plan_lib.TABLES), 'Which results to produce, of ' +
                    ', '.join(plan_lib.TABLES) +
                    ': only the runs they need are trained (the paper: Table 1 and the filter '
                    'figure on TUM, Table 2 and the filter figure on its X-tion video; '
                    '--scale=cpu: default table1,filters).')
  flags.DEFINE_string('paper_flagfile', plan_lib.PAPER_FLAGFILE,
                      'train.py flagfile of the paper\'s model; the vid2depth runs use it too, '
                      'with --loss_mode=vid2depth (the same weights).')
  flags.DEFINE_string('vid2depth_flagfile', plan_lib.VID2DEPTH_FLAGFILE,
                      'train.py flagfile with vid2depth\'s own defaults (the vid2depth_defaults '
                      'run).')
  # Overrides of the flagfiles (given to every run, only when given here).
  flags.DEFINE_integer('train_steps', None, 'train.py --train_steps (default: the flagfiles\'; '
                       'the paper\'s full schedule is 200000).')
  flags.DEFINE_integer('batch_size', None, 'train.py --batch_size (default: the flagfiles\').')
  flags.DEFINE_enum('precision', None, list(config_lib.PRECISIONS),
                    'train.py --precision (default: the flagfiles\', float32).')
  flags.DEFINE_float('icp_weight', None, 'train.py --icp_weight, the 3D loss (default: the '
                     'flagfiles\', the paper\'s 0.1; it runs ICP every step: 0 is much faster).')
  flags.DEFINE_integer('recalibrate_bn_steps', None, 'train.py --recalibrate_bn_steps: after '
                       'training, re-estimate the batch-norm moving statistics over this many '
                       'batches (default: the flagfiles\', none for the TUM ones).')
  for name, kind in (('learning_rate', flags.DEFINE_float), ('save_freq', flags.DEFINE_integer),
                     ('summary_freq', flags.DEFINE_integer)):
    kind(name, None, f'train.py --{name} (default: the flagfiles\').')
  flags.DEFINE_list('train_flags', [], 'More train.py flags for every run, e.g. '
                    '--train_flags=--inverse_motion=matrix')
  # Export, ELWF, filters.
  flags.DEFINE_enum('batch_norm', config_lib.field_default(config_lib.ExportConfig,
                                                           'batch_norm'),
                    list(config_lib.BATCH_NORM_MODES),
                    'Export: ' + config_lib.field_doc(config_lib.ExportConfig, 'batch_norm'))
  flags.DEFINE_string('elwf_filter', '%s:%d' % (
      config_lib.field_default(_ENSEMBLE, 'filter'),
      config_lib.field_default(_ENSEMBLE, 'filter_size')),
                      'The filter of the "+ ELWF + median" rows, kind:size (the paper: '
                      'median:35).')
  flags.DEFINE_list('compare_filters', ['%s:%d' % f for f in plan_lib.PAPER_FILTERS],
                    'The filter comparison, kind:size each (the paper\'s figure: max:15, '
                    'median:35, median:55), applied to the single vid2depth and ours models '
                    '(--scale=cpu: to their ELWF ensembles).')
  flags.DEFINE_integer('inference_batch_size', config_lib.field_default(_ENSEMBLE, 'batch_size'),
                       'Frames per inference batch (matters for --batch_norm=batch_stats only).')
  # Evaluation and figures.
  flags.DEFINE_enum('eval_dataset', config_lib.field_default(config_lib.EvalConfig, 'dataset'),
                    list(config_lib.DEPTH_RANGES), 'Depth-range preset of the evaluation '
                    '(config.DEPTH_RANGES), e.g. xtion for an X-tion recording.')
  flags.DEFINE_enum('scaling', config_lib.field_default(config_lib.EvalConfig, 'scaling'),
                    ['median', 'gt_mean', 'none'],
                    config_lib.field_doc(config_lib.EvalConfig, 'scaling'))
  flags.DEFINE_integer('max_test_frames', 0, 'Evaluate at most this many test frames, evenly '
                       'spread over the test list (0: all; the paper tests on all 1600).')
  flags.DEFINE_integer('num_examples', 4, 'Rows (test frames) of the example grid.')
  flags.DEFINE_bool('dry_run', False, 'Print the plan (runs, methods, commands) and stop.')


def _check_dirs(text: str) -> tuple:
  dirs = [d.strip() for d in text.split(',') if d.strip()]
  if not dirs:
    raise ExperimentError('--dataset_dir is required (a TUM sequence folder or a video; several '
                          'folders comma-separated)')
  for d in dirs:
    if not os.path.exists(d):
      where = f'{text}: {d}' if len(dirs) > 1 else text
      raise ExperimentError(f'--dataset_dir={where}: no such file or folder')
  return tuple(os.path.abspath(d) for d in dirs)


def settings_from_flags() -> plan_lib.ExperimentSettings:
  """The one place where the flags become the experiment's settings."""
  dataset_dirs = _check_dirs(FLAGS.dataset_dir)
  if not FLAGS.output_dir:
    raise ExperimentError('--output_dir is required (where data, runs and tables go)')
  cpu = FLAGS.scale == 'cpu'
  if cpu:
    given = [n for n in _RECIPE_OWNED if FLAGS[n].present]
    if given:
      raise ExperimentError(f'--scale=cpu takes --{given[0]} from the recipe '
                            f'({FLAGS.cpu_train_flagfile}); edit a copy of the recipe and pass '
                            'it as --cpu_train_flagfile, or use --scale=paper')
  if FLAGS.seed_list:
    if FLAGS['seeds'].present or FLAGS['base_seed'].present:
      raise ExperimentError('give --seed_list or --seeds/--base_seed, not both')
    seeds = plan_lib.parse_seed_list(FLAGS.seed_list)
  else:
    count = FLAGS.seeds if FLAGS['seeds'].present or not cpu else plan_lib.CPU_DEFAULT_SEEDS
    if count < 1:
      raise ExperimentError(f'--seeds={count} must be at least 1')
    seeds = tuple(FLAGS.base_seed + k for k in range(count))
  splits = tuple(dict.fromkeys(FLAGS.test_splits))
  bad = sorted(set(splits) - set(config_lib.TEST_SPLITS))
  if bad or not splits:
    raise ExperimentError(f'--test_splits={",".join(FLAGS.test_splits)}: choose from '
                          f'{", ".join(config_lib.TEST_SPLITS)}')
  tables = tuple(FLAGS.tables) if FLAGS['tables'].present or not cpu else \
      plan_lib.CPU_DEFAULT_TABLES
  passthrough = []
  for name in _GEN_DATA_PASSTHROUGH:
    if FLAGS[name].present:
      value = FLAGS[name].value
      if isinstance(value, bool):
        passthrough.append(f'--{name}' if value else f'--no{name}')
      else:
        passthrough.append(f'--{name}={value}')
  passthrough += list(FLAGS.gen_data_flags)
  common = dict(
      dataset_name=FLAGS.dataset_name, dataset_dirs=dataset_dirs,
      output_dir=os.path.abspath(FLAGS.output_dir), scale=FLAGS.scale,
      gen_data_passthrough=tuple(passthrough), test_splits=splits, seeds=seeds,
      split_seeds=plan_lib.parse_split_seeds(FLAGS.split_seeds), tables=tables,
      batch_norm=FLAGS.batch_norm, elwf_filter=plan_lib.parse_filter(FLAGS.elwf_filter),
      compare_filters=tuple(plan_lib.parse_filter(f) for f in FLAGS.compare_filters),
      inference_batch_size=FLAGS.inference_batch_size, eval_dataset=FLAGS.eval_dataset,
      scaling=FLAGS.scaling, depth_scale=FLAGS.depth_scale,
      max_test_frames=FLAGS.max_test_frames, num_examples=FLAGS.num_examples,
      dry_run=FLAGS.dry_run)
  plan_lib.plan_methods(tables, common['elwf_filter'], common['compare_filters'], FLAGS.scale)
  if cpu:
    recipe = plan_lib.read_recipe(FLAGS.cpu_train_flagfile, FLAGS.cpu_gen_data_flagfile)
    steps = FLAGS.train_steps if FLAGS['train_steps'].present else None
    return plan_lib.ExperimentSettings(
        recipe=recipe, img_height=recipe.img_height, img_width=recipe.img_width,
        seq_length=recipe.seq_length,
        train_overrides=(f'--train_steps={steps}',) if steps is not None else (), **common)
  for name in ('paper_flagfile', 'vid2depth_flagfile'):
    if not os.path.exists(FLAGS[name].value):
      raise ExperimentError(f'--{name}={FLAGS[name].value}: no such flagfile')
  try:
    config_lib.check_image_size(FLAGS.img_height, FLAGS.img_width)
  except config_lib.ConfigError as e:
    raise ExperimentError(str(e)) from e
  overrides = [f'--{n}={FLAGS[n].value}' for n in _TRAIN_OVERRIDES
               if FLAGS[n].present and FLAGS[n].value is not None]
  return plan_lib.ExperimentSettings(
      img_height=FLAGS.img_height, img_width=FLAGS.img_width, seq_length=FLAGS.seq_length,
      sample_every=FLAGS.sample_every, paper_flagfile=FLAGS.paper_flagfile,
      vid2depth_flagfile=FLAGS.vid2depth_flagfile,
      train_overrides=tuple(overrides + list(FLAGS.train_flags)), **common)


def main(argv):
  if len(argv) > 1:
    sys.stderr.write(f'error: unexpected arguments {argv[1:]}; flags look like --name=value\n')
    sys.exit(1)
  progress = runner.Progress()
  # TensorFlow's saver logs every file it writes through absl; our progress lines say enough.
  logging.set_verbosity(logging.WARNING)
  try:
    runner.experiment(settings_from_flags(), progress)
  except (ExperimentError, config_lib.ConfigError) as e:
    sys.stderr.write(f'error: {e}\n')
    sys.exit(1)
  except KeyboardInterrupt:
    sys.stderr.write('error: interrupted; rerun the same command to continue (finished stages '
                     'are reused, training resumes)\n')
    sys.exit(130)


if __name__ == '__main__':
  define_flags()
  app.run(main)
