#!/usr/bin/env bash
# The README's main command: the whole chain end to end on the embedded default, a synthetic
# indoor RGB-D sequence rendered by gen_data/synthetic.py (no download):
#   render -> gen_data -> train the unflipped and the flipped model (ELWF's two members)
#   -> export SavedModels -> ELWF + median filter -> evaluation table + preview images.
# Usage: scripts/demo.sh [work folder, default ./demo_output]
# Idempotent: a rerun reuses every finished step (training resumes where it stopped).
# Set-up as scripts/test.sh: creates or reuses .venv/ and builds the native ops.
set -uo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
START=$(date +%s)
echo "[demo] vid2depth_indoor demo: under 15 minutes on a 2-core CPU, set-up included (a fresh"
echo "[demo] virtualenv install is 2-3 of them); a rerun reuses what is done."
source "$ROOT/scripts/setup_env.sh" || { echo "scripts/demo.sh: set-up failed" >&2; exit 1; }
set -euo pipefail
export TF_CPP_MIN_LOG_LEVEL="${TF_CPP_MIN_LOG_LEVEL:-2}"

WORK="$(realpath -m "${1:-./demo_output}")"
FLAGS_DIR="$ROOT/vid2depth_indoor/flagfiles"
NUM_FRAMES=200         # 6.7 s of hand-held camera at 30 Hz
SEED=0                 # any seed but config.SYNTHETIC_HELD_OUT_SEED
RENDER_W=320; RENDER_H=240
SAMPLE_EVERY=5         # the paper's one frame in five: 40 training frames, 160 test frames
# The flagfiles fix the network size (160x96), the loss and the step count.
IMG_W=$(sed -n 's/^--img_width=//p' "$FLAGS_DIR/synthetic_demo.flags")
IMG_H=$(sed -n 's/^--img_height=//p' "$FLAGS_DIR/synthetic_demo.flags")
FILTER_SIZE=17         # the paper's median 35 at 320x192, scaled to the demo's 160-pixel width
mkdir -p "$WORK"
LOGS="$WORK/logs"; mkdir -p "$LOGS"

step() { echo "[demo +$(( $(date +%s) - START ))s] $*"; }
# run LOG CMD...: the command's output goes to LOG; on failure its last lines are shown.
run() {
  local log="$1"; shift
  if ! "$@" >"$log" 2>&1; then
    tail -n 15 "$log" >&2
    echo "[demo] failed: $* (full output: $log)" >&2
    exit 1
  fi
}

SEQ="$WORK/sequence"
if [ ! -f "$SEQ/.demo_done" ]; then
  step "rendering $NUM_FRAMES synthetic frames (${RENDER_W}x$RENDER_H, seed $SEED) into $SEQ"
  run "$LOGS/synthetic.log" "$PY" "$ROOT/gen_data/synthetic.py" --output_dir="$SEQ" \
    --num_frames=$NUM_FRAMES --seed=$SEED --width=$RENDER_W --height=$RENDER_H
  tail -n 1 "$LOGS/synthetic.log"
  touch "$SEQ/.demo_done"
else
  step "reusing the synthetic sequence $SEQ"
fi

DATA="$WORK/data"
if [ ! -f "$DATA/.demo_done" ]; then
  # The rendered size's intrinsics (freiburg3's, scaled), from the sequence's own synthetic.json.
  INTRINSICS=$("$PY" -c 'import json, sys
k = json.load(open(sys.argv[1]))["intrinsics"]
print(f"{k[0][0]},{k[1][1]},{k[0][2]},{k[1][2]}")' "$SEQ/synthetic.json")
  step "gen_data: snippets at ${IMG_W}x$IMG_H and the test list into $DATA"
  run "$LOGS/gen_data.log" "$PY" "$ROOT/gen_data/gen_data.py" --dataset_name=tum \
    --dataset_dir="$SEQ" --data_dir="$DATA" --img_width="$IMG_W" --img_height="$IMG_H" \
    --seq_length=3 --sample_every=$SAMPLE_EVERY --intrinsics="$INTRINSICS"
  tail -n 1 "$LOGS/gen_data.log"
  touch "$DATA/.demo_done"
else
  step "reusing the snippets in $DATA"
fi

for MEMBER in unflipped flipped; do
  FLAGFILE="$FLAGS_DIR/synthetic_demo.flags"
  [ "$MEMBER" = flipped ] && FLAGFILE="$FLAGS_DIR/synthetic_demo_flipped.flags"
  CKPT="$WORK/checkpoints/$MEMBER"
  if [ ! -f "$CKPT/.demo_done" ]; then
    step "training the $MEMBER model ($(basename "$FLAGFILE"); progress in $LOGS/train_$MEMBER.log)"
    # Progress lines (steps/s, ETA) are shown as they come; everything goes to the log.
    if ! "$PY" -u "$ROOT/vid2depth_indoor/train.py" --flagfile="$FLAGFILE" --data_dir="$DATA" \
        --checkpoint_dir="$CKPT" 2>&1 | tee "$LOGS/train_$MEMBER.log" |
        grep --line-buffered -E '^(step |done at|batch-norm|resuming|error)'; then
      echo "[demo] training failed (full output: $LOGS/train_$MEMBER.log)" >&2
      exit 1
    fi
    touch "$CKPT/.demo_done"
  else
    step "reusing the trained $MEMBER model in $CKPT"
  fi
  EXPORT="$WORK/savedmodels/$MEMBER"
  if [ ! -f "$EXPORT/.demo_done" ] || [ "$CKPT/.demo_done" -nt "$EXPORT/.demo_done" ]; then
    step "exporting $MEMBER -> $EXPORT (batch norm in inference mode, export's default)"
    run "$LOGS/export_$MEMBER.log" "$PY" "$ROOT/vid2depth_indoor/export.py" \
      --checkpoint_dir="$CKPT" --export_dir="$EXPORT" --overwrite
    touch "$EXPORT/.demo_done"
  fi
done

U="$WORK/savedmodels/unflipped"; F="$WORK/savedmodels/flipped"
PRED="$WORK/predictions"
predict() {  # predict NAME MODEL_DIRS FILTER
  local out="$PRED/$1"
  if [ ! -f "$out/.demo_done" ] || [ "$U/.demo_done" -nt "$out/.demo_done" ] ||
     [ "$F/.demo_done" -nt "$out/.demo_done" ]; then
    step "predicting $1 (elwf_inference.py --model_dirs=$2 --filter=$3)"
    rm -rf "$out"
    run "$LOGS/predict_$1.log" "$PY" "$ROOT/vid2depth_indoor/elwf_inference.py" \
      --model_dirs="$2" --input="$DATA/test.txt" --output_dir="$out" --filter="$3" \
      --filter_size=$FILTER_SIZE
    touch "$out/.demo_done"
  fi
}
predict ours "$U" none
predict ours_elwf "$U,$F" none
predict ours_elwf_median "$U,$F" median

step "evaluating against the rendered depth"
METHODS="Ours=$PRED/ours,Ours + ELWF=$PRED/ours_elwf"
METHODS+=",Ours + ELWF + median $FILTER_SIZE=$PRED/ours_elwf_median"
run "$LOGS/evaluate.log" "$PY" "$ROOT/vid2depth_indoor/evaluate.py" --test_list="$DATA/test.txt" \
  --dataset=synthetic --markdown="$WORK/results.md" --output_csv="$WORK/frames.csv" \
  --predictions="$METHODS"
echo
sed '/^per-frame results\|^tables (Markdown)/d' "$LOGS/evaluate.log"
echo
step "done in $(( $(date +%s) - START )) s. Table: $WORK/results.md (per frame: $WORK/frames.csv)"
echo "[demo] preview images (colour-mapped disparity, vid2depth's style):"
for NAME in ours ours_elwf ours_elwf_median; do
  echo "[demo]   $PRED/$NAME/preview/"
done
echo "[demo] SavedModels: $U, $F; the paper's full experiments: scripts/paper_experiments.py"
