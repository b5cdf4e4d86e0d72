"""scripts/v4_campaign.sh across sessions: each arm is trained, evaluated and recorded in the results file before the
next; a recorded arm is not run again, even when the run folders are gone (a new session's machine). The CLI is
replaced by a stand-in that writes what the script reads, so no training runs here."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from _v4_fake import REPO, run_script


def _run(tmp_path: Path, root: Path) -> list[str]:
    env = {"V4_ROOT": str(root), "V4_RESULTS": str(tmp_path / "results.jsonl"), "V4_ARMS": "pair-v3 pair-clutter",
           "V4_VAL_SEEDS": "1", "V4_AMP": "off"}
    rc, calls, output = run_script(tmp_path, "v4_campaign.sh", "all", env)
    assert rc == 0, output
    return [line.split()[0] for line in calls]


def test_arms_are_recorded_and_not_run_again_in_a_new_session(tmp_path):
    calls = _run(tmp_path, tmp_path / "session1")
    assert calls.count("train") == 2 and calls.count("evaluate-suite") == 2
    # train, evaluate and record one arm before the next
    first_eval = calls.index("evaluate-suite")
    assert calls.index("train") < first_eval < len(calls) - 1 - calls[::-1].index("train")
    rows = [json.loads(line) for line in (tmp_path / "results.jsonl").read_text().splitlines()]
    assert [r["arm"] for r in rows] == ["pair-v3", "pair-clutter"]
    assert rows[1]["recipe"] == "clutter" and rows[0]["recipe"] == ""
    assert rows[0]["metrics"]["allworld"]["abs_rel"] == 0.30 and rows[0]["amp"] == "off"
    assert rows[0]["steps_scale"] == 1.0 and rows[0]["cpu"]

    assert "train" not in _run(tmp_path, tmp_path / "session1")  # same session: nothing to do
    assert "train" not in _run(tmp_path, tmp_path / "session2")  # a new machine: run folders gone, results kept
    assert len((tmp_path / "results.jsonl").read_text().splitlines()) == 2


def test_record_table_lists_the_recorded_arms(tmp_path):
    _run(tmp_path, tmp_path / "root")
    out = subprocess.run([sys.executable, str(REPO / "benchmarks" / "v4_record.py"), "--table",
                          str(tmp_path / "results.jsonl")], capture_output=True, text=True, check=True).stdout
    assert "| pair-v3 | 1.0 | 0.2500 / 0.3000 | 0.2700 | 0.600 / 0.500 |" in out and "pair-clutter" in out


def test_a_polled_chunk_names_the_bad_line_and_the_missing_run(tmp_path):
    log, run = tmp_path / "cpu.log", tmp_path / "arm"
    record = [sys.executable, str(REPO / "benchmarks" / "v4_record.py"), "--polled", str(log), str(run)]
    log.write_text(f"100 1:0:7:{run}\n160 1:0:40:{run} 2:1:3:{run}\n170 5:0:99:{tmp_path / 'other'}\n")
    chunk = json.loads(subprocess.run(record, capture_output=True, text=True, check=True).stdout)
    assert (chunk["role"], chunk["cpu_s"], chunk["wall_s"], chunk["end_step"]) == ("arm", 43.0, 60.0, 0)
    log.write_text(f"100 1:0:7:{run}\n160 1:0:forty:{run}\n")
    bad = subprocess.run(record, capture_output=True, text=True)
    assert bad.returncode == 2 and f"{log}:2: expected" in bad.stderr and "Traceback" not in bad.stderr
    log.write_text(f"100 5:0:99:{tmp_path / 'other'}\n")
    missing = subprocess.run(record, capture_output=True, text=True)
    assert missing.returncode == 2 and f"no sample of a process whose last argument is {run}" in missing.stderr
