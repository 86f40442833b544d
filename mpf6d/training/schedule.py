"""The training schedule: the learning rate over the run, the time budget, and DenseFusion's events.

:class:`TrainClock` measures the run's training time over all its parts (validations left out) and, under
DDP, the clock every rank agrees on. :class:`Schedule` owns the schedule's state (the base learning rate,
the confidence weight ``w``, whether the rate has decayed and the refiner trains) and turns the epoch and
the best validation distance into :class:`ScheduleEvent` decisions, which the trainer applies (an lr decay
changes the optimiser; a refiner start may freeze the estimator and re-wrap the network).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

from mpf6d.training.config import TrainConfig
from mpf6d.training.distributed import DistContext, all_max


class TrainClock:
    """Seconds of training of a run: this part's wall time since :meth:`start`, less its validations,
    plus the earlier parts' (``elapsed_before``, from the checkpoint)."""

    def __init__(self, max_minutes: float | None, ctx: DistContext) -> None:
        self.max_minutes, self.ctx = max_minutes, ctx
        self.elapsed_before = 0.0  # seconds of training in the run's earlier parts (resumes)
        self.val_time = 0.0
        self._t_start = time.perf_counter()
        self._agreed: float | None = None  # under DDP: the ranks' agreed elapsed_s (sync)

    def start(self) -> None:
        self._t_start = time.perf_counter()

    def elapsed_s(self) -> float:
        """Seconds of training so far over every part of this run, validations left out (so that a time
        budget buys the same training whatever the validation frequency)."""
        return self.elapsed_before + time.perf_counter() - self._t_start - self.val_time

    def budget_s(self) -> float:
        """:meth:`elapsed_s` as ``train.max_minutes`` reads it: under DDP the slowest rank's, agreed at the
        start of each step (:meth:`sync`), so that every rank takes the same learning rate and stops on the
        same step (a rank stopping alone would hang the others' collectives)."""
        return self._agreed if self.ctx.distributed and self._agreed is not None else self.elapsed_s()

    def sync(self) -> None:
        if self.ctx.distributed and self.max_minutes is not None:
            self._agreed = all_max(self.elapsed_s(), self.ctx)

    def out_of_time(self) -> bool:
        return self.max_minutes is not None and self.budget_s() >= 60.0 * self.max_minutes


@dataclass(frozen=True)
class ScheduleEvent:
    """A decision of the schedule: ``kind`` ``"decay"`` (lr × ``lr_decay``, w × ``w_decay``) or
    ``"refine"`` (the refiner starts training); ``why`` is the log's reason."""

    kind: str
    why: str


class Schedule:
    """The learning rate and DenseFusion's margin and epoch events of one run (see
    :class:`~mpf6d.training.config.TrainConfig`).

    State (saved in ``last.pt``): ``lr`` (the base rate the margin decay acts on), ``w``, ``decayed``,
    ``refining``, ``refiner_steps`` (optimiser steps taken with the refiner training).
    """

    def __init__(self, tcfg: TrainConfig, clock: TrainClock) -> None:
        self.t, self.clock = tcfg, clock
        self.lr, self.w = tcfg.lr, tcfg.w
        self.decayed = False
        self.refining = False
        self.refiner_steps = 0
        self.total_steps = 0  # the run's planned steps (set when it starts)

    @property
    def pose_group(self) -> bool:
        """Whether the pose branch and refiner are an optimiser parameter group of their own (group 1)."""
        t = self.t
        return t.pose_lr_scale != 1.0 or (t.pose_lr_schedule is not None and t.pose_lr_schedule != t.lr_schedule)

    def lr_factor(self, step: int, schedule: str | None = None) -> float:
        """Warm-up × schedule factor of the base learning rate at ``step`` for ``schedule`` (default:
        ``train.lr_schedule``, the segmentation's)."""
        t = self.t
        schedule = schedule or t.lr_schedule
        f = 1.0
        if t.lr_warmup_steps > 0 and step < t.lr_warmup_steps:
            f = (step + 1) / t.lr_warmup_steps
        if schedule == "constant":
            return f
        p = step / max(1, self.total_steps)
        if t.max_minutes is not None:
            p = max(p, self.clock.budget_s() / (60.0 * t.max_minutes))
        p = min(max(p, 0.0), 1.0)
        if schedule == "poly":
            return f * (1.0 - p) ** t.lr_poly_power
        if schedule == "wsd":
            return f * min(1.0, (1.0 - p) / t.lr_decay_share)
        return f * 0.5 * (1.0 + math.cos(math.pi * p))

    def apply_lr(self, param_groups: list[dict], step: int) -> None:
        """Set each optimiser group's rate for ``step``: base × schedule factor × the group's ``lr_scale``."""
        split = self.pose_group  # the same fact that split the groups
        for i, g in enumerate(param_groups):
            pose = split and i == 1
            g["lr"] = self.lr * self.lr_factor(step, self.t.pose_lr_schedule if pose else None) * g.get("lr_scale", 1.0)

    def epoch_events(self, epoch: int) -> list[ScheduleEvent]:
        """The events that start with ``epoch`` (0-based): ``decay_epoch`` and ``refine_start_epoch``."""
        t, out = self.t, []
        if not self.decayed and t.decay_epoch is not None and epoch >= t.decay_epoch:
            out.append(ScheduleEvent("decay", f"epoch {epoch} reached decay_epoch={t.decay_epoch}"))
        if t.refine and not self.refining and t.refine_start_epoch is not None and epoch >= t.refine_start_epoch:
            out.append(ScheduleEvent("refine", f"epoch {epoch} reached refine_start_epoch={t.refine_start_epoch}"))
        return out

    def margin_events(self, best_any: float) -> list[ScheduleEvent]:
        """DenseFusion's margins: the events the run's best epoch-end validation distance ``best_any`` (m)
        triggers."""
        t, out = self.t, []
        if not self.decayed and t.decay_margin is not None and best_any < t.decay_margin:
            out.append(ScheduleEvent("decay", f"best val distance {best_any * 1000:.2f} mm < decay_margin "
                                              f"{t.decay_margin * 1000:.1f} mm"))
        if t.refine and not self.refining and t.refine_margin is not None and best_any < t.refine_margin:
            out.append(ScheduleEvent("refine", f"best val distance {best_any * 1000:.2f} mm < refine_margin "
                                               f"{t.refine_margin * 1000:.1f} mm"))
        return out

    def decay(self) -> None:
        self.decayed = True
        self.lr *= self.t.lr_decay
        self.w *= self.t.w_decay

    def state_dict(self) -> dict:
        return {"lr": self.lr, "w": self.w, "decayed": self.decayed, "refining": self.refining,
                "refiner_steps": self.refiner_steps}

    def load_state_dict(self, s: dict) -> None:
        self.lr, self.w = float(s["lr"]), float(s["w"])
        self.decayed, self.refining = bool(s["decayed"]), bool(s["refining"])
        # (a run written before the count: a started refiner counts as trained, as it did then)
        self.refiner_steps = int(s.get("refiner_steps", 1 if self.refining else 0))
