"""Tests of losses.total.compute_losses: pairs and signs, both modes against an independent numpy
pipeline, zero on identical frames, gradients, dtype refusal and the 3D-loss hook."""

import sys
import types

import numpy as np
import pytest
import tensorflow as tf

from tests.geometry import numpy_reference
from vid2depth_indoor import config
from vid2depth_indoor import geometry
from vid2depth_indoor import losses as losses_pkg
from vid2depth_indoor.losses import total

B, H, W, S = 2, 32, 64, 3
K = np.array([[40.0, 0, 31.7], [0, 37.0, 15.2], [0, 0, 1]])


def _intrinsics(k=K, batch=B):
  pyramid = geometry.intrinsics_pyramid(tf.constant(np.tile(k, (batch, 1, 1)), tf.float32), 4)
  return pyramid, geometry.invert_intrinsics(pyramid)


def _inputs(seed, seq_length=S):
  rng = np.random.default_rng(seed)
  # Smooth random images: a few sinusoids, so that warps and SSIM see structure, not noise.
  ys, xs = np.mgrid[0:H, 0:W]
  stack = np.zeros((B, H, W, 3 * seq_length))
  for c in range(3 * seq_length):
    for b in range(B):
      fx, fy, phase = rng.uniform(0.05, 0.3), rng.uniform(0.05, 0.3), rng.uniform(0, 6)
      stack[b, :, :, c] = 0.5 + 0.4 * np.sin(fx * xs + fy * ys + phase)
  disparities = [[rng.uniform(0.3, 1.0, (B, H // 2 ** s, W // 2 ** s, 1))
                  for s in range(4)] for _ in range(seq_length)]
  ego = np.concatenate([rng.uniform(-0.05, 0.05, (B, seq_length - 1, 3)),
                        rng.uniform(-0.02, 0.02, (B, seq_length - 1, 3))], axis=-1)
  return (stack.astype(np.float32), [[d.astype(np.float32) for d in f] for f in disparities],
          ego.astype(np.float32))


def _numpy_losses(stack, disparities, ego, cfg, legacy):
  """The whole of spec section 5 (and the paper mode) in float64 numpy, written independently."""
  seq_length = len(disparities)
  mid = seq_length - 1 - (seq_length - 1) // 2
  pairs = [(i, j) for i in range(seq_length) for j in range(seq_length)
           if abs(i - j) == 1 and (not legacy or j == mid)]
  reconstr = ssim = smooth = 0.0
  for s in range(4):
    f = 2 ** s
    images_s = numpy_reference.area_downsample(stack, f) if s else stack.astype(np.float64)
    k_s = K.copy()
    k_s[:2] /= f
    for i in ([mid] if legacy else range(seq_length)):
      smooth += numpy_reference.smoothness(disparities[i][s], images_s[..., 3 * i:3 * i + 3]) / f
    for i, j in pairs:
      index = min(i, j)
      sign = -1 if i > j else 1
      if legacy and index >= mid:
        sign = -sign
      if cfg.loss_mode == 'vid2depth':
        images, k_warp, depth = images_s, k_s, 1.0 / disparities[j][s]
      else:
        images, k_warp = stack.astype(np.float64), K
        disp = disparities[j][s].astype(np.float64)
        if s:
          disp = numpy_reference.resize_bilinear_half_pixel(disp, H, W)
        depth = 1.0 / disp
      source, target = images[..., 3 * i:3 * i + 3], images[..., 3 * j:3 * j + 3]
      warped, mask = [], []
      for b in range(B):
        if sign > 0 or cfg.inverse_motion == 'negate':
          transform = numpy_reference.egomotion_matrix(sign * ego[b, index])
        else:
          transform = np.linalg.inv(numpy_reference.egomotion_matrix(ego[b, index]))
        w_b, m_b = numpy_reference.inverse_warp(source[b], depth[b, ..., 0], transform, k_warp,
                                                cfg.mask_edge_rule)
        warped.append(w_b)
        mask.append(m_b[..., None])
      warped, mask = np.stack(warped), np.stack(mask)
      reconstr += np.mean(np.abs(warped - target) * mask)
      ssim += np.mean(numpy_reference.ssim_error(warped, target)
                      * numpy_reference.pool_mask(mask, cfg.ssim_mask_pool))
  total_loss = (cfg.reconstr_weight * reconstr + cfg.ssim_weight * ssim
                + cfg.smooth_weight * smooth)
  return total_loss, {'reconstr': reconstr, 'ssim': ssim, 'smooth': smooth}


def test_middle_index_pairs_and_signs():
  assert [config.middle_frame_index(s) for s in (2, 3, 5)] == [1, 1, 2]
  assert total.frame_pairs(3) == [(0, 1), (1, 0), (1, 2), (2, 1)]
  assert total.frame_pairs(3, legacy_mode=True) == [(0, 1), (2, 1)]
  assert total.frame_pairs(2) == [(0, 1), (1, 0)]
  assert total.frame_pairs(5, legacy_mode=True) == [(1, 2), (3, 2)]
  # (index, sign): vector k is T_{k<-k+1}; the reverse pair uses its inverse.
  assert [total.pair_egomotion_sign(i, j, 3) for i, j in total.frame_pairs(3)] == [
      (0, 1), (0, -1), (1, 1), (1, -1)]
  # Legacy: every vector points from a non-middle frame to the middle.
  assert [total.pair_egomotion_sign(i, j, 3, True) for i, j in total.frame_pairs(3, True)] == [
      (0, 1), (1, 1)]
  assert [total.pair_egomotion_sign(i, j, 5, True) for i, j in total.frame_pairs(5, True)] == [
      (1, 1), (2, 1)]


def static_snippet(seed):
  """S copies of one random frame and a constant disparity 0.5 at every scale: a static scene."""
  frame = np.random.default_rng(seed).uniform(size=(B, H, W, 3)).astype(np.float32)
  stack = np.concatenate([frame] * S, axis=-1)
  disparities = [[np.full((B, H // 2 ** s, W // 2 ** s, 1), 0.5, np.float32) for s in range(4)]
                 for _ in range(S)]
  return stack, disparities


@pytest.mark.parametrize('mode', ['paper', 'vid2depth'])
def test_identical_frames_and_zero_motion_give_zero(mode):
  stack, disparities = static_snippet(0)
  k, k_inv = _intrinsics(np.array([[32.0, 0, 16.0], [0, 32.0, 8.0], [0, 0, 1]]))
  out = total.compute_losses(stack, disparities, np.zeros((B, S - 1, 6), np.float32), k, k_inv,
                             config.LossConfig(loss_mode=mode, icp_weight=0.0))
  assert set(out.terms) == set(total.TERM_NAMES)
  for name, value in out.terms.items():
    assert abs(float(value)) < 1e-6, name
  assert abs(float(out.total)) < 1e-6
  # The warps really happened: most of each mask is valid.
  assert float(tf.reduce_mean(out.maps['mask/s0/0-1'])) > 0.9


@pytest.mark.parametrize('mode,legacy,inverse,pool', [
    ('vid2depth', False, 'negate', 'avg'),
    ('paper', False, 'negate', 'avg'),
    ('vid2depth', True, 'negate', 'min'),
    ('paper', False, 'matrix', 'avg'),
])
def test_matches_numpy_pipeline(mode, legacy, inverse, pool):
  stack, disparities, ego = _inputs(1)
  cfg = config.LossConfig(loss_mode=mode, inverse_motion=inverse, ssim_mask_pool=pool)
  k, k_inv = _intrinsics()
  out = total.compute_losses(stack, disparities, ego, k, k_inv, cfg, legacy_mode=legacy)
  expected_total, expected = _numpy_losses(stack, disparities, ego, cfg, legacy)
  for name in ('reconstr', 'ssim', 'smooth'):
    assert float(out.terms[name]) == pytest.approx(expected[name], rel=2e-4), name
  assert float(out.terms['icp_transform']) == 0.0 and float(out.terms['icp_residual']) == 0.0
  assert float(out.total) == pytest.approx(expected_total, rel=2e-4)
  pairs = ['0-1', '2-1'] if legacy else ['0-1', '1-0', '1-2', '2-1']
  warped_keys = sorted(key for key in out.maps if key.startswith('warped/'))
  assert warped_keys == sorted(f'warped/s{s}/{p}' for s in range(4) for p in pairs)
  size = (H, W) if mode == 'paper' else (H // 8, W // 8)
  assert out.maps['warped/s3/0-1'].shape == (B,) + size + (3,)
  assert out.maps['ssim_error/s3/0-1'].shape == (B, size[0] - 2, size[1] - 2, 3)


def test_modes_and_weights_differ_where_they_should():
  stack, disparities, ego = _inputs(2)
  k, k_inv = _intrinsics()
  paper = total.compute_losses(stack, disparities, ego, k, k_inv, config.LossConfig())
  original = total.compute_losses(stack, disparities, ego, k, k_inv,
                                  config.LossConfig(loss_mode='vid2depth'))
  # Same smoothness (native scales in both), different photometric terms.
  assert float(paper.terms['smooth']) == pytest.approx(float(original.terms['smooth']), rel=1e-6)
  assert abs(float(paper.terms['reconstr']) - float(original.terms['reconstr'])) > 1e-4
  # Only the weights change the total; a zero weight skips the term.
  cfg = config.LossConfig(reconstr_weight=1.0, ssim_weight=0.0, smooth_weight=0.0)
  only_l1 = total.compute_losses(stack, disparities, ego, k, k_inv, cfg)
  assert float(only_l1.total) == pytest.approx(float(paper.terms['reconstr']), rel=1e-6)
  assert float(only_l1.terms['ssim']) == 0.0 and not any(
      key.startswith('ssim_error/') for key in only_l1.maps)


def test_smooth_normalization_reaches_the_smoothness_term():
  stack, disparities, ego = _inputs(3)
  k, k_inv = _intrinsics()
  cfg = config.LossConfig(smooth_normalization='mean')
  scaled = [[4.0 * d for d in frame] for frame in disparities]
  raw = total.compute_losses(stack, disparities, ego, k, k_inv, config.LossConfig())
  raw_scaled = total.compute_losses(stack, scaled, ego, k, k_inv, config.LossConfig())
  norm = total.compute_losses(stack, disparities, ego, k, k_inv, cfg)
  norm_scaled = total.compute_losses(stack, scaled, ego, k, k_inv, cfg)
  # The original's term scales with disparity; the normalised one is unchanged by it.
  assert float(raw_scaled.terms['smooth']) == pytest.approx(4 * float(raw.terms['smooth']),
                                                            rel=1e-5)
  assert float(norm_scaled.terms['smooth']) == pytest.approx(float(norm.terms['smooth']),
                                                             rel=1e-5)
  assert abs(float(norm.terms['smooth']) - float(raw.terms['smooth'])) > 1e-4


@pytest.mark.parametrize('mode', ['paper', 'vid2depth'])
def test_gradients_are_finite(mode):
  stack, disparities, ego = _inputs(3)
  k, k_inv = _intrinsics()
  disp_vars = [[tf.Variable(d) for d in f] for f in disparities]
  ego_var = tf.Variable(ego)
  with tf.GradientTape() as tape:
    out = total.compute_losses(stack, [[tf.convert_to_tensor(d) for d in f] for f in disp_vars],
                               tf.convert_to_tensor(ego_var), k, k_inv,
                               config.LossConfig(loss_mode=mode))
  variables = [ego_var] + [d for f in disp_vars for d in f]
  grads = tape.gradient(out.total, variables)
  for var, grad in zip(variables, grads):
    assert grad is not None, var.name
    assert np.all(np.isfinite(grad.numpy()))
  assert np.abs(grads[0].numpy()).max() > 0


def compiled_total(cfg):
  """compute_losses(...).total as a tf.function with an unknown batch size."""
  specs = [tf.TensorSpec([None, H // 2 ** s, W // 2 ** s, 1]) for s in range(4)]

  @tf.function(input_signature=[tf.TensorSpec([None, H, W, 3 * S]), [specs] * S,
                                tf.TensorSpec([None, S - 1, 6]), tf.TensorSpec([None, 4, 3, 3]),
                                tf.TensorSpec([None, 4, 3, 3])])
  def fn(*args):
    return total.compute_losses(*args, cfg).total

  return fn


def test_dynamic_batch_in_a_tf_function():
  stack, disparities, ego = _inputs(4)
  k, k_inv = _intrinsics()
  cfg = config.LossConfig()
  fn = compiled_total(cfg)
  eager = total.compute_losses(stack, disparities, ego, k, k_inv, cfg).total
  assert float(fn(stack, disparities, ego, k, k_inv)) == pytest.approx(float(eager), rel=1e-5)
  one = float(fn(stack[:1], [[d[:1] for d in f] for f in disparities], ego[:1], k[:1], k_inv[:1]))
  assert np.isfinite(one)


def test_bad_inputs():
  stack, disparities, ego = _inputs(5)
  k, k_inv = _intrinsics()
  cfg = config.LossConfig()
  bf16 = [[tf.cast(d, tf.bfloat16) for d in f] for f in disparities]
  with pytest.raises(geometry.GeometryInputError, match=r'disparities\[0\]\[0\] is bfloat16'):
    total.compute_losses(stack, bf16, ego, k, k_inv, cfg)
  with pytest.raises(geometry.GeometryInputError, match='image_stack is bfloat16'):
    total.compute_losses(tf.cast(stack, tf.bfloat16), disparities, ego, k, k_inv, cfg)
  with pytest.raises(ValueError, match='channels'):
    total.compute_losses(stack[..., :6], disparities, ego, k, k_inv, cfg)
  with pytest.raises(ValueError, match=r'disparities\[1\]\[2\]'):
    bad = [list(f) for f in disparities]
    bad[1][2] = np.zeros((B, 5, 5, 1), np.float32)
    total.compute_losses(stack, bad, ego, k, k_inv, cfg)
  with pytest.raises(ValueError, match='legacy_mode needs seq_length >= 3'):
    total.compute_losses(stack[..., :6], disparities[:2], ego[:, :1], k, k_inv, cfg,
                         legacy_mode=True)


def test_icp_terms_are_called_per_pair_and_scale(monkeypatch):
  calls = []

  def fake_icp_loss_terms(cloud_target, cloud_source, egomotion, decomposition='original'):
    calls.append((cloud_target, cloud_source, egomotion, decomposition))
    scale = cloud_target.shape[1]
    return {'transform_loss': tf.constant(1.0), 'residual_loss': tf.constant(float(scale)),
            'transform': tf.zeros([B, 6]), 'residual': tf.zeros_like(cloud_target)}

  fake = types.ModuleType('vid2depth_indoor.losses.icp_loss')
  fake.icp_loss_terms = fake_icp_loss_terms
  monkeypatch.setitem(sys.modules, 'vid2depth_indoor.losses.icp_loss', fake)
  monkeypatch.setattr(losses_pkg, 'icp_loss', fake, raising=False)
  stack, disparities, ego = _inputs(6)
  k, k_inv = _intrinsics()
  cfg = config.LossConfig(icp_weight=0.1, icp_decomposition='exact')
  out = total.compute_losses(stack, disparities, ego, k, k_inv, cfg)
  assert len(calls) == 4 * 4  # 4 pairs x 4 native scales
  # transform: sum_s 4 pairs * 1/2^s; residual: sum_s 4 * (H/2^s) / 2^s.
  assert float(out.terms['icp_transform']) == pytest.approx(4 * (1 + 1 / 2 + 1 / 4 + 1 / 8))
  assert float(out.terms['icp_residual']) == pytest.approx(
      4 * sum(H / 4 ** s for s in range(4)))
  without = total.compute_losses(stack, disparities, ego, k, k_inv, config.LossConfig())
  assert float(out.total) == pytest.approx(
      float(without.total) + 0.1 * float(out.terms['icp_transform'] + out.terms['icp_residual']),
      rel=1e-6)
  # First call: pair 0-1 at scale 0: p = target frame 1's cloud, q = source frame 0's, +ego[0].
  cloud_target, cloud_source, egomotion, decomposition = calls[0]
  _, intrinsics_inv = k, k_inv
  expected_target = geometry.get_cloud(1.0 / disparities[1][0], intrinsics_inv[:, 0])
  expected_source = geometry.get_cloud(1.0 / disparities[0][0], intrinsics_inv[:, 0])
  np.testing.assert_allclose(cloud_target.numpy(), expected_target.numpy(), rtol=1e-6)
  np.testing.assert_allclose(cloud_source.numpy(), expected_source.numpy(), rtol=1e-6)
  np.testing.assert_allclose(egomotion.numpy(), ego[:, 0])
  assert decomposition == 'exact'
  # Second call: pair 1-0 uses the negated vector.
  np.testing.assert_allclose(calls[1][2].numpy(), -ego[:, 0])
  assert 'icp_residual/s2/1-2' in out.maps and 'icp_transform/s0/2-1' in out.maps


def test_missing_icp_loss_is_a_clear_error(monkeypatch):
  monkeypatch.setitem(sys.modules, 'vid2depth_indoor.losses.icp_loss', None)
  monkeypatch.delattr(losses_pkg, 'icp_loss', raising=False)
  stack, disparities, ego = _inputs(7)
  k, k_inv = _intrinsics()
  with pytest.raises(ImportError, match='icp_weight=0'):
    total.compute_losses(stack, disparities, ego, k, k_inv, config.LossConfig(icp_weight=0.1))


@pytest.mark.parametrize('levers', [False, True])
def test_border_padding_closes_the_out_of_view_escape(levers):
  # With the original zero padding a pixel whose sample leaves the source image drops out of the
  # masked means: a huge disparity in a patch (warping it out of view) LOWERS the photometric
  # terms. With --warp_padding=border every pixel keeps counting: the patch's pixels still add
  # their (border-sample) error, which zero padding drops.
  stack, disparities, ego = _inputs(11)
  ego[..., 0] = 0.2  # x translation: a disparity of 8 shifts by 64 px, out of the 64-px image.
  k, k_inv = _intrinsics()
  for frame in disparities:
    for s, d in enumerate(frame):
      d[:, :, :] = 0.5
  holed = [[d.copy() for d in frame] for frame in disparities]
  for frame in holed:
    for s, d in enumerate(frame):
      n = 8 // 2 ** s
      d[:, :n + 1, :2 * n + 1] = 8.0  # a blob of near depth, top left
  def photometric(disp, padding):
    cfg = config.LossConfig(warp_padding=padding, smooth_weight=0.0, min_reprojection=levers,
                            automask=levers)
    out = total.compute_losses(stack, disp, ego, k, k_inv, cfg)
    masks = [v.numpy() for name, v in out.maps.items() if name.startswith('mask/')]
    return float(out.terms['reconstr'] + out.terms['ssim']), min(m.min() for m in masks)
  flat_zeros, _ = photometric(disparities, 'zeros')
  holed_zeros, min_mask_zeros = photometric(holed, 'zeros')
  flat_border, min_mask_border = photometric(disparities, 'border')
  holed_border, _ = photometric(holed, 'border')
  assert min_mask_zeros == 0.0 and min_mask_border == 1.0
  assert holed_zeros < flat_zeros  # the escape: the blob leaves the loss
  # Border padding counts what zero padding drops: more so with the blob out of view.
  assert holed_border - holed_zeros > flat_border - flat_zeros > 0


@pytest.mark.parametrize('mode', ['paper', 'vid2depth'])
def test_disp_normalization_mean_is_the_loss_of_mean_one_maps_and_scale_free(mode):
  # --disp_normalization=mean (Wang et al. 2018): the loss of the raw maps equals the default
  # loss of every map divided by its own per-image mean (numpy), and so does not change when
  # each frame's maps are multiplied by any per-image factor, which the default loss does.
  stack, disparities, ego = _inputs(5)
  k, k_inv = _intrinsics()
  levers = dict(loss_mode=mode, smooth_weight=0.1, min_reprojection=True, automask=True)
  normalised_cfg = config.LossConfig(disp_normalization='mean', **levers)
  default_cfg = config.LossConfig(**levers)
  by_mean = [[d / d.mean(axis=(1, 2, 3), keepdims=True) for d in frame] for frame in disparities]
  rng = np.random.default_rng(6)
  factors = [rng.uniform(0.2, 5.0, (B, 1, 1, 1)).astype(np.float32) for _ in disparities]
  scaled = [[d * c for d in frame] for frame, c in zip(disparities, factors)]

  def terms(disp, cfg):
    out = total.compute_losses(stack, disp, ego, k, k_inv, cfg)
    return {name: float(value) for name, value in out.terms.items()} | {'total': float(out.total)}

  normalised = terms(disparities, normalised_cfg)
  reference = terms(by_mean, default_cfg)
  for name in ('reconstr', 'ssim', 'smooth', 'total'):
    assert normalised[name] == pytest.approx(reference[name], rel=2e-5), name
  # (float32 rounding of the rescaled maps can flip a few pixels' min/auto-mask choices.)
  assert terms(scaled, normalised_cfg)['total'] == pytest.approx(normalised['total'], rel=2e-4)
  default_total = terms(disparities, default_cfg)['total']
  assert abs(terms(scaled, default_cfg)['total'] - default_total) > 1e-3 * default_total
  assert abs(default_total - normalised['total']) > 1e-3 * default_total


def test_disp_normalization_is_checked():
  with pytest.raises(config.ConfigError, match='disp_normalization'):
    config.LossConfig(disp_normalization='median')
