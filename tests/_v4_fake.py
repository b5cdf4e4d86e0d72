"""A stand-in for the videomvs CLI in the tests of the v4 campaign scripts (scripts/v4_campaign.sh, v4_long.sh):
it logs each command line to $FAKE_LOG and writes the files the scripts read, so that no training runs.

train writes config.json and a checkpoint at --steps (after FAKE_TRAIN_SLEEP seconds, 0; with FAKE_DIE set, a fresh run dies with status 137 after
a checkpoint at step 2); prerender takes half a second (fails with FAKE_RENDER_FAIL set); evaluate-suite writes a table1.csv
with abs-rel 0.25 / 0.30 on the v3world / allworld halves and 0.27 over all 8 scenes (FAKE_SCORES="NAME=V ..." sets the
latter for the weights file named NAME)."""

from __future__ import annotations

import os
import stat
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

FAKE_CLI = r"""#!/usr/bin/env bash
echo "$*" >> "$FAKE_LOG"
cmd=$1; shift
out=""; prev=""; run=""; resume=0; steps=0; weights=""
for a in "$@"; do
  [ "$prev" = "--out" ] && out=$a; [ "$prev" = "--run" ] && run=$a; [ "$prev" = "--steps" ] && steps=$a; [ "$prev" = "--weights" ] && weights=$a
  [ "$a" = "--resume" ] && resume=1; prev=$a
done
case "$cmd" in
  train) mkdir -p "$out/checkpoints"; echo '{}' > "$out/config.json"; sleep "${FAKE_TRAIN_SLEEP:-0}"
    if [ "$resume" = 0 ] && [ -n "${FAKE_DIE:-}" ]; then touch "$out/checkpoints/step_000000002.pt"; sleep 1; exit 137; fi
    [ "$steps" = 0 ] || { sleep 1; touch "$out/checkpoints/step_$(printf %09d "$steps").pt"; } ;;
  prerender) [ -z "$run" ] || [ -f "$run/config.json" ] || exit 3; sleep 0.5; [ -z "${FAKE_RENDER_FAIL:-}" ] || exit 2 ;;
  export-weights) mkdir -p "$(dirname "$out")"; echo w > "$out" ;;
  evaluate-suite) mkdir -p "$out/online-nmeas2"; echo study > "$out/study.md"; w=$(basename "$weights"); all=0.27
    for kv in ${FAKE_SCORES:-}; do [ "${kv%%=*}" = "$w" ] && all=${kv#*=}; done
    printf 'metric,v3world,allworld,all\nabs_rel,0.25,0.30,%s\ndelta1,0.6,0.5,0.55\nrmse,1.0,1.2,1.1\n' "$all" \
      > "$out/online-nmeas2/table1.csv" ;;
  synth) ;;
esac
"""


def run_script(tmp_path: Path, script: str, what: str, env: dict[str, str]) -> tuple[int, list[str], str]:
    """Run scripts/SCRIPT WHAT with the stand-in CLI; returns (exit status, logged command lines, output)."""
    fake = tmp_path / "fake-videomvs"
    fake.write_text(FAKE_CLI)
    fake.chmod(fake.stat().st_mode | stat.S_IEXEC)
    log = tmp_path / "calls.log"
    log.unlink(missing_ok=True)
    full_env = {**os.environ, "VIDEOMVS": str(fake), "PYTHON": sys.executable, "FAKE_LOG": str(log), **env}
    proc = subprocess.run(["bash", str(REPO / "scripts" / script), what], cwd=REPO, env=full_env,
                          capture_output=True, text=True, timeout=600)
    calls = log.read_text().splitlines() if log.is_file() else []
    return proc.returncode, calls, proc.stdout + proc.stderr
