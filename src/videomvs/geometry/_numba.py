"""Numba, set up once for every kernel of the project (here, since geometry imports nothing else of the package):
import it as ``from videomvs.geometry._numba import numba``.

Numba's own work-queue thread pool is used: its OpenMP layer would share torch's OpenMP runtime and reset torch's
thread count (breaking ``--threads`` and bit-exact resumes); the work-queue layer touches nothing of torch's.
``NUMBA_THREADING_LAYER`` in the environment still overrides it.
"""

from __future__ import annotations

import os

import numba

if "NUMBA_THREADING_LAYER" not in os.environ:
    numba.config.THREADING_LAYER = "workqueue"

__all__ = ["numba"]
