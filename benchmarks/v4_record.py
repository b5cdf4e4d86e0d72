"""The v4 ablation's record of one evaluated arm (issue 26; ``scripts/v4_campaign.sh`` calls it).

    .venv/bin/python benchmarks/v4_record.py ROOT ARM STEPS_SCALE RECIPE >> benchmarks/results/v4_ablation.jsonl
    .venv/bin/python benchmarks/v4_record.py --table benchmarks/results/v4_ablation.jsonl
    .venv/bin/python benchmarks/v4_record.py --timed RUN ROLE -- COMMAND...     (scripts/v4_long.sh)
    .venv/bin/python benchmarks/v4_record.py --polled POLL_LOG RUN              (scripts/v4_long.sh)
    .venv/bin/python benchmarks/v4_record.py --scores RESULTS SCALE            (scripts/v4_lib.sh)
    .venv/bin/python benchmarks/v4_record.py --diag-winner DIAG LONG SCALE     (scripts/v4_lib.sh)

A session's machine is new each time and ``runs/`` does not survive it, so what an arm measured is kept as one JSON
line in a tracked file: the validation metrics of its exported weights (``ROOT/eval/ARM/suite/*/table1.csv``,
columns ``v3world``, ``allworld`` and ``all``, the 8 scenes together), the cost-volume reliance of each
``pose_scale`` scene, the wall time of the training command that finished the arm (``ROOT/ARM/.done``; for a resumed
arm only its last segment), and the CPU and training precision it ran with, since arms are comparable only when
trained the same way (TRAINING.md, "v4 campaign: plan and rules"). ``--table`` prints the recorded arms as a
markdown table, and the CPU-hours of their chunks.

``--timed RUN ROLE -- COMMAND...`` runs COMMAND (a training or prerender process of the long runs), forwards
SIGTERM/SIGINT to it, and appends one line to ``RUN/chunks.jsonl``: the role, the run's newest checkpoint step
before and after, the wall time, the CPU time of the command and its reaped children (user + system), its exit
status and the CPU. A record of a run that has chunks carries them, so the campaign's CPU-hours per chunk are kept
in the tracked results file.

``--scores RESULTS SCALE`` prints ``ARM ABS_REL`` per arm recorded in RESULTS at step scale SCALE (abs-rel over
the 8 validation scenes, ``none`` for a record without that column; an arm's last record counts), nothing when
RESULTS does not exist. ``--diag-winner DIAG LONG SCALE`` prints ``ARM BEATS``: the winner of the full-length
diagnosis arms recorded in DIAG by the rule of TRAINING.md ("A third cause, and two more arms"), and whether its
abs-rel is below v3-fusion's in LONG (``yes``/``no``); exit status 2 when a record is missing. They are the results
readers of ``scripts/v4_lib.sh`` (``v4_recorded``, ``v4_abs_rel``, ``v4_diag_winner``).

``--polled POLL_LOG RUN`` prints the chunk record (role ``arm``) of a training process that ran without ``--timed``
(an arm of ``scripts/v4_fusion_diag.sh`` that a leg continues), from a log that sampled ``ps`` every few seconds:
each line is a Unix time, then ``PID:PPID:CPU_SECONDS:LAST_ARGUMENT`` per process; the processes whose last
argument is RUN (the training command's ``--out``; its data workers have the same command line) are the run's, and
its CPU time is the largest sum over one sample (so it is short by at most one sampling interval).
"""

from __future__ import annotations

import csv
import json
import math
import os
import sys
from pathlib import Path

METRICS = ("abs_rel", "delta1", "rmse")


def arm_record(root: Path, arm: str, steps_scale: float, recipe: str) -> dict:
    """The record of an evaluated arm (see the module docstring)."""
    from videomvs.cpu import cpu_capabilities

    eval_dir = root / "eval" / arm
    tables = sorted(eval_dir.glob("suite/*/table1.csv"))
    if not tables:
        raise SystemExit(f"{eval_dir}/suite: no table1.csv (evaluate the arm first)")
    with open(tables[0], encoding="utf-8", newline="") as f:
        rows = {r[0]: r[1:] for r in csv.reader(f)}
    columns = rows["metric"]
    metrics = {world: {m: float(rows[m][columns.index(world)]) for m in METRICS}
               for world in ("v3world", "allworld", "all") if world in columns}
    reliance = {p.stem: json.loads(p.read_text(encoding="utf-8"))["reliance"]
                for p in sorted(eval_dir.glob("pose_scale-*.json"))}
    done = root / arm / ".done"
    fields = dict(kv.split("=", 1) for kv in done.read_text().split() if "=" in kv) if done.is_file() else {}
    caps = cpu_capabilities()
    record = {"arm": arm, "recipe": recipe, "steps_scale": steps_scale, "metrics": metrics, "reliance": reliance,
              "wall_s": float(fields.get("wall_s", "nan")), "cpu": caps.describe(), "cpu_kind": caps.kind,
              "native_bf16": caps.native_bf16, "amp": _amp(caps)}
    chunks = root / arm / "chunks.jsonl"
    if chunks.is_file():
        record["chunks"] = [json.loads(line) for line in chunks.read_text(encoding="utf-8").splitlines() if line]
    return record


def _amp(caps) -> str:
    amp = os.environ.get("V4_AMP", "auto")
    if amp == "auto":
        amp = "bf16" if caps.native_bf16 else "off"
    return amp


def newest_step(run: Path) -> int:
    """The step of the newest ``RUN/checkpoints/step_*.pt`` (0 without one)."""
    steps = [int(p.stem.split("_")[1]) for p in (run / "checkpoints").glob("step_*.pt") if p.stem[5:].isdigit()]
    return max(steps, default=0)


def timed(run: Path, role: str, command: list[str]) -> int:
    """Run ``command``, then append its chunk record to ``run/chunks.jsonl`` (see the module docstring)."""
    import resource
    import signal
    import subprocess
    import time

    from videomvs.cpu import cpu_capabilities

    start_step, started, t0 = newest_step(run), time.strftime("%Y-%m-%d %H:%M:%S"), time.perf_counter()
    child = subprocess.Popen(command)
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda number, frame: child.send_signal(number))
    rc = child.wait()
    wall_s, usage = time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_CHILDREN)
    caps = cpu_capabilities()
    chunk = {"role": role, "started": started, "start_step": start_step, "end_step": newest_step(run),
             "wall_s": round(wall_s, 1), "cpu_s": round(usage.ru_utime + usage.ru_stime, 1),
             "rc": rc, "cpu": caps.describe(), "cpu_kind": caps.kind, "amp": _amp(caps)}
    run.mkdir(parents=True, exist_ok=True)
    with open(run / "chunks.jsonl", "a", encoding="utf-8") as f:
        f.write(json.dumps(chunk, sort_keys=True) + "\n")
    return rc


def polled(poll_log: Path, run: Path) -> dict:
    """The chunk record of RUN's training from a ``ps`` sampling log (see the module docstring)."""
    from videomvs.cpu import cpu_capabilities

    want, samples = os.path.normpath(run), []
    for n, line in enumerate(poll_log.read_text(encoding="utf-8").splitlines(), 1):
        fields = line.split()
        if not fields:
            continue
        try:
            mine = [int(e[2]) for e in (f.split(":", 3) for f in fields[1:]) if os.path.normpath(e[3]) == want]
            unix = int(fields[0])
        except (ValueError, IndexError):
            _fail(f"{poll_log}:{n}: expected 'UNIX_TIME PID:PPID:CPU_SECONDS:LAST_ARG ...', got {line!r}")
        if mine:
            samples.append((unix, sum(mine)))
    if not samples:
        _fail(f"{poll_log}: no sample of a process whose last argument is {run}")
    caps = cpu_capabilities()
    return {"role": "arm", "started": time_text(samples[0][0]), "start_step": 0, "end_step": newest_step(run),
            "wall_s": float(samples[-1][0] - samples[0][0]), "cpu_s": float(max(c for _, c in samples)), "rc": 0,
            "cpu": caps.describe(), "cpu_kind": caps.kind, "amp": _amp(caps),
            "source": f"{poll_log} (ps samples; CPU time short by at most one interval)"}


def _fail(message: str) -> None:
    print(message, file=sys.stderr)
    raise SystemExit(2)


def time_text(unix: int) -> str:
    import time

    return time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(unix))


def records(path: Path) -> list[dict]:
    """The records of a results file, one JSON object per line (none when the file does not exist).

    A line that is not a JSON object exits with status 2, naming the file and the line.
    """
    if not path.is_file():
        return []
    out = []
    for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError as e:
            _fail(f"{path}:{n}: expected one JSON record per line ({e.msg})")
        if not isinstance(record, dict) or "arm" not in record or "steps_scale" not in record:
            _fail(f"{path}:{n}: expected a JSON object with 'arm' and 'steps_scale'")
        out.append(record)
    return out


def scores(path: Path, steps_scale: float) -> dict[str, float | None]:
    """``{arm: abs-rel over the 8 validation scenes}`` of the records at ``steps_scale`` (an arm's last record
    counts; ``None`` for a record without the ``all`` column)."""
    return {r["arm"]: r["metrics"]["all"]["abs_rel"] if "all" in r.get("metrics", {}) else None
            for r in records(path) if float(r["steps_scale"]) == steps_scale}


DIAG_ARMS = ("f-control", "f-lowlr", "f-fbn", "f-fbn-lowlr")


def diag_winner(diag: Path, long: Path, steps_scale: float) -> tuple[str, bool] | None:
    """The winner W of the full-length diagnosis arms and whether it beats v3-fusion (rule L1), or ``None`` when a
    record is missing.

    The rule (TRAINING.md, "A third cause, and two more arms", written before the arms ran): of f-control and
    f-lowlr, f-lowlr if its abs-rel over the 8 validation scenes is more than 2 % below f-control's, else
    f-control; then the lowest of that one, f-fbn and f-fbn-lowlr, except that an arm with frozen BatchNorm
    (f-fbn*) within 2 % of a lower one without wins.

    Args:
        diag: the diagnosis' results file (its arms at step scale 1).
        long: the long runs' results file, with v3-fusion at ``steps_scale``.
        steps_scale: the long runs' step scale.
    """
    arms, ref = scores(diag, 1.0), scores(long, steps_scale).get("v3-fusion")
    if ref is None or any(arms.get(a) is None for a in DIAG_ARMS):
        return None
    win = "f-lowlr" if arms["f-lowlr"] < 0.98 * arms["f-control"] else "f-control"
    frozen = min(("f-fbn", "f-fbn-lowlr"), key=arms.__getitem__)
    if arms[frozen] <= arms[win] / 0.98:
        win = frozen
    return win, arms[win] < ref


def cpu_hours(rows: list[dict]) -> str:
    """The CPU-hours of the chunks of each record that has chunks, their total and the fusion legs' share (the
    legs named ``fusion*``; TRAINING.md, rule L4), as one line; empty without chunks."""
    legs = {r["arm"]: sum(c["cpu_s"] for c in r["chunks"]) / 3600 for r in rows if r.get("chunks")}
    if not legs:
        return ""
    total = sum(legs.values())
    fusion = sum(h for arm, h in legs.items() if arm.startswith("fusion"))
    parts = ", ".join(f"{arm} {h:.2f}" for arm, h in legs.items())
    return f"CPU-hours of the chunks: {parts}; total {total:.2f}, {100 * fusion / total:.0f} % on fusion legs"


def table(path: Path) -> str:
    """The recorded arms as a markdown table, then the CPU-hours of their chunks (:func:`cpu_hours`)."""
    lines = ["| arm | steps scale | abs-rel v3 / all-options world | abs-rel, all 8 scenes | δ<1.25 v3 / all | "
             "reliance (mean) | CPU, amp | last training segment |", "|---|---|---|---|---|---|---|---|"]
    rows = records(path)
    for r in rows:
        m = r["metrics"]
        rel = list(r["reliance"].values())
        mean_rel = sum(rel) / len(rel) if rel else math.nan
        both = f"{m['all']['abs_rel']:.4f}" if "all" in m else "–"
        lines.append(f"| {r['arm']} | {r['steps_scale']} | {m['v3world']['abs_rel']:.4f} / "
                     f"{m['allworld']['abs_rel']:.4f} | {both} | {m['v3world']['delta1']:.3f} / "
                     f"{m['allworld']['delta1']:.3f} "
                     f"| {mean_rel:.3f} | {r['cpu']}, {r['amp']} | {_minutes(r['wall_s'])} |")
    hours = cpu_hours(rows)
    return "\n".join(lines + (["", hours] if hours else []))


def _minutes(seconds: float) -> str:
    return "–" if math.isnan(seconds) else f"{seconds / 60:.0f} min"


def main(argv: list[str]) -> int:
    if argv[:1] == ["--timed"] and len(argv) >= 5 and argv[3] == "--":
        return timed(Path(argv[1]), argv[2], argv[4:])
    if argv[:1] == ["--polled"] and len(argv) == 3:
        print(json.dumps(polled(Path(argv[1]), Path(argv[2])), sort_keys=True))
        return 0
    if argv[:1] == ["--scores"] and len(argv) == 3:
        for arm, score in scores(Path(argv[1]), float(argv[2])).items():
            print(arm, "none" if score is None else score)
        return 0
    if argv[:1] == ["--diag-winner"] and len(argv) == 4:
        winner = diag_winner(Path(argv[1]), Path(argv[2]), float(argv[3]))
        if winner is None:
            return 2
        print(winner[0], "yes" if winner[1] else "no")
        return 0
    if argv[:1] == ["--table"] and len(argv) == 2:
        if Path(argv[1]).is_file():
            print(table(Path(argv[1])))
        return 0
    if len(argv) != 4:
        print(__doc__.strip().splitlines()[2], file=sys.stderr)
        return 2
    print(json.dumps(arm_record(Path(argv[0]), argv[1], float(argv[2]), argv[3]), sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
