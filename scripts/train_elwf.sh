#!/usr/bin/env bash
# ELWF end to end: trains the unflipped and the flipped model from ONE flagfile, exports both as
# SavedModels, and runs ELWF + filter on the test split (<data_dir>/test.txt).
#
#   scripts/train_elwf.sh FLAGFILE DATA_DIR OUT_DIR [extra train.py flags ...]
#
# e.g. on the synthetic sequence with few steps:
#   scripts/train_elwf.sh vid2depth_indoor/flagfiles/synthetic_demo.flags /tmp/syn_data /tmp/elwf \
#       --train_steps=5 --recalibrate_bn_steps=0
#
#   1. python vid2depth_indoor/train.py --flagfile=FLAGFILE --data_dir=DATA_DIR \
#          --checkpoint_dir=OUT_DIR/unflipped [extra flags]            (and again with
#          --flip_images into OUT_DIR/flipped)
#   2. python vid2depth_indoor/export.py for both -> OUT_DIR/export/{unflipped,flipped}
#   3. python vid2depth_indoor/elwf_inference.py --model_dirs=<both> --input=DATA_DIR/test.txt
#          --output_dir=OUT_DIR/predictions --export_dir=OUT_DIR/export/elwf  [ELWF_FLAGS]
#
# Extra arguments go to train.py only (e.g. --train_steps, --img_height/--img_width: these must
# match the strips gen_data wrote). Environment:
#   PY          python to use (default: .venv/bin/python, set up by scripts/setup_env.sh)
#   EXPORT_FLAGS  extra export.py flags (e.g. "--precision=bfloat16")
#   ELWF_FLAGS    extra elwf_inference.py flags (default "--filter=median --filter_size=35
#                 --depth_png"; e.g. "--filter=none" where the filters op library is not built)
# Rerunning resumes training from the checkpoints in OUT_DIR and replaces the exports.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
if [ $# -lt 3 ]; then
  sed -n '2,9p' "$0" | sed 's/^# \{0,1\}//' >&2
  exit 2
fi
FLAGFILE="$1"; DATA_DIR="$2"; OUT_DIR="$3"; shift 3
PY="${PY:-$ROOT/.venv/bin/python}"
EXPORT_FLAGS="${EXPORT_FLAGS:-}"
ELWF_FLAGS="${ELWF_FLAGS:---filter=median --filter_size=35 --depth_png}"

[ -f "$FLAGFILE" ] || { echo "train_elwf.sh: flagfile $FLAGFILE not found" >&2; exit 1; }
[ -f "$DATA_DIR/train.txt" ] || {
  echo "train_elwf.sh: $DATA_DIR/train.txt not found; run gen_data/gen_data.py first" >&2; exit 1; }
[ -f "$DATA_DIR/test.txt" ] || {
  echo "train_elwf.sh: $DATA_DIR/test.txt not found; gen_data writes it with the strips" >&2; exit 1; }
[ -x "$PY" ] || { echo "train_elwf.sh: $PY not found; run scripts/setup_env.sh (or set PY)" >&2; exit 1; }

mkdir -p "$OUT_DIR"
cd "$ROOT"
for member in unflipped flipped; do
  flip=()
  [ "$member" = flipped ] && flip=(--flip_images)
  echo "== [$member] training into $OUT_DIR/$member"
  "$PY" vid2depth_indoor/train.py --flagfile="$FLAGFILE" --data_dir="$DATA_DIR" \
      --checkpoint_dir="$OUT_DIR/$member" "${flip[@]}" "$@"
  echo "== [$member] exporting to $OUT_DIR/export/$member"
  # shellcheck disable=SC2086  # EXPORT_FLAGS is a list of flags.
  "$PY" vid2depth_indoor/export.py --checkpoint_dir="$OUT_DIR/$member" \
      --export_dir="$OUT_DIR/export/$member" --overwrite $EXPORT_FLAGS
done

echo "== ELWF on $DATA_DIR/test.txt -> $OUT_DIR/predictions"
# shellcheck disable=SC2086  # ELWF_FLAGS is a list of flags.
"$PY" vid2depth_indoor/elwf_inference.py \
    --model_dirs="$OUT_DIR/export/unflipped,$OUT_DIR/export/flipped" \
    --input="$DATA_DIR/test.txt" --output_dir="$OUT_DIR/predictions" \
    --export_dir="$OUT_DIR/export/elwf" --overwrite $ELWF_FLAGS
echo "== done: predictions in $OUT_DIR/predictions, ELWF pipeline SavedModel in $OUT_DIR/export/elwf"
