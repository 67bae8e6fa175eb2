"""Independent float64 numpy references of vid2depth's geometry, resizes and loss maps.

Written from the behavioural spec (../shared/spec/vid2depth-reference.md, sections 3 to 5), not
from the TensorFlow code under test; the tests compare the two. Per-point loops are avoided only
where numpy indexing makes the maths just as plain.
"""

import numpy as np
from scipy import ndimage


def bilinear_sample(image: np.ndarray, x: np.ndarray, y: np.ndarray,
                    rule: str = 'original'):
  """vid2depth's sampler for one image: image [H, W, C], x, y [h, w] -> ([h, w, C], [h, w])."""
  height, width = image.shape[:2]
  x = x.astype(np.float64)
  y = y.astype(np.float64)
  x0 = np.floor(x).astype(np.int64)
  y0 = np.floor(y).astype(np.int64)
  x1 = x0 + 1
  y1 = y0 + 1
  if rule == 'original':
    mask = (x0 >= 0) & (x1 <= width - 1) & (y0 >= 0) & (y1 <= height - 1)
  else:
    mask = (x >= 0) & (x <= width - 1) & (y >= 0) & (y <= height - 1)
  x0c, x1c = np.clip(x0, 0, width - 1), np.clip(x1, 0, width - 1)
  y0c, y1c = np.clip(y0, 0, height - 1), np.clip(y1, 0, height - 1)
  wa = (x1c - x) * (y1c - y)
  wb = (x1c - x) * (1 - (y1c - y))
  wc = (1 - (x1c - x)) * (y1c - y)
  wd = (1 - (x1c - x)) * (1 - (y1c - y))
  img = image.astype(np.float64)
  out = (wa[..., None] * img[y0c, x0c] + wb[..., None] * img[y1c, x0c]
         + wc[..., None] * img[y0c, x1c] + wd[..., None] * img[y1c, x1c])
  return out, mask.astype(np.float64)


def inverse_warp(image_source: np.ndarray, depth_target: np.ndarray, transform: np.ndarray,
                 intrinsics: np.ndarray, rule: str = 'original'):
  """One image: source [H, W, C], depth [H, W], T_{s<-t} [4, 4], K [3, 3] -> (warped, mask)."""
  height, width = depth_target.shape
  ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
  pixels = np.stack([xs, ys, np.ones_like(xs)], axis=0).reshape(3, -1)
  points = np.linalg.inv(intrinsics) @ pixels * depth_target.reshape(1, -1)
  points_source = transform[:3, :3] @ points + transform[:3, 3:]
  uvw = intrinsics @ points_source
  u = (uvw[0] / (uvw[2] + 1e-10)).reshape(height, width)
  v = (uvw[1] / (uvw[2] + 1e-10)).reshape(height, width)
  return bilinear_sample(image_source, u, v, rule)


def egomotion_matrix(vec: np.ndarray) -> np.ndarray:
  """[tx, ty, tz, rx, ry, rz] -> 4x4 with R = Rx Ry Rz written out factor by factor."""
  tx, ty, tz, rx, ry, rz = [float(v) for v in vec]
  rx, ry, rz = [float(np.clip(a, -np.pi, np.pi)) for a in (rx, ry, rz)]
  cx, sx, cy, sy, cz, sz = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry), np.cos(rz), np.sin(rz)
  mat_x = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
  mat_y = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
  mat_z = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
  out = np.eye(4)
  out[:3, :3] = mat_x @ mat_y @ mat_z
  out[:3, 3] = [tx, ty, tz]
  return out


def area_downsample(images: np.ndarray, factor: int) -> np.ndarray:
  """Block means [B, H, W, C] -> [B, H/f, W/f, C] (area resize by an integer factor)."""
  b, h, w, c = images.shape
  return images.reshape(b, h // factor, factor, w // factor, factor, c).mean(axis=(2, 4))


def resize_bilinear_half_pixel(images: np.ndarray, height: int, width: int) -> np.ndarray:
  """Bilinear resize with half-pixel centres (torch align_corners=False, TF2 default)."""
  _, in_h, in_w, _ = images.shape

  def axis_weights(out_size, in_size):
    src = (np.arange(out_size) + 0.5) * in_size / out_size - 0.5
    src = np.clip(src, 0, None)
    lo = np.minimum(np.floor(src).astype(int), in_size - 1)
    hi = np.minimum(lo + 1, in_size - 1)
    return lo, hi, src - lo

  y_lo, y_hi, y_w = axis_weights(height, in_h)
  x_lo, x_hi, x_w = axis_weights(width, in_w)
  top = images[:, y_lo] * (1 - y_w)[None, :, None, None] + images[:, y_hi] * y_w[None, :, None,
                                                                                 None]
  return top[:, :, x_lo] * (1 - x_w)[None, None, :, None] + top[:, :, x_hi] * x_w[None, None, :,
                                                                                   None]


def resize_nearest_legacy(images: np.ndarray, height: int, width: int) -> np.ndarray:
  """TF1 resize_nearest_neighbor (no half-pixel centres): src = min(floor(i*in/out), in-1)."""
  _, in_h, in_w, _ = images.shape
  ys = np.minimum(np.floor(np.arange(height) * (in_h / height)).astype(int), in_h - 1)
  xs = np.minimum(np.floor(np.arange(width) * (in_w / width)).astype(int), in_w - 1)
  return images[:, ys][:, :, xs]


def resize_bilinear_legacy(images: np.ndarray, height: int, width: int) -> np.ndarray:
  """TF1 resize_bilinear (no half-pixel centres): src = i*in/out, neighbours clamped."""
  _, in_h, in_w, _ = images.shape
  out = np.zeros((images.shape[0], height, width, images.shape[3]))
  for i in range(height):
    sy = i * in_h / height
    y0 = int(np.floor(sy))
    y1 = min(y0 + 1, in_h - 1)
    fy = sy - y0
    for j in range(width):
      sx = j * in_w / width
      x0 = int(np.floor(sx))
      x1 = min(x0 + 1, in_w - 1)
      fx = sx - x0
      out[:, i, j] = ((1 - fy) * ((1 - fx) * images[:, y0, x0] + fx * images[:, y0, x1])
                      + fy * ((1 - fx) * images[:, y1, x0] + fx * images[:, y1, x1]))
  return out


def _box3_valid(x: np.ndarray) -> np.ndarray:
  """3x3 mean over each full window of [B, H, W, C] -> [B, H-2, W-2, C]."""
  filtered = ndimage.uniform_filter(x.astype(np.float64), size=(1, 3, 3, 1), mode='constant')
  return filtered[:, 1:-1, 1:-1, :]


def ssim_error(x: np.ndarray, y: np.ndarray) -> np.ndarray:
  """clip((1 - SSIM) / 2, 0, 1) with 3x3 VALID means, c1 = 0.01^2, c2 = 0.03^2."""
  c1, c2 = 0.01 ** 2, 0.03 ** 2
  mu_x, mu_y = _box3_valid(x), _box3_valid(y)
  sigma_x = _box3_valid(x * x) - mu_x ** 2
  sigma_y = _box3_valid(y * y) - mu_y ** 2
  sigma_xy = _box3_valid(x * y) - mu_x * mu_y
  ssim = ((2 * mu_x * mu_y + c1) * (2 * sigma_xy + c2)) / (
      (mu_x ** 2 + mu_y ** 2 + c1) * (sigma_x + sigma_y + c2))
  return np.clip((1 - ssim) / 2, 0, 1)


def pool_mask(mask: np.ndarray, pool: str) -> np.ndarray:
  """3x3 VALID average or minimum of [B, H, W, 1]."""
  if pool == 'avg':
    return _box3_valid(mask)
  return ndimage.minimum_filter(mask, size=(1, 3, 3, 1), mode='nearest')[:, 1:-1, 1:-1, :]


def smoothness(disparity: np.ndarray, image: np.ndarray) -> float:
  """vid2depth's edge-aware smoothness of one disparity map [B, H, W, 1] vs image [B, H, W, 3]."""
  d = disparity.astype(np.float64)
  img = image.astype(np.float64)
  ddx = d[:, :, :-1] - d[:, :, 1:]
  ddy = d[:, :-1] - d[:, 1:]
  wx = np.exp(-np.mean(np.abs(img[:, :, :-1] - img[:, :, 1:]), axis=3, keepdims=True))
  wy = np.exp(-np.mean(np.abs(img[:, :-1] - img[:, 1:]), axis=3, keepdims=True))
  return float(np.mean(np.abs(ddx * wx)) + np.mean(np.abs(ddy * wy)))
