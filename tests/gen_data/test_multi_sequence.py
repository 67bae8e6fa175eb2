"""Several sequences in one gen_data run (--dataset_dir=A,B) and readers of a multi-block test.txt."""

import os

import pytest

from gen_data import pipeline
from tests.gen_data import fakes
from vid2depth_indoor.data import format as data_format
from vid2depth_indoor.evaluation import rgbd


def test_folder_names_keep_unique_names_and_number_repeats():
  assert pipeline.folder_names(['a', 'b']) == ['a', 'b']
  assert pipeline.folder_names(['seq', 'seq', 'seq']) == ['seq', 'seq_2', 'seq_3']
  # A repeat never takes the name of another sequence.
  assert pipeline.folder_names(['seq', 'seq', 'seq_2']) == ['seq', 'seq_3', 'seq_2']


@pytest.fixture
def two_sequences(tmp_path):
  # Two copies of one fake sequence (same folder name, same frames), 40 frames each, at
  # different clock times so that their test timestamps differ.
  a = fakes.write_sequence(tmp_path / 'a' / 'seq', 40, start=1000.0)
  b = fakes.write_sequence(tmp_path / 'b' / 'seq', 40, start=2000.0)
  summary, reporter = fakes.generate(f'{a},{b}', tmp_path / 'out')
  return a, b, tmp_path / 'out', summary, reporter


def test_each_sequence_is_cut_on_its_own(two_sequences):
  a, b, out, summary, reporter = two_sequences
  assert summary.num_sequences == 2 and summary.folder == 'seq,seq_2'
  # 40 frames at sample_every=5: 8 training frames, 6 snippets per sequence; snippets across
  # the two would make 14 of the 16 training frames in a row.
  assert summary.num_planned == 12 and summary.num_train == 12
  names_a, names_b = fakes.stamps(a), fakes.stamps(b)
  train = fakes.read_lines(out / 'train.txt')
  assert train == ([f'seq {names_a[i]}' for i in range(5, 35, 5)] +
                   [f'seq_2 {names_b[i]}' for i in range(5, 35, 5)])
  for line in train:
    folder, frame_id = line.split()
    assert (out / folder / f'{frame_id}.jpg').exists()
    assert (out / folder / f'{frame_id}_cam.txt').exists()
  assert not reporter.warnings


def test_test_list_has_one_block_per_sequence(two_sequences):
  a, b, out, summary, _ = two_sequences
  lines = (out / 'test.txt').read_text().splitlines()
  headers = [i for i, line in enumerate(lines) if line.startswith('#')]
  assert headers == [0, 33] and lines[0] == f'# dataset_dir={a}' and lines[33] == f'# dataset_dir={b}'
  blocks = data_format.read_test_blocks(str(out / 'test.txt'))
  assert [blk.dataset_dir for blk in blocks] == [str(a), str(b)]
  assert [len(blk.frames) for blk in blocks] == [32, 32] and summary.num_test == 64
  names_b = fakes.stamps(b)
  assert blocks[1].frames[0].timestamp == names_b[1]
  assert blocks[1].frames[0].rgb_path == f'rgb/{names_b[1]}.png'


def test_load_test_frames_returns_both_blocks_with_their_own_paths(two_sequences):
  a, b, out, _, _ = two_sequences
  root, frames = rgbd.load_test_frames(str(out / 'test.txt'))
  assert root == str(a) and len(frames) == 64
  names_a, names_b = fakes.stamps(a), fakes.stamps(b)
  assert frames[0].rgb_path == os.path.join(str(a), f'rgb/{names_a[1]}.png')
  assert frames[32].rgb_path == os.path.join(str(b), f'rgb/{names_b[1]}.png')
  assert frames[32].depth_path.startswith(str(b) + os.sep)
  assert all(os.path.exists(f.rgb_path) and os.path.exists(f.depth_path) for f in frames)
  blocks = rgbd.load_test_blocks(str(out))
  assert [d for d, _ in blocks] == [str(a), str(b)]
  assert [f for _, fs in blocks for f in fs] == frames
  # read_test_list (ELWF's reader) keeps working: several blocks come back with absolute paths.
  first, entries = data_format.read_test_list(str(out / 'test.txt'))
  assert first == str(a)
  assert [os.path.join(first, e.rgb_path) for e in entries] == [f.rgb_path for f in frames]


def test_dataset_dir_override_is_refused_for_several_blocks(two_sequences, tmp_path):
  _, _, out, _, _ = two_sequences
  with pytest.raises(rgbd.FormatError, match='--dataset_dir overrides') as e:
    rgbd.load_test_frames(str(out / 'test.txt'), dataset_dir=str(tmp_path))
  assert '\n' not in str(e.value)


def test_one_block_lists_are_unchanged(tmp_path):
  seq = fakes.write_sequence(tmp_path / 'seq', 20)
  fakes.generate(seq, tmp_path / 'out')
  lines = (tmp_path / 'out' / 'test.txt').read_text().splitlines()
  assert [line for line in lines if line.startswith('#')] == [f'# dataset_dir={seq}']
  dataset_dir, tests = data_format.read_test_list(str(tmp_path / 'out' / 'test.txt'))
  assert dataset_dir == str(seq) and not os.path.isabs(tests[0].rgb_path)


def test_shared_timestamps_across_sequences_warn(tmp_path):
  a = fakes.write_sequence(tmp_path / 'a' / 'seq', 20)
  b = fakes.write_sequence(tmp_path / 'b' / 'other', 20)
  summary, reporter = fakes.generate(f'{a},{b}', tmp_path / 'out')
  assert summary.folder == 'seq,other'
  assert any('share their rgb timestamp' in w for w in reporter.warnings)


def test_evaluate_refuses_dataset_dir_for_several_blocks(two_sequences, tmp_path):
  import subprocess  # pylint: disable=import-outside-toplevel
  import sys  # pylint: disable=import-outside-toplevel
  _, _, out, _, _ = two_sequences
  script = os.path.join(os.path.dirname(__file__), '..', '..', 'vid2depth_indoor', 'evaluate.py')
  result = subprocess.run([sys.executable, script, f'--test_list={out / "test.txt"}',
                           f'--dataset_dir={tmp_path}', f'--predictions=p={tmp_path}'],
                          capture_output=True, text=True, timeout=120, check=False)
  assert result.returncode != 0
  assert result.stderr.strip().splitlines()[-1].endswith(
      'drop --dataset_dir and fix each block\'s "# dataset_dir=" line instead')
