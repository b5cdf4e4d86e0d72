# Functions shared by scripts/v4_campaign.sh (the ablation) and scripts/v4_long.sh (the long runs); sourced, with
# PY (the interpreter) and VM (the videomvs CLI) set.

# steps N: N × $SCALE (the scripts' step scale), rounded, at least 1
steps() { "$PY" -c "import sys; print(max(1, round(float(sys.argv[1]) * float(sys.argv[2]))))" "$1" "$SCALE"; }

# on CORE: the command prefix that pins a process to CORE (none: not pinned); exec'd, so $! is the process itself
on() { if [ "$1" = none ]; then echo env; else echo "taskset -c $1"; fi; }

# v4_recorded RESULTS ARM SCALE: whether ARM has a line in the results file RESULTS for this step scale
v4_recorded() {
  [ -f "$1" ] && "$PY" - "$1" "$2" "$3" <<'PYEOF'
import json, sys
path, arm, scale = sys.argv[1], sys.argv[2], float(sys.argv[3])
rows = [json.loads(line) for line in open(path, encoding="utf-8") if line.strip()]
sys.exit(0 if any(r["arm"] == arm and float(r["steps_scale"]) == scale for r in rows) else 1)
PYEOF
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
# (TRAINING.md, "A third cause, and two more arms"): of f-control and f-lowlr, f-lowlr if its abs-rel over the 8
# validation scenes is more than 2 % below f-control's, else f-control; then the lowest of that one, f-fbn and
# f-fbn-lowlr, except that an arm with frozen BatchNorm (f-fbn*) within 2 % of a lower one without wins. BEATS is yes
# when ARM's abs-rel is lower than v3-fusion's in LONG (at step scale SCALE), no otherwise; exit status 2 when a
# record is missing
v4_diag_winner() {
  "$PY" - "$1" "$2" "$3" <<'PYEOF'
import json, sys
def scores(path, scale):
    try:
        rows = [json.loads(line) for line in open(path, encoding="utf-8") if line.strip()]
    except FileNotFoundError:
        rows = []
    return {r["arm"]: r["metrics"]["all"]["abs_rel"] for r in rows if float(r["steps_scale"]) == scale}
diag, long = scores(sys.argv[1], 1.0), scores(sys.argv[2], float(sys.argv[3]))
if not {"f-control", "f-lowlr", "f-fbn", "f-fbn-lowlr"} <= diag.keys() or "v3-fusion" not in long:
    sys.exit(2)
win = "f-lowlr" if diag["f-lowlr"] < 0.98 * diag["f-control"] else "f-control"
frozen = min(("f-fbn", "f-fbn-lowlr"), key=diag.get)
if diag[frozen] <= diag[win] / 0.98:
    win = frozen
print(win, "yes" if diag[win] < long["v3-fusion"] else "no")
PYEOF
}

# v4_abs_rel RESULTS ARM SCALE: prints ARM's recorded abs-rel over the 8 validation scenes at step scale SCALE;
# exit status 2 without a record
v4_abs_rel() {
  "$PY" - "$1" "$2" "$3" <<'PYEOF'
import json, sys
path, arm, scale = sys.argv[1], sys.argv[2], float(sys.argv[3])
try:
    rows = [json.loads(line) for line in open(path, encoding="utf-8") if line.strip()]
except FileNotFoundError:
    rows = []
score = [r["metrics"]["all"]["abs_rel"] for r in rows if r["arm"] == arm and float(r["steps_scale"]) == scale]
if not score:
    sys.exit(2)
print(score[-1])
PYEOF
}
