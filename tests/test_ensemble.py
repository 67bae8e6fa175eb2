"""ELWF, member normalisation, post-processing and filters (vid2depth_indoor/ensemble.py).

The members are small fake SavedModels with known outputs (fake_member_dir): disparity
offset + gain * R / 255 + slope * x, where R is the image's red channel and x the pixel column,
so that a missing or doubled mirror of the input (R) or of the output (x ramp) shows. The
expectations are written out by hand in numpy (and scipy for the filters).
"""

import os

import numpy as np
import pytest
import scipy.ndimage
import tensorflow as tf

from tests.conftest import require_op_library
from vid2depth_indoor import config as config_lib
from vid2depth_indoor import ensemble
from vid2depth_indoor import export_lib

HEIGHT, WIDTH = 32, 64


class _FakeDepthModule(tf.Module):
  """The `depth` signature of export_lib's SavedModels, with a known function."""

  def __init__(self, offset, gain, slope, config_path):
    super().__init__()
    self.offset = tf.Variable(offset, dtype=tf.float32)
    self.config_asset = tf.saved_model.Asset(config_path)

    @tf.function(input_signature=[export_lib.image_spec(3, 'image')])
    def depth(image):
      red = tf.cast(image[..., :1], tf.float32) / 255.0
      x = tf.cast(tf.range(tf.shape(image)[2]), tf.float32)[None, None, :, None]
      disparity = self.offset + gain * red + slope * x
      return {'depth': 1.0 / disparity, 'disparity': disparity}

    self.depth = depth


def fake_member_dir(directory, offset, gain, slope, flipped=False, height=HEIGHT, width=WIDTH):
  """Writes a fake member SavedModel (with a config asset) and returns its folder."""
  experiment = config_lib.ExperimentConfig(
      data=config_lib.DataConfig(img_height=height, img_width=width, flip_images=flipped))
  config_dir = os.path.join(str(directory) + '_config')
  config_path = config_lib.save_config(experiment, config_dir)
  module = _FakeDepthModule(offset, gain, slope, config_path)
  concrete = module.depth.get_concrete_function()
  export_lib.save_module(module, str(directory), {'depth': concrete, 'serving_default': concrete})
  return str(directory)


def fake_disparity(image, offset, gain, slope):
  """The fake member's disparity in numpy: float64 [B, H, W]."""
  red = image[..., 0].astype(np.float64) / 255.0
  x = np.arange(image.shape[2], dtype=np.float64)[None, None, :]
  return offset + gain * red + slope * x


A = dict(offset=1.0, gain=0.5, slope=0.01)   # unflipped-trained
B = dict(offset=2.0, gain=1.0, slope=0.02)   # flipped-trained


@pytest.fixture(scope='module')
def member_dirs(module_tmp):
  root = module_tmp('members')
  return (fake_member_dir(root / 'unflipped', **A),
          fake_member_dir(root / 'flipped', **B, flipped=True))


@pytest.fixture(scope='module')
def image():
  rng = np.random.default_rng(3)
  return rng.integers(0, 256, (2, HEIGHT, WIDTH, 3), dtype=np.uint8)


def run_pipeline(members, image, **options):
  options.setdefault('filter', 'none')
  pipeline = ensemble.make_pipeline(members, config_lib.EnsembleConfig(**options))
  return {k: v.numpy()[..., 0] for k, v in pipeline(tf.constant(image)).items()}


def test_members_read_flip_from_config(member_dirs):
  members = ensemble.load_members(member_dirs)
  assert [m.flipped for m in members] == [False, True]
  assert (members[0].height, members[0].width) == (HEIGHT, WIDTH)


def test_elwf_mirror_mode_is_mean_of_aligned_members(member_dirs, image):
  members = ensemble.load_members(member_dirs)
  out = run_pipeline(members, image, flip_mode='mirror')
  # Flipped member on the mirrored image: column x of its output sees R[:, W-1-x] and ramp x;
  # mirrored back, column x holds R[:, x] and ramp W-1-x.
  red = image[..., 0] / 255.0
  x = np.arange(WIDTH)[None, None, :]
  d_a = 1.0 + 0.5 * red + 0.01 * x
  d_b_back = 2.0 + 1.0 * red + 0.02 * (WIDTH - 1 - x)
  expected = (d_a + d_b_back) / 2
  np.testing.assert_allclose(out['disparity'], expected, rtol=1e-6)
  np.testing.assert_allclose(out['depth'], 1.0 / expected, rtol=1e-6)


def test_elwf_direct_mode_feeds_image_as_is(member_dirs, image):
  members = ensemble.load_members(member_dirs)
  out = run_pipeline(members, image, flip_mode='direct')
  expected = (fake_disparity(image, **A) + fake_disparity(image, **B)) / 2
  np.testing.assert_allclose(out['disparity'], expected, rtol=1e-6)
  mirrored = run_pipeline(members, image, flip_mode='mirror')['disparity']
  assert np.abs(mirrored - expected).max() > 0.1  # The two modes really differ here.


def test_median_member_normalization(member_dirs, image):
  members = ensemble.load_members(member_dirs)
  out = run_pipeline(members, image, flip_mode='direct', member_normalization='median')
  d_a, d_b = fake_disparity(image, **A), fake_disparity(image, **B)
  expected = np.stack([(d_a[i] / np.median(d_a[i]) + d_b[i] / np.median(d_b[i])) / 2
                       for i in range(len(image))])
  np.testing.assert_allclose(out['disparity'], expected, rtol=1e-5)


@pytest.mark.parametrize('n', [7, 8])
def test_image_median_matches_numpy(n):
  values = np.random.default_rng(n).normal(size=(3, n, 1, 1)).astype(np.float32)
  got = ensemble.image_median(tf.constant(values)).numpy().reshape(-1)
  np.testing.assert_allclose(got, np.median(values.reshape(3, -1), axis=1), rtol=1e-6)


def test_post_process_hand_built(member_dirs, image):
  members = ensemble.load_members(member_dirs[:1])
  out = run_pipeline(members, image, combine='pp')['disparity']
  red = image[..., 0] / 255.0
  d = 1.0 + 0.5 * red + 0.01 * np.arange(WIDTH)
  d_ff = 1.0 + 0.5 * red + 0.01 * (WIDTH - 1 - np.arange(WIDTH))
  expected = np.empty_like(d)
  for x in range(WIDTH):
    u = x / (WIDTH - 1)
    # Left weight: 1 up to 5% of the width, 0 from 10%, linear in between; right mirrored.
    wl = 1.0 if u <= 0.05 else 0.0 if u >= 0.10 else (0.10 - u) / 0.05
    v = 1.0 - u
    wr = 1.0 if v <= 0.05 else 0.0 if v >= 0.10 else (0.10 - v) / 0.05
    expected[..., x] = wl * d[..., x] + wr * d_ff[..., x] + (1 - wl - wr) * 0.5 * (
        d[..., x] + d_ff[..., x])
  np.testing.assert_allclose(out, expected, rtol=1e-6)
  # The pinned edges: left column from the unflipped input, right from the mirrored-back one.
  np.testing.assert_allclose(out[..., 0], d[..., 0], rtol=1e-6)
  np.testing.assert_allclose(out[..., -1], d_ff[..., -1], rtol=1e-6)
  np.testing.assert_allclose(out[..., 32], 0.5 * (d[..., 32] + d_ff[..., 32]), rtol=1e-6)


def test_pp_needs_exactly_one_member(member_dirs):
  members = ensemble.load_members(member_dirs)
  with pytest.raises(ensemble.EnsembleError, match='ONE model'):
    ensemble.make_pipeline(members, config_lib.EnsembleConfig(combine='pp', filter='none'))


def test_members_of_different_sizes_are_refused(member_dirs, tmp_path):
  other = fake_member_dir(tmp_path / 'small', **A, height=16, width=32)
  members = ensemble.load_members([member_dirs[0], other])
  with pytest.raises(ensemble.EnsembleError, match='different image sizes'):
    ensemble.make_pipeline(members, config_lib.EnsembleConfig(filter='none'))


def test_not_a_saved_model_is_a_clear_error(tmp_path):
  with pytest.raises(export_lib.ExportError, match='not a SavedModel'):
    ensemble.load_members([str(tmp_path)])


def test_members_run_inside_one_function(member_dirs):
  members = ensemble.load_members(member_dirs)
  pipeline = ensemble.make_pipeline(members, config_lib.EnsembleConfig(filter='none'))
  graph = pipeline.get_concrete_function().graph
  calls = [op for op in graph.get_operations()
           if op.type in ('PartitionedCall', 'StatefulPartitionedCall')]
  assert len(calls) == 2  # One call per member, in one graph (run concurrently by TF).


def test_max_filter_pipeline_export_equals_functions_and_scipy(member_dirs, image, tmp_path):
  members = ensemble.load_members(member_dirs)
  options = config_lib.EnsembleConfig(filter='max', filter_size=5)
  export_dir = ensemble.export_pipeline(members, options, str(tmp_path / 'pipeline'))
  assert 'MedianFilter2D' not in export_lib.op_types(export_dir)  # Stock ops only.
  loaded = export_lib.load(export_dir)
  out = loaded.depth(image)['disparity'][..., 0]
  mean = run_pipeline(members, image)['disparity']
  direct = ensemble.max_filter(tf.constant(mean[..., None], tf.float32), 5).numpy()[..., 0]
  np.testing.assert_allclose(out, direct, rtol=1e-6)
  expected = np.stack([scipy.ndimage.maximum_filter(m, size=5, mode='reflect') for m in mean])
  np.testing.assert_allclose(out, expected, rtol=1e-6)
  assert not loaded.flipped  # The pipeline takes the image as is.
  assert ensemble.read_pipeline_description(export_dir)['ensemble']['filter'] == 'max'


def test_median_filter_pipeline_export_equals_functions_and_scipy(member_dirs, image, tmp_path):
  require_op_library('filters')
  members = ensemble.load_members(member_dirs)
  options = config_lib.EnsembleConfig(filter='median', filter_size=7)
  export_dir = ensemble.export_pipeline(members, options, str(tmp_path / 'pipeline'))
  assert 'MedianFilter2D' in export_lib.op_types(export_dir)
  out = export_lib.load(export_dir).depth(image)['disparity'][..., 0]
  mean = run_pipeline(members, image)['disparity']
  direct = ensemble.median_filter(tf.constant(mean[..., None], tf.float32), 7).numpy()[..., 0]
  np.testing.assert_array_equal(out, direct)
  expected = np.stack([scipy.ndimage.median_filter(m.astype(np.float32), size=7, mode='reflect')
                       for m in mean])
  np.testing.assert_allclose(out, expected, rtol=1e-6)


def test_colorize_disparity_normalises_by_percentile():
  lut = ensemble.colormap_lut('plasma')
  assert lut.shape == (256, 3) and lut.dtype == np.uint8
  disparity = np.linspace(0.0, 2.0, 100, dtype=np.float32).reshape(10, 10)
  rgb = ensemble.colorize_disparity(disparity, lut, percentile=50.0)
  assert rgb.shape == (10, 10, 3)
  np.testing.assert_array_equal(rgb[0, 0], lut[0])
  np.testing.assert_array_equal(rgb[-1, -1], lut[255])  # Above the 50th percentile: clipped.
  with pytest.raises(ensemble.EnsembleError, match='colormap'):
    ensemble.colormap_lut('no_such_map')


def test_depth_png_scaling_and_clipping():
  depth = np.array([[1.0, 2.5], [20.0, 0.0]])
  values, clipped = ensemble.depth_to_png(depth, 5000.0)
  np.testing.assert_array_equal(values, [[5000, 12500], [65535, 0]])
  assert values.dtype == np.uint16 and clipped == 1
  gt = np.zeros((4, 4))
  gt[:2, :2] = 2.0  # Only the top-left prediction pixel has ground truth (nearest sampling).
  assert ensemble.scale_to_ground_truth(np.array([[4.0, 1.0], [1.0, 1.0]]), gt) == 0.5
  assert np.isnan(ensemble.scale_to_ground_truth(np.ones((2, 2)), np.zeros((4, 4))))
