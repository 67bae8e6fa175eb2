"""Finds and loads the project's native TensorFlow op libraries, with one clear error.

Each op family (`icp`, `filters`) is one shared library `_<name>_ops.so` in this folder, built
by `setup.py` against the TensorFlow that is installed (`pip install --no-build-isolation -e .`,
which the README's commands run). The build writes the TensorFlow version into the library as
the marker string `VID2DEPTH_TF_VERSION=<version>`; a library built against another TensorFlow
is refused before it is loaded (a mismatched ABI crashes rather than fails). Set
`VID2DEPTH_OPS_DIR` to load the libraries from another folder. Nothing falls back silently.
"""

from __future__ import annotations

import json
import os
import re
from typing import Optional

OPS_DIR = os.path.dirname(os.path.abspath(__file__))
VERSION_MARKER = b'VID2DEPTH_TF_VERSION='
BUILD_STATUS_FILE = '_build_status.json'
REBUILD_HINT = ('rebuild it with `scripts/test.sh --collect-only -q` (or '
                '`.venv/bin/pip install --no-build-isolation -e .`) from the repository root')


class OpLibraryError(ImportError):
  """A native op library is missing, stale, or could not be built (the message says how to fix)."""


def library_path(name: str) -> str:
  directory = os.environ.get('VID2DEPTH_OPS_DIR') or OPS_DIR
  return os.path.join(directory, f'_{name}_ops.so')


def recorded_tf_version(path: str) -> Optional[str]:
  """The TensorFlow version a library was built against (from its marker string), or None."""
  with open(path, 'rb') as f:
    data = f.read()
  match = re.search(re.escape(VERSION_MARKER) + rb'([0-9A-Za-z.\-+]+)', data)
  return match.group(1).decode() if match else None


def _build_failure(name: str) -> Optional[str]:
  path = os.path.join(OPS_DIR, BUILD_STATUS_FILE)
  try:
    with open(path) as f:
      status = json.load(f)
  except (OSError, ValueError):
    return None
  entry = status.get(name) or {}
  return None if entry.get('ok') else entry.get('error')


def load_op_library(name: str):
  """Loads `_<name>_ops.so` with tf.load_op_library after checking it matches tf.__version__.

  Raises:
    OpLibraryError: the library is missing (never built, or its build failed, e.g. because no
      C++ compiler is installed), was built against another TensorFlow, or fails to load.
  """
  import tensorflow as tf  # Deferred: gen_data imports nothing that pulls TensorFlow in.

  path = library_path(name)
  if not os.path.exists(path):
    failure = _build_failure(name)
    if failure:
      raise OpLibraryError(
          f'the {name} op library was not built: {failure}. Install a C++ compiler (g++) if '
          f'that is what is missing, then {REBUILD_HINT}.')
    raise OpLibraryError(f'the {name} op library is missing ({path}); {REBUILD_HINT}.')
  built_for = recorded_tf_version(path)
  if built_for != tf.__version__:
    raise OpLibraryError(
        f'{path} was built against TensorFlow {built_for or "(unknown)"} but TensorFlow '
        f'{tf.__version__} is installed; {REBUILD_HINT}.')
  try:
    return tf.load_op_library(path)
  except (tf.errors.NotFoundError, OSError) as e:
    raise OpLibraryError(f'{path} could not be loaded ({e}); {REBUILD_HINT}.') from e
