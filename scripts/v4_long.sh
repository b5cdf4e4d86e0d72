#!/usr/bin/env bash
# The v4 campaign, step 4 of issue 26: the long runs, as legs (TRAINING.md, "v4 campaign: the long runs").
#
#   scripts/v4_long.sh [run|baseline|table]      (default: run; from the repository root)
#
# run       every leg of LEG_ORDER not recorded yet in $V4L_RESULTS: render its frames into the frame cache
#           (`videomvs prerender`, one process per core of $V4L_RENDER_CORES), train (resumed when partial) with
#           $V4L_RANKS processes on cores $V4L_TRAIN_CORES, then export, evaluate on the ablation's validation set (runs/v4/val), record.
#           A recorded leg's fp16 weights are written to $V4L_CARRY/LEG.safetensors, the next leg's start.
# baseline  evaluate the bundled v3 pair and fusion weights the same way (legs v3-pair, v3-fusion)
# table     the recorded legs, their chunks and the CPU-hours so far
# real PAIR_LEG FUSION_LEG
#           step 6, once the last legs are chosen by rule L1 (rule L3): the carried weights of the two legs against the
#           bundled v3 ones on the held-out synthetic scenes, HoloLens and ICL-NUIM, the HoloLens reliance, the
#           bundling decision and the goals (benchmarks/v4_real.py; recorded in benchmarks/results/v4_real.json)
#
# Why legs. A session's machine is new and runs/ does not survive it, so the campaign is cut into legs that each
# fit in one session; a leg is resumable with --resume inside its session (every chunk: the training command's
# steps, wall and CPU time, and those of its prerender processes, go to RUN/chunks.jsonl and into the record). A leg
# starts from the previous leg's exported weights with a fresh optimiser and a warm-up (a new session may also
# have another CPU, so bit-exact continuation across sessions is not possible anyway). Only carried weights that
# beat the previous leg on the validation set are committed (TRAINING.md, rules).
#
# Environment: V4L_ROOT (runs/v4-long), V4L_RESULTS (benchmarks/results/v4_long.jsonl), V4L_CARRY (campaign/v4),
# V4L_TRAIN_CORES (taskset list, "0,1"; "none": not pinned), V4L_RANKS (2: torchrun processes, one thread each,
# sharing the global batch), V4L_RENDER_CORES ("0 1"; "none": no prerender), V4L_LEGS (only these legs), V4L_HELD (legs run only when V4L_LEGS names them), V4L_DIAG_ROOT (runs/v4-diag),
# V4L_DIAG_RESULTS (benchmarks/results/v4_fusion_diag.jsonl), V4_ROOT (runs/v4: where the validation set is), V4_AMP (auto), V4L_STEPS_SCALE (1; smoke test 0.01), V4L_SCENES (200),
# V4L_FRAMES (120), V4L_CACHE_FRAMES (0: frames kept in memory by each data worker, besides the frame cache on disk;
# fusion-1 began with 256, which then counted per scene: 200 scenes × 256 frames grew each worker to 10.6 GB), VIDEOMVS, PYTHON.
set -euo pipefail
export OMP_NUM_THREADS=1 NUMBA_NUM_THREADS=1  # one thread per process: training, prerender and evaluation

ROOT=${V4L_ROOT:-runs/v4-long}
VAL_ROOT=${V4_ROOT:-runs/v4}
RESULTS=${V4L_RESULTS:-benchmarks/results/v4_long.jsonl}
CARRY=${V4L_CARRY:-campaign/v4}
TRAIN_CORES=${V4L_TRAIN_CORES:-0,1}
RANKS=${V4L_RANKS:-2}
RENDER_CORES=${V4L_RENDER_CORES:-0 1}
SCALE=${V4L_STEPS_SCALE:-1}
VM=${VIDEOMVS:-.venv/bin/videomvs}
PY=${PYTHON:-.venv/bin/python}
# shellcheck source=scripts/v4_lib.sh
source "$(dirname "${BASH_SOURCE[0]}")/v4_lib.sh"

# The campaign world, decided by the ablation's rules 1-2 (TRAINING.md, "Ablation results"): the v3 world (no world
# options) with the scale augmentation of pair-scale.
WORLD_OPTIONS=""
DATA_EXTRA="--data.scale-range 0.5 2.0 --data.scale-range-narrow None"

# legs: name -> network, initial weights, training arguments (steps are multiplied by V4L_STEPS_SCALE)
# fusion-1 (written on 2026-12-24 before it ran, from pair-1's measured throughput): v3's stage proportions (rule 3)
# at 8,000 steps, starting from the carried pair-1 network (rule L1 decides whether that or v3's pair network).
# fusion-2 (rewritten in the third session of 2026-12-24 before the diagnosis' arms had a result; TRAINING.md,
# "fusion-2, rewritten from the diagnosis" and "A third cause, and two more arms"): resolve_leg takes the winner W of
# the arms f-control, f-lowlr, f-fbn, f-fbn-lowlr (v4_diag_winner). If W beats v3-fusion (rule L1), W's last
# checkpoint is carried and fusion-2 continues it with one long everything stage at W's continuation rate, and W's
# polled CPU time joins the leg's chunks; otherwise fusion-2 starts from pair-1 with W's recipe. It takes W's
# --freeze-bn; without it, the global batch is 4 (each rank's BatchNorm sees W's 2 images) for half the steps. The
# same 200 scenes as fusion-1 (seeds 2000-2199; their frames are on disk).
declare -A LEG_NET=( [pair-1]=pair [fusion-1]=fusion [fusion-2]=fusion [fusion-3]=fusion )
declare -A LEG_INIT=( [pair-1]=src/videomvs/weights/pairnet.safetensors [fusion-1]="$CARRY/pair-1.safetensors" )
declare -A LEG_BATCH=( [pair-1]=8 [fusion-1]=2 [fusion-2]=2 [fusion-3]=2 )  # the global batch; each of the $RANKS processes takes a share
declare -A LEG_SEED=( [pair-1]=2000 [fusion-1]=2000 [fusion-2]=2000 [fusion-3]=2200 )  # the first training scene's seed
declare -A LEG_ARGS=(
  [pair-1]="--freeze-backbone-steps 0 --lr 2e-4 --lr-schedule cosine --warmup-steps @50 --steps @2000 --val-every @250 --bn-recalibration-batches 10"
  [fusion-1]="--init-decoder --bn-recalibration-batches 20 --lr 2e-4 --lr-schedule cosine --warmup-steps @50 --finetune-lr 5e-5 --cell-decoder-steps @550 --fpn-encoder-steps @550 --everything-steps @5520 --cell-finetune-steps @1380 --val-every @500"
)
DIAG_ROOT=${V4L_DIAG_ROOT:-runs/v4-diag}  # scripts/v4_fusion_diag.sh's runs and records (its full-length arms)
DIAG_RESULTS=${V4L_DIAG_RESULTS:-benchmarks/results/v4_fusion_diag.jsonl}
declare -A DIAG_RATE=( [f-control]=2e-4 [f-lowlr]=5e-5 [f-fbn]=2e-4 [f-fbn-lowlr]=5e-5 )      # the arm's rate
declare -A CONTINUE_RATE=( [f-control]=1e-4 [f-lowlr]=5e-5 [f-fbn]=1e-4 [f-fbn-lowlr]=5e-5 )  # continuing it
FUSION2_CONTINUE="--stages everything --bn-recalibration-batches 20 --lr-schedule cosine --warmup-steps @50 --val-every @500"
FUSION2_RESTART="--init-decoder --stages cell_decoder fpn_encoder everything --bn-recalibration-batches 20 --lr-schedule cosine --warmup-steps @50 --cell-decoder-steps @100 --fpn-encoder-steps @100 --val-every @500"
PRE_CHUNK=""  # a diagnosis arm whose polled CPU time is the first chunk of the leg (resolve_leg)
# fusion-3 (written on 2026-12-24 while fusion-2 ran, before its result; TRAINING.md, "fusion-3"): the rest of the
# campaign's 8 CPU-hours on 200 new scenes (seeds 2200-2399), continuing fusion-2 if rule L1 carries it (against
# fusion-2's start), else fusion-2's start and recipe again; FUSION3_STEPS everything steps (half at batch 4)
FUSION3_STEPS=3000
LEG_ORDER="pair-1 fusion-1 fusion-2 fusion-3"
# held legs (V4L_HELD, none) run only when V4L_LEGS names them; fusion-2 was held until the diagnosis of fusion-1
# rewrote it, and now waits by itself for the records it is resolved from
HELD_LEGS=${V4L_HELD:-}

log() { echo "[v4-long $(date +%H:%M:%S)] $*"; }
wanted() { [ -z "${V4L_LEGS:-}" ] || [[ " $V4L_LEGS " == *" $1 "* ]]; }
# scaled ARGS...: the arguments with every @N replaced by N × V4L_STEPS_SCALE
scaled() { local out=() a; for a in "$@"; do if [[ $a == @* ]]; then out+=("$(steps "${a#@}")"); else out+=("$a"); fi; done
           echo "${out[@]}"; }
recorded() { v4_recorded "$RESULTS" "$1" "$SCALE"; }

DATA=(--data.world mix --data.rooms-fraction 0.75 --data.synthetic-train "${V4L_SCENES:-200}"
      --data.synthetic-frames "${V4L_FRAMES:-120}" --data.synthetic-fps 10 --data.cache-frames "${V4L_CACHE_FRAMES:-0}" --data.workers 1
      --data.frame-cache "$ROOT/frames" --data.live-scenes 16 --data.val-split "$VAL_ROOT/val/val.txt" --data.val-samples 48)
COMMON=(--preset small --threads 1 --amp "${V4_AMP:-auto}" --arch.backbone efficientnet-lite0 --cost-loss-weight 1.0
        --preview-every 0 --no-progress --seed 0 --ckpt-every 50 --keep-checkpoints 2)

# resolve_fusion2 [STEPS]: fusion-2's start, arguments and batch from the diagnosis' winner (sets WIN, WIN_BEATS:
# yes when WIN beat v3-fusion, FROZEN: --freeze-bn or empty, and LEG_INIT/LEG_ARGS/LEG_BATCH of fusion-2; STEPS:
# its everything steps with frozen BatchNorm, 4500; half of them at batch 4 without)
resolve_fusion2() {
  local out everything=@${1:-4500}
  out=$(v4_diag_winner "$DIAG_RESULTS" "$RESULTS" "$SCALE") || {
    log "fusion-2: needs the full-length records of the diagnosis arms (scripts/v4_fusion_diag.sh) and of v3-fusion ($0 baseline)"; return 2; }
  read -r WIN WIN_BEATS <<< "$out"
  # with frozen BatchNorm two ranks of batch 1 compute what the arm did; without, each rank takes the arm's 2 images
  FROZEN=""
  if [[ $WIN == f-fbn* ]]; then FROZEN=--freeze-bn; else LEG_BATCH[fusion-2]=4 everything=@$((${everything#@} / 2)); fi
  if [ "$WIN_BEATS" = yes ]; then
    LEG_INIT[fusion-2]="$CARRY/$WIN.safetensors"
    LEG_ARGS[fusion-2]="$FUSION2_CONTINUE --everything-steps $everything --lr ${CONTINUE_RATE[$WIN]} $FROZEN"
  else LEG_INIT[fusion-2]=${LEG_INIT[fusion-1]}
    LEG_ARGS[fusion-2]="$FUSION2_RESTART --everything-steps @$((${everything#@} - 200)) --lr ${DIAG_RATE[$WIN]} $FROZEN"; fi
}

# resolve_leg LEG: the start and arguments of a leg that rule L1 decides when it begins (fusion-2, fusion-3)
resolve_leg() {
  case "$1" in
  fusion-2)
    resolve_fusion2 || return
    if [ "$WIN_BEATS" = yes ] && [ ! -f "${LEG_INIT[fusion-2]}" ]; then  # carry the winning arm
      [ -d "$DIAG_ROOT/$WIN/checkpoints" ] || { log "fusion-2: neither ${LEG_INIT[fusion-2]} nor $DIAG_ROOT/$WIN is there"; return 2; }
      mkdir -p "$CARRY"
      "$VM" export-weights "$DIAG_ROOT/$WIN" --checkpoint last --fp16 --out "${LEG_INIT[fusion-2]}" \
        --note "v4 campaign: diagnosis arm $WIN, carried by rule L1 (TRAINING.md, 'fusion-2, rewritten from the diagnosis')"
    fi
    [ "$WIN_BEATS" = yes ] && PRE_CHUNK=$WIN
    log "fusion-2: the diagnosis' winner is $WIN (it beat v3-fusion: $WIN_BEATS): from ${LEG_INIT[fusion-2]}" ;;
  fusion-3)
    # fusion-2's own start and reference (rule L1): WIN if it beat v3-fusion, else pair-1 and v3-fusion
    resolve_fusion2 "$FUSION3_STEPS" || return
    local ref f2 carried
    if [ "$WIN_BEATS" = yes ]; then ref=$(v4_abs_rel "$DIAG_RESULTS" "$WIN" 1); else ref=$(v4_abs_rel "$RESULTS" v3-fusion "$SCALE"); fi
    f2=$(v4_abs_rel "$RESULTS" fusion-2 "$SCALE") || { log "fusion-3: fusion-2 is not recorded"; return 2; }
    carried=$("$PY" -c "import sys; print('yes' if float(sys.argv[1]) < float(sys.argv[2]) else 'no')" "$f2" "$ref")
    LEG_BATCH[fusion-3]=${LEG_BATCH[fusion-2]}
    if [ "$carried" = yes ]; then  # continue fusion-2 as fusion-2 continued its start
      LEG_INIT[fusion-3]="$CARRY/fusion-2.safetensors"
      LEG_ARGS[fusion-3]="$FUSION2_CONTINUE --everything-steps @$FUSION3_STEPS --lr ${CONTINUE_RATE[$WIN]} $FROZEN"
      [ "${LEG_BATCH[fusion-3]}" = 4 ] && LEG_ARGS[fusion-3]="${LEG_ARGS[fusion-3]/@$FUSION3_STEPS/@$((FUSION3_STEPS / 2))}"
    else LEG_INIT[fusion-3]=${LEG_INIT[fusion-2]} LEG_ARGS[fusion-3]=${LEG_ARGS[fusion-2]}; fi
    log "fusion-3: fusion-2 beat its start ($f2 against $ref): $carried; from ${LEG_INIT[fusion-3]}" ;;
  esac
}

# train_leg LEG: render the leg's frames into the frame cache (scene by scene, one process per core of
# $RENDER_CORES), then train (or resume) on $TRAIN_CORES with $RANKS processes (torchrun), reading them. Rendering whole scenes in order builds each
# scene once; a run reading at random over 200 scenes would rebuild one (about 1 s, 0.1 GB) for nearly every frame.
train_leg() {
  local leg=$1 run="$ROOT/$1" resume=() opts=()
  if [ -f "$run/.done" ]; then log "$leg: trained, skipped"; return 0; fi
  [ -f "${LEG_INIT[$leg]}" ] || { log "$leg: its initial weights ${LEG_INIT[$leg]} are missing"; return 2; }
  if compgen -G "$run/checkpoints/step_*.pt" > /dev/null; then resume=(--resume); log "$leg: resuming";
  else rm -rf "$run"; log "$leg: starting from ${LEG_INIT[$leg]}"
    if [ -n "$PRE_CHUNK" ]; then  # the carried arm's training, the first part of the leg's chain (rule L4)
      mkdir -p "$run"
      if [ -f "$DIAG_ROOT/cpu.log" ]; then "$PY" benchmarks/v4_record.py --polled "$DIAG_ROOT/cpu.log" "$DIAG_ROOT/$PRE_CHUNK" >> "$run/chunks.jsonl"
      else log "$leg: $DIAG_ROOT/cpu.log is missing, so $PRE_CHUNK's CPU time is not counted"; fi
    fi
  fi
  [ -n "$WORLD_OPTIONS" ] && opts=(--data.synthetic-options $WORLD_OPTIONS)
  [ -n "$DATA_EXTRA" ] && opts+=($DATA_EXTRA)
  opts+=(--data.synthetic-seed "${LEG_SEED[$leg]}")
  if [ "$RENDER_CORES" != none ]; then
    local cores=($RENDER_CORES) pids=() k
    log "$leg: rendering the frames on core(s) $RENDER_CORES"
    for k in "${!cores[@]}"; do
      $(on "${cores[$k]}") "$PY" benchmarks/v4_record.py --timed "$run" prerender -- "$VM" prerender "${DATA[@]}" \
        "${opts[@]}" --part "$k" --parts "${#cores[@]}" --no-progress &
      pids+=($!)
    done
    for k in "${pids[@]}"; do wait "$k" || { log "$leg: prerender failed"; return 1; }; done
  fi
  local rc=0 launch=("$VM")
  [ $((LEG_BATCH[$leg] % RANKS)) = 0 ] || { log "$leg: batch ${LEG_BATCH[$leg]} is not a multiple of $RANKS"; return 2; }
  [ "$RANKS" = 1 ] || launch=("$PY" -m torch.distributed.run --standalone --nproc_per_node "$RANKS" "$VM")
  # shellcheck disable=SC2046
  $(on "$TRAIN_CORES") "$PY" benchmarks/v4_record.py --timed "$run" train -- \
    "${launch[@]}" train "${LEG_NET[$leg]}" "${COMMON[@]}" --init-from "${LEG_INIT[$leg]}" "${DATA[@]}" "${opts[@]}" \
    --batch-size $((LEG_BATCH[$leg] / RANKS)) $(scaled ${LEG_ARGS[$leg]}) --out "$run" "${resume[@]}" || rc=$?
  [ "$rc" = 0 ] || { log "$leg: training stopped with status $rc (resume: run this script again)"; return "$rc"; }
  local wall
  wall=$("$PY" -c "import json, sys; print(round(sum(r['wall_s'] for r in map(json.loads, open(sys.argv[1]))
if r['role'] == 'train')))" "$run/chunks.jsonl")
  echo "wall_s=$wall cpu=$(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs)" > "$run/.done"
}

# evaluate LEG NETWORK WEIGHTS: score on the validation set and measure the reliance (as the ablation's arms)
evaluate() { v4_score "$ROOT/eval/$1" "$VAL_ROOT/val" "$2" "$3"; }

record() {  # record LEG RECIPE
  recorded "$1" && return 0
  mkdir -p "$(dirname "$RESULTS")"
  "$PY" benchmarks/v4_record.py "$ROOT" "$1" "$SCALE" "$2" >> "$RESULTS"
  log "$1: recorded in $RESULTS"
}

run_legs() {
  scripts/v4_campaign.sh val  # the validation set (rendered only when missing)
  for leg in $LEG_ORDER; do
    wanted "$leg" || continue
    if [[ " $HELD_LEGS " == *" $leg "* ]] && [[ " ${V4L_LEGS:-} " != *" $leg "* ]]; then
      log "$leg: held (TRAINING.md, 'The long runs so far'); V4L_LEGS=$leg runs it"; continue
    fi
    if recorded "$leg"; then log "$leg: recorded in $RESULTS, skipped"; continue; fi
    resolve_leg "$leg"
    train_leg "$leg"
    mkdir -p "$ROOT/weights"
    local w="$ROOT/weights/$leg.safetensors" pick=(--checkpoint best)  # rule 5: best validated (latest stage)
    [ -f "$w" ] || "$VM" export-weights "$ROOT/$leg" "${pick[@]}" --out "$w" --note "v4 campaign leg $leg"
    evaluate "$leg" "${LEG_NET[$leg]}" "$w"
    record "$leg" "from ${LEG_INIT[$leg]}; seeds from ${LEG_SEED[$leg]}; options: ${WORLD_OPTIONS:-none}; data: ${DATA_EXTRA:-default}; ${LEG_ARGS[$leg]}; global batch ${LEG_BATCH[$leg]}"
    mkdir -p "$CARRY"
    [ -f "$CARRY/$leg.safetensors" ] || "$VM" export-weights "$ROOT/$leg" "${pick[@]}" --fp16 \
      --out "$CARRY/$leg.safetensors" --note "v4 campaign leg $leg (TRAINING.md, 'v4 campaign: the long runs')"
  done
}

baseline() {
  scripts/v4_campaign.sh val
  local net
  for net in pair fusion; do
    wanted "v3-$net" || continue
    recorded "v3-$net" && continue
    evaluate "v3-$net" "$net" "src/videomvs/weights/${net}net.safetensors"
    record "v3-$net" "the bundled v3 $net weights (no training)"
  done
}

what=${1:-run}
case "$what" in
  run) run_legs ;;
  baseline) baseline ;;
  table) "$PY" benchmarks/v4_record.py --table "$RESULTS" ;;
  real) [ $# = 3 ] || { echo "usage: $0 real PAIR_LEG FUSION_LEG" >&2; exit 2; }
    "$PY" benchmarks/v4_real.py --pair "$CARRY/$2.safetensors" --fusion "$CARRY/$3.safetensors" --out "$ROOT/real" ;;
  *) echo "usage: $0 [run|baseline|table|real PAIR_LEG FUSION_LEG]" >&2; exit 2 ;;
esac
