"""Benchmarks the ICP op against the numpy/scipy reference and PCL's IterativeClosestPoint.

Usage (from the repository root, after the op library is built):
  .venv/bin/python scripts/bench_icp.py [--repeats=5] [--no_pcl] [--no_install]

Inputs: the four native scales of a 320x192 depth map (61,440, 15,360, 3,840 and 960 points).
The depth comes from the first frames of ../shared/data/tum_fr3_long_office_household_first16
(holes filled with the nearest valid depth; set VID2DEPTH_SHARED_DATA to move it) or, without
that data, from a synthetic room. Each pair is (target cloud, source cloud) as the 3D loss sees
it: the source frame's cloud is the scene re-rendered in a camera moved by a realistic
frame-to-frame motion (a few cm, about a degree), so ICP only approaches the motion. The
ego-motion fed to ICP is zero, so its transform estimates the motion. Batch 1 uses one pair,
batch 2 two pairs with different frames and motions.

Columns: median wall times (ms) of our op (TF's CPU threads), the reference (one thread) and
PCL (items on min(B, cores) threads, like the original op's Shard over the batch), measured
interleaved in this one run, their ratios, the largest difference of the transform (original
decomposition) from PCL's and from the reference's, and the alignment error against the true
motion (RMS distance in mm between the target cloud moved by the estimate, read with the exact
decomposition, and by the truth; 'start' is the error of no correction at all).

PCL: the program third_party/pcl/icp_pcl_bench.cc is built with g++ against Debian's libpcl-dev
(installed here with apt-get when missing and this runs as root, unless --no_install) into
build/icp_pcl_bench/; clouds go through files. Where that is impossible its columns read '-'
and the reason is printed.
"""

import argparse
import os
import pathlib
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from typing import Dict, List, Optional, Tuple

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / 'scripts'))
os.environ.setdefault('TF_CPP_MIN_LOG_LEVEL', '2')

import icp_reference as ref  # pylint: disable=wrong-import-position
from vid2depth_indoor.data import format as data_format  # pylint: disable=wrong-import-position

HEIGHT, WIDTH = 192, 320
NUM_SCALES = 4
MOTIONS = (np.array([0.03, -0.01, 0.02, np.deg2rad(0.5), np.deg2rad(-1.0), np.deg2rad(0.3)]),
           np.array([-0.02, 0.015, -0.01, np.deg2rad(-0.4), np.deg2rad(0.8), np.deg2rad(-0.5)]))
PCL_SOURCE = ROOT / 'third_party' / 'pcl' / 'icp_pcl_bench.cc'
PCL_BUILD_DIR = ROOT / 'build' / 'icp_pcl_bench'
MAGIC = b'V2DICP01'
FR3 = 'tum_fr3_long_office_household_first16'


# ----------------------------------------------------------------------------------------------
# Inputs.


def _shared_data() -> pathlib.Path:
  return pathlib.Path(os.environ.get('VID2DEPTH_SHARED_DATA', ROOT.parent / 'shared' / 'data'))


def _depth_maps() -> Tuple[List[np.ndarray], np.ndarray, str]:
  """Two 320x192 depth maps (metres, no holes), their K, and where they came from."""
  sequence = _shared_data() / FR3
  listing = sequence / 'depth.txt'
  if listing.exists():
    lines = [line.split() for line in listing.read_text().splitlines()
             if line.strip() and not line.startswith('#')]
    maps = []
    for _, name in (lines[0], lines[min(8, len(lines) - 1)]):
      depth = data_format.read_depth_png(str(sequence / name), 5000.0).astype(np.float64)
      depth = ref.fill_holes(depth)
      rows = ((np.arange(HEIGHT) + 0.5) * depth.shape[0] / HEIGHT).astype(int)
      cols = ((np.arange(WIDTH) + 0.5) * depth.shape[1] / WIDTH).astype(int)
      maps.append(depth[rows][:, cols])  # Nearest: depth is never interpolated.
    return maps, ref.intrinsics(HEIGHT, WIDTH), f'{FR3} depth (holes filled)'
  print(f'note: {listing} not found; using a synthetic room instead')
  maps = [ref.synthetic_depth(HEIGHT, WIDTH, seed=s) for s in (0, 1)]
  return maps, ref.intrinsics(HEIGHT, WIDTH), 'synthetic room'


def _pairs(maps: List[np.ndarray], k: np.ndarray) -> Dict[int, List[Tuple[np.ndarray, ...]]]:
  """{scale: [(cloud_target, cloud_source, motion)] for both items}, float32 [h, w, 3]."""
  pairs = {}
  for s in range(NUM_SCALES):
    f = 2 ** s
    k_s = k.copy()
    k_s[:2] /= f
    items = []
    for depth, motion in zip(maps, MOTIONS):
      target, source = ref.frame_pair(ref.downsample_nearest(depth, f), k_s, motion)
      items.append((target.astype(np.float32), source.astype(np.float32), motion))
    pairs[s] = items
  return pairs


# ----------------------------------------------------------------------------------------------
# PCL.


def _run_quiet(command: List[str], timeout: float) -> Tuple[int, str]:
  try:
    result = subprocess.run(command, capture_output=True, text=True, timeout=timeout,
                            check=False)
  except (OSError, subprocess.TimeoutExpired) as e:
    return 1, str(e)
  return result.returncode, (result.stdout + result.stderr)[-2000:]


def _pcl_flags() -> Optional[List[str]]:
  if shutil.which('pkg-config') is None:
    return None
  code, out = _run_quiet(['pkg-config', '--cflags', '--libs', 'pcl_registration'], 60)
  return out.split() if code == 0 else None


def _install_pcl() -> Optional[str]:
  """apt-get install libpcl-dev; None on success, else why not."""
  if shutil.which('apt-get') is None:
    return 'apt-get is not available'
  if os.geteuid() != 0:
    return 'installing libpcl-dev needs root (run: sudo apt-get install libpcl-dev)'
  print('installing libpcl-dev with apt-get (a few minutes) ...', flush=True)
  env = dict(os.environ, DEBIAN_FRONTEND='noninteractive')
  command = ['apt-get', 'install', '-y', '-qq', '--no-install-recommends', 'libpcl-dev',
             'pkg-config']
  code = subprocess.run(command, env=env, capture_output=True, check=False).returncode
  if code != 0:
    subprocess.run(['apt-get', 'update', '-qq'], env=env, capture_output=True, check=False)
    result = subprocess.run(command, env=env, capture_output=True, text=True, check=False)
    if result.returncode != 0:
      return f'apt-get install libpcl-dev failed: {result.stderr.strip()[-300:]}'
  return None


def build_pcl_program(install: bool) -> Tuple[Optional[pathlib.Path], str]:
  """Builds third_party/pcl/icp_pcl_bench.cc; (binary, '') or (None, reason)."""
  binary = PCL_BUILD_DIR / 'icp_pcl_bench'
  if binary.exists() and binary.stat().st_mtime >= PCL_SOURCE.stat().st_mtime:
    return binary, ''
  if shutil.which('g++') is None:
    return None, 'no g++ to build the PCL program'
  flags = _pcl_flags()
  if flags is None:
    if not install:
      return None, 'libpcl-dev is not installed (and --no_install was given)'
    reason = _install_pcl()
    if reason:
      return None, reason
    flags = _pcl_flags()
    if flags is None:
      return None, 'pkg-config cannot find pcl_registration even after installing libpcl-dev'
  PCL_BUILD_DIR.mkdir(parents=True, exist_ok=True)
  print(f'building {binary} (a minute or two) ...', flush=True)
  # No -march=native: Eigen in user code must keep the alignment Debian's PCL was built with.
  code, out = _run_quiet(['g++', '-O2', '-std=c++17', str(PCL_SOURCE), '-o', str(binary)] +
                         flags + ['-pthread'], 1800)
  if code != 0:
    return None, f'building the PCL program failed: {out.strip()[-500:]}'
  return binary, ''


def _write_input(path: pathlib.Path, p: np.ndarray, ego: np.ndarray, q: np.ndarray) -> None:
  with open(path, 'wb') as f:
    f.write(MAGIC)
    f.write(np.array([p.shape[0], p.shape[1], q.shape[1]], '<i8').tobytes())
    for array in (p, ego, q):
      f.write(np.ascontiguousarray(array, '<f4').tobytes())


def _read_output(path: pathlib.Path) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
  data = path.read_bytes()
  if data[:8] != MAGIC:
    raise ValueError(f'{path}: not a PCL program output')
  batch, n_p = np.frombuffer(data[8:24], '<i8')
  values = np.frombuffer(data[24:], '<f4')
  transform = values[:batch * 6].reshape(batch, 6)
  residual = values[batch * 6:batch * 6 + batch * n_p * 3].reshape(batch, n_p, 3)
  matrix = values[batch * 6 + batch * n_p * 3:].reshape(batch, 4, 4)
  return transform, residual, matrix


def _run_pcl(binary: pathlib.Path, folder: pathlib.Path, threads: int) -> float:
  code, out = _run_quiet([str(binary), str(folder / 'in.bin'), str(folder / 'out.bin'),
                          str(threads), '1'], 1800)
  if code != 0:
    raise RuntimeError(f'the PCL program failed: {out}')
  return float(out.split('seconds')[-1].split()[0])


# ----------------------------------------------------------------------------------------------
# Table.


def _alignment_mm(matrix: np.ndarray, motion: np.ndarray, cloud: np.ndarray) -> float:
  return 1000.0 * ref.pose_error(ref.matrix_to_ego(matrix, 'exact'), motion, cloud)['points']


def _format(value: Optional[float], pattern: str) -> str:
  return '-' if value is None else pattern % value


def main() -> int:
  parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
  parser.add_argument('--repeats', type=int, default=5, help='timed rounds per configuration')
  parser.add_argument('--reference_repeats', type=int, default=2,
                      help='timed rounds of the (slow) reference')
  parser.add_argument('--no_pcl', action='store_true', help='skip the PCL column')
  parser.add_argument('--no_install', action='store_true',
                      help='never apt-get install libpcl-dev')
  args = parser.parse_args()
  args.reference_repeats = max(1, args.reference_repeats)

  from vid2depth_indoor import cpu_path  # pylint: disable=import-outside-toplevel
  from vid2depth_indoor import startup  # pylint: disable=import-outside-toplevel
  cpu_path.choose('bench_icp', 320 * 192)
  startup.import_tensorflow()  # Without Keras' optional scipy and matplotlib.
  import tensorflow as tf  # pylint: disable=import-outside-toplevel
  from vid2depth_indoor.ops import icp as icp_op  # pylint: disable=import-outside-toplevel
  icp_op.icp_library()  # Fail early, with the loader's message, if the op is not built.

  binary, pcl_reason = (None, '--no_pcl given') if args.no_pcl else build_pcl_program(
      not args.no_install)
  if binary is None:
    print(f'PCL column skipped: {pcl_reason}')

  maps, k, origin = _depth_maps()
  pairs = _pairs(maps, k)
  cores = os.cpu_count() or 1
  load = os.getloadavg()[0] if hasattr(os, 'getloadavg') else float('nan')
  print(f'inputs: {origin}, {WIDTH}x{HEIGHT} and its 3 coarser scales; motions (tx, ty, tz m, '
        f'rx, ry, rz deg): ' + '; '.join(
            ', '.join(f'{v:g}' for v in np.concatenate([m[:3], np.rad2deg(m[3:])]).round(3))
            for m in MOTIONS))
  print(f'machine: {cores} CPU cores, load average {load:.2f}; TF intra-op threads '
        f'{tf.config.threading.get_intra_op_parallelism_threads() or cores}; '
        f'{args.repeats} interleaved rounds (reference {args.reference_repeats}), medians')

  header = ('points', 'B', 'op ms', 'ref ms', 'PCL ms', 'ref/op', 'PCL/op', 'dT PCL',
            'dT ref', 'err op mm', 'err ref mm', 'err PCL mm', 'start mm')
  rows = []
  with tempfile.TemporaryDirectory(prefix='bench_icp_') as tmp:
    folder = pathlib.Path(tmp)
    for s in range(NUM_SCALES):
      for batch in (1, 2):
        items = pairs[s][:batch]
        p = np.stack([t for t, _, _ in items]).astype(np.float32)
        q = np.stack([c for _, c, _ in items]).astype(np.float32)
        ego = np.zeros((batch, 6), np.float32)
        n = p.shape[1] * p.shape[2]
        p_tf, q_tf, ego_tf = tf.constant(p), tf.constant(q), tf.constant(ego)
        icp_op.icp(p_tf, ego_tf, q_tf)[0].numpy()  # Warm-up.
        if binary is not None:
          _write_input(folder / 'in.bin', p.reshape(batch, -1, 3), ego, q.reshape(batch, -1, 3))
        times = {'op': [], 'ref': [], 'pcl': []}
        for round_index in range(args.repeats):
          start = time.perf_counter()
          transform, _ = icp_op.icp(p_tf, ego_tf, q_tf)
          transform = transform.numpy()
          times['op'].append(time.perf_counter() - start)
          if binary is not None:
            times['pcl'].append(_run_pcl(binary, folder, min(batch, cores)))
          if round_index < args.reference_repeats:
            start = time.perf_counter()
            expected = [ref.align(p[b].reshape(-1, 3), ego[b], q[b].reshape(-1, 3))
                        for b in range(batch)]
            times['ref'].append(time.perf_counter() - start)
        exact, _ = icp_op.icp(p_tf, ego_tf, q_tf, decomposition='exact')
        exact = exact.numpy()
        op_ms = 1000 * statistics.median(times['op'])
        ref_ms = 1000 * statistics.median(times['ref']) if times['ref'] else None
        pcl_ms = 1000 * statistics.median(times['pcl']) if times['pcl'] else None
        d_ref = float(np.max(np.abs(transform - np.stack([e.transform for e in expected]))))
        err_op = max(_alignment_mm(ref.ego_to_matrix(exact[b]), items[b][2], p[b])
                     for b in range(batch))
        err_ref = max(_alignment_mm(e.matrix, items[b][2], p[b]) for b, e in enumerate(expected))
        start_err = max(_alignment_mm(np.eye(4), items[b][2], p[b]) for b in range(batch))
        d_pcl = err_pcl = None
        if binary is not None:
          pcl_transform, _, pcl_matrix = _read_output(folder / 'out.bin')
          d_pcl = float(np.max(np.abs(transform - pcl_transform)))
          err_pcl = max(_alignment_mm(pcl_matrix[b].astype(np.float64), items[b][2], p[b])
                        for b in range(batch))
        rows.append((f'{n:,}', str(batch), f'{op_ms:.1f}', _format(ref_ms, '%.0f'),
                     _format(pcl_ms, '%.1f'),
                     _format(ref_ms / op_ms if ref_ms else None, '%.1fx'),
                     _format(pcl_ms / op_ms if pcl_ms else None, '%.1fx'),
                     _format(d_pcl, '%.1e'), f'{d_ref:.1e}', f'{err_op:.2f}', f'{err_ref:.2f}',
                     _format(err_pcl, '%.2f'), f'{start_err:.2f}'))
        print('  done:', ' '.join(rows[-1]), flush=True)

  widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]
  print()
  print(' | '.join(h.rjust(w) for h, w in zip(header, widths)))
  print('-|-'.join('-' * w for w in widths))
  for row in rows:
    print(' | '.join(c.rjust(w) for c, w in zip(row, widths)))
  print('\ndT: max |transform difference| (original decomposition); err: RMS point distance, '
        'estimate (exact decomposition) vs true motion, worst item of the batch.')
  return 0


if __name__ == '__main__':
  sys.exit(main())
