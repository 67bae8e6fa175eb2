"""vid2depth_indoor/experiments/plan.py: rows, runs, the CPU preset read from the recipe,
commands; and the runner's pure decisions."""

import pathlib
import sys

import pytest

from vid2depth_indoor.experiments import plan
from vid2depth_indoor.experiments import runner

REPO = pathlib.Path(__file__).resolve().parents[2]
TRAIN_RECIPE = REPO / 'vid2depth_indoor' / 'flagfiles' / 'indoor_cpu.flags'
GEN_RECIPE = REPO / 'gen_data' / 'flagfiles' / 'indoor_cpu.flags'


def recipe_lines(path):
  """An independent reading of a flagfile: its non-comment, non-blank lines."""
  return [l.strip() for l in pathlib.Path(path).read_text().splitlines()
          if l.strip() and not l.strip().startswith('#')]


def settings(tmp_path, **kw):
  base = dict(dataset_name='tum', dataset_dirs=(str(tmp_path / 'seq'),),
              output_dir=str(tmp_path / 'out'))
  base.update(kw)
  return plan.ExperimentSettings(**base)


def cpu_settings(tmp_path, **kw):
  return settings(tmp_path, scale='cpu', recipe=plan.read_recipe(), **kw)


def test_paper_scale_rows_and_runs():
  tables = plan.plan_methods(plan.TABLES, ('median', 35), plan.PAPER_FILTERS)
  assert [m.key for m in tables['table1']] == [
      'vid2depth', 'vid2depth_elwf', 'vid2depth_elwf_median', 'ours', 'ours_elwf',
      'ours_elwf_median', 'vid2depth_defaults', 'ours_unflipped_ensemble']
  assert [m.key for m in tables['table2']] == ['vid2depth', 'ours', 'ours_elwf_median']
  assert [m.key for m in tables['filters']] == [
      'vid2depth', 'vid2depth_max15', 'vid2depth_median35', 'vid2depth_median55',
      'ours', 'ours_max15', 'ours_median35', 'ours_median55']
  by_key = {m.key: m for m in plan.unique_methods(tables)}
  assert by_key['ours_elwf_median'].members == ('ours', 'ours_flipped')
  assert (by_key['ours_elwf_median'].filter, by_key['ours_elwf_median'].filter_size) == \
      ('median', 35)
  # The control ensembles two UNFLIPPED models of different seeds.
  assert by_key['ours_unflipped_ensemble'].members == ('ours', 'ours_seed2')
  assert '--flip_images' not in plan.RUNS['ours_seed2'].flags
  assert plan.RUNS['ours_seed2'].seed_offset != 0
  assert plan.RUNS['vid2depth'].flagfile == plan.RUNS['ours'].flagfile == 'paper'
  assert plan.RUNS['vid2depth_defaults'].flagfile == 'vid2depth'
  assert [r.key for r in plan.runs_needed(by_key.values())] == [
      'vid2depth', 'vid2depth_flipped', 'ours', 'ours_flipped', 'vid2depth_defaults',
      'ours_seed2']


def test_cpu_scale_rows_filter_after_elwf_and_need_no_defaults_run():
  tables = plan.plan_methods(['table1', 'filters'], ('median', 35), plan.PAPER_FILTERS, 'cpu')
  assert [m.key for m in tables['table1']] == [
      'vid2depth', 'vid2depth_elwf', 'vid2depth_elwf_median', 'ours', 'ours_elwf',
      'ours_elwf_median', 'ours_unflipped_ensemble']
  assert [m.key for m in tables['filters']] == [
      'vid2depth_elwf', 'vid2depth_elwf_max15', 'vid2depth_elwf_median35',
      'vid2depth_elwf_median55', 'ours_elwf', 'ours_elwf_max15', 'ours_elwf_median35',
      'ours_elwf_median55']
  by_key = {m.key: m for m in plan.unique_methods(tables)}
  assert by_key['ours_elwf_max15'].members == ('ours', 'ours_flipped')
  assert (by_key['ours_elwf_max15'].filter, by_key['ours_elwf_max15'].filter_size) == ('max', 15)
  assert [r.key for r in plan.runs_needed(by_key.values())] == [
      'vid2depth', 'vid2depth_flipped', 'ours', 'ours_flipped', 'ours_seed2']


def test_plan_trains_only_what_the_tables_need():
  tables = plan.plan_methods(['table2'], ('median', 35), plan.PAPER_FILTERS)
  assert [r.key for r in plan.runs_needed(plan.unique_methods(tables))] == [
      'vid2depth', 'ours', 'ours_flipped']
  tables = plan.plan_methods(['filters'], ('median', 35), [('max', 3)])
  assert [m.key for m in tables['filters']] == ['vid2depth', 'vid2depth_max3', 'ours',
                                                'ours_max3']
  assert [r.key for r in plan.runs_needed(plan.unique_methods(tables))] == ['vid2depth', 'ours']


def test_bad_table_filter_and_scale_names_are_one_line_errors():
  with pytest.raises(plan.ExperimentError, match='choose from'):
    plan.plan_methods(['table3'], ('median', 35), [])
  with pytest.raises(plan.ExperimentError, match='--scale=gpu: choose from paper, cpu'):
    plan.plan_methods(['table1'], ('median', 35), [], 'gpu')
  for text in ('median', 'mean:3', 'max:0', 'max:x'):
    with pytest.raises(plan.ExperimentError, match='kind:size'):
      plan.parse_filter(text)
  assert plan.parse_filter(' max:15 ') == ('max', 15)


def test_read_flagfile_drops_comments_and_refuses_other_lines(tmp_path):
  path = tmp_path / 'a.flags'
  path.write_text('# comment\n\n  --a=1\n// other comment\n--nob\n--c\n')
  assert plan.read_flagfile(str(path)) == ('--a=1', '--nob', '--c')
  assert plan.flag_value(['--a=1', '--a=2'], 'a') == '2'
  assert plan.flag_value(['--nob'], 'b') == 'false' and plan.flag_value(['--c'], 'c') == 'true'
  assert plan.flag_value(['--a=1'], 'z') is None
  assert plan.without_flags(['--seed=1', '--noflip_images', '--seq_length=3'],
                            ['seed', 'flip_images']) == ['--seq_length=3']
  path.write_text('--a=1\nb=2\n')
  with pytest.raises(plan.ExperimentError, match=r'a.flags:2: .b=2. is not a flag'):
    plan.read_flagfile(str(path))
  path.write_text('--flagfile=x.flags\n')
  with pytest.raises(plan.ExperimentError, match='nested --flagfile'):
    plan.read_flagfile(str(path))
  with pytest.raises(plan.ExperimentError, match='nope.flags'):
    plan.read_flagfile(str(tmp_path / 'nope.flags'))


def test_read_recipe_reads_the_recipe_files():
  recipe = plan.read_recipe()
  train = recipe_lines(TRAIN_RECIPE)
  gen = recipe_lines(GEN_RECIPE)
  # Every recipe line is kept, in order, except the flags every run sets itself.
  assert list(recipe.train_args) == [
      l for l in train if not l.startswith(('--loss_mode=', '--train_steps=', '--seed=',
                                            '--data_dir=', '--checkpoint_dir=',
                                            '--flip_images', '--noflip_images'))]
  assert list(recipe.gen_data_args) == [
      l for l in gen if not l.startswith(('--dataset_name=', '--dataset_dir=', '--data_dir=',
                                          '--test_split='))]
  height = [l for l in train if l.startswith('--img_height=')][-1].split('=')[1]
  width = [l for l in gen if l.startswith('--img_width=')][-1].split('=')[1]
  assert (recipe.img_height, recipe.img_width) == (int(height), int(width))
  steps = [l.split('=')[1] for l in train if l.startswith('--train_steps=')]
  assert recipe.train_steps == (int(steps[-1]) if steps else None)


def test_read_recipe_refuses_halves_that_disagree(tmp_path):
  (tmp_path / 't.flags').write_text('--img_height=96\n--img_width=160\n--seq_length=3\n')
  (tmp_path / 'g.flags').write_text('--img_height=64\n--img_width=160\n--seq_length=3\n')
  with pytest.raises(plan.ExperimentError, match='disagree on --img_height: 96 in .*, 64 in'):
    plan.read_recipe(str(tmp_path / 't.flags'), str(tmp_path / 'g.flags'))
  (tmp_path / 'g.flags').write_text('--img_width=160\n--seq_length=3\n')
  (tmp_path / 't.flags').write_text('--img_width=160\n--seq_length=3\n')
  with pytest.raises(plan.ExperimentError, match='--img_height must be set'):
    plan.read_recipe(str(tmp_path / 't.flags'), str(tmp_path / 'g.flags'))


def test_cpu_train_commands_differ_in_loss_mode_and_flip_only(tmp_path):
  s = cpu_settings(tmp_path, train_overrides=('--train_steps=7',))
  train = recipe_lines(TRAIN_RECIPE)
  kept = [l for l in train if not l.startswith(('--loss_mode=', '--train_steps='))]
  commands = {key: plan.train_command(s, run, 'D', 'C', 100) for key, run in plan.RUNS.items()
              if key != 'vid2depth_defaults'}
  assert commands['vid2depth_flipped'] == [sys.executable, plan.TRAIN_PROGRAM] + kept + [
      '--loss_mode=vid2depth', '--flip_images', '--data_dir=D', '--checkpoint_dir=C',
      '--seed=100', '--train_steps=7']
  assert set(commands['vid2depth']) ^ set(commands['ours']) == {'--loss_mode=vid2depth',
                                                                 '--loss_mode=paper'}
  assert set(commands['ours']) ^ set(commands['ours_flipped']) == {'--flip_images'}
  assert set(commands['ours']) ^ set(commands['ours_seed2']) == {
      '--seed=100', f'--seed={100 + plan.CONTROL_SEED_OFFSET}'}
  # Without --train_steps every run gets the recipe's own step count (not train.py's default).
  s = cpu_settings(tmp_path)
  command = plan.train_command(s, plan.RUNS['ours'], 'D', 'C', 1)
  steps = [l for l in train if l.startswith('--train_steps=')]
  assert [a for a in command if a.startswith('--train_steps')] == steps[-1:]
  assert steps, 'the recipe names its step count'


def test_paper_train_command_line(tmp_path):
  s = settings(tmp_path, paper_flagfile='P.flags', vid2depth_flagfile='V.flags', img_height=32,
               img_width=64, train_overrides=('--train_steps=7', '--x=1'))
  command = plan.train_command(s, plan.RUNS['ours_seed2'], 'D', 'C', 100)
  assert command[2:] == ['--flagfile=P.flags', '--loss_mode=paper', '--data_dir=D',
                         '--checkpoint_dir=C', '--img_height=32', '--img_width=64',
                         '--seq_length=3', f'--seed={100 + plan.CONTROL_SEED_OFFSET}',
                         '--train_steps=7', '--x=1']
  flipped = plan.train_command(s, plan.RUNS['vid2depth_flipped'], 'D', 'C', 100)
  assert '--flip_images' in flipped and '--loss_mode=vid2depth' in flipped
  defaults = plan.train_command(s, plan.RUNS['vid2depth_defaults'], 'D', 'C', 100)
  assert '--flagfile=V.flags' in defaults


def test_gen_data_args_take_the_recipe_and_several_sequences(tmp_path):
  s = cpu_settings(tmp_path, dataset_dirs=('/a/A', '/b/B'),
                   gen_data_passthrough=('--intrinsics=585,585,320,240',))
  args = plan.gen_data_args(s, 'block', 'DD')
  gen = recipe_lines(GEN_RECIPE)
  assert args == ['--dataset_name=tum', '--dataset_dir=/a/A,/b/B', '--data_dir=DD'] + gen + [
      '--test_split=block', '--intrinsics=585,585,320,240']
  assert s.dataset_label == 'A+B'
  paper = settings(tmp_path, img_height=32, img_width=64, sample_every=2,
                   gen_data_passthrough=('--camera=freiburg1',))
  assert plan.gen_data_args(paper, 'interleaved', 'DD')[3:] == [
      '--img_height=32', '--img_width=64', '--seq_length=3', '--sample_every=2',
      '--test_split=interleaved', '--camera=freiburg1']


def test_settings_seeds_per_split_and_their_errors(tmp_path):
  s = settings(tmp_path, test_splits=('interleaved', 'block'), seeds=(5, 6, 7),
               split_seeds=plan.parse_split_seeds(['block:1']))
  assert s.seeds_for('interleaved') == [5, 6, 7] and s.seeds_for('block') == [5]
  with pytest.raises(plan.ExperimentError, match='count must be 1 to 3'):
    settings(tmp_path, seeds=(5, 6, 7), split_seeds=(('interleaved', 4),))
  with pytest.raises(plan.ExperimentError, match='block is not one of the test splits'):
    settings(tmp_path, seeds=(5,), split_seeds=(('block', 1),))
  with pytest.raises(plan.ExperimentError, match='repeat a seed'):
    settings(tmp_path, seeds=(5, 5))
  with pytest.raises(plan.ExperimentError, match='not split:count'):
    plan.parse_split_seeds(['block'])
  with pytest.raises(plan.ExperimentError, match='seeds are integers'):
    plan.parse_seed_list(['1', 'x'])
  assert plan.parse_seed_list(['3', '1']) == (3, 1)


def test_plan_lines_list_every_command(tmp_path):
  s = cpu_settings(tmp_path, seeds=(1, 2), test_splits=('interleaved', 'block'),
                   split_seeds=(('block', 1),))
  lines = plan.plan_lines(s)
  assert sum(plan.GEN_DATA_PROGRAM in l for l in lines) == 2
  # 5 runs x (2 seeds interleaved + 1 seed block).
  assert sum(plan.TRAIN_PROGRAM in l for l in lines) == 15
  assert any(l.startswith('  recipe: ') for l in lines)


# ----------------------------------------------------------------------------------------------
# The runner's pure decisions.


def test_latest_checkpoint_step_and_synthetic_intrinsics(tmp_path):
  assert runner.latest_checkpoint_step(str(tmp_path)) is None
  (tmp_path / 'checkpoint').write_text('model_checkpoint_path: "model-120"\n'
                                       'all_model_checkpoint_paths: "model-100"\n')
  assert runner.latest_checkpoint_step(str(tmp_path)) == 120
  assert plan.synthetic_intrinsics(str(tmp_path)) is None
  (tmp_path / 'synthetic.json').write_text(
      '{"intrinsics": [[267.7, 0.0, 160.05], [0.0, 269.6, 123.8], [0.0, 0.0, 1.0]]}')
  assert plan.synthetic_intrinsics(str(tmp_path)) == '267.7,269.6,160.05,123.8'


def test_train_decision_reuses_resumes_and_refuses():
  stamp = {'stage': 'train', 'data': 'd1', 'command': ['train.py', '--seed=1',
                                                       '--train_steps=10']}
  more = dict(stamp, command=['train.py', '--seed=1', '--train_steps=20'])
  assert runner.train_decision(None, stamp, has_checkpoint=False) == 'train'
  assert runner.train_decision(stamp, stamp, has_checkpoint=True) == 'reuse'
  # Finished with 10 steps, now asked for 20: train.py resumes from the checkpoint.
  assert runner.train_decision(stamp, more, has_checkpoint=True) == 'train'
  # Interrupted (train.py had not returned): resume.
  assert runner.train_decision(dict(stamp, finished=False), stamp, has_checkpoint=True) == 'train'
  # Other data, other flags, or a checkpoint this program did not write: refuse.
  assert runner.train_decision(dict(stamp, data='d2'), stamp, has_checkpoint=True) == 'conflict'
  other = dict(stamp, command=['train.py', '--seed=2', '--train_steps=10'])
  assert runner.train_decision(other, stamp, has_checkpoint=True) == 'conflict'
  assert runner.train_decision(None, stamp, has_checkpoint=True) == 'conflict'
  # A stamp without a checkpoint (deleted by hand): train again.
  assert runner.train_decision(stamp, stamp, has_checkpoint=False) == 'train'


def test_portable_stamps_hide_the_folders(tmp_path):
  s = settings(tmp_path, dataset_dirs=('/data/A', '/data/B'), output_dir='/out')
  assert runner.portable(s, ['--data_dir=/out/data/x', '--dataset_dir=/data/A,/data/B']) == [
      '--data_dir=<output_dir>/data/x', '--dataset_dir=<dataset>']
