#!/usr/bin/env bash
# Runs every benchmark program of the project (scripts/bench_*.py) one after the other and prints
# ONE table of their headline figures against the targets of the issues; each program's own full
# output goes to a log folder.
#   scripts/run_benchmarks.sh [--quick] [--logs=DIR] [data train icp filters inference ...]
# --quick: fewer rounds per program (a smoke run; figures are noisier).
# Names pick programs (default: all bench_*.py found). Logs: DIR (default
# ./benchmark_logs/<date-time>/), one <program>.log each, and summary.md (the table).
# Timings on this shared 2-core machine are noisy: every program measures its ratios within its
# own run (ours vs reference, interleaved); compare those, and rerun a program when load was high
# (the table shows the load average before each program).
# Set-up as scripts/test.sh: creates or reuses .venv/ and builds the native ops.
set -uo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
source "$ROOT/scripts/setup_env.sh" ||
  { echo "scripts/run_benchmarks.sh: set-up failed" >&2; exit 1; }
set +e
export TF_CPP_MIN_LOG_LEVEL="${TF_CPP_MIN_LOG_LEVEL:-2}"

QUICK=0
LOGS=""
NAMES=()
for arg in "$@"; do
  case "$arg" in
    --quick) QUICK=1 ;;
    --logs=*) LOGS="${arg#--logs=}" ;;
    -h|--help) sed -n '2,13p' "$0"; exit 0 ;;
    -*) echo "scripts/run_benchmarks.sh: unknown option $arg (see --help)" >&2; exit 2 ;;
    *) NAMES+=("${arg#bench_}") ;;
  esac
done
LOGS="$(realpath -m "${LOGS:-./benchmark_logs/$(date +%Y%m%d-%H%M%S)}")"
mkdir -p "$LOGS"

# The issue's order first, then any other bench_*.py.
ORDER=(data train icp filters inference)
ALL=()
for name in "${ORDER[@]}"; do [ -f "$ROOT/scripts/bench_$name.py" ] && ALL+=("$name"); done
for path in "$ROOT"/scripts/bench_*.py; do
  name="$(basename "$path" .py)"; name="${name#bench_}"
  [[ " ${ALL[*]} " == *" $name "* ]] || ALL+=("$name")
done
[ ${#NAMES[@]} -eq 0 ] && NAMES=("${ALL[@]}")

quick_args() {  # Fewer rounds, for a smoke run.
  case "$1" in
    data) echo "--frames=60 --batches=10 --naive_snippets=5" ;;
    train) echo "--steps=2" ;;
    icp) echo "--repeats=2 --reference_repeats=1" ;;
    filters) echo "--reps=3 --scipy_reps=1" ;;
    inference) echo "--quick" ;;
  esac
}

: > "$LOGS/runs.tsv"
for name in "${NAMES[@]}"; do
  program="$ROOT/scripts/bench_$name.py"
  if [ ! -f "$program" ]; then
    echo "[bench] no scripts/bench_$name.py; skipped" >&2
    printf '%s\t%s\t%s\t%s\n' "$name" "missing" "0" "-" >> "$LOGS/runs.tsv"
    continue
  fi
  args=""; [ $QUICK -eq 1 ] && args="$(quick_args "$name")"
  load="$(cut -d' ' -f1 /proc/loadavg 2>/dev/null || echo '?')"
  echo "[bench] bench_$name.py $args (load average $load) -> $LOGS/bench_$name.log"
  start=$(date +%s)
  # shellcheck disable=SC2086
  (cd "$ROOT" && "$PY" "scripts/bench_$name.py" $args) >"$LOGS/bench_$name.log" 2>&1
  rc=$?
  seconds=$(( $(date +%s) - start ))
  echo "[bench]   exit code $rc after ${seconds} s"
  printf '%s\t%s\t%s\t%s\n' "$name" "$rc" "$seconds" "$load" >> "$LOGS/runs.tsv"
done

"$PY" - "$LOGS" <<'PYEOF'
"""Reads each program's log and prints the one table of headline figures and targets."""
import os
import re
import sys

logs = sys.argv[1]


def lines(name):
  try:
    with open(os.path.join(logs, f'bench_{name}.log'), errors='replace') as f:
      return [ln.rstrip('\n') for ln in f]
  except OSError:
    return []


def number(pattern, text, group=1):
  match = re.search(pattern, text)
  return float(match.group(group).replace(',', '')) if match else None


def verdict(ok):
  return '?' if ok is None else ('met' if ok else 'MISSED')


def data(log):
  text = '\n'.join(log)
  fps = number(r'gen_data: .*?([\d.]+) source frames/s', text)
  ratio = number(r'training step \((?:keeps up|TOO SLOW): ratio ([\d.]+)\)', text)
  rows = [('gen_data source frames/s (640x480 -> 320x192, all cores)',
           '-' if fps is None else f'{fps:.1f}', '>= 100',
           verdict(None if fps is None else fps >= 100)),
          ('reader batches per 2 s training step (320x192, batch 4, augmented)',
           '-' if ratio is None else f'{ratio:.1f}', '>= 1 (keeps up)',
           verdict(None if ratio is None else ratio >= 1))]
  speedup = re.findall(r'= ([\d.]+)x', '\n'.join(ln for ln in log if 'vs naive' in ln))
  if speedup:
    rows.append(('gen_data vs naive per-snippet PIL decoding (snippets/s ratio)',
                 ', '.join(f'{v}x' for v in speedup), '-', '-'))
  return rows


def train(log):
  rows = []
  for ln in log:
    cells = [c.strip() for c in ln.strip().strip('|').split('|')]
    if len(cells) >= 10 and cells[0] in ('paper', 'vid2depth'):
      seconds = float(cells[2])
      target = '<= 2.0 s' if cells[1] == 'float32' else '-'
      ok = seconds <= 2.0 if cells[1] == 'float32' else None
      rows.append((f'train step s (median), {cells[0]} loss, {cells[1]}, 320x192 batch 4',
                   f'{seconds:.3f} ({cells[6]} GFLOP/s)', target,
                   verdict(ok) if target != '-' else '-'))
  return rows or [('train step', '-', '<= 2.0 s (float32)', '?')]


def icp(log):
  rows = []
  for ln in log:
    cells = [c.strip() for c in ln.split('|')]
    if len(cells) >= 13 and cells[0] in ('61,440',):
      pcl = number(r'([\d.]+)x', cells[6]) if cells[6] != '-' else None
      ref = cells[5]
      target = '>= 2x PCL (goal 3x)' if cells[1] == '2' else '-'
      rows.append((f'ICP 61,440 points, batch {cells[1]}: op ms (PCL/op, ref/op)',
                   f'{cells[2]} ({cells[6]}, {ref})', target,
                   verdict(None if pcl is None else pcl >= 2) if target != '-' else '-'))
  return rows or [('ICP 61,440 points, batch 2', '-', '>= 2x PCL (goal 3x)', '?')]


def filters(log):
  rows = []
  for ln in log:
    cells = ln.split()
    if len(cells) >= 8 and cells[0] in ('median', 'max') and cells[1].isdigit():
      ratio = number(r'([\d.]+)x', cells[6])
      is_target = cells[0] == 'median' and cells[1] == '35'
      rows.append((f'{cells[0]} {cells[1]} batch {cells[2]} (192x320): ours ms (scipy/ours)',
                   f'{cells[3]} ({cells[6]})', '>= 20x scipy' if is_target else '-',
                   verdict(None if ratio is None else ratio >= 20) if is_target else '-'))
  return rows or [('median 35', '-', '>= 20x scipy', '?')]


def inference(log):
  text = '\n'.join(log)
  one = number(r'one model batch 1 <= 32 ms: bfloat16 ([\d.]+) ms', text)
  elwf = number(r'>= 15 frames/s: best ([\d.]+) frames/s', text)
  med = number(r'median 35 >= 20x scipy: ([\d.]+)x', text)
  return [('one model, batch 1, 320x192 (bfloat16) ms', '-' if one is None else f'{one:.1f}',
           '<= 32 ms', verdict(None if one is None else one <= 32)),
          ('ELWF + median 35 frames/s (best batch/precision)', '-' if elwf is None else
           f'{elwf:.1f}', '>= 15', verdict(None if elwf is None else elwf >= 15)),
          ('median 35 vs scipy', '-' if med is None else f'{med:.0f}x', '>= 20x',
           verdict(None if med is None else med >= 20))]


PARSERS = {'data': data, 'train': train, 'icp': icp, 'filters': filters,
           'inference': inference}

table = []
with open(os.path.join(logs, 'runs.tsv')) as f:
  for entry in f:
    name, rc, seconds, load = entry.rstrip('\n').split('\t')
    status = {'0': 'ok', 'missing': 'missing'}.get(rc, f'FAILED (exit {rc})')
    log = lines(name)
    parser = PARSERS.get(name)
    figures = parser(log) if parser and rc != 'missing' else []
    if not figures:
      tail = [ln for ln in log if ln.strip()][-1:] or ['-']
      figures = [('last line of output', tail[0][:70], '-', '-')]
    for i, (what, value, target, ok) in enumerate(figures):
      first = i == 0
      table.append((f'bench_{name}' if first else '', status if first else '',
                    f'{seconds} s, load {load}' if first else '', what, value, target, ok))

columns = ('program', 'status', 'wall time', 'figure', 'value', 'target', 'verdict')
widths = [max(len(c), *(len(r[i]) for r in table)) if table else len(c)
          for i, c in enumerate(columns)]
text = ['| ' + ' | '.join(c.ljust(w) for c, w in zip(columns, widths)) + ' |',
        '|' + '|'.join('-' * (w + 2) for w in widths) + '|']
text += ['| ' + ' | '.join(v.ljust(w) for v, w in zip(row, widths)) + ' |' for row in table]
summary = '\n'.join(text)
print('\n' + summary)
with open(os.path.join(logs, 'summary.md'), 'w') as f:
  f.write(summary + '\n')
print(f'\nfull outputs: {logs}/bench_*.log; this table: {logs}/summary.md')
failed = [r for r in table if r[1].startswith('FAILED')]
sys.exit(1 if failed else 0)
PYEOF
