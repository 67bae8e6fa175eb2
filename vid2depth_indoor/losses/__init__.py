"""vid2depth's loss terms as pure functions; only total.compute_losses applies weights.

Each term function returns ({name: unweighted scalar}, {name: diagnostic map}). The 3D loss
(icp_loss.py, built on the ICP op) is imported only when icp_weight > 0.
"""

from vid2depth_indoor.losses.photometric import reconstruction_loss
from vid2depth_indoor.losses.smoothness import smoothness_loss
from vid2depth_indoor.losses.ssim import ssim_error_map, ssim_loss
from vid2depth_indoor.losses.total import (TERM_NAMES, LossOutput, compute_losses, frame_pairs,
                                           pair_egomotion_sign)

__all__ = [
    'LossOutput', 'TERM_NAMES', 'compute_losses', 'frame_pairs', 'pair_egomotion_sign',
    'reconstruction_loss', 'smoothness_loss', 'ssim_error_map', 'ssim_loss',
]
