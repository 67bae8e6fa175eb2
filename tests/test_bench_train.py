"""scripts/bench_train.py's comparison lines: the anchor before and after ours, the 3D-loss
ratio and the timed conv gradients against TensorFlow's own, from one tiny run (64x32, one timed step) with a stand-in anchor that prints the anchor's
line (the real one needs PyTorch, which the project does not install)."""

import os
import re
import subprocess
import sys

from tests.conftest import REPO_ROOT, require_op_library


def test_anchor_and_icp_ratios_are_printed_from_one_run(tmp_path):
  require_op_library('icp')
  anchor_dir = tmp_path / 'anchors'
  anchor_dir.mkdir()
  counter = tmp_path / 'runs'
  # The stand-in anchor: 2.0 s the first time, 4.0 s the second; it records its thread count.
  (anchor_dir / 'sfm_train_step.py').write_text(
      'import os, pathlib, sys\n'
      f'runs = pathlib.Path({str(counter)!r})\n'
      'n = len(runs.read_text().split()) if runs.exists() else 0\n'
      'runs.write_text((runs.read_text() if runs.exists() else "") + '
      'os.environ["OMP_NUM_THREADS"] + " ")\n'
      'assert sys.argv[1].endswith("sfmlearner_pytorch") and sys.argv[2:] == ["--steps", "5"]\n'
      'print(f"sfm step: min 1.5 s, median {2.0 * (n + 1):.1f} s")\n')
  proc = subprocess.run(
      [sys.executable, 'scripts/bench_train.py', '--height=32', '--width=64', '--batch_size=1',
       '--steps=1', '--peak_size=512', '--modes=paper', '--precisions=float32',
       '--icp_weight=0.1', '--conv_backward=both', f'--compare_sfm={sys.executable}',
       f'--anchor_dir={anchor_dir}'],
      capture_output=True, text=True, timeout=600, cwd=REPO_ROOT,
      # Grappler on, as users run it (the rest of the suite turns it off: tests/conftest.py).
      env=dict(os.environ, TF_CPP_MIN_LOG_LEVEL='2', VID2DEPTH_GRAPH_OPTIMIZATION='on'))
  assert proc.returncode == 0, proc.stderr[-3000:]
  out = proc.stdout
  assert out.startswith('[bench_train] CPU: ')
  assert re.search(r'^measured matmul peak: float32 [0-9]+ GFLOP/s \(512\^3, best of 8\)$', out,
                   re.M), out
  rows = {m.group(1): float(m.group(2)) for m in re.finditer(
      r'^\| (paper|paper \+ 3D loss 0\.1|paper, native conv gradients) \| float32 \| '
      r'([0-9.]+) \|', out, re.M)}
  assert set(rows) == {'paper', 'paper + 3D loss 0.1', 'paper, native conv gradients'}, out
  grads = re.search(r'^timed conv gradients \(conv_backward=auto\), paper float32: ([0-9.]+) s '
                    r"against ([0-9.]+) s with TensorFlow's own: ([0-9.]+)x$", out, re.M)
  assert grads, out
  assert float(grads.group(1)) == rows['paper']
  assert float(grads.group(2)) == rows['paper, native conv gradients']
  ratio = re.search(r'^3D loss \(--icp_weight=0\.1\), paper float32: ([0-9.]+) s against '
                    r'([0-9.]+) s without: ([0-9.]+)x \(target <= 1\.5x\)$', out, re.M)
  assert ratio, out
  assert float(ratio.group(1)) == rows['paper + 3D loss 0.1']
  assert float(ratio.group(2)) == rows['paper']
  assert abs(float(ratio.group(3)) - rows['paper + 3D loss 0.1'] / rows['paper']) < 0.02
  # Ours over the FASTER anchor median (2.0 s of 2.0 and 4.0), the anchor run twice with the
  # same thread count as TensorFlow's.
  anchor = re.search(r'^SfMLearner-PyTorch medians before / after: 2\.000 / 4\.000 s; ours / '
                     r'SfMLearner-PyTorch \(paper float32 median over the faster anchor\): '
                     r'([0-9.]+) \(target <= 0\.8\)$', out, re.M)
  assert anchor, out
  assert abs(float(anchor.group(1)) - rows['paper'] / 2.0) < 0.01
  assert counter.read_text().split() == [str(len(os.sched_getaffinity(0)))] * 2


def test_variants_are_timed_in_turn_so_a_drift_moves_them_alike():
  import importlib.util  # pylint: disable=g-import-not-at-top
  spec = importlib.util.spec_from_file_location('bench_train',
                                                os.path.join(REPO_ROOT, 'scripts',
                                                             'bench_train.py'))
  bench = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(bench)
  order = []
  prepared = [({'times': []}, lambda name=name: order.append(name)) for name in 'abc']
  bench.time_alternately(prepared, 3)
  assert order == ['a', 'b', 'c'] * 3
  for row, _ in prepared:
    assert len(row['times']) == 3
    assert row['min'] <= row['median'] == sorted(row['times'])[1]
