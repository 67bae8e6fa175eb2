"""--snippet_stride: snippets of training frames N apart (and unions of strides)."""

import pytest

from gen_data import snippets
from tests.gen_data import fakes
from vid2depth_indoor import config as config_lib


def test_stride_one_is_the_default_split():
  assert snippets.plan_split(200, 3, 5, snippet_strides=(1,)) == snippets.plan_split(200, 3, 5)
  assert set(snippets.plan_split(200, 3, 5).strides) == {1}


def test_stride_two_takes_every_other_training_frame():
  plan = snippets.plan_split(30, 3, 5, snippet_strides=(2,))
  assert plan.train_frames == (0, 5, 10, 15, 20, 25)
  assert plan.snippets == ((0, 10, 20), (5, 15, 25))
  assert plan.strides == (2, 2)
  assert plan.test_frames == snippets.plan_split(30, 3, 5).test_frames


def test_a_list_of_strides_is_the_union():
  plan = snippets.plan_split(30, 3, 5, snippet_strides=(1, 2))
  assert plan.snippets == ((0, 5, 10), (5, 10, 15), (10, 15, 20), (15, 20, 25),
                           (0, 10, 20), (5, 15, 25))
  assert plan.strides == (1, 1, 1, 1, 2, 2)
  plan = snippets.plan_split(30, 2, 5, snippet_strides=(3,))
  assert plan.snippets == ((0, 15), (5, 20), (10, 25))


def test_block_split_with_stride_never_touches_the_block():
  plan = snippets.plan_split(40, 3, 5, 'block', 0.25, snippet_strides=(2,))
  assert plan.test_frames == tuple(range(30, 40))
  assert plan.snippets == ((0, 10, 20), (5, 15, 25))


def test_min_frames_and_names():
  assert snippets.min_frames(3, 5, 2) == 21
  assert len(snippets.plan_split(21, 3, 5, snippet_strides=(2,)).snippets) == 1
  assert len(snippets.plan_split(20, 3, 5, snippet_strides=(2,)).snippets) == 0
  assert snippets.snippet_name('1.5', 1) == '1.5' and snippets.snippet_name('1.5', 2) == '1.5_s2'


@pytest.mark.parametrize('value', ['0', '-1', 'two', '1,,2', '1,1', ''])
def test_bad_strides_are_one_line_errors(value):
  with pytest.raises(config_lib.ConfigError, match='snippet_stride') as e:
    config_lib.GenDataConfig(snippet_stride=value)
  assert '\n' not in str(e.value) and '--snippet_stride=1,2' in str(e.value)


def test_gen_data_writes_both_strides(tmp_path):
  seq = fakes.write_sequence(tmp_path / 'seq', 30)
  summary, _ = fakes.generate(seq, tmp_path / 'out', snippet_stride='1,2')
  names = fakes.stamps(seq)
  train = fakes.read_lines(tmp_path / 'out' / 'train.txt')
  assert train == ([f'seq {names[i]}' for i in (5, 10, 15, 20)] +
                   [f'seq {names[i]}_s2' for i in (10, 15)])
  assert summary.num_train == 6 and summary.num_test == 24
  for line in train:
    assert (tmp_path / 'out' / 'seq' / f'{line.split()[1]}.jpg').exists()


def test_too_short_for_the_stride_names_the_flag(tmp_path):
  seq = fakes.write_sequence(tmp_path / 'seq', 15)
  with pytest.raises(Exception, match='--snippet_stride=2'):
    fakes.generate(seq, tmp_path / 'out', snippet_stride='2')
