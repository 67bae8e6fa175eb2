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


def test_runner_end_to_end_fails_when_no_shard_collects_a_test():
  env = dict(os.environ, VID2DEPTH_TEST_SHARDS='2')
  result = subprocess.run([sys.executable, 'scripts/run_tests.py', '-q', '-k',
                           'test_combined_exit_code', '-p', 'no:cacheprovider'],
                          cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=300)
  assert result.returncode == 0, result.stdout[-3000:]
  assert 'shard exit codes [' in result.stdout and '-> 0' in result.stdout
  assert '[1/2] ' in result.stdout and '[2/2] ' in result.stdout
  none = subprocess.run([sys.executable, 'scripts/run_tests.py', '-q', '-k', 'no_such_test_xyz',
                         '-p', 'no:cacheprovider'], cwd=REPO_ROOT, env=env,
                        capture_output=True, text=True, timeout=300)
  assert none.returncode == 5, none.stdout[-3000:]
