"""The indoor CPU recipe's two flagfiles keep the rules the README and the issue give them.

gen_data/flagfiles/indoor_cpu.flags and vid2depth_indoor/flagfiles/indoor_cpu.flags: literal and
equal --img_height/--img_width lines, no nested --flagfile, the gen_data one leaves the data
source to the user, the paper's split, and no ground truth anywhere in the recipe.
"""

import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
GEN_FLAGS = os.path.join(ROOT, 'gen_data', 'flagfiles', 'indoor_cpu.flags')
TRAIN_FLAGS = os.path.join(ROOT, 'vid2depth_indoor', 'flagfiles', 'indoor_cpu.flags')


def _flag_lines(path):
  with open(path) as f:
    lines = [ln.strip() for ln in f]
  return [ln for ln in lines if ln and not ln.startswith('#') and not ln.startswith('//')]


def _values(path):
  values = {}
  for line in _flag_lines(path):
    assert line.startswith('--'), f'{path}: {line!r} is not a flag line'
    name, _, value = line[2:].partition('=')
    values[name] = value
  return values


def test_both_flagfiles_give_the_same_literal_image_size():
  gen, train = _values(GEN_FLAGS), _values(TRAIN_FLAGS)
  for name in ('img_height', 'img_width'):
    assert name in gen and name in train, name
    assert gen[name] == train[name], (name, gen[name], train[name])
    assert int(gen[name]) % 16 == 0


def test_no_nested_flagfile_and_the_user_gives_the_data():
  for path in (GEN_FLAGS, TRAIN_FLAGS):
    assert 'flagfile' not in _values(path), path
  gen = _values(GEN_FLAGS)
  for name in ('dataset_name', 'dataset_dir', 'data_dir', 'intrinsics', 'camera'):
    assert name not in gen, name


def test_the_recipe_keeps_the_paper_split_and_uses_no_ground_truth():
  gen, train = _values(GEN_FLAGS), _values(TRAIN_FLAGS)
  assert gen.get('sample_every', '5') == '5'
  assert gen.get('test_split', 'interleaved') == 'interleaved'
  assert gen.get('rectify', 'none') != 'groundtruth'
  assert 'train_steps' in train
  for name in ('val_list', 'pretrained_ckpt', 'epochs'):
    assert name not in train, name


def test_the_train_flagfile_parses_into_a_config():
  code = (
      'import sys\n'
      'from vid2depth_indoor import train, app_flags\n'
      'argv = app_flags.expand_flagfiles(["train.py", "--flagfile=" + sys.argv[1],\n'
      '                                   "--data_dir=d", "--checkpoint_dir=c"])\n'
      'train.FLAGS(argv)\n'
      'e = train.experiment_from_flags()\n'
      'print(e.data.img_width, e.data.img_height, e.loss.min_reprojection, e.loss.automask,\n'
      '      e.loss.smooth_normalization, e.model.batch_norm_decay, e.train.train_steps,\n'
      '      e.model.disp_activation, e.train.learning_rate_decay, e.loss.disp_normalization)\n')
  out = subprocess.run([sys.executable, '-c', code, TRAIN_FLAGS], cwd=ROOT, check=True,
                       capture_output=True, text=True).stdout.split()
  train = _values(TRAIN_FLAGS)
  assert out[:2] == [train['img_width'], train['img_height']]
  assert out[2:4] == [str('min_reprojection' in train), str('automask' in train)]
  assert out[4] == train['smooth_normalization']
  assert float(out[5]) == float(train['batch_norm_decay'])
  assert int(out[6]) == int(train['train_steps'])
  assert out[7:] == [train.get('disp_activation', 'sigmoid'),
                     train.get('learning_rate_decay', 'none'),
                     train.get('disp_normalization', 'none')]
