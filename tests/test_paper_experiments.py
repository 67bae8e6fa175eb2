"""scripts/paper_experiments.py: its pure parts in-process, the whole program end to end.

The end-to-end tests run the program as a subprocess with tiny settings (64x32, 2 training
steps, no 3D loss) on the synthetic sequence and on the shared 7-Scenes frames, then check that
every table, the bar chart and the example grid exist and are well formed.
"""

import csv
import importlib.util
import math
import os
import pathlib
import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest
from PIL import Image

from tests.conftest import REPO_ROOT, SEVEN_SCENES_INTRINSICS, require_op_library

SCRIPT = REPO_ROOT / 'scripts' / 'paper_experiments.py'
# Zero training steps: train.py still parses every flag, builds both networks and writes the
# checkpoint and config.json that the rest reads, without the minute-long trace of the train
# step (x 6 runs); the training loop itself is tests/test_train.py's. Export, inference, ELWF,
# filters, evaluation, tables and figures run for real.
TINY = ['--img_height=32', '--img_width=64', '--train_steps=0', '--icp_weight=0',
        '--batch_size=2', '--num_examples=2']


@pytest.fixture(scope='module')
def pe():
  """The script as a module (its flags are defined only when it runs as a program)."""
  spec = importlib.util.spec_from_file_location('paper_experiments_under_test', SCRIPT)
  module = importlib.util.module_from_spec(spec)
  sys.modules[spec.name] = module
  spec.loader.exec_module(module)
  yield module
  del sys.modules[spec.name]


def summary(errors, used=10, skipped=0):
  return SimpleNamespace(errors=errors, frames_used=used, frames_skipped=skipped)


def metrics(rmse, abs_rel=0.2):
  return dict(rmse=rmse, abs_rel=abs_rel, sq_rel=0.1, rmse_log=0.3, a1=0.7, a2=0.9, a3=0.95)


# ----------------------------------------------------------------------------------------------
# The plan.


def test_plan_rows_and_runs(pe):
  tables = pe.plan_methods(pe.TABLES, ('median', 35), pe.PAPER_FILTER_FILTERS)
  assert [m.key for m in tables['table1']] == [
      'vid2depth', 'vid2depth_elwf', 'vid2depth_elwf_median', 'ours', 'ours_elwf',
      'ours_elwf_median', 'vid2depth_defaults', 'ours_unflipped_ensemble']
  assert [m.key for m in tables['table2']] == ['vid2depth', 'ours', 'ours_elwf_median']
  assert [m.key for m in tables['filters']] == [
      'vid2depth', 'vid2depth_max15', 'vid2depth_median35', 'vid2depth_median55',
      'ours', 'ours_max15', 'ours_median35', 'ours_median55']
  by_key = {m.key: m for m in pe.unique_methods(tables)}
  assert by_key['ours_elwf_median'].members == ('ours', 'ours_flipped')
  assert (by_key['ours_elwf_median'].filter, by_key['ours_elwf_median'].filter_size) == \
      ('median', 35)
  # The control ensembles two UNFLIPPED models of different seeds.
  control = by_key['ours_unflipped_ensemble']
  assert control.members == ('ours', 'ours_seed2')
  assert '--flip_images' not in pe.RUNS['ours_seed2'].flags
  assert pe.RUNS['ours_seed2'].seed_offset != 0
  # vid2depth runs take the paper's flagfile (same weights), only the loss mode differs.
  assert pe.RUNS['vid2depth'].flagfile == pe.RUNS['ours'].flagfile == 'paper'
  assert pe.RUNS['vid2depth_defaults'].flagfile == 'vid2depth'
  runs = [r.key for r in pe.runs_needed(by_key.values())]
  assert runs == ['vid2depth', 'vid2depth_flipped', 'ours', 'ours_flipped',
                  'vid2depth_defaults', 'ours_seed2']


def test_plan_trains_only_what_the_tables_need(pe):
  tables = pe.plan_methods(['table2'], ('median', 35), pe.PAPER_FILTER_FILTERS)
  assert [r.key for r in pe.runs_needed(pe.unique_methods(tables))] == [
      'vid2depth', 'ours', 'ours_flipped']
  tables = pe.plan_methods(['filters'], ('median', 35), [('max', 3)])
  assert [m.key for m in tables['filters']] == ['vid2depth', 'vid2depth_max3', 'ours',
                                                'ours_max3']
  assert [r.key for r in pe.runs_needed(pe.unique_methods(tables))] == ['vid2depth', 'ours']


def test_bad_table_and_filter_names_are_one_line_errors(pe):
  with pytest.raises(pe.ExperimentError, match='choose from'):
    pe.plan_methods(['table3'], ('median', 35), [])
  for text in ('median', 'mean:3', 'max:0', 'max:x'):
    with pytest.raises(pe.ExperimentError, match='kind:size'):
      pe.parse_filter(text)
  assert pe.parse_filter(' max:15 ') == ('max', 15)


def test_train_command_line(pe, tmp_path):
  flags = SimpleNamespace(paper_flagfile='P.flags', vid2depth_flagfile='V.flags',
                          img_height=32, img_width=64, seq_length=3, train_flags=['--x=1'])
  fake = {name: SimpleNamespace(present=False, value=None) for name in pe._TRAIN_OVERRIDES}
  fake['train_steps'] = SimpleNamespace(present=True, value=7)

  class FakeFlags(SimpleNamespace):
    def __getitem__(self, name):
      return fake[name]

  original = pe.FLAGS
  pe.FLAGS = FakeFlags(**vars(flags))
  try:
    command = pe.train_command(pe.RUNS['ours_seed2'], 'D', 'C', 100)
    flipped = pe.train_command(pe.RUNS['vid2depth_flipped'], 'D', 'C', 100)
  finally:
    pe.FLAGS = original
  assert command[2:] == ['--flagfile=P.flags', '--loss_mode=paper', '--data_dir=D',
                         '--checkpoint_dir=C', '--img_height=32', '--img_width=64',
                         '--seq_length=3', f'--seed={100 + pe.CONTROL_SEED_OFFSET}',
                         '--train_steps=7', '--x=1']
  assert '--flip_images' in flipped and '--loss_mode=vid2depth' in flipped
  assert '--flagfile=P.flags' in flipped


def test_latest_checkpoint_step_and_synthetic_intrinsics(pe, tmp_path):
  assert pe.latest_checkpoint_step(str(tmp_path)) is None
  (tmp_path / 'checkpoint').write_text('model_checkpoint_path: "model-120"\n'
                                       'all_model_checkpoint_paths: "model-100"\n')
  assert pe.latest_checkpoint_step(str(tmp_path)) == 120
  assert pe.synthetic_intrinsics(str(tmp_path)) is None
  (tmp_path / 'synthetic.json').write_text(
      '{"intrinsics": [[267.7, 0.0, 160.05], [0.0, 269.6, 123.8], [0.0, 0.0, 1.0]]}')
  assert pe.synthetic_intrinsics(str(tmp_path)) == '267.7,269.6,160.05,123.8'


def test_train_decision_reuses_resumes_and_refuses(pe):
  stamp = {'stage': 'train', 'data': 'd1', 'command': ['train.py', '--seed=1',
                                                       '--train_steps=10']}
  more = dict(stamp, command=['train.py', '--seed=1', '--train_steps=20'])
  assert pe.train_decision(None, stamp, has_checkpoint=False) == 'train'
  assert pe.train_decision(stamp, stamp, has_checkpoint=True) == 'reuse'
  # Finished with 10 steps, now asked for 20: train.py resumes from the checkpoint.
  assert pe.train_decision(stamp, more, has_checkpoint=True) == 'train'
  # Interrupted (train.py had not returned): resume.
  assert pe.train_decision(dict(stamp, finished=False), stamp, has_checkpoint=True) == 'train'
  # Other data, other flags, or a checkpoint this program did not write: refuse.
  assert pe.train_decision(dict(stamp, data='d2'), stamp, has_checkpoint=True) == 'conflict'
  other = dict(stamp, command=['train.py', '--seed=2', '--train_steps=10'])
  assert pe.train_decision(other, stamp, has_checkpoint=True) == 'conflict'
  assert pe.train_decision(None, stamp, has_checkpoint=True) == 'conflict'
  # A stamp without a checkpoint (deleted by hand): train again.
  assert pe.train_decision(stamp, stamp, has_checkpoint=False) == 'train'


# ----------------------------------------------------------------------------------------------
# Aggregation, tables, notes.


def test_aggregate_mean_and_sample_std(pe):
  a = pe.aggregate('ours', 'Ours', [summary(metrics(1.0), used=9), summary(metrics(1.2)),
                                    summary(metrics(1.4), skipped=2)])
  assert a.seeds == 3
  assert a.mean('rmse') == pytest.approx(1.2)
  assert a.std('rmse') == pytest.approx(0.2)  # sample std of 1.0, 1.2, 1.4
  assert (a.frames_used, a.frames_skipped) == (9, 2)
  one = pe.aggregate('ours', 'Ours', [summary(metrics(1.0))])
  assert math.isnan(one.std('rmse'))
  assert pe.format_cell(1.2, 0.2) == '1.200 ± 0.200'
  assert pe.format_cell(1.2, float('nan')) == '1.200'
  assert pe.format_cell(float('nan'), float('nan')) == '-'


def test_table_rows_quote_the_paper(pe):
  rows = [pe.aggregate('ours_elwf_median', 'Ours + ELWF + median 35',
                       [summary(metrics(0.5)), summary(metrics(0.7))]),
          pe.aggregate('ours_unflipped_ensemble', 'control', [summary(metrics(0.6))] * 2)]
  columns, cells = pe.table_rows('table1', rows, pe.PAPER_FILTER_FILTERS)
  assert columns[:9] == ['Method', 'RMSE', 'AbsRel', 'SqRel', 'RMSE(log)', 'd<1.25',
                         'd<1.25^2', 'd<1.25^3', 'frames used / skipped']
  assert any('paper' in c and 'TUM' in c for c in columns)
  paper_rmse = columns.index('paper RMSE (TUM fr3)')
  assert cells[0][1] == '0.600 ± 0.141'
  assert cells[0][paper_rmse] == '0.812'  # the paper's Table 1, last row
  assert cells[1][paper_rmse] == '-'  # the paper has no control rows
  _, cells2 = pe.table_rows('table2', rows[:1], pe.PAPER_FILTER_FILTERS)
  assert '1.412' in cells2[0]  # Table 2 (X-tion)
  records = pe.csv_records('table1', 'block', rows, pe.PAPER_FILTER_FILTERS)
  assert records[0]['rmse_mean'] == pytest.approx(0.6)
  assert records[0]['paper_rmse'] == 0.812 and records[1]['paper_rmse'] == ''


def test_filter_rows_quote_the_figure(pe):
  assert pe.paper_values('filters', 'vid2depth_median35', pe.PAPER_FILTER_FILTERS) == {
      'rmse (TUM fr3)': 1.028, 'rmse (X-tion)': 1.419}
  assert pe.paper_values('filters', 'ours_median35', pe.PAPER_FILTER_FILTERS) == {}
  # Other filters than the figure's: nothing to quote.
  assert pe.paper_values('filters', 'vid2depth', [('max', 3)]) == {}


def test_comparison_notes_say_within_one_std(pe):
  base = pe.aggregate('ours', 'Ours', [summary(metrics(1.00)), summary(metrics(1.10))])
  small = pe.aggregate('ours_elwf', 'Ours + ELWF', [summary(metrics(1.01)),
                                                    summary(metrics(1.09))])
  big = pe.aggregate('ours_elwf_median', 'Ours + ELWF + median 35',
                     [summary(metrics(0.50)), summary(metrics(0.52))])
  notes = pe.comparison_notes('table1', [base, small, big])
  assert len(notes) == 2
  assert 'Ours + ELWF vs Ours' in notes[0] and 'WITHIN one std' in notes[0]
  assert 'RMSE +0.000' in notes[0] and 'std 0.071' in notes[0]  # sample std of 1.00, 1.10
  assert 'beyond one std' in notes[1] and 'RMSE -0.540' in notes[1]
  single = pe.comparison_notes('table1', [
      pe.aggregate('ours', 'Ours', [summary(metrics(1.0))]),
      pe.aggregate('ours_elwf', 'Ours + ELWF', [summary(metrics(0.9))])])
  assert single[0].startswith('one seed: no spread')
  assert 'RMSE -0.100' in single[1] and 'std' not in single[1]
  filters = pe.comparison_notes('filters', [
      base, pe.aggregate('ours_max15', 'Ours + max 15', [summary(metrics(2.0))] * 2)])
  assert len(filters) == 1 and 'Ours + max 15 vs Ours [the filter alone]' in filters[0]


# ----------------------------------------------------------------------------------------------
# Figures.


def test_bar_chart_png(pe, tmp_path):
  rows = []
  for name in ('vid2depth', 'ours'):
    for suffix in ('', '_max15', '_median35', '_median55'):
      rows.append(pe.aggregate(name + suffix, name + suffix,
                               [summary(metrics(1.0)), summary(metrics(1.2))]))
  path = tmp_path / 'chart.png'
  size = pe.bar_chart(str(path), rows, pe.PAPER_FILTER_FILTERS, 'test chart')
  with Image.open(path) as image:
    assert image.size == size == pe.CHART_SIZE_PX
    pixels = np.asarray(image.convert('RGB'))
  assert pixels.std() > 10  # something was drawn


def _write_frame(root, stamp, depth_m, size=(80, 60)):
  rgb = np.random.default_rng(0).integers(0, 255, (size[1], size[0], 3), dtype=np.uint8)
  Image.fromarray(rgb).save(root / f'{stamp}.png')
  Image.fromarray((depth_m * 5000).astype(np.uint16)).save(root / f'{stamp}_d.png')
  return SimpleNamespace(timestamp=stamp, depth_path=str(root / f'{stamp}_d.png'),
                         load_rgb=lambda: rgb,
                         load_depth=lambda scale: depth_m.astype(np.float32))


def test_example_grid_png_size_and_content(pe, tmp_path):
  depth = np.tile(np.linspace(1.0, 4.0, 80, dtype=np.float32), (60, 1))
  depth[:5] = 0.0  # a hole: black in the ground-truth cell
  frames = [_write_frame(tmp_path, s, depth) for s in ('1.0', '2.0', '3.0')]
  predictions = tmp_path / 'pred'
  predictions.mkdir()
  for f in frames:
    np.save(predictions / f'{f.timestamp}.npy', np.full((16, 32), 2.0, np.float32))
  path = tmp_path / 'grid.png'
  size = pe.example_grid(str(path), frames, [('A', str(predictions)), ('B', str(predictions))],
                         16, 32, 5000.0, 0.1, 10.0)
  # 32 px wide frames need k = ceil(160 / 32) = 5: cells of 160x80, 4 columns, 3 rows.
  assert pe.grid_layout(4, 3, 16, 32) == (160, 80, 640, pe.GRID_HEADER_PX + 240)
  with Image.open(path) as image:
    assert image.size == size == (640, pe.GRID_HEADER_PX + 240)
    pixels = np.asarray(image.convert('RGB')).astype(int)
  top = pe.GRID_HEADER_PX
  gt_cell = pixels[top:top + 80, 160:320]
  assert (gt_cell[1:6] < 20).all()  # the hole (rows 0-4 of 60: 0-6 of 80) is black
  assert (gt_cell[8:] >= 20).any(axis=-1).all()  # and only the hole
  assert gt_cell[40:, 5:-5].std(axis=1).mean() > 10  # a depth ramp, not a flat colour
  constant = pixels[top + 40:top + 78, 325:475]
  assert constant.std(axis=(0, 1)).max() < 3  # a constant prediction is one colour


def test_subsample_keeps_the_ends_and_spreads_evenly(pe):
  frames = list(range(160))
  assert pe.subsample(frames, 0) == frames and pe.subsample(frames, 500) == frames
  assert pe.subsample(frames, 5) == [0, 40, 80, 119, 159]
  assert pe.subsample(frames, 1) == [0]


def test_pick_examples_spreads_over_frames_with_depth(pe, tmp_path):
  depth = tmp_path / 'd.png'
  depth.write_bytes(b'x')
  frames = [SimpleNamespace(timestamp=str(i), depth_path=str(depth) if i % 2 else None)
            for i in range(20)]
  # The 10 frames with depth are 1, 3, ..., 19: the first, the last and two evenly between.
  picked = [f.timestamp for f in pe.pick_examples(frames, 4)]
  assert picked == ['1', '7', '13', '19']
  assert [f.timestamp for f in pe.pick_examples(frames, 20)] == [str(i) for i in range(1, 20, 2)]
  assert pe.pick_examples(frames[:1], 3) == []


# ----------------------------------------------------------------------------------------------
# The program end to end.


def run_script(args, timeout=1200):
  env = dict(os.environ, TF_CPP_MIN_LOG_LEVEL='2')
  return subprocess.run([sys.executable, str(SCRIPT)] + args, capture_output=True, text=True,
                        env=env, timeout=timeout, cwd=REPO_ROOT)


def read_csv(path):
  with open(path, newline='') as f:
    return list(csv.DictReader(f))


def check_table(path, expected_methods, paper_column):
  rows = read_csv(path.with_suffix('.csv'))
  assert [r['method_key'] for r in rows] == expected_methods
  for r in rows:
    for key in ('rmse', 'abs_rel', 'sq_rel', 'rmse_log', 'a1', 'a2', 'a3'):
      value = float(r[f'{key}_mean'])
      assert math.isfinite(value), (path, r['method_key'], key)
      assert value >= 0 and (key[0] != 'a' or value <= 1)
    assert int(r['frames_used']) > 0
  text = path.with_suffix('.md').read_text()
  assert paper_column in text
  assert text.count('\n|') >= len(expected_methods) + 1  # header, separator, rows
  return rows


def check_png(path, size=None):
  with Image.open(path) as image:
    image.load()
    if size is not None:
      assert image.size == size
    return image.size


TABLE1 = ['vid2depth', 'vid2depth_elwf', 'vid2depth_elwf_median', 'ours', 'ours_elwf',
          'ours_elwf_median', 'vid2depth_defaults', 'ours_unflipped_ensemble',
          'constant_baseline']
FILTERS = ['vid2depth', 'vid2depth_max15', 'vid2depth_median35', 'vid2depth_median55', 'ours',
           'ours_max15', 'ours_median35', 'ours_median55']


@pytest.mark.slow
def test_end_to_end_on_the_synthetic_sequence(pe, synthetic_sequence, tmp_path):
  require_op_library('filters')
  out = tmp_path / 'out'
  args = [f'--dataset_dir={synthetic_sequence}', f'--output_dir={out}', '--sample_every=2'] + \
      TINY
  result = run_script(args)
  assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
  check_table(out / 'table1_interleaved.md', TABLE1, 'paper RMSE (TUM fr3)')
  check_table(out / 'table2_interleaved.md', ['vid2depth', 'ours', 'ours_elwf_median',
                                              'constant_baseline'], 'paper RMSE (X-tion)')
  check_table(out / 'filters_interleaved.md', FILTERS, 'paper RMSE (TUM fr3)')
  check_png(out / 'filters_interleaved.png', pe.CHART_SIZE_PX)
  # Input, ground truth and the 8 methods of Tables 1 and 2; 2 example rows.
  check_png(out / 'examples_interleaved.png', pe.grid_layout(10, 2, 32, 64)[2:])
  results = (out / 'results.md').read_text()
  assert 'batch norm in **inference** mode' in results
  assert 'loss_mode vid2depth, flip_images True' in results  # read back from config.json
  assert 'smooth 0.05' in results and 'smooth 0.15' in results
  assert 'one seed: no spread' in results
  assert 'train_steps 0' in results
  runs = read_csv(out / 'runs.csv')
  assert len(runs) == len(set(TABLE1 + FILTERS)) - 1  # every method once (one seed)
  for line in ('Table 1', 'Table 2', 'Filters', 'bar chart:', 'example grid:'):
    assert line in result.stdout
  # Predictions are depth at model resolution, one per test frame.
  predictions = out / 'runs' / 'interleaved' / 'seed8964' / 'predictions' / 'ours_elwf_median'
  files = sorted(predictions.glob('*.npy'))
  assert len(files) == 15 and np.load(files[0]).shape == (32, 64)

  # A rerun reuses every stage and reproduces the tables.
  before = (out / 'table1_interleaved.csv').read_text()
  again = run_script(args)
  assert again.returncode == 0, again.stderr[-3000:]
  assert again.stdout.count('done before, reusing') == 6 and '--flagfile' not in again.stdout
  for stage in ('export:', 'inference:'):
    assert stage not in again.stdout
  assert '0 of 14 prediction sets written' in again.stdout
  assert (out / 'table1_interleaved.csv').read_text() == before

  # Changing a setting under an existing checkpoint is refused, not silently retrained.
  changed = run_script(args + ['--learning_rate=1e-3'])
  assert changed.returncode == 1
  assert 'other settings' in changed.stderr and len(changed.stderr.strip().splitlines()) == 1


@pytest.mark.slow
def test_end_to_end_on_seven_scenes_both_splits(pe, seven_scenes_dir, tmp_path):
  """Real frames (colour JPEG, 16-bit depth), both test splits, only the filter comparison."""
  require_op_library('filters')
  out = tmp_path / 'out'
  result = run_script([f'--dataset_dir={seven_scenes_dir}', f'--output_dir={out}',
                       f'--intrinsics={SEVEN_SCENES_INTRINSICS}', '--eval_dataset=7scenes',
                       '--tables=filters', '--test_splits=interleaved,block',
                       '--max_test_frames=12'] + TINY)
  assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
  # 200 frames, one in five for training: 160 test frames interleaved, the last 40 as a block;
  # 12 of each evaluated.
  for split, test_frames in (('interleaved', 160), ('block', 40)):
    rows = check_table(out / f'filters_{split}.md', FILTERS, 'paper RMSE (X-tion)')
    assert all(int(r['frames_used']) + int(r['frames_skipped']) == 12 for r in rows)
    assert f'12 of {test_frames} test frames' in (out / f'filters_{split}.md').read_text()
    check_png(out / f'filters_{split}.png', pe.CHART_SIZE_PX)
    # Input, ground truth, vid2depth and ours (the unfiltered rows).
    check_png(out / f'examples_{split}.png', pe.grid_layout(4, 2, 32, 64)[2:])
    assert not (out / f'table1_{split}.md').exists()
    assert not (out / f'table2_{split}.md').exists()
  results = (out / 'results.md').read_text()
  assert results.count('Filters on single models') == 2
  # Only the runs the filter comparison needs were trained.
  for split in ('interleaved', 'block'):
    trained = sorted(p.name for p in (out / 'runs' / split / 'seed8964').iterdir()
                     if (p / 'checkpoints').is_dir())
    assert trained == ['ours', 'vid2depth']
  # Nothing was written beside the shared data.
  assert not any(p.name.startswith('.paper') for p in pathlib.Path(seven_scenes_dir).iterdir())


def test_bad_input_is_one_line(tmp_path):
  result = run_script([f'--dataset_dir={tmp_path / "nope"}', f'--output_dir={tmp_path}'])
  assert result.returncode == 1
  assert result.stderr.strip().splitlines() == [
      f'error: --dataset_dir={tmp_path / "nope"}: no such file or folder']
  result = run_script([f'--dataset_dir={tmp_path}', f'--output_dir={tmp_path / "o"}',
                       '--tables=table9'])
  assert result.returncode == 1 and 'choose from' in result.stderr
