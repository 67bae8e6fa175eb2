"""synthetic: renders an indoor RGB-D sequence in exactly the TUM RGB-D layout.

Runs as `python gen_data/synthetic.py --output_dir=D --num_frames=N --seed=S`,
`python -m gen_data.synthetic ...` or `vid2depth-synthetic ...`; or from Python with
`generate_sequence(output_dir, num_frames, seed)`.

Output (TUM conventions, spec section 8):
  rgb/<t>.png        colour, 8-bit RGB (640x480 by default)
  depth/<t>.png      uint16, metres x 5000, 0 = no reading; registered 1:1 to the colour frame
  rgb.txt, depth.txt `timestamp filename` under TUM's three header lines; each depth frame is
                     stamped 0.5-6 ms after its colour frame, as in a real log (the depth image
                     itself is rendered from the colour frame's pose, so it is exactly registered)
  groundtruth.txt    `timestamp tx ty tz qx qy qz qw`, camera to world, 100 Hz; colour frames
                     are timed on this grid (intervals of 30 or 40 ms, 30 fps on average), so
                     each frame's nearest ground-truth pose is exactly its own
  synthetic.json     seed, size, intrinsics and scene facts (not part of TUM; ignored by tools)
Intrinsics are freiburg3's (fx 535.4, fy 539.2, cx 320.1, cy 247.6) scaled to --width/--height.

The scene (gen_data/scene.py): a room with furniture, posters and photo-like procedural
textures at every scale; Kinect-like depth holes (beyond 8 m, nearer than 0.45 m, grazing
angles, near-black surfaces, shadow bands at depth edges, registration margins at the
borders as in TUM fr3); small exposure drift and sensor
noise; a hand-held camera walking a figure-eight (turning left, then right) at 0.4 m/s while
looking into each loop, so snippets at one in five frames move ~7 cm with sideways parallax.

HELD_OUT_SEED is never used for development: render it only to check that training on other
seeds generalises to an unseen layout.
"""

import os
import sys

if __package__ in (None, ''):
  # Run as a script: put the repository root, not gen_data/, first on sys.path (the folder's
  # gen_data.py would otherwise shadow the gen_data package).
  _HERE = os.path.dirname(os.path.abspath(__file__))
  if sys.path and os.path.abspath(sys.path[0] or '.') == _HERE:
    sys.path[0] = os.path.dirname(_HERE)
  elif os.path.dirname(_HERE) not in sys.path:
    sys.path.insert(0, os.path.dirname(_HERE))

import concurrent.futures  # pylint: disable=g-import-not-at-top
import dataclasses
import json
import multiprocessing
import time
from typing import List, Tuple

import cv2
import numpy as np
from absl import app
from absl import flags

from gen_data import scene as scene_lib
from gen_data import tum
from vid2depth_indoor import config as config_lib
from vid2depth_indoor import output_dirs

HELD_OUT_SEED = config_lib.SYNTHETIC_HELD_OUT_SEED
"""The one seed kept out of development (see vid2depth_indoor.config.SYNTHETIC_HELD_OUT_SEED)."""

START_TIME = 1500000000.0  # seconds since the epoch of frame 0, like a real TUM log
DEPTH_SCALE = 5000.0
PNG_COMPRESSION = 1  # fast; TUM's own PNGs are also lightly compressed


@dataclasses.dataclass
class SyntheticSequence:
  """What generate_sequence wrote.

  Attributes:
    output_dir: the sequence folder.
    rgb_stamps: colour timestamps as written (file names rgb/<stamp>.png).
    depth_stamps: depth timestamps as written.
    intrinsics: float64 [3, 3] at the written size.
    seconds: wall time of the render.
  """
  output_dir: str
  rgb_stamps: List[str]
  depth_stamps: List[str]
  intrinsics: np.ndarray
  seconds: float

  @property
  def frames_per_second(self) -> float:
    return len(self.rgb_stamps) / max(self.seconds, 1e-9)


def rotation_to_quaternion(rot: np.ndarray) -> np.ndarray:
  """Rotation matrices [..., 3, 3] -> unit quaternions [..., 4] as (qx, qy, qz, qw), qw >= 0."""
  rot = np.asarray(rot, np.float64)
  m = rot.reshape(-1, 3, 3)
  q = np.zeros((m.shape[0], 4))
  tr = np.trace(m, axis1=1, axis2=2)
  for i, r in enumerate(m):
    # Shepperd's method: divide by the largest of the four candidates (numerically stable).
    cands = [tr[i], r[0, 0], r[1, 1], r[2, 2]]
    k = int(np.argmax(cands))
    if k == 0:
      s = 2.0 * np.sqrt(1.0 + tr[i])
      q[i] = [(r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, s / 4]
    elif k == 1:
      s = 2.0 * np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
      q[i] = [s / 4, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s, (r[2, 1] - r[1, 2]) / s]
    elif k == 2:
      s = 2.0 * np.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
      q[i] = [(r[0, 1] + r[1, 0]) / s, s / 4, (r[1, 2] + r[2, 1]) / s, (r[0, 2] - r[2, 0]) / s]
    else:
      s = 2.0 * np.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
      q[i] = [(r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, s / 4, (r[1, 0] - r[0, 1]) / s]
  q /= np.linalg.norm(q, axis=1, keepdims=True)
  q[q[:, 3] < 0] *= -1
  return q.reshape(rot.shape[:-2] + (4,))


def quaternion_to_rotation(q: np.ndarray) -> np.ndarray:
  """(qx, qy, qz, qw) [..., 4] -> rotation matrices [..., 3, 3] (the quaternion is normalised)."""
  q = np.asarray(q, np.float64)
  q = q / np.linalg.norm(q, axis=-1, keepdims=True)
  x, y, z, w = np.moveaxis(q, -1, 0)
  return np.stack([
      np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
      np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
      np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)], -2)


def synthetic_camera(width: int, height: int) -> scene_lib.Camera:
  """freiburg3 intrinsics scaled from 640x480 to width x height (no half-pixel term)."""
  fr3 = tum.TUM_CAMERAS['freiburg3']
  sx, sy = width / fr3.width, height / fr3.height
  return scene_lib.Camera(width, height, fr3.fx * sx, fr3.fy * sy, fr3.cx * sx, fr3.cy * sy)


def camera_rays(camera: scene_lib.Camera) -> Tuple[np.ndarray, np.ndarray]:
  """(rays float32 [3, H, W] with z = 1, their norms [H, W]) for render_frame."""
  rays = camera.rays()
  return rays, np.sqrt((rays * rays).sum(0)).astype(np.float32)


# Worker state: the scene is built (or, when spawned, unpickled) once per process.
_WORKER: dict = {}


def _init_worker(state):
  _WORKER.clear()
  _WORKER.update(state)
  _WORKER['rays'] = camera_rays(state['camera'])


def render_frame(scene, trajectory, camera, rays, seed: int, index: int, time_s: float,
                 exposure: float) -> Tuple[np.ndarray, np.ndarray]:
  """One frame: uint8 RGB [H, W, 3] and sensor depth float32 [H, W] metres (0 = no reading).

  rays is (camera rays [3, H, W], their norms [H, W]) from camera_rays(camera).
  """
  rot, pos = trajectory.pose(time_s)
  t, face, u, v, d = scene_lib.cast(scene, camera, rays[0], rot, pos)
  radiance, luminance, cos_inc = scene_lib.shade(scene, camera, t, face, u, v, d, pos, rays[1])
  rng = np.random.default_rng([seed, index])
  radiance *= np.float32(255.0 * exposure)
  radiance += _sensor_noise(radiance.shape, rng)  # includes the +0.5 of rounding
  np.clip(radiance, 0, 255, out=radiance)
  rgb = radiance.astype(np.uint8)
  depth = scene_lib.sensor_depth(t, luminance, cos_inc, rng)
  return rgb, depth


_NOISE_BANK: dict = {}


def _sensor_noise(shape, rng: np.random.Generator) -> np.ndarray:
  """Gaussian sensor noise (sigma 1 level) + 0.5, cut at a random offset from a fixed bank.

  Drawing ~1M normals per frame costs more than the rest of the frame's post-processing; a
  bank of four frames' worth (fixed content, so deterministic) read at a random offset gives
  uncorrelated-looking noise per frame at the cost of a slice.
  """
  size = int(np.prod(shape))
  bank = _NOISE_BANK.get(size)
  if bank is None:
    bank = np.random.default_rng(12345).standard_normal(4 * size, dtype=np.float32) + 0.5
    _NOISE_BANK.clear()
    _NOISE_BANK[size] = bank
  offset = int(rng.integers(0, 3 * size))
  return bank[offset:offset + size].reshape(shape)


def _render_and_write(job):
  index, time_s, exposure, rgb_path, depth_path = job
  w = _WORKER
  rgb, depth = render_frame(w['scene'], w['trajectory'], w['camera'], w['rays'], w['seed'],
                            index, time_s, exposure)
  # Channel swap in numpy: OpenCV's parallel functions are avoided in forked workers.
  ok1, png = cv2.imencode('.png', np.ascontiguousarray(rgb[..., ::-1]),
                          [cv2.IMWRITE_PNG_COMPRESSION, PNG_COMPRESSION])
  raw = np.clip(np.round(depth * DEPTH_SCALE), 0, 65535).astype(np.uint16)
  ok2, dpng = cv2.imencode('.png', raw, [cv2.IMWRITE_PNG_COMPRESSION, PNG_COMPRESSION])
  if not (ok1 and ok2):
    raise RuntimeError(f'PNG encoding failed for frame {index}')
  png.tofile(rgb_path)
  dpng.tofile(depth_path)
  return index


def _exposure(rng: np.random.Generator, times: np.ndarray) -> np.ndarray:
  """Auto-exposure drift: a slow gain within about +-3 % (under 1 % between frames five apart)
  plus 0.2 % frame-to-frame flicker."""
  freqs = rng.uniform(0.04, 0.15, 3)
  phases = rng.uniform(0, 2 * np.pi, 3)
  drift = sum(np.sin(2 * np.pi * f * times + p) for f, p in zip(freqs, phases)) / 3.0
  return np.exp(0.03 * drift + 0.002 * rng.standard_normal(times.shape))


def _mp_context():
  """fork when TensorFlow is not loaded (cheap start); spawn otherwise (forking a process that
  runs TensorFlow's thread pools is unsafe)."""
  methods = multiprocessing.get_all_start_methods()
  fork_ok = 'fork' in methods and 'tensorflow' not in sys.modules
  return multiprocessing.get_context('fork' if fork_ok else 'spawn')


def _progress(log, done: int, total: int, start: float, last: float) -> float:
  now = time.perf_counter()
  if now - last > 5.0:
    log(f'synthetic: {done}/{total} frames, {done / (now - start):.1f} frames/s')
    return now
  return last


def _write_list(path: str, title: str, source: str, columns: str, lines: List[str]) -> None:
  with open(path, 'w') as f:
    f.write(f'# {title}\n# file: \'{source}\'\n# {columns}\n')
    f.write('\n'.join(lines) + '\n')


def generate_sequence(output_dir: str, num_frames: int = 300, seed: int = 0, width: int = 640,
                      height: int = 480, fps: float = 30.0, groundtruth_rate: float = 100.0,
                      speed: float = 0.4, num_workers: int = 0,
                      log=print) -> SyntheticSequence:
  """Renders a synthetic TUM RGB-D sequence into output_dir (deterministic by seed).

  Args:
    output_dir: the sequence folder (created; existing frames of the same names are replaced).
    num_frames: colour/depth frame pairs.
    seed: layout, textures, path and noise.
    width: image width (freiburg3 intrinsics are scaled to it).
    height: image height.
    fps: frame rate.
    groundtruth_rate: ground-truth poses per second.
    speed: mean camera speed in m/s.
    num_workers: render processes (0: CPU count; 1: in this process).
    log: progress printer (None: silent).

  Returns:
    A SyntheticSequence describing what was written.
  """
  config_lib.SyntheticConfig(output_dir=output_dir, num_frames=num_frames, seed=seed,
                             width=width, height=height, fps=fps,
                             groundtruth_rate=groundtruth_rate, speed=speed,
                             num_workers=num_workers)  # validates
  if not output_dir:
    raise config_lib.ConfigError('generate_sequence needs an output_dir (the sequence folder)')
  start = time.perf_counter()
  log = log or (lambda *_: None)
  scene, trajectory = scene_lib.make_scene(seed, speed)
  camera = synthetic_camera(width, height)
  rng = np.random.default_rng([seed, 7919])
  # Colour frames at ~fps, each on the ground-truth grid: the nearest ground-truth pose is then
  # exactly the pose the frame was rendered from (real mocap is up to half a sample off, which
  # at this camera's turn rates would misalign warps by ~2 px). Depth a few ms after colour.
  gt_step = 1.0 / groundtruth_rate
  ticks = np.round(np.arange(num_frames) / fps / gt_step).astype(np.int64)
  if np.any(np.diff(ticks) <= 0):
    raise config_lib.ConfigError(f'groundtruth_rate={groundtruth_rate} must exceed fps={fps}')
  rel = ticks * gt_step
  depth_rel = rel + rng.uniform(0.0005, 0.006, num_frames)
  rgb_stamps = ['%.6f' % (START_TIME + t) for t in rel]
  depth_stamps = ['%.6f' % (START_TIME + t) for t in depth_rel]
  times = rel
  exposure = _exposure(rng, times)

  os.makedirs(os.path.join(output_dir, 'rgb'), exist_ok=True)
  os.makedirs(os.path.join(output_dir, 'depth'), exist_ok=True)
  source = f'synthetic seed={seed}'
  _write_list(os.path.join(output_dir, tum.RGB_LIST), 'color images', source,
              'timestamp filename', [f'{s} rgb/{s}.png' for s in rgb_stamps])
  _write_list(os.path.join(output_dir, tum.DEPTH_LIST), 'depth maps', source,
              'timestamp filename', [f'{s} depth/{s}.png' for s in depth_stamps])
  # Ground truth: the regular grid from 0.1 s before the first frame to 0.1 s after the last.
  gt_rel = np.arange(round(-0.1 / gt_step), ticks[-1] + round(0.1 / gt_step) + 1) * gt_step
  rot, pos = trajectory.pose(gt_rel)
  quat = rotation_to_quaternion(rot)
  _write_list(os.path.join(output_dir, tum.GROUNDTRUTH), 'ground truth trajectory', source,
              'timestamp tx ty tz qx qy qz qw',
              ['%.4f %.6f %.6f %.6f %.6f %.6f %.6f %.6f' % ((START_TIME + t,) + tuple(p) +
                                                            tuple(q))
               for t, p, q in zip(gt_rel, pos, quat)])
  k = np.array([[camera.fx, 0, camera.cx], [0, camera.fy, camera.cy], [0, 0, 1]])
  with open(os.path.join(output_dir, 'synthetic.json'), 'w') as f:
    json.dump({'seed': seed, 'held_out': seed == HELD_OUT_SEED, 'num_frames': num_frames,
               'width': width, 'height': height, 'fps': fps, 'speed': speed,
               'intrinsics': k.tolist(), 'depth_scale': DEPTH_SCALE,
               'room_size': scene.room.tolist(), 'num_boxes': len(scene.boxes)}, f, indent=2)

  jobs = [(i, times[i], float(exposure[i]),
           os.path.join(output_dir, 'rgb', rgb_stamps[i] + '.png'),
           os.path.join(output_dir, 'depth', depth_stamps[i] + '.png'))
          for i in range(num_frames)]
  state = {'scene': scene, 'trajectory': trajectory, 'camera': camera, 'seed': seed}
  workers = min(num_workers or os.cpu_count() or 1, num_frames)
  if seed == HELD_OUT_SEED:
    log(f'synthetic: seed {seed} is HELD_OUT_SEED: use it only to test generalisation')
  last = time.perf_counter()
  done = 0
  if workers <= 1:
    _init_worker(state)
    for _ in map(_render_and_write, jobs):
      done += 1
      last = _progress(log, done, num_frames, start, last)
  else:
    # ProcessPoolExecutor, not multiprocessing.Pool: a worker that dies raises
    # BrokenProcessPool here instead of being restarted forever.
    with concurrent.futures.ProcessPoolExecutor(workers, mp_context=_mp_context(),
                                                initializer=_init_worker,
                                                initargs=(state,)) as pool:
      for _ in pool.map(_render_and_write, jobs, chunksize=2):
        done += 1
        last = _progress(log, done, num_frames, start, last)
  seconds = time.perf_counter() - start
  log(f'synthetic: wrote {num_frames} frames ({width}x{height}, seed {seed}) to {output_dir} in '
      f'{seconds:.1f} s: {num_frames / seconds:.1f} frames/s with {workers} workers')
  return SyntheticSequence(output_dir=output_dir, rgb_stamps=rgb_stamps,
                           depth_stamps=depth_stamps, intrinsics=k, seconds=seconds)


# ----------------------------------------------------------------------------------------------
# The absl program.

_C = config_lib.SyntheticConfig
flags.DEFINE_string('output_dir', None, config_lib.field_doc(_C, 'output_dir'))
flags.DEFINE_integer('num_frames', config_lib.field_default(_C, 'num_frames'),
                     config_lib.field_doc(_C, 'num_frames'), lower_bound=1)
flags.DEFINE_integer('seed', config_lib.field_default(_C, 'seed'),
                     config_lib.field_doc(_C, 'seed'))
flags.DEFINE_integer('width', config_lib.field_default(_C, 'width'),
                     config_lib.field_doc(_C, 'width'), lower_bound=16)
flags.DEFINE_integer('height', config_lib.field_default(_C, 'height'),
                     config_lib.field_doc(_C, 'height'), lower_bound=16)
flags.DEFINE_float('fps', config_lib.field_default(_C, 'fps'), config_lib.field_doc(_C, 'fps'))
flags.DEFINE_float('groundtruth_rate', config_lib.field_default(_C, 'groundtruth_rate'),
                   config_lib.field_doc(_C, 'groundtruth_rate'))
flags.DEFINE_float('speed', config_lib.field_default(_C, 'speed'),
                   config_lib.field_doc(_C, 'speed'))
flags.DEFINE_integer('num_workers', config_lib.field_default(_C, 'num_workers'),
                     config_lib.field_doc(_C, 'num_workers'), lower_bound=0)

FLAGS = flags.FLAGS


def main(argv):
  if len(argv) > 1:  # One line, not absl's UsageError (which prints every flag's help first).
    print(f'synthetic: error: unexpected arguments {argv[1:]}; flags look like --name=value',
          file=sys.stderr)
    sys.exit(1)
  if not FLAGS.output_dir:
    print('synthetic: error: --output_dir is required (the sequence folder to write)',
          file=sys.stderr)
    sys.exit(1)
  try:
    config_lib.SyntheticConfig(  # Validated first: a bad value creates no folder.
        output_dir=FLAGS.output_dir, num_frames=FLAGS.num_frames, seed=FLAGS.seed,
        width=FLAGS.width, height=FLAGS.height, fps=FLAGS.fps,
        groundtruth_rate=FLAGS.groundtruth_rate, speed=FLAGS.speed, num_workers=FLAGS.num_workers)
    # An impossible --output_dir (under a file, no permission) named as such, before rendering.
    output_dirs.make_dir(FLAGS.output_dir, '--output_dir')
    generate_sequence(FLAGS.output_dir, FLAGS.num_frames, FLAGS.seed, FLAGS.width, FLAGS.height,
                      FLAGS.fps, FLAGS.groundtruth_rate, FLAGS.speed, FLAGS.num_workers)
  except (config_lib.ConfigError, output_dirs.OutputDirError) as e:
    print(f'synthetic: error: {e}', file=sys.stderr)
    sys.exit(1)
  except OSError as e:  # e.g. the disk filled up while writing the frames
    print(f'synthetic: error: --output_dir={FLAGS.output_dir}: writing failed '
          f'({output_dirs.describe_os_error(e)}: {e.filename or ""})', file=sys.stderr)
    sys.exit(1)


def run():
  """Console-script entry point (vid2depth-synthetic)."""
  app.run(main)


if __name__ == '__main__':
  run()
