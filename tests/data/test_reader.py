"""vid2depth_indoor/data/reader.py: the tf.data pipeline over gen_data output."""

import numpy as np
import pytest
from PIL import Image

from vid2depth_indoor.config import DataConfig
from vid2depth_indoor.data import format as data_format
from vid2depth_indoor.data import reader

W, H, S = 64, 32, 3
COLOURS = [(200, 30, 40), (20, 180, 60), (40, 50, 220)]  # frame i of every hand-made strip
K = data_format.intrinsics_matrix(40.0, 38.0, 31.5, 15.5)


def _hand_made(tmp_path, count=6, size=(S * W, H)):
  """A data dir whose strips are three flat colour frames, with known intrinsics."""
  entries = []
  for n in range(count):
    frames = [np.full((size[1], size[0] // S, 3), c, np.uint8) for c in COLOURS]
    strip = data_format.make_strip(frames)
    data_format.write_snippet(str(tmp_path), 'seq', f'{n}.0', strip, K)
    entries.append(('seq', f'{n}.0'))
  data_format.write_split_list(str(tmp_path / 'train.txt'), entries)
  return DataConfig(data_dir=str(tmp_path), img_width=W, img_height=H, seq_length=S,
                    batch_size=4)


def test_batches_shapes_and_intrinsics_pyramid(synthetic_data_dir):
  config = DataConfig(data_dir=str(synthetic_data_dir), img_width=W, img_height=H, batch_size=4)
  assert reader.steps_per_epoch(config) == 13 // 4
  batch = next(iter(reader.make_dataset(config)))
  assert batch['image_stack'].shape == (4, H, W, 9)
  assert batch['intrinsics'].shape == (4, 4, 3, 3) == batch['intrinsics_inv'].shape
  stack = batch['image_stack'].numpy()
  assert stack.dtype == np.float32 and stack.min() >= 0.0 and stack.max() <= 1.0
  eye = np.broadcast_to(np.eye(3), (4, 4, 3, 3))
  np.testing.assert_allclose(batch['intrinsics'].numpy() @ batch['intrinsics_inv'].numpy(), eye,
                             atol=1e-5)


def test_eval_pass_is_exact_and_ordered(synthetic_data_dir):
  config = DataConfig(data_dir=str(synthetic_data_dir), img_width=W, img_height=H, batch_size=4)
  batches = list(reader.make_dataset(config, training=False))
  assert [b['image_stack'].shape[0] for b in batches] == [4, 4, 4, 1]  # last batch kept
  entries = data_format.read_split_list(str(synthetic_data_dir / 'train.txt'))
  jpg, cam = data_format.snippet_paths(str(synthetic_data_dir), *entries[1])
  with Image.open(jpg) as im:
    ref = data_format.strip_to_stack(np.asarray(im), S).astype(np.float32) / 255.0
  got = batches[0]['image_stack'].numpy()[1]
  # TF's decode_jpeg (the original's, with TF's default DCT and chroma upsampling) and PIL's
  # decoder differ by a few levels at colour edges.
  assert np.abs(got - ref).max() <= 4.5 / 255 and np.abs(got - ref).mean() < 1.5 / 255
  assert np.abs(batches[0]['image_stack'].numpy()[2] - ref).mean() > 5 / 255  # another one
  k = data_format.read_cam_file(cam)
  pyramid = batches[0]['intrinsics'].numpy()[1]
  for s in range(4):  # fx, fy, cx, cy / 2**s, nothing else changes
    expected = k.copy()
    expected[:2] /= 2 ** s
    np.testing.assert_allclose(pyramid[s], expected, rtol=1e-6)


def test_channel_layout_frame_i_at_channels_3i(tmp_path):
  config = _hand_made(tmp_path)
  stack = next(iter(reader.make_dataset(config, training=False)))['image_stack'].numpy()
  for i, colour in enumerate(COLOURS):
    np.testing.assert_allclose(stack[..., 3 * i:3 * i + 3].mean(axis=(0, 1, 2)),
                               np.array(colour) / 255.0, atol=3 / 255)


def test_flip_images_mirrors_frames_and_cx(tmp_path):
  config = _hand_made(tmp_path)
  flipped_config = DataConfig(**{**config.__dict__, 'flip_images': True})
  plain = next(iter(reader.make_dataset(config, training=False)))
  flipped = next(iter(reader.make_dataset(flipped_config, training=False)))
  np.testing.assert_array_equal(flipped['image_stack'].numpy(),
                                plain['image_stack'].numpy()[:, :, ::-1])
  cx = flipped['intrinsics'].numpy()[:, 0, 0, 2]
  np.testing.assert_allclose(cx, W - 1 - K[0, 2], rtol=1e-6)
  # At scale s the pyramid divides the flipped cx by 2**s (no half-pixel term).
  np.testing.assert_allclose(flipped['intrinsics'].numpy()[:, 2, 0, 2], (W - 1 - K[0, 2]) / 4,
                             rtol=1e-6)


def test_training_is_deterministic_given_the_seed(synthetic_data_dir):
  base = dict(data_dir=str(synthetic_data_dir), img_width=W, img_height=H, batch_size=4)

  def first_batches(seed):
    it = iter(reader.make_dataset(DataConfig(seed=seed, **base)))
    return [next(it) for _ in range(4)]

  a, b, c = first_batches(3), first_batches(3), first_batches(4)
  for x, y in zip(a, b):
    np.testing.assert_array_equal(x['image_stack'].numpy(), y['image_stack'].numpy())
    np.testing.assert_array_equal(x['intrinsics'].numpy(), y['intrinsics'].numpy())
  assert not np.array_equal(a[0]['image_stack'].numpy(), c[0]['image_stack'].numpy())
  # Augmented: intrinsics differ between examples (random scale/crop), within the ranges.
  k = np.concatenate([x['intrinsics'].numpy()[:, 0] for x in a])
  ref = data_format.read_cam_file(data_format.snippet_paths(
      str(synthetic_data_dir), *data_format.read_split_list(
          str(synthetic_data_dir / 'train.txt'))[0])[1])
  ratio = k[:, 0, 0] / ref[0, 0]
  assert ratio.min() >= 1.0 and ratio.max() <= 1.15 and ratio.std() > 0.01


def test_shuffle_covers_the_data(tmp_path):
  # Without augmentation, one epoch's worth of training examples are the snippets reordered.
  config = _hand_made(tmp_path, count=8)
  tagged = []
  for n in range(8):  # give each strip a distinct brightness to recognise it
    frames = [np.full((H, W, 3), 20 + 25 * n, np.uint8) for _ in range(S)]
    data_format.write_snippet(str(tmp_path), 'seq', f'{n}.0', data_format.make_strip(frames), K)
    tagged.append(20 + 25 * n)
  config = DataConfig(**{**config.__dict__, 'augment': False, 'batch_size': 2})
  it = iter(reader.make_dataset(config))
  seen = [round(float(v) * 255) for _ in range(8) for v in
          next(it)['image_stack'].numpy()[:, 0, 0, 0]]
  assert sorted(set(seen)) == sorted(set(min(tagged, key=lambda t: abs(t - s)) for s in seen))
  assert seen[:8] != tagged  # not in file order


def test_errors_are_one_line_and_name_the_file(tmp_path):
  config = DataConfig(data_dir=str(tmp_path), img_width=W, img_height=H)
  with pytest.raises(reader.DataError, match='train.txt.*gen_data'):
    reader.make_dataset(config)
  (tmp_path / 'train.txt').write_text('')
  with pytest.raises(reader.DataError, match='no snippets'):
    reader.steps_per_epoch(config)
  wrong = _hand_made(tmp_path / 'wrong', size=(S * 32, H))
  with pytest.raises(reader.DataError, match=r'0\.0\.jpg.*96x32.*192x32'):
    reader.make_dataset(wrong)
  few = _hand_made(tmp_path / 'few', count=2)
  with pytest.raises(reader.DataError, match='batch_size=4'):
    reader.make_dataset(few)
  assert issubclass(reader.DataError, ValueError)
  (tmp_path / 'few' / 'seq' / '1.0_cam.txt').write_text('1,2')
  with pytest.raises(reader.DataError, match='1.0.jpg'):
    reader.make_dataset(few, training=False)
