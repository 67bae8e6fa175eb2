"""scripts/run_tests.py: the shard split, the combined exit code and the runner end to end."""

import importlib.util
import os
import subprocess
import sys

import pytest

from tests.conftest import REPO_ROOT

_spec = importlib.util.spec_from_file_location('run_tests_under_test',
                                               REPO_ROOT / 'scripts' / 'run_tests.py')
run_tests = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(run_tests)


def test_split_balances_by_seconds_and_keeps_every_file_once():
  seconds = {'a': 100, 'b': 60, 'c': 50, 'd': 10}
  shards = run_tests.split(['a', 'b', 'c', 'd', 'e'], seconds, 2)
  # Longest first: a -> 1; b -> 2; c -> 2 (60 < 100); d -> 1 (100 < 110); e (5) -> 1 (110 = 110,
  # the first of the least).
  assert shards == [['a', 'd', 'e'], ['b', 'c']]
  assert run_tests.split(['a'], seconds, 3) == [['a']]  # no empty shards


def test_chunks_cut_a_shard_into_runs_of_at_most_the_limit_in_order():
  seconds = {'a': 100, 'b': 250, 'c': 400, 'd': 10}
  assert run_tests.chunks(['a', 'b', 'c', 'd', 'e'], seconds, 300) == [
      ['a'], ['b'], ['c'], ['d', 'e']]  # c alone is over the limit: a run of its own
  assert run_tests.chunks(['a', 'd', 'e'], seconds, 300) == [['a', 'd', 'e']]
  assert run_tests.chunks([], seconds, 300) == []


def test_every_test_file_is_split_and_the_seconds_file_names_real_files():
  files = run_tests.test_files()
  assert 'tests/test_run_tests.py' in files and len(files) > 40
  shards = run_tests.split(files, run_tests.read_seconds(), 2)
  assert sorted(f for s in shards for f in s) == files
  stale = set(run_tests.read_seconds()) - set(files)
  assert not stale, f'tests/file_seconds.txt names files that do not exist: {sorted(stale)}'


@pytest.mark.parametrize('codes, expected', [
    ([0, 0], 0), ([0, 5], 0), ([5, 5], 5), ([1, 0], 1), ([5, 2], 2), ([0, 1, 2], 1)])
def test_combined_exit_code(codes, expected):
  assert run_tests.combined_exit_code(codes) == expected


def test_names_tests(tmp_path):
  os.chdir(REPO_ROOT)
  assert run_tests.names_tests(['tests/test_run_tests.py::test_names_tests'])
  assert run_tests.names_tests(['-q', 'tests'])
  assert not run_tests.names_tests(['-q', '-k', 'geometry', '-x'])


def test_runner_end_to_end_fails_when_no_shard_collects_a_test(tmp_path):
  # One pytest process a shard: each process collects the whole suite (TensorFlow imports
  # included); the cut into processes has its own test above.
  env = dict(os.environ, VID2DEPTH_TEST_SHARDS='2', TMPDIR=str(tmp_path),
             VID2DEPTH_TEST_CHUNK_SECONDS='1e9')
  seconds = tmp_path / 'seconds.txt'
  result = subprocess.run([sys.executable, 'scripts/run_tests.py', '-q', '-k',
                           'test_combined_exit_code', '-p', 'no:cacheprovider'],
                          cwd=REPO_ROOT, env=dict(env, VID2DEPTH_TEST_SECONDS_OUT=str(seconds)),
                          capture_output=True, text=True, timeout=300)
  assert result.returncode == 0, result.stdout[-3000:]
  assert 'shard exit codes [' in result.stdout and '-> 0' in result.stdout
  assert '[1/2] ' in result.stdout and '[2/2] ' in result.stdout
  # The measured seconds: only the file whose tests ran, in tests/file_seconds.txt's format.
  measured = run_tests.read_seconds(str(seconds))
  assert list(measured) == ['tests/test_run_tests.py'] and measured['tests/test_run_tests.py'] >= 0
  assert 'slowest files: tests/test_run_tests.py ' in result.stdout
  assert sum('s measured, ' in line for line in result.stdout.splitlines()) == 2
  none = subprocess.run([sys.executable, 'scripts/run_tests.py', '-q', '-k', 'no_such_test_xyz',
                         '-p', 'no:cacheprovider'], cwd=REPO_ROOT, env=env,
                        capture_output=True, text=True, timeout=300)
  assert none.returncode == 5, none.stdout[-3000:]
  # Neither run failed a test: neither leaves its temporary folder behind.
  assert not list(tmp_path.glob(run_tests.TMP_PREFIX + '*'))


def test_stale_folders_are_those_whose_runner_is_gone(tmp_path):
  live = tmp_path / (run_tests.TMP_PREFIX + 'live')
  dead = tmp_path / (run_tests.TMP_PREFIX + 'dead')
  old = tmp_path / (run_tests.TMP_PREFIX + 'old_without_pid')
  new = tmp_path / (run_tests.TMP_PREFIX + 'new_without_pid')
  other = tmp_path / 'not_ours'
  for d in (live, dead, old, new, other):
    d.mkdir()
  (live / run_tests.OWNER_FILE).write_text(str(os.getpid()))
  child = subprocess.Popen([sys.executable, '-c', 'pass'])
  child.wait()  # A pid that has just ended (and was reaped).
  (dead / run_tests.OWNER_FILE).write_text(str(child.pid))
  two_days_ago = __import__('time').time() - 2 * 86400
  os.utime(old, (two_days_ago, two_days_ago))
  (other / run_tests.OWNER_FILE).write_text(str(child.pid))
  assert run_tests.stale_folders(str(tmp_path)) == [str(dead), str(old)]


def test_runner_refuses_in_one_line_without_the_free_disk_it_needs(tmp_path):
  stale = tmp_path / (run_tests.TMP_PREFIX + 'stale')
  stale.mkdir()
  (stale / run_tests.OWNER_FILE).write_text('999999999')  # above Linux's pid_max: never alive
  env = dict(os.environ, VID2DEPTH_TEST_SHARDS='2', TMPDIR=str(tmp_path),
             VID2DEPTH_TEST_MIN_FREE_GIB='1e9')
  result = subprocess.run([sys.executable, 'scripts/run_tests.py', '-q', '-k', 'nothing'],
                          cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=120)
  assert result.returncode == 1
  assert f'removing {stale}' in result.stdout and not stale.exists()
  lines = result.stderr.strip().splitlines()
  assert len(lines) == 1 and 'GiB free' in lines[0] and 'TMPDIR' in lines[0], result.stderr
  assert str(tmp_path) in lines[0]
  assert not list(tmp_path.glob(run_tests.TMP_PREFIX + '*'))  # nothing started


def test_module_tmp_folders_go_when_their_module_ends(tmp_path):
  """A module's fixture folders are gone once its tests end; a failed test's tmp_path stays."""
  module = tmp_path / 'test_tmp_cleanup_probe.py'
  module.write_text(
      'import pytest\n'
      'PATHS = []\n'
      '@pytest.fixture(scope="module")\n'
      'def big(module_tmp):\n'
      '  p = module_tmp("big")\n'
      '  (p / "f").write_bytes(b"x" * 1000)\n'
      '  PATHS.append(p)\n'
      '  return p\n'
      'def test_uses(big, tmp_path):\n'
      '  (tmp_path / "passing").write_text("x")\n'
      '  assert (big / "f").exists()\n'
      'def test_fails(tmp_path):\n'
      '  (tmp_path / "failing").write_text("x")\n'
      '  assert False\n')
  (tmp_path / 'conftest.py').write_text(
      f'import sys\nsys.path.insert(0, {str(REPO_ROOT)!r})\nfrom tests.conftest import module_tmp\n')
  base = tmp_path / 'base'
  result = subprocess.run([sys.executable, '-m', 'pytest', '-q', '-p', 'no:cacheprovider',
                           '-c', str(REPO_ROOT / 'pytest.ini'), f'--basetemp={base}',
                           '--rootdir', str(tmp_path), str(module)],
                          cwd=tmp_path, capture_output=True, text=True, timeout=120)
  assert '1 failed, 1 passed' in result.stdout, result.stdout[-2000:]
  left = sorted(p.name for p in base.rglob('*') if p.is_file())
  assert left == ['failing'], left
