# Functions shared by scripts/v4_campaign.sh (the ablation) and scripts/v4_long.sh (the long runs); sourced, with
# PY (the interpreter) and VM (the videomvs CLI) set.

# steps N: N × $SCALE (the scripts' step scale), rounded, at least 1
steps() { "$PY" -c "import sys; print(max(1, round(float(sys.argv[1]) * float(sys.argv[2]))))" "$1" "$SCALE"; }

# on CORE: the command prefix that pins a process to CORE (none: not pinned); exec'd, so $! is the process itself
on() { if [ "$1" = none ]; then echo env; else echo "taskset -c $1"; fi; }

# The results files are read by benchmarks/v4_record.py (--scores, --diag-winner): one reader for every function below.

# v4_recorded RESULTS ARM SCALE: whether ARM has a line in the results file RESULTS for this step scale
v4_recorded() {
  "$PY" benchmarks/v4_record.py --scores "$1" "$3" | awk -v arm="$2" '$1 == arm {found = 1} END {exit !found}'
}

# v4_score OUT VAL NETWORK WEIGHTS: score WEIGHTS on the validation set VAL (evaluate-suite, float32, into
# OUT/suite) and measure the cost-volume reliance on the first two seeds of each half (OUT/pose_scale-*.json);
# what is already there is not redone
v4_score() {
  local out=$1 val=$2 network=$3 w=$4 world k seed json
  mkdir -p "$out"
  [ -f "$out/suite/study.md" ] || "$VM" evaluate-suite "$val" --weights "$w" --network "$network" --dtype float32 \
    --out "$out/suite"
  for world in v3world allworld; do
    for k in 0 1; do
      seed=$((1000100 + k)) json="$out/pose_scale-$world-seed$((1000100 + k)).json"
      [ -d "$val/$world/seed$seed" ] || continue
      [ -f "$json" ] || "$PY" benchmarks/pose_scale.py "$val/$world/seed$seed" --weights "$w" --network "$network" \
        --threads 1 --json "$json"
    done
  done
}

# v4_diag_winner DIAG LONG SCALE: prints "ARM BEATS": ARM is the winner of the full-length diagnosis arms in DIAG
# (TRAINING.md, "A third cause, and two more arms"; the rule is benchmarks/v4_record.py's diag_winner), BEATS is yes
# when ARM's abs-rel is lower than v3-fusion's in LONG (at step scale SCALE), no otherwise; exit status 2 when a
# record is missing
v4_diag_winner() { "$PY" benchmarks/v4_record.py --diag-winner "$1" "$2" "$3"; }

# v4_abs_rel RESULTS ARM SCALE: prints ARM's recorded abs-rel over the 8 validation scenes at step scale SCALE;
# exit status 2 without a record
v4_abs_rel() {
  "$PY" benchmarks/v4_record.py --scores "$1" "$3" |
    awk -v arm="$2" '$1 == arm {score = $2} END {if (score == "" || score == "none") exit 2; print score}'
}
