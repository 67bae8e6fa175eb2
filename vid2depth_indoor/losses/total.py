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
"""

from typing import Callable, Dict, List, NamedTuple, Sequence, Tuple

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


class LossOutput(NamedTuple):
  """What compute_losses returns.

  Attributes:
    total: float32 scalar, the weighted objective (without weight decay, which the model adds
      when LossConfig.apply_weight_decay).
    terms: {name: float32 scalar} for every name in TERM_NAMES, UNweighted; a term whose weight
      is 0 is not computed and reads 0.
    maps: diagnostic tensors for summaries, keyed '<kind>/s<scale>/<source>-<target>':
      'warped' [B, h, w, 3], 'mask' [B, h, w, 1], 'l1_error' [B, h, w, 3], 'ssim_error'
      [B, h-2, w-2, 3] (if ssim_weight > 0), 'icp_residual' [B, h_s, w_s, 3] and
      'icp_transform' [B, 6] (if icp_weight > 0); plus 'image/s<scale>/<frame>' [B, h_s, w_s, 3]
      for the area-resized frames that were computed. h x w is the scale's size in 'vid2depth'
      mode and the input size in 'paper' mode.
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

  def corners(i: int, s: int) -> tf.Tensor:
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

  # One warp, L1 and SSIM per (scale, pair), as vid2depth. (Batching them along the batch axis
  # was measured slower on CPU: the per-item tensors stay in cache and the two cores overlap
  # independent items.)
  reconstr, ssim_total, smooth = [], [], []
  icp_transform, icp_residual = [], []
  maps = {}
  for s in range(num_scales):
    warp_scale = 0 if paper_mode else s
    for i, j in pairs:
      key = f's{s}/{i}-{j}'
      target = frame(j, warp_scale)
      warped, mask = projection.inverse_warp(
          frame(i, warp_scale), target_depth(j, s), matrices[i, j], intrinsics[:, warp_scale],
          intrinsics_inv[:, warp_scale], config.mask_edge_rule, corners(i, warp_scale))
      terms, term_maps = photometric.reconstruction_loss(warped, target, mask)
      reconstr.append(terms['reconstr'])
      maps[f'warped/{key}'] = warped
      maps[f'mask/{key}'] = mask
      maps[f'l1_error/{key}'] = term_maps['error']
      if use_ssim:
        terms, term_maps = ssim.ssim_loss(warped, target, mask, config.ssim_mask_pool)
        ssim_total.append(terms['ssim'])
        maps[f'ssim_error/{key}'] = term_maps['error']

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
  total = config.reconstr_weight * terms['reconstr']
  if use_smooth:
    total += config.smooth_weight * terms['smooth']
  if use_ssim:
    total += config.ssim_weight * terms['ssim']
  if use_icp:
    total += config.icp_weight * (terms['icp_transform'] + terms['icp_residual'])
  return LossOutput(total=total, terms=terms, maps=maps)
