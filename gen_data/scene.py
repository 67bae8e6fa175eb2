"""A procedural indoor scene, a hand-held camera path through it, and a vectorised ray caster.

Used by synthetic.py. Everything is a function of the seed (numpy Generator streams), so a
seed always gives the same room, textures, trajectory and sensor noise.

Convention: world frame x east, y north, z up, metres; the room is the box
[0, Lx] x [0, Ly] x [0, Lz] with the floor at z = 0. Camera frame as everywhere in the project
(x right, y down, z forward); poses are camera to world (TUM's groundtruth.txt convention).

Scene: walls, floor and ceiling (the inside of a box) plus furniture made of boxes (tables with
legs, shelves, cabinets, sofas, chairs, crates, pillars, a monitor with a near-black screen),
posters, a door, a rug, skirting boards and ceiling lamps. Every surface is textured with
periodic procedural textures (FFT multi-scale noise coloured as plaster, wood planks, brick,
fabric, tiles, book spines, cardboard, metal and photo-like posters) sampled through a small mip
pyramid, so there is detail at every image scale from 640x480 down to 160x96 and little
aliasing flicker. Shading is Lambertian (view independent, so brightness constancy holds) under
two ceiling point lights plus ambient light.
"""

import dataclasses
import math
from typing import Dict, List, Optional, Tuple

import numpy as np

TEX_SIZE = 512  # texels per texture side (a power of two: wrap-around uses a bit mask)
MIP_LEVELS = 4

# Kinect-like depth sensing limits.
DEPTH_MAX = 8.0  # metres; farther surfaces give no reading
DEPTH_MIN = 0.45  # metres; nearer ones neither
GRAZING_COS = 0.15  # |cos| between ray and normal below this (about 81 degrees): no reading
DARK_ALBEDO = 0.07  # albedo below this (black screens, black print): no reading
EDGE_JUMP = 0.05  # relative depth jump that casts a 4-pixel shadow band (projector offset)


# ----------------------------------------------------------------------------------------------
# Textures.


class NoiseBank:
  """Periodic multi-scale noise fields of one scene, each spectrum computed once.

  fbm(beta, stretch) is white noise with amplitude spectrum 1 / f**beta (std 1). A scene needs
  a few dozen such fields; the bank synthesises one per (beta, stretch) and hands out random
  circular shifts and flips of it, which look unrelated, at the cost of a copy.
  """

  def __init__(self, rng: np.random.Generator, size: int = TEX_SIZE):
    self._rng = np.random.default_rng(rng.integers(1 << 62))
    self._size = size
    self._fields: Dict[Tuple[float, float, float], np.ndarray] = {}

  def _make(self, beta: float, stretch: Tuple[float, float]) -> np.ndarray:
    # numpy's FFT, not OpenCV's: OpenCV's thread pool, once started in a parent process,
    # deadlocks forked children (synthetic.py and gen_data fork their workers).
    n = self._size
    white = self._rng.random((n, n), dtype=np.float32) - np.float32(0.5)
    spec = np.fft.rfft2(white)
    fy = np.fft.fftfreq(n).astype(np.float32)[:, None] * stretch[0]
    fx = np.fft.rfftfreq(n).astype(np.float32)[None, :] * stretch[1]
    radius = np.sqrt(fx * fx + fy * fy)
    radius[0, 0] = 1.0
    amp = radius ** np.float32(-beta)
    amp[0, 0] = 0.0
    out = np.fft.irfft2(spec * amp, s=(n, n)).astype(np.float32)
    return (out - out.mean()) / (out.std() + 1e-8)

  def band(self, rng: np.random.Generator, shortest: float, longest: float) -> np.ndarray:
    """Band-pass noise with wavelengths between shortest and longest texels (std 1)."""
    key = (-1.0, float(shortest), float(longest))
    if key not in self._fields:
      n = self._size
      spec = np.fft.rfft2(self._rng.random((n, n), dtype=np.float32) - np.float32(0.5))
      fy = np.fft.fftfreq(n)[:, None]
      fx = np.fft.rfftfreq(n)[None, :]
      radius = np.sqrt(fx * fx + fy * fy)
      mask = ((radius >= 1.0 / longest) & (radius <= 1.0 / shortest)).astype(np.float32)
      out = np.fft.irfft2(spec * mask, s=(n, n)).astype(np.float32)
      self._fields[key] = (out - out.mean()) / (out.std() + 1e-8)
    return self._shuffled(rng, self._fields[key], isotropic=True)

  def _shuffled(self, rng, field, isotropic: bool) -> np.ndarray:
    field = np.roll(field, (int(rng.integers(self._size)), int(rng.integers(self._size))), (0, 1))
    if rng.random() < 0.5:
      field = field[::-1]
    if rng.random() < 0.5:
      field = field[:, ::-1]
    if isotropic and rng.random() < 0.5:
      field = field.T
    return np.ascontiguousarray(field)

  def fbm(self, rng: np.random.Generator, beta: float,
          stretch: Tuple[float, float] = (1.0, 1.0)) -> np.ndarray:
    key = (float(beta), float(stretch[0]), float(stretch[1]))
    if key not in self._fields:
      self._fields[key] = self._make(beta, stretch)
    return self._shuffled(rng, self._fields[key], isotropic=stretch[0] == stretch[1])


def _colour(rng: np.random.Generator, lo: Tuple[float, float, float],
            hi: Tuple[float, float, float]) -> np.ndarray:
  return np.array([rng.uniform(a, b) for a, b in zip(lo, hi)], dtype=np.float32)


def _lerp(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
  return a[None, None, :] * (1.0 - t[..., None]) + b[None, None, :] * t[..., None]


def _detail(rng, bank, strength: float) -> np.ndarray:
  """Luminance variation every material gets (multiplicative): fine grain plus blotches of
  4-48 texels, the scale a pixel spans at 160x96 to 320x192 a few metres away, where the
  photometric loss needs contrast to tell depths apart."""
  return (1.0 + strength * (0.6 * bank.fbm(rng, 0.6) + 0.4 * bank.fbm(rng, 1.1)) +
          1.5 * strength * bank.band(rng, 4.0, 48.0))


def texture_plaster(rng, bank) -> np.ndarray:
  base = _colour(rng, (0.55, 0.5, 0.45), (0.9, 0.88, 0.85))
  mottling = 1.0 + 0.16 * bank.fbm(rng, 1.4)
  img = base[None, None, :] * mottling[..., None] * _detail(rng, bank, 0.08)[..., None]
  # Wallpaper-like faint stripes on some walls.
  if rng.random() < 0.5:
    period = rng.choice([16, 32, 64])
    x = np.arange(TEX_SIZE, dtype=np.float32)[None, :]
    img = img * (1.0 + 0.07 * np.sin(2 * np.pi * x / period))[..., None]
  return img


def texture_wood(rng, bank, planks: bool) -> np.ndarray:
  light = _colour(rng, (0.5, 0.32, 0.16), (0.8, 0.6, 0.38))
  dark = light * rng.uniform(0.45, 0.7)
  y, x = np.mgrid[0:TEX_SIZE, 0:TEX_SIZE].astype(np.float32)
  warp = bank.fbm(rng, 1.6)
  period = rng.uniform(6.0, 14.0)
  rings = 0.5 + 0.5 * np.sin(2 * np.pi * (x / period + 0.9 * warp))
  grain = bank.fbm(rng, 0.9, stretch=(0.12, 1.0))  # streaks along the rows (the grain)
  t = np.clip(0.35 + 0.35 * rings + 0.18 * grain, 0, 1)
  img = _lerp(dark, light, t)
  if planks:
    width = int(rng.choice([32, 64]))
    plank = (x // width).astype(int)
    shade = 1.0 + 0.18 * rng.standard_normal(TEX_SIZE // width + 1).astype(np.float32)
    img *= shade[plank][..., None]
    gap = (x % width) < 1.5
    img[gap] *= 0.35
    # Staggered butt joints.
    joint_y = rng.integers(0, TEX_SIZE, TEX_SIZE // width + 1)
    img[(np.abs(y - joint_y[plank]) < 1.0)] *= 0.4
  return img * _detail(rng, bank, 0.06)[..., None]


def texture_brick(rng, bank) -> np.ndarray:
  y, x = np.mgrid[0:TEX_SIZE, 0:TEX_SIZE].astype(np.float32)
  bh, bw = 16, 64
  row = (y // bh).astype(int)
  xs = x + (row % 2) * (bw // 2)
  col = (xs // bw).astype(int) % (TEX_SIZE // bw)
  base = _colour(rng, (0.45, 0.18, 0.12), (0.7, 0.38, 0.28))
  per_brick = 1.0 + 0.2 * rng.standard_normal((TEX_SIZE // bh + 1, TEX_SIZE // bw + 1))
  img = base[None, None, :] * per_brick[row, col][..., None].astype(np.float32)
  img = img * (1.0 + 0.15 * bank.fbm(rng, 0.8))[..., None]
  mortar = ((y % bh) < 2) | ((xs % bw) < 2)
  img[mortar] = _colour(rng, (0.6, 0.58, 0.55), (0.8, 0.78, 0.75))
  return img * _detail(rng, bank, 0.06)[..., None]


def texture_fabric(rng, bank) -> np.ndarray:
  y, x = np.ogrid[0:TEX_SIZE, 0:TEX_SIZE]
  x, y = x.astype(np.float32), y.astype(np.float32)
  base = _colour(rng, (0.15, 0.15, 0.2), (0.75, 0.6, 0.7))
  weave = 1.0 + 0.12 * np.sin(2 * np.pi * x / 4) * np.sin(2 * np.pi * y / 4)
  img = base[None, None, :] * weave[..., None] * (1.0 + 0.2 * bank.fbm(rng, 1.2))[..., None]
  if rng.random() < 0.6:  # plaid stripes
    accent = _colour(rng, (0.1, 0.1, 0.1), (0.9, 0.9, 0.9))
    period = int(rng.choice([64, 128]))
    band = np.broadcast_to(((x % period) < period // 6), img.shape[:2]) | \
        ((y % period) < period // 6)
    img[band] = 0.5 * img[band] + 0.5 * accent
  return img * _detail(rng, bank, 0.08)[..., None]


def texture_tiles(rng, bank) -> np.ndarray:
  y, x = np.mgrid[0:TEX_SIZE, 0:TEX_SIZE].astype(np.float32)
  size = int(rng.choice([32, 64]))
  base = _colour(rng, (0.45, 0.45, 0.45), (0.85, 0.82, 0.78))
  tile = ((y // size).astype(int) * 131 + (x // size).astype(int) * 71) % 97
  shade = 1.0 + 0.12 * rng.standard_normal(97).astype(np.float32)
  veins = 1.0 - 0.2 * np.abs(bank.fbm(rng, 1.3)) ** 0.5 + 0.1 * bank.fbm(rng, 0.7)
  img = base[None, None, :] * (shade[tile] * veins)[..., None]
  grout = ((x % size) < 1.5) | ((y % size) < 1.5)
  img[grout] *= 0.45
  return img * _detail(rng, bank, 0.05)[..., None]


def texture_books(rng, bank) -> np.ndarray:
  """Book spines on shelves: columns of random widths and colours, shelf boards between rows."""
  img = np.zeros((TEX_SIZE, TEX_SIZE, 3), np.float32)
  shelf = int(rng.choice([64, 96, 128]))
  for top in range(0, TEX_SIZE, shelf):
    x = 0
    while x < TEX_SIZE:
      w = int(rng.integers(4, 14))
      h = int(rng.integers(shelf // 2, shelf - 6))
      colour = _colour(rng, (0.05, 0.05, 0.05), (0.9, 0.85, 0.8))
      img[top + shelf - h:top + shelf, x:x + w] = colour
      # A label band on some spines.
      if rng.random() < 0.5 and h > 20:
        ly = top + shelf - h + int(rng.integers(4, h - 8))
        img[ly:ly + 3, x + 1:x + w - 1] = 1.0 - colour
      x += w
    img[top:top + 4] = _colour(rng, (0.35, 0.22, 0.12), (0.6, 0.45, 0.3))
  img = np.where(img.sum(-1, keepdims=True) == 0, 0.08, img)
  return img * _detail(rng, bank, 0.1)[..., None]


def texture_cardboard(rng, bank) -> np.ndarray:
  base = _colour(rng, (0.55, 0.4, 0.25), (0.72, 0.55, 0.38))
  img = base[None, None, :] * (1.0 + 0.12 * bank.fbm(rng, 1.0))[..., None]
  y = np.arange(TEX_SIZE)[:, None]
  corrugation = 1.0 + 0.04 * np.sin(2 * np.pi * y / 3.0)
  img *= corrugation[..., None]
  band = rng.integers(0, TEX_SIZE - 24)
  img[band:band + 24] *= np.array([1.2, 1.15, 1.0], np.float32)
  return img * _detail(rng, bank, 0.08)[..., None]


def texture_metal(rng, bank) -> np.ndarray:
  base = _colour(rng, (0.3, 0.32, 0.35), (0.7, 0.72, 0.75))
  brushed = bank.fbm(rng, 0.7, stretch=(1.0, 0.05))
  img = base[None, None, :] * (1.0 + 0.1 * brushed + 0.1 * bank.fbm(rng, 1.3))[..., None]
  return img * _detail(rng, bank, 0.06)[..., None]


def texture_dark(rng, bank) -> np.ndarray:
  """A near-black screen or lacquer: below the depth sensor's reflectivity threshold."""
  level = rng.uniform(0.02, 0.045)
  img = np.full((TEX_SIZE, TEX_SIZE, 3), level, np.float32)
  return img * (1.0 + 0.25 * bank.fbm(rng, 1.0))[..., None]


def texture_poster(rng, bank) -> np.ndarray:
  """Photo-like print: smooth colour fields, shapes, a gradient sky, text lines, fine grain."""
  n = TEX_SIZE
  yy = (np.arange(n, dtype=np.float32) / n)[:, None]
  palette = np.stack([_colour(rng, (0.0, 0.0, 0.0), (1.0, 1.0, 1.0)) for _ in range(5)])
  t = np.clip(0.5 + 0.3 * bank.fbm(rng, 2.0), 0, 0.999) * (len(palette) - 1)
  lo = t.astype(np.int32)
  frac = (t - lo)[..., None]
  img = palette[lo] * (1 - frac) + palette[lo + 1] * frac
  horizon = int(rng.uniform(0.3, 0.6) * n)
  top, bottom = _colour(rng, (0.3, 0.4, 0.6), (0.7, 0.8, 1.0)), _colour(rng, (0.7,) * 3, (1.0,) * 3)
  ramp = (np.arange(horizon, dtype=np.float32) / horizon)[:, None, None]
  img[:horizon] = top * (1 - ramp) + bottom * ramp
  for _ in range(int(rng.integers(4, 10))):
    # Each shape only touches its bounding window.
    cx, cy, r = rng.uniform(0.1, 0.9) * n, rng.uniform(0.1, 0.9) * n, rng.uniform(0.03, 0.18) * n
    ry = r * rng.uniform(0.3, 1.5)
    x0, x1 = int(max(cx - r, 0)), int(min(cx + r + 1, n))
    y0, y1 = int(max(cy - max(r, ry), 0)), int(min(cy + max(r, ry) + 1, n))
    ys = np.arange(y0, y1, dtype=np.float32)[:, None] - cy
    xs = np.arange(x0, x1, dtype=np.float32)[None, :] - cx
    mask = (xs * xs + ys * ys < r * r) if rng.random() < 0.5 else \
        ((np.abs(xs) < r) & (np.abs(ys) < ry))
    window = img[y0:y1, x0:x1]
    window[mask] = 0.3 * window[mask] + 0.7 * _colour(rng, (0.0,) * 3, (1.0,) * 3)
  # Text lines near the bottom: dashes along a few thin rows.
  first = rng.uniform(0.78, 0.86)
  xs = np.arange(n, dtype=np.float32) / n
  for k in range(4):
    row = int((first + 0.03 * k) * n)
    dashes = (np.sin(xs * rng.uniform(150, 260)) > -0.2) & (xs > 0.08) & \
        (xs < rng.uniform(0.5, 0.92))
    img[row - 3:row + 3, dashes] = 0.03
  img = img.astype(np.float32) * _detail(rng, bank, 0.05)[..., None]
  # A printed frame border.
  b = max(2, n // 50)
  img[:b] = img[-b:] = 0.95
  img[:, :b] = img[:, -b:] = 0.95
  return img


def _mip_pyramid(textures: List[np.ndarray]) -> Tuple[np.ndarray, np.ndarray]:
  """Packs [T] float RGB textures into one uint32 table holding every mip level.

  Returns:
    (packed uint32 [total], base offsets int64 [MIP_LEVELS, T]); level L of texture k is a
    (TEX_SIZE >> L)^2 block at base[L, k], row-major.
  """
  level = np.clip(np.stack(textures), 0.0, 1.0).astype(np.float32)  # [T, S, S, 3]
  count = level.shape[0]
  blocks, bases, offset = [], np.zeros((MIP_LEVELS, count), np.int64), 0
  for lv in range(MIP_LEVELS):
    if lv:
      level = 0.25 * (level[:, 0::2, 0::2] + level[:, 1::2, 0::2] + level[:, 0::2, 1::2] +
                      level[:, 1::2, 1::2])
    q = np.rint(level * 255.0).astype(np.uint32)
    packed = (q[..., 0] | (q[..., 1] << 8) | (q[..., 2] << 16)).reshape(count, -1)
    for k in range(count):
      bases[lv, k] = offset + k * packed.shape[1]
    offset += packed.size
    blocks.append(packed.ravel())
  return np.concatenate(blocks), bases


# ----------------------------------------------------------------------------------------------
# Scene description.

# Face order of a box: -x, +x, -y, +y, -z, +z (index = 2 * axis + (0 for the minus side)).
FACE_NAMES = ('-x', '+x', '-y', '+y', '-z', '+z')


@dataclasses.dataclass
class Box:
  """A box: centre (world), half extents (local axes), yaw about world z, a material per face."""
  centre: np.ndarray
  half: np.ndarray
  yaw: float
  materials: Tuple[str, ...]  # six material names, FACE_NAMES order
  fit_faces: Tuple[bool, ...] = (False,) * 6  # texture stretched once over the face (posters)


@dataclasses.dataclass
class Scene:
  """Room, boxes, materials, lights and the packed textures of one seed."""
  room: np.ndarray  # (Lx, Ly, Lz)
  boxes: List[Box]
  texture_names: List[str]
  texels: Dict[str, float]  # material -> metres per texel
  packed: np.ndarray
  bases: np.ndarray
  lights: np.ndarray  # [L, 3] positions
  light_power: np.ndarray  # [L, 3] RGB
  ambient: float
  # Face tables (room faces 0..5, then 6 per box), filled by build_face_tables.
  face_tex: np.ndarray = None
  face_u0: np.ndarray = None
  face_v0: np.ndarray = None
  face_su: np.ndarray = None
  face_sv: np.ndarray = None
  face_normal: np.ndarray = None
  box_corners: np.ndarray = None  # [N, 8, 3]
  tables: Dict[str, np.ndarray] = None  # per-face lookup tables for shade()


def _texture_set(rng) -> Tuple[List[str], List[np.ndarray], Dict[str, float]]:
  makers = [
      ('wall_a', texture_plaster, 0.01), ('wall_b', None, 0.006), ('floor', None, 0.012),
      ('ceiling', texture_plaster, 0.015),
      ('wood_a', lambda r, b: texture_wood(r, b, False), 0.004),
      ('wood_b', lambda r, b: texture_wood(r, b, True), 0.006), ('fabric_a', texture_fabric, 0.004),
      ('fabric_b', texture_fabric, 0.005), ('books', texture_books, 0.0035),
      ('cardboard', texture_cardboard, 0.004), ('metal', texture_metal, 0.004),
      ('dark', texture_dark, 0.005), ('rug', texture_fabric, 0.006),
  ] + [(f'poster_{i}', texture_poster, 0.0015) for i in range(4)]  # texel used off walls
  names, textures, texels = [], [], {}
  bank = NoiseBank(rng)
  for name, maker, texel in makers:
    sub = np.random.default_rng(rng.integers(1 << 62))
    if name == 'wall_b':
      maker = texture_brick if sub.random() < 0.5 else texture_plaster
    if name == 'floor':
      choice = sub.random()
      maker = (lambda r, b: texture_wood(r, b, True)) if choice < 0.45 else (
          texture_tiles if choice < 0.8 else texture_fabric)
    names.append(name)
    textures.append(maker(sub, bank))
    texels[name] = texel
  texels['lamp'] = 0.01
  names.append('lamp')
  textures.append(np.full((TEX_SIZE, TEX_SIZE, 3), 0.97, np.float32) *
                  (1.0 + 0.02 * bank.fbm(rng, 1.0))[..., None])
  return names, textures, texels


def _footprint(centre, half, yaw) -> Tuple[float, float, float, float]:
  """Axis-aligned bounds (x0, x1, y0, y1) of a yawed box's footprint."""
  c, s = abs(math.cos(yaw)), abs(math.sin(yaw))
  hx = c * half[0] + s * half[1]
  hy = s * half[0] + c * half[1]
  return centre[0] - hx, centre[0] + hx, centre[1] - hy, centre[1] + hy


def _rect_distance(rect, points: np.ndarray) -> float:
  x0, x1, y0, y1 = rect
  dx = np.maximum(np.maximum(x0 - points[:, 0], points[:, 0] - x1), 0)
  dy = np.maximum(np.maximum(y0 - points[:, 1], points[:, 1] - y1), 0)
  return float(np.sqrt(dx * dx + dy * dy).min())


def _overlaps(rect, rects, margin=0.05) -> bool:
  x0, x1, y0, y1 = rect
  for a0, a1, b0, b1 in rects:
    if x0 < a1 + margin and a0 < x1 + margin and y0 < b1 + margin and b0 < y1 + margin:
      return True
  return False


def _place(rng, room, half, path_xy, rects, against_wall: bool, clearance: float,
           tries: int = 60) -> Optional[Tuple[np.ndarray, float]]:
  """A floor position and yaw for a box footprint, clear of the path and other furniture."""
  lx, ly = room[0], room[1]
  for _ in range(tries):
    if against_wall:
      wall = int(rng.integers(4))
      yaw = [0.0, math.pi, math.pi / 2, -math.pi / 2][wall]
      # Local +y (depth axis) faces into the room; the back touches the wall.
      hx, hy = (half[0], half[1]) if wall < 2 else (half[1], half[0])
      if wall == 0:  # south wall (y = 0)
        centre = (rng.uniform(hx, lx - hx), hy + 0.02)
      elif wall == 1:  # north wall
        centre = (rng.uniform(hx, lx - hx), ly - hy - 0.02)
      elif wall == 2:  # east wall (x = Lx)
        centre = (lx - hx - 0.02, rng.uniform(hy, ly - hy))
      else:  # west wall
        centre = (hx + 0.02, rng.uniform(hy, ly - hy))
    else:
      yaw = float(rng.uniform(0, math.pi)) if rng.random() < 0.6 else 0.0
      r = math.hypot(half[0], half[1])
      centre = (rng.uniform(r + 0.1, lx - r - 0.1), rng.uniform(r + 0.1, ly - r - 0.1))
    rect = _footprint(centre, half, yaw)
    if rect[0] < 0 or rect[2] < 0 or rect[1] > lx or rect[3] > ly:
      continue
    if _rect_distance(rect, path_xy) < clearance or _overlaps(rect, rects):
      continue
    rects.append(rect)
    return np.array(centre, np.float64), yaw
  return None


def _local_to_world(centre_xy, yaw, local) -> np.ndarray:
  c, s = math.cos(yaw), math.sin(yaw)
  return np.array([centre_xy[0] + c * local[0] - s * local[1],
                   centre_xy[1] + s * local[0] + c * local[1], local[2]])


def _anchor_objects(rng, room, path_xy, anchors, rects) -> List[Box]:
  """A table or a stack of crates in the middle of each loop of the path, when it fits."""
  out = []
  for ax, ay in anchors:
    if rng.random() < 0.15:
      continue
    yaw = float(rng.uniform(0, math.pi))
    if rng.random() < 0.6:
      half = np.array([rng.uniform(0.3, 0.55), rng.uniform(0.25, 0.4), 0.0])
      height = rng.uniform(0.72, 0.78)
    else:
      half = np.array([rng.uniform(0.2, 0.4), rng.uniform(0.2, 0.4), 0.0])
      height = rng.uniform(0.4, 1.0)
    rect = _footprint((ax, ay), half, yaw)
    if _rect_distance(rect, path_xy) < 0.5 or _overlaps(rect, rects):
      continue
    rects.append(rect)
    mat = rng.choice(['wood_a', 'wood_b', 'cardboard', 'metal'])
    out.append(Box(np.array([ax, ay, height / 2]), np.array([half[0], half[1], height / 2]), yaw,
                   (mat,) * 6))
    # Something on top, for more depth structure in the middle of the view.
    hh = rng.uniform(0.05, 0.2)
    out.append(Box(np.array([ax, ay, height + hh]),
                   np.array([half[0] * rng.uniform(0.3, 0.6), half[1] * rng.uniform(0.3, 0.6), hh]),
                   yaw + float(rng.uniform(-0.6, 0.6)),
                   (rng.choice(['books', 'cardboard', 'fabric_b', 'poster_1']),) * 6))
  return out


def _furniture(rng, room, path_xy, anchors=()) -> List[Box]:
  boxes: List[Box] = []
  rects: List[Tuple[float, float, float, float]] = []
  lz = room[2]
  boxes.extend(_anchor_objects(rng, room, path_xy, anchors, rects))

  def add(centre, half, yaw, mats, fit=(False,) * 6):
    boxes.append(Box(np.asarray(centre, np.float64), np.asarray(half, np.float64), float(yaw),
                     tuple(mats), tuple(fit)))

  def uniform(m):
    return (m,) * 6

  kinds = ['table', 'shelf', 'cabinet', 'sofa', 'chair', 'crate', 'crate', 'pillar', 'shelf',
           'table', 'crate', 'chair', 'cabinet']
  rng.shuffle(kinds)
  count = int(rng.integers(9, 14))
  for kind in kinds[:count]:
    if kind == 'table':
      half = np.array([rng.uniform(0.5, 0.9), rng.uniform(0.3, 0.5), 0.0])
      height = rng.uniform(0.72, 0.78)
      placed = _place(rng, room, half, path_xy, rects, False, 0.55)
      if not placed:
        continue
      xy, yaw = placed
      wood = rng.choice(['wood_a', 'wood_b', 'metal'])
      add(_local_to_world(xy, yaw, (0, 0, height - 0.02)), (half[0], half[1], 0.02), yaw,
          uniform(wood))
      for sx in (-1, 1):
        for sy in (-1, 1):
          leg = (sx * (half[0] - 0.06), sy * (half[1] - 0.06), (height - 0.04) / 2)
          add(_local_to_world(xy, yaw, leg), (0.025, 0.025, (height - 0.04) / 2), yaw,
              uniform('metal'))
      # Things on the table: a monitor with a black screen, books, a box.
      for _ in range(int(rng.integers(1, 4))):
        item = rng.random()
        lx_ = rng.uniform(-half[0] + 0.25, half[0] - 0.25)
        ly_ = rng.uniform(-half[1] + 0.15, half[1] - 0.15)
        if item < 0.35:
          w, h = rng.uniform(0.22, 0.32), rng.uniform(0.16, 0.22)
          mats = ('metal', 'metal', 'dark', 'dark', 'metal', 'metal')
          add(_local_to_world(xy, yaw, (lx_, ly_, height + 0.08 + h)), (w, 0.02, h), yaw, mats)
          add(_local_to_world(xy, yaw, (lx_, ly_, height + 0.04)), (0.04, 0.04, 0.04), yaw,
              uniform('metal'))
        else:
          hh = rng.uniform(0.03, 0.15)
          add(_local_to_world(xy, yaw, (lx_, ly_, height + hh)),
              (rng.uniform(0.06, 0.2), rng.uniform(0.05, 0.15), hh), yaw + rng.uniform(-0.5, 0.5),
              uniform(rng.choice(['cardboard', 'books', 'fabric_a', 'poster_0'])))
    elif kind in ('shelf', 'cabinet'):
      if kind == 'shelf':
        half = np.array([rng.uniform(0.4, 0.8), rng.uniform(0.15, 0.22), 0.0])
        hz = rng.uniform(0.7, min(1.05, lz / 2 - 0.1))
        front = 'books'
      else:
        half = np.array([rng.uniform(0.3, 0.6), rng.uniform(0.2, 0.3), 0.0])
        hz = rng.uniform(0.35, 0.55)
        front = rng.choice(['wood_b', 'metal', 'wood_a'])
      placed = _place(rng, room, half, path_xy, rects, True, 0.45)
      if not placed:
        continue
      xy, yaw = placed
      side = rng.choice(['wood_a', 'wood_b'])
      mats = (side, side, side, front, side, side)  # local +y faces the room
      add((xy[0], xy[1], hz), (half[0], half[1], hz), yaw, mats)
      if kind == 'cabinet' and rng.random() < 0.7:
        hh = rng.uniform(0.05, 0.2)
        add(_local_to_world(xy, yaw, (rng.uniform(-0.1, 0.1), 0.0, 2 * hz + hh)),
            (rng.uniform(0.08, 0.2), rng.uniform(0.08, 0.15), hh), yaw,
            uniform(rng.choice(['cardboard', 'metal', 'fabric_b'])))
    elif kind == 'sofa':
      half = np.array([rng.uniform(0.8, 1.1), 0.45, 0.0])
      placed = _place(rng, room, half, path_xy, rects, True, 0.5)
      if not placed:
        continue
      xy, yaw = placed
      fabric = rng.choice(['fabric_a', 'fabric_b'])
      add(_local_to_world(xy, yaw, (0, 0.05, 0.21)), (half[0], 0.4, 0.21), yaw, uniform(fabric))
      add(_local_to_world(xy, yaw, (0, -0.35, 0.45)), (half[0], 0.1, 0.45), yaw, uniform(fabric))
      for sx in (-1, 1):
        add(_local_to_world(xy, yaw, (sx * (half[0] - 0.1), 0.05, 0.32)), (0.1, 0.4, 0.32), yaw,
            uniform(fabric))
    elif kind == 'chair':
      half = np.array([0.24, 0.24, 0.0])
      placed = _place(rng, room, half, path_xy, rects, False, 0.5)
      if not placed:
        continue
      xy, yaw = placed
      mat = rng.choice(['wood_a', 'metal', 'fabric_b'])
      add(_local_to_world(xy, yaw, (0, 0, 0.46)), (0.22, 0.22, 0.025), yaw, uniform(mat))
      add(_local_to_world(xy, yaw, (0, -0.2, 0.7)), (0.22, 0.02, 0.22), yaw, uniform(mat))
      for sx in (-1, 1):
        for sy in (-1, 1):
          add(_local_to_world(xy, yaw, (sx * 0.19, sy * 0.19, 0.22)), (0.02, 0.02, 0.22), yaw,
              uniform('metal'))
    elif kind == 'crate':
      half = np.array([rng.uniform(0.18, 0.45), rng.uniform(0.18, 0.45), 0.0])
      hz = rng.uniform(0.15, 0.45)
      placed = _place(rng, room, half, path_xy, rects, rng.random() < 0.4, 0.45)
      if not placed:
        continue
      xy, yaw = placed
      mat = rng.choice(['cardboard', 'wood_b', 'metal', 'fabric_a'])
      add((xy[0], xy[1], hz), (half[0], half[1], hz), yaw, uniform(mat))
      if rng.random() < 0.4:
        h2 = rng.uniform(0.1, 0.25)
        add((xy[0], xy[1], 2 * hz + h2), (half[0] * 0.7, half[1] * 0.7, h2),
            yaw + rng.uniform(-0.4, 0.4), uniform(rng.choice(['cardboard', 'books', 'dark'])))
    elif kind == 'pillar':
      half = np.array([rng.uniform(0.15, 0.25)] * 2 + [0.0])
      placed = _place(rng, room, half, path_xy, rects, False, 0.6)
      if not placed:
        continue
      xy, yaw = placed
      add((xy[0], xy[1], lz / 2), (half[0], half[1], lz / 2), yaw,
          uniform(rng.choice(['wall_b', 'wall_a', 'metal'])))
  return boxes


def _wall_decor(rng, room) -> List[Box]:
  """Posters, a door, skirting boards, a rug and ceiling lamps."""
  lx, ly, lz = room
  out: List[Box] = []
  walls = [  # (yaw, length, fixed coordinate function): local +y faces into the room
      (0.0, lx, lambda u, d: (u, d)), (math.pi, lx, lambda u, d: (u, ly - d)),
      (math.pi / 2, ly, lambda u, d: (lx - d, u)), (-math.pi / 2, ly, lambda u, d: (d, u))]
  for i in range(int(rng.integers(4, 7))):
    yaw, length, at = walls[int(rng.integers(4))]
    w, h = rng.uniform(0.3, 0.65), rng.uniform(0.25, 0.5)
    u = rng.uniform(w + 0.1, length - w - 0.1)
    centre = (*at(u, 0.012), rng.uniform(max(h + 0.6, 1.2), lz - h - 0.25))
    poster = f'poster_{i % 4}'
    # The poster image goes on the local +y face (into the room), stretched once over it.
    mats = ('wood_a', 'wood_a', poster, poster, 'wood_a', 'wood_a')
    fit = (False, False, True, True, False, False)
    out.append(Box(np.array(centre), np.array([w, 0.01, h]), yaw, mats, fit))
  yaw, length, at = walls[int(rng.integers(4))]
  u = rng.uniform(0.6, length - 0.6)
  out.append(Box(np.array((*at(u, 0.02), 1.03)), np.array([0.46, 0.02, 1.03]), yaw,
                 ('wood_b',) * 6))
  for yaw, length, at in walls:
    out.append(Box(np.array((*at(length / 2, 0.008), 0.05)),
                   np.array([length / 2 - 0.001, 0.008, 0.05]), yaw, ('wood_a',) * 6))
  out.append(Box(np.array([rng.uniform(0.35, 0.65) * lx, rng.uniform(0.35, 0.65) * ly, 0.005]),
                 np.array([rng.uniform(0.6, 1.3), rng.uniform(0.5, 1.0), 0.005]),
                 float(rng.uniform(0, math.pi)), ('rug',) * 6))
  for k in range(2):
    out.append(Box(np.array([lx * (0.3 + 0.4 * k), ly * rng.uniform(0.3, 0.7), lz - 0.02]),
                   np.array([0.3, 0.3, 0.02]), 0.0, ('lamp',) * 6))
  return out


def build_face_tables(scene: Scene, rng) -> None:
  """Per-face texture id, texture-space origin and scale, and world normal (room first)."""
  names = {n: i for i, n in enumerate(scene.texture_names)}
  lx, ly, lz = scene.room
  room_mats = ('wall_a', 'wall_a', 'wall_b', 'wall_b', 'floor', 'ceiling')
  faces_tex, u0, v0, su, sv, normals = [], [], [], [], [], []
  # Room: inward normals.
  for f, m in enumerate(room_mats):
    axis, minus = f // 2, f % 2 == 0
    n = np.zeros(3)
    n[axis] = 1.0 if minus else -1.0
    faces_tex.append(names[m])
    u0.append(rng.uniform(0, 5))
    v0.append(rng.uniform(0, 5))
    su.append(1.0 / scene.texels[m])
    sv.append(1.0 / scene.texels[m])
    normals.append(n)
  corners = []
  for box in scene.boxes:
    c, s = math.cos(box.yaw), math.sin(box.yaw)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    for f in range(6):
      axis, minus = f // 2, f % 2 == 0
      n_local = np.zeros(3)
      n_local[axis] = -1.0 if minus else 1.0
      normals.append(rot @ n_local)
      m = box.materials[f]
      faces_tex.append(names[m])
      if box.fit_faces[f]:
        # Texture spans the face once: u, v are the face's other two local axes.
        uax, vax = [(1, 2), (0, 2), (0, 1)][axis]
        u0.append(-box.half[uax])
        v0.append(-box.half[vax])
        su.append(TEX_SIZE / (2 * box.half[uax]))
        # Posters: texture row 0 at the top, so v runs downward.
        sv.append(-TEX_SIZE / (2 * box.half[vax]))
        v0[-1] = box.half[vax]
      else:
        u0.append(rng.uniform(0, 5))
        v0.append(rng.uniform(0, 5))
        su.append(1.0 / scene.texels[m])
        sv.append(1.0 / scene.texels[m])
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    corners.append(box.centre[None, :] + (signs * box.half[None, :]) @ rot.T)
  scene.face_tex = np.array(faces_tex, np.int64)
  scene.face_u0 = np.array(u0, np.float32)
  scene.face_v0 = np.array(v0, np.float32)
  scene.face_su = np.array(su, np.float32)
  scene.face_sv = np.array(sv, np.float32)
  scene.face_normal = np.array(normals, np.float32)
  scene.box_corners = np.array(corners, np.float64).reshape(-1, 8, 3)
  scene.tables = {
      'tex': scene.face_tex.astype(np.int32), 'u0': scene.face_u0, 'v0': scene.face_v0,
      'su': scene.face_su, 'sv': scene.face_sv,
      'nx': scene.face_normal[:, 0].copy(), 'ny': scene.face_normal[:, 1].copy(),
      'nz': scene.face_normal[:, 2].copy(),
      'texel_per_m': np.sqrt(np.abs(scene.face_su * scene.face_sv)).astype(np.float32),
      'bases': scene.bases.astype(np.int32).ravel()}


# ----------------------------------------------------------------------------------------------
# The camera path.

# Camera axes (x right, y down, z forward) in world coordinates at yaw = pitch = roll = 0:
# looking north (+y), right = east (+x), down = -z.
_CAM_TO_WORLD_BASE = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


def _rot_z(a):
  c, s = np.cos(a), np.sin(a)
  z, o = np.zeros_like(a), np.ones_like(a)
  return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1),
                   np.stack([z, z, o], -1)], -2)


def _rot_x(a):
  c, s = np.cos(a), np.sin(a)
  z, o = np.zeros_like(a), np.ones_like(a)
  return np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1),
                   np.stack([z, s, c], -1)], -2)


def _smoothstep(x):
  x = np.clip(x, 0.0, 1.0)
  return x * x * (3.0 - 2.0 * x)


@dataclasses.dataclass
class Trajectory:
  """A hand-held camera walking a figure-eight through the room: a left loop, then a right one.

  Position: two tangent circles of radius `radius` around `centre` +- (0, radius), walked at
  constant speed (a turn of speed / radius rad/s), plus a walking bob and millimetres of
  jitter. Orientation: yaw = heading + a look offset into the loop (so the motion has a
  sideways component, which gives parallax, and the camera keeps objects inside the loop in
  view; it blends smoothly through zero where the loops meet) + sway; pitch slightly down;
  small roll; jitter.
  """
  centre: np.ndarray
  radius: float
  mirror: float  # +1, or -1 to mirror the figure in x (then the first loop turns right)
  s0: float  # arc length at t = 0
  speed: float
  height: float
  pitch: float
  look: float  # mean look offset into the loop, radians
  look_amp: float
  look_period: float
  look_phase: float
  jitter: np.ndarray  # [K, 4]: frequency Hz, phase, amplitude translation m, amplitude rad

  def _path(self, s):
    """(x, y, heading, side) at arc lengths s; side = +1 inside a left turn, -1 a right one."""
    r = self.radius
    loop = 2 * np.pi * r
    u = np.mod(s, 2 * loop)
    first = u < loop
    theta = np.where(first, u, u - loop) / r
    # First loop counter-clockwise around centre + (0, r), second clockwise around - (0, r);
    # both pass through `centre` heading +x.
    alpha = np.where(first, -np.pi / 2 + theta, np.pi / 2 - theta)
    cy = np.where(first, self.centre[1] + r, self.centre[1] - r)
    x = self.centre[0] + r * np.cos(alpha)
    y = cy + r * np.sin(alpha)
    heading = np.where(first, alpha + np.pi / 2, alpha - np.pi / 2)
    to_switch = np.minimum(np.where(first, u, u - loop), np.where(first, loop - u, 2 * loop - u))
    side = np.where(first, 1.0, -1.0) * _smoothstep(to_switch / 0.8)
    if self.mirror < 0:
      x = 2 * self.centre[0] - x
      heading = np.pi - heading
      side = -side
    return x, y, heading, side

  def pose(self, t) -> Tuple[np.ndarray, np.ndarray]:
    """Camera-to-world rotation [..., 3, 3] and position [..., 3] at times t (seconds)."""
    t = np.asarray(t, np.float64)
    x, y, heading, side = self._path(self.s0 + self.speed * t)
    jt = np.zeros(t.shape + (3,))
    jr = np.zeros(t.shape + (3,))
    for k, (freq, ph, amp_t, amp_r) in enumerate(self.jitter):
      jt[..., k % 3] += amp_t * np.sin(2 * np.pi * freq * t + ph)
      jr[..., (k + 1) % 3] += amp_r * np.sin(2 * np.pi * freq * 1.37 * t + 2 * ph)
    bob = 0.02 * np.sin(2 * np.pi * 1.8 * t)
    look = side * (self.look + self.look_amp * np.sin(2 * np.pi * t / self.look_period +
                                                      self.look_phase))
    sway = 0.03 * np.sin(2 * np.pi * 0.15 * t + 1.0)
    # heading is measured from east; the base camera looks north (yaw 0), so subtract pi/2.
    yaw = heading - np.pi / 2 + look + sway + jr[..., 0]
    pitch = self.pitch + 0.05 * np.sin(2 * np.pi * 0.09 * t) + jr[..., 1]
    roll = 0.02 * np.sin(2 * np.pi * 0.17 * t) + jr[..., 2]
    rot = _rot_z(yaw) @ _CAM_TO_WORLD_BASE @ _rot_x(pitch) @ _rot_z(roll)
    pos = np.stack([x, y, self.height + bob + np.zeros_like(x)], -1) + jt
    return rot, pos

  def path_xy(self, samples: int = 800) -> np.ndarray:
    s = np.linspace(0, 4 * np.pi * self.radius, samples)
    x, y, _, _ = self._path(s)
    return np.stack([x, y], -1)


def make_trajectory(rng, room, speed: float) -> Trajectory:
  lx, ly, _ = room
  radius = float(min((ly - 2.4) / 4, (lx - 2.2) / 2, 1.7))
  centre = np.array([lx / 2 + rng.uniform(-0.1, 0.1), ly / 2 + rng.uniform(-0.15, 0.15)])
  jitter = np.stack([rng.uniform(1.5, 5.0, 6), rng.uniform(0, 2 * np.pi, 6),
                     rng.uniform(0.0005, 0.002, 6), rng.uniform(0.0002, 0.0008, 6)], -1)
  return Trajectory(centre=centre, radius=radius, mirror=float(rng.choice([-1.0, 1.0])),
                    s0=float(rng.uniform(0, 4 * np.pi * radius)), speed=speed,
                    height=float(rng.uniform(1.3, 1.55)), pitch=float(rng.uniform(-0.26, -0.14)),
                    look=float(rng.uniform(0.65, 0.9)), look_amp=float(rng.uniform(0.1, 0.2)),
                    look_period=float(rng.uniform(14.0, 22.0)),
                    look_phase=float(rng.uniform(0, 2 * np.pi)), jitter=jitter)


def make_scene(seed: int, speed: float) -> Tuple[Scene, Trajectory]:
  """The room, furniture, textures, lights and camera path of one seed."""
  rng = np.random.default_rng(seed)
  room = np.array([rng.uniform(4.6, 7.0), rng.uniform(6.0, 10.5), rng.uniform(2.5, 3.1)])
  trajectory = make_trajectory(np.random.default_rng(rng.integers(1 << 62)), room, speed)
  layout_rng = np.random.default_rng(rng.integers(1 << 62))
  anchors = [(trajectory.centre[0], trajectory.centre[1] + trajectory.radius),
             (trajectory.centre[0], trajectory.centre[1] - trajectory.radius)]
  boxes = (_furniture(layout_rng, room, trajectory.path_xy(), anchors) +
           _wall_decor(layout_rng, room))
  names, textures, texels = _texture_set(np.random.default_rng(rng.integers(1 << 62)))
  packed, bases = _mip_pyramid(textures)
  lights = np.array([[room[0] * 0.3, room[1] * rng.uniform(0.25, 0.45), room[2] - 0.1],
                     [room[0] * 0.7, room[1] * rng.uniform(0.55, 0.75), room[2] - 0.1]])
  power = np.array([[1.0, 0.95, 0.85], [0.9, 0.95, 1.0]]) * rng.uniform(0.8, 1.1)
  scene = Scene(room=room, boxes=boxes, texture_names=names, texels=texels, packed=packed,
                bases=bases, lights=lights, light_power=power,
                ambient=float(rng.uniform(0.3, 0.42)))
  build_face_tables(scene, np.random.default_rng(rng.integers(1 << 62)))
  return scene, trajectory


# ----------------------------------------------------------------------------------------------
# Rendering.


@dataclasses.dataclass
class Camera:
  """Pinhole camera: image size and intrinsics in pixels."""
  width: int
  height: int
  fx: float
  fy: float
  cx: float
  cy: float

  def rays(self) -> np.ndarray:
    """Camera-frame ray directions with z = 1, float32 [3, H, W] (t along them is z-depth)."""
    y, x = np.mgrid[0:self.height, 0:self.width].astype(np.float32)
    return np.stack([(x - self.cx) / self.fx, (y - self.cy) / self.fy, np.ones_like(x)])


# The 12 edges of a box as corner index pairs (corners ordered by signs (sx, sy, sz) as in
# build_face_tables: index = 4 * (sx > 0) + 2 * (sy > 0) + (sz > 0)).
_BOX_EDGES = np.array([(a, b) for a in range(8) for b in range(a + 1, 8)
                       if bin(a ^ b).count('1') == 1])
_NEAR = 0.02


def _screen_bbox(corners_world, rot, pos, cam: Camera) -> Optional[Tuple[int, int, int, int]]:
  """Pixel rows/cols a box can cover: (r0, r1, c0, c1), or None if it is out of view.

  The box is clipped against the near plane z = _NEAR first (edges crossing it are cut), so a
  long box that reaches behind the camera (a skirting board, the rug) still gets a tight
  rectangle; the projection of a convex body is the hull of its clipped vertices' projections.
  """
  pc = (corners_world - pos[None, :]) @ rot  # world -> camera: R^T (p - c)
  z = pc[:, 2]
  if np.all(z <= _NEAR):
    return None
  points = [pc[z > _NEAR]]
  a, b = _BOX_EDGES[:, 0], _BOX_EDGES[:, 1]
  cross = (z[a] > _NEAR) != (z[b] > _NEAR)
  if np.any(cross):
    a, b = a[cross], b[cross]
    w = ((_NEAR - z[a]) / (z[b] - z[a]))[:, None]
    points.append(pc[a] + w * (pc[b] - pc[a]))
  pts = np.concatenate(points)
  u = cam.fx * pts[:, 0] / pts[:, 2] + cam.cx
  v = cam.fy * pts[:, 1] / pts[:, 2] + cam.cy
  c0, c1 = int(math.floor(u.min())) - 1, int(math.ceil(u.max())) + 2
  r0, r1 = int(math.floor(v.min())) - 1, int(math.ceil(v.max())) + 2
  c0, c1 = max(c0, 0), min(c1, cam.width)
  r0, r1 = max(r0, 0), min(r1, cam.height)
  if c0 >= c1 or r0 >= r1:
    return None
  return r0, r1, c0, c1


def cast(scene: Scene, cam: Camera, rays: np.ndarray, rot: np.ndarray, pos: np.ndarray):
  """Nearest hit per pixel.

  Args:
    scene: the scene (face tables built).
    cam: the camera.
    rays: float32 [3, H, W] camera rays with z = 1 (Camera.rays), so t is the z-depth.
    rot: camera-to-world rotation [3, 3].
    pos: camera position [3].

  Returns:
    (t z-depth, face id int32, face coordinate u, face coordinate v, world rays d [3, H, W]),
    each [H, W] float32 unless stated.
  """
  h, w = cam.height, cam.width
  d = (rot.astype(np.float32) @ rays.reshape(3, -1)).reshape(3, h, w)
  o = pos.astype(np.float32)
  with np.errstate(divide='ignore', invalid='ignore', over='ignore'):
    inv = np.float32(1.0) / d
    # Room: the exit point of the inside of the box; per axis the wall the ray runs towards.
    t_axes = [np.where(d[a] > 0, np.float32(scene.room[a]) - o[a], -o[a]) * inv[a]
              for a in range(3)]
    for a in range(3):
      t_axes[a][d[a] == 0] = np.inf
    tx, ty, tz = t_axes
    t_best = np.minimum(np.minimum(tx, ty), tz)
    on_x = tx == t_best
    on_z = ~on_x & (tz == t_best)
    axis = np.where(on_x, 0, np.where(on_z, 2, 1)).astype(np.int32)
    positive = np.where(on_x, d[0] > 0, np.where(on_z, d[2] > 0, d[1] > 0))
    face = 2 * axis + positive  # the ray running +x hits room face 1 (the x = Lx wall)
    px = o[0] + t_best * d[0]
    py = o[1] + t_best * d[1]
    pz = o[2] + t_best * d[2]
    u = np.where(on_x, py, px)
    v = np.where(on_z, py, pz)
    del tx, ty, tz, t_axes, px, py, pz, on_x, on_z, positive, axis
    for k, box in enumerate(scene.boxes):
      bbox = _screen_bbox(scene.box_corners[k], rot, pos, cam)
      if bbox is None:
        continue
      r0, r1, c0, c1 = bbox
      sl = (slice(r0, r1), slice(c0, c1))
      rel = o - box.centre.astype(np.float32)
      if box.yaw == 0.0:
        olx, oly, olz = rel
        dlx, dly, dlz = d[0][sl], d[1][sl], d[2][sl]
        ix, iy, iz = inv[0][sl], inv[1][sl], inv[2][sl]
      else:
        c, s = np.float32(math.cos(box.yaw)), np.float32(math.sin(box.yaw))
        olx, oly, olz = c * rel[0] + s * rel[1], -s * rel[0] + c * rel[1], rel[2]
        dx, dy = d[0][sl], d[1][sl]
        dlx, dly, dlz = c * dx + s * dy, c * dy - s * dx, d[2][sl]
        ix, iy, iz = np.float32(1.0) / dlx, np.float32(1.0) / dly, inv[2][sl]
      hx, hy, hz = box.half.astype(np.float32)
      # Slabs: entry and exit distance along each local axis.
      ax_, bx_ = (-hx - olx) * ix, (hx - olx) * ix
      tminx, tmax = np.minimum(ax_, bx_), np.maximum(ax_, bx_)
      ay_, by_ = (-hy - oly) * iy, (hy - oly) * iy
      tminy = np.minimum(ay_, by_)
      np.minimum(tmax, np.maximum(ay_, by_), out=tmax)
      az_, bz_ = (-hz - olz) * iz, (hz - olz) * iz
      tminz = np.minimum(az_, bz_)
      np.minimum(tmax, np.maximum(az_, bz_), out=tmax)
      tnear = np.maximum(np.maximum(tminx, tminy), tminz)
      hit = (tnear <= tmax) & (tnear > 1e-3) & (tnear < t_best[sl])
      rows, cols = np.nonzero(hit)
      if rows.size == 0:
        continue
      tn = tnear[rows, cols]
      mx, my, mz = tminx[rows, cols], tminy[rows, cols], tminz[rows, cols]
      is_x = mx >= np.maximum(my, mz)
      is_y = ~is_x & (my >= mz)
      is_z = ~is_x & ~is_y
      ddx, ddy, ddz = dlx[rows, cols], dly[rows, cols], dlz[rows, cols]
      # A ray running +axis enters through the minus face (index 2 * axis).
      d_axis = np.where(is_x, ddx, np.where(is_y, ddy, ddz))
      ax = np.where(is_x, 0, np.where(is_y, 1, 2))
      fid = 6 + 6 * k + 2 * ax + (d_axis < 0)
      plx = olx + tn * ddx
      ply = oly + tn * ddy
      plz = olz + tn * ddz
      gr, gc = rows + r0, cols + c0
      t_best[gr, gc] = tn
      face[gr, gc] = fid
      u[gr, gc] = np.where(is_x, ply, plx)
      v[gr, gc] = np.where(is_z, ply, plz)
  return t_best, face, u, v, d


def shade(scene: Scene, cam: Camera, t, face, u, v, d, pos, ray_norm):
  """Albedo through the mip pyramid, Lambertian shading, and surface facts per pixel.

  Args:
    scene, cam: as for cast.
    t, face, u, v, d: cast's outputs.
    pos: camera position [3].
    ray_norm: float32 [H, W], |ray| (rotation keeps it, so it is computed once per camera).

  Returns:
    (radiance float32 [H, W, 3] in about [0, 1.4], albedo luminance [H, W],
     |cos| of the incidence angle [H, W]).
  """
  tab = scene.tables
  take = np.take
  nx, ny, nz = take(tab['nx'], face), take(tab['ny'], face), take(tab['nz'], face)
  cos_inc = np.abs(nx * d[0] + ny * d[1] + nz * d[2]) / ray_norm
  su, sv = take(tab['su'], face), take(tab['sv'], face)
  fu = (u - take(tab['u0'], face)) * su
  fv = (v - take(tab['v0'], face)) * sv
  # Mip level from the pixel footprint in texels: z / fx metres per pixel, stretched by the
  # incidence angle (capped), times texels per metre.
  footprint = t * take(tab['texel_per_m'], face) / (np.float32(cam.fx) *
                                                     np.maximum(cos_inc, np.float32(0.25)))
  with np.errstate(divide='ignore'):
    level = np.log2(footprint)
  level = np.clip(level + np.float32(0.5), 0, MIP_LEVELS - 1 + 0.49).astype(np.int32)
  shift = np.int32(int(math.log2(TEX_SIZE))) - level
  mask = (np.int32(TEX_SIZE) >> level) - 1
  iu = np.floor(fu).astype(np.int32) >> level
  iv = np.floor(fv).astype(np.int32) >> level
  base = take(tab['bases'], level * np.int32(len(scene.texture_names)) + take(tab['tex'], face))
  packed = take(scene.packed, base + ((iv & mask) << shift) + (iu & mask))
  scale = np.float32(1.0 / 255.0)
  albedo = [(packed & 255).astype(np.float32) * scale,
            ((packed >> 8) & 255).astype(np.float32) * scale,
            ((packed >> 16) & 255).astype(np.float32) * scale]
  o = pos.astype(np.float32)
  px, py, pz = o[0] + t * d[0], o[1] + t * d[1], o[2] + t * d[2]
  light = [np.full(t.shape, scene.ambient, np.float32) for _ in range(3)]
  for lp, power in zip(scene.lights.astype(np.float32), scene.light_power.astype(np.float32)):
    lx, ly, lz = lp[0] - px, lp[1] - py, lp[2] - pz
    dist2 = lx * lx + ly * ly + lz * lz
    gain = np.maximum(nx * lx + ny * ly + nz * lz, 0) / (np.sqrt(dist2) *
                                                         (1.0 + dist2 * np.float32(1 / 9.0)))
    for c in range(3):
      light[c] += gain * power[c]
  luminance = 0.299 * albedo[0] + 0.587 * albedo[1] + 0.114 * albedo[2]
  radiance = np.stack([albedo[c] * light[c] for c in range(3)], axis=-1)
  return radiance, luminance, cos_inc


def sensor_depth(t: np.ndarray, luminance: np.ndarray, cos_inc: np.ndarray,
                 rng: np.random.Generator) -> np.ndarray:
  """A Kinect-like depth map from true z-depth: noise, range limits and holes (0 = none).

  Holes as in TUM's registered depth: beyond DEPTH_MAX or nearer than DEPTH_MIN, at grazing
  angles, on near-black surfaces, in shadow bands beside depth jumps (the projector sits
  beside the IR camera), and in the registration margins at the borders (TUM fr3 frames have
  ~14 px on the left, top and bottom and ~34 px on the right without depth).
  """
  z = t.astype(np.float32)
  h, w = z.shape
  noisy = z + rng.standard_normal(z.shape, dtype=np.float32) * (np.float32(0.0012) * z * z)
  hole = (z > DEPTH_MAX) | (z < DEPTH_MIN) | (cos_inc < GRAZING_COS) | (luminance < DARK_ALBEDO)
  jump = np.abs(z[:, 1:] - z[:, :-1]) > EDGE_JUMP * np.minimum(z[:, 1:], z[:, :-1])
  band = np.zeros_like(hole)
  for k in range(1, 1 + max(1, round(4 * w / 640))):
    band[:, k:] |= jump[:, :w - k]
  hole |= band
  sx, sy = w / 640.0, h / 480.0
  left, right = int(round(12 * sx)), int(round(30 * sx))
  top, bottom = int(round(12 * sy)), int(round(12 * sy))
  hole[:top] = True
  hole[h - bottom:] = True
  hole[:, :left] = True
  hole[:, w - right:] = True
  return np.where(hole, 0.0, noisy).astype(np.float32)
