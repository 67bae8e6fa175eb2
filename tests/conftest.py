"""Shared test fixtures and the rules of INTERFACES.md for optional resources.

Under CI=true a test that needs ../shared/data or a compiled op library FAILS when it is missing
(CI must never pass by skipping); elsewhere it skips with the reason. The shared data's location
comes from VID2DEPTH_SHARED_DATA (default: ../shared/data beside the repository).
"""

import faulthandler
import gc
import os
import pathlib
import shutil
import sys
import tempfile
import time

import pytest

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
SHARED_DATA = pathlib.Path(
    os.environ.get('VID2DEPTH_SHARED_DATA', REPO_ROOT.parent / 'shared' / 'data')).resolve()
FR3_NAME = 'tum_fr3_long_office_household_first16'
SEVEN_SCENES_NAME = '7scenes_redkitchen_frames000-199'
SEVEN_SCENES_INTRINSICS = '585,585,320,240'

# Keep TensorFlow quiet and single-process-friendly in tests.
os.environ.setdefault('TF_CPP_MIN_LOG_LEVEL', '2')
# TensorFlow's own convolution gradients by default: most tests train tiny models, where timing
# the alternatives (networks/conv_backward.py) costs more than it saves. tests/
# test_conv_backward.py, test_bench_train.py and the mirrored-step test of test_distribute.py
# run the timed plan. Its plans go to a temporary folder, not the user's ~/.cache
# (scripts/run_tests.py gives its shards one inside its own folder).
os.environ.setdefault('VID2DEPTH_CONV_BACKWARD', 'native')
os.environ.setdefault('VID2DEPTH_CACHE_DIR',
                      os.path.join(tempfile.gettempdir(), 'vid2depth_test_cache'))
# No graph optimisation (Grappler) in the suite's processes and the programs they start: its
# graphs run a few steps, where optimising mostly costs more than it saves (vid2depth_indoor/
# startup.py; README, Tests: a few per cent of the suite at most). tests/test_bench_train.py
# runs its program with it on, TensorFlow's default.
os.environ.setdefault('VID2DEPTH_GRAPH_OPTIMIZATION', 'off')

import tensorflow as tf  # pylint: disable=g-import-not-at-top,wrong-import-position

from vid2depth_indoor import startup  # pylint: disable=g-import-not-at-top,wrong-import-position

startup.configure_graph_optimization(tf)


def in_ci() -> bool:
  return os.environ.get('CI', '').lower() in ('1', 'true', 'yes')


def missing_resource(reason: str):
  """Fails under CI, skips elsewhere (INTERFACES.md, Tests)."""
  if in_ci():
    pytest.fail(f'CI=true and a required resource is missing: {reason}', pytrace=False)
  pytest.skip(reason)


def shared_sequence(name: str) -> pathlib.Path:
  path = SHARED_DATA / name
  if not (path / 'rgb.txt').exists():
    missing_resource(f'shared data {path} not found (set VID2DEPTH_SHARED_DATA)')
  return path


@pytest.fixture(scope='session')
def fr3_dir() -> pathlib.Path:
  """The first 16 frames of TUM fr3/long_office_household (read-only)."""
  return shared_sequence(FR3_NAME)


@pytest.fixture(scope='session')
def seven_scenes_dir() -> pathlib.Path:
  """200 hand-held 7-Scenes RedKitchen frames in TUM layout (read-only)."""
  return shared_sequence(SEVEN_SCENES_NAME)


def require_op_library(family: str):
  """Loads a native op library, or fails (CI) / skips (elsewhere) with the loader's reason."""
  from vid2depth_indoor.ops import OpLibraryError, load_op_library
  try:
    return load_op_library(family)
  except OpLibraryError as e:
    missing_resource(str(e))


@pytest.fixture(scope='module')
def module_tmp(tmp_path_factory):
  """mktemp(name) for module-scoped fixtures; the folders go when the module's tests end.

  A test's own tmp_path goes when it passes (pytest.ini: tmp_path_retention_policy = failed);
  without this, every module's checkpoints and SavedModels (hundreds of MB each) would stay on
  disk until the session ends, and the suite would need tens of GB of free disk.
  """
  made = []

  def mktemp(name: str) -> pathlib.Path:
    path = tmp_path_factory.mktemp(name)
    made.append(path)
    return path

  yield mktemp
  for path in made:
    shutil.rmtree(path, ignore_errors=True)


# ----------------------------------------------------------------------------------------------
# Synthetic data (gen_data/synthetic.py + gen_data), rendered once per test session.

SYNTHETIC_FIXTURE_SEED = 1  # any seed but vid2depth_indoor.config.SYNTHETIC_HELD_OUT_SEED
SYNTHETIC_FIXTURE_FRAMES = 30
SYNTHETIC_DATA_SIZE = (64, 32)  # (img_width, img_height) of synthetic_data_dir
SYNTHETIC_DATA_SAMPLE_EVERY = 2  # 30 frames -> 15 training frames -> 13 snippets


def _workers() -> int:
  # Forking is cheap but unsafe once TensorFlow runs in this process, and spawning costs
  # seconds; render in-process then.
  import sys  # pylint: disable=import-outside-toplevel
  return 1 if 'tensorflow' in sys.modules else 0


@pytest.fixture(scope='session')
def synthetic_sequence(tmp_path_factory) -> pathlib.Path:
  """A 30-frame synthetic sequence in the TUM RGB-D layout, 640x480, seed 1 (read-only).

  rgb/, depth/ (uint16, metres x 5000), rgb.txt, depth.txt, groundtruth.txt (100 Hz, camera to
  world), freiburg3 intrinsics; see gen_data/synthetic.py.
  """
  from gen_data import synthetic  # pylint: disable=import-outside-toplevel
  out = tmp_path_factory.mktemp('synthetic') / f'synthetic_seed{SYNTHETIC_FIXTURE_SEED}'
  synthetic.generate_sequence(str(out), num_frames=SYNTHETIC_FIXTURE_FRAMES,
                              seed=SYNTHETIC_FIXTURE_SEED, num_workers=_workers(), log=None)
  return out


@pytest.fixture(scope='session')
def synthetic_data_dir(synthetic_sequence, tmp_path_factory) -> pathlib.Path:
  """gen_data output of synthetic_sequence at 64x32, seq_length 3, sample_every 2 (read-only).

  13 snippets in train.txt (targets = frames 2, 4, ..., 26), 15 test frames in test.txt (the
  odd frames, with depth and pose); DataConfig(data_dir=..., img_width=64, img_height=32).
  """
  from gen_data import pipeline  # pylint: disable=import-outside-toplevel
  from gen_data.common import Reporter  # pylint: disable=import-outside-toplevel
  from vid2depth_indoor.config import GenDataConfig  # pylint: disable=import-outside-toplevel
  out = tmp_path_factory.mktemp('synthetic_data')
  width, height = SYNTHETIC_DATA_SIZE
  pipeline.generate(GenDataConfig(dataset_dir=str(synthetic_sequence), data_dir=str(out),
                                  img_width=width, img_height=height, seq_length=3,
                                  sample_every=SYNTHETIC_DATA_SAMPLE_EVERY, num_threads=1),
                    Reporter(quiet=True))
  return out


def _rss_mib() -> float:
  """This process's resident memory in MiB (Linux), 0 where /proc is absent."""
  try:
    with open('/proc/self/statm') as f:
      return int(f.read().split()[1]) * os.sysconf('SC_PAGE_SIZE') / 2**20
  except (OSError, ValueError, IndexError):
    return 0.0


_CLEANUP_GROWTH_MIB = 64.0
_rss_after_last_test = [0.0]


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_teardown(item, nextitem):
  """Frees a test's models and traced functions before the next test, when it made any.

  Every model here has vid2depth's 31.6 M depth parameters (126 MB, plus Adam's two moments and
  the traced graphs) even at 64x32; without a cleanup, Keras' global state and reference cycles
  kept them alive and one pytest process grew past 19 GB over the suite (OOM-killed on a 24 GiB
  machine). But a full collection costs 1-2 s once the suite's heap is large (800 s over 722
  tests), so it runs only after a test that grew this process by more than 64 MiB (building one
  model does) and where a module ends (its module-scoped fixtures are gone then).
  VID2DEPTH_TEST_RSS=<file> appends '<rss MiB> <cleaned 0/1> <clear_session s> <gc s>
  <test id>' after each test, and every thread's Python stack to <file>.stacks when a cleanup
  takes over 10 s.
  """
  yield  # The test's own fixtures are torn down first.
  rss = _rss_mib()
  module_ends = nextitem is None or nextitem.module is not item.module
  cleaned = module_ends or rss - _rss_after_last_test[0] > _CLEANUP_GROWTH_MIB
  log = os.environ.get('VID2DEPTH_TEST_RSS')
  stacks = None
  if log and cleaned:  # Where a cleanup that takes over 10 s waits: every thread's stack.
    stacks = open(log + '.stacks', 'a')  # pylint: disable=consider-using-with
    stacks.write(f'--- {item.nodeid}\n')
    stacks.flush()
    faulthandler.dump_traceback_later(10, file=stacks)
  tic = time.perf_counter()
  if cleaned and ('keras' in sys.modules or 'tensorflow' in sys.modules):
    import keras  # pylint: disable=import-outside-toplevel
    # Without its own gc.collect: the one below is the only full collection (a second one
    # cost 0.4-1.7 s each, 44 s over the 92 cleanups of a fresh-clone suite run).
    keras.backend.clear_session(free_memory=False)
  cleared = time.perf_counter()
  if cleaned:
    gc.collect()
    rss = _rss_mib()
  collected = time.perf_counter()
  if stacks:
    faulthandler.cancel_dump_traceback_later()
    stacks.close()
  _rss_after_last_test[0] = rss
  if log:
    with open(log, 'a') as f:
      f.write(f'{rss:.0f} {int(cleaned)} {cleared - tic:.2f} {collected - cleared:.2f} '
              f'{item.nodeid}\n')


_file_seconds = {}


def pytest_runtest_logreport(report):
  """VID2DEPTH_TEST_FILE_SECONDS=<file>: each test file's seconds (setup, call and teardown of
  its tests, module fixtures included) are written there when the session ends, as
  '<seconds> <file>' lines (the format of tests/file_seconds.txt; scripts/run_tests.py sets it
  per shard and merges them)."""
  if os.environ.get('VID2DEPTH_TEST_FILE_SECONDS'):
    path = report.nodeid.split('::', 1)[0]
    _file_seconds[path] = _file_seconds.get(path, 0.0) + report.duration


def pytest_sessionfinish(session, exitstatus):  # pylint: disable=unused-argument
  out = os.environ.get('VID2DEPTH_TEST_FILE_SECONDS')
  if out and _file_seconds:
    with open(out, 'w') as f:
      f.writelines(f'{seconds:.1f} {path}\n' for path, seconds in sorted(_file_seconds.items()))


def startup_line(program: str, pixels) -> str:
  """The start-up line a program run from this test process prints (vid2depth_indoor/cpu_path),
  for images of `pixels` (H x W): every program's stdout has it before TensorFlow loads."""
  from vid2depth_indoor import cpu_path  # pylint: disable=import-outside-toplevel
  return cpu_path.decide(cpu_path.cpu_flags(), os.environ, gpu=cpu_path.gpu_present(),
                         pixels=pixels).line(program)
