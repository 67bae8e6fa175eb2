"""Formats and numpy helpers shared by gen_data, the reader, ELWF, streaming and evaluation.

No TensorFlow here: gen_data imports this module in forked workers.

Convention (INTERFACES.md): pixel (0, 0) is the centre of the top-left pixel; x right, y down,
z forward. Intrinsics are [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] in pixels.
"""

from __future__ import annotations

import dataclasses
import os
import sys
from typing import List, Optional, Sequence, Tuple

import numpy as np
from PIL import Image


class FormatError(ValueError):
  """A file does not have the format this project expects (the message names the file)."""


# ----------------------------------------------------------------------------------------------
# Images and intrinsics.


def resize_image(image: np.ndarray, width: int, height: int) -> np.ndarray:
  """The one image resize of the project: PIL bilinear on uint8, as the original gen_data.

  Args:
    image: uint8 [H, W, 3] (or [H, W]).
    width: output width.
    height: output height.

  Returns:
    uint8 [height, width, 3] (or [height, width]).
  """
  if image.dtype != np.uint8:
    raise FormatError(f'resize_image expects uint8, got {image.dtype}')
  if image.shape[1] == width and image.shape[0] == height:
    return image
  return np.asarray(Image.fromarray(image).resize((width, height), Image.BILINEAR))


def scale_intrinsics(intrinsics: np.ndarray, sx: float, sy: float) -> np.ndarray:
  """Scales intrinsics for an image resized by (sx, sy): fx, cx by sx; fy, cy by sy.

  The original's formulas, with no half-pixel term (INTERFACES.md).

  Args:
    intrinsics: float [..., 3, 3].
    sx: new width / old width.
    sy: new height / old height.

  Returns:
    float64 [..., 3, 3].
  """
  out = np.array(intrinsics, dtype=np.float64, copy=True)
  out[..., 0, 0] *= sx
  out[..., 0, 2] *= sx
  out[..., 1, 1] *= sy
  out[..., 1, 2] *= sy
  return out


def flip_intrinsics(intrinsics: np.ndarray, width: int) -> np.ndarray:
  """Intrinsics of a horizontally flipped W-wide frame: cx -> W - 1 - cx (INTERFACES.md).

  A pixel x maps to W - 1 - x; fx, fy and cy are unchanged.
  """
  out = np.array(intrinsics, dtype=np.float64, copy=True)
  out[..., 0, 2] = (width - 1) - out[..., 0, 2]
  return out


def flip_egomotion(egomotion: np.ndarray) -> np.ndarray:
  """True ego-motion of a flipped snippet: (tx, ty, tz, rx, ry, rz) -> (-tx, ty, tz, rx, -ry, -rz).

  Mirroring x negates x-translation and the rotations about the y and z axes (INTERFACES.md).
  The same map undoes it, so it also mirrors a flipped-trained model's motion back.
  """
  return np.asarray(egomotion) * np.array([-1, 1, 1, 1, -1, -1], dtype=np.float64)


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
  return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)


def check_intrinsics(intrinsics: np.ndarray, source: str, width: Optional[int] = None,
                     height: Optional[int] = None, fix: str = '') -> np.ndarray:
  """The one check of a camera matrix read from a file or a flag, before it enters geometry.

  Every value finite, fx and fy positive and, given the image size, the principal point inside
  the image: -0.5 <= cx <= W - 0.5 and -0.5 <= cy <= H - 0.5 (pixel (0, 0) is the centre of
  the top-left pixel, so the image spans -0.5 .. W - 0.5). A NaN or a negative focal length
  would otherwise mask every pixel of the loss, or turn the networks' weights into NaN, without
  an error.

  Args:
    intrinsics: float [3, 3].
    source: what it was read from (a file path or a flag), named first in the message.
    width: image width W in pixels of the frames it describes, or None (no principal-point
      check).
    height: image height H, or None.
    fix: what to do about it, appended to the message.

  Returns:
    float64 [3, 3], the checked matrix.

  Raises:
    FormatError: '<source>: <problem>; <fix>'.
  """
  k = np.asarray(intrinsics, dtype=np.float64)
  fx, fy, cx, cy = (k[0, 0], k[1, 1], k[0, 2], k[1, 2]) if k.shape == (3, 3) else (0,) * 4
  problem = None
  if k.shape != (3, 3):
    problem = f'expected a 3x3 camera matrix, got shape {k.shape}'
  elif not np.all(np.isfinite(k)):
    problem = f'the camera matrix has non-finite values (fx {fx}, fy {fy}, cx {cx}, cy {cy})'
  elif fx <= 0 or fy <= 0:
    problem = f'focal lengths must be positive, got fx {fx}, fy {fy}'
  elif width is not None and height is not None and not (
      -0.5 <= cx <= width - 0.5 and -0.5 <= cy <= height - 0.5):
    problem = (f'principal point (cx {cx}, cy {cy}) lies outside the {width}x{height} image '
               f'(-0.5 .. {width - 0.5}, -0.5 .. {height - 0.5})')
  if problem:
    raise FormatError(f'{source}: {problem}' + (f'; {fix}' if fix else ''))
  return k


# ----------------------------------------------------------------------------------------------
# Reading source images.

_PNG_MAGIC = b'\x89PNG\r\n\x1a\n'
_JPEG_MAGIC = b'\xff\xd8'


_PNG_TRAILER = b'\x00\x00\x00\x00IEND\xaeB`\x82'


def check_image_file(path: str) -> Optional[str]:
  """Cheap integrity check of a PNG or JPEG without decoding it; None if it looks intact.

  Reads the signature and the last bytes only: a PNG must end with its IEND chunk, a JPEG
  have an end-of-image marker near its end. That catches missing, empty, truncated and
  non-image files in O(1); damage inside an otherwise complete file shows up when it is
  decoded (gen_data then drops the frame's snippets).

  Returns:
    None, or a short reason ('missing', 'empty', 'truncated PNG (no IEND chunk)', ...).
  """
  try:
    size = os.path.getsize(path)
  except OSError:
    return 'missing'
  if size == 0:
    return 'empty'
  try:
    with open(path, 'rb') as f:
      head = f.read(8)
      f.seek(max(0, size - 1024))
      tail = f.read()
  except OSError as e:
    return f'unreadable ({e})'
  if head.startswith(_PNG_MAGIC):
    return None if tail.endswith(_PNG_TRAILER) else 'truncated PNG (no IEND chunk at the end)'
  if head.startswith(_JPEG_MAGIC):
    return None if b'\xff\xd9' in tail else 'truncated JPEG (no end-of-image marker)'
  return 'not a PNG or JPEG file'


# PIL modes holding more than 8 bits per sample; read_image keeps their top 8 bits (v >> 8).
_WIDE_GREY_MODES = ('I;16', 'I;16L', 'I;16B', 'I;16N', 'I')


def read_image(path: str) -> np.ndarray:
  """The project's one colour-image reader: any file PIL decodes as uint8 RGB [H, W, 3].

  Every program that reads colour images from files uses it (gen_data, ELWF, evaluation,
  validation, egomotion prediction, TFLite calibration, the scripts), so a frame is the same
  array wherever it is read. Conversion, per PIL mode:
    - 8-bit grey ('L', '1'): the value in all three channels.
    - 16-bit grey ('I;16*', 'I'): the top 8 bits, v >> 8 (65535 -> 255, 32768 -> 128,
      32767 -> 127), in all three channels. 16-bit RGB(A) PNGs PIL itself reduces the same way.
      (PIL's own convert('RGB') clips them to 255: a white image.)
    - RGBA, LA, PA: alpha dropped, not composited; palette ('P'): the palette's colours;
      CMYK, YCbCr and the like: PIL's conversion to RGB.
  The stored pixel grid is returned: an EXIF orientation tag is not applied (the header size,
  the camera intrinsics and TensorFlow's decode_jpeg all refer to the stored grid).

  The whole image is decoded here, and damage anywhere in it is an error: PIL stops where
  libjpeg or zlib report corrupt data, as TensorFlow's decoder does (OpenCV, used before,
  returned such JPEGs as partly garbled images without a word).

  Raises:
    FormatError: '<path>: ...' when the file is missing, unreadable, not an image, damaged, or
      of a mode with no RGB meaning here (float 'F').
  """
  try:
    with Image.open(path) as im:
      im.load()
      mode = im.mode
      if mode in _WIDE_GREY_MODES:
        data = np.asarray(im)
      elif mode != 'F':
        data = np.asarray(im if mode == 'RGB' else im.convert('RGB'))
  except FileNotFoundError:
    raise FormatError(f'{path}: no such image file') from None
  except (OSError, ValueError, SyntaxError, Image.DecompressionBombError) as e:
    raise FormatError(f'{path}: cannot decode this image ({e}); the file is damaged or not '
                      'an image') from None
  if mode == 'F':
    raise FormatError(f'{path}: floating-point image (PIL mode F) is not a colour image; save '
                      'it as an 8- or 16-bit PNG or as a JPEG')
  if mode in _WIDE_GREY_MODES:
    grey = (np.clip(data.astype(np.int64), 0, 65535) >> 8).astype(np.uint8)
    return np.repeat(grey[..., None], 3, axis=2)
  return np.ascontiguousarray(data)


def image_size(path: str) -> Tuple[int, int]:
  """(width, height) of an image file from its header only.

  Raises:
    FormatError: the file is missing or not an image.
  """
  try:
    with Image.open(path) as im:
      return im.size
  except (OSError, ValueError) as e:
    raise FormatError(f'{path}: cannot read image header ({e})') from e


# ----------------------------------------------------------------------------------------------
# The snippet format (spec section 1): `<data_dir>/<folder>/<frame_id>.jpg` is a horizontal
# strip of seq_length frames in time order; `<frame_id>_cam.txt` holds the row-major K of one
# frame at the strip's frame size; train.txt / val.txt list `<folder> <frame_id>`. With gen_data's
# --rectify, `<frame_id>_rot.txt` holds, per frame of the strip, the rotation R_mi removed from it
# (gen_data/rectify.py: X_m = R_mi X_i + t, the middle frame m's own is the identity); with
# --rectify=estimated, `<frame_id>_trans.txt` holds per frame the unit direction of t_mi that the
# essential matrix gave and its length in units of frame m's mean inverse depth, from the
# triangulated inliers (0,0,0,0 where none did: the middle frame, a pure-rotation or fall-back
# pair; files from before the lengths have the three direction columns only).

TRAIN_LIST_NAME = 'train.txt'
VAL_LIST_NAME = 'val.txt'
STRIP_SUFFIX = '.jpg'
CAM_SUFFIX = '_cam.txt'
ROT_SUFFIX = '_rot.txt'
TRANS_SUFFIX = '_trans.txt'
JPEG_QUALITY = 75  # PIL's default: what the original's scipy.misc.imsave wrote.


def make_strip(frames: Sequence[np.ndarray]) -> np.ndarray:
  """Concatenates S equally sized frames horizontally, in time order.

  Args:
    frames: S arrays uint8 [H, W, 3].

  Returns:
    uint8 [H, S*W, 3]; frame i occupies columns i*W .. (i+1)*W - 1.
  """
  if not frames:
    raise FormatError('make_strip needs at least one frame')
  shape = frames[0].shape
  for i, fr in enumerate(frames):
    if fr.shape != shape or fr.ndim != 3:
      raise FormatError(f'make_strip: frame {i} has shape {fr.shape}, frame 0 has {shape}')
  return np.concatenate(list(frames), axis=1)


def split_strip(strip: np.ndarray, seq_length: int) -> List[np.ndarray]:
  """Inverse of make_strip: S frames [H, W, 3] from a strip [H, S*W, 3]."""
  if strip.ndim != 3 or strip.shape[1] % seq_length:
    raise FormatError(f'strip of shape {strip.shape} is not {seq_length} frames wide')
  width = strip.shape[1] // seq_length
  return [strip[:, i * width:(i + 1) * width] for i in range(seq_length)]


def strip_to_stack(strip: np.ndarray, seq_length: int) -> np.ndarray:
  """A strip [H, S*W, 3] as a channel stack [H, W, 3S] (frame i at channels 3i..3i+2).

  The numpy twin of the reader's TensorFlow unpacking (spec section 2, step 4).
  """
  return np.concatenate(split_strip(strip, seq_length), axis=2)


def format_cam_line(intrinsics: np.ndarray) -> str:
  """vid2depth's camera line: `fx,0.,cx,0.,fy,cy,0.,0.,1.` with %f, no newline."""
  k = np.asarray(intrinsics, dtype=np.float64)
  return '%f,0.,%f,0.,%f,%f,0.,0.,1.' % (k[0, 0], k[0, 2], k[1, 1], k[1, 2])


def parse_cam_line(text: str, path: str = '<cam>') -> np.ndarray:
  """Parses nine comma-separated numbers into float64 [3, 3] (row-major).

  Raises:
    FormatError: not nine numbers (the message names `path`).
  """
  try:
    values = [float(v) for v in text.strip().split(',')]
  except ValueError:
    values = []
  if len(values) != 9:
    raise FormatError(f'{path}: expected nine comma-separated numbers (row-major K), got '
                      f'{text.strip()[:80]!r}; regenerate the data with gen_data')
  return np.array(values, dtype=np.float64).reshape(3, 3)


def read_cam_file(path: str, width: Optional[int] = None,
                  height: Optional[int] = None) -> np.ndarray:
  """Reads `<frame_id>_cam.txt` as float64 [3, 3]; FormatError naming the file if bad.

  The matrix is checked (check_intrinsics): finite, positive focal lengths and, given the frame
  size width x height, the principal point inside the frame.
  """
  try:
    with open(path) as f:
      text = f.read()
  except OSError as e:
    raise FormatError(f'{path}: cannot read camera file ({e}); regenerate with gen_data') from e
  return check_intrinsics(parse_cam_line(text, path), path, width, height,
                          fix='regenerate the data with gen_data and valid --intrinsics')


def snippet_paths(data_dir: str, folder: str, frame_id: str) -> Tuple[str, str]:
  """(strip .jpg path, _cam.txt path) of one snippet."""
  base = os.path.join(data_dir, folder, frame_id)
  return base + STRIP_SUFFIX, base + CAM_SUFFIX


def write_snippet(data_dir: str, folder: str, frame_id: str, strip: np.ndarray,
                  intrinsics: np.ndarray, quality: int = JPEG_QUALITY) -> Tuple[str, str]:
  """Writes one snippet: the strip as JPEG (PIL, at `quality`: by default PIL's own, as
  scipy.misc.imsave) and its K.

  Args:
    data_dir: output root.
    folder: sub-folder (the sequence name).
    frame_id: file name stem (the target frame's id).
    strip: uint8 [H, S*W, 3].
    intrinsics: [3, 3] at the frame size H x W.

  Returns:
    (jpg path, cam path).
  """
  jpg, cam = snippet_paths(data_dir, folder, frame_id)
  os.makedirs(os.path.dirname(jpg), exist_ok=True)
  Image.fromarray(strip).save(jpg, format='JPEG', quality=quality)
  with open(cam, 'w') as f:
    f.write(format_cam_line(intrinsics))
  return jpg, cam


def write_rotations(data_dir: str, folder: str, frame_id: str, rotations: np.ndarray) -> str:
  """Writes `<frame_id>_rot.txt`: one line per strip frame, its 3x3 rotation row-major.

  Args:
    data_dir: output root.
    folder: sub-folder (the sequence name).
    frame_id: the snippet's file name stem.
    rotations: float [S, 3, 3], R_mi of frame i = 0..S-1 in strip order (X_m = R_mi X_i + t,
      m the middle frame; its own is the identity).

  Returns:
    The path written. Lines are nine comma-separated numbers (%.9f), as the `_cam.txt` line.
  """
  r = np.asarray(rotations, dtype=np.float64)
  if r.ndim != 3 or r.shape[1:] != (3, 3):
    raise FormatError(f'write_rotations: expected [S, 3, 3] rotations, got {r.shape}')
  path = os.path.join(data_dir, folder, frame_id + ROT_SUFFIX)
  with open(path, 'w') as f:
    f.write(''.join(','.join('%.9f' % v for v in m.ravel()) + '\n' for m in r))
  return path


def read_rotations(path: str) -> np.ndarray:
  """Reads `<frame_id>_rot.txt` as float64 [S, 3, 3] (write_rotations).

  Raises:
    FormatError: missing file, or a line that is not nine comma-separated numbers.
  """
  try:
    with open(path) as f:
      lines = [ln for ln in f.read().splitlines() if ln.strip()]
  except OSError as e:
    raise FormatError(f'{path}: cannot read rotation file ({e}); regenerate with gen_data '
                      '--rectify') from e
  if not lines:
    raise FormatError(f'{path}: no rotations; regenerate with gen_data --rectify')
  return np.stack([parse_cam_line(line, path) for line in lines])


def translations_path(data_dir: str, folder: str, frame_id: str) -> str:
  """`<data_dir>/<folder>/<frame_id>_trans.txt` of one snippet."""
  return os.path.join(data_dir, folder, frame_id + TRANS_SUFFIX)


def write_translations(data_dir: str, folder: str, frame_id: str, translations: np.ndarray,
                       lengths: Optional[np.ndarray] = None) -> str:
  """Writes `<frame_id>_trans.txt`: one line per strip frame, the unit direction of t_mi
  (and its length).

  Args:
    data_dir: output root.
    folder: sub-folder (the sequence name).
    frame_id: the snippet's file name stem.
    translations: float [S, 3] unit directions in strip order (X_m = R_mi X_i + t_mi); zeros
      where unknown.
    lengths: optional float [S], |t_mi| in units of frame m's mean inverse depth
      (rectify.RotationEstimate.length); zero where unknown.

  Returns:
    The path written. Lines are three comma-separated numbers (%.9f), four with lengths.
  """
  t = np.asarray(translations, dtype=np.float64)
  if t.ndim != 2 or t.shape[1] != 3:
    raise FormatError(f'write_translations: expected [S, 3] translations, got {t.shape}')
  if lengths is not None:
    lengths = np.asarray(lengths, dtype=np.float64)
    if lengths.shape != (t.shape[0],):
      raise FormatError(f'write_translations: expected {t.shape[0]} lengths, got shape '
                        f'{lengths.shape}')
    t = np.concatenate([t, lengths[:, np.newaxis]], axis=1)
  path = translations_path(data_dir, folder, frame_id)
  with open(path, 'w') as f:
    f.write(''.join(','.join('%.9f' % v for v in row) + '\n' for row in t))
  return path


_TRANSLATIONS_FIX = 'regenerate the data with gen_data --rectify=estimated'


def _read_translation_rows(path: str, seq_length: int) -> np.ndarray:
  """`_trans.txt` as float64 [seq_length, 3 or 4], checked (read_translations)."""
  fix = _TRANSLATIONS_FIX
  try:
    with open(path) as f:
      lines = [ln for ln in f.read().splitlines() if ln.strip()]
  except OSError as e:
    raise FormatError(f'{path}: cannot read the translation directions ({e}); {fix}') from e
  try:
    t = np.array([[float(v) for v in ln.split(',')] for ln in lines], dtype=np.float64)
  except ValueError:
    raise FormatError(f'{path}: not lines of three comma-separated numbers; {fix}') from None
  if (t.ndim != 2 or t.shape[0] != seq_length or t.shape[1] not in (3, 4)
      or not np.all(np.isfinite(t))):
    raise FormatError(f'{path}: expected {seq_length} lines of three (or four) finite numbers '
                      f'(one per strip frame), got shape {t.shape}; {fix}')
  norms = np.linalg.norm(t[:, :3], axis=1)
  if not np.all((norms < 1e-6) | (np.abs(norms - 1.0) < 1e-4)):
    raise FormatError(f'{path}: a row is neither a unit vector nor zero (norms '
                      f'{np.round(norms, 4).tolist()}); {fix}')
  if t.shape[1] == 4 and np.any(t[:, 3] < 0):
    raise FormatError(f'{path}: a negative translation length ({t[:, 3].tolist()}); {fix}')
  return t


def read_translations(path: str, seq_length: int) -> np.ndarray:
  """Reads the directions of `<frame_id>_trans.txt` as float64 [seq_length, 3].

  Raises:
    FormatError: missing file, or not seq_length lines of three (or four, with lengths) finite
      numbers, each direction a unit vector or zero, lengths >= 0.
  """
  return _read_translation_rows(path, seq_length)[:, :3]


def read_translation_lengths(path: str, seq_length: int, directions: bool = False) -> np.ndarray:
  """Reads the lengths of `<frame_id>_trans.txt` as float64 [seq_length] (0 where unknown);
  with directions, the whole rows [seq_length, 4] (direction, length) from the one read.

  Raises:
    FormatError: as read_translations, or a file of directions only (written before gen_data
      estimated lengths).
  """
  t = _read_translation_rows(path, seq_length)
  if t.shape[1] != 4:
    raise FormatError(f'{path}: directions only, no translation lengths (written by an older '
                      f'gen_data); {_TRANSLATIONS_FIX}')
  return t if directions else t[:, 3]


# Lists name files, so they are encoded as the file names themselves are (os.fsencode: UTF-8
# on any current Linux, whose C locale Python reads as UTF-8 too; bytes that do not decode kept
# as they are): every name round-trips, also under a locale whose encoding cannot spell it.
LIST_ENCODING = dict(encoding=sys.getfilesystemencoding(), errors=sys.getfilesystemencodeerrors())


def check_folder_name(name: str, source: str) -> None:
  """Refuses a snippet folder name that train.txt cannot hold (FormatError naming it).

  train.txt's frame id is a line's last field and the folder everything before it, so a folder
  may hold spaces and any other character but a line break, and may not start or end with white
  space (a reader strips it).
  """
  if not name or name != name.strip() or '\n' in name or '\r' in name:
    raise FormatError(f'{source}: the folder name {name!r} starts or ends with white space or '
                      'holds a line break, which train.txt cannot list; rename the folder')


def write_split_list(path: str, entries: Sequence[Tuple[str, str]]) -> None:
  """Writes train.txt / val.txt atomically: one `<folder> <frame_id>` line per snippet.

  The folder may hold spaces (check_folder_name); the frame id may not.
  """
  tmp = path + '.tmp'
  with open(tmp, 'w', **LIST_ENCODING) as f:
    for folder, frame_id in entries:
      if frame_id != frame_id.strip() or len(frame_id.split()) != 1:
        raise FormatError(f'{path}: frame id {frame_id!r} holds white space; it cannot be '
                          'listed')
      check_folder_name(folder, path)
      f.write(f'{folder} {frame_id}\n')
  os.replace(tmp, path)


def read_split_list(path: str) -> List[Tuple[str, str]]:
  """Reads train.txt / val.txt into [(folder, frame_id)].

  The frame id is a line's last field and the folder everything before it, so a folder name
  may hold spaces (a sequence folder such as 'sp ace'); a line of more than two fields is
  accepted only where that folder exists beside the list, so a stray field is still an error.

  Raises:
    FormatError: missing file or a line that is not `<folder> <frame_id>`.
  """
  if not os.path.exists(path):
    raise FormatError(f'{path}: no such snippet list; run gen_data to create it')
  entries = []
  root = os.path.dirname(os.path.abspath(path))
  with open(path, **LIST_ENCODING) as f:
    for number, line in enumerate(f, start=1):
      fields = line.split()
      if not fields:
        continue
      if len(fields) > 2:
        folder, frame_id = line.strip().rsplit(None, 1)
        if os.path.isdir(os.path.join(root, folder)):
          fields = [folder, frame_id]
      if len(fields) != 2:
        raise FormatError(f'{path}:{number}: expected "<folder> <frame_id>" (a snippet folder '
                          f'under {root} and a frame id), got {line.strip()!r}')
      entries.append((fields[0], fields[1]))
  return entries


# ----------------------------------------------------------------------------------------------
# Depth PNGs.


def read_depth_png(path: str, depth_scale: float) -> np.ndarray:
  """Reads a 16-bit depth PNG as metres (value / depth_scale; 0 = no reading stays 0).

  Raises:
    FormatError: the file is missing, unreadable or not 16-bit.
  """
  try:
    with Image.open(path) as im:
      mode = im.mode
      data = np.asarray(im)
  except (OSError, ValueError) as e:
    raise FormatError(f'{path}: cannot read depth PNG ({e})') from e
  if data.dtype not in (np.uint16, np.int32) or mode not in ('I;16', 'I;16B', 'I;16L', 'I'):
    raise FormatError(f'{path}: depth PNG must be 16-bit (mode {mode}, dtype {data.dtype}); '
                      'export depth as uint16 PNG (metres x depth_scale)')
  return data.astype(np.float32) / np.float32(depth_scale)


def check_depth_png(path: str) -> Optional[str]:
  """Header-only check of a depth PNG; None if it is a readable 16-bit image, else the reason."""
  try:
    with Image.open(path) as im:
      mode = im.mode
      fmt = im.format
  except FileNotFoundError:
    return 'missing'
  except (OSError, ValueError) as e:
    return f'unreadable ({e})'
  if fmt != 'PNG' or mode not in ('I;16', 'I;16B', 'I;16L', 'I'):
    return f'not a 16-bit PNG (format {fmt}, mode {mode})'
  return None


# ----------------------------------------------------------------------------------------------
# The test list (INTERFACES.md): `<data_dir>/test.txt`.

TEST_LIST_NAME = 'test.txt'
_DATASET_DIR_PREFIX = '# dataset_dir='


@dataclasses.dataclass(frozen=True)
class TestFrame:
  """One line of test.txt.

  Attributes:
    timestamp: the rgb timestamp as written in rgb.txt (a string, so file names round-trip).
    rgb_path: path relative to the dataset dir.
    depth_path: path relative to the dataset dir, or None ('-').
    pose: (tx, ty, tz, qx, qy, qz, qw) camera to world, or None ('-').
  """
  timestamp: str
  rgb_path: str
  depth_path: Optional[str]
  pose: Optional[Tuple[float, ...]]


@dataclasses.dataclass(frozen=True)
class TestBlock:
  """One sequence's block of test.txt: its `# dataset_dir=` line and the frames under it.

  Attributes:
    dataset_dir: absolute path of the source sequence (the block's header).
    frames: its test frames, paths relative to dataset_dir.
  """
  dataset_dir: str
  frames: Tuple[TestFrame, ...]


def write_test_blocks(path: str, blocks: Sequence[TestBlock]) -> None:
  """Writes test.txt atomically: per block a `# dataset_dir=` header, then one line per frame.

  One block is today's single-sequence file; gen_data writes one block per sequence of a
  comma-separated --dataset_dir (INTERFACES.md).
  """
  if not blocks:
    raise FormatError(f'{path}: a test list needs at least one block')
  lines = []
  for block in blocks:
    lines.append(_DATASET_DIR_PREFIX + os.path.abspath(block.dataset_dir))
    for fr in block.frames:
      pose = '-' if fr.pose is None else ' '.join(repr(float(v)) for v in fr.pose)
      lines.append(f'{fr.timestamp} {fr.rgb_path} {fr.depth_path or "-"} {pose}')
  tmp = path + '.tmp'
  with open(tmp, 'w', **LIST_ENCODING) as f:
    f.write('\n'.join(lines) + '\n')
  os.replace(tmp, path)


def write_test_list(path: str, dataset_dir: str, frames: Sequence[TestFrame]) -> None:
  """Writes a one-block test.txt: a `# dataset_dir=` header, then one line per frame."""
  write_test_blocks(path, [TestBlock(dataset_dir, tuple(frames))])


def read_test_blocks(path: str) -> List[TestBlock]:
  """Reads test.txt as its blocks (one per source sequence), in file order.

  Each `# dataset_dir=<path>` line opens a block; other '#' lines and blank lines are skipped.

  Raises:
    FormatError: missing file, no header on the first line, or a line that is not
      `<ts> <rgb> <depth|-> <7 numbers|->`.
  """
  if not os.path.exists(path):
    raise FormatError(f'{path}: no test list here; run gen_data (it writes test.txt)')
  with open(path, **LIST_ENCODING) as f:
    lines = [ln.rstrip('\n') for ln in f]
  if not lines or not lines[0].startswith(_DATASET_DIR_PREFIX):
    raise FormatError(f'{path}: first line must be "{_DATASET_DIR_PREFIX}<path>"')
  blocks: List[Tuple[str, List[TestFrame]]] = []
  for number, line in enumerate(lines, start=1):
    if line.startswith(_DATASET_DIR_PREFIX):
      blocks.append((line[len(_DATASET_DIR_PREFIX):].strip(), []))
      continue
    if not line.strip() or line.startswith('#'):
      continue
    fields = line.split()
    if len(fields) == 4 and fields[3] == '-':
      pose = None
    elif len(fields) == 10:
      try:
        pose = tuple(float(v) for v in fields[3:])
      except ValueError as e:
        raise FormatError(f'{path}:{number}: bad pose ({e})') from e
    else:
      raise FormatError(f'{path}:{number}: expected "<timestamp> <rgb> <depth|-> '
                        f'<tx ty tz qx qy qz qw|->", got {line!r}')
    blocks[-1][1].append(TestFrame(timestamp=fields[0], rgb_path=fields[1],
                                   depth_path=None if fields[2] == '-' else fields[2],
                                   pose=pose))
  return [TestBlock(d, tuple(frames)) for d, frames in blocks]


def read_test_list(path: str) -> Tuple[str, List[TestFrame]]:
  """Reads test.txt; returns (absolute dataset dir, frames).

  For a one-block list (one sequence) the paths stay relative to that dataset dir, as written.
  For several blocks the dataset dir is the first block's and every frame's paths are made
  absolute (each against its own block's dir), so a caller that joins them to the returned
  dir (os.path.join keeps an absolute second part) still finds every file; read_test_blocks
  gives the blocks themselves.

  Raises:
    FormatError: as read_test_blocks.
  """
  blocks = read_test_blocks(path)
  if len(blocks) == 1:
    return blocks[0].dataset_dir, list(blocks[0].frames)

  def absolute(root: str, rel: Optional[str]) -> Optional[str]:
    return None if rel is None else os.path.join(root, rel)

  frames = [dataclasses.replace(fr, rgb_path=absolute(b.dataset_dir, fr.rgb_path),
                                depth_path=absolute(b.dataset_dir, fr.depth_path))
            for b in blocks for fr in b.frames]
  return blocks[0].dataset_dir, frames
