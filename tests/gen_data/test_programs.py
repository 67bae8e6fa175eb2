"""gen_data and synthetic run as scripts and as modules, without importing TensorFlow."""

import os
import pathlib
import subprocess
import sys

from tests.gen_data import fakes

REPO = pathlib.Path(__file__).resolve().parents[2]


def _run(args, **kwargs):
  env = dict(os.environ, PYTHONPATH='')
  return subprocess.run([sys.executable, *args], capture_output=True, text=True, cwd=REPO,
                        env=env, timeout=300, **kwargs)


def test_gen_data_as_script_and_module(tmp_path):
  seq = fakes.write_sequence(tmp_path / 'seq', 12)
  for i, form in enumerate((['gen_data/gen_data.py'], ['-m', 'gen_data.gen_data'])):
    result = _run(form + [f'--dataset_dir={seq}', f'--data_dir={tmp_path / str(i)}',
                          f'--intrinsics={fakes.FAKE_INTRINSICS}', '--num_threads=2'])
    assert result.returncode == 0, result.stderr
    assert 'frames/s' in result.stdout and '2 threads' in result.stdout
    assert len(fakes.read_lines(tmp_path / str(i) / 'train.txt')) == 1


def test_gen_data_imports_no_tensorflow(tmp_path):
  seq = fakes.write_sequence(tmp_path / 'seq', 12)
  code = (
      'import sys\n'
      'from gen_data import gen_data, pipeline, synthetic, video, scene\n'
      'from gen_data.common import Reporter\n'
      'from vid2depth_indoor.config import GenDataConfig\n'
      f'pipeline.generate(GenDataConfig(dataset_dir={str(seq)!r}, data_dir={str(tmp_path / "o")!r},'
      f' intrinsics={fakes.FAKE_INTRINSICS!r}, num_threads=2), Reporter(quiet=True))\n'
      f'synthetic.generate_sequence({str(tmp_path / "s")!r}, num_frames=2, width=32, height=24,'
      ' log=None)\n'
      'bad = [m for m in sys.modules if m == "tensorflow" or m.startswith("tensorflow.")]\n'
      'assert not bad, bad\n'
      'print("ok")\n')
  result = _run(['-c', code])
  assert result.returncode == 0, result.stderr
  assert result.stdout.strip().endswith('ok')


def test_synthetic_as_script(tmp_path):
  result = _run(['gen_data/synthetic.py', f'--output_dir={tmp_path / "s"}', '--num_frames=2',
                 '--width=32', '--height=24', '--seed=5'])
  assert result.returncode == 0, result.stderr
  assert 'frames/s' in result.stdout
  assert len(list((tmp_path / 's' / 'rgb').iterdir())) == 2
  result = _run(['-m', 'gen_data.synthetic', '--num_frames=2'])
  assert result.returncode != 0 and 'output_dir' in result.stderr
  assert 'Traceback' not in result.stderr
