#!/usr/bin/env bash
# Why fusion-1 lost (issue 26; TRAINING.md, "Diagnosis of fusion-1", written before these arms ran): short fusion
# arms from pair-1's carried weights, equal steps, the same data order, scored like the ablation's arms.
#
#   scripts/v4_fusion_diag.sh            (from the repository root)
#
# First the frames of the 200 scenes (seeds 2000-2199, as leg fusion-1) are rendered into the frame cache, one
# prerender process per core (about 17 min on the 2-core Zen 4; frames already there are not rendered again).
#
# Two arms of V4D_ARMS, one process each, one per core (in parallel): f-control (fusion-1's data: scale augmentation
# 0.5-2.0), f-noscale (the default scale augmentation of v3 and the official pipeline; run on 2026-12-24 at scale
# 0.5), f-lowlr (f-control at lr 5e-5), f-fbn and f-fbn-lowlr (f-control and f-lowlr with --freeze-bn). All: stages cell_decoder 100, fpn_encoder 100, everything 800 (no
# cell_finetune), batch 2, lr 2e-4 cosine (f-lowlr: 5e-5). Records go to benchmarks/results/v4_fusion_diag.jsonl.
# Environment: V4D_ARMS ("f-control f-lowlr"), V4D_ROOT (runs/v4-diag; V4D_ROOT/xS at a step scale S other than 1),
# V4D_STEPS_SCALE (1), V4D_CORES ("0 1": the
# two arms' cores; "none none": not pinned), V4D_VAL (runs/v4/val: the validation set), V4D_FRAMES
# (runs/v4-long/frames: the frame cache), V4D_RENDER (1; 0: no prerender), VIDEOMVS, PYTHON.
set -euo pipefail
export OMP_NUM_THREADS=1 NUMBA_NUM_THREADS=1
ROOT=${V4D_ROOT:-runs/v4-diag}
RESULTS=${V4D_RESULTS:-benchmarks/results/v4_fusion_diag.jsonl}
SCALE=${V4D_STEPS_SCALE:-1}
[ "$SCALE" = 1 ] || ROOT=$ROOT/x$SCALE  # a run at another step scale never resumes or reuses a full one's folders
VAL=${V4D_VAL:-runs/v4/val}
VM=${VIDEOMVS:-.venv/bin/videomvs}
PY=${PYTHON:-.venv/bin/python}
# shellcheck source=scripts/v4_lib.sh
source "$(dirname "${BASH_SOURCE[0]}")/v4_lib.sh"
WIDE="--data.scale-range 0.5 2.0 --data.scale-range-narrow None"
declare -A ARM_DATA=( [f-control]=$WIDE [f-noscale]="" [f-lowlr]=$WIDE [f-fbn]=$WIDE [f-fbn-lowlr]=$WIDE )
declare -A ARM_LR=( [f-control]=2e-4 [f-noscale]=2e-4 [f-lowlr]=5e-5 [f-fbn]=2e-4 [f-fbn-lowlr]=5e-5 )  # all stages
declare -A ARM_EXTRA=( [f-fbn]=--freeze-bn [f-fbn-lowlr]=--freeze-bn )  # every BatchNorm in eval mode, affine frozen
DATA=(--data.world mix --data.rooms-fraction 0.75 --data.synthetic-train 200 --data.synthetic-seed 2000
      --data.synthetic-frames 120 --data.synthetic-fps 10 --data.cache-frames 0 --data.workers 1
      --data.frame-cache "${V4D_FRAMES:-runs/v4-long/frames}" --data.live-scenes 16 --data.val-split "$VAL/val.txt"
      --data.val-samples 48)
arm() {  # arm NAME CORE
  local run="$ROOT/$1" w="$ROOT/weights/$1.safetensors"
  v4_recorded "$RESULTS" "$1" "$SCALE" && return 0
  if [ ! -f "$run/.done" ]; then
    local resume=() t0=$SECONDS; compgen -G "$run/checkpoints/step_*.pt" > /dev/null && resume=(--resume)
    # shellcheck disable=SC2086
    $(on "$2") "$VM" train fusion --preset small --threads 1 --amp auto --arch.backbone efficientnet-lite0 \
      --cost-loss-weight 1.0 --preview-every 0 --no-progress --seed 0 --ckpt-every 50 --keep-checkpoints 2 \
      --init-from campaign/v4/pair-1.safetensors --init-decoder --bn-recalibration-batches 20 "${DATA[@]}" ${ARM_DATA[$1]} ${ARM_EXTRA[$1]:-} \
      --batch-size 2 --lr "${ARM_LR[$1]}" --lr-schedule cosine --warmup-steps "$(steps 50)" --stages cell_decoder fpn_encoder everything \
      --cell-decoder-steps "$(steps 100)" --fpn-encoder-steps "$(steps 100)" --everything-steps "$(steps 800)" \
      --val-every "$(steps 250)" --out "$run" "${resume[@]}"
    echo "wall_s=$((SECONDS - t0))" > "$run/.done"  # of the last training command (a resumed arm: its last part)
  fi
  mkdir -p "$ROOT/weights"
  [ -f "$w" ] || "$VM" export-weights "$run" --checkpoint last --out "$w"
  $(on "$2") env PY="$PY" VM="$VM" bash -c "$(declare -f v4_score); v4_score '$ROOT/eval/$1' '$VAL' fusion '$w'"
  # the two arms may end together: one record at a time, or their lines can run into one
  flock "$ROOT/.record.lock" "$PY" benchmarks/v4_record.py "$ROOT" "$1" "$SCALE" "${ARM_DATA[$1]:-default scale augmentation}; lr ${ARM_LR[$1]}${ARM_EXTRA[$1]:+; ${ARM_EXTRA[$1]}}; last checkpoint" >> "$RESULTS"
}
read -r one two <<< "${V4D_ARMS:-f-control f-lowlr}"
read -r core1 core2 <<< "${V4D_CORES:-0 1}"
mkdir -p "$(dirname "$ROOT")"
if [ "${V4D_RENDER:-1}" = 1 ]; then
  pids=() cores=("$core1" "$core2")
  for k in 0 1; do
    $(on "${cores[$k]}") "$VM" prerender "${DATA[@]}" --part "$k" --parts 2 --no-progress &
    pids+=($!)
  done
  for p in "${pids[@]}"; do wait "$p"; done
fi
"$(dirname "${BASH_SOURCE[0]}")/v4_poll_cpu.sh" "$ROOT/cpu.log" > /dev/null 2>&1 &  # the arms' CPU time (rule L4)
poll=$!
arm "$one" "$core1" > "$ROOT.$one.log" 2>&1 &
a=$!
arm "$two" "$core2" > "$ROOT.$two.log" 2>&1 &
b=$!
wait "$a"; wait "$b"
kill "$poll" 2> /dev/null || true
"$PY" benchmarks/v4_record.py --table "$RESULTS"
