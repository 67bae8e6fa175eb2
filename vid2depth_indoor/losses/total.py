"""All loss terms of one snippet and their weighted sum (the only place loss weights apply).

Two modes (LossConfig.loss_mode):
  'vid2depth': the original (spec section 5). At each scale s the whole image stack is AREA
    resized to (int(H/2^s), int(W/2^s)); each pair is warped with that scale's depth and K_s;
    masked L1 and SSIM are computed there and summed over scales without a 1/2^s factor.
  'paper' (default): the paper's Fig. 2(b), after monodepth2. Each scale's disparity is
    upsampled to the input resolution with tf.image.resize bilinear (half-pixel centres, as
    monodepth2's F.interpolate(..., align_corners=False)) and inverted there; warping uses the
    full-resolution K_0; masked L1 and SSIM are computed at full resolution and summed over the
    scales (no 1/2^s factor, like vid2depth's reconstruction/SSIM).
In both modes the smoothness acts on each NATIVE-scale disparity against the area-resized frame
(weight 1/2^s) and the 3D (ICP) loss on the native-scale clouds with K_s (weight 1/2^s).

Pairs, signs and the middle index follow vid2depth: every ordered (source i, target j) with
|i - j| = 1 (legacy mode: only j = middle); the pair's ego-motion is sign * egomotion[:, min(i,j)]
with sign -1 when i > j (legacy: flipped again when min(i,j) >= middle). A -1 is a first-order
inverse (the negated 6-vector) under inverse_motion='negate' (the original) or the exact
matrix inverse under 'matrix'.

monodepth2's two levers (LossConfig.min_reprojection, LossConfig.automask; both off by default,
when this module computes exactly the above). Both work per target frame j and scale on a
per-pixel combined error of each source i that warps into j,
  e_i = reconstr_weight * mean_c L1_i + ssim_weight * mean_c SSIM_i        [B, h, w, 1],
where the SSIM error map, (h-2) x (w-2) from its VALID 3x3 windows, is aligned with the L1 map
by its window centres (SSIM pixel (y, x) is image pixel (y+1, x+1)) and padded to h x w by
repeating its edge rows and columns (the nearest window stands in for the border pixels, which
have none).
  min_reprojection: each pixel takes the source with the smallest e_i among the sources that see
    it (warp mask 1; an unseen source counts as +inf; where no source sees the pixel, the
    smallest e_i of all, which only the SSIM term's average-pooled mask can still weight; ties
    go to the earlier source in frame_pairs order). 'reconstr' += mean(L1_sel * mask_sel) and
    'ssim' += mean(SSIM_sel * pooled_mask_sel) per target: vid2depth's masked means (mean over
    all elements, masked ones counting as zeros) of the selected source, so L1 counts the pixels
    at least one source sees. One term per target instead of one per pair; a target with one
    source (frames 0 and S-1) gets exactly its pair's terms of the default.
  automask: the identity error id_i (the same e_i of the UNwarped source frame i against j);
    a pixel is left out of both means where min_i id_i < the warped error (strict '<'; the
    selected source's e_i with min_reprojection, else per pair: id_i < e_i). SSIM uses the map
    cropped to its window centres. monodepth2 adds 1e-5 noise to id_i because its min over
    [identity, warped] sends ties to identity; with the strict '<' a tie keeps the pixel, which
    (a warp no better than no motion) carries an error that no depth or motion can lower, so
    no noise is needed and the loss stays deterministic.
The selections are comparisons, so the gradient flows through the chosen errors only (as
monodepth2's torch.min); no gradient is stopped. The warps, L1 and SSIM maps are the ones
computed for the default; only the identity errors are new (once per pair in paper mode, where
all scales share the input-resolution frames).
"""

from typing import Callable, Dict, List, NamedTuple, Optional, Sequence, Tuple

import tensorflow as tf

from vid2depth_indoor import config as config_lib
from vid2depth_indoor.geometry import checks
from vid2depth_indoor.geometry import projection
from vid2depth_indoor.geometry import sampling
from vid2depth_indoor.geometry import transforms
from vid2depth_indoor.losses import photometric
from vid2depth_indoor.losses import smoothness
from vid2depth_indoor.losses import ssim

TERM_NAMES = ('reconstr', 'ssim', 'smooth', 'icp_transform', 'icp_residual')
# A diagnostic scalar in LossOutput.terms only when LossConfig.automask (not in the total).
AUTOMASK_SHARE = 'automask_share'


class LossOutput(NamedTuple):
  """What compute_losses returns.

  Attributes:
    total: float32 scalar, the weighted objective (without weight decay, which the model adds
      when LossConfig.apply_weight_decay).
    terms: {name: float32 scalar} for every name in TERM_NAMES, UNweighted; a term whose weight
      is 0 is not computed and reads 0. With LossConfig.automask also AUTOMASK_SHARE, the share
      of auto-masked pixels (mean over scales and targets, or pairs without min_reprojection).
    maps: diagnostic tensors for summaries, keyed '<kind>/s<scale>/<source>-<target>':
      'warped' [B, h, w, 3], 'mask' [B, h, w, 1], 'l1_error' [B, h, w, 3], 'ssim_error'
      [B, h-2, w-2, 3] (if ssim_weight > 0), 'icp_residual' [B, h_s, w_s, 3] and
      'icp_transform' [B, 6] (if icp_weight > 0); plus 'image/s<scale>/<frame>' [B, h_s, w_s, 3]
      for the area-resized frames that were computed. h x w is the scale's size in 'vid2depth'
      mode and the input size in 'paper' mode. With min_reprojection,
      'selection/s<scale>/<target>' [B, h, w, 1] (the frame index of the chosen source; targets
      with 2 or more sources); with
      automask, 'automask/s<scale>/<target>' (min_reprojection) or 'automask/s<scale>/<i>-<j>'
      [B, h, w, 1]: 1 where the pixel counts, 0 where it is auto-masked.
  """
  total: tf.Tensor
  terms: Dict[str, tf.Tensor]
  maps: Dict[str, tf.Tensor]


def frame_pairs(seq_length: int, legacy_mode: bool = False) -> List[Tuple[int, int]]:
  """vid2depth's (source i, target j) pairs, in its loop order: |i - j| = 1; legacy: j = mid.

  S=3: [(0, 1), (1, 0), (1, 2), (2, 1)]; legacy: [(0, 1), (2, 1)].
  """
  mid = config_lib.middle_frame_index(seq_length)
  return [(i, j) for i in range(seq_length) for j in range(seq_length)
          if abs(i - j) == 1 and (not legacy_mode or j == mid)]


def pair_egomotion_sign(source: int, target: int, seq_length: int,
                        legacy_mode: bool = False) -> Tuple[int, int]:
  """(index into the net's S-1 vectors, sign) of the target -> source motion of a pair.

  Non-legacy, vector k is T_{k<-k+1}: for (i, j) = (k, k+1) it is used as is, for (k+1, k) its
  inverse (sign -1). Legacy: vectors point from each non-middle frame to the middle, hence the
  extra flip for index >= middle.
  """
  index = min(source, target)
  sign = -1 if source > target else 1
  if legacy_mode and index >= config_lib.middle_frame_index(seq_length):
    sign = -sign
  return index, sign


def _load_icp_loss_terms() -> Callable:
  """losses.icp_loss.icp_loss_terms, imported only when the 3D loss is on."""
  try:
    from vid2depth_indoor.losses import icp_loss  # pylint: disable=import-outside-toplevel
  except ModuleNotFoundError as e:
    if e.name != 'vid2depth_indoor.losses.icp_loss':
      raise
    raise ImportError(
        'icp_weight > 0 needs vid2depth_indoor/losses/icp_loss.py (icp_loss_terms), which is '
        'not available in this checkout; train with icp_weight=0') from e
  return icp_loss.icp_loss_terms


def _scale_size(size, s: int):
  """int(size / 2^s), as vid2depth (static int, or a scalar tensor for unknown sizes)."""
  if isinstance(size, int):
    return int(size / (2 ** s))
  return size // (2 ** s)


def _size(height, width):
  """[h, w] as a list of ints when static (keeps static shapes), else an int32 tensor."""
  if isinstance(height, int) and isinstance(width, int):
    return [height, width]
  return tf.stack([height, width])


def _area_resize(images: tf.Tensor, height, width) -> tf.Tensor:
  """TF1 tf.image.resize_area (align_corners False); the inputs need no gradient."""
  return tf.raw_ops.ResizeArea(images=images, size=_size(height, width), align_corners=False)


def _pixel_error(l1_error: tf.Tensor, ssim_error, config: config_lib.LossConfig) -> tf.Tensor:
  """Combined per-pixel photometric error of one pair (see the module docstring).

  Args:
    l1_error: float32 [B, h, w, 3], |warped - target|.
    ssim_error: float32 [B, h-2, w-2, 3] (VALID windows), or None when ssim_weight is 0.
    config: the weights.

  Returns:
    float32 [B, h, w, 1]: reconstr_weight * mean_c L1 + ssim_weight * mean_c SSIM, the SSIM map
    aligned by window centre and padded by repeating its edge (SYMMETRIC padding by 1).
  """
  error = config.reconstr_weight * tf.reduce_mean(l1_error, axis=-1, keepdims=True)
  if ssim_error is not None:
    ssim_pixel = tf.reduce_mean(ssim_error, axis=-1, keepdims=True)  # [B, h-2, w-2, 1]
    error += config.ssim_weight * tf.pad(ssim_pixel, [[0, 0], [1, 1], [1, 1], [0, 0]],
                                         mode='SYMMETRIC')  # [B, h, w, 1]
  return error


def _select_min_error(errors: Sequence[tf.Tensor], masks: Sequence[tf.Tensor]) -> tf.Tensor:
  """Per pixel, the position (in `errors`) of the smallest error among the sources that see it.

  An unseen source (mask 0) counts as +inf; where no source sees the pixel, the smallest error
  of all is taken; ties go to the earlier source. Written as a lexicographic comparison of
  (unseen, error), so no inf enters the arithmetic.

  Args:
    errors: K float32 [B, h, w, 1] (_pixel_error).
    masks: K float32 [B, h, w, 1] warp masks.

  Returns:
    int32 [B, h, w, 1] in [0, K).
  """
  best_error, best_seen = errors[0], masks[0] > 0
  best = tf.zeros_like(best_error, dtype=tf.int32)
  for k in range(1, len(errors)):
    seen = masks[k] > 0
    better = tf.logical_or(tf.logical_and(seen, tf.logical_not(best_seen)),
                           tf.logical_and(tf.equal(seen, best_seen), errors[k] < best_error))
    best = tf.where(better, k, best)
    best_error = tf.where(better, errors[k], best_error)
    best_seen = tf.logical_or(best_seen, seen)
  return best


def _check_inputs(image_stack, disparities, egomotion, intrinsics, intrinsics_inv,
                  legacy_mode) -> tuple:
  """Dtype and shape checks of compute_losses; returns the inputs as tensors."""
  float32 = (tf.float32,)
  seq_length = len(disparities)
  if seq_length < 2:
    raise ValueError(f'compute_losses: need disparities of at least 2 frames, got {seq_length}')
  if legacy_mode and seq_length < 3:
    raise ValueError('compute_losses: legacy_mode needs seq_length >= 3 (as in vid2depth)')
  num_scales = len(disparities[0])
  if num_scales < 1 or any(len(d) != num_scales for d in disparities):
    raise ValueError('compute_losses: every frame needs the same number (>= 1) of disparity '
                     f'scales, got {[len(d) for d in disparities]}')
  image_stack = checks.check_float('image_stack', image_stack, float32)
  egomotion = checks.check_float('egomotion', egomotion, float32)
  intrinsics = checks.check_float('intrinsics', intrinsics, float32)
  intrinsics_inv = checks.check_float('intrinsics_inv', intrinsics_inv, float32)
  disparities = [[checks.check_float(f'disparities[{i}][{s}]', disparity, float32)
                  for s, disparity in enumerate(frame)] for i, frame in enumerate(disparities)]
  channels = image_stack.shape[-1]
  if channels is not None and channels != 3 * seq_length:
    raise ValueError(f'compute_losses: image_stack has {channels} channels but disparities '
                     f'cover {seq_length} frames (expected {3 * seq_length})')
  shapes = [('image_stack', image_stack, ('B', 'H', 'W', 3 * seq_length)),
            ('egomotion', egomotion, ('B', seq_length - 1, 6)),
            ('intrinsics', intrinsics, ('B', num_scales, 3, 3)),
            ('intrinsics_inv', intrinsics_inv, ('B', num_scales, 3, 3))]
  height, width = image_stack.shape[1], image_stack.shape[2]
  for i, frame in enumerate(disparities):
    for s, disparity in enumerate(frame):
      h_s = _scale_size(height, s) if height is not None else f'H{s}'
      w_s = _scale_size(width, s) if width is not None else f'W{s}'
      shapes.append((f'disparities[{i}][{s}]', disparity, ('B', h_s, w_s, 1)))
  checks.check_shapes('compute_losses', shapes)
  return image_stack, disparities, egomotion, intrinsics, intrinsics_inv


@tf.autograph.experimental.do_not_convert
def compute_losses(image_stack: tf.Tensor, disparities: Sequence[Sequence[tf.Tensor]],
                   egomotion: tf.Tensor, intrinsics: tf.Tensor, intrinsics_inv: tf.Tensor,
                   config: config_lib.LossConfig, legacy_mode: bool = False) -> LossOutput:
  """Every loss term of a batch of snippets, and their weighted sum.

  Args:
    image_stack: float32 [B, H, W, 3S] in [0, 1]; frame i in channels 3i..3i+2.
    disparities: per frame (S), per scale (4): float32 [B, H/2^s, W/2^s, 1], > 0 (DepthNet).
    egomotion: float32 [B, S-1, 6] from EgomotionNet; vector k is T_{k<-k+1} (legacy: see the
      module docstring).
    intrinsics: float32 [B, 4, 3, 3], K_s per scale (the reader's pyramid).
    intrinsics_inv: float32 [B, 4, 3, 3], their inverses.
    config: the weights, the mode and the quirk switches.
    legacy_mode: SfMLearner-compatible pairs and signs (must match the EgomotionNet's).

  Returns:
    LossOutput(total, terms, maps).

  Raises:
    GeometryInputError: an input is not float32 (bfloat16 included: cast network outputs).
    ValueError: inconsistent frame/scale counts or shapes.
    ImportError: icp_weight > 0 but the ICP loss is not available.
  """
  image_stack, disparities, egomotion, intrinsics, intrinsics_inv = _check_inputs(
      image_stack, disparities, egomotion, intrinsics, intrinsics_inv, legacy_mode)
  seq_length, num_scales = len(disparities), len(disparities[0])
  if config.disp_normalization == 'mean':
    # Wang et al.'s depth normalisation (LossConfig.disp_normalization): each map over its mean.
    disparities = [[d / tf.reduce_mean(d, axis=[1, 2, 3], keepdims=True) for d in per_frame]
                   for per_frame in disparities]
  paper_mode = config.loss_mode == 'paper'
  use_ssim = config.ssim_weight > 0
  use_smooth = config.smooth_weight > 0
  use_icp = config.icp_weight > 0
  icp_loss_terms = _load_icp_loss_terms() if use_icp else None
  mid = config_lib.middle_frame_index(seq_length)
  pairs = frame_pairs(seq_length, legacy_mode)

  dynamic_shape = tf.shape(image_stack)
  height = image_stack.shape[1] if image_stack.shape[1] is not None else dynamic_shape[1]
  width = image_stack.shape[2] if image_stack.shape[2] is not None else dynamic_shape[2]

  # Shared pieces, each computed once: the area pyramid of the whole stack (s = 0 is the input
  # itself: an area resize to the same size is the identity), its frames, their corner tables
  # for the sampler, the native depths and (paper mode) the upsampled ones.
  pyramid = {0: image_stack}
  frames = {}
  corner_tables = {}
  native_depths = {}
  full_depths = {}

  def images_at(s: int) -> tf.Tensor:
    if s not in pyramid:
      pyramid[s] = _area_resize(image_stack, _scale_size(height, s), _scale_size(width, s))
    return pyramid[s]

  def frame(i: int, s: int) -> tf.Tensor:
    if (i, s) not in frames:
      frames[i, s] = images_at(s)[..., 3 * i:3 * (i + 1)]  # [B, h_s, w_s, 3]
    return frames[i, s]

  def corners(i: int, s: int) -> Optional[tf.Tensor]:
    if sampling.native_sampler(image_stack.dtype):
      return None  # The native sampler reads the frame itself.
    if (i, s) not in corner_tables:
      corner_tables[i, s] = sampling.corner_table(frame(i, s))  # [B, h_s, w_s, 12]
    return corner_tables[i, s]

  def native_depth(i: int, s: int) -> tf.Tensor:
    if (i, s) not in native_depths:
      native_depths[i, s] = 1.0 / disparities[i][s]
    return native_depths[i, s]

  # The pair transforms T_{source <- target}, shared by all scales.
  vectors = {}
  matrices = {}
  forward_matrices = {}
  for i, j in pairs:
    index, sign = pair_egomotion_sign(i, j, seq_length, legacy_mode)
    vec = egomotion[:, index, :]  # [B, 6]
    if sign > 0:
      vectors[i, j] = vec
      if index not in forward_matrices:
        forward_matrices[index] = transforms.egomotion_vec_to_mat(vec)
      matrices[i, j] = forward_matrices[index]
    elif config.inverse_motion == 'negate':
      vectors[i, j] = -vec
      matrices[i, j] = transforms.egomotion_vec_to_mat(-vec)
    else:
      if index not in forward_matrices:
        forward_matrices[index] = transforms.egomotion_vec_to_mat(vec)
      matrices[i, j] = transforms.invert_transform(forward_matrices[index])
      vectors[i, j] = transforms.mat_to_egomotion_vec(matrices[i, j])

  def target_depth(j: int, s: int) -> tf.Tensor:
    """Depth that warps into target frame j for scale s (computed once per (j, s))."""
    if not paper_mode or s == 0:
      return native_depth(j, s)
    if (j, s) not in full_depths:
      # The paper: upsample disparity to the input size (bilinear, half-pixel centres, as
      # monodepth2's F.interpolate(align_corners=False)), then invert.
      upsampled = tf.image.resize(disparities[j][s], _size(height, width), method='bilinear')
      full_depths[j, s] = 1.0 / upsampled  # [B, H, W, 1]
    return full_depths[j, s]

  # The automask's identity errors (unwarped source vs target), once per (pair, warp scale):
  # in paper mode all scales share them. The frames are data: no gradient flows here.
  identity_errors = {}

  def identity_error(i: int, j: int, warp_scale: int) -> tf.Tensor:
    if (i, j, warp_scale) not in identity_errors:
      source, target = frame(i, warp_scale), frame(j, warp_scale)
      identity_errors[i, j, warp_scale] = _pixel_error(
          tf.abs(source - target), ssim.ssim_error_map(source, target) if use_ssim else None,
          config)  # [B, h, w, 1]
    return identity_errors[i, j, warp_scale]

  def centres(x: tf.Tensor) -> tf.Tensor:
    """[B, h, w, C] -> [B, h-2, w-2, C], the pixels at the SSIM windows' centres."""
    return x[:, 1:-1, 1:-1, :]

  # One warp, L1 and SSIM per (scale, pair), as vid2depth. (Batching them along the batch axis
  # was measured slower on CPU: the per-item tensors stay in cache and the two cores overlap
  # independent items.)
  use_levers = config.min_reprojection or config.automask
  targets = list(dict.fromkeys(j for _, j in pairs))  # first-use order: sums as the default's
  reconstr, ssim_total, smooth = [], [], []
  icp_transform, icp_residual = [], []
  automask_shares = []
  maps = {}
  for s in range(num_scales):
    warp_scale = 0 if paper_mode else s
    per_pair = {}  # (i, j) -> (default terms, L1 map, mask, SSIM map, pooled mask), levers only
    for i, j in pairs:
      key = f's{s}/{i}-{j}'
      target = frame(j, warp_scale)
      warped, mask = projection.inverse_warp(
          frame(i, warp_scale), target_depth(j, s), matrices[i, j], intrinsics[:, warp_scale],
          intrinsics_inv[:, warp_scale], config.mask_edge_rule, corners(i, warp_scale),
          config.warp_padding)
      l1_terms, term_maps = photometric.reconstruction_loss(warped, target, mask)
      l1_error = term_maps['error']
      maps[f'warped/{key}'] = warped
      maps[f'mask/{key}'] = mask
      maps[f'l1_error/{key}'] = l1_error
      ssim_terms, ssim_error, pooled = {}, None, None
      if use_ssim:
        ssim_terms, term_maps = ssim.ssim_loss(warped, target, mask, config.ssim_mask_pool)
        ssim_error, pooled = term_maps['error'], term_maps['mask']
        maps[f'ssim_error/{key}'] = ssim_error
      if use_levers:
        per_pair[i, j] = ({**l1_terms, **ssim_terms}, l1_error, mask, ssim_error, pooled)
      else:
        reconstr.append(l1_terms['reconstr'])
        if use_ssim:
          ssim_total.append(ssim_terms['ssim'])
    if not use_levers:
      continue

    # monodepth2's levers (module docstring): per target with min_reprojection, else per pair.
    groups = ([(str(j), j, [i for i, t in pairs if t == j]) for j in targets]
              if config.min_reprojection else [(f'{i}-{j}', j, [i]) for i, j in pairs])
    for name, j, sources in groups:
      entries = [per_pair[i, j] for i in sources]
      if not config.automask and len(sources) == 1:
        # A single source: the default's terms, bit for bit.
        reconstr.append(entries[0][0]['reconstr'])
        if use_ssim:
          ssim_total.append(entries[0][0]['ssim'])
        continue
      errors = [_pixel_error(l1_error, ssim_error, config)
                for _, l1_error, _, ssim_error, _ in entries]  # K x [B, h, w, 1]
      if len(sources) > 1:
        best = _select_min_error(errors, [mask for _, _, mask, _, _ in entries])
        chosen = [tf.cast(tf.equal(best, k), tf.float32) for k in range(len(sources))]
        maps[f'selection/s{s}/{name}'] = tf.cast(
            tf.gather(tf.constant(sources, tf.int32), best), tf.float32)
        warped_error = tf.add_n([c * e for c, e in zip(chosen, errors)])  # [B, h, w, 1]
      else:
        chosen, warped_error = [None], errors[0]
      if config.automask:
        identity = identity_error(sources[0], j, warp_scale)  # [B, h, w, 1]
        for i in sources[1:]:
          identity = tf.minimum(identity, identity_error(i, j, warp_scale))
        keep = tf.cast(tf.logical_not(identity < warped_error), tf.float32)  # [B, h, w, 1]
        maps[f'automask/s{s}/{name}'] = keep
        automask_shares.append(1.0 - tf.reduce_mean(keep))
        chosen = [keep if c is None else c * keep for c in chosen]
      for c, (_, l1_error, mask, ssim_error, pooled) in zip(chosen, entries):
        reconstr.append(tf.reduce_mean(l1_error * (mask * c)))
        if use_ssim:
          ssim_total.append(tf.reduce_mean(ssim_error * (pooled * centres(c))))

  for s in range(num_scales):
    scale_weight = 1.0 / (2 ** s)
    if use_smooth:
      # Smoothness of each frame's native disparity against its frame at that scale (legacy:
      # the middle frame only), the frames batched; weight 1/2^s.
      smooth_frames = [mid] if legacy_mode else list(range(seq_length))
      terms, _ = smoothness.smoothness_loss(
          tf.concat([disparities[i][s] for i in smooth_frames], axis=0),
          tf.concat([frame(i, s) for i in smooth_frames], axis=0), config.smooth_normalization)
      smooth.append(scale_weight * len(smooth_frames) * terms['smooth'])
    if use_icp:
      # The 3D loss on native clouds: p = target frame j, q = source frame i; weight 1/2^s.
      clouds = {}
      for i, j in pairs:
        for k in (i, j):
          if k not in clouds:
            clouds[k] = projection.get_cloud(native_depth(k, s), intrinsics_inv[:, s])
        icp = icp_loss_terms(clouds[j], clouds[i], vectors[i, j],
                             decomposition=config.icp_decomposition)
        icp_transform.append(scale_weight * icp['transform_loss'])
        icp_residual.append(scale_weight * icp['residual_loss'])
        maps[f'icp_transform/s{s}/{i}-{j}'] = icp['transform']
        maps[f'icp_residual/s{s}/{i}-{j}'] = icp['residual']

  for (i, s), image in frames.items():
    maps[f'image/s{s}/{i}'] = image

  zero = tf.constant(0.0, tf.float32)

  def sum_of(values: List[tf.Tensor]) -> tf.Tensor:
    return tf.add_n(values) if values else zero

  terms = {
      'reconstr': sum_of(reconstr),
      'ssim': sum_of(ssim_total),
      'smooth': sum_of(smooth),
      'icp_transform': sum_of(icp_transform),
      'icp_residual': sum_of(icp_residual),
  }
  if config.automask:
    terms[AUTOMASK_SHARE] = tf.add_n(automask_shares) / len(automask_shares)
  total = config.reconstr_weight * terms['reconstr']
  if use_smooth:
    total += config.smooth_weight * terms['smooth']
  if use_ssim:
    total += config.ssim_weight * terms['ssim']
  if use_icp:
    total += config.icp_weight * (terms['icp_transform'] + terms['icp_residual'])
  return LossOutput(total=total, terms=terms, maps=maps)
