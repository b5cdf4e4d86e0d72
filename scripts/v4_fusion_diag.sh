#!/usr/bin/env bash
# Why fusion-1 lost (issue 26; TRAINING.md, "Diagnosis of fusion-1", written before these arms ran): short fusion
# arms from pair-1's carried weights, equal steps, the same data order, scored like the ablation's arms.
#
#   scripts/v4_fusion_diag.sh            (from the repository root, after scripts/v4_long.sh has rendered the frames
#                                         of seeds 2000-2199 into runs/v4-long/frames)
#
# Arms, one process each, one per core (in parallel): f-control (fusion-1's data: scale augmentation 0.5-2.0) and
# f-noscale (the default scale augmentation of v3 and the official pipeline). Both: stages cell_decoder 100,
# fpn_encoder 100, everything 800 (no cell_finetune), batch 2, lr 2e-4 cosine. Records go to
# benchmarks/results/v4_fusion_diag.jsonl. Environment: V4D_ROOT (runs/v4-diag), V4D_STEPS_SCALE (1), VIDEOMVS, PYTHON.
set -euo pipefail
export OMP_NUM_THREADS=1 NUMBA_NUM_THREADS=1
ROOT=${V4D_ROOT:-runs/v4-diag}
RESULTS=${V4D_RESULTS:-benchmarks/results/v4_fusion_diag.jsonl}
SCALE=${V4D_STEPS_SCALE:-1}
VM=${VIDEOMVS:-.venv/bin/videomvs}
PY=${PYTHON:-.venv/bin/python}
# shellcheck source=scripts/v4_lib.sh
source "$(dirname "${BASH_SOURCE[0]}")/v4_lib.sh"
steps() { "$PY" -c "import sys; print(max(1, round(float(sys.argv[1]) * float(sys.argv[2]))))" "$1" "$SCALE"; }
declare -A ARM_DATA=( [f-control]="--data.scale-range 0.5 2.0 --data.scale-range-narrow None" [f-noscale]="" )
DATA=(--data.world mix --data.rooms-fraction 0.75 --data.synthetic-train 200 --data.synthetic-seed 2000
      --data.synthetic-frames 120 --data.synthetic-fps 10 --data.cache-frames 0 --data.workers 1
      --data.frame-cache runs/v4-long/frames --data.live-scenes 16 --data.val-split runs/v4/val/val.txt --data.val-samples 48)
arm() {  # arm NAME CORE
  local run="$ROOT/$1" w="$ROOT/weights/$1.safetensors"
  v4_recorded "$RESULTS" "$1" "$SCALE" && return 0
  if [ ! -f "$run/.done" ]; then
    local resume=() t0=$SECONDS; compgen -G "$run/checkpoints/step_*.pt" > /dev/null && resume=(--resume)
    # shellcheck disable=SC2086
    taskset -c "$2" "$VM" train fusion --preset small --threads 1 --amp auto --arch.backbone efficientnet-lite0 \
      --cost-loss-weight 1.0 --preview-every 0 --no-progress --seed 0 --ckpt-every 50 --keep-checkpoints 2 \
      --init-from campaign/v4/pair-1.safetensors --init-decoder --bn-recalibration-batches 20 "${DATA[@]}" ${ARM_DATA[$1]} \
      --batch-size 2 --lr 2e-4 --lr-schedule cosine --warmup-steps "$(steps 50)" --stages cell_decoder fpn_encoder everything \
      --cell-decoder-steps "$(steps 100)" --fpn-encoder-steps "$(steps 100)" --everything-steps "$(steps 800)" \
      --val-every "$(steps 250)" --out "$run" "${resume[@]}"
    echo "wall_s=$((SECONDS - t0))" > "$run/.done"  # of the last training command (a resumed arm: its last part)
  fi
  mkdir -p "$ROOT/weights"
  [ -f "$w" ] || "$VM" export-weights "$run" --checkpoint last --out "$w"
  VM=$VM taskset -c "$2" bash -c "$(declare -f v4_score); PY=$PY VM=$VM v4_score '$ROOT/eval/$1' runs/v4/val fusion '$w'"
  "$PY" benchmarks/v4_record.py "$ROOT" "$1" "$SCALE" "${ARM_DATA[$1]:-default scale augmentation}; last checkpoint" >> "$RESULTS"
}
arm f-control 0 > "$ROOT.f-control.log" 2>&1 &
a=$!
arm f-noscale 1 > "$ROOT.f-noscale.log" 2>&1 &
b=$!
wait "$a"; wait "$b"
"$PY" benchmarks/v4_record.py --table "$RESULTS"
