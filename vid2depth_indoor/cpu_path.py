"""The machine's fastest TensorFlow path, chosen before TensorFlow is imported.

TensorFlow reads TF_ENABLE_ONEDNN_OPTS once, when it is imported, and by default turns oneDNN on
only on x86 CPUs with AVX-512 VNNI, AVX-512 BF16, AVX-VNNI or AMX. On an AVX2-only CPU it stays
off although it is faster there for the larger convolutions. Every program calls `choose()`
after its flags are parsed and before it imports TensorFlow; `choose()` sets the variable
unless the user did, and returns the one start-up line that says what it chose and why.

`decide()` is the decision table, a pure function of the CPU's flags (/proc/cpuinfo), the
environment, whether a GPU is present and the work's image size, so tests cover every CPU kind
without needing it. Measured on an AMD EPYC with AVX2 only, 2 cores, TF 2.22 (README,
Benchmarks): the float32 paper-mode training step (batch 4) takes 2.5 s with oneDNN off and
3.8 s on at 160x96, and 7.7-8.2 s off against 5.1 s on at 320x192.

This module imports nothing heavy (no TensorFlow, no NumPy).
"""

from __future__ import annotations

import dataclasses
import os
import sys
from typing import FrozenSet, Mapping, Optional, Sequence

ENV = 'TF_ENABLE_ONEDNN_OPTS'
# CPU flags (as /proc/cpuinfo spells them) with which TensorFlow itself turns oneDNN on.
TF_DEFAULT_ON_FLAGS = ('amx_tile', 'amx_bf16', 'amx_int8', 'avx512_bf16', 'avx512_vnni',
                       'avx_vnni')
# Flags of CPUs that compute bfloat16 natively (x86 AVX-512 BF16 / AMX, Arm's BF16 extension).
BF16_NATIVE_FLAGS = ('avx512_bf16', 'amx_bf16', 'bf16')
# AVX2-only CPUs: oneDNN on from this many pixels per image (H x W) on. The two measured sizes
# are 160x96 = 15,360 px (off 1.5x faster) and 320x192 = 61,440 px (on 1.5-1.6x faster); the
# cut-off is their geometric mean, 30,720 px (e.g. 256x120): an interpolation, not a measurement.
AVX2_ONEDNN_MIN_PIXELS = 30720


@dataclasses.dataclass(frozen=True)
class Choice:
  """What `decide` chose. onednn None: left to TensorFlow's own default."""
  onednn: Optional[bool]
  cpu_kind: str
  bfloat16_native: bool
  reason: str

  def line(self, program: str) -> str:
    state = {True: 'on', False: 'off', None: "TensorFlow's default"}[self.onednn]
    bf16 = 'native' if self.bfloat16_native else 'emulated (slow)'
    return f'[{program}] CPU: {self.cpu_kind}, bfloat16 {bf16}; oneDNN {state}: {self.reason}'


def cpuinfo_field(keys: Sequence[str], cpuinfo: str = '/proc/cpuinfo') -> Optional[str]:
  """The value of the first line of `cpuinfo` whose key is one of `keys` (the first CPU's),
  or None where there is none or the file is unreadable."""
  try:
    with open(cpuinfo) as f:
      for line in f:
        key, _, value = line.partition(':')
        if key.strip() in keys:
          return value.strip()
  except OSError:
    pass
  return None


def cpu_flags(cpuinfo: str = '/proc/cpuinfo') -> FrozenSet[str]:
  """The first CPU's feature flags ('flags' on x86, 'Features' on Arm); empty where unreadable."""
  return frozenset((cpuinfo_field(('flags', 'Features'), cpuinfo) or '').split())


def cpu_kind(flags: FrozenSet[str]) -> str:
  """A short name of the CPU's best vector unit, as the README's tables name the kinds."""
  if 'amx_tile' in flags:
    return 'AMX'
  if 'avx512_bf16' in flags:
    return 'AVX-512 BF16'
  if 'avx512_vnni' in flags:
    return 'AVX-512 VNNI'
  if 'avx512f' in flags:
    return 'AVX-512'
  if 'avx2' in flags:
    return 'AVX2'
  if 'asimd' in flags:
    return 'Arm NEON' + (' BF16' if 'bf16' in flags else '')
  return 'unknown (no /proc/cpuinfo flags)' if not flags else 'x86 without AVX2'


def bfloat16_native(flags: FrozenSet[str]) -> bool:
  return any(flag in flags for flag in BF16_NATIVE_FLAGS)


def gpu_present(environ: Mapping[str, str] = os.environ) -> bool:
  """An NVIDIA device that TensorFlow can use: /dev/nvidia0, not hidden by CUDA_VISIBLE_DEVICES,
  and the CUDA build of TensorFlow installed (scripts/setup_env.sh with VID2DEPTH_GPU=1), not
  tensorflow-cpu."""
  if environ.get('CUDA_VISIBLE_DEVICES', None) in ('', '-1') or not os.path.exists('/dev/nvidia0'):
    return False
  from importlib import metadata  # pylint: disable=import-outside-toplevel
  try:
    metadata.version('tensorflow')
  except metadata.PackageNotFoundError:
    return False
  return True


def decide(flags: FrozenSet[str], environ: Mapping[str, str], gpu: bool = False,
           pixels: Optional[int] = None, tensorflow_imported: bool = False) -> Choice:
  """The decision table.

  Args:
    flags: the CPU's feature flags (`cpu_flags()`).
    environ: the environment (the user's TF_ENABLE_ONEDNN_OPTS wins).
    gpu: a GPU is present (the networks run there; oneDNN then only matters for CPU ops).
    pixels: H x W of the images the program will run on, None where unknown.
    tensorflow_imported: TensorFlow is already imported, so nothing can change any more.
  """
  kind = cpu_kind(flags)
  native = bfloat16_native(flags)
  tf_default_on = any(flag in flags for flag in TF_DEFAULT_ON_FLAGS)
  user = environ.get(ENV)
  if user is not None:
    on = user.strip().lower() in ('1', 'true')
    return Choice(on, kind, native, f'{ENV}={user} set by you')
  if tensorflow_imported:
    return Choice(None, kind, native, 'TensorFlow was imported before the choice (oneDNN '
                  + ('on' if tf_default_on else 'off') + ' by its default on this CPU)')
  if gpu:
    return Choice(None, kind, native, 'a GPU runs the networks; CPU ops keep TensorFlow\'s '
                  'default')
  if tf_default_on:
    return Choice(True, kind, native, f'{kind} (TensorFlow\'s own default here)')
  if 'avx512f' in flags:
    return Choice(None, kind, native, 'AVX-512 without VNNI/BF16/AMX is not measured here; '
                  f'set {ENV}=1 to try oneDNN')
  if 'avx2' in flags:
    if pixels is None:
      return Choice(True, kind, native, 'AVX2 only: oneDNN 1.5x faster at 320x192 (measured); '
                    'image size unknown')
    if pixels >= AVX2_ONEDNN_MIN_PIXELS:
      return Choice(True, kind, native, f'AVX2 only, {pixels} px per image: oneDNN measured '
                    '1.5x faster at 320x192')
    return Choice(False, kind, native, f'AVX2 only, {pixels} px per image: oneDNN measured '
                  '1.5x slower at 160x96')
  return Choice(None, kind, native, 'no measurement for this CPU; TensorFlow decides')


def choose(program: str, pixels: Optional[int] = None,
           environ: Optional[dict] = None, echo: bool = True) -> Choice:
  """Decides for this machine, sets TF_ENABLE_ONEDNN_OPTS accordingly and prints the line."""
  environ = os.environ if environ is None else environ
  choice = decide(cpu_flags(), environ, gpu=gpu_present(environ), pixels=pixels,
                  tensorflow_imported='tensorflow' in sys.modules)
  if choice.onednn is not None and ENV not in environ:  # (None once TensorFlow is imported)
    environ[ENV] = '1' if choice.onednn else '0'
  if echo:
    print(choice.line(program), flush=True)
  return choice


def saved_model_pixels(model_dirs) -> Optional[int]:
  """H x W of the first SavedModel whose assets/config.json (export.py writes it) reads, else
  None; config_lib's reader, since export_lib.read_config would load TensorFlow."""
  from vid2depth_indoor import config as config_lib  # pylint: disable=import-outside-toplevel
  for model_dir in model_dirs:
    try:
      data = config_lib.load_config(os.path.join(model_dir, 'assets')).data
    except config_lib.ConfigError:
      continue
    return data.img_height * data.img_width
  return None
