#!/usr/bin/env bash
# Train the small preset on synthetic scenes generated on the fly, on CPU: pair network, then the fusion network's
# four stages, then export fp16 weights. Usage: scripts/train_small_synthetic.sh [RUNS_DIR] [THREADS]
# (a few hours on 2 cores; rerun the same command to resume both runs where they stopped).
set -euo pipefail
RUNS=${1:-runs}
THREADS=${2:-2}
DATA=(--data.synthetic-train 8 --data.synthetic-val 2 --data.synthetic-fps 10 --data.synthetic-frames 300)
COMMON=(--preset small --threads "$THREADS" --val-every 1000 --ckpt-every 500)

resume_flag() { [[ -f "$1/config.json" ]] && echo --resume || true; }

videomvs train pair --out "$RUNS/pair-small" "${COMMON[@]}" "${DATA[@]}" \
  --steps 20000 --freeze-backbone-steps 5000 --batch-size 8 $(resume_flag "$RUNS/pair-small")
videomvs train fusion --out "$RUNS/fusion-small" "${COMMON[@]}" "${DATA[@]}" --init-from "$RUNS/pair-small" \
  --cell-decoder-steps 2000 --fpn-encoder-steps 2000 --everything-steps 10000 --cell-finetune-steps 2000 \
  --batch-size 4 $(resume_flag "$RUNS/fusion-small")
videomvs export-weights "$RUNS/fusion-small" --out "$RUNS/fusion-small.safetensors" --fp16 --checkpoint best \
  --overwrite
