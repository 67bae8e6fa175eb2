"""vid2depth_indoor/evaluate.py end to end on the fake test set (a subprocess per run)."""

import csv
import os
import subprocess
import sys

import numpy as np
import pytest

from tests.conftest import REPO_ROOT
from tests.evaluation import fake_test_set
from vid2depth_indoor.evaluation import egomotion as ego
from vid2depth_indoor.evaluation import rgbd


@pytest.fixture()
def fake(tmp_path):
  return fake_test_set.write(str(tmp_path / 'set'))


def run_app(args, module=True):
  command = ([sys.executable, '-m', 'vid2depth_indoor.evaluate'] if module else
             [sys.executable, os.path.join(str(REPO_ROOT), 'vid2depth_indoor', 'evaluate.py')])
  env = dict(os.environ, PYTHONPATH=str(REPO_ROOT))
  return subprocess.run(command + args, capture_output=True, text=True, env=env, timeout=120,
                        cwd=str(REPO_ROOT))


def test_end_to_end(fake, tmp_path):
  csv_path, md_path = str(tmp_path / 'out' / 'frames.csv'), str(tmp_path / 'out' / 'table.md')
  result = run_app([f'--test_list={fake.test_list}', f'--predictions=ours={fake.pred_dir}',
                    f'--output_csv={csv_path}', f'--markdown={md_path}'])
  assert result.returncode == 0, result.stderr
  lines = result.stdout.splitlines()
  header = next(i for i, line in enumerate(lines) if line.startswith('Method'))
  assert lines[header].split()[1:4] == ['RMSE', 'AbsRel', 'SqRel']
  assert lines[header + 2].startswith('constant depth (median-scaled)')
  ours = lines[header + 3].split()
  assert ours[0] == 'ours' and ours[-3:] == ['3', '/', '6']
  assert 'missing_prediction: 1' in result.stdout and 'size_mismatch: 1' in result.stdout
  with open(csv_path) as f:
    rows = [r for r in csv.DictReader(f) if r['method'] == 'ours']
  assert {r['timestamp']: r['status'] for r in rows} == fake_test_set.EXPECTED_STATUS
  with open(md_path) as f:
    assert '| ours ' in f.read()


def test_runs_as_a_script_and_scaling_flag(fake):
  result = run_app([f'--test_list={fake.test_list}', f'--predictions={fake.pred_dir}',
                    '--scaling=none', '--dataset=xtion'], module=False)
  assert result.returncode == 0, result.stderr
  assert 'depth range (0.8, 3.5) m; scaling none' in result.stdout
  assert '\npred ' in result.stdout  # a bare folder is named after itself


def test_bad_input_is_one_line(fake, tmp_path):
  result = run_app([f'--test_list={fake.test_list}', f'--predictions=x={tmp_path}/missing'])
  assert result.returncode == 1
  assert result.stderr.strip().splitlines()[-1].startswith('error: --predictions: x=')
  result = run_app([f'--test_list={tmp_path}/nowhere/test.txt'])
  assert result.returncode == 1 and 'run gen_data' in result.stderr
  result = run_app([f'--test_list={fake.test_list}', '--min_depth=5', '--max_depth=1'])
  assert result.returncode == 1 and 'min_depth' in result.stderr


def test_egomotion_table(fake, tmp_path):
  # Two snippets predicted at half the true scale (SfMLearner's alignment removes it), one file
  # for a frame that is not in the list.
  _, frames = rgbd.load_test_frames(fake.test_list)
  ego_dir = tmp_path / 'ego'
  ego_dir.mkdir()
  for first in (0, 3):
    poses = np.array([f.pose for f in frames[first:first + 3]])
    np.save(ego_dir / f'{frames[first].timestamp}.npy',
            (0.5 * ego.snippet_egomotion_from_poses(poses)).astype(np.float32))
  np.save(ego_dir / 'unknown.npy', np.zeros((2, 6), np.float32))
  result = run_app([f'--test_list={fake.test_list}', f'--egomotion_predictions=m={ego_dir}'])
  assert result.returncode == 0, result.stderr
  line = next(l for l in result.stdout.splitlines() if l.startswith('m '))
  assert line.split()[1] == '0.0000' and line.split()[-3:] == ['2', '/', '1']
