#!/usr/bin/env bash
# The README's main command: the whole chain end to end on the embedded default, a synthetic
# indoor RGB-D sequence rendered by gen_data/synthetic.py (no download):
#   render -> gen_data -> train the unflipped and the flipped model (ELWF's two members)
#   -> export SavedModels -> ELWF + median filter -> evaluation table, preview images, an example
#   grid (examples.png) and the unflipped model's learning curve (learning_curve.png; both need
#   matplotlib, the `charts` extra).
# Usage: scripts/demo.sh [work folder, default ./demo_output] [training seed]
#   The training seed (train.py --seed: initial weights and snippet order) defaults to the
#   flagfiles' (train.py's default, 8964); README "The demo" reports three seeds.
# Training settings come from the flagfiles (synthetic_demo.flags, synthetic_demo_flipped.flags)
# at every run. Idempotent: a rerun reuses every finished step whose settings are unchanged
# (each step's .demo_done marker records them); a step whose settings or inputs changed, e.g.
# after a flagfile edit, is redone, and so is everything after it. An interrupted training
# resumes where it stopped.
# For the tests only: VID2DEPTH_DEMO_FLAGS_DIR (another folder with the two flagfiles) and
# VID2DEPTH_DEMO_FRAMES (fewer rendered frames) make a tiny run.
# Set-up as scripts/test.sh: creates or reuses .venv/ and builds the native ops.
set -uo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
START=$(date +%s)
echo "[demo] vid2depth_indoor demo: about 15 minutes on a 2-core CPU, set-up included (a fresh"
echo "[demo] virtualenv install is about 2 of them); a rerun reuses what is done."
source "$ROOT/scripts/setup_env.sh" || { echo "scripts/demo.sh: set-up failed" >&2; exit 1; }
set -euo pipefail
export TF_CPP_MIN_LOG_LEVEL="${TF_CPP_MIN_LOG_LEVEL:-2}"

WORK="$(realpath -m "${1:-./demo_output}")"
TRAIN_SEED="${2:-}"
if [ -n "$TRAIN_SEED" ] && ! [[ "$TRAIN_SEED" =~ ^[0-9]+$ ]]; then
  echo "[demo] training seed '$TRAIN_SEED' is not a non-negative integer (usage: scripts/demo.sh" \
    "[work folder] [training seed])" >&2
  exit 2
fi
FLAGS_DIR="$(realpath -m "${VID2DEPTH_DEMO_FLAGS_DIR:-$ROOT/vid2depth_indoor/flagfiles}")"
NUM_FRAMES="${VID2DEPTH_DEMO_FRAMES:-200}"  # 200: 6.7 s of hand-held camera at 30 Hz
SEED=0                 # the rendered room's: any seed but config.SYNTHETIC_HELD_OUT_SEED
RENDER_W=320; RENDER_H=240
SAMPLE_EVERY=5         # the paper's one frame in five: 40 training frames, 160 test frames
# The flagfiles fix the network size (160x96), the loss and the step count; read at every run.
# train_flags FLAGFILE: its flags one a line, nested --flagfile= expanded as train.py does.
train_flags() {
  "$PY" -c 'import sys
from vid2depth_indoor import app_flags
print("\n".join(app_flags.expand_flagfiles(["--flagfile=" + sys.argv[1]])))' "$1"
}
# flag_value NAME FLAGS: the value of the last --NAME= line in FLAGS (absl: the last one wins).
flag_value() { printf '%s\n' "$2" | sed -n "s/^--$1=//p" | tail -n 1; }
UNFLIPPED_FLAGS="$(train_flags "$FLAGS_DIR/synthetic_demo.flags")"
FLIPPED_FLAGS="$(train_flags "$FLAGS_DIR/synthetic_demo_flipped.flags")"
IMG_W=$(flag_value img_width "$UNFLIPPED_FLAGS")
IMG_H=$(flag_value img_height "$UNFLIPPED_FLAGS")
SEQ_LENGTH=$(flag_value seq_length "$UNFLIPPED_FLAGS")
TRAIN_STEPS=$(flag_value train_steps "$UNFLIPPED_FLAGS")
for NAME in IMG_W IMG_H SEQ_LENGTH TRAIN_STEPS; do
  [[ "${!NAME}" =~ ^[0-9]+$ ]] || { echo "[demo] $FLAGS_DIR/synthetic_demo.flags: no" \
    "--img_width, --img_height, --seq_length or --train_steps (the demo reads them)" >&2; exit 1; }
done
for NAME in img_width img_height seq_length; do
  [ "$(flag_value $NAME "$FLIPPED_FLAGS")" = "$(flag_value $NAME "$UNFLIPPED_FLAGS")" ] || {
    echo "[demo] the two flagfiles differ in --$NAME: ELWF's members need the same" >&2; exit 1; }
done
# The paper's median 35 at 320x192, scaled to the network width (17 at 160), odd.
FILTER_SIZE=$(( (35 * IMG_W / 320) | 1 ))
# Validation while training (learning_curve.png): about 8 times over a run, on 40 test frames.
VAL_MAX_FRAMES=40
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
# Markers: DIR/.demo_done holds the settings DIR was made with. needs_run DIR SETTINGS [INPUT...]:
# true when DIR is not done, was done with other settings, or an INPUT folder was redone since.
needs_run() {
  local dir="$1" settings="$2"; shift 2
  [ -f "$dir/.demo_done" ] && [ "$(cat "$dir/.demo_done")" = "$settings" ] || return 0
  local input
  for input in "$@"; do
    [ "$input/.demo_done" -nt "$dir/.demo_done" ] && return 0
  done
  return 1
}
mark_done() { printf '%s\n' "$2" >"$1/.demo_done"; }

SEQ="$WORK/sequence"
SEQ_SETTINGS="synthetic.py --num_frames=$NUM_FRAMES --seed=$SEED"
SEQ_SETTINGS+=" --width=$RENDER_W --height=$RENDER_H"
if needs_run "$SEQ" "$SEQ_SETTINGS"; then
  step "rendering $NUM_FRAMES synthetic frames (${RENDER_W}x$RENDER_H, seed $SEED) into $SEQ"
  rm -rf "$SEQ"
  run "$LOGS/synthetic.log" "$PY" "$ROOT/gen_data/synthetic.py" --output_dir="$SEQ" \
    --num_frames=$NUM_FRAMES --seed=$SEED --width=$RENDER_W --height=$RENDER_H
  tail -n 1 "$LOGS/synthetic.log"
  mark_done "$SEQ" "$SEQ_SETTINGS"
else
  step "reusing the synthetic sequence $SEQ"
fi

DATA="$WORK/data"
# The indoor recipe's gen_data half (wider snippet baselines, weak rectification estimated from
# the images), at the demo's network size and sampling.
GEN_FLAGFILE="$ROOT/gen_data/flagfiles/indoor_cpu.flags"
GEN_FLAGS="$(train_flags "$GEN_FLAGFILE" | tr '\n' ' ')"
DATA_SETTINGS="gen_data.py $GEN_FLAGS--img_width=$IMG_W --img_height=$IMG_H"
DATA_SETTINGS+=" --seq_length=$SEQ_LENGTH --sample_every=$SAMPLE_EVERY"
if needs_run "$DATA" "$DATA_SETTINGS" "$SEQ"; then
  # The rendered size's intrinsics (freiburg3's, scaled), from the sequence's own synthetic.json.
  INTRINSICS=$("$PY" -c 'import json, sys
k = json.load(open(sys.argv[1]))["intrinsics"]
print(f"{k[0][0]},{k[1][1]},{k[0][2]},{k[1][2]}")' "$SEQ/synthetic.json")
  step "gen_data: snippets at ${IMG_W}x$IMG_H and the test list into $DATA"
  rm -rf "$DATA"
  run "$LOGS/gen_data.log" "$PY" "$ROOT/gen_data/gen_data.py" --flagfile="$GEN_FLAGFILE" \
    --dataset_name=tum --dataset_dir="$SEQ" --data_dir="$DATA" \
    --img_width="$IMG_W" --img_height="$IMG_H" \
    --seq_length="$SEQ_LENGTH" --sample_every=$SAMPLE_EVERY --intrinsics="$INTRINSICS"
  tail -n 1 "$LOGS/gen_data.log"
  mark_done "$DATA" "$DATA_SETTINGS"
else
  step "reusing the snippets in $DATA"
fi

for MEMBER in unflipped flipped; do
  FLAGFILE="$FLAGS_DIR/synthetic_demo.flags"; MEMBER_FLAGS="$UNFLIPPED_FLAGS"
  if [ "$MEMBER" = flipped ]; then
    FLAGFILE="$FLAGS_DIR/synthetic_demo_flipped.flags"; MEMBER_FLAGS="$FLIPPED_FLAGS"
  fi
  CKPT="$WORK/checkpoints/$MEMBER"
  MEMBER_STEPS=$(flag_value train_steps "$MEMBER_FLAGS")
  VAL_FREQ=$(( (MEMBER_STEPS + 7) / 8 )); [ "$VAL_FREQ" -ge 1 ] || VAL_FREQ=1
  # The member's own flags after its flagfile: the training seed, when given, and validation.
  # Only the unflipped member validates: its curve is the one drawn (validation changes no
  # weight; skipping it saved the flipped member about 20 s).
  MEMBER_ARGS=(); VAL_TEXT="no validation"
  [ -z "$TRAIN_SEED" ] || { MEMBER_ARGS+=(--seed="$TRAIN_SEED"); VAL_TEXT="seed $TRAIN_SEED, $VAL_TEXT"; }
  if [ "$MEMBER" = unflipped ]; then
    MEMBER_ARGS+=(--val_list="$DATA/test.txt" --val_freq=$VAL_FREQ --val_max_frames=$VAL_MAX_FRAMES)
    VAL_TEXT="${VAL_TEXT%no validation}validating every $VAL_FREQ"
  fi
  # The settings: the flagfile's flags as train.py reads them, then the demo's own.
  TRAIN_SETTINGS="$MEMBER_FLAGS"$'\n'"$(printf '%s\n' ${MEMBER_ARGS[@]+"${MEMBER_ARGS[@]}"})"
  if needs_run "$CKPT" "$TRAIN_SETTINGS" "$DATA"; then
    # An interrupted run resumes; one with other settings or older data starts afresh.
    if [ -d "$CKPT" ] && { [ "$(cat "$CKPT/.demo_started" 2>/dev/null)" != "$TRAIN_SETTINGS" ] ||
                           [ "$DATA/.demo_done" -nt "$CKPT/.demo_started" ]; }; then
      step "settings or data changed since $CKPT was trained: training $MEMBER afresh"
      rm -rf "$CKPT"
    fi
    mkdir -p "$CKPT"; printf '%s\n' "$TRAIN_SETTINGS" >"$CKPT/.demo_started"
    step "training the $MEMBER model ($(basename "$FLAGFILE"), $MEMBER_STEPS steps, $VAL_TEXT;" \
      "progress in $LOGS/train_$MEMBER.log)"
    # Progress lines (steps/s, ETA, validation) are shown as they come; all goes to the log.
    if ! "$PY" -u "$ROOT/vid2depth_indoor/train.py" --flagfile="$FLAGFILE" --data_dir="$DATA" \
        --checkpoint_dir="$CKPT" ${MEMBER_ARGS[@]+"${MEMBER_ARGS[@]}"} 2>&1 |
        tee "$LOGS/train_$MEMBER.log" |
        grep --line-buffered -E '^(step |val step |done at|batch-norm|resuming|error|learning_c)'
    then
      echo "[demo] training failed (full output: $LOGS/train_$MEMBER.log)" >&2
      exit 1
    fi
    mark_done "$CKPT" "$TRAIN_SETTINGS"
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
  local out="$PRED/$1" settings="--model_dirs=$2 --filter=$3 --filter_size=$FILTER_SIZE"
  if needs_run "$out" "$settings" "$U" "$F" "$DATA"; then
    step "predicting $1 (elwf_inference.py --model_dirs=$2 --filter=$3)"
    rm -rf "$out"
    run "$LOGS/predict_$1.log" "$PY" "$ROOT/vid2depth_indoor/elwf_inference.py" \
      --model_dirs="$2" --input="$DATA/test.txt" --output_dir="$out" --filter="$3" \
      --filter_size=$FILTER_SIZE
    mark_done "$out" "$settings"
  fi
}
# The three prediction sets side by side: most of each program's time is single-threaded
# start-up (TensorFlow's import, loading the SavedModels), which the others' inference overlaps
# (measured 111 s one after another, 70 s side by side).
PIDS=()
predict ours "$U" none & PIDS+=($!)
predict ours_elwf "$U,$F" none & PIDS+=($!)
predict ours_elwf_median "$U,$F" median & PIDS+=($!)
for PID in "${PIDS[@]}"; do wait "$PID" || { kill "${PIDS[@]}" 2>/dev/null; exit 1; }; done

step "evaluating against the rendered depth"
METHODS="Ours=$PRED/ours,Ours + ELWF=$PRED/ours_elwf"
METHODS+=",Ours + ELWF + median $FILTER_SIZE=$PRED/ours_elwf_median"
run "$LOGS/evaluate.log" "$PY" "$ROOT/vid2depth_indoor/evaluate.py" --test_list="$DATA/test.txt" \
  --dataset=synthetic --markdown="$WORK/results.md" --output_csv="$WORK/frames.csv" \
  --predictions="$METHODS"
echo
sed '/^per-frame results\|^tables (Markdown)/d' "$LOGS/evaluate.log"
echo
# Pictures: the example grid and the unflipped model's learning curve (matplotlib: `charts`).
rm -f "$WORK/examples.png" "$WORK/learning_curve.png"
CURVE="$WORK/checkpoints/unflipped/learning_curve.png"
if "$PY" -c 'import matplotlib' 2>/dev/null; then
  run "$LOGS/examples.log" "$PY" "$ROOT/scripts/example_grid.py" --test_list="$DATA/test.txt" \
    --output="$WORK/examples.png" --num_examples=4 --dataset=synthetic \
    --predictions="Ours=$PRED/ours,Ours + ELWF + median $FILTER_SIZE=$PRED/ours_elwf_median"
  echo "[demo] example frames (input | ground truth | Ours | Ours + ELWF + median):" \
    "$WORK/examples.png"
  if [ -f "$CURVE" ]; then
    cp "$CURVE" "$WORK/learning_curve.png"
    echo "[demo] learning curve of the unflipped model (AbsRel, d<1.25 against step):" \
      "$WORK/learning_curve.png (history: $WORK/checkpoints/unflipped/val_history.csv)"
  else
    echo "[demo] no learning curve: $CURVE is missing (see $LOGS/train_unflipped.log)" >&2
  fi
else
  echo "[demo] examples.png and learning_curve.png not drawn: matplotlib is not installed" \
    "(pip install -e .[charts]); validation numbers: $WORK/checkpoints/unflipped/val_history.csv"
fi
step "done in $(( $(date +%s) - START )) s. Table: $WORK/results.md (per frame: $WORK/frames.csv)"
echo "[demo] preview images (colour-mapped disparity, vid2depth's style):"
for NAME in ours ours_elwf ours_elwf_median; do
  echo "[demo]   $PRED/$NAME/preview/"
done
echo "[demo] SavedModels: $U, $F; the paper's full experiments: scripts/paper_experiments.py"
