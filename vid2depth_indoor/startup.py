"""Importing TensorFlow without the optional packages that Keras loads and these programs never use.

`import tensorflow` imports Keras, and Keras 3 imports matplotlib.pyplot (for its image-gallery
plot) and scipy.signal and scipy.io (for its audio datasets) whenever they are installed: with
the `charts` or `test` extra, or any scientific Python environment. Neither is used by these
programs through Keras. Measured on the AVX2-only EPYC (2 cores, TensorFlow 2.22, Keras 3.16,
README, Set-up): `import tensorflow` took 10.1 s with both installed and 6.8 s with them hidden.

`import_tensorflow()` imports TensorFlow and Keras with scipy and matplotlib hidden from the
import system while they load (Keras then keeps its own "not installed" fallbacks), and then
un-hides them: this process can still import both later (the learning-curve picture imports
matplotlib when it draws). A package already imported before the call is left alone. Programs
call it right after `cpu_path.choose()`; library users who import TensorFlow themselves are not
affected.

TensorFlow's C++ libraries print notices to the process's stderr while they load, before any
logging set-up can filter them (TF_CPP_MIN_LOG_LEVEL does not hide the first two): absl's
"All log messages before absl::InitializeLog() ..." warning, "oneDNN custom operations are on"
(twice, wherever oneDNN is on: TensorFlow's default on AVX-512 VNNI/BF16 and AMX CPUs, and the
start-up line's choice at 320x192 on AVX2 ones) and cpu_feature_guard's "This TensorFlow binary
is optimized ..." with its "To enable ..." line. They broke the programs' one-line errors on
those CPUs, and the start-up line already says what oneDNN does. `import_tensorflow()` reads the
stderr of the import (file descriptor 2, through a temporary file) and passes on every other
line (`tensorflow_notice`).

It also applies VID2DEPTH_GRAPH_OPTIMIZATION (`configure_graph_optimization`): 'off' turns
TensorFlow's graph optimiser (Grappler) off for this process. That only pays for short-lived
graphs, which is what the test suite runs: a train step at 64x32 then took 3.6 s instead of
8.2-9.9 s for its first call, and its later steps were no slower (README, Start-up). A long run
wants it on, the default.
"""

from __future__ import annotations

import contextlib
import importlib.abc
import os
import re
import sys
import tempfile
from typing import Iterator, Mapping, Sequence

GRAPH_OPTIMIZATION_ENV = 'VID2DEPTH_GRAPH_OPTIMIZATION'
GRAPH_OPTIMIZATION_CHOICES = ('on', 'off')

# Top-level packages that Keras imports only for features these programs do not use.
HIDDEN = ('scipy', 'matplotlib')

# The lines TensorFlow's libraries print while they load that say nothing the start-up line
# does not (see the module docstring); every other line of the import's stderr is passed on.
_NOTICE = re.compile(
    r'^(WARNING: All log messages before absl::InitializeLog\(\) is called are written to STDERR'
    r'|I\d{4} [0-9:.]+ +\d+ (port|cpu_feature_guard)\.cc:\d+\] '
    r'(oneDNN custom operations are on|This TensorFlow binary is optimized)'
    r'|To enable the following instructions: .* rebuild TensorFlow with the appropriate '
    r'compiler flags\.)')


def tensorflow_notice(line: str) -> bool:
  """True for a line of TensorFlow's load-time notices that import_tensorflow() drops."""
  return bool(_NOTICE.match(line))


@contextlib.contextmanager
def _stderr_without_notices() -> Iterator[None]:
  """Sends file descriptor 2 to a temporary file meanwhile; then writes back all but notices."""
  sys.stderr.flush()
  saved = os.dup(2)
  with tempfile.TemporaryFile() as captured:
    os.dup2(captured.fileno(), 2)
    try:
      yield
    finally:
      sys.stderr.flush()
      os.dup2(saved, 2)
      os.close(saved)
      captured.seek(0)
      text = captured.read().decode('utf-8', errors='replace')
      kept = [line for line in text.splitlines(keepends=True)
              if not tensorflow_notice(line.rstrip('\n'))]
      if kept:
        sys.stderr.write(''.join(kept))
        sys.stderr.flush()


class _Hide(importlib.abc.MetaPathFinder):
  """A finder that refuses the given top-level packages and everything under them."""

  def __init__(self, names: Sequence[str]):
    self.names = frozenset(names)

  def find_spec(self, fullname, path=None, target=None):  # pylint: disable=unused-argument
    if fullname.partition('.')[0] in self.names:
      raise ModuleNotFoundError(f'{fullname} hidden while TensorFlow loads', name=fullname)
    return None


def import_tensorflow(hidden: Sequence[str] = HIDDEN):
  """Imports and returns tensorflow (and keras) with `hidden` packages out of sight meanwhile.

  Packages of `hidden` that are already imported stay as they are; so does a TensorFlow that is
  already imported.
  """
  if 'tensorflow' in sys.modules:
    return sys.modules['tensorflow']
  finder = _Hide([name for name in hidden if name not in sys.modules])
  sys.meta_path.insert(0, finder)
  try:
    with _stderr_without_notices():
      import tensorflow  # pylint: disable=import-outside-toplevel
      import keras  # pylint: disable=import-outside-toplevel,unused-import
  finally:
    sys.meta_path.remove(finder)
  configure_graph_optimization(tensorflow)
  return tensorflow


def configure_graph_optimization(tf, environ: Mapping[str, str] = os.environ) -> str:
  """Applies VID2DEPTH_GRAPH_OPTIMIZATION ('on', the default, or 'off') to `tf`; returns it.

  Call it before the first tf.function runs. 'off' disables Grappler's meta optimiser
  (tf.config.optimizer's disable_meta_optimizer); 'on' leaves TensorFlow's setting alone.

  Raises:
    SystemExit: a one-line error for any other value.
  """
  value = environ.get(GRAPH_OPTIMIZATION_ENV, 'on').strip().lower() or 'on'
  if value not in GRAPH_OPTIMIZATION_CHOICES:
    raise SystemExit(f'error: {GRAPH_OPTIMIZATION_ENV}={environ[GRAPH_OPTIMIZATION_ENV]!r}: '
                     f'expected on or off (off: no graph optimisation, for short runs)')
  if value == 'off':
    tf.config.optimizer.set_experimental_options({'disable_meta_optimizer': True})
  return value
