r"""The paper's experiments in one command: Table 1, Table 2, the filter figure and example frames.

  python scripts/paper_experiments.py --dataset_name=tum \
      --dataset_dir=<TUM fr3/long_office_household folder> --output_dir=<folder> \
      [--seeds=3] [--test_splits=interleaved,block] [--tables=table1,table2,filters] \
      [--train_steps=N] [--img_height=192 --img_width=320] [--batch_size=4] \
      [--precision=float32|mixed_bfloat16] [--icp_weight=0.1] [--recalibrate_bn_steps=N]

  A recorded video with depth (the paper's X-tion experiment, Table 2):
  python scripts/paper_experiments.py --dataset_name=video --dataset_dir=xtion.mp4 \
      --intrinsics=fx,fy,cx,cy --depth_dir=xtion_depth --depth_scale=1000 \
      --eval_dataset=xtion --tables=table2,filters --output_dir=<folder>

Stages, per test split (--test_splits) and seed (--seeds; seed k trains with --base_seed + k):
  1. gen_data/gen_data.py          -> <output_dir>/data/<split>/ (train.txt, test.txt, strips)
  2. vid2depth_indoor/train.py     -> <output_dir>/runs/<split>/seed<S>/<run>/checkpoints/
     runs: `vid2depth` (--loss_mode=vid2depth with the SAME flags and weights as ours, so the loss
     mode is the only difference), `ours` (the paper's loss), each also `_flipped`
     (--flip_images, ELWF's second member); `vid2depth_defaults` (vid2depth's own defaults:
     tum_vid2depth.flags, smoothness 0.05; a labelled extra row); `ours_seed2` (ours with another
     seed: the unflipped-ensemble control, which tells the flip from the mere ensemble).
  3. export (export_lib, as export.py) -> .../<run>/savedmodel/ (batch norm: --batch_norm)
  4. each run's SavedModel alone on the test frames (as elwf_inference.py --filter=none)
     -> .../<run>/test_depth/; then ELWF (the mean of the unflipped and the flipped-trained
     run's disparities) and the filters with ensemble.py's own functions (average_disparities,
     apply_filter), as elwf_inference.py computes them
     -> .../seed<S>/predictions/<method>/<timestamp>.npy
  5. evaluation (evaluation/depth.py, evaluate.py's protocol), mean and std over seeds, tables.
Only the runs the chosen --tables need are trained. Every stage is skipped when its outputs exist
with the same settings (rerun the command to continue; raising --train_steps resumes training);
changed settings over an existing checkpoint are an error, not a silent retrain.

Outputs in --output_dir, per split: table1_<split>.{md,csv}, table2_<split>.{md,csv},
filters_<split>.{md,csv,png} (bar chart like the paper's filter figure), examples_<split>.png
(input | ground truth | each method), plus results.md (every table, the settings, the notes on
differences within one standard deviation) and runs.csv (every seed's numbers). The paper's
numbers are quoted beside ours for reference only: other data, training length and evaluation.

Evaluation uses the exported SavedModels, whose batch norm runs in inference mode (moving
averages; export's default) unless --batch_norm=batch_stats; with few training steps the moving
averages are far from the data's statistics: pass --recalibrate_bn_steps (train.py re-estimates
them after training). Defaults come from vid2depth_indoor/config.py and the flagfiles.
"""

from __future__ import annotations

import os
import sys

if __package__ in (None, ''):
  # `python scripts/paper_experiments.py`: make the repository root importable.
  sys.path[0] = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

import csv
import dataclasses
import hashlib
import json
import math
import re
import shutil
import subprocess
import time
from typing import Dict, Iterable, List, Mapping, Optional, Sequence, Tuple

from absl import app
from absl import flags
from absl import logging
import numpy as np

from vid2depth_indoor import config as config_lib
from vid2depth_indoor import startup
# The example grid lives in the library (the demo draws one too); its names stay importable here.
from vid2depth_indoor.evaluation.figures import (  # pylint: disable=unused-import
    EXAMPLES_COLORMAP, GRID_HEADER_PX, MIN_CELL_WIDTH, example_grid, grid_layout, pick_examples)

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FLAGFILE_DIR = os.path.join(REPO_ROOT, 'vid2depth_indoor', 'flagfiles')
TRAIN_PROGRAM = os.path.join(REPO_ROOT, 'vid2depth_indoor', 'train.py')
GEN_DATA_PROGRAM = os.path.join(REPO_ROOT, 'gen_data', 'gen_data.py')

TABLES = ('table1', 'table2', 'filters')
CONTROL_SEED_OFFSET = 500
"""The unflipped-ensemble control's second model trains with seed + this (any other seed)."""
STAMP_NAME = '.paper_experiments.json'
CHART_SIZE_PX = (800, 450)
METRIC_KEYS = ('rmse', 'abs_rel', 'sq_rel', 'rmse_log', 'a1', 'a2', 'a3')
METRIC_TITLES = ('RMSE', 'AbsRel', 'SqRel', 'RMSE(log)', 'd<1.25', 'd<1.25^2', 'd<1.25^3')
PAPER_KEYS = ('rmse', 'abs_rel', 'sq_rel', 'a1', 'a2', 'a3')

# ----------------------------------------------------------------------------------------------
# The paper's published numbers (Feng et al.; ../shared/paper/indoor-depth-paper.tex), quoted for
# reference only: TUM fr3/long_office_household (500 training frames, 627 epochs, 320x192) and
# their own X-tion recording, with their evaluation. Their three delta columns are identical in
# every row (spec section 8 suspects a masking artefact). (rmse, abs_rel, sq_rel, a1, a2, a3).

PAPER_TABLE1 = {  # Table 1, TUM-freiburg3.
    'vid2depth': (1.067, 0.308, 0.915, 0.710, 0.710, 0.710),
    'vid2depth_elwf': (0.910, 0.275, 0.649, 0.711, 0.711, 0.711),
    'vid2depth_elwf_median': (0.877, 0.268, 0.604, 0.715, 0.715, 0.715),
    'ours': (0.920, 0.285, 0.656, 0.697, 0.697, 0.697),
    'ours_elwf': (0.837, 0.270, 0.564, 0.703, 0.703, 0.703),
    'ours_elwf_median': (0.812, 0.264, 0.527, 0.707, 0.707, 0.707),
}
PAPER_TABLE2 = {  # Table 2, X-tion data.
    'vid2depth': (1.475, 0.217, 0.450, 0.688, 0.688, 0.688),
    'ours': (1.402, 0.206, 0.400, 0.712, 0.712, 0.712),
    'ours_elwf_median': (1.412, 0.200, 0.409, 0.726, 0.726, 0.726),
}
PAPER_FILTER_FILTERS = (('max', 15), ('median', 35), ('median', 55))
PAPER_FILTER_RMSE = {  # The filter figure: RMSE of vid2depth (a) alone, (b) max 15, (c, d) median.
    'TUM fr3': (1.067, 0.947, 1.028, 0.981),
    'X-tion': (1.4378, 1.456, 1.419, 1.404),
}
PAPER_NOTE = ('Paper columns: the published numbers of Feng et al. (their TUM fr3 or X-tion data, '
              '627 epochs at 320x192, their evaluation), quoted for reference only; they are not '
              'comparable with ours (other data, steps and protocol). The paper\'s row '
              'differences are about 0.01-0.1 in RMSE.')

# ----------------------------------------------------------------------------------------------
# Flags.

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


def _gen_flag(kind, name: str, help_prefix: str = 'gen_data: ', extra: str = '') -> None:
  """A gen_data flag with GenDataConfig's default and help text."""
  kind(name, config_lib.field_default(_G, name),
       help_prefix + config_lib.field_doc(_G, name) + extra)


def define_flags() -> None:
  """Defines the program's flags (only when run as a program: the tests import the module)."""
  flags.DEFINE_enum('dataset_name', config_lib.field_default(_G, 'dataset_name'),
                    list(config_lib.DATASET_NAMES), config_lib.field_doc(_G, 'dataset_name'))
  flags.DEFINE_string('dataset_dir', '', 'The source: a TUM RGB-D sequence folder (also what '
                      'gen_data/synthetic.py writes), a video file or an image folder.')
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
                       'k); tables report mean and standard deviation.')
  flags.DEFINE_integer('base_seed', config_lib.field_default(config_lib.TrainConfig, 'seed'),
                       'Seed of the first repetition.')
  flags.DEFINE_list('tables', list(TABLES), 'Which results to produce, of ' + ', '.join(TABLES) +
                    ': only the runs they need are trained (the paper: Table 1 and the filter '
                    'figure on TUM, Table 2 and the filter figure on its X-tion video).')
  flags.DEFINE_string('paper_flagfile', os.path.join(FLAGFILE_DIR, 'tum_paper.flags'),
                      'train.py flagfile of the paper\'s model; the vid2depth runs use it too, '
                      'with --loss_mode=vid2depth (the same weights).')
  flags.DEFINE_string('vid2depth_flagfile', os.path.join(FLAGFILE_DIR, 'tum_vid2depth.flags'),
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
  flags.DEFINE_list('compare_filters', ['%s:%d' % f for f in PAPER_FILTER_FILTERS],
                    'The filter comparison, kind:size each (the paper\'s figure: max:15, '
                    'median:35, median:55), applied to the single vid2depth and ours models.')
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


class ExperimentError(RuntimeError):
  """A stage failed or the inputs are unusable (one line; says what to do)."""


# ----------------------------------------------------------------------------------------------
# The plan: training runs, and methods (rows) built from them.


@dataclasses.dataclass(frozen=True)
class Run:
  """One training run (per split and seed).

  Attributes:
    key: folder name and identifier.
    label: for messages and the settings table.
    flagfile: 'paper' or 'vid2depth' (which --*_flagfile).
    flags: train.py flags after the flagfile.
    seed_offset: added to the repetition's seed.
  """
  key: str
  label: str
  flagfile: str
  flags: Tuple[str, ...] = ()
  seed_offset: int = 0


RUNS = {
    'vid2depth': Run('vid2depth', 'vid2depth loss, our weights', 'paper',
                     ('--loss_mode=vid2depth',)),
    'vid2depth_flipped': Run('vid2depth_flipped', 'vid2depth loss, our weights, flipped',
                             'paper', ('--loss_mode=vid2depth', '--flip_images')),
    'ours': Run('ours', 'paper loss', 'paper', ('--loss_mode=paper',)),
    'ours_flipped': Run('ours_flipped', 'paper loss, flipped', 'paper',
                        ('--loss_mode=paper', '--flip_images')),
    'vid2depth_defaults': Run('vid2depth_defaults', 'vid2depth loss and defaults',
                              'vid2depth', ('--loss_mode=vid2depth',)),
    'ours_seed2': Run('ours_seed2', f'paper loss, seed + {CONTROL_SEED_OFFSET}', 'paper',
                      ('--loss_mode=paper',), CONTROL_SEED_OFFSET),
}


@dataclasses.dataclass(frozen=True)
class Method:
  """One row: the members' disparities averaged (ELWF when one is flipped), then filtered.

  Attributes:
    key: folder name and identifier (also the key of the paper's numbers).
    label: the row's name.
    members: Run keys.
    filter: 'none', 'median' or 'max'.
    filter_size: window side.
  """
  key: str
  label: str
  members: Tuple[str, ...]
  filter: str = 'none'
  filter_size: int = 1


BASELINE_KEY = 'constant_baseline'


def parse_filter(text: str) -> Tuple[str, int]:
  """'median:35' -> ('median', 35); raises ExperimentError with the fix."""
  kind, sep, size = text.strip().partition(':')
  if not sep or kind not in ('median', 'max') or not size.isdigit() or int(size) < 1:
    raise ExperimentError(f'filter {text!r} is not kind:size with kind median or max and a '
                          'size >= 1 (e.g. median:35)')
  return kind, int(size)


def filter_label(kind: str, size: int) -> str:
  return f'{kind} {size}'


def plan_methods(tables: Sequence[str], elwf_filter: Tuple[str, int],
                 compare_filters: Sequence[Tuple[str, int]]) -> Dict[str, List[Method]]:
  """The rows of each requested table, in the paper's order (the constant baseline is added by
  the evaluation).

  Args:
    tables: subset of TABLES.
    elwf_filter: the '+ ELWF + median' filter (kind, size).
    compare_filters: the filter comparison's filters.

  Returns:
    {table: [Method, ...]}, tables in TABLES order.
  """
  unknown = sorted(set(tables) - set(TABLES))
  if unknown or not tables:
    raise ExperimentError(f'--tables={",".join(tables)}: choose from {", ".join(TABLES)}')
  kind, size = elwf_filter
  flt = filter_label(kind, size)
  single = {name: Method(name, label, (name,)) for name, label in
            (('vid2depth', 'vid2depth'), ('ours', 'Ours'))}
  elwf = {name: Method(f'{name}_elwf', f'{label} + ELWF', (name, f'{name}_flipped'))
          for name, label in (('vid2depth', 'vid2depth'), ('ours', 'Ours'))}
  elwf_filtered = {name: Method(f'{name}_elwf_median', f'{label} + ELWF + {flt}',
                                (name, f'{name}_flipped'), kind, size)
                   for name, label in (('vid2depth', 'vid2depth'), ('ours', 'Ours'))}
  out = {}
  if 'table1' in tables:
    out['table1'] = [
        single['vid2depth'], elwf['vid2depth'], elwf_filtered['vid2depth'],
        single['ours'], elwf['ours'], elwf_filtered['ours'],
        Method('vid2depth_defaults', 'control: vid2depth, its own defaults (smoothness 0.05)',
               ('vid2depth_defaults',)),
        Method('ours_unflipped_ensemble', 'control: Ours, ensemble of 2 unflipped seeds',
               ('ours', 'ours_seed2')),
    ]
  if 'table2' in tables:
    out['table2'] = [single['vid2depth'], single['ours'], elwf_filtered['ours']]
  if 'filters' in tables:
    rows = []
    for name, label in (('vid2depth', 'vid2depth'), ('ours', 'Ours')):
      rows.append(single[name])
      for fk, fs in compare_filters:
        rows.append(Method(f'{name}_{fk}{fs}', f'{label} + {filter_label(fk, fs)}', (name,),
                           fk, fs))
    out['filters'] = rows
  return out


def unique_methods(methods_by_table: Mapping[str, Sequence[Method]]) -> List[Method]:
  seen: Dict[str, Method] = {}
  for methods in methods_by_table.values():
    for m in methods:
      if m.key in seen and seen[m.key] != m:
        raise ExperimentError(f'two different methods share the key {m.key!r}')
      seen.setdefault(m.key, m)
  return list(seen.values())


def runs_needed(methods: Iterable[Method]) -> List[Run]:
  keys = {k for m in methods for k in m.members}
  return [run for key, run in RUNS.items() if key in keys]


# ----------------------------------------------------------------------------------------------
# Progress, stamps, subprocesses.


class Progress:
  """Prints one line per event with the elapsed time since the start."""

  def __init__(self):
    self.start = time.perf_counter()

  def elapsed(self) -> str:
    seconds = int(time.perf_counter() - self.start)
    return f'{seconds // 60:d}m{seconds % 60:02d}s'

  def __call__(self, stage: str, message: str) -> None:
    print(f'[{self.elapsed():>7}] {stage}: {message}', flush=True)


def digest(value) -> str:
  return hashlib.sha256(json.dumps(value, sort_keys=True).encode()).hexdigest()[:16]


def read_stamp(directory: str) -> Optional[dict]:
  try:
    with open(os.path.join(directory, STAMP_NAME)) as f:
      return json.load(f)
  except (OSError, ValueError):
    return None


def write_stamp(directory: str, stamp: dict) -> None:
  os.makedirs(directory, exist_ok=True)
  path = os.path.join(directory, STAMP_NAME)
  with open(path + '.tmp', 'w') as f:
    json.dump(stamp, f, indent=2, sort_keys=True)
  os.replace(path + '.tmp', path)


def run_program(command: List[str], log_path: str, progress: Progress, stage: str,
                echo: Tuple[str, ...] = ()) -> None:
  """Runs a program, its output into log_path; lines starting with an `echo` prefix are shown.

  Raises:
    ExperimentError: non-zero exit (with the program's last error line and the log's path).
  """
  os.makedirs(os.path.dirname(log_path), exist_ok=True)
  env = dict(os.environ)
  env.setdefault('TF_CPP_MIN_LOG_LEVEL', '2')
  env['PYTHONUNBUFFERED'] = '1'
  last_error = ''
  with open(log_path, 'a') as log:
    log.write('$ ' + ' '.join(command) + '\n')
    log.flush()
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                               text=True, env=env, cwd=REPO_ROOT)
    assert process.stdout is not None
    for line in process.stdout:
      log.write(line)
      text = line.rstrip()
      if echo and text.startswith(echo):
        progress(stage, text[len(stage) + 2:] if text.startswith(stage + ': ') else text)
      if 'error' in text.lower():
        last_error = text
    code = process.wait()
  if code != 0:
    raise ExperimentError(f'{stage} failed (exit code {code}): {last_error or "see the log"}; '
                          f'full output in {log_path}')


# ----------------------------------------------------------------------------------------------
# Stage 1: gen_data.


def synthetic_intrinsics(dataset_dir: str) -> Optional[str]:
  """'fx,fy,cx,cy' from gen_data/synthetic.py's synthetic.json, or None if there is none."""
  path = os.path.join(dataset_dir, 'synthetic.json')
  try:
    with open(path) as f:
      k = json.load(f)['intrinsics']
  except (OSError, ValueError, KeyError):
    return None
  return f'{k[0][0]!r},{k[1][1]!r},{k[0][2]!r},{k[1][2]!r}'


def gen_data_args(split: str, data_dir: str) -> List[str]:
  args = [f'--dataset_name={FLAGS.dataset_name}', f'--dataset_dir={FLAGS.dataset_dir}',
          f'--data_dir={data_dir}', f'--img_height={FLAGS.img_height}',
          f'--img_width={FLAGS.img_width}', f'--seq_length={FLAGS.seq_length}',
          f'--sample_every={FLAGS.sample_every}', f'--test_split={split}']
  for name in _GEN_DATA_PASSTHROUGH:
    if FLAGS[name].present:
      value = FLAGS[name].value
      if isinstance(value, bool):
        args.append(f'--{name}' if value else f'--no{name}')
      else:
        args.append(f'--{name}={value}')
  if not FLAGS['intrinsics'].present and FLAGS.dataset_name == 'tum':
    intrinsics = synthetic_intrinsics(FLAGS.dataset_dir)
    if intrinsics:  # A synthetic sequence may have any size; its own file has the intrinsics.
      args.append(f'--intrinsics={intrinsics}')
  return args + list(FLAGS.gen_data_flags)


def generate_data(split: str, progress: Progress) -> Tuple[str, str]:
  """Runs gen_data for one split unless done; returns (data_dir, stamp digest)."""
  data_dir = os.path.join(FLAGS.output_dir, 'data', split)
  args = gen_data_args(split, data_dir)
  stamp = {'stage': 'gen_data', 'args': portable(args)}
  if read_stamp(data_dir) == stamp and os.path.exists(os.path.join(data_dir, 'test.txt')):
    progress('gen_data', f'{split}: reusing {data_dir}')
    return data_dir, digest(stamp)
  tic = time.perf_counter()
  progress('gen_data', f'{split}: {FLAGS.dataset_dir} -> {data_dir}')
  # Its stamp differs, so this split is redone: --overwrite lets gen_data delete its own earlier
  # output there (without it a data_dir of other settings is refused), not in the stamp.
  run_program([sys.executable, GEN_DATA_PROGRAM] + args + ['--overwrite'],
              os.path.join(data_dir, 'gen_data.log'), progress, 'gen_data', echo=('gen_data:',))
  write_stamp(data_dir, stamp)
  progress('gen_data', f'{split}: done in {time.perf_counter() - tic:.1f} s')
  return data_dir, digest(stamp)


# ----------------------------------------------------------------------------------------------
# Stage 2: training.


def train_overrides() -> List[str]:
  out = []
  for name in _TRAIN_OVERRIDES:
    if FLAGS[name].present and FLAGS[name].value is not None:
      out.append(f'--{name}={FLAGS[name].value}')
  return out + list(FLAGS.train_flags)


def train_command(run: Run, data_dir: str, checkpoint_dir: str, seed: int) -> List[str]:
  flagfile = FLAGS.paper_flagfile if run.flagfile == 'paper' else FLAGS.vid2depth_flagfile
  return ([sys.executable, TRAIN_PROGRAM, f'--flagfile={flagfile}'] + list(run.flags) +
          [f'--data_dir={data_dir}', f'--checkpoint_dir={checkpoint_dir}',
           f'--img_height={FLAGS.img_height}', f'--img_width={FLAGS.img_width}',
           f'--seq_length={FLAGS.seq_length}', f'--seed={seed + run.seed_offset}'] +
          train_overrides())


def portable(args: Sequence[str]) -> List[str]:
  """Arguments with --output_dir and --dataset_dir replaced by placeholders, for the stamps, so
  that a moved output folder (or sequence) is still recognised."""
  out = []
  for arg in args:
    arg = arg.replace(FLAGS.output_dir, '<output_dir>').replace(FLAGS.dataset_dir, '<dataset>')
    out.append(arg)
  return out


def _drop_train_steps(args: Sequence[str]) -> List[str]:
  return [a for a in args if not a.startswith('--train_steps=')]


def latest_checkpoint_step(checkpoint_dir: str) -> Optional[int]:
  """The step of the latest `model-<step>` in a checkpoint directory, read without TensorFlow."""
  try:
    with open(os.path.join(checkpoint_dir, 'checkpoint')) as f:
      text = f.read()
  except OSError:
    return None
  match = re.search(r'model_checkpoint_path:\s*"[^"]*model-(\d+)"', text)
  return int(match.group(1)) if match else None


def train_decision(previous: Optional[dict], stamp: dict, has_checkpoint: bool) -> str:
  """'reuse' (finished with these settings), 'train' (start, resume, or continue to more steps)
  or 'conflict' (a checkpoint from other settings or data: never silently retrained).

  Args:
    previous: the run folder's stamp (None if none); unfinished runs have finished=False.
    stamp: this run's stamp (stage, data digest, train.py arguments).
    has_checkpoint: the checkpoint directory holds a checkpoint.
  """
  if previous == stamp and has_checkpoint:
    return 'reuse'
  if not has_checkpoint:
    return 'train'
  if previous is None or previous.get('data') != stamp['data'] or \
      _drop_train_steps(previous.get('command', [])) != _drop_train_steps(stamp['command']):
    return 'conflict'
  return 'train'  # Interrupted, or --train_steps changed: train.py resumes.


def train_run(run: Run, data_dir: str, data_digest: str, run_dir: str, seed: int,
              progress: Progress) -> str:
  """Trains one run unless its stamp says it finished with these settings; returns a digest."""
  checkpoint_dir = os.path.join(run_dir, 'checkpoints')
  command = train_command(run, data_dir, checkpoint_dir, seed)
  stamp = {'stage': 'train', 'data': data_digest, 'command': portable(command[1:])}
  name = f'{run.key} (seed {seed + run.seed_offset})'
  decision = train_decision(read_stamp(run_dir), stamp,
                            latest_checkpoint_step(checkpoint_dir) is not None)
  if decision == 'reuse':
    progress('train', f'{name}: done before, reusing {checkpoint_dir}')
    return digest(stamp)
  if decision == 'conflict':
    raise ExperimentError(
        f'{checkpoint_dir} holds a run trained with other settings or data (see '
        f'{os.path.join(run_dir, STAMP_NAME)}); use another --output_dir, or delete {run_dir} '
        'to retrain it')
  tic = time.perf_counter()
  progress('train', f'{name}: {" ".join(command[2:])}')
  write_stamp(run_dir, dict(stamp, finished=False))
  run_program(command, os.path.join(run_dir, 'train.log'), progress, f'train {name}',
              echo=('step ', 'done at', 'batch-norm', 'resuming', 'note:', 'error'))
  write_stamp(run_dir, stamp)
  progress('train', f'{name}: done in {time.perf_counter() - tic:.1f} s')
  return digest(stamp)


def read_run_config(run_dir: str) -> Optional[dict]:
  try:
    with open(os.path.join(run_dir, 'checkpoints', config_lib.CONFIG_FILENAME)) as f:
      return json.load(f)
  except (OSError, ValueError):
    return None


# ----------------------------------------------------------------------------------------------
# Stage 3: export; stage 4: each run's depth on the test frames, then ELWF and the filters.
# In this process (TensorFlow is imported once, only when something is left to do), with the
# Keras session cleared after each model: without that every export keeps ~2 GB alive.


def _release_models() -> None:
  import gc  # pylint: disable=import-outside-toplevel
  import keras  # pylint: disable=import-outside-toplevel
  keras.backend.clear_session()
  gc.collect()


def export_run(run_dir: str, train_digest: str, progress: Progress, name: str) -> str:
  """Exports the run's latest checkpoint as a SavedModel (export_lib, as export.py) unless
  done; returns a digest."""
  checkpoint_dir = os.path.join(run_dir, 'checkpoints')
  export_dir = os.path.join(run_dir, 'savedmodel')
  stamp = {'stage': 'export', 'train': train_digest, 'batch_norm': FLAGS.batch_norm,
           'step': latest_checkpoint_step(checkpoint_dir)}
  if read_stamp(export_dir) == stamp and os.path.exists(os.path.join(export_dir,
                                                                     'saved_model.pb')):
    return digest(stamp)
  from vid2depth_indoor import export_lib  # pylint: disable=import-outside-toplevel
  tic = time.perf_counter()
  try:
    export_lib.export_checkpoint(checkpoint_dir, export_dir, batch_norm=FLAGS.batch_norm,
                                 overwrite=True, log=lambda message: None)
  except (export_lib.ExportError, config_lib.ConfigError) as e:
    raise ExperimentError(f'export of {checkpoint_dir}: {e}') from e
  finally:
    _release_models()
  write_stamp(export_dir, stamp)
  progress('export', f'{name}: {export_dir} (batch norm {FLAGS.batch_norm}) in '
           f'{time.perf_counter() - tic:.1f} s')
  return digest(stamp)


def _frames_digest(frames) -> str:
  return digest([f.timestamp for f in frames])


def run_depth(run_dir: str, export_digest: str, frames, progress: Progress,
              name: str) -> Tuple[str, str]:
  """The run's SavedModel alone on every test frame: `<timestamp>.npy` depth at model
  resolution in <run_dir>/test_depth (reused when done), as elwf_inference.py --filter=none.

  Frames are resized with format.resize_image (PIL bilinear, uint8). A flipped-trained run sees
  the mirrored image and its disparity is mirrored back (ensemble.run_member, flip_mode
  'mirror'), so every map is aligned with its image.

  Returns:
    (folder, digest).
  """
  out_dir = os.path.join(run_dir, 'test_depth')
  stamp = {'stage': 'depth', 'export': export_digest, 'frames': _frames_digest(frames),
           'batch_size': FLAGS.inference_batch_size}
  if read_stamp(out_dir) == stamp:
    return out_dir, digest(stamp)
  # pylint: disable=import-outside-toplevel
  import tensorflow as tf
  from vid2depth_indoor import ensemble
  from vid2depth_indoor import export_lib
  from vid2depth_indoor.data import format as format_lib
  # pylint: enable=import-outside-toplevel
  tic = time.perf_counter()
  if os.path.isdir(out_dir):
    shutil.rmtree(out_dir)
  os.makedirs(out_dir)
  try:
    member = ensemble.load_members([os.path.join(run_dir, 'savedmodel')])[0]
  except (export_lib.ExportError, ensemble.EnsembleError) as e:
    raise ExperimentError(f'{run_dir}/savedmodel: {e}') from e
  batch = max(1, FLAGS.inference_batch_size)
  try:
    for start in range(0, len(frames), batch):
      chunk = frames[start:start + batch]
      images = np.stack([format_lib.resize_image(f.load_rgb(), member.width, member.height)
                         for f in chunk])
      disparity = ensemble.run_member(member, tf.constant(images), 'mirror').numpy()[..., 0]
      for i, frame in enumerate(chunk):
        np.save(os.path.join(out_dir, f'{frame.timestamp}.npy'),
                (1.0 / disparity[i]).astype(np.float32))
  finally:
    del member
    _release_models()
  write_stamp(out_dir, stamp)
  progress('inference', f'{name}: {len(frames)} frames in {time.perf_counter() - tic:.1f} s')
  return out_dir, digest(stamp)


def write_method_predictions(method: Method, member_dirs: Sequence[str], frames, out_dir: str,
                             member_digests: Sequence[str]) -> bool:
  """ELWF (mean of the members' aligned disparities) + filter -> `<timestamp>.npy` depth maps.

  The members' depth maps (run_depth) are inverted back to disparity, averaged (the paper's ELWF
  averages disparity; member_normalization 'none') and filtered with ensemble.py's functions,
  exactly what elwf_inference.py computes in one graph.

  Returns:
    True if written, False if the folder already held this method's predictions.
  """
  stamp = {'stage': 'predictions', 'members': list(member_digests), 'filter': method.filter,
           'filter_size': method.filter_size, 'frames': _frames_digest(frames)}
  if read_stamp(out_dir) == stamp:
    return False
  import tensorflow as tf  # pylint: disable=import-outside-toplevel
  from vid2depth_indoor import ensemble  # pylint: disable=import-outside-toplevel
  if os.path.isdir(out_dir):
    shutil.rmtree(out_dir)
  os.makedirs(out_dir)
  batch = max(1, FLAGS.inference_batch_size)
  for start in range(0, len(frames), batch):
    chunk = frames[start:start + batch]
    disparities = []
    for member_dir in member_dirs:
      depth = np.stack([np.load(os.path.join(member_dir, f'{f.timestamp}.npy')) for f in chunk])
      disparities.append(tf.constant((1.0 / depth)[..., None].astype(np.float32)))
    combined = ensemble.average_disparities(disparities, 'none')
    combined = ensemble.apply_filter(combined, method.filter, method.filter_size)
    depth = (1.0 / combined).numpy()[..., 0]
    for i, frame in enumerate(chunk):
      np.save(os.path.join(out_dir, f'{frame.timestamp}.npy'), depth[i].astype(np.float32))
  write_stamp(out_dir, stamp)
  return True


# ----------------------------------------------------------------------------------------------
# Aggregation over seeds and the tables (pure functions; the tests call them directly).


@dataclasses.dataclass
class Aggregate:
  """One method's results over the seeds of one split.

  Attributes:
    key: method key.
    label: row name.
    values: {metric: [value per seed]} (NaN where a seed had no usable frame).
    frames_used: minimum over seeds of the frames evaluated.
    frames_skipped: maximum over seeds of the frames skipped.
  """
  key: str
  label: str
  values: Dict[str, List[float]]
  frames_used: int
  frames_skipped: int

  @property
  def seeds(self) -> int:
    return len(next(iter(self.values.values()), []))

  def mean(self, metric: str) -> float:
    v = np.asarray(self.values[metric], np.float64)
    return float(np.mean(v)) if v.size else float('nan')

  def std(self, metric: str) -> float:
    """Sample standard deviation over seeds (NaN for one seed)."""
    v = np.asarray(self.values[metric], np.float64)
    return float(np.std(v, ddof=1)) if v.size > 1 else float('nan')


def aggregate(key: str, label: str, summaries: Sequence) -> Aggregate:
  """DepthSummary objects (one per seed) -> Aggregate."""
  if not summaries:
    raise ValueError(f'{key}: no results to aggregate')
  values = {m: [float(s.errors.get(m, float('nan'))) for s in summaries] for m in METRIC_KEYS}
  return Aggregate(key, label, values, min(s.frames_used for s in summaries),
                   max(s.frames_skipped for s in summaries))


def format_cell(mean: float, std: float, digits: int = 3) -> str:
  """'0.912' for one seed, '0.912 ± 0.011' for several; '-' for NaN."""
  if not math.isfinite(mean):
    return '-'
  if not math.isfinite(std):
    return f'{mean:.{digits}f}'
  return f'{mean:.{digits}f} ± {std:.{digits}f}'


def paper_values(table: str, key: str, compare_filters: Sequence[Tuple[str, int]]
                 ) -> Dict[str, Optional[float]]:
  """The paper's numbers for a row of one of our tables ({} where the paper has none)."""
  if table == 'table1' and key in PAPER_TABLE1:
    return dict(zip(PAPER_KEYS, PAPER_TABLE1[key]))
  if table == 'table2' and key in PAPER_TABLE2:
    return dict(zip(PAPER_KEYS, PAPER_TABLE2[key]))
  if table == 'filters' and tuple(compare_filters) == PAPER_FILTER_FILTERS:
    names = ['vid2depth'] + [f'vid2depth_{k}{s}' for k, s in PAPER_FILTER_FILTERS]
    if key in names:
      i = names.index(key)
      return {f'rmse ({d})': values[i] for d, values in PAPER_FILTER_RMSE.items()}
  return {}


def paper_columns(table: str) -> List[Tuple[str, str]]:
  """(value key, column title) of the paper's numbers in one table."""
  if table == 'filters':
    return [(f'rmse ({d})', f'paper RMSE ({d})') for d in PAPER_FILTER_RMSE]
  source = 'TUM fr3' if table == 'table1' else 'X-tion'
  return [(k, f'paper {t} ({source})' if k == 'rmse' else f'paper {t}')
          for k, t in zip(PAPER_KEYS, ('RMSE', 'AbsRel', 'SqRel', 'd<1.25', 'd<1.25^2',
                                       'd<1.25^3'))]


def table_rows(table: str, aggregates: Sequence[Aggregate],
               compare_filters: Sequence[Tuple[str, int]]) -> Tuple[List[str], List[List[str]]]:
  """(columns, rows of cells) of one results table: ours, then the paper's numbers."""
  columns = ['Method'] + list(METRIC_TITLES) + ['frames used / skipped', 'seeds']
  extra = paper_columns(table)
  columns += [title for _, title in extra]
  rows = []
  for a in aggregates:
    paper = paper_values(table, a.key, compare_filters)
    row = [a.label] + [format_cell(a.mean(m), a.std(m)) for m in METRIC_KEYS]
    row += [f'{a.frames_used} / {a.frames_skipped}', str(a.seeds)]
    row += ['-' if paper.get(k) is None else f'{paper[k]:.3f}' for k, _ in extra]
    rows.append(row)
  return columns, rows


def csv_records(table: str, split: str, aggregates: Sequence[Aggregate],
                compare_filters: Sequence[Tuple[str, int]]) -> List[dict]:
  """One dict per row: means, stds, counts and the paper's numbers (empty where none)."""
  records = []
  for a in aggregates:
    record = {'table': table, 'split': split, 'method_key': a.key, 'method': a.label,
              'seeds': a.seeds, 'frames_used': a.frames_used, 'frames_skipped': a.frames_skipped}
    for m in METRIC_KEYS:
      record[f'{m}_mean'] = a.mean(m)
      record[f'{m}_std'] = a.std(m)
    paper = paper_values(table, a.key, compare_filters)
    for k, _ in paper_columns(table):
      record[f'paper_{k}'] = '' if paper.get(k) is None else paper[k]
    records.append(record)
  return records


def write_csv(path: str, records: Sequence[dict]) -> None:
  fields: List[str] = []
  for r in records:
    fields += [k for k in r if k not in fields]
  with open(path + '.tmp', 'w', newline='') as f:
    writer = csv.DictWriter(f, fieldnames=fields)
    writer.writeheader()
    writer.writerows(records)
  os.replace(path + '.tmp', path)


COMPARISONS = {
    # table: (from, to, what the difference measures)
    'table1': (('vid2depth', 'ours', 'the paper\'s loss vs vid2depth\'s (same weights)'),
               ('vid2depth', 'vid2depth_elwf', 'ELWF on vid2depth'),
               ('vid2depth_elwf', 'vid2depth_elwf_median', 'the median filter after ELWF'),
               ('ours', 'ours_elwf', 'ELWF on ours'),
               ('ours_elwf', 'ours_elwf_median', 'the median filter after ELWF'),
               ('ours_unflipped_ensemble', 'ours_elwf',
                'the flip itself: ELWF vs an ensemble of two unflipped models'),
               ('vid2depth_defaults', 'vid2depth', 'smoothness 0.15 vs vid2depth\'s 0.05')),
    'table2': (('vid2depth', 'ours', 'the paper\'s loss vs vid2depth\'s'),
               ('ours', 'ours_elwf_median', 'ELWF + median filter on ours')),
}


def comparison_notes(table: str, aggregates: Sequence[Aggregate],
                     metrics: Sequence[str] = ('rmse', 'abs_rel')) -> List[str]:
  """One line per comparison: the change of each metric and whether it is within one std.

  A change is 'within one std' when |mean_to - mean_from| <= the larger of the two rows'
  standard deviations over seeds; with one seed there is no spread to compare with.
  """
  by_key = {a.key: a for a in aggregates}
  pairs = list(COMPARISONS.get(table, ()))
  if table == 'filters':
    for base in ('vid2depth', 'ours'):
      for a in aggregates:
        if a.key.startswith(base + '_') and a.key != base and base in by_key:
          pairs.append((base, a.key, 'the filter alone'))
  lines = []
  single_seed = False
  for source, target, what in pairs:
    if source not in by_key or target not in by_key:
      continue
    a, b = by_key[source], by_key[target]
    several = a.seeds > 1 and b.seeds > 1
    single_seed = single_seed or not several
    parts = []
    for m in metrics:
      delta = b.mean(m) - a.mean(m)
      spread = max(a.std(m), b.std(m)) if several else float('nan')
      title = METRIC_TITLES[METRIC_KEYS.index(m)]
      if not math.isfinite(delta):
        parts.append(f'{title} n/a')
      elif math.isfinite(spread):
        verdict = 'WITHIN one std' if abs(delta) <= spread else 'beyond one std'
        parts.append(f'{title} {delta:+.3f} ({verdict}: std {spread:.3f})')
      else:
        parts.append(f'{title} {delta:+.3f}')
    lines.append(f'{b.label} vs {a.label} [{what}]: ' + '; '.join(parts))
  if single_seed:
    lines.insert(0, 'one seed: no spread to compare these differences with (the paper\'s are '
                 'about 0.01); rerun with --seeds=3 or more before reading them')
  return lines


# ----------------------------------------------------------------------------------------------
# Figures (matplotlib's object API, no global pyplot state; exact pixel sizes).


def bar_chart(path: str, aggregates: Sequence[Aggregate],
              compare_filters: Sequence[Tuple[str, int]], title: str) -> Tuple[int, int]:
  """The paper's filter figure: RMSE without / with each filter, per model, as grouped bars.

  Our vid2depth and ours models are the bars (with one-std error bars for several seeds); the
  paper's published RMSE of vid2depth on TUM fr3 and X-tion are marked beside them when the
  filters are the paper's. Returns the PNG's (width, height): CHART_SIZE_PX.
  """
  from matplotlib.figure import Figure  # pylint: disable=import-outside-toplevel
  by_key = {a.key: a for a in aggregates}
  categories = ['none'] + [filter_label(k, s) for k, s in compare_filters]
  suffixes = [''] + [f'_{k}{s}' for k, s in compare_filters]
  width_px, height_px = CHART_SIZE_PX
  fig = Figure(figsize=(width_px / 100.0, height_px / 100.0), dpi=100)
  ax = fig.add_axes([0.08, 0.12, 0.90, 0.76])
  x = np.arange(len(categories), dtype=np.float64)
  series = [(name, label) for name, label in (('vid2depth', 'vid2depth (trained here)'),
                                              ('ours', 'Ours (trained here)'))
            if name in by_key]
  bar_width = 0.8 / max(1, len(series) + 1)
  top = 0.0
  for i, (name, label) in enumerate(series):
    means = [by_key[name + s].mean('rmse') if name + s in by_key else float('nan')
             for s in suffixes]
    stds = [by_key[name + s].std('rmse') if name + s in by_key else float('nan')
            for s in suffixes]
    errors = [s if math.isfinite(s) else 0.0 for s in stds]
    positions = x + (i - (len(series) - 1) / 2.0) * bar_width
    bars = ax.bar(positions, means, bar_width, yerr=errors if any(errors) else None,
                  capsize=3, label=label)
    ax.bar_label(bars, labels=[f'{m:.3f}' if math.isfinite(m) else '' for m in means],
                 fontsize=7, padding=2)
    top = max([top] + [m + e for m, e in zip(means, errors) if math.isfinite(m)])
  if tuple(compare_filters) == PAPER_FILTER_FILTERS:
    for (dataset, values), marker in zip(PAPER_FILTER_RMSE.items(), ('o', 's')):
      ax.plot(x, values, linestyle=':', marker=marker, color='0.35' if marker == 's' else 'k',
              label=f'paper: vid2depth on {dataset} (other data)')
      top = max([top] + list(values))
  ax.set_xticks(x)
  ax.set_xticklabels([f'({chr(97 + i)}) {c}' for i, c in enumerate(categories)])
  ax.set_ylabel('RMSE [m]')
  ax.set_ylim(0.0, top * 1.25 if top > 0 else 1.0)
  ax.legend(fontsize=7, loc='upper right')
  fig.suptitle(title, fontsize=9)
  fig.savefig(path, dpi=100)
  return width_px, height_px


def subsample(frames: Sequence, count: int) -> List:
  """At most `count` frames, evenly spread over the list (0: all of them)."""
  if count <= 0 or len(frames) <= count:
    return list(frames)
  idx = np.unique(np.linspace(0, len(frames) - 1, count).round().astype(int))
  return [frames[i] for i in idx]


# ----------------------------------------------------------------------------------------------
# The whole experiment.


TABLE_TITLES = {
    'table1': 'Table 1: depth on {dataset} ({split} split), paper\'s Table 1 (TUM fr3) beside it',
    'table2': 'Table 2: depth on {dataset} ({split} split), paper\'s Table 2 (X-tion) beside it',
    'filters': 'Filters on single models ({dataset}, {split} split), paper\'s filter figure '
               '(vid2depth) beside it',
}


def settings_lines(run_configs: Mapping[str, Optional[dict]], num_seeds: int,
                   splits: Sequence[str], eval_config: config_lib.EvalConfig) -> List[str]:
  """What was run, read back from the checkpoints' config.json (not from our flags)."""
  lines = [f'- dataset: {FLAGS.dataset_name} {FLAGS.dataset_dir}; test splits: '
           f'{", ".join(splits)}; sample_every {FLAGS.sample_every}',
           f'- seeds: {num_seeds} (train.py --seed={FLAGS.base_seed}..'
           f'{FLAGS.base_seed + num_seeds - 1}; the control\'s second model + '
           f'{CONTROL_SEED_OFFSET}); mean ± sample std over seeds',
           f'- evaluation: exported SavedModels with batch norm in **{FLAGS.batch_norm}** mode'
           + (' (moving averages; export\'s default)' if FLAGS.batch_norm == 'inference' else
              ' (statistics of each batch of '
              f'{FLAGS.inference_batch_size} frames, as vid2depth\'s own inference)') +
           f'; depth range {eval_config.min_depth}-{eval_config.max_depth} m '
           f'({eval_config.dataset}); {eval_config.scaling} scaling; metrics per frame, '
           'averaged over frames; the constant-depth row is the median-scaled baseline',
           f'- ELWF: mean of the unflipped and the flipped-trained model\'s disparities (the '
           f'flipped one sees the mirrored image, mirrored back); filters on the averaged '
           'disparity at model resolution']
  for key, cfg in run_configs.items():
    if not cfg:
      continue
    d, lo, tr = cfg['data'], cfg['loss'], cfg['train']
    lines.append(f'- run {key}: loss_mode {lo["loss_mode"]}, flip_images {d["flip_images"]}, '
                 f'weights reconstr {lo["reconstr_weight"]} ssim {lo["ssim_weight"]} smooth '
                 f'{lo["smooth_weight"]} icp {lo["icp_weight"]}; {d["img_width"]}x'
                 f'{d["img_height"]}, batch {d["batch_size"]}, precision '
                 f'{cfg["model"]["precision"]}, train_steps {tr["train_steps"]}, lr '
                 f'{tr["learning_rate"]}, recalibrate_bn_steps {tr["recalibrate_bn_steps"]}')
  return lines


def experiment(progress: Progress) -> None:
  """Runs every stage and writes the outputs (see the module docstring)."""
  # pylint: disable=import-outside-toplevel
  from vid2depth_indoor.evaluation import depth as depth_eval
  from vid2depth_indoor.evaluation import rgbd
  from vid2depth_indoor.evaluation import tables as tables_lib
  # pylint: enable=import-outside-toplevel

  elwf_filter = parse_filter(FLAGS.elwf_filter)
  compare_filters = [parse_filter(f) for f in FLAGS.compare_filters]
  methods_by_table = plan_methods(FLAGS.tables, elwf_filter, compare_filters)
  methods = unique_methods(methods_by_table)
  runs = runs_needed(methods)
  seeds = [FLAGS.base_seed + k for k in range(FLAGS.seeds)]
  splits = list(dict.fromkeys(FLAGS.test_splits))
  eval_config = config_lib.EvalConfig.for_dataset(FLAGS.eval_dataset, scaling=FLAGS.scaling,
                                                  depth_scale=FLAGS.depth_scale)
  progress('plan', f'{len(splits)} split(s) x {len(seeds)} seed(s) x {len(runs)} runs '
           f'({", ".join(r.key for r in runs)}); {len(methods)} methods; tables '
           f'{", ".join(methods_by_table)}')
  if FLAGS.dry_run:
    for split in splits:
      data_dir = os.path.join(FLAGS.output_dir, 'data', split)
      print('  ' + ' '.join([sys.executable, GEN_DATA_PROGRAM] + gen_data_args(split, data_dir)))
      for seed in seeds:
        for run in runs:
          run_dir = os.path.join(FLAGS.output_dir, 'runs', split, f'seed{seed}', run.key)
          print('  ' + ' '.join(train_command(run, data_dir, os.path.join(run_dir,
                                                                          'checkpoints'), seed)))
    for table, rows in methods_by_table.items():
      print(f'  {table}: ' + '; '.join(f'{m.label} = {"+".join(m.members)}'
                                       + (f' {m.filter} {m.filter_size}'
                                          if m.filter != 'none' else '') for m in rows))
    return

  startup.import_tensorflow()  # For the export and inference stages, without Keras' extras.
  os.makedirs(FLAGS.output_dir, exist_ok=True)
  markdown = ['# Paper experiments', '']
  text = []
  all_records, run_records = [], []
  run_configs: Dict[str, Optional[dict]] = {}
  for split in splits:
    data_dir, data_digest = generate_data(split, progress)
    test_list = os.path.join(data_dir, 'test.txt')
    try:
      _, frames = rgbd.load_test_frames(test_list)
    except rgbd.FormatError as e:
      raise ExperimentError(str(e)) from e
    if not frames:
      raise ExperimentError(f'{data_dir}/test.txt has no test frames; use a longer sequence')
    all_frames = len(frames)
    frames = subsample(frames, FLAGS.max_test_frames)
    if len(frames) < all_frames:
      progress('plan', f'{split}: evaluating {len(frames)} of the {all_frames} test frames, '
               'evenly spread (--max_test_frames)')
    summaries: Dict[str, List] = {m.key: [] for m in methods}
    baseline = None
    # Every training first (train.py subprocesses), then the TensorFlow stages in this process.
    train_digests = {}
    for seed in seeds:
      for run in runs:
        run_dir = os.path.join(FLAGS.output_dir, 'runs', split, f'seed{seed}', run.key)
        train_digests[seed, run.key] = train_run(run, data_dir, data_digest, run_dir, seed,
                                                 progress)
        run_configs.setdefault(run.key, read_run_config(run_dir))
    for seed in seeds:
      seed_dir = os.path.join(FLAGS.output_dir, 'runs', split, f'seed{seed}')
      member_digests, depth_dirs = {}, {}
      for run in runs:
        run_dir = os.path.join(seed_dir, run.key)
        name = f'{split}/seed{seed}/{run.key}'
        export_digest = export_run(run_dir, train_digests[seed, run.key], progress, name)
        depth_dirs[run.key], member_digests[run.key] = run_depth(
            run_dir, export_digest, frames, progress, name)
      tic = time.perf_counter()
      sources = {}
      written = 0
      for method in methods:
        out_dir = os.path.join(seed_dir, 'predictions', method.key)
        written += write_method_predictions(method, [depth_dirs[k] for k in method.members],
                                            frames, out_dir,
                                            [member_digests[k] for k in method.members])
        sources[method.key] = out_dir
      progress('ELWF/filters', f'{split}/seed{seed}: {written} of {len(methods)} prediction '
               f'sets written ({len(frames)} frames each) in {time.perf_counter() - tic:.1f} s')
      tic = time.perf_counter()
      seed_summaries, rows = depth_eval.evaluate_methods(frames, sources, eval_config,
                                                         include_baseline=baseline is None)
      if baseline is None:
        baseline = seed_summaries.pop(0)
      depth_eval.write_frame_csv(os.path.join(seed_dir, 'frames.csv'), rows)
      for s in seed_summaries:
        summaries[s.method].append(s)
        run_records.append(dict({'split': split, 'seed': seed, 'method_key': s.method,
                                 'frames_used': s.frames_used,
                                 'frames_skipped': s.frames_skipped},
                                **{m: s.errors.get(m, float('nan')) for m in METRIC_KEYS}))
      progress('evaluate', f'{split}/seed{seed}: {len(sources)} methods + baseline on '
               f'{len(frames)} frames in {time.perf_counter() - tic:.1f} s')

    labels = {m.key: m.label for m in methods}
    aggregates = {key: aggregate(key, labels[key], s) for key, s in summaries.items()}
    baseline_aggregate = aggregate(BASELINE_KEY, depth_eval.CONSTANT_BASELINE_NAME, [baseline])
    dataset_name = os.path.basename(os.path.normpath(FLAGS.dataset_dir))
    for table, table_methods in methods_by_table.items():
      rows_aggr = [aggregates[m.key] for m in table_methods]
      if table != 'filters':
        rows_aggr.append(baseline_aggregate)
      title = TABLE_TITLES[table].format(dataset=dataset_name, split=split) + (
          f'; {len(frames)} of {all_frames} test frames' if len(frames) < all_frames else '')
      columns, cells = table_rows(table, rows_aggr, compare_filters)
      notes = comparison_notes(table, rows_aggr)
      md = tables_lib.format_table(columns, cells, markdown=True, title=title)
      txt = tables_lib.format_table(columns, cells, markdown=False, title=title)
      note_md = '\n'.join(f'- {n}' for n in notes)
      base = os.path.join(FLAGS.output_dir, f'{table}_{split}')
      with open(base + '.md', 'w') as f:
        f.write(md + '\n\n' + note_md + '\n\n' + PAPER_NOTE + '\n')
      records = csv_records(table, split, rows_aggr, compare_filters)
      write_csv(base + '.csv', records)
      all_records += records
      markdown += [md, '', note_md, '']
      text += [txt, ''] + [f'  * {n}' for n in notes] + ['']
      if table == 'filters':
        chart = bar_chart(base + '.png', rows_aggr, compare_filters,
                          f'RMSE with filters, {dataset_name} ({split} split, {len(seeds)} '
                          f'seed{"s" if len(seeds) > 1 else ""})')
        markdown += [f'![filter comparison]({os.path.basename(base)}.png)', '']
        text += [f'bar chart: {base}.png ({chart[0]}x{chart[1]})', '']
    grid_methods = [m for m in unique_methods({t: r for t, r in methods_by_table.items()
                                               if t != 'filters'})] or \
        [m for m in methods if m.filter == 'none']
    examples = pick_examples(frames, FLAGS.num_examples)
    if examples:
      seed_dir = os.path.join(FLAGS.output_dir, 'runs', split, f'seed{seeds[0]}')
      grid_path = os.path.join(FLAGS.output_dir, f'examples_{split}.png')
      size = example_grid(grid_path, examples,
                          [(m.label, os.path.join(seed_dir, 'predictions', m.key))
                           for m in grid_methods],
                          FLAGS.img_height, FLAGS.img_width, FLAGS.depth_scale,
                          eval_config.min_depth, eval_config.max_depth)
      markdown += [f'![examples]({os.path.basename(grid_path)})', '']
      text += [f'example grid: {grid_path} ({size[0]}x{size[1]}; seed {seeds[0]})', '']
    else:
      text += [f'no example grid for {split}: no test frame has ground-truth depth', '']

  settings = settings_lines(run_configs, len(seeds), splits, eval_config)
  markdown += ['## Settings', ''] + settings + ['', PAPER_NOTE, '']
  write_csv(os.path.join(FLAGS.output_dir, 'results.csv'), all_records)
  write_csv(os.path.join(FLAGS.output_dir, 'runs.csv'), run_records)
  with open(os.path.join(FLAGS.output_dir, 'results.md'), 'w') as f:
    f.write('\n'.join(markdown))
  print('\n' + '\n'.join(text))
  print('\n'.join(settings))
  print(PAPER_NOTE)
  progress('done', f'results in {FLAGS.output_dir}/results.md (tables *.md/*.csv, charts '
           '*.png, every seed in runs.csv)')


def check_flags() -> None:
  if not FLAGS.dataset_dir:
    raise ExperimentError('--dataset_dir is required (a TUM sequence folder or a video)')
  if not os.path.exists(FLAGS.dataset_dir):
    raise ExperimentError(f'--dataset_dir={FLAGS.dataset_dir}: no such file or folder')
  if not FLAGS.output_dir:
    raise ExperimentError('--output_dir is required (where data, runs and tables go)')
  if FLAGS.seeds < 1:
    raise ExperimentError(f'--seeds={FLAGS.seeds} must be at least 1')
  bad = sorted(set(FLAGS.test_splits) - set(config_lib.TEST_SPLITS))
  if bad or not FLAGS.test_splits:
    raise ExperimentError(f'--test_splits={",".join(FLAGS.test_splits)}: choose from '
                          f'{", ".join(config_lib.TEST_SPLITS)}')
  for name in ('paper_flagfile', 'vid2depth_flagfile'):
    if not os.path.exists(FLAGS[name].value):
      raise ExperimentError(f'--{name}={FLAGS[name].value}: no such flagfile')
  try:
    config_lib.check_image_size(FLAGS.img_height, FLAGS.img_width)
  except config_lib.ConfigError as e:
    raise ExperimentError(str(e)) from e
  FLAGS.dataset_dir = os.path.abspath(FLAGS.dataset_dir)
  FLAGS.output_dir = os.path.abspath(FLAGS.output_dir)


def main(argv):
  if len(argv) > 1:
    sys.stderr.write(f'error: unexpected arguments {argv[1:]}; flags look like --name=value\n')
    sys.exit(1)
  progress = Progress()
  # TensorFlow's saver logs every file it writes through absl; our progress lines say enough.
  logging.set_verbosity(logging.WARNING)
  try:
    check_flags()
    experiment(progress)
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
