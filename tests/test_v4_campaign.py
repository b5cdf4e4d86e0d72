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


def _record(arm: str, abs_rel: float, *, scale: float = 1.0, chunks_cpu_s: tuple[float, ...] = ()) -> str:
    metrics = {w: {"abs_rel": abs_rel, "delta1": 0.5, "rmse": 0.4} for w in ("v3world", "allworld", "all")}
    row = {"arm": arm, "steps_scale": scale, "metrics": metrics, "reliance": {}, "cpu": "x", "amp": "off",
           "wall_s": 60.0}
    if chunks_cpu_s:
        row["chunks"] = [{"role": "train", "cpu_s": s} for s in chunks_cpu_s]
    return json.dumps(row) + "\n"


def _v4_record(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(REPO / "benchmarks" / "v4_record.py"), *map(str, args)],
                          capture_output=True, text=True)


def test_scores_are_the_last_record_of_each_arm_at_the_step_scale(tmp_path):
    results = tmp_path / "r.jsonl"
    results.write_text(_record("a", 0.3) + _record("a", 0.25) + _record("b", 0.2, scale=0.01) + "\n")
    assert _v4_record("--scores", results, 1).stdout.split("\n")[:-1] == ["a 0.25"]
    assert _v4_record("--scores", results, 0.01).stdout.strip() == "b 0.2"
    missing = _v4_record("--scores", tmp_path / "none.jsonl", 1)
    assert missing.returncode == 0 and missing.stdout == ""
    results.write_text(_record("a", 0.3) + "{not json\n")
    bad = _v4_record("--scores", results, 1)
    assert bad.returncode == 2 and f"{results}:2: expected one JSON record" in bad.stderr
    assert "Traceback" not in bad.stderr


def test_the_diagnosis_winner_follows_the_rule(tmp_path):
    diag, long = tmp_path / "diag.jsonl", tmp_path / "long.jsonl"
    long.write_text(_record("v3-fusion", 0.20))

    def winner(control: float, lowlr: float, fbn: float, fbn_lowlr: float) -> str:
        diag.write_text(_record("f-control", control) + _record("f-lowlr", lowlr) + _record("f-fbn", fbn)
                        + _record("f-fbn-lowlr", fbn_lowlr))
        out = _v4_record("--diag-winner", diag, long, 1)
        assert out.returncode == 0, out.stderr
        return out.stdout.strip()

    assert winner(0.200, 0.199, 0.30, 0.30) == "f-control no"  # f-lowlr not 2 % below; f-control = v3-fusion
    assert winner(0.200, 0.190, 0.30, 0.30) == "f-lowlr yes"  # more than 2 % below
    assert winner(0.190, 0.300, 0.193, 0.194) == "f-fbn yes"  # frozen within 2 % of a lower one wins
    assert winner(0.180, 0.300, 0.250, 0.183) == "f-fbn-lowlr yes"  # the lower frozen one, within 2 %
    assert winner(0.180, 0.300, 0.190, 0.195) == "f-control yes"  # frozen more than 2 % worse
    diag.write_text(_record("f-control", 0.2) + _record("f-lowlr", 0.2) + _record("f-fbn", 0.2))
    assert _v4_record("--diag-winner", diag, long, 1).returncode == 2  # f-fbn-lowlr not recorded
    diag.write_text(_record("f-control", 0.2) + _record("f-lowlr", 0.2) + _record("f-fbn", 0.2)
                    + _record("f-fbn-lowlr", 0.2))
    assert _v4_record("--diag-winner", diag, long, 0.01).returncode == 2  # no v3-fusion at that scale


def test_the_table_ends_with_the_cpu_hours_of_the_chunks(tmp_path):
    results = tmp_path / "r.jsonl"
    results.write_text(_record("v3-pair", 0.2) + _record("pair-1", 0.17, chunks_cpu_s=(1800, 1800))
                       + _record("fusion-1", 0.2, chunks_cpu_s=(10800,)))
    out = _v4_record("--table", results).stdout
    assert out.splitlines()[-1] == ("CPU-hours of the chunks: pair-1 1.00, fusion-1 3.00; total 4.00, 75 % on "
                                    "fusion legs")
