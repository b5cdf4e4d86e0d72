#!/usr/bin/env bash
# Sample the CPU time of running `videomvs train` processes (and their data workers) every V4P_EVERY seconds
# (20) into LOG, from the first one seen (waiting up to V4P_WAIT seconds, 300, for it) until none is left, for training commands that
# run without `benchmarks/v4_record.py --timed` (the arms of scripts/v4_fusion_diag.sh). Each line: the Unix time,
# then PID:PPID:CPU_SECONDS:LAST_ARGUMENT per process (the last argument of a training command is its --out run
# folder). `benchmarks/v4_record.py --polled LOG RUN` turns it into a chunk record.
#
#   scripts/v4_poll_cpu.sh LOG &
set -euo pipefail
log=${1:?usage: $0 LOG}
every=${V4P_EVERY:-20} seen=0 t0=$(date +%s)
mkdir -p "$(dirname "$log")"
while :; do
  if pgrep -f "videomvs train" > /dev/null; then
    seen=1
    line=$(ps -eo pid=,ppid=,times=,args= | awk '/videomvs train/ && !/awk/ {printf " %s:%s:%s:%s", $1, $2, $3, $NF}')
    echo "$(date +%s)$line" >> "$log"
  elif [ "$seen" = 1 ] || [ $(($(date +%s) - t0)) -ge "${V4P_WAIT:-300}" ]; then
    break
  fi
  sleep "$every"
done
