#!/usr/bin/env bash
# Runs the test suite (the README's test command). Sets up .venv/ on first use.
# Extra arguments go to pytest, e.g. `scripts/test.sh -k geometry -x`. The files run in 2 pytest
# processes side by side on a 2+ core machine (scripts/run_tests.py; VID2DEPTH_TEST_SHARDS=1 for
# one); arguments naming test files or folders run them in one process.
# pytest's exit code 5 (no tests collected) is a failure here, like any other non-zero code.
set -uo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
source "$ROOT/scripts/setup_env.sh" || { echo "scripts/test.sh: set-up failed" >&2; exit 1; }
set +e
cd "$ROOT"
"$PY" scripts/run_tests.py "$@"
rc=$?
if [ $rc -eq 5 ]; then
  echo "scripts/test.sh: pytest collected no tests (exit code 5); that is a failure" >&2
fi
exit $rc
