"""Pure TensorFlow camera geometry of vid2depth: poses, projection, warping, sampling.

No Keras, no configs, no state; every function takes a dynamic batch size B. The public
functions are marked tf.autograph.experimental.do_not_convert: they have no tensor-dependent
Python control flow, and autograph's source conversion of this package and the losses cost
about 20 s per process the first time a training step was traced.

Convention:
  Pixels: pixel (0, 0) lies at integer coordinates (0, 0), the CENTRE of the top-left pixel;
    x grows to the right (columns 0..W-1), y downwards (rows 0..H-1). Flattened pixel grids are
    row-major (index = y * W + x). There is no half-pixel offset anywhere (vid2depth's grid).
  Camera frame: x right, y down, z forward (along the optical axis); metres.
  Intrinsics: K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] in pixels of the image they belong to;
    K_s of scale s has fx, fy, cx, cy divided by 2**s (intrinsics.intrinsics_pyramid).
  Ego-motion: a 6-vector [tx, ty, tz, rx, ry, rz], metres and radians, pointing target ->
    source: it maps a point from the target camera's frame into the source camera's frame,
    p_source = R . p_target + t, with R = Rx(rx) . Ry(ry) . Rz(rz) (so Rz acts first) and each
    angle clipped to [-pi, pi]. As a matrix: T = [[R, t], [0, 0, 0, 1]], [B, 4, 4].
  Depth versus disparity: the depth network predicts disparity d (inverse depth, in
    (0.01, 10.01) for vid2depth's heads); depth z = 1 / d is the z coordinate of the camera-frame
    point (not the ray length). Geometry takes depth; only the smoothness loss uses disparity.
  Precision: float32 (float64 accepted for gradient checks); half precision is refused, since
    bfloat16 resolves pixel coordinates near 300 only to 2 px.
"""

from vid2depth_indoor.geometry.checks import GeometryInputError, check_float
from vid2depth_indoor.geometry.intrinsics import intrinsics_pyramid, invert_intrinsics
from vid2depth_indoor.geometry.projection import (backproject, get_cloud, inverse_warp,
                                                  pixel_grid, project)
from vid2depth_indoor.geometry.sampling import (MASK_EDGE_RULES, bilinear_sample,
                                                bilinear_sample_xy, corner_table)
from vid2depth_indoor.geometry.transforms import (compose, egomotion_vec_to_mat,
                                                  euler_to_matrix, invert_transform,
                                                  mat_to_egomotion_vec)

__all__ = [
    'GeometryInputError', 'MASK_EDGE_RULES', 'backproject', 'bilinear_sample',
    'bilinear_sample_xy', 'check_float', 'compose', 'corner_table', 'egomotion_vec_to_mat',
    'euler_to_matrix', 'get_cloud', 'intrinsics_pyramid', 'inverse_warp', 'invert_intrinsics',
    'invert_transform', 'mat_to_egomotion_vec', 'pixel_grid', 'project',
]
