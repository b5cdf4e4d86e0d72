"""The OpenMP wait policy, chosen before torch loads its OpenMP runtime (``import videomvs`` does this).

libgomp's threads spin-wait between parallel regions by default. On an idle machine that is the fastest, but when
another process uses the cores, spinning threads starve it and themselves. Measured on this project's 2-core
machine (``bench``, fusion 320×256): idle, spinning 167–187 ms per keyframe (bf16) against 245–277 ms passive;
beside a 2-thread torch job, spinning 600–1100 ms against 257–267 ms passive. So: if other processes are busy on
the cores when videomvs starts (sampled from ``/proc/stat`` over 50 ms), ``OMP_WAIT_POLICY=PASSIVE`` (waiting
threads sleep), else libgomp's default. An ``OMP_WAIT_POLICY`` already in the environment always wins, and nothing
changes once torch has been imported.
"""

from __future__ import annotations

import os
import sys
import time

BUSY_FRACTION = 0.25
"""Share of all cores busy with other work above which the passive policy is chosen."""


def _cpu_times() -> tuple[int, int] | None:
    try:
        with open("/proc/stat", encoding="ascii") as fh:
            fields = [int(v) for v in fh.readline().split()[1:]]
    except (OSError, ValueError):
        return None
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0)  # idle + iowait
    return sum(fields), idle


def cores_busy(interval: float = 0.05) -> float | None:
    """Fraction of all cores busy (with anything) over ``interval`` seconds, None where ``/proc/stat`` is missing."""
    first = _cpu_times()
    if first is None:
        return None
    time.sleep(interval)
    second = _cpu_times()
    if second is None or second[0] == first[0]:
        return None
    return 1.0 - (second[1] - first[1]) / (second[0] - first[0])


def choose_wait_policy() -> str | None:
    """Set ``OMP_WAIT_POLICY=PASSIVE`` when the cores are busy and nothing decided yet; returns what was set."""
    if "OMP_WAIT_POLICY" in os.environ or "torch" in sys.modules:
        return None
    busy = cores_busy()
    if busy is not None and busy > BUSY_FRACTION:
        os.environ["OMP_WAIT_POLICY"] = "PASSIVE"
        return "PASSIVE"
    return None
