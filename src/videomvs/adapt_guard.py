"""The offline adaptation's guard and schedule: held-out keyframes, scored without ground truth.

``videomvs adapt`` lowers a self-supervised loss, and on some scenes (short captures, auto-exposure jumps,
textureless walls, blur) that loss can be lowered by wrong depth. The guard watches keyframes the steps never
train on:

* :func:`split_holdout` takes blocks of ``guard_block`` consecutive keyframes out of training, evenly spaced, at
  least ``guard_min_blocks`` of them; the training windows are cut from the keyframes in between.
* :class:`HoldoutGuard` scores the held-out blocks at step 0 (the base weights) and every ``guard_every`` steps:
  their photometric loss, the multi-view consistency of consecutive held-out keyframes' predicted depths
  (:func:`videomvs.train.selfsup.depth_consistency`), and the drift of their predictions from the base weights'
  (``|log median(D / D_base)|`` and the mean per-pixel ``|D − D_base| / D_base``). The weights of the best check
  that stays within the drift bounds are kept, and the base weights count as a check.
* :func:`plan_schedule` sets the steps from the number of training windows, a shorter time budget for short
  scenes, and the floor below which adaptation is refused (the base weights are returned, with the reason).

Nothing here reads ground truth: the guard sees the frames that :func:`videomvs.adapt.load_frames` read.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Callable, Sequence

import numpy as np
import torch
from torch import nn

from videomvs import geometry


@dataclass(frozen=True)
class HoldoutSplit:
    """Training windows and held-out blocks of one scene (keyframes of the online plan)."""

    train: list
    """Training windows (lists of :class:`~videomvs.adapt.PlannedKeyframe`), none containing a held-out keyframe."""
    holdout: list
    """Held-out blocks of consecutive keyframes (each inside one tracking segment)."""


def split_holdout(segments: Sequence[Sequence], window: int, every: int, block: int, minimum: int,
                  maximum: int | None = None) -> HoldoutSplit:
    """Hold out evenly spaced blocks of ``block`` consecutive keyframes: one per ``every`` keyframes, at least
    ``minimum`` and at most ``maximum``; the training windows (``window`` keyframes, :func:`videomvs.adapt.make_windows`) come from the runs
    of at least 2 keyframes left between them. ``every`` 0 holds out nothing.

    Returns:
        The split; ``holdout`` is empty when the scene is too short for ``minimum`` blocks with keyframes left over
        on both sides of each.
    """
    from videomvs.adapt import make_windows

    flat = [(s, k) for s, seg in enumerate(segments) for k in seg]
    n = len(flat)
    count = max(minimum, n // every) if every > 0 else 0
    if maximum is not None:
        count = min(count, max(maximum, minimum))
    if count == 0 or count * (block + 2) > n:
        return HoldoutSplit(train=make_windows(segments, window), holdout=[])
    held: set[int] = set()
    blocks = []
    for j in range(count):
        start = int(round((j + 0.5) * n / count - block / 2))
        start = min(max(start, 0), n - block)
        segment = flat[start][0]
        while flat[start + block - 1][0] != segment:  # keep the block inside one segment
            start -= 1
            segment = flat[start][0]
        blocks.append([flat[i][1] for i in range(start, start + block)])
        held.update(range(start, start + block))
    runs: list[list] = []
    current: list = []
    for i, (s, k) in enumerate(flat):
        if i in held or (current and flat[i - 1][0] != s):
            if len(current) >= 2:
                runs.append(current)
            current = []
        if i not in held:
            current.append(k)
    if len(current) >= 2:
        runs.append(current)
    return HoldoutSplit(train=make_windows(runs, window), holdout=blocks)


@dataclass(frozen=True)
class Schedule:
    """How many steps a scene gets, in how much time, or why it gets none."""

    steps: int
    budget: float | None
    refused: str | None = None
    """Why adaptation is refused (the base weights are returned), or None."""


def plan_schedule(keyframes: int, split: HoldoutSplit, settings) -> Schedule:
    """The steps (``steps_per_window`` × training windows, at most ``steps``), the time budget (``time_budget``,
    at most ``short_budget`` for scenes of ``short_keyframes`` keyframes or fewer) and the floor
    (``min_keyframes``, ``min_train_windows``, and with the guard its ``guard_min_blocks`` held-out blocks)."""
    windows = len(split.train)
    if keyframes < settings.min_keyframes or windows < settings.min_train_windows:
        return Schedule(0, None, f"{keyframes} keyframes, {windows} training windows: below the floor of "
                                 f"{settings.min_keyframes} keyframes and {settings.min_train_windows} windows")
    if settings.guard and len(split.holdout) < settings.guard_min_blocks:
        return Schedule(0, None, f"{keyframes} keyframes are too few to hold out {settings.guard_min_blocks} blocks "
                                 f"of {settings.guard_block} for the guard and still train")
    steps = settings.steps
    if settings.steps_per_window > 0:
        steps = min(steps, max(1, math.ceil(settings.steps_per_window * windows)))
    budget = settings.time_budget
    if settings.short_budget is not None and keyframes <= settings.short_keyframes:
        budget = settings.short_budget if budget is None else min(budget, settings.short_budget)
    return Schedule(steps, budget)


@dataclass
class GuardCheck:
    """The held-out signals of one check (step 0 = the base weights)."""

    step: int
    photometric: float
    """Mean photometric loss of the held-out keyframes."""
    consistency: float
    """Mean multi-view consistency error of consecutive held-out keyframes (0 = consistent)."""
    scale_drift: float
    """Mean over the held-out keyframes of ``|log median(D / D_base)|``."""
    change: float
    """Mean over the held-out keyframes of the mean per-pixel ``|D − D_base| / D_base``."""
    score: float = 0.0
    """``photometric / photometric_base + consistency_weight × consistency / consistency_base``."""
    within_bounds: bool = True
    """Drift within ``guard_max_scale`` and ``guard_max_change``."""


class HoldoutGuard:
    """Scores the held-out blocks and keeps the weights of the best check (the base weights are check 0).

    Args:
        objective: the training objective of the model (:func:`videomvs.train.objectives.make_objective`).
        frames: the preprocessed frames (:class:`videomvs.adapt.SceneFrames`), held-out keyframes included.
        blocks: the held-out blocks.
        settings: the :class:`videomvs.adapt.AdaptSettings` (``guard_*`` fields, loss weights).
    """

    def __init__(self, objective, frames, blocks: Sequence[Sequence], settings) -> None:
        self.objective, self.frames, self.blocks, self.settings = objective, frames, list(blocks), settings
        self.checks: list[GuardCheck] = []
        self.best_index = 0
        self._base_depths: list[torch.Tensor] = []
        self._best_state: dict[str, torch.Tensor] | None = None
        self._base_state: dict[str, torch.Tensor] | None = None

    @torch.no_grad()
    def _signals(self) -> tuple[float, float, list[torch.Tensor]]:
        """(photometric, consistency, depths) of the held-out blocks with the model's current weights."""
        from videomvs.adapt import window_loss

        photometric, consistency, depths = [], [], []
        K = self.frames.K_b33
        for block in self.blocks:
            block_depths: list[torch.Tensor] = []
            _, terms = window_loss(self.objective, self.frames, block, self.settings.loss, depths=block_depths)
            photometric.append(terms["photometric"])
            for (a, da), (b, db) in zip(zip(block, block_depths), zip(block[1:], block_depths[1:])):
                pa = self.frames.world_T_cam_n44[self.frames.rows[a.index]][None]
                pb = self.frames.world_T_cam_n44[self.frames.rows[b.index]][None]
                consistency.append(float(_consistency(db, da, geometry.relative_pose(pa, pb), K.to(db.device))))
            depths.extend(block_depths)
        return float(np.mean(photometric)), float(np.mean(consistency)) if consistency else 0.0, depths

    def check(self, step: int, model: nn.Module) -> GuardCheck:
        """Score the current weights; keep a copy of them when they are the best so far within the bounds."""
        s = self.settings
        photometric, consistency, depths = self._signals()
        if not self.checks:
            self._base_depths = depths
        drift = [_drift(d, d0) for d, d0 in zip(depths, self._base_depths)]
        result = GuardCheck(step, photometric, consistency, float(np.mean([a for a, _ in drift])),
                            float(np.mean([b for _, b in drift])))
        base = self.checks[0] if self.checks else result
        result.score = photometric / max(base.photometric, 1e-12)
        if s.guard_consistency_weight > 0 and base.consistency > 0:
            result.score += s.guard_consistency_weight * consistency / base.consistency
        result.within_bounds = (math.isfinite(result.score)
                                and (s.guard_max_scale is None or result.scale_drift <= s.guard_max_scale)
                                and (s.guard_max_change is None or result.change <= s.guard_max_change))
        self.checks.append(result)
        if self._base_state is None:
            self._base_state = _snapshot(model)
            self._best_state = self._base_state
        elif result.within_bounds and result.score < self.best.score and result.score < base.score * (
                1.0 - s.guard_min_gain):
            self.best_index = len(self.checks) - 1
            self._best_state = _snapshot(model)
        return result

    @property
    def best(self) -> GuardCheck:
        """The best check so far (the base weights' until another beats them)."""
        return self.checks[self.best_index]

    def should_stop(self) -> bool:
        """``guard_patience`` checks in a row without a new best (0 = never stop early)."""
        p = self.settings.guard_patience
        return p > 0 and len(self.checks) - 1 - self.best_index >= p

    def restore(self, model: nn.Module, *, base: bool = False) -> None:
        """Load the best weights seen (or the base weights) into ``model``."""
        state = self._base_state if base else self._best_state
        if state is not None:
            model.load_state_dict(state)

    def summary(self, outcome: str, force: bool) -> dict:
        """The guard's record for the report and the provenance."""
        return {"outcome": outcome, "forced": force, "best_step": self.best.step,
                "holdout_keyframes": [k.index for b in self.blocks for k in b],
                "checks": [asdict(c) for c in self.checks]}


def _consistency(depth_b: torch.Tensor, depth_a: torch.Tensor, a_T_b: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """:func:`videomvs.train.selfsup.depth_consistency` of keyframe b against keyframe a (float32)."""
    from videomvs.train.selfsup import depth_consistency

    return depth_consistency(depth_b.float(), depth_a.float(), a_T_b.float(), K.float())


def _drift(depth: torch.Tensor, base: torch.Tensor) -> tuple[float, float]:
    """(``|log median(depth / base)|``, mean ``|depth − base| / base``) over the finite positive pixels."""
    d, b = depth.float().flatten(), base.float().flatten()
    ok = torch.isfinite(d) & torch.isfinite(b) & (d > 0) & (b > 0)
    if not bool(ok.any()):
        return math.inf, math.inf
    d, b = d[ok], b[ok]
    return abs(math.log(float((d / b).median()))), float(((d - b).abs() / b).mean())


def _snapshot(model: nn.Module) -> dict[str, torch.Tensor]:
    """A copy of the model's parameters and buffers."""
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


@dataclass
class GuardedRun:
    """What the guarded loop hands back to :func:`videomvs.adapt.adapt_model`."""

    losses: list[float] = field(default_factory=list)
    stopped_by_budget: bool = False
    stopped_early: bool = False


def describe_outcome(guard: HoldoutGuard, force: bool, steps: int) -> tuple[str, str]:
    """(outcome, the one line the user sees) once the steps are over.

    Outcomes: ``adapted`` (the last weights were the best), ``rolled-back`` (an earlier check was better),
    ``base`` (no check beat the base weights within the bounds), ``forced`` (``--force`` kept the last weights).
    """
    best, last, base = guard.best, guard.checks[-1], guard.checks[0]
    signals = (f"held-out photometric {base.photometric:.4f} -> {last.photometric:.4f}, consistency "
               f"{base.consistency:.4f} -> {last.consistency:.4f}, scale drift {last.scale_drift:.3f}, change "
               f"{last.change:.3f}")
    if force and guard.best_index != len(guard.checks) - 1:
        return "forced", (f"guard: --force keeps the weights after {steps} steps although the guard judged the "
                          f"weights of step {best.step} better ({signals})")
    if guard.best_index == len(guard.checks) - 1 and guard.best_index > 0:
        return "adapted", f"guard: the held-out keyframes confirm the adapted weights ({signals})"
    if guard.best_index == 0:
        return "base", (f"guard fired: no adapted weights beat the base weights on the held-out keyframes; "
                        f"returning the base weights ({signals})")
    return "rolled-back", (f"guard fired: returning the weights of step {best.step} of {steps}, the best on the "
                           f"held-out keyframes ({signals})")


def checks_due(step: int, every: int) -> bool:
    """Whether a check follows step ``step`` (1-based count of steps taken)."""
    return every > 0 and step > 0 and step % every == 0


OnCheck = Callable[[int, nn.Module], None]
"""A callback after each guard check (step, model): the benchmark scores the weights with ground truth there."""
