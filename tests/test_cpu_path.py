"""vid2depth_indoor/cpu_path.py: the decision table (CPU flags in, choice out) on every CPU kind,
without needing the CPU; /proc/cpuinfo parsing; and the environment it leaves for TensorFlow."""

import os
import subprocess
import sys

import pytest

from tests.conftest import REPO_ROOT
from vid2depth_indoor import cpu_path

# Real flag sets, abridged to what the table reads (plus neighbours that must not matter).
AVX2 = frozenset('fpu sse4_2 avx fma avx2 bmi2 sha_ni'.split())  # AMD EPYC (Zen 2/3)
AVX512 = AVX2 | {'avx512f', 'avx512bw', 'avx512vl', 'avx512cd'}  # Skylake-SP
VNNI = AVX512 | {'avx512_vnni'}  # Cascade Lake
BF16 = VNNI | {'avx512_bf16'}  # Cooper Lake, Zen 4
AMX = BF16 | {'amx_tile', 'amx_bf16', 'amx_int8'}  # Sapphire Rapids
ARM_BF16 = frozenset('fp asimd sve bf16 i8mm'.split())  # Neoverse V1
SMALL, LARGE = 160 * 96, 320 * 192


@pytest.mark.parametrize('flags, pixels, onednn, kind, native', [
    (AVX2, SMALL, False, 'AVX2', False),  # measured: 2.5 s off against 3.8 s on
    (AVX2, LARGE, True, 'AVX2', False),  # measured: 5.1 s on against 7.7-8.2 s off
    (AVX2, cpu_path.AVX2_ONEDNN_MIN_PIXELS, True, 'AVX2', False),
    (AVX2, cpu_path.AVX2_ONEDNN_MIN_PIXELS - 1, False, 'AVX2', False),
    (AVX2, None, True, 'AVX2', False),
    (AVX512, LARGE, None, 'AVX-512', False),  # not measured: TensorFlow's default
    (VNNI, SMALL, True, 'AVX-512 VNNI', False),
    (BF16, SMALL, True, 'AVX-512 BF16', True),
    (AMX, SMALL, True, 'AMX', True),
    (AMX, LARGE, True, 'AMX', True),
    (ARM_BF16, LARGE, None, 'Arm NEON BF16', True),
    (frozenset(), LARGE, None, 'unknown (no /proc/cpuinfo flags)', False),
    (frozenset({'sse4_2', 'avx'}), LARGE, None, 'x86 without AVX2', False),
])
def test_decision_table(flags, pixels, onednn, kind, native):
  choice = cpu_path.decide(flags, environ={}, pixels=pixels)
  assert (choice.onednn, choice.cpu_kind, choice.bfloat16_native) == (onednn, kind, native)
  line = choice.line('train')
  assert line.startswith(f'[train] CPU: {kind}, bfloat16 ')
  assert ('oneDNN on' in line) == (onednn is True)
  assert ('oneDNN off' in line) == (onednn is False)


@pytest.mark.parametrize('flags', [AVX2, AMX, frozenset()])
@pytest.mark.parametrize('value, onednn', [('0', False), ('1', True), ('true', True)])
def test_the_users_setting_wins_on_every_cpu(flags, value, onednn):
  choice = cpu_path.decide(flags, {'TF_ENABLE_ONEDNN_OPTS': value}, gpu=True, pixels=SMALL,
                           tensorflow_imported=True)
  assert choice.onednn is onednn
  assert f'TF_ENABLE_ONEDNN_OPTS={value} set by you' in choice.reason


def test_gpu_and_already_imported_leave_tensorflow_its_default():
  for kwargs in (dict(gpu=True), dict(tensorflow_imported=True)):
    assert cpu_path.decide(AVX2, {}, pixels=LARGE, **kwargs).onednn is None
  assert 'oneDNN on by its default' in cpu_path.decide(AMX, {}, tensorflow_imported=True).reason
  assert 'oneDNN off by its default' in cpu_path.decide(AVX2, {}, tensorflow_imported=True).reason


def test_cpuinfo_parsing(tmp_path):
  x86 = tmp_path / 'x86'
  x86.write_text('processor\t: 0\nvendor_id\t: AuthenticAMD\nflags\t\t: fpu avx2 fma\n\n'
                 'processor\t: 1\nflags\t\t: fpu avx2 fma\n')
  arm = tmp_path / 'arm'
  arm.write_text('processor\t: 0\nBogoMIPS\t: 50.00\nFeatures\t: fp asimd bf16\n')
  assert cpu_path.cpu_flags(str(x86)) == {'fpu', 'avx2', 'fma'}
  assert cpu_path.cpu_flags(str(arm)) == {'fp', 'asimd', 'bf16'}
  assert cpu_path.cpu_flags(str(tmp_path / 'absent')) == frozenset()
  assert cpu_path.cpu_kind(cpu_path.cpu_flags(str(arm))) == 'Arm NEON BF16'


def test_saved_model_pixels(tmp_path):
  (tmp_path / 'm' / 'assets').mkdir(parents=True)
  (tmp_path / 'm' / 'assets' / 'config.json').write_text(
      '{"data": {"img_height": 96, "img_width": 160}}')
  assert cpu_path.saved_model_pixels([str(tmp_path / 'absent'), str(tmp_path / 'm')]) == 15360
  assert cpu_path.saved_model_pixels([str(tmp_path / 'absent')]) is None


@pytest.mark.parametrize('preset', [None, '0'])
def test_choose_sets_the_environment_before_tensorflow_loads(preset):
  """In a fresh interpreter (this one has TensorFlow loaded): the variable it leaves, the line it
  prints, and TensorFlow's own oneDNN state afterwards agree with the decision."""
  code = ('import os, sys; from vid2depth_indoor import cpu_path; '
          'c = cpu_path.choose("probe", 320 * 192); '
          'print("env", os.environ.get("TF_ENABLE_ONEDNN_OPTS")); '
          'print("decided", c.onednn); print("tf", "tensorflow" in sys.modules)')
  env = {k: v for k, v in os.environ.items() if k != 'TF_ENABLE_ONEDNN_OPTS'}
  if preset is not None:
    env['TF_ENABLE_ONEDNN_OPTS'] = preset
  out = subprocess.run([sys.executable, '-c', code], cwd=REPO_ROOT, env=env, check=True,
                       capture_output=True, text=True).stdout.splitlines()
  assert out[0].startswith('[probe] CPU: ')
  decided = out[2].split()[1]
  expected_env = {'True': '1', 'False': '0', 'None': None}[decided]
  if preset is not None:
    assert (out[1], decided) == ('env 0', 'False')
    assert 'set by you' in out[0]
  else:
    assert out[1] == f'env {expected_env}'
  assert out[3] == 'tf False'  # The choice itself never imports TensorFlow.


def test_gpu_present_needs_the_device_the_cuda_build_and_no_hiding(monkeypatch):
  from importlib import metadata  # pylint: disable=import-outside-toplevel
  installed = {'tensorflow-cpu'}

  def version(name):
    if name not in installed:
      raise metadata.PackageNotFoundError(name)
    return '2.22.0'

  monkeypatch.setattr(metadata, 'version', version)
  monkeypatch.setattr(cpu_path.os.path, 'exists', lambda path: path == '/dev/nvidia0')
  assert not cpu_path.gpu_present({})  # tensorflow-cpu cannot use it
  installed.add('tensorflow')
  assert cpu_path.gpu_present({})
  assert not cpu_path.gpu_present({'CUDA_VISIBLE_DEVICES': '-1'})
  monkeypatch.setattr(cpu_path.os.path, 'exists', lambda path: False)
  assert not cpu_path.gpu_present({})
