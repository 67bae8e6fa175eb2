"""Finds and loads the project's native TensorFlow op libraries, with one clear error.

Each op family (`icp`, `filters`) is one shared library `_<name>_ops.so` in this folder, built
by `setup.py` against the TensorFlow that is installed (`pip install --no-build-isolation -e .`,
which the README's commands run). The build writes the TensorFlow version into the library as
the marker string `VID2DEPTH_TF_VERSION=<version>`; a library built against another TensorFlow
is refused before it is loaded (a mismatched ABI crashes rather than fails). A second marker,
`VID2DEPTH_ISA= <flags>;`, lists the instruction-set extensions it was compiled for (setup.py
uses -march=native): a library built on another CPU is refused on one that lacks any of them
(an illegal instruction would kill the process), e.g. a checkout built on an AVX-512 machine and
run on an AVX2-only one; only the extensions in CHECKED_EXTENSIONS are compared. Set `VID2DEPTH_OPS_DIR` to load the libraries from another folder, and
`VID2DEPTH_CPUINFO` to read the CPU's flags from another file than /proc/cpuinfo (tests).
Nothing falls back silently.
"""

from __future__ import annotations

import json
import os
import re
from typing import FrozenSet, List, Optional

from vid2depth_indoor import cpu_path

OPS_DIR = os.path.dirname(os.path.abspath(__file__))
VERSION_MARKER = b'VID2DEPTH_TF_VERSION='
ISA_MARKER = b'VID2DEPTH_ISA='
# The extensions the check compares: names that every Linux since 4.x prints in /proc/cpuinfo.
# A newer name (avx512_bf16, avx_vnni, amx_tile, ...) is missing there under an older kernel
# even on a CPU that has it, which would refuse a library built on that very machine; the
# failure that matters, an AVX-512 build on an AVX2-only CPU, shows in these names.
CHECKED_EXTENSIONS = frozenset({'sse4_1', 'sse4_2', 'popcnt', 'avx', 'avx2', 'fma', 'f16c',
                                'bmi1', 'bmi2', 'avx512f', 'avx512dq', 'avx512cd', 'avx512bw',
                                'avx512vl'})
BUILD_STATUS_FILE = '_build_status.json'
REBUILD_HINT = ('rebuild it with `scripts/test.sh --collect-only -q` (or '
                '`.venv/bin/pip install --no-build-isolation -e .`) from the repository root')


class OpLibraryError(ImportError):
  """A native op library is missing, stale, or could not be built (the message says how to fix)."""


def library_path(name: str) -> str:
  directory = os.environ.get('VID2DEPTH_OPS_DIR') or OPS_DIR
  return os.path.join(directory, f'_{name}_ops.so')


def _marker(path: str, marker: bytes, value: bytes) -> Optional[str]:
  """The text after `marker` in the library's bytes (matching the regex `value`), or None."""
  with open(path, 'rb') as f:
    match = re.search(re.escape(marker) + value, f.read())
  return match.group(1).decode() if match else None


def recorded_tf_version(path: str) -> Optional[str]:
  """The TensorFlow version a library was built against (from its marker string), or None."""
  return _marker(path, VERSION_MARKER, rb'([0-9A-Za-z.\-+]+)')


def recorded_isa(path: str) -> Optional[List[str]]:
  """The instruction-set extensions (cpuinfo names) a library was compiled for, or None when
  it carries no such marker (built before the marker existed)."""
  isa = _marker(path, ISA_MARKER, rb'([a-z0-9_ ]*);')
  return None if isa is None else isa.split()


def _cpu_flags() -> FrozenSet[str]:
  return cpu_path.cpu_flags(os.environ.get('VID2DEPTH_CPUINFO') or '/proc/cpuinfo')


def missing_instructions(path: str) -> List[str]:
  """Extensions (of CHECKED_EXTENSIONS) the library was compiled for that this CPU lacks ([]
  where the CPU's flags cannot be read, or the library carries no marker)."""
  flags = _cpu_flags()
  isa = recorded_isa(path)
  if not flags or not isa:
    return []
  return [flag for flag in isa if flag in CHECKED_EXTENSIONS and flag not in flags]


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
      C++ compiler is installed), was built against another TensorFlow or for instructions this
      CPU lacks, or fails to load.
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
  missing = missing_instructions(path)
  if missing:
    raise OpLibraryError(
        f'{path} was compiled for instructions this CPU lacks ({" ".join(missing)}), so it was '
        f'built on another machine (setup.py compiles with -march=native); {REBUILD_HINT} on '
        'this one, or build once for all your machines with VID2DEPTH_OPS_MARCH=x86-64-v2.')
  try:
    return tf.load_op_library(path)
  except (tf.errors.NotFoundError, OSError) as e:
    raise OpLibraryError(f'{path} could not be loaded ({e}); {REBUILD_HINT}.') from e
