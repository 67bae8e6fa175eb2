"""Issue 32, item 5: paths users really have (spaces, non-ASCII letters) through the whole chain.

gen_data -> train -> export -> elwf_inference -> evaluate, each as the user runs it (a
subprocess), on a sequence, data, checkpoint, SavedModel, prediction and result path that all hold
spaces and accented letters, under the C locale (whose encoding is ASCII: the programs still
read and write these names as the file system spells them, UTF-8). Tiny: a 12-frame 64x48
sequence, 64x32 snippets, one training step. Names the lists cannot hold are refused by gen_data
first (tests/gen_data/test_bad_input.py, the bad-input matrix).
"""

import csv
import os
import subprocess
import sys

import pytest

from tests.conftest import REPO_ROOT
from tests.gen_data import fakes
from vid2depth_indoor.data import format as data_format

SIZE = ('--img_width=64', '--img_height=32')


def _run(program, *args):
  env = dict(os.environ, LC_ALL='C', LANG='C', TF_CPP_MIN_LOG_LEVEL='2',
             CUDA_VISIBLE_DEVICES='')
  env.pop('PYTHONUTF8', None)
  result = subprocess.run([sys.executable, str(REPO_ROOT / program), *map(str, args)],
                          capture_output=True, timeout=600, cwd=REPO_ROOT, env=env)
  stdout, stderr = (s.decode('utf-8', 'replace') for s in (result.stdout, result.stderr))
  assert result.returncode == 0, (program, result.returncode, stderr[-3000:])
  assert 'Traceback' not in stderr, stderr[-3000:]
  return stdout


@pytest.mark.slow
def test_chain_on_paths_with_spaces_and_accents(tmp_path):
  root = tmp_path / 'sp ace é'
  seq = fakes.write_sequence(root / 'seq é x', 12)
  data, ckpt = root / 'da ta ü', root / 'ck pt ñ'
  export, preds, result = root / 'ex port ø', root / 'pre ds ß', root / 'rés ult.csv'

  _run('gen_data/gen_data.py', f'--dataset_dir={seq}', f'--data_dir={data}',
       f'--intrinsics={fakes.FAKE_INTRINSICS}', *SIZE, '--sample_every=2')
  entries = data_format.read_split_list(str(data / 'train.txt'))
  assert entries and {folder for folder, _ in entries} == {'seq é x'}

  out = _run('vid2depth_indoor/train.py', f'--data_dir={data}', f'--checkpoint_dir={ckpt}',
             *SIZE, '--batch_size=2', '--train_steps=1', '--seq_length=3')
  assert 'done at step 1' in out and str(ckpt) in out

  _run('vid2depth_indoor/export.py', f'--checkpoint_dir={ckpt}', f'--export_dir={export}')
  assert (export / 'saved_model.pb').is_file()

  test_list = data / 'test.txt'
  _run('vid2depth_indoor/elwf_inference.py', f'--model_dirs={export}', f'--input={test_list}',
       f'--output_dir={preds}', '--filter=none')
  stamps = [f.timestamp for f in data_format.read_test_list(str(test_list))[1]]
  assert sorted(p.name for p in preds.glob('*.npy')) == sorted(f'{s}.npy' for s in stamps)

  out = _run('vid2depth_indoor/evaluate.py', f'--test_list={test_list}',
             f'--predictions=ours={preds}', f'--output_csv={result}')
  row = next(line for line in out.splitlines() if line.startswith('ours '))
  assert row.split()[-3:] == [str(len(stamps)), '/', '0'], out
  with open(result, encoding='utf-8') as f:
    statuses = [r['status'] for r in csv.DictReader(f) if r['method'] == 'ours']
  assert statuses == ['ok'] * len(stamps)
