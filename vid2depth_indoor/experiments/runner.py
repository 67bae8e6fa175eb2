"""The stages of the paper's experiments and the whole run (see scripts/paper_experiments.py).

Stages, per test split and seed:
  1. gen_data/gen_data.py          -> <output_dir>/data/<split>/ (train.txt, test.txt, strips)
  2. vid2depth_indoor/train.py     -> <output_dir>/runs/<split>/seed<S>/<run>/checkpoints/
  3. export (export_lib, as export.py) -> .../<run>/savedmodel/
  4. each run's SavedModel alone on the test frames -> .../<run>/test_depth/; then ELWF and the
     filters with ensemble.py's own functions -> .../seed<S>/predictions/<method>/<timestamp>.npy
  5. evaluation (evaluation/depth.py), mean and std over seeds, tables, verdicts.
Every stage is skipped when its outputs exist with the same settings (a stamp file beside them),
so rerunning the same command continues where it stopped; changed settings over an existing
checkpoint are an error, not a silent retrain.
"""

import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import time
from typing import Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from vid2depth_indoor import config as config_lib
from vid2depth_indoor import startup
from vid2depth_indoor.evaluation.figures import example_grid, pick_examples
from vid2depth_indoor.experiments import plan as plan_lib
from vid2depth_indoor.experiments import results as results_lib
from vid2depth_indoor.experiments import verdicts as verdicts_lib
from vid2depth_indoor.experiments.plan import ExperimentError, ExperimentSettings, Method, Run

STAMP_NAME = '.paper_experiments.json'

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
                               text=True, env=env, cwd=plan_lib.REPO_ROOT)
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
# Stage 1: gen_data; stage 2: training.


def generate_data(settings: ExperimentSettings, split: str,
                  progress: Progress) -> Tuple[str, str]:
  """Runs gen_data for one split unless done; returns (data_dir, stamp digest)."""
  data_dir = plan_lib.data_dir_of(settings, split)
  args = plan_lib.gen_data_args(settings, split, data_dir)
  stamp = {'stage': 'gen_data', 'args': portable(settings, args)}
  if read_stamp(data_dir) == stamp and os.path.exists(os.path.join(data_dir, 'test.txt')):
    progress('gen_data', f'{split}: reusing {data_dir}')
    return data_dir, digest(stamp)
  tic = time.perf_counter()
  progress('gen_data', f'{split}: {settings.dataset_dir} -> {data_dir}')
  # Its stamp differs, so this split is redone: --overwrite lets gen_data delete its own earlier
  # output there (without it a data_dir of other settings is refused), not in the stamp.
  run_program([sys.executable, plan_lib.GEN_DATA_PROGRAM] + args + ['--overwrite'],
              os.path.join(data_dir, 'gen_data.log'), progress, 'gen_data', echo=('gen_data:',))
  write_stamp(data_dir, stamp)
  progress('gen_data', f'{split}: done in {time.perf_counter() - tic:.1f} s')
  return data_dir, digest(stamp)


def portable(settings: ExperimentSettings, args: Sequence[str]) -> List[str]:
  """Arguments with --output_dir and --dataset_dir replaced by placeholders, for the stamps, so
  that a moved output folder (or sequence) is still recognised."""
  out = []
  for arg in args:
    arg = arg.replace(settings.output_dir, '<output_dir>').replace(settings.dataset_dir,
                                                                   '<dataset>')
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


def train_run(settings: ExperimentSettings, run: Run, data_dir: str, data_digest: str,
              run_dir: str, seed: int, progress: Progress) -> str:
  """Trains one run unless its stamp says it finished with these settings; returns a digest."""
  checkpoint_dir = os.path.join(run_dir, 'checkpoints')
  command = plan_lib.train_command(settings, run, data_dir, checkpoint_dir, seed)
  stamp = {'stage': 'train', 'data': data_digest, 'command': portable(settings, command[1:])}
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


def export_run(settings: ExperimentSettings, run_dir: str, train_digest: str,
               progress: Progress, name: str) -> str:
  """Exports the run's latest checkpoint as a SavedModel (export_lib, as export.py) unless
  done; returns a digest."""
  checkpoint_dir = os.path.join(run_dir, 'checkpoints')
  export_dir = os.path.join(run_dir, 'savedmodel')
  stamp = {'stage': 'export', 'train': train_digest, 'batch_norm': settings.batch_norm,
           'step': latest_checkpoint_step(checkpoint_dir)}
  if read_stamp(export_dir) == stamp and os.path.exists(os.path.join(export_dir,
                                                                     'saved_model.pb')):
    return digest(stamp)
  from vid2depth_indoor import export_lib  # pylint: disable=import-outside-toplevel
  tic = time.perf_counter()
  try:
    export_lib.export_checkpoint(checkpoint_dir, export_dir, batch_norm=settings.batch_norm,
                                 overwrite=True, log=lambda message: None)
  except (export_lib.ExportError, config_lib.ConfigError) as e:
    raise ExperimentError(f'export of {checkpoint_dir}: {e}') from e
  finally:
    _release_models()
  write_stamp(export_dir, stamp)
  progress('export', f'{name}: {export_dir} (batch norm {settings.batch_norm}) in '
           f'{time.perf_counter() - tic:.1f} s')
  return digest(stamp)


def _frames_digest(frames) -> str:
  return digest([f.timestamp for f in frames])


def run_depth(settings: ExperimentSettings, run_dir: str, export_digest: str, frames,
              progress: Progress, name: str) -> Tuple[str, str]:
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
           'batch_size': settings.inference_batch_size}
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
  batch = max(1, settings.inference_batch_size)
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
                             member_digests: Sequence[str], batch_size: int) -> bool:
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
  batch = max(1, batch_size)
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
# The whole experiment.


TABLE_TITLES = {
    'table1': 'Table 1: depth on {dataset} ({split} split), paper\'s Table 1 (TUM fr3) beside it',
    'table2': 'Table 2: depth on {dataset} ({split} split), paper\'s Table 2 (X-tion) beside it',
    'filters': 'Filters on single models ({dataset}, {split} split), paper\'s filter figure '
               '(vid2depth) beside it',
    'filters_after_elwf': 'Filters after ELWF ({dataset}, {split} split); the paper\'s filter '
                          'figure (vid2depth alone) is quoted in the verdicts',
}


def settings_lines(settings: ExperimentSettings, run_configs: Mapping[str, Optional[dict]],
                   eval_config: config_lib.EvalConfig) -> List[str]:
  """What was run, read back from the checkpoints' config.json (not from the settings)."""
  sample = (f'sample_every {settings.sample_every}' if settings.scale == 'paper' else
            f'the recipe\'s gen_data flags ({settings.recipe.gen_data_flagfile})')
  per_split = '; '.join(f'{split}: {len(settings.seeds_for(split))}'
                        for split in settings.test_splits)
  lines = [f'- dataset: {settings.dataset_name} {settings.dataset_dir}; test splits: '
           f'{", ".join(settings.test_splits)}; {sample}',
           f'- scale: {settings.scale}' + (
               f' (train.py flags read from {settings.recipe.train_flagfile}; the runs replace '
               'only --loss_mode, the flip, the seed, the folders and --train_steps when given)'
               if settings.scale == 'cpu' else ' (the paper\'s flagfiles)'),
           f'- seeds: train.py --seed={",".join(map(str, settings.seeds))} (per split: '
           f'{per_split}; the control\'s second model + {plan_lib.CONTROL_SEED_OFFSET}); '
           'mean ± sample std over seeds; every seed\'s numbers in runs.csv',
           f'- evaluation: exported SavedModels with batch norm in **{settings.batch_norm}** mode'
           + (' (moving averages; export\'s default)' if settings.batch_norm == 'inference' else
              ' (statistics of each batch of '
              f'{settings.inference_batch_size} frames, as vid2depth\'s own inference)') +
           f'; depth range {eval_config.min_depth}-{eval_config.max_depth} m '
           f'({eval_config.dataset}); {eval_config.scaling} scaling; metrics per frame, '
           'averaged over frames; the constant-depth row is the median-scaled baseline',
           '- ELWF: mean of the unflipped and the flipped-trained model\'s disparities (the '
           'flipped one sees the mirrored image, mirrored back); filters on the averaged '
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


def _test_frames(data_dir: str):
  from vid2depth_indoor.evaluation import rgbd  # pylint: disable=import-outside-toplevel
  try:
    _, frames = rgbd.load_test_frames(os.path.join(data_dir, 'test.txt'))
  except rgbd.FormatError as e:
    raise ExperimentError(str(e)) from e
  if not frames:
    raise ExperimentError(f'{data_dir}/test.txt has no test frames; use a longer sequence')
  seen = set()
  for f in frames:
    if f.timestamp in seen:  # Predictions are <timestamp>.npy: one file per frame.
      raise ExperimentError(f'{data_dir}/test.txt: timestamp {f.timestamp} occurs twice (two '
                            'sequences with the same timestamps cannot be evaluated together)')
    seen.add(f.timestamp)
  return frames


def experiment(settings: ExperimentSettings, progress: Progress) -> None:
  """Runs every stage and writes the outputs (see the module docstring)."""
  # pylint: disable=import-outside-toplevel
  from vid2depth_indoor.evaluation import depth as depth_eval
  from vid2depth_indoor.evaluation import tables as tables_lib
  # pylint: enable=import-outside-toplevel

  compare_filters = list(settings.compare_filters)
  methods_by_table = plan_lib.plan_methods(settings.tables, settings.elwf_filter,
                                           compare_filters, settings.scale)
  methods = plan_lib.unique_methods(methods_by_table)
  runs = plan_lib.runs_needed(methods)
  splits = list(settings.test_splits)
  eval_config = config_lib.EvalConfig.for_dataset(settings.eval_dataset,
                                                  scaling=settings.scaling,
                                                  depth_scale=settings.depth_scale)
  bases = plan_lib.filter_bases(settings.scale)
  progress('plan', f'{len(splits)} split(s) x {len(settings.seeds)} seed(s) x {len(runs)} runs '
           f'({", ".join(r.key for r in runs)}); {len(methods)} methods; tables '
           f'{", ".join(methods_by_table)}; scale {settings.scale}')
  if settings.dry_run:
    print('\n'.join(plan_lib.plan_lines(settings)))
    return

  startup.import_tensorflow()  # For the export and inference stages, without Keras' extras.
  os.makedirs(settings.output_dir, exist_ok=True)
  markdown = ['# Paper experiments', '']
  text = []
  all_records, run_records = [], []
  run_configs: Dict[str, Optional[dict]] = {}
  test_frame_counts: Dict[str, int] = {}
  for split in splits:
    seeds = settings.seeds_for(split)
    data_dir, data_digest = generate_data(settings, split, progress)
    frames = _test_frames(data_dir)
    all_frames = len(frames)
    frames = results_lib.subsample(frames, settings.max_test_frames)
    test_frame_counts[split] = len(frames)
    if len(frames) < all_frames:
      progress('plan', f'{split}: evaluating {len(frames)} of the {all_frames} test frames, '
               'evenly spread (--max_test_frames)')
    summaries: Dict[str, List] = {m.key: [] for m in methods}
    baseline = None
    # Every training first (train.py subprocesses), then the TensorFlow stages in this process.
    train_digests = {}
    for seed in seeds:
      for run in runs:
        run_dir = plan_lib.run_dir_of(settings, split, seed, run.key)
        train_digests[seed, run.key] = train_run(settings, run, data_dir, data_digest, run_dir,
                                                 seed, progress)
        run_configs.setdefault(run.key, read_run_config(run_dir))
    for seed in seeds:
      seed_dir = os.path.dirname(plan_lib.run_dir_of(settings, split, seed, 'x'))
      member_digests, depth_dirs = {}, {}
      for run in runs:
        run_dir = os.path.join(seed_dir, run.key)
        name = f'{split}/seed{seed}/{run.key}'
        export_digest = export_run(settings, run_dir, train_digests[seed, run.key], progress,
                                   name)
        depth_dirs[run.key], member_digests[run.key] = run_depth(
            settings, run_dir, export_digest, frames, progress, name)
      tic = time.perf_counter()
      sources = {}
      written = 0
      for method in methods:
        out_dir = os.path.join(seed_dir, 'predictions', method.key)
        written += write_method_predictions(method, [depth_dirs[k] for k in method.members],
                                            frames, out_dir,
                                            [member_digests[k] for k in method.members],
                                            settings.inference_batch_size)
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
                                **{m: s.errors.get(m, float('nan'))
                                   for m in results_lib.METRIC_KEYS}))
      progress('evaluate', f'{split}/seed{seed}: {len(sources)} methods + baseline on '
               f'{len(frames)} frames in {time.perf_counter() - tic:.1f} s')

    labels = {m.key: m.label for m in methods}
    aggregates = {key: results_lib.aggregate(key, labels[key], s, seeds)
                  for key, s in summaries.items()}
    baseline_aggregate = results_lib.aggregate(plan_lib.BASELINE_KEY,
                                               depth_eval.CONSTANT_BASELINE_NAME, [baseline])
    dataset_name = settings.dataset_label
    for table, table_methods in methods_by_table.items():
      rows_aggr = [aggregates[m.key] for m in table_methods]
      if table != 'filters':
        rows_aggr.append(baseline_aggregate)
      title = TABLE_TITLES[table].format(dataset=dataset_name, split=split) + (
          f'; {len(frames)} of {all_frames} test frames' if len(frames) < all_frames else '')
      if table == 'filters' and settings.scale == 'cpu':
        title = TABLE_TITLES['filters_after_elwf'].format(dataset=dataset_name, split=split) + (
            f'; {len(frames)} of {all_frames} test frames' if len(frames) < all_frames else '')
      columns, cells = results_lib.table_rows(table, rows_aggr, compare_filters)
      notes = results_lib.comparison_notes(table, rows_aggr, filter_bases=bases)
      md = tables_lib.format_table(columns, cells, markdown=True, title=title)
      txt = tables_lib.format_table(columns, cells, markdown=False, title=title)
      note_md = '\n'.join(f'- {n}' for n in notes)
      base = os.path.join(settings.output_dir, f'{table}_{split}')
      with open(base + '.md', 'w') as f:
        f.write(md + '\n\n' + note_md + '\n\n' + results_lib.PAPER_NOTE + '\n')
      records = results_lib.csv_records(table, split, rows_aggr, compare_filters)
      results_lib.write_csv(base + '.csv', records)
      all_records += records
      markdown += [md, '', note_md, '']
      text += [txt, ''] + [f'  * {n}' for n in notes] + ['']
      if table == 'filters':
        chart = results_lib.bar_chart(
            base + '.png', rows_aggr, compare_filters,
            f'RMSE with filters, {dataset_name} ({split} split, {len(seeds)} '
            f'seed{"s" if len(seeds) > 1 else ""})', bases=bases)
        markdown += [f'![filter comparison]({os.path.basename(base)}.png)', '']
        text += [f'bar chart: {base}.png ({chart[0]}x{chart[1]})', '']
    judged = verdicts_lib.judge(aggregates, compare_filters, settings.scale)
    if any(r.results for r in judged):
      markdown += verdicts_lib.markdown_lines(
          judged, f'Verdicts on the paper\'s claims ({dataset_name}, {split} split, '
          f'{len(seeds)} seed{"s" if len(seeds) > 1 else ""})')
      text += [f'verdicts ({split} split, {len(seeds)} seeds):'] + [
          '  ' + line for line in verdicts_lib.text_lines(judged)] + ['']
    grid_methods = [m for m in plan_lib.unique_methods(
        {t: r for t, r in methods_by_table.items() if t != 'filters'})] or \
        [m for m in methods if m.filter == 'none']
    examples = pick_examples(frames, settings.num_examples)
    if examples:
      seed_dir = os.path.dirname(plan_lib.run_dir_of(settings, split, seeds[0], 'x'))
      grid_path = os.path.join(settings.output_dir, f'examples_{split}.png')
      size = example_grid(grid_path, examples,
                          [(m.label, os.path.join(seed_dir, 'predictions', m.key))
                           for m in grid_methods],
                          settings.img_height, settings.img_width, settings.depth_scale,
                          eval_config.min_depth, eval_config.max_depth)
      markdown += [f'![examples]({os.path.basename(grid_path)})', '']
      text += [f'example grid: {grid_path} ({size[0]}x{size[1]}; seed {seeds[0]})', '']
    else:
      text += [f'no example grid for {split}: no test frame has ground-truth depth', '']

  settings_text = settings_lines(settings, run_configs, eval_config)
  ours_config = next((c for k, c in run_configs.items() if c and k == 'ours'), None) or \
      next((c for c in run_configs.values() if c), None)
  markdown += ['## Settings', ''] + settings_text + ['']
  markdown += ['## What differs from the paper\'s setting', ''] + verdicts_lib.setting_lines(
      settings, ours_config, test_frame_counts) + ['', results_lib.PAPER_NOTE, '']
  results_lib.write_csv(os.path.join(settings.output_dir, 'results.csv'), all_records)
  results_lib.write_csv(os.path.join(settings.output_dir, 'runs.csv'), run_records)
  with open(os.path.join(settings.output_dir, 'results.md'), 'w') as f:
    f.write('\n'.join(markdown))
  print('\n' + '\n'.join(text))
  print('\n'.join(settings_text))
  print(results_lib.PAPER_NOTE)
  progress('done', f'results in {settings.output_dir}/results.md (tables *.md/*.csv, charts '
           '*.png, verdicts, every seed in runs.csv)')
