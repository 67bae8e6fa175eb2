"""Runs the test suite as N pytest processes side by side (scripts/test.sh calls it).

Much of the suite is single-threaded Python (tracing the train step builds 17,600 graph ops;
programs start as subprocesses), so one pytest process leaves a core idle. Here the test files
are split into N shards balanced by their measured seconds (tests/file_seconds.txt; a file not
listed there counts as DEFAULT_SECONDS) and each shard runs in its own pytest process with its
own --basetemp, as a few pytest processes one after the other (at most CHUNK_SECONDS planned
each: a process's memory grows over its tests, and two shards of one process each reached 10 and
6.6 GiB, past a 24 GiB machine's room). Every output line is prefixed with its shard; the summary
names each shard's exit code. No pytest plugin is needed.

  scripts/test.sh [pytest args]           # shards: VID2DEPTH_TEST_SHARDS (default: 2 on a
                                          # machine with 2+ cores, else 1)

Arguments naming test files or folders run as one plain pytest process (no sharding), as do
VID2DEPTH_TEST_SHARDS=1 runs. At the end each shard's measured seconds are printed beside its
planned ones; VID2DEPTH_TEST_SECONDS_OUT=<file> also writes every file's measured seconds there
(copy it over tests/file_seconds.txt to rebalance). Exit code: the first non-zero code of a shard that failed; a shard
that collected nothing (code 5) fails only when every shard collected nothing.

Disk: the suite's checkpoints and SavedModels go under one temporary folder (TMPDIR, default
/tmp). A passing test's folder goes when it ends and a module's fixtures' when the module ends
(tests/conftest.py); the folder itself goes when the run ends, except the folders of failed tests
when a shard failed (their paths are in the failure report). Folders left by earlier runs whose
runner is gone are removed first, and a run refuses to start, in one line, with less free disk
than MIN_FREE_GIB there (measured peak: see README, Tests).
"""

from __future__ import annotations

import glob
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from typing import Dict, List, Sequence

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SECONDS_FILE = os.path.join(ROOT, 'tests', 'file_seconds.txt')
DEFAULT_SECONDS = 5.0
NO_TESTS = 5
# Planned seconds of one pytest process of a shard (run_tests.chunks).
CHUNK_SECONDS = float(os.environ.get("VID2DEPTH_TEST_CHUNK_SECONDS", "300"))
TMP_PREFIX = 'vid2depth_tests_'
OWNER_FILE = 'runner.pid'
MIN_FREE_GIB = float(os.environ.get('VID2DEPTH_TEST_MIN_FREE_GIB', '6'))


def test_files(root: str = ROOT) -> List[str]:
  """Every pytest file under tests/, relative to root, sorted."""
  files = glob.glob(os.path.join(root, 'tests', '**', 'test_*.py'), recursive=True)
  return sorted(os.path.relpath(f, root) for f in files)


def read_seconds(path: str = SECONDS_FILE) -> Dict[str, float]:
  """'<seconds> <file>' lines ('#' comments allowed); an unreadable file gives {}."""
  seconds = {}
  try:
    with open(path) as f:
      for line in f:
        parts = line.split('#', 1)[0].split()
        if len(parts) == 2:
          seconds[parts[1]] = float(parts[0])
  except (OSError, ValueError):
    return {}
  return seconds


def split(files: Sequence[str], seconds: Dict[str, float], shards: int) -> List[List[str]]:
  """Greedy longest-first: each file goes to the shard with the least time so far."""
  bins = [[] for _ in range(shards)]
  totals = [0.0] * shards
  for f in sorted(files, key=lambda f: (-seconds.get(f, DEFAULT_SECONDS), f)):
    i = totals.index(min(totals))
    bins[i].append(f)
    totals[i] += seconds.get(f, DEFAULT_SECONDS)
  return [sorted(b) for b in bins if b]


def chunks(files: Sequence[str], seconds: Dict[str, float],
           limit: float) -> List[List[str]]:
  """A shard's files, in order, cut into runs of at most `limit` planned seconds (a longer file
  is a run of its own): each run is one pytest process, so the memory a process gathers over
  its tests (TensorFlow keeps traced graphs and allocator pools) goes back between runs."""
  runs, total = [], 0.0
  for f in files:
    cost = seconds.get(f, DEFAULT_SECONDS)
    if not runs or total + cost > limit:
      runs.append([])
      total = 0.0
    runs[-1].append(f)
    total += cost
  return runs


def combined_exit_code(codes: Sequence[int]) -> int:
  failed = [c for c in codes if c not in (0, NO_TESTS)]
  if failed:
    return failed[0]
  return NO_TESTS if all(c == NO_TESTS for c in codes) else 0


def names_tests(args: Sequence[str]) -> bool:
  """Whether pytest's arguments select files or folders (then they run unsharded)."""
  return any(not a.startswith('-') and os.path.exists(a.split('::', 1)[0]) for a in args)


def default_shards() -> int:
  value = os.environ.get('VID2DEPTH_TEST_SHARDS', '')
  if value:
    try:
      return max(1, int(value))
    except ValueError:
      sys.exit(f'error: VID2DEPTH_TEST_SHARDS={value!r} is not a number of processes')
  return 2 if (os.cpu_count() or 1) >= 2 else 1


def _alive(pid: int) -> bool:
  try:
    os.kill(pid, 0)
  except ProcessLookupError:
    return False
  except PermissionError:
    return True
  return True


def stale_folders(root: str) -> List[str]:
  """Earlier runs' temporary folders under root whose runner process is gone.

  A folder counts as stale when its runner.pid names no live process, or when it has no
  runner.pid (runs before this file existed) and was last changed over a day ago.
  """
  stale = []
  for path in sorted(glob.glob(os.path.join(root, TMP_PREFIX + '*'))):
    owner = os.path.join(path, OWNER_FILE)
    try:
      with open(owner) as f:
        pid = int(f.read().strip())
      if not _alive(pid):
        stale.append(path)
    except (OSError, ValueError):
      try:
        if time.time() - os.path.getmtime(path) > 86400:
          stale.append(path)
      except OSError:
        pass
  return stale


def free_gib(path: str) -> float:
  return shutil.disk_usage(path).free / 2**30


def _pump(stream, prefix: str, lock: threading.Lock) -> None:
  for line in iter(stream.readline, ''):
    with lock:
      sys.stdout.write(prefix + line)
      sys.stdout.flush()


def report_seconds(plan: Sequence[Sequence[str]], shard_files: Sequence[str], out: str) -> None:
  """Prints each shard's measured seconds against its planned ones and the slowest files;
  with `out`, writes every measured file's seconds there (tests/file_seconds.txt's format)."""
  planned = read_seconds()
  measured = {}
  for path in shard_files:
    measured.update(read_seconds(path))
  if not measured:
    return
  for i, files in enumerate(plan, 1):
    print(f'scripts/test.sh: shard {i}: {sum(measured.get(f, 0.0) for f in files):.0f} s measured,'
          f' {sum(planned.get(f, DEFAULT_SECONDS) for f in files):.0f} s planned', flush=True)
  slowest = sorted(measured.items(), key=lambda kv: -kv[1])[:5]
  print('scripts/test.sh: slowest files: ' + ', '.join(f'{f} {s:.0f} s' for f, s in slowest),
        flush=True)
  if out:
    with open(out, 'w') as f:
      f.writelines(f'{s:.0f} {name}\n' for name, s in sorted(measured.items()))
    print(f'scripts/test.sh: per-file seconds written to {out}', flush=True)


def main(argv: Sequence[str]) -> int:
  args = list(argv)
  shards = default_shards()
  if shards == 1 or names_tests(args):
    return subprocess.call([sys.executable, '-m', 'pytest', *args], cwd=ROOT)
  plan = split(test_files(), read_seconds(), shards)
  root = tempfile.gettempdir()
  for path in stale_folders(root):
    print(f'scripts/test.sh: removing {path}, left by an earlier run that has ended', flush=True)
    shutil.rmtree(path, ignore_errors=True)
  free = free_gib(root)
  if free < MIN_FREE_GIB:
    print(f'scripts/test.sh: error: {root} has {free:.1f} GiB free and the suite needs about '
          f'{MIN_FREE_GIB:g} GiB there at its peak; free disk space or point TMPDIR at a disk '
          'with room', file=sys.stderr, flush=True)
    return 1
  tmp = tempfile.mkdtemp(prefix=TMP_PREFIX)
  with open(os.path.join(tmp, OWNER_FILE), 'w') as f:
    f.write(str(os.getpid()))
  lock = threading.Lock()
  seconds = read_seconds()
  procs, threads, codes = {}, [], {}
  started = time.time()
  print(f'scripts/test.sh: {len(plan)} pytest processes side by side '
        f'(VID2DEPTH_TEST_SHARDS=1 for one); temporary files under {tmp}', flush=True)
  seconds_files = []

  def run_shard(i: int, files: Sequence[str]) -> None:
    """The shard's runs one after the other; codes[i]: the combined code of its runs."""
    shard_codes = []
    for j, run in enumerate(chunks(files, seconds, CHUNK_SECONDS), 1):
      command = [sys.executable, '-u', '-m', 'pytest', *args,
                 f'--basetemp={os.path.join(tmp, f"shard{i}_{j}")}', *run]
      seconds_files.append(os.path.join(tmp, f'seconds{i}_{j}.txt'))
      # The shards share one conv_backward plan cache, removed with the folder.
      env = dict(os.environ, VID2DEPTH_CACHE_DIR=os.environ.get('VID2DEPTH_CACHE_DIR')
                 or os.path.join(tmp, 'cache'), VID2DEPTH_TEST_FILE_SECONDS=seconds_files[-1])
      proc = subprocess.Popen(command, cwd=ROOT, stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True, bufsize=1, env=env)
      procs[i] = proc
      _pump(proc.stdout, f'[{i}/{len(plan)}] ', lock)
      shard_codes.append(proc.wait())
    codes[i] = combined_exit_code(shard_codes)

  for i, files in enumerate(plan, 1):
    thread = threading.Thread(target=run_shard, args=(i, files), daemon=True)
    thread.start()
    threads.append(thread)
  try:
    for thread in threads:
      while thread.is_alive():
        thread.join(0.5)
  except KeyboardInterrupt:
    for proc in procs.values():
      proc.terminate()
    raise
  shard_codes = [codes.get(i, 1) for i in range(1, len(plan) + 1)]
  code = combined_exit_code(shard_codes)
  print(f'scripts/test.sh: shard exit codes {shard_codes} -> {code}, '
        f'{time.time() - started:.0f} s wall', flush=True)
  report_seconds(plan, seconds_files, os.environ.get('VID2DEPTH_TEST_SECONDS_OUT', ''))
  if code in (0, NO_TESTS):  # Nothing failed: nothing to look at.
    shutil.rmtree(tmp, ignore_errors=True)
  else:  # Only failed tests' folders are left; the next run removes them (stale_folders).
    print(f'scripts/test.sh: the failed tests\' folders stay under {tmp} until the next run',
          flush=True)
  return code


if __name__ == '__main__':
  sys.exit(main(sys.argv[1:]))
