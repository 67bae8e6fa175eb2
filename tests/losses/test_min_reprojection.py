"""monodepth2's levers in losses.total.compute_losses: --min_reprojection and --automask.

An independent float64 numpy pipeline (the per-pixel minimum over sources with +inf for unseen
pixels, the identity comparison, vid2depth's masked means) against compute_losses on random
warps; hand-derived cases; exactness of single-source targets; gradients; and the flags'
path train.py -> LossConfig -> compute_losses.
"""

import os
import subprocess
import sys

import numpy as np
import pytest
import tensorflow as tf

from tests.conftest import REPO_ROOT
from tests.geometry import numpy_reference
from tests.losses.test_total import (B, H, K, S, W, _inputs, _intrinsics, compiled_total,
                                     static_snippet)
from vid2depth_indoor import config
from vid2depth_indoor.losses import total


def _numpy_warps(stack, disparities, ego, cfg, legacy):
  """{(s, i, j): (warped, mask [B, h, w], source, target)}, float64, as spec section 5."""
  seq_length = len(disparities)
  mid = seq_length - 1 - (seq_length - 1) // 2
  pairs = [(i, j) for i in range(seq_length) for j in range(seq_length)
           if abs(i - j) == 1 and (not legacy or j == mid)]
  out = {}
  for s in range(4):
    f = 2 ** s
    if cfg.loss_mode == 'vid2depth':
      images = numpy_reference.area_downsample(stack, f) if s else stack.astype(np.float64)
      k_warp = K.copy()
      k_warp[:2] /= f
    else:
      images, k_warp = stack.astype(np.float64), K
    for i, j in pairs:
      index, sign = min(i, j), (-1 if i > j else 1)
      if legacy and index >= mid:
        sign = -sign
      disp = disparities[j][s].astype(np.float64)
      if cfg.loss_mode == 'paper' and s:
        disp = numpy_reference.resize_bilinear_half_pixel(disp, H, W)
      source, target = images[..., 3 * i:3 * i + 3], images[..., 3 * j:3 * j + 3]
      warped, mask = [], []
      for b in range(stack.shape[0]):
        transform = numpy_reference.egomotion_matrix(sign * ego[b, index])
        w_b, m_b = numpy_reference.inverse_warp(source[b], 1.0 / disp[b, ..., 0], transform,
                                                k_warp, cfg.mask_edge_rule)
        warped.append(w_b)
        mask.append(m_b)
      out[s, i, j] = (np.stack(warped), np.stack(mask), source, target)
  return out, pairs


def _numpy_pixel_error(l1, ssim_error, cfg):
  """rw * mean_c L1 + sw * mean_c SSIM, the SSIM map edge-padded to the L1 map: [B, h, w]."""
  error = cfg.reconstr_weight * l1.mean(axis=-1)
  if cfg.ssim_weight > 0:
    error = error + cfg.ssim_weight * np.pad(ssim_error.mean(axis=-1), ((0, 0), (1, 1), (1, 1)),
                                             mode='edge')
  return error


def _numpy_lever_losses(stack, disparities, ego, cfg, legacy=False):
  """reconstr and ssim with the levers, plus the selection and keep maps, in float64 numpy."""
  warps, pairs = _numpy_warps(stack, disparities, ego, cfg, legacy)
  targets = sorted({j for _, j in pairs})
  reconstr = ssim = 0.0
  shares, selections, keeps = [], {}, {}
  for s in range(4):
    if cfg.min_reprojection:
      groups = [(str(j), j, [i for i, t in pairs if t == j]) for j in targets]
    else:
      groups = [(f'{i}-{j}', j, [i]) for i, j in pairs]
    for name, j, sources in groups:
      l1s, ssims, pooled, masks, errors, identities = [], [], [], [], [], []
      for i in sources:
        warped, mask, source, target = warps[s, i, j]
        l1s.append(np.abs(warped - target))
        ssims.append(numpy_reference.ssim_error(warped, target))
        pooled.append(numpy_reference.pool_mask(mask[..., None], cfg.ssim_mask_pool)[..., 0])
        masks.append(mask)
        errors.append(_numpy_pixel_error(l1s[-1], ssims[-1], cfg))
        identities.append(_numpy_pixel_error(np.abs(source - target),
                                             numpy_reference.ssim_error(source, target), cfg))
      errors, masks = np.stack(errors), np.stack(masks)  # [K, B, h, w]
      # +inf for a source that cannot see the pixel; where none can, all of them compete.
      seen_by_any = masks.max(axis=0) > 0
      ranked = np.where((masks > 0) | ~seen_by_any, errors, np.inf)
      best = np.argmin(ranked, axis=0)  # [B, h, w]; ties -> the first source
      selections[s, name] = np.asarray(sources)[best]
      warped_error = np.take_along_axis(errors, best[None], axis=0)[0]
      keep = np.ones_like(warped_error)
      if cfg.automask:
        keep = (~(np.min(np.stack(identities), axis=0) < warped_error)).astype(np.float64)
        keeps[s, name] = keep
        shares.append(1.0 - keep.mean())
      centre = (slice(None), slice(1, -1), slice(1, -1))  # the SSIM windows' centres
      best_centre = best[centre]
      l1_sel = np.take_along_axis(np.stack(l1s), best[None, ..., None], axis=0)[0]
      mask_sel = np.take_along_axis(masks, best[None], axis=0)[0]
      ssim_sel = np.take_along_axis(np.stack(ssims), best_centre[None, ..., None], axis=0)[0]
      pooled_sel = np.take_along_axis(np.stack(pooled), best_centre[None], axis=0)[0]
      reconstr += np.mean(l1_sel * (mask_sel * keep)[..., None])
      ssim += np.mean(ssim_sel * (pooled_sel * keep[centre])[..., None])
  return {'reconstr': reconstr, 'ssim': ssim}, selections, keeps, shares


@pytest.mark.parametrize('mode,legacy,min_reprojection,automask,pool', [
    ('paper', False, True, False, 'avg'),
    ('paper', False, True, True, 'avg'),
    ('paper', False, False, True, 'min'),
    ('vid2depth', False, True, True, 'avg'),
    ('vid2depth', True, True, False, 'avg'),
    ('vid2depth', False, False, True, 'avg'),
])
def test_matches_numpy_reference(mode, legacy, min_reprojection, automask, pool):
  stack, disparities, ego = _inputs(11)
  cfg = config.LossConfig(loss_mode=mode, min_reprojection=min_reprojection, automask=automask,
                          ssim_mask_pool=pool)
  k, k_inv = _intrinsics()
  out = total.compute_losses(stack, disparities, ego, k, k_inv, cfg, legacy_mode=legacy)
  expected, selections, keeps, shares = _numpy_lever_losses(stack, disparities, ego, cfg, legacy)
  # Per-pixel decisions: float32 and float64 may only part on near-ties.
  for (s, name), selection in selections.items():
    if f'selection/s{s}/{name}' in out.maps:
      got = out.maps[f'selection/s{s}/{name}'].numpy()[..., 0]
      assert np.mean(got == selection) > 0.998, (s, name)
    else:
      assert len(set(selection.ravel())) == 1  # One source: no selection map.
  for (s, name), keep in keeps.items():
    got = out.maps[f'automask/s{s}/{name}'].numpy()[..., 0]
    assert np.mean(got == keep) > 0.998, (s, name)
  assert bool(keeps) == automask
  for name in ('reconstr', 'ssim'):
    assert float(out.terms[name]) == pytest.approx(expected[name], rel=1e-3), name
  if automask:
    assert float(out.terms[total.AUTOMASK_SHARE]) == pytest.approx(np.mean(shares), abs=1e-3)
    assert 0.05 < float(out.terms[total.AUTOMASK_SHARE]) < 0.95
  else:
    assert total.AUTOMASK_SHARE not in out.terms
  # The smoothness is untouched and the total keeps its weights.
  default = total.compute_losses(stack, disparities, ego, k, k_inv,
                                 config.LossConfig(loss_mode=mode), legacy_mode=legacy)
  assert float(out.terms['smooth']) == float(default.terms['smooth'])
  assert float(out.total) == pytest.approx(
      cfg.reconstr_weight * float(out.terms['reconstr']) + cfg.ssim_weight
      * float(out.terms['ssim']) + cfg.smooth_weight * float(out.terms['smooth']), rel=1e-5)
  # Both levers can only take pixels and sources away from the sum.
  assert float(out.terms['reconstr']) < float(default.terms['reconstr'])


@pytest.mark.parametrize('mode', ['paper', 'vid2depth'])
def test_single_source_targets_are_exactly_the_default(mode):
  # seq_length 2: each target has one source, so min_reprojection changes nothing, bit for bit.
  stack, disparities, ego = _inputs(12, seq_length=2)
  k, k_inv = _intrinsics()
  default = total.compute_losses(stack, disparities, ego, k, k_inv,
                                 config.LossConfig(loss_mode=mode))
  levered = total.compute_losses(stack, disparities, ego, k, k_inv,
                                 config.LossConfig(loss_mode=mode, min_reprojection=True))
  for name in total.TERM_NAMES:
    assert float(levered.terms[name]) == float(default.terms[name]), name
  assert float(levered.total) == float(default.total)
  assert not any(key.startswith('selection/') for key in levered.maps)
  assert set(levered.maps) == set(default.maps)


def _half_and_half_stack():
  """Target (frame 1) T; frame 0 = T on the left half; frame 2 = T on the right half.

  T is constant on 8x8 blocks, so the area pyramid keeps the halves exact down to scale 3; the
  wrong halves are (T + 0.5) mod 1, exactly 0.5 away from T in every channel, so the wrong
  source's combined error (>= 0.85 * 0.5) always exceeds the right one's (<= 0.15 * 1).
  """
  rng = np.random.default_rng(13)
  blocks = rng.uniform(0, 1, (B, H // 8, W // 8, 3))
  target = np.repeat(np.repeat(blocks, 8, axis=1), 8, axis=2)
  wrong = (target + 0.5) % 1.0
  left = np.arange(W) < W // 2
  frame0 = np.where(left[None, None, :, None], target, wrong)
  frame2 = np.where(left[None, None, :, None], wrong, target)
  return np.concatenate([frame0, target, frame2], axis=-1).astype(np.float32)


@pytest.mark.parametrize('mode', ['paper', 'vid2depth'])
def test_two_half_perfect_sources_give_zero_reconstruction_only_with_min(mode):
  stack = _half_and_half_stack()
  rng = np.random.default_rng(14)
  disparities = [[rng.uniform(0.3, 1.0, (B, H // 2 ** s, W // 2 ** s, 1)).astype(np.float32)
                  for s in range(4)] for _ in range(S)]
  ego = np.zeros((B, S - 1, 6), np.float32)  # no motion: every warp is the identity
  k, k_inv = _intrinsics()
  # Legacy mode: only the middle frame is a target, with the two sources 0 and 2.
  run = lambda **kw: total.compute_losses(  # noqa: E731
      stack, disparities, ego, k, k_inv, config.LossConfig(loss_mode=mode, **kw),
      legacy_mode=True)
  per_pair = run()
  minimum = run(min_reprojection=True)
  assert float(minimum.terms['reconstr']) < 1e-6
  # Without: each pair pays 0.5 on the seen pixels of its wrong half.
  expected = 0.0
  for s in range(4):
    for i in (0, 2):
      mask = per_pair.maps[f'mask/s{s}/{i}-1'].numpy()[..., 0]
      left = np.arange(mask.shape[2]) < mask.shape[2] // 2
      expected += 0.5 * np.mean(mask * (~left if i == 0 else left)[None, None, :])
  assert expected > 1.5
  assert float(per_pair.terms['reconstr']) == pytest.approx(expected, rel=1e-4)
  assert float(minimum.terms['ssim']) < 0.2 * float(per_pair.terms['ssim'])
  selection = minimum.maps['selection/s0/1'].numpy()[..., 0]
  mask = np.maximum(minimum.maps['mask/s0/0-1'].numpy(), minimum.maps['mask/s0/2-1'].numpy())
  seen = mask[..., 0] > 0
  expected = np.where(np.arange(W)[None, None, :] < W // 2, 0.0, 2.0) * np.ones_like(selection)
  np.testing.assert_array_equal(selection[seen], expected[seen])
  assert float(run(min_reprojection=True, automask=True).terms['reconstr']) < 1e-6


@pytest.mark.parametrize('mode', ['paper', 'vid2depth'])
@pytest.mark.parametrize('min_reprojection', [False, True])
def test_static_scene_is_fully_auto_masked(mode, min_reprojection):
  # Identical frames (a camera at rest) but a net that predicts motion: every warped error
  # exceeds the zero identity error, so every pixel is auto-masked and the terms vanish.
  stack, disparities, ego = _inputs(15)
  stack = np.concatenate([stack[..., :3]] * S, axis=-1)
  ego[..., 0] = 0.08  # at least ~1 px of x-shift everywhere at scale 0
  k, k_inv = _intrinsics()
  cfg = config.LossConfig(loss_mode=mode, automask=True, min_reprojection=min_reprojection)
  out = total.compute_losses(stack, disparities, ego, k, k_inv, cfg)
  assert float(out.terms[total.AUTOMASK_SHARE]) > 0.999
  assert float(out.terms['reconstr']) < 1e-4 and float(out.terms['ssim']) < 1e-4
  default = total.compute_losses(stack, disparities, ego, k, k_inv,
                                 config.LossConfig(loss_mode=mode))
  assert float(default.terms['reconstr']) > 0.1
  automask_keys = [key for key in out.maps if key.startswith('automask/')]
  assert len(automask_keys) == 4 * (3 if min_reprojection else 4)
  assert max(float(tf.reduce_max(out.maps[key])) for key in automask_keys if '/s0/' in key) == 0


@pytest.mark.parametrize('mode', ['paper', 'vid2depth'])
def test_identical_frames_and_zero_motion_give_zero_with_both_levers(mode):
  stack, disparities = static_snippet(16)
  k, k_inv = _intrinsics()
  out = total.compute_losses(stack, disparities, np.zeros((B, S - 1, 6), np.float32), k, k_inv,
                             config.LossConfig(loss_mode=mode, min_reprojection=True,
                                               automask=True))
  for name in total.TERM_NAMES:
    assert abs(float(out.terms[name])) < 1e-6, name


@pytest.mark.parametrize('mode', ['paper', 'vid2depth'])
@pytest.mark.parametrize('automask', [False, True])
def test_gradients_flow_with_min_reprojection(mode, automask):
  stack, disparities, ego = _inputs(17)
  k, k_inv = _intrinsics()
  disp_vars = [[tf.Variable(d) for d in f] for f in disparities]
  ego_var = tf.Variable(ego)
  cfg = config.LossConfig(loss_mode=mode, min_reprojection=True, automask=automask,
                          smooth_weight=0.0)  # only the photometric terms move the gradient
  with tf.GradientTape() as tape:
    out = total.compute_losses(stack, [[tf.convert_to_tensor(d) for d in f] for f in disp_vars],
                               tf.convert_to_tensor(ego_var), k, k_inv, cfg)
  variables = [ego_var] + [d for f in disp_vars for d in f]
  grads = tape.gradient(out.total, variables)
  for var, grad in zip(variables, grads):
    assert grad is not None, var.name
    assert np.all(np.isfinite(grad.numpy())), var.name
  assert np.abs(grads[0].numpy()).max() > 0
  # Every frame is a target, so every frame's disparity at every scale gets a gradient.
  for grad in grads[1:]:
    assert np.abs(grad.numpy()).max() > 0


def test_levers_in_a_tf_function_with_dynamic_batch():
  stack, disparities, ego = _inputs(18)
  k, k_inv = _intrinsics()
  cfg = config.LossConfig(min_reprojection=True, automask=True)
  fn = compiled_total(cfg)
  eager = total.compute_losses(stack, disparities, ego, k, k_inv, cfg).total
  assert float(fn(stack, disparities, ego, k, k_inv)) == pytest.approx(float(eager), rel=1e-5)


def test_flags_reach_compute_losses(monkeypatch):
  # train.py's flags -> ExperimentConfig (in a subprocess: absl's global FLAGS) ...
  code = ('from vid2depth_indoor import train; '
          'train.FLAGS(["train", "--data_dir=d", "--checkpoint_dir=c", "--min_reprojection", '
          '"--automask", "--disp_scaling=2", "--batch_norm_decay=0.9", "--img_height=32", '
          '"--img_width=64", "--disp_activation=centered_sigmoid", '
          '"--learning_rate_decay=cosine"]); print(train.experiment_from_flags().to_json())')
  proc = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                        timeout=120, cwd=REPO_ROOT, env=dict(os.environ, TF_CPP_MIN_LOG_LEVEL='3'))
  assert proc.returncode == 0, proc.stderr[-2000:]
  experiment = config.ExperimentConfig.from_json(proc.stdout)
  assert experiment.loss.min_reprojection and experiment.loss.automask
  assert experiment.model.disp_scaling == 2.0 and experiment.model.batch_norm_decay == 0.9
  assert experiment.model.disp_activation == 'centered_sigmoid'
  assert experiment.train.learning_rate_decay == 'cosine'
  assert not config.LossConfig().min_reprojection and not config.LossConfig().automask
  # ... -> the model's loss -> total.compute_losses.
  from vid2depth_indoor import model as model_lib  # pylint: disable=import-outside-toplevel
  seen = []
  real = total.compute_losses

  def spy(*args, **kwargs):
    seen.append(args[5] if len(args) > 5 else kwargs['config'])
    return real(*args, **kwargs)

  monkeypatch.setattr(model_lib.total_loss, 'compute_losses', spy)
  model = model_lib.Vid2DepthModel(experiment)
  stack, _, _ = _inputs(19)
  k, k_inv = _intrinsics()
  losses, _ = model.compute_losses({'image_stack': tf.constant(stack), 'intrinsics': k,
                                    'intrinsics_inv': k_inv}, training=False)
  assert seen and seen[0].min_reprojection and seen[0].automask
  assert total.AUTOMASK_SHARE in losses.terms and 'selection/s0/1' in losses.maps
