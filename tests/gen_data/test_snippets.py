"""The split: training frames, snippets (target in the middle) and test frames."""

import numpy as np
import pytest
from PIL import Image

from gen_data import snippets
from tests.gen_data import fakes
from vid2depth_indoor.data import format as data_format


def _vid2depth_snippet(target, seq_length, step):
  # vid2depth's gen_data (spec section 1): half = floor((S-1)/2)*k, end = t + half,
  # start = end - (S-1)*k; frames start, start+k, ..., end.
  end = target + (seq_length - 1) // 2 * step
  start = end - (seq_length - 1) * step
  return list(range(start, end + 1, step))


@pytest.mark.parametrize('seq_length', [2, 3, 4, 5])
def test_target_position_is_vid2depths(seq_length):
  snippet = _vid2depth_snippet(50, seq_length, 5)
  assert snippet[snippets.target_position(seq_length)] == 50


def test_one_in_five_of_200_frames_gives_38_snippets():
  plan = snippets.plan_split(200, 3, 5)
  assert plan.train_frames == tuple(range(0, 200, 5))
  assert len(plan.snippets) == 38
  assert plan.snippets[0] == (0, 5, 10) and plan.snippets[-1] == (185, 190, 195)
  assert plan.targets(3)[:2] == [5, 10]
  assert len(plan.test_frames) == 160
  assert not set(plan.test_frames) & set(plan.train_frames)


def test_block_split_keeps_training_away_from_the_test_block():
  plan = snippets.plan_split(200, 3, 5, 'block', 0.2)
  assert plan.test_frames == tuple(range(160, 200))
  assert max(max(s) for s in plan.snippets) < 160
  assert len(plan.snippets) == 30  # training frames 0..155 (32) -> 30 snippets


def test_min_frames():
  assert snippets.min_frames(3, 5) == 11
  assert len(snippets.plan_split(11, 3, 5).snippets) == 1
  assert len(snippets.plan_split(10, 3, 5).snippets) == 0


def test_gen_data_on_200_frames(tmp_path):
  seq = fakes.write_sequence(tmp_path / 'seq', 200, skip_depth=[7])
  summary, _ = fakes.generate(seq, tmp_path / 'out', num_threads=2)
  names = fakes.stamps(seq)
  train = fakes.read_lines(tmp_path / 'out' / 'train.txt')
  assert len(train) == 38 and summary.num_train == 38
  # frame_id = the target's rgb timestamp; the targets are frames 5, 10, ..., 190.
  assert train == [f'seq {names[i]}' for i in range(5, 195, 5)]
  assert not (tmp_path / 'out' / 'val.txt').exists()
  dataset_dir, tests = data_format.read_test_list(str(tmp_path / 'out' / 'test.txt'))
  assert dataset_dir == str(seq)
  assert [t.timestamp for t in tests] == [names[i] for i in range(200) if i % 5]
  assert tests[5].timestamp == names[7] and tests[5].depth_path is None  # no depth frame
  assert tests[0].rgb_path == f'rgb/{names[1]}.png'
  assert tests[0].depth_path == 'depth/%.6f.png' % (1000 + 1 / 30 + 0.003)
  # The strip of the first snippet: frames 0, 5, 10 resized with PIL bilinear, side by side.
  with Image.open(tmp_path / 'out' / 'seq' / f'{names[5]}.jpg') as im:
    strip = np.asarray(im).astype(float)
  ref = np.concatenate([data_format.resize_image(fakes.frame_image(i), 32, 16) for i in (0, 5, 10)],
                       axis=1).astype(float)
  assert strip.shape == ref.shape == (16, 96, 3)
  # JPEG (PIL defaults: 4:2:0 chroma) keeps luminance within a few levels; each third of the
  # strip matches its own frame far better than any other frame.
  luma = np.array([0.299, 0.587, 0.114])
  error = np.abs(strip @ luma - ref @ luma)
  assert error.mean() < 4
  other = data_format.resize_image(fakes.frame_image(1), 32, 16).astype(float) @ luma
  assert np.abs(strip[:, :32] @ luma - other).mean() > 4 * error[:, :32].mean()
  cam = (tmp_path / 'out' / 'seq' / f'{names[5]}_cam.txt').read_text()
  assert cam == '25.000000,0.,16.000000,0.,16.666667,8.000000,0.,0.,1.'  # 50*32/64, 32*32/64, ...


def test_val_fraction_is_reproducible(tmp_path):
  seq = fakes.write_sequence(tmp_path / 'seq', 60)
  a, _ = fakes.generate(seq, tmp_path / 'a', sample_every=1, val_fraction=0.3)
  b, _ = fakes.generate(seq, tmp_path / 'b', sample_every=1, val_fraction=0.3)
  val_a = fakes.read_lines(tmp_path / 'a' / 'val.txt')
  assert val_a == fakes.read_lines(tmp_path / 'b' / 'val.txt')
  assert a.num_train + a.num_val == 58 and 5 <= a.num_val <= 30
  assert not set(val_a) & set(fakes.read_lines(tmp_path / 'a' / 'train.txt'))


def test_static_snippets_skipped_only_when_asked(tmp_path):
  # Ground truth: the camera stands still for the first second, then moves at 1 m/s.
  seq = fakes.write_sequence(tmp_path / 'seq', 60, groundtruth=False)
  lines = ['%.4f %.4f 0 0 0 0 0 1' % (1000 + k * 0.01, max(0.0, k * 0.01 - 1.0))
           for k in range(205)]
  (seq / 'groundtruth.txt').write_text('\n'.join(lines) + '\n')
  kept, _ = fakes.generate(seq, tmp_path / 'a')
  assert kept.num_static_skipped == 0 and kept.num_train == 10
  skipped, reporter = fakes.generate(seq, tmp_path / 'b', static_min_translation=0.1)
  # Snippets ending by frame 30 (t = 1 s) do not move; the first snippet that moves >= 0.1 m
  # ends at frame 35 (0.17 m) - targets 5..25 are skipped.
  assert skipped.num_static_skipped == 5 and skipped.num_train == 5
  names = fakes.stamps(seq)
  assert fakes.read_lines(tmp_path / 'b' / 'train.txt')[0] == f'seq {names[30]}'
  with pytest.raises(Exception, match='static'):
    fakes.generate(seq, tmp_path / 'c', static_min_translation=5.0)
