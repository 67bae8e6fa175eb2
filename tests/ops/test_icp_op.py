"""The ICP op against hand-derived values and the numpy/scipy reference (scripts/icp_reference.py).

Clouds come from synthetic depth maps back-projected in numpy (icp_reference.backproject) at
tiny sizes; "realistic" pairs re-render the scene in a moved camera, so the source cloud is not
the target's points moved and point-to-point ICP only approaches the true motion.
"""

import os
import pathlib
import shutil
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import tensorflow as tf

from tests.conftest import REPO_ROOT, require_op_library

sys.path.insert(0, str(REPO_ROOT / 'scripts'))
import icp_reference as ref  # pylint: disable=wrong-import-position

# A realistic frame-to-frame motion: a few cm, about a degree.
REALISTIC_MOTION = np.array([0.03, -0.01, 0.02, np.deg2rad(0.5), np.deg2rad(-1.0),
                             np.deg2rad(0.3)])


@pytest.fixture(scope='module')
def icp():
  require_op_library('icp')
  from vid2depth_indoor.ops import icp as icp_module  # pylint: disable=import-outside-toplevel
  return icp_module.icp


def _run(icp, p, ego, q, decomposition='original'):
  transform, residual = icp(tf.constant(p), tf.constant(ego), tf.constant(q),
                            decomposition=decomposition)
  return transform.numpy(), residual.numpy()


def _realistic_pair(height=48, width=80, motion=REALISTIC_MOTION):
  k = ref.intrinsics(height, width)
  return ref.frame_pair(ref.synthetic_depth(height, width), k, motion)


@pytest.mark.parametrize('dtype, atol', [(np.float64, 1e-9), (np.float32, 1e-4)])
def test_recovers_motion_smaller_than_point_spacing(icp, dtype, atol):
  # Rough surface, 64x32: points ~5 cm apart, motion moves them < 5 mm, so every point's true
  # partner is its nearest neighbour and the first SVD step recovers the motion exactly.
  height, width = 32, 64
  cloud = ref.backproject(ref.synthetic_depth(height, width, roughness=0.03, seed=3),
                          ref.intrinsics(height, width))
  motion = np.array([0.002, -0.001, 0.0015, 0.001, -0.0008, 0.0005])
  q = cloud.reshape(1, -1, 3)
  p = ref.transform_points(np.linalg.inv(ref.ego_to_matrix(motion)), q)
  premise = ref.align(p[0], np.zeros(6), q[0])
  np.testing.assert_array_equal(premise.match, np.arange(height * width))
  ego = np.zeros((1, 6))
  transform, residual = _run(icp, p.astype(dtype), ego.astype(dtype), q.astype(dtype), 'exact')
  np.testing.assert_allclose(transform[0], motion, atol=atol)
  np.testing.assert_allclose(residual, 0.0, atol=atol)


@pytest.mark.parametrize('dtype', [np.float32, np.float64])
def test_realistic_motion_aligned_as_well_as_reference(icp, dtype):
  # 160x96 (the second scale at 320x192): coarser clouds are too sparse for point-to-point ICP
  # to move far towards a few-cm motion in 10 iterations.
  cloud_target, cloud_source = _realistic_pair(96, 160)
  p = cloud_target[None].astype(dtype)
  q = cloud_source[None].astype(dtype)
  ego = np.zeros((1, 6), dtype)
  transform, _ = _run(icp, p, ego, q, 'exact')
  expected = ref.align(p[0].reshape(-1, 3), ego[0], q[0].reshape(-1, 3), 'exact')
  points = p[0].reshape(-1, 3)
  ours = ref.pose_error(transform[0], REALISTIC_MOTION, points)
  theirs = ref.pose_error(expected.transform, REALISTIC_MOTION, points)
  start = ref.pose_error(np.zeros(6), REALISTIC_MOTION, points)
  # ICP got well closer to the truth than the start, and as close as the reference.
  assert ours['points'] < 0.7 * start['points']
  assert ours['rotation'] < 0.7 * start['rotation']
  assert ours['points'] <= theirs['points'] + 1e-5
  assert ours['rotation'] <= theirs['rotation'] + 1e-5


@pytest.mark.parametrize('dtype, atol', [(np.float64, 1e-12), (np.float32, 1e-6)])
def test_residual_zero_for_aligned_pair(icp, dtype, atol):
  cloud_target, _ = _realistic_pair()
  p = cloud_target[None].astype(dtype)
  transform, residual = _run(icp, p, np.zeros((1, 6), dtype), p)
  np.testing.assert_allclose(transform, 0.0, atol=atol)
  np.testing.assert_allclose(residual, 0.0, atol=atol)


def test_residual_of_one_point_offset_is_hand_computed(icp):
  # Cube corners around a centre point: moving only the centre by delta keeps the
  # cross-covariance isotropic (rotation stays identity), so ICP translates everything by
  # -delta/9 and stops. Residuals: +delta/9 at the corners, -8 delta/9 at the centre.
  corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
  centre = np.array([0.3, -0.2, 2.0])
  q = np.concatenate([corners + centre, centre[None]])[None]
  delta = np.array([0.01, -0.02, 0.015])
  p = q.copy()
  p[0, 8] += delta
  transform, residual = _run(icp, p, np.zeros((1, 6)), q)
  np.testing.assert_allclose(transform[0], np.concatenate([-delta / 9, np.zeros(3)]), atol=1e-12)
  expected = np.tile(delta / 9, (9, 1))
  expected[8] = -8 * delta / 9
  np.testing.assert_allclose(residual[0], expected, atol=1e-12)


@pytest.mark.parametrize('decomposition', ['original', 'exact'])
@pytest.mark.parametrize('dtype', [np.float64, np.float32])
def test_matches_reference(icp, dtype, decomposition):
  rng = np.random.default_rng(5)
  cloud_target, cloud_source = _realistic_pair(24, 40)
  random_q = rng.normal(size=(300, 3))
  random_p = ref.transform_points(ref.ego_to_matrix([0.05, 0, -0.03, 0.04, -0.02, 0.03]),
                                  random_q[:250])
  cases = [(cloud_target.reshape(-1, 3), np.zeros(6), cloud_source.reshape(-1, 3)),
           (cloud_target.reshape(-1, 3), REALISTIC_MOTION * 0.5, cloud_source.reshape(-1, 3)),
           (random_p, np.array([0.01, 0.02, 0.0, 0.01, 0.0, -0.02]), random_q)]
  for p, ego, q in cases:
    p, ego, q = p.astype(dtype), ego.astype(dtype), q.astype(dtype)
    transform, residual = _run(icp, p[None], ego[None], q[None], decomposition)
    expected = ref.align(p, ego, q, decomposition)
    if dtype == np.float64:
      np.testing.assert_allclose(transform[0], expected.transform, atol=1e-10)
      np.testing.assert_allclose(residual[0], expected.residual, atol=1e-10)
    else:
      # float32 distances may break a near-tie the other way for a few points; those points'
      # residuals then differ in direction but not in length.
      np.testing.assert_allclose(transform[0], expected.transform, atol=2e-5)
      close = np.all(np.abs(residual[0] - expected.residual) < 1e-4, axis=1)
      assert close.mean() > 0.99
      np.testing.assert_allclose(np.linalg.norm(residual[0], axis=1),
                                 np.linalg.norm(expected.residual, axis=1), atol=1e-4)


def _sparse_cloud():
  # Six points about 1 from the origin, >= 1.4 apart: a rotation of up to ~0.5 rad about the
  # origin keeps every point nearest to its own partner, so ICP recovers large rotations.
  return np.array([[1.0, 0.1, 0.0], [-1.0, 0.0, 0.2], [0.0, 1.2, 0.0], [0.1, -0.9, 0.0],
                   [0.0, 0.0, 1.1], [0.2, 0.0, -1.0]])


def _align_sparse(icp, motion, decomposition):
  q = _sparse_cloud()
  p = ref.transform_points(np.linalg.inv(ref.ego_to_matrix(motion)), q)
  transform, _ = _run(icp, p[None], np.zeros((1, 6)), q[None], decomposition)
  return transform[0]


def test_exact_decomposition_round_trips_large_rotation(icp):
  motion = np.array([0.05, -0.02, 0.03, 0.3, -0.2, 0.25])
  exact = _align_sparse(icp, motion, 'exact')
  np.testing.assert_allclose(exact, motion, atol=1e-9)
  # The original read-back of the same matrix: vid2depth's formulas, measurably off here.
  original = _align_sparse(icp, motion, 'original')
  np.testing.assert_allclose(original, ref.matrix_to_ego(ref.ego_to_matrix(motion), 'original'),
                             atol=1e-9)
  assert np.max(np.abs(original[3:] - motion[3:])) > 1e-2


def test_decompositions_agree_near_identity(icp):
  motion = np.array([0.01, 0.0, -0.01, 0.002, -0.001, 0.003])
  exact = _align_sparse(icp, motion, 'exact')
  original = _align_sparse(icp, motion, 'original')
  # They differ at second order in the angles only.
  np.testing.assert_allclose(original, exact, atol=2e-5)
  np.testing.assert_allclose(exact, motion, atol=1e-9)


def test_organised_and_flat_layouts_agree(icp):
  cloud_target, cloud_source = _realistic_pair(24, 40)
  p = np.stack([cloud_target, cloud_source]).astype(np.float32)
  q = np.stack([cloud_source, cloud_target]).astype(np.float32)
  ego = np.array([[0.0] * 6, [0.01, 0.0, 0.0, 0.0, 0.01, 0.0]], np.float32)
  transform_org, residual_org = _run(icp, p, ego, q)
  transform_flat, residual_flat = _run(icp, p.reshape(2, -1, 3), ego, q.reshape(2, -1, 3))
  assert residual_org.shape == p.shape
  assert residual_flat.shape == (2, 24 * 40, 3)
  np.testing.assert_array_equal(transform_org, transform_flat)
  np.testing.assert_array_equal(residual_org.reshape(2, -1, 3), residual_flat)


def test_batch_items_are_independent(icp):
  cloud_target, cloud_source = _realistic_pair(24, 40)
  rng = np.random.default_rng(1)
  p = np.stack([cloud_target, cloud_source, cloud_target + rng.normal(0, 0.01, cloud_target.shape)])
  q = np.stack([cloud_source, cloud_target, cloud_source])
  ego = np.array([[0.0] * 6, [-0.01, 0, 0, 0, 0, 0], [0, 0.01, 0, 0.01, 0, 0]])
  transform, residual = _run(icp, p, ego, q)
  for b in range(3):
    t_b, r_b = _run(icp, p[b:b + 1], ego[b:b + 1], q[b:b + 1])
    np.testing.assert_array_equal(transform[b], t_b[0])
    np.testing.assert_array_equal(residual[b], r_b[0])


def test_non_finite_points_are_ignored(icp):
  # PCL semantics: a non-finite source point gets no correspondence (residual 0) and a
  # non-finite target point is not in the tree; the rest aligns as if they were absent.
  cloud_target, cloud_source = _realistic_pair(24, 40)
  p = cloud_target.reshape(-1, 3).copy()
  q = cloud_source.reshape(-1, 3).copy()
  bad_p = np.array([0, 17, 500, len(p) - 1])
  bad_q = np.array([3, 42, 700])
  p[bad_p[0], 1] = np.nan
  p[bad_p[1]] = np.inf
  p[bad_p[2], 2] = -np.inf
  p[bad_p[3]] = np.nan
  q[bad_q[0]] = np.nan
  q[bad_q[1], 0] = np.inf
  q[bad_q[2], 2] = np.nan
  transform, residual = _run(icp, p[None], np.zeros((1, 6)), q[None])
  assert np.all(np.isfinite(transform)) and np.all(np.isfinite(residual))
  np.testing.assert_array_equal(residual[0, bad_p], 0.0)
  keep_p = np.setdiff1d(np.arange(len(p)), bad_p)
  keep_q = np.setdiff1d(np.arange(len(q)), bad_q)
  transform_clean, residual_clean = _run(icp, p[keep_p][None], np.zeros((1, 6)), q[keep_q][None])
  np.testing.assert_allclose(transform, transform_clean, atol=1e-10)
  np.testing.assert_allclose(residual[0, keep_p], residual_clean[0], atol=1e-10)
  expected = ref.align(p, np.zeros(6), q)
  np.testing.assert_allclose(transform[0], expected.transform, atol=1e-10)
  np.testing.assert_allclose(residual[0], expected.residual, atol=1e-10)


def test_fewer_than_three_correspondences_aborts(icp):
  # Two finite source points: PCL aborts before any estimate; F stays the identity and the
  # residual holds that search's matches.
  q = _sparse_cloud()
  p = np.full((4, 3), np.nan)
  p[1] = q[2] + [0.01, 0.0, 0.0]
  p[3] = q[4] + [0.0, -0.02, 0.0]
  transform, residual = _run(icp, p[None], np.zeros((1, 6)), q[None])
  np.testing.assert_array_equal(transform, 0.0)
  expected = np.zeros((4, 3))
  expected[1] = [-0.01, 0.0, 0.0]
  expected[3] = [0.0, 0.02, 0.0]
  np.testing.assert_allclose(residual[0], expected, atol=1e-15)
  # No finite target point at all, or empty clouds: nothing to match.
  transform, residual = _run(icp, q[None], np.zeros((1, 6)), np.full((1, 5, 3), np.nan))
  np.testing.assert_array_equal(transform, 0.0)
  np.testing.assert_array_equal(residual, 0.0)
  transform, residual = _run(icp, np.zeros((2, 0, 3)), np.ones((2, 6)), q[None].repeat(2, 0))
  np.testing.assert_array_equal(transform, 0.0)
  assert residual.shape == (2, 0, 3)
  transform, residual = _run(icp, q[None], np.zeros((1, 6)), np.zeros((1, 0, 3)))
  np.testing.assert_array_equal(transform, 0.0)
  np.testing.assert_array_equal(residual, 0.0)


def test_ego_motion_is_applied_as_rx_ry_rz_then_translation(icp):
  # With ego equal to the true motion there is nothing left to correct.
  q = _sparse_cloud()
  motion = np.array([0.2, -0.1, 0.05, 0.4, -0.3, 0.2])
  p = ref.transform_points(np.linalg.inv(ref.ego_to_matrix(motion)), q)
  transform, residual = _run(icp, p[None], motion[None], q[None], 'exact')
  np.testing.assert_allclose(transform, 0.0, atol=1e-9)
  np.testing.assert_allclose(residual, 0.0, atol=1e-9)


def test_shape_and_dtype_errors(icp):
  p = np.zeros((2, 10, 3), np.float32)
  ego = np.zeros((2, 6), np.float32)
  with pytest.raises(ValueError, match='decomposition'):
    icp(p, ego, p, decomposition='zyx')
  with pytest.raises(ValueError, match=r'\[B, N, 3\] or \[B, H, W, 3\]'):
    icp(np.zeros((10, 3), np.float32), ego, p)
  with pytest.raises(ValueError, match='same rank'):
    icp(p, ego, np.zeros((2, 5, 2, 3), np.float32))
  with pytest.raises(ValueError, match='last dimension of q must be 3'):
    icp(p, ego, np.zeros((2, 10, 4), np.float32))
  with pytest.raises(ValueError, match=r'ego_motion must be \[B, 6\]'):
    icp(p, np.zeros((2, 5), np.float32), p)
  with pytest.raises(ValueError, match='batch sizes differ'):
    icp(p, np.zeros((3, 6), np.float32), p)
  with pytest.raises(ValueError, match='float32 or float64'):
    icp(p.astype(np.float16), ego.astype(np.float16), p.astype(np.float16))
  with pytest.raises(ValueError, match='ego_motion is float64 but p is float32'):
    icp(p, ego.astype(np.float64), p)


def test_kernel_checks_shapes_unknown_at_trace_time(icp):
  del icp  # Only needs the library; calls the raw op inside a shape-agnostic tf.function.
  from vid2depth_indoor.ops import icp as icp_module  # pylint: disable=import-outside-toplevel
  raw = icp_module.icp_library().icp
  spec = tf.TensorSpec(None, tf.float32)

  @tf.function(input_signature=[spec, spec, spec])
  def run(p, ego, q):
    return raw(p, ego, q)

  with pytest.raises(tf.errors.InvalidArgumentError, match='same batch size'):
    run(tf.zeros((2, 10, 3)), tf.zeros((2, 6)), tf.zeros((3, 10, 3)))
  with pytest.raises(tf.errors.InvalidArgumentError, match=r'ego_motion must be \[B, 6\]'):
    run(tf.zeros((2, 10, 3)), tf.zeros((1, 6)), tf.zeros((2, 10, 3)))


def test_library_records_installed_tensorflow_version():
  require_op_library('icp')
  from vid2depth_indoor.ops import _loader  # pylint: disable=import-outside-toplevel
  assert _loader.recorded_tf_version(_loader.library_path('icp')) == tf.__version__


def test_library_records_the_instruction_sets_it_was_compiled_for():
  # The reference is the compiler itself: the extensions g++ enables for setup.py's -march.
  require_op_library('icp')
  from vid2depth_indoor import cpu_path  # pylint: disable=import-outside-toplevel
  from vid2depth_indoor.ops import _loader  # pylint: disable=import-outside-toplevel
  if shutil.which('g++') is None or os.environ.get('VID2DEPTH_OPS_CXXFLAGS'):
    pytest.skip('needs g++ and the default compile flags')
  march = os.environ.get('VID2DEPTH_OPS_MARCH', 'native')
  macros = subprocess.run(['g++', f'-march={march}', '-dM', '-E', '-x', 'c++', os.devnull],
                          capture_output=True, text=True, check=True).stdout
  recorded = _loader.recorded_isa(_loader.library_path('icp'))
  for macro, flag in (('__AVX2__', 'avx2'), ('__FMA__', 'fma'), ('__AVX512F__', 'avx512f'),
                      ('__AVX512BW__', 'avx512bw'), ('__AVX512BF16__', 'avx512_bf16'),
                      ('__AMX_TILE__', 'amx_tile')):
    assert (f'#define {macro} 1' in macros) == (flag in recorded), (macro, recorded)
  assert set(recorded) <= cpu_path.cpu_flags()  # built here, for here
  assert _loader.missing_instructions(_loader.library_path('icp')) == []


def test_library_built_for_another_cpu_is_refused_naming_what_it_lacks(tmp_path, monkeypatch):
  # A checkout built on an AVX-512 machine and run on an AVX2-only one would die of an illegal
  # instruction inside tf.load_op_library; the loader refuses it first, in one line.
  require_op_library('icp')
  from vid2depth_indoor.ops import _loader  # pylint: disable=import-outside-toplevel
  library = _loader.library_path('icp')
  recorded = _loader.recorded_isa(library)
  checked = [flag for flag in recorded or [] if flag in _loader.CHECKED_EXTENSIONS]
  if not checked:
    pytest.skip('a library compiled for no checked x86 extension')
  shutil.copy(library, tmp_path / '_icp_ops.so')
  lacking = checked[-1]
  # The fake CPU also lacks every newer name (an older kernel does not print them): those are
  # not held against the library.
  others = ' '.join(sorted(set(checked) - {lacking}) + ['fpu', 'sse2'])
  (tmp_path / 'cpuinfo').write_text(f'processor\t: 0\nmodel name\t: Other CPU\nflags\t\t: '
                                    f'{others}\n')
  monkeypatch.setenv('VID2DEPTH_OPS_DIR', str(tmp_path))
  monkeypatch.setenv('VID2DEPTH_CPUINFO', str(tmp_path / 'cpuinfo'))
  assert _loader.missing_instructions(str(tmp_path / '_icp_ops.so')) == [lacking]
  with pytest.raises(_loader.OpLibraryError) as raised:
    _loader.load_op_library('icp')
  message = str(raised.value)
  assert '\n' not in message
  assert str(tmp_path / '_icp_ops.so') in message and f'lacks ({lacking})' in message
  assert 'VID2DEPTH_OPS_MARCH=x86-64-v2' in message and 'scripts/test.sh' in message
  # Without the marker (a library from before it) or without readable flags nothing is refused.
  (tmp_path / 'old.so').write_bytes(b'\0VID2DEPTH_TF_VERSION=' + tf.__version__.encode() + b'\0')
  assert _loader.recorded_isa(str(tmp_path / 'old.so')) is None
  assert _loader.missing_instructions(str(tmp_path / 'old.so')) == []
  monkeypatch.setenv('VID2DEPTH_CPUINFO', str(tmp_path / 'no_such_file'))
  assert _loader.missing_instructions(str(tmp_path / '_icp_ops.so')) == []


def test_missing_library_raises_actionable_error(tmp_path):
  # A fresh interpreter pointed at an empty op folder: importing the module is fine (the
  # library loads lazily), calling the op raises OpLibraryError with the fix.
  script = textwrap.dedent('''
      import numpy as np
      from vid2depth_indoor.ops import OpLibraryError
      from vid2depth_indoor.ops import icp
      try:
        icp.icp(np.zeros((1, 4, 3), np.float32), np.zeros((1, 6), np.float32),
                np.zeros((1, 4, 3), np.float32))
      except OpLibraryError as e:
        print('OpLibraryError:', e)
      else:
        print('no error')
      ''')
  env = dict(os.environ, VID2DEPTH_OPS_DIR=str(tmp_path), TF_CPP_MIN_LOG_LEVEL='3')
  result = subprocess.run([sys.executable, '-c', script], cwd=REPO_ROOT, env=env,
                          capture_output=True, text=True, timeout=300, check=False)
  assert result.returncode == 0, result.stderr[-2000:]
  assert 'OpLibraryError:' in result.stdout, result.stdout
  assert str(pathlib.Path(tmp_path) / '_icp_ops.so') in result.stdout
  assert 'pip install --no-build-isolation -e .' in result.stdout


@pytest.mark.parametrize('dtype', [np.float64, np.float32])
def test_nearest_neighbours_are_exact(icp, dtype):
  # With two finite source points ICP aborts after its first search, so the residual is
  # q[nearest] - p for those points: a direct view of the kd-tree. The clouds have the size of
  # q, so each query starts from the leaf of the same-index target point (an arbitrary hint),
  # which exercises the climb; queries lie inside, between and far outside the clusters.
  from scipy.spatial import cKDTree  # pylint: disable=import-outside-toplevel
  rng = np.random.default_rng(7)
  n, batch = 3000, 150
  q = np.concatenate([rng.normal(c, s, size=(n // 5, 3)) for c, s in
                      ((0, 1), (5, 0.01), (-3, 0.3), (2, 2))] +
                     [np.repeat(rng.normal(size=(n // 50, 3)), 10, axis=0)])  # Duplicates.
  q = q.astype(dtype)
  tree = cKDTree(q.astype(np.float64))
  p = np.full((batch, n, 3), np.nan, dtype)
  slots = rng.integers(0, n, size=(batch, 2))
  queries = np.concatenate([rng.normal(0, 3, size=(batch, 1, 3)),
                            rng.uniform(-50, 50, size=(batch, 1, 3))], axis=1).astype(dtype)
  for b in range(batch):
    p[b, slots[b]] = queries[b]
  transform, residual = _run(icp, p, np.zeros((batch, 6), dtype), np.repeat(q[None], batch, 0))
  np.testing.assert_array_equal(transform, 0.0)
  found = np.stack([residual[b, slots[b]] for b in range(batch)]).reshape(-1, 3)
  distance, _ = tree.query(queries.reshape(-1, 3).astype(np.float64), k=1)
  rtol = 1e-12 if dtype == np.float64 else 1e-5
  np.testing.assert_allclose(np.linalg.norm(found.astype(np.float64), axis=1), distance,
                             rtol=rtol, atol=1e-6 if dtype == np.float32 else 0)
