#!/usr/bin/env bash
# The v4 campaign, step 3: the ablation of issue 26 (TRAINING.md, "v4 campaign: plan and rules").
#
#   scripts/v4_campaign.sh [val|pair|fusion|eval|summary|all]      (default: all; run from the repository root)
#
# Idempotent: a finished arm (RUN/.done) is skipped, a partial one is resumed with --resume from its newest
# checkpoint (a run killed before its first checkpoint starts again), a finished evaluation is not redone. One
# core: every command runs with --threads 1 --data.workers 1. Everything goes under $V4_ROOT (runs/v4).
#
# Across sessions. A session's machine is new and runs/ is gone, so each arm is trained, evaluated and recorded
# before the next starts: its result (the validation metrics, the reliance, the CPU, the precision, the wall time)
# is appended to $V4_RESULTS (benchmarks/results/v4_ablation.jsonl, tracked: commit it), and an arm recorded
# there with the same step scale is not run again. The fusion arms start from pair-v3's checkpoint, so a session
# that runs them trains pair-v3 again when its run folder is gone (it is then not recorded twice).
#
# Environment:
#   V4_ROOT          output folder (default runs/v4)
#   V4_STEPS_SCALE   multiplies every step count (smoke test: 0.01)
#   V4_TRAIN_SCENES  training scenes per arm (default 40, as v3)
#   V4_FRAMES        frames per training scene (default 240) and V4_VAL_FRAMES per validation scene (default 120)
#   V4_VAL_SEEDS     validation seeds per world (default 4)
#   V4_ARMS          only these arms (space-separated names; default all)
#   V4_AMP           --amp of every run (default auto: bf16 on CPUs with native bf16, as v3 ran; else float32)
#   V4_RESULTS       the arms' results, one JSON line each (default benchmarks/results/v4_ablation.jsonl)
#   VIDEOMVS, PYTHON the CLI and the interpreter (default .venv/bin/videomvs, .venv/bin/python)
set -euo pipefail

ROOT=${V4_ROOT:-runs/v4}
RESULTS=${V4_RESULTS:-benchmarks/results/v4_ablation.jsonl}
SCALE=${V4_STEPS_SCALE:-1}
TRAIN_SCENES=${V4_TRAIN_SCENES:-40}
FRAMES=${V4_FRAMES:-240}
VAL_FRAMES=${V4_VAL_FRAMES:-120}
VAL_SEEDS=${V4_VAL_SEEDS:-4}
VM=${VIDEOMVS:-.venv/bin/videomvs}
PY=${PYTHON:-.venv/bin/python}
# shellcheck source=scripts/v4_lib.sh
source "$(dirname "${BASH_SOURCE[0]}")/v4_lib.sh"
ALL_OPTIONS="clutter photo_surfaces glossy lighting handheld wide_fov sensor rolling_shutter"

# pair arms: name -> world options (the v3 recipe otherwise; same seeds, so the same data order)
declare -A PAIR_ARMS=(
  [pair-v3]=""
  [pair-clutter]="clutter"
  [pair-surfaces]="photo_surfaces"
  [pair-camera]="handheld wide_fov sensor rolling_shutter"
  [pair-light]="glossy lighting"
  [pair-all]="$ALL_OPTIONS"
)
# pair arms with other training options (the v3 world): name -> extra `videomvs train pair` arguments.
# pair-scale was added on 2026-12-24, before its run, for the reliance (issue 26, item 2): geometric scale
# augmentation over 0.5-2.0 for every sample instead of 0.666-1.5 / 0.8-1.25 (TRAINING.md, rule 1 applies).
# pair-camera-scale (added on 2026-12-24 after pair-camera and pair-scale were kept, before it ran) tests the two
# kept changes together, which pair-all cannot (it has no scale augmentation): TRAINING.md, rule 2b.
declare -A PAIR_EXTRA=(
  [pair-scale]="--data.scale-range 0.5 2.0 --data.scale-range-narrow None"
  [pair-camera-scale]="--data.scale-range 0.5 2.0 --data.scale-range-narrow None"
)
PAIR_ARMS[pair-scale]=""
PAIR_ARMS[pair-camera-scale]="handheld wide_fov sensor rolling_shutter"
PAIR_ORDER="pair-v3 pair-clutter pair-surfaces pair-camera pair-light pair-all pair-scale pair-camera-scale"
# fusion arms (from pair-v3's best checkpoint, v3 world): stage steps cell_decoder fpn_encoder everything cell_finetune
declare -A FUSION_ARMS=(
  [fusion-v3-stages]="21 21 206 52"     # v3's proportions (60/60/600/150 of 870) at 300 steps
  [fusion-paper-stages]="7 7 279 7"     # the paper's (25k/25k/950k/25k) at 300 steps
)
FUSION_ORDER="fusion-v3-stages fusion-paper-stages"

wanted() { [ -z "${V4_ARMS:-}" ] || [[ " $V4_ARMS " == *" $1 "* ]]; }
log() { echo "[v4 $(date +%H:%M:%S)] $*"; }
# recorded ARM: the arm has a line in $RESULTS for this step scale
recorded() { v4_recorded "$RESULTS" "$1" "$SCALE"; }

DATA=(--data.synthetic-frames "$FRAMES" --data.synthetic-fps 10 --data.cache-frames 5000 --data.workers 1
      --data.world rooms --data.synthetic-train "$TRAIN_SCENES" --data.val-split "$ROOT/val/val.txt")
COMMON=(--preset small --threads 1 --amp "${V4_AMP:-auto}" --arch.backbone efficientnet-lite0 --cost-loss-weight 1.0
        --preview-every 0 --no-progress --seed 0)

# validation set: VAL_SEEDS held-out rooms scenes with the v3 world and the same seeds with every option on
make_val() {
  mkdir -p "$ROOT/val"
  local list="$ROOT/val/val.txt.tmp.$$"  # per process: two streams may list the set at once
  : > "$list"
  for k in $(seq 0 $((VAL_SEEDS - 1))); do
    local seed=$((1000100 + k))
    for world in v3world allworld; do
      local dir="$ROOT/val/$world/seed$seed"
      if [ ! -f "$dir/poses.txt" ]; then
        local opts=()
        [ "$world" = allworld ] && opts=(--world-options $ALL_OPTIONS)
        log "validation scene $dir"
        "$VM" synth --world rooms --seed "$seed" --frames "$VAL_FRAMES" --size 320x256 "${opts[@]}" --out "$dir" \
          --overwrite --no-progress
      fi
      echo "$world/seed$seed" >> "$list"
    done
  done
  mv "$list" "$ROOT/val/val.txt"
}

# train RUN ARGS...: fresh, resumed, or skipped when RUN/.done exists
train() {
  local run=$1; shift
  if [ -f "$run/.done" ]; then log "$run: done, skipped"; return 0; fi
  local resume=()
  if compgen -G "$run/checkpoints/*.pt" > /dev/null; then
    resume=(--resume); log "$run: resuming"
  else
    rm -rf "$run"; log "$run: starting"
  fi
  local t0=$SECONDS
  "$VM" train "$@" --out "$run" "${resume[@]}"
  echo "wall_s=$((SECONDS - t0)) cpu=$(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs)" >> "$run/.done"
}

# train_pair ARM: the pair arm's training run
train_pair() {
  local arm=$1 n opts=()
  n=$(steps 300)
  [ -n "${PAIR_ARMS[$arm]}" ] && opts=(--data.synthetic-options ${PAIR_ARMS[$arm]})
  [ -n "${PAIR_EXTRA[$arm]-}" ] && opts+=(${PAIR_EXTRA[$arm]})
  train "$ROOT/$arm" pair "${COMMON[@]}" --batch-size 8 --freeze-backbone-steps "$(steps 100)" \
    --bn-recalibration-batches 10 "${DATA[@]}" "${opts[@]}" --data.val-samples 48 --steps "$n" --lr 4e-4 \
    --lr-schedule cosine --warmup-steps "$(steps 30)" --val-every "$n" --ckpt-every "$(steps 50)"
}

# pair_arms [eval]: train each wanted pair arm not yet recorded; with "eval", evaluate and record it right away
pair_arms() {
  for arm in $PAIR_ORDER; do
    wanted "$arm" || continue
    if recorded "$arm"; then log "$arm: recorded in $RESULTS, skipped"; continue; fi
    train_pair "$arm"
    if [ "${1:-}" = eval ]; then evaluate "$arm" pair; record "$arm"; fi
  done
  return 0
}

# fusion_arms [eval]: the same for the fusion arms (pair-v3 is trained first when its run folder is gone)
fusion_arms() {
  local init="$ROOT/pair-v3/checkpoints/best_all.pt" todo=0
  for arm in $FUSION_ORDER; do if wanted "$arm" && ! recorded "$arm"; then todo=1; fi; done
  [ "$todo" = 1 ] || return 0
  [ -f "$ROOT/pair-v3/.done" ] || train_pair pair-v3
  [ -f "$init" ] || init="$ROOT/pair-v3"
  for arm in $FUSION_ORDER; do
    wanted "$arm" || continue
    if recorded "$arm"; then log "$arm: recorded in $RESULTS, skipped"; continue; fi
    read -r a b c d <<< "${FUSION_ARMS[$arm]}"
    local total
    total=$(( $(steps "$a") + $(steps "$b") + $(steps "$c") + $(steps "$d") ))
    train "$ROOT/$arm" fusion "${COMMON[@]}" --init-from "$init" --init-decoder --bn-recalibration-batches 20 \
      --lr 2e-4 --lr-schedule cosine --warmup-steps "$(steps 10)" --finetune-lr 5e-5 "${DATA[@]}" \
      --data.val-samples 24 --cell-decoder-steps "$(steps "$a")" --fpn-encoder-steps "$(steps "$b")" \
      --everything-steps "$(steps "$c")" --cell-finetune-steps "$(steps "$d")" --batch-size 2 \
      --val-every "$total" --ckpt-every "$(steps 50)"
    if [ "${1:-}" = eval ]; then evaluate "$arm" fusion; record "$arm"; fi
  done
  return 0
}

# evaluate ARM NETWORK: export, score on the validation set, cost-volume reliance on the first two scenes per world
evaluate() {
  local arm=$1 network=$2 run="$ROOT/$1" out="$ROOT/eval/$1"
  [ -f "$run/.done" ] || { log "$arm: not trained yet, no evaluation"; return 0; }
  mkdir -p "$ROOT/weights" "$out"
  local w="$ROOT/weights/$arm.safetensors"
  if [ ! -f "$w" ]; then
    local pick=()
    [ "$network" = pair ] && pick=(--checkpoint best)
    "$VM" export-weights "$run" "${pick[@]}" --out "$w" --note "v4 ablation arm $arm"
  fi
  v4_score "$out" "$ROOT/val" "$network" "$w"
}

eval_all() {
  for arm in $PAIR_ORDER; do wanted "$arm" && evaluate "$arm" pair; done
  for arm in $FUSION_ORDER; do wanted "$arm" && evaluate "$arm" fusion; done
  return 0
}

# record ARM: append the evaluated arm's result to $RESULTS (once per arm and step scale)
record() {
  local arm=$1
  if recorded "$arm"; then return 0; fi
  [ -f "$ROOT/eval/$arm/suite/study.md" ] || { log "$arm: not evaluated, not recorded"; return 0; }
  mkdir -p "$(dirname "$RESULTS")"
  local recipe="${PAIR_ARMS[$arm]-${FUSION_ARMS[$arm]-}}"
  [ -n "${PAIR_EXTRA[$arm]-}" ] && recipe="${recipe:+$recipe; }${PAIR_EXTRA[$arm]}"
  "$PY" benchmarks/v4_record.py "$ROOT" "$arm" "$SCALE" "$recipe" >> "$RESULTS"
  log "$arm: recorded in $RESULTS"
}

summary() {
  "$PY" - "$ROOT" <<'EOF'
import csv, glob, json, sys
from pathlib import Path
root = Path(sys.argv[1])
print("| arm | abs-rel v3 world | abs-rel all-options world | δ<1.25 v3 / all | reliance (mean over the pose_scale scenes) |")
print("|---|---|---|---|---|")
for arm_dir in sorted((root / "eval").glob("*")):
    tables = sorted(arm_dir.glob("suite/*/table1.csv"))
    if not tables:
        continue
    rows = {r[0]: r[1:] for r in csv.reader(open(tables[0]))}
    head = rows.get("metric") or rows.get("") or next(iter(rows.values()))
    col = {name: i for i, name in enumerate(head)}
    get = lambda metric, world: float(rows[metric][col[world]]) if metric in rows and world in col else float("nan")
    rel = [json.load(open(p))["reliance"] for p in sorted(arm_dir.glob("pose_scale-*.json"))]
    r = sum(rel) / len(rel) if rel else float("nan")
    print(f"| {arm_dir.name} | {get('abs_rel', 'v3world'):.4f} | {get('abs_rel', 'allworld'):.4f} | "
          f"{get('delta1', 'v3world'):.3f} / {get('delta1', 'allworld'):.3f} | {r:.3f} |")
EOF
}

what=${1:-all}
case "$what" in
  val) make_val ;;
  pair) make_val; pair_arms ;;
  fusion) make_val; fusion_arms ;;
  eval) eval_all; for arm in $PAIR_ORDER $FUSION_ORDER; do if wanted "$arm"; then record "$arm"; fi; done ;;
  summary) summary; "$PY" benchmarks/v4_record.py --table "$RESULTS" ;;
  all) make_val; pair_arms eval; fusion_arms eval; summary; "$PY" benchmarks/v4_record.py --table "$RESULTS" ;;
  *) echo "usage: $0 [val|pair|fusion|eval|summary|all]" >&2; exit 2 ;;
esac
