"""One training per checkpoint directory: a lock held for the whole run.

Two train.py processes writing into one --checkpoint_dir would interleave their checkpoints,
config.json, best/ and validation history. `DirectoryLock` takes an exclusive `fcntl.flock` on
`<checkpoint_dir>/train.lock` and writes the holder (process id, host, start time) into it; a
second process finds the lock taken and stops with one line naming the holder.

The kernel drops a flock when its process ends, however it ends (kill -9 included), so a lock
file left behind by a crashed holder is stale by construction: the next run locks it at once
and says whose it was. release() deletes the file while still holding the lock; acquire()
checks that the file it locked is still the one at the path (not one deleted meanwhile by a
releasing holder), so two processes never both hold it. A filesystem without flock (some
network mounts) cannot be locked: acquire() then returns without a lock and says so.

Within one process the lock nests: train.py takes it before TensorFlow loads (so a second
training stops within a second), and train_lib.train() (which library users call directly)
then finds it held by its own process and leaves it to the outer holder.

No TensorFlow here: the lock is taken before the model is built.
"""

from __future__ import annotations

import contextlib
import datetime
import errno
import fcntl
import os
import socket
import time
from typing import Callable, Optional

LOCK_FILENAME = 'train.lock'

LogFn = Callable[[str], None]

# The locks this process holds: lock file path (resolved) -> its holder.
_HELD: dict = {}


class LockError(RuntimeError):
  """The directory is locked by another process, or its lock file cannot be written (the
  message says which, naming the holder's process id)."""


def _holder_text() -> str:
  started = datetime.datetime.now().astimezone().isoformat(timespec='seconds')
  return f'pid {os.getpid()}\nhost {socket.gethostname()}\nstarted {started}\n'


def parse_holder(text: str) -> dict:
  """{'pid': ..., 'host': ..., 'started': ...} of a lock file's text (missing keys absent)."""
  holder = {}
  for line in text.splitlines():
    key, _, value = line.partition(' ')
    if key in ('pid', 'host', 'started') and value.strip():
      holder[key] = value.strip()
  return holder


def describe_holder(holder: dict) -> str:
  """'process 1234 on host-a, started 2026-01-01T10:00:00+00:00' (what is known of it)."""
  text = f'process {holder["pid"]}' if 'pid' in holder else 'another process'
  if 'host' in holder:
    text += f' on {holder["host"]}'
  if 'started' in holder:
    text += f', started {holder["started"]}'
  return text


def _read(fd: int) -> str:
  os.lseek(fd, 0, os.SEEK_SET)
  return os.read(fd, 4096).decode('utf-8', errors='replace')


class DirectoryLock:
  """An exclusive lock on a folder for one process's run (see the module docstring).

  Use as a context manager, or acquire() and release() (release() is idempotent).
  """

  def __init__(self, directory: str, what: str = '--checkpoint_dir',
               log: Optional[LogFn] = None):
    self.directory = directory
    self.path = os.path.join(directory, LOCK_FILENAME)
    self.what = what
    self._log = log or (lambda _: None)
    self._fd: Optional[int] = None
    self._nested = False  # Inside another DirectoryLock of this process on the same folder.
    self._unlockable = False  # Taken on a filesystem without flock: no lock, only the warning.

  @property
  def held(self) -> bool:
    return self._fd is not None or self._nested or self._unlockable

  def _key(self) -> str:
    return os.path.realpath(self.path)

  def acquire(self) -> 'DirectoryLock':
    """Takes the lock now, or raises LockError naming the holder (never waits). Where this
    process holds it already (another DirectoryLock of the same folder), nests in it."""
    if self.held:
      return self
    if self._key() in _HELD:
      self._nested = True
      return self
    while True:
      try:
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
      except OSError as e:
        raise LockError(f'{self.what}={self.directory}: cannot create its lock file '
                        f'{self.path} ({e.strerror or e}); check the folder\'s permissions') from None
      try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
      except BlockingIOError:
        holder = self._holder_of_locked(fd)
        os.close(fd)
        raise LockError(
            f'{self.what}={self.directory} is in use by another training ('
            f'{describe_holder(holder)}); wait for it to finish or stop it, or use another '
            f'{self.what}') from None
      except OSError as e:
        os.close(fd)
        if e.errno in (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL):
          self._log(f'warning: {self.directory} cannot be locked ({e.strerror}); make sure no '
                    f'other training writes into this {self.what}')
          self._unlockable = True
          _HELD[self._key()] = self
          return self
        raise LockError(f'{self.what}={self.directory}: cannot lock {self.path} '
                        f'({e.strerror or e})') from None
      if self._is_current(fd):
        break
      os.close(fd)  # A holder released (deleted) the file between our open and flock: again.
    left = parse_holder(_read(fd))
    if left:
      self._log(f'note: {self.path} was left by {describe_holder(left)}, which has stopped '
                '(its lock went with it); taking it over')
    os.ftruncate(fd, 0)
    os.lseek(fd, 0, os.SEEK_SET)
    os.write(fd, _holder_text().encode('utf-8'))
    self._fd = fd
    _HELD[self._key()] = self
    return self

  def _is_current(self, fd: int) -> bool:
    try:
      on_disk = os.stat(self.path)
    except FileNotFoundError:
      return False
    mine = os.fstat(fd)
    return (on_disk.st_dev, on_disk.st_ino) == (mine.st_dev, mine.st_ino)

  @staticmethod
  def _holder_of_locked(fd: int) -> dict:
    """The holder written into a locked file; it writes it just after locking, so an empty
    file is read again for up to a second."""
    deadline = time.monotonic() + 1.0
    while True:
      holder = parse_holder(_read(fd))
      if 'pid' in holder or time.monotonic() > deadline:
        return holder
      time.sleep(0.05)

  def release(self) -> None:
    """Deletes the lock file and drops the lock (nothing if not held)."""
    if self._nested:
      self._nested = False
      return
    self._unlockable = False
    if _HELD.get(self._key()) is self:
      del _HELD[self._key()]
    fd, self._fd = self._fd, None
    if fd is None:
      return
    with contextlib.suppress(OSError):
      os.remove(self.path)
    os.close(fd)  # Closing the last descriptor drops the flock.

  def __enter__(self) -> 'DirectoryLock':
    return self.acquire()

  def __exit__(self, *exc) -> None:
    self.release()
