#!/usr/bin/env bash
# Sample the CPU time of running `videomvs train` processes (and their data workers) every V4P_EVERY seconds
# (20) into LOG until none is left, for training commands that ran without `benchmarks/v4_record.py --timed` (the
# arms of scripts/v4_fusion_diag.sh). Each line: the Unix time, then PID:PPID:CPU_SECONDS:LAST_ARGUMENT per process
# (the last argument of a training command is its --out run folder). `benchmarks/v4_record.py --polled LOG RUN`
# turns it into a chunk record.
#
#   scripts/v4_poll_cpu.sh LOG &
set -euo pipefail
log=${1:?usage: $0 LOG}
while pgrep -f "videomvs train" > /dev/null; do
  line=$(ps -eo pid=,ppid=,times=,args= | awk '/videomvs train/ && !/awk/ {printf " %s:%s:%s:%s", $1, $2, $3, $NF}')
  echo "$(date +%s)$line" >> "$log"
  sleep "${V4P_EVERY:-20}"
done
