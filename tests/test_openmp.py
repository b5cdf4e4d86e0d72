"""The OpenMP wait policy chosen at import: passive when the cores are busy, never overriding the environment."""

from __future__ import annotations

import os
import sys

import torch  # noqa: F401  (loaded, as in any test process; never re-imported below)

from videomvs import _openmp


def test_busy_cores_choose_passive_idle_keeps_default(monkeypatch):
    monkeypatch.delenv("OMP_WAIT_POLICY", raising=False)
    monkeypatch.delitem(sys.modules, "torch", raising=False)  # as if videomvs were imported first
    monkeypatch.setattr(_openmp, "cores_busy", lambda interval=0.05: 0.0)
    assert _openmp.choose_wait_policy() is None and "OMP_WAIT_POLICY" not in os.environ
    monkeypatch.setattr(_openmp, "cores_busy", lambda interval=0.05: 0.9)
    assert _openmp.choose_wait_policy() == "PASSIVE" and os.environ["OMP_WAIT_POLICY"] == "PASSIVE"


def test_environment_and_loaded_torch_win(monkeypatch):
    monkeypatch.setattr(_openmp, "cores_busy", lambda interval=0.05: 0.9)
    monkeypatch.setenv("OMP_WAIT_POLICY", "ACTIVE")
    monkeypatch.delitem(sys.modules, "torch", raising=False)
    assert _openmp.choose_wait_policy() is None and os.environ["OMP_WAIT_POLICY"] == "ACTIVE"
    monkeypatch.undo()  # torch back in sys.modules: its OpenMP runtime has read the environment already
    monkeypatch.setattr(_openmp, "cores_busy", lambda interval=0.05: 0.9)
    monkeypatch.delenv("OMP_WAIT_POLICY", raising=False)
    assert "torch" in sys.modules
    assert _openmp.choose_wait_policy() is None and "OMP_WAIT_POLICY" not in os.environ


def test_cores_busy_is_a_fraction():
    busy = _openmp.cores_busy(0.02)
    assert busy is None or 0.0 <= busy <= 1.0
