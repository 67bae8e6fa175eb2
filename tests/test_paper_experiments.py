"""scripts/paper_experiments.py: the program end to end (its library's parts are tested in
tests/experiments/), and the example grid it draws.

The end-to-end tests run the program as a subprocess with tiny settings (64x32, no 3D loss):
the CPU-scale preset on the synthetic sequence with two seeds and 0 steps (tables with mean and
std, verdicts, reuse on a rerun, a changed recipe refused), and the paper scale on the shared
7-Scenes frames, both test splits, 0 steps.
"""

import csv
import json
import math
import os
import pathlib
import re
import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest
from PIL import Image

from tests.conftest import REPO_ROOT, SEVEN_SCENES_INTRINSICS, require_op_library
from vid2depth_indoor.evaluation import figures
from vid2depth_indoor.experiments import results as results_lib

SCRIPT = REPO_ROOT / 'scripts' / 'paper_experiments.py'
TRAIN_RECIPE = REPO_ROOT / 'vid2depth_indoor' / 'flagfiles' / 'indoor_cpu.flags'
GEN_RECIPE = REPO_ROOT / 'gen_data' / 'flagfiles' / 'indoor_cpu.flags'
# Zero training steps: train.py still parses every flag, builds both networks and writes the
# checkpoint and config.json that the rest reads, without the minute-long trace of the train
# step (x every run); the training loop itself is tests/test_train.py's. Export, inference, ELWF,
# filters, evaluation, tables and figures run for real.
TINY = ['--img_height=32', '--img_width=64', '--train_steps=0', '--icp_weight=0',
        '--batch_size=2', '--num_examples=2']


def recipe_lines(path):
  """An independent reading of a flagfile: its non-comment, non-blank lines."""
  return [l.strip() for l in pathlib.Path(path).read_text().splitlines()
          if l.strip() and not l.strip().startswith('#')]


# ----------------------------------------------------------------------------------------------
# The example grid (evaluation/figures.py, examples_<split>.png).


def _write_frame(root, stamp, depth_m, size=(80, 60)):
  rgb = np.random.default_rng(0).integers(0, 255, (size[1], size[0], 3), dtype=np.uint8)
  Image.fromarray(rgb).save(root / f'{stamp}.png')
  Image.fromarray((depth_m * 5000).astype(np.uint16)).save(root / f'{stamp}_d.png')
  return SimpleNamespace(timestamp=stamp, depth_path=str(root / f'{stamp}_d.png'),
                         load_rgb=lambda: rgb,
                         load_depth=lambda scale: depth_m.astype(np.float32))


def test_example_grid_png_size_and_content(tmp_path):
  depth = np.tile(np.linspace(1.0, 4.0, 80, dtype=np.float32), (60, 1))
  depth[:5] = 0.0  # a hole: black in the ground-truth cell
  frames = [_write_frame(tmp_path, s, depth) for s in ('1.0', '2.0', '3.0')]
  predictions = tmp_path / 'pred'
  predictions.mkdir()
  for f in frames:
    np.save(predictions / f'{f.timestamp}.npy', np.full((16, 32), 2.0, np.float32))
  path = tmp_path / 'grid.png'
  size = figures.example_grid(str(path), frames,
                              [('A', str(predictions)), ('B', str(predictions))],
                              16, 32, 5000.0, 0.1, 10.0)
  # 32 px wide frames need k = ceil(160 / 32) = 5: cells of 160x80, 4 columns, 3 rows.
  assert figures.grid_layout(4, 3, 16, 32) == (160, 80, 640, figures.GRID_HEADER_PX + 240)
  with Image.open(path) as image:
    assert image.size == size == (640, figures.GRID_HEADER_PX + 240)
    pixels = np.asarray(image.convert('RGB')).astype(int)
  top = figures.GRID_HEADER_PX
  gt_cell = pixels[top:top + 80, 160:320]
  assert (gt_cell[1:6] < 20).all()  # the hole (rows 0-4 of 60: 0-6 of 80) is black
  assert (gt_cell[8:] >= 20).any(axis=-1).all()  # and only the hole
  assert gt_cell[40:, 5:-5].std(axis=1).mean() > 10  # a depth ramp, not a flat colour
  constant = pixels[top + 40:top + 78, 325:475]
  assert constant.std(axis=(0, 1)).max() < 3  # a constant prediction is one colour


def test_pick_examples_spreads_over_frames_with_depth(tmp_path):
  depth = tmp_path / 'd.png'
  depth.write_bytes(b'x')
  frames = [SimpleNamespace(timestamp=str(i), depth_path=str(depth) if i % 2 else None)
            for i in range(20)]
  # The 10 frames with depth are 1, 3, ..., 19: the first, the last and two evenly between.
  picked = [f.timestamp for f in figures.pick_examples(frames, 4)]
  assert picked == ['1', '7', '13', '19']
  assert [f.timestamp for f in figures.pick_examples(frames, 20)] == \
      [str(i) for i in range(1, 20, 2)]
  assert figures.pick_examples(frames[:1], 3) == []




# ----------------------------------------------------------------------------------------------
# The program end to end.


def run_script(args, timeout=1200):
  env = dict(os.environ, TF_CPP_MIN_LOG_LEVEL='2')
  return subprocess.run([sys.executable, str(SCRIPT)] + args, capture_output=True, text=True,
                        env=env, timeout=timeout, cwd=REPO_ROOT)


def read_csv(path):
  with open(path, newline='') as f:
    return list(csv.DictReader(f))


def check_table(path, expected_methods, paper_column, seeds=1):
  """The table's csv and md: every method, finite means, stds where there are several seeds."""
  rows = read_csv(path.with_suffix('.csv'))
  assert [r['method_key'] for r in rows] == expected_methods
  for r in rows:
    for key in results_lib.METRIC_KEYS:
      value = float(r[f'{key}_mean'])
      assert math.isfinite(value), (path, r['method_key'], key)
      assert value >= 0 and (key[0] != 'a' or value <= 1)
      std = float(r[f'{key}_std'])
      if int(r['seeds']) > 1:
        assert math.isfinite(std) and std >= 0, (path, r['method_key'], key)
      else:
        assert math.isnan(std)
    assert int(r['frames_used']) > 0
    assert int(r['seeds']) == (1 if r['method_key'] == 'constant_baseline' else seeds)
  text = path.with_suffix('.md').read_text()
  assert paper_column in text
  assert text.count('\n|') >= len(expected_methods) + 1  # header, separator, rows
  if seeds > 1:  # every trained row shows mean ± std
    assert text.count(' ± ') >= 7 * (len(expected_methods) - 1)
  return rows


def check_png(path, size=None):
  with Image.open(path) as image:
    image.load()
    if size is not None:
      assert image.size == size
    return image.size


def train_commands(stdout):
  """{(split, seed, run): [train.py arguments]} from a dry run's plan."""
  out = {}
  for line in stdout.splitlines():
    args = line.split()
    if len(args) < 2 or not args[1].endswith('train.py'):
      continue
    checkpoint = next(a for a in args if a.startswith('--checkpoint_dir='))
    run_dir = pathlib.Path(checkpoint.split('=', 1)[1]).parent
    key = (run_dir.parent.parent.name, run_dir.parent.name, run_dir.name)
    out[key] = args[2:]
  return out


def test_cpu_dry_run_plan_shares_every_flag_but_the_loss_mode(tmp_path):
  """The documented 7-Scenes command's plan: the recipe's flags on every run, read from the two
  flagfiles; vid2depth and ours differ in --loss_mode alone, each flipped member in
  --flip_images alone, the control's second model in its seed alone."""
  folders = [tmp_path / n for n in ('A', 'B', 'C')]
  for f in folders:
    f.mkdir()
  out = tmp_path / 'out'
  result = run_script(['--scale=cpu', '--dataset_dir=' + ','.join(map(str, folders)),
                       f'--intrinsics={SEVEN_SCENES_INTRINSICS}', '--eval_dataset=7scenes',
                       f'--output_dir={out}', '--test_splits=interleaved,block',
                       '--split_seeds=block:1', '--dry_run'], timeout=120)
  assert result.returncode == 0, result.stderr
  assert not out.exists()  # a dry run writes nothing
  commands = train_commands(result.stdout)
  # 5 runs x (3 seeds on the interleaved split + 1 on the block split).
  assert len(commands) == 20
  assert {(split, seed) for split, seed, _ in commands} == {
      ('interleaved', 'seed8964'), ('interleaved', 'seed8965'), ('interleaved', 'seed8966'),
      ('block', 'seed8964')}
  train_lines = recipe_lines(TRAIN_RECIPE)
  steps = [l for l in train_lines if l.startswith('--train_steps=')][-1]
  shared = [l for l in train_lines if not l.startswith(('--loss_mode=', '--train_steps='))]
  for (split, seed, run), args in commands.items():
    # The recipe's lines in order, then the run's own, then the folders, seed and steps.
    assert args[:len(shared)] == shared, run
    assert steps in args and f'--data_dir={out}/data/{split}' in args
  for split, seed in {(k[0], k[1]) for k in commands}:
    # Each run's own folder aside, the arguments of one split and seed.
    c = {run: {a for a in args if not a.startswith('--checkpoint_dir=')}
         for (s, sd, run), args in commands.items() if (s, sd) == (split, seed)}
    for name in ('', '_flipped'):
      assert c['vid2depth' + name] ^ c['ours' + name] == {'--loss_mode=vid2depth',
                                                          '--loss_mode=paper'}
    for name in ('vid2depth', 'ours'):
      assert c[name] ^ c[name + '_flipped'] == {'--flip_images'}, (split, seed, name)
    diff = c['ours'] ^ c['ours_seed2']
    assert len(diff) == 2 and all(a.startswith('--seed=') for a in diff)
  # gen_data takes the recipe's gen_data half as it is, once per split.
  gen = [l.split()[2:] for l in result.stdout.splitlines()
         if len(l.split()) > 1 and l.split()[1].endswith('gen_data.py')]
  assert len(gen) == 2
  for args in gen:
    assert all(l in args for l in recipe_lines(GEN_RECIPE))
    assert f'--intrinsics={SEVEN_SCENES_INTRINSICS}' in args
  assert 'table1: vid2depth = vid2depth; ' in result.stdout
  assert 'filters: vid2depth + ELWF = vid2depth+vid2depth_flipped; vid2depth + ELWF + max 15' \
      in result.stdout


def tiny_recipe(folder, **replace):
  """Copies of the recipe's two flagfiles at 64x32, other lines as they are (or `replace`d:
  flag name -> new line)."""
  replace = dict(img_height='--img_height=32', img_width='--img_width=64', **replace)
  paths = []
  for source in (TRAIN_RECIPE, GEN_RECIPE):
    lines = []
    for line in source.read_text().splitlines():
      name = line.strip()[2:].split('=', 1)[0] if line.strip().startswith('--') else None
      lines.append(replace.get(name, line))
    path = folder / f'{source.parent.parent.name}_{source.name}'
    path.write_text('\n'.join(lines) + '\n')
    paths.append(path)
  return paths


TABLE1_CPU = ['vid2depth', 'vid2depth_elwf', 'vid2depth_elwf_median', 'ours', 'ours_elwf',
              'ours_elwf_median', 'ours_unflipped_ensemble', 'constant_baseline']
FILTERS_CPU = ['vid2depth_elwf', 'vid2depth_elwf_max15', 'vid2depth_elwf_median35',
               'vid2depth_elwf_median55', 'ours_elwf', 'ours_elwf_max15', 'ours_elwf_median35',
               'ours_elwf_median55']
VERDICT_WORDS = ('holds', 'reversed', 'within the seed spread')


def _flat(d, prefix=''):
  out = {}
  for k, v in d.items():
    out.update(_flat(v, f'{prefix}{k}.') if isinstance(v, dict) else {prefix + k: v})
  return out


def config_difference(a, b):
  """The config.json entries two runs differ in (their checkpoint folders left out)."""
  fa, fb = (_flat(json.loads((p / 'checkpoints' / 'config.json').read_text())) for p in (a, b))
  return {k for k in set(fa) | set(fb) if fa.get(k) != fb.get(k)} - {'train.checkpoint_dir'}


@pytest.mark.slow
def test_cpu_preset_end_to_end_on_the_synthetic_sequence(synthetic_sequence, tmp_path):
  """The CPU preset with a 64x32 copy of the recipe, 2 seeds, 0 steps (the models as
  initialised: the runs' plumbing is under test, not their training): Table 1 and the filters
  after ELWF with mean and std columns, the per-seed values in runs.csv, the verdict lines; a
  rerun reuses everything; a changed recipe is refused over the old runs."""
  require_op_library('filters')
  train_flags, gen_flags = tiny_recipe(tmp_path)
  out = tmp_path / 'out'
  args = ['--scale=cpu', f'--cpu_train_flagfile={train_flags}',
          f'--cpu_gen_data_flagfile={gen_flags}', f'--dataset_dir={synthetic_sequence}',
          f'--output_dir={out}', '--seeds=2', '--train_steps=0', '--num_examples=2']
  result = run_script(args)
  assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
  table1 = check_table(out / 'table1_interleaved.md', TABLE1_CPU, 'paper RMSE (TUM fr3)', seeds=2)
  check_table(out / 'filters_interleaved.md', FILTERS_CPU, 'paper RMSE (TUM fr3)', seeds=2)
  assert not (out / 'table2_interleaved.md').exists()
  check_png(out / 'filters_interleaved.png', results_lib.CHART_SIZE_PX)
  # Every seed's numbers in runs.csv; the tables' mean and std are theirs.
  runs = read_csv(out / 'runs.csv')
  methods = set(TABLE1_CPU[:-1] + FILTERS_CPU)
  assert len(runs) == 2 * len(methods)
  assert {r['seed'] for r in runs} == {'8964', '8965'}
  for row in table1[:-1]:
    values = [float(r['abs_rel']) for r in runs if r['method_key'] == row['method_key']]
    assert len(values) == 2
    assert float(row['abs_rel_mean']) == pytest.approx(np.mean(values))
    assert float(row['abs_rel_std']) == pytest.approx(np.std(values, ddof=1))
  # The runs as trained (config.json): the loss mode, the flip, the seed are the differences.
  seed_dir = out / 'runs' / 'interleaved' / 'seed8964'
  assert config_difference(seed_dir / 'vid2depth', seed_dir / 'ours') == {'loss.loss_mode'}
  assert config_difference(seed_dir / 'ours', seed_dir / 'ours_flipped') == {'data.flip_images'}
  assert config_difference(seed_dir / 'vid2depth_flipped', seed_dir / 'ours_flipped') == {
      'loss.loss_mode'}
  assert config_difference(seed_dir / 'ours', seed_dir / 'ours_seed2') == {'train.seed',
                                                                           'data.seed'}
  # The verdicts: one line per claim on the console, a section per claim in results.md.
  verdict_lines = [l for l in result.stdout.splitlines() if re.match(r'  claim \d \(', l)]
  assert [l.split()[1] for l in verdict_lines] == ['1', '2', '3', '4']
  for line in verdict_lines:
    assert line.endswith(VERDICT_WORDS) or ': mixed (' in line, line
  md = (out / 'results.md').read_text()
  assert '## Verdicts on the paper\'s claims (synthetic_seed1, interleaved split, 2 seeds)' in md
  assert md.count('### Claim ') == 4 and 'Rule: ' in md
  rows = [l for l in md.splitlines() if l.startswith('| ') and l.rstrip().endswith(
      tuple(w + ' |' for w in VERDICT_WORDS))]
  assert len(rows) >= 12  # 2 + 6 + 4 + 2 comparisons, and the filter ranking
  assert '| -0.023 |' in md  # the paper's AbsRel difference of claim 1 (0.285 - 0.308)
  assert '-14.3%' in md and '-23.9%' in md  # claim 4's margin
  assert '## What differs from the paper\'s setting' in md
  assert 'resolution: ours 64x32; paper 320x192' in md
  assert f'read from {train_flags}' in md
  # A rerun reuses every stage and reproduces the tables.
  before = (out / 'table1_interleaved.csv').read_text()
  again = run_script(args)
  assert again.returncode == 0, again.stderr[-3000:]
  assert again.stdout.count('done before, reusing') == 10
  for stage in ('export:', 'inference:', 'gen_data: interleaved: /'):
    assert stage not in again.stdout
  assert (out / 'table1_interleaved.csv').read_text() == before
  # A re-tuned recipe over the old runs is refused, not mixed in or silently retrained.
  tiny_recipe(tmp_path, smooth_weight='--smooth_weight=0.05')
  changed = run_script(args)
  assert changed.returncode == 1
  assert 'other settings' in changed.stderr and len(changed.stderr.strip().splitlines()) == 1


TABLE1 = ['vid2depth', 'vid2depth_elwf', 'vid2depth_elwf_median', 'ours', 'ours_elwf',
          'ours_elwf_median', 'vid2depth_defaults', 'ours_unflipped_ensemble',
          'constant_baseline']
FILTERS = ['vid2depth', 'vid2depth_max15', 'vid2depth_median35', 'vid2depth_median55', 'ours',
           'ours_max15', 'ours_median35', 'ours_median55']


@pytest.mark.slow
def test_paper_scale_on_seven_scenes_both_splits(seven_scenes_dir, tmp_path):
  """The paper scale on real frames (colour JPEG, 16-bit depth), both test splits, only the
  filter comparison (on single models, as the paper's figure)."""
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
    check_png(out / f'filters_{split}.png', results_lib.CHART_SIZE_PX)
    # Input, ground truth, vid2depth and ours (the unfiltered rows).
    check_png(out / f'examples_{split}.png', figures.grid_layout(4, 2, 32, 64)[2:])
    assert not (out / f'table1_{split}.md').exists()
  results = (out / 'results.md').read_text()
  assert results.count('Filters on single models') == 2
  assert 'batch norm in **inference** mode' in results and 'train_steps 0' in results
  assert 'one seed: no spread' in results
  # One seed: the filter ranking of claim 3 has no spread; the claims without rows are marked.
  assert 'no spread (one seed)' in results and 'its rows were not run' in results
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
  result = run_script([f'--dataset_dir={tmp_path},{tmp_path / "nope"}',
                       f'--output_dir={tmp_path / "o"}'])
  assert result.returncode == 1
  assert result.stderr.strip().endswith(f': {tmp_path / "nope"}: no such file or folder')
  result = run_script([f'--dataset_dir={tmp_path}', f'--output_dir={tmp_path / "o"}',
                       '--tables=table9'])
  assert result.returncode == 1 and 'choose from' in result.stderr
  # The CPU preset takes the size and the training flags from the recipe: giving one is refused.
  result = run_script([f'--dataset_dir={tmp_path}', f'--output_dir={tmp_path / "o"}',
                       '--scale=cpu', '--img_height=32'])
  assert result.returncode == 1 and len(result.stderr.strip().splitlines()) == 1
  assert '--scale=cpu takes --img_height from the recipe' in result.stderr
  result = run_script([f'--dataset_dir={tmp_path}', f'--output_dir={tmp_path / "o"}',
                       '--seed_list=1,2', '--seeds=2'])
  assert result.returncode == 1 and 'not both' in result.stderr
  assert not (tmp_path / 'o').exists()
