"""Step metering: where a training step's time goes, the throughput, and the logged training scalars.

:class:`StepMeter` keeps two accounts of the steps: a *window* (the steps since the last ``log_every``
line: the losses' means and ``perf/*`` scalars of that line, all-reduced over ranks) and the *run* (every
step after the first :data:`PERF_WARMUP_STEPS`: :attr:`TrainResult.perf
<mpf6d.training.trainer.TrainResult>`). Times are wall seconds on the CPU; on CUDA the host's (kernels run
asynchronously; the step is synchronised once at its end), so use ``torch.profiler`` there.
"""
from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator

import torch

from mpf6d.training.distributed import DistContext, all_reduce_sum

#: the parts of a training step whose time the trainer measures (``TrainResult.perf``, ``perf/phase_*``;
#: wall time on the CPU, the host's time on CUDA)
STEP_PHASES = (
    "data",          # waiting for the DataLoader's batch (decoding and augmentation run in its workers)
    "crops",         # translation noise and the segmentation's crops
    "seg_updates",   # the segmentation's own updates (train.seg_updates_per_step > 1): forward, backward, Adam
    "forward",       # the joint forward and the losses
    "backward",      # the joint backward
    "optimizer",     # gradient clipping, the finiteness check and the joint Adam step
    "ema",           # the weights' moving average (train.ema_decay)
)
PERF_WARMUP_STEPS = 2  # steps of a run left out of its throughput figures (allocator and worker start-up)


def fmt_eta(seconds: float) -> str:
    """``H:MM:SS`` of a number of seconds (negative: 0)."""
    s = int(max(0, seconds))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"


class StepMeter:
    """Times the phases of each step and sums losses and throughput over the log window and the run.

    Args:
        ctx: the process group (the window's scalars are all-reduced over it).
        device: where the all-reduced tensor lives.
        first_step: the run's step when this part of it started (its first :data:`PERF_WARMUP_STEPS`
            steps are left out of :meth:`summary`).
    """

    def __init__(self, ctx: DistContext, device: torch.device, first_step: int) -> None:
        self.ctx, self.device = ctx, device
        self.first_step = first_step
        self.run = {"steps": 0, "time": 0.0, "wait": 0.0, "samples": 0, "instances": 0,
                    **{f"phase_{k}": 0.0 for k in STEP_PHASES}}
        self.phase: dict[str, float] = {}  # seconds per phase of the current step
        self.new_window()

    def new_window(self) -> None:
        """Start a log window (at each epoch's start and after each log line)."""
        self.losses: dict[str, float] = {}
        self.steps = 0
        self.window: dict[str, float] = {"time": 0.0, "wait": 0.0, "samples": 0, "instances": 0}

    def begin_step(self) -> None:
        self.phase = {}

    @contextlib.contextmanager
    def timed(self, phase: str) -> Iterator[None]:
        """Add the block's wall time to the current step's ``phase`` (one of :data:`STEP_PHASES`)."""
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.phase[phase] = self.phase.get(phase, 0.0) + time.perf_counter() - t0

    def end_step(self, step: int, step_s: float, data_s: float, frames: int, instances: int,
                 losses: dict[str, torch.Tensor]) -> None:
        """Account a finished step: ``step`` the run's step count after it, ``step_s`` its wall seconds
        (data wait included), ``data_s`` the wait for its batch, ``frames`` / ``instances`` over all ranks."""
        for k, v in losses.items():
            self.losses[k] = self.losses.get(k, 0.0) + float(v)
        self.steps += 1
        w = self.window
        w["time"] += step_s
        w["wait"] += data_s
        w["samples"] += frames
        w["instances"] += instances
        if step > self.first_step + PERF_WARMUP_STEPS:  # the first steps include start-up costs
            r = self.run
            r["steps"] += 1
            r["time"] += step_s
            r["wait"] += data_s
            r["samples"] += frames
            r["instances"] += instances
            r["phase_data"] += data_s
            for name, sec in self.phase.items():
                r[f"phase_{name}"] += sec
        for name, sec in {"data": data_s, **self.phase}.items():
            w[f"phase_{name}"] = w.get(f"phase_{name}", 0.0) + sec

    def samples_per_s(self) -> float:
        """Frames a second over the window (the progress bar's)."""
        return self.window["samples"] / max(self.window["time"], 1e-9)

    def eta(self, remaining_steps: int) -> str:
        return fmt_eta(remaining_steps * self.window["time"] / max(1, self.steps))

    def window_scalars(self, optimizer: torch.optim.Optimizer, w: float) -> dict[str, float]:
        """The log line's scalars (a collective under DDP): the window's mean losses over ranks, the
        learning rates the last step used, the confidence weight ``w``, and ``perf/*``: frames and
        instances a second, the share of time waiting for data (all ranks'), and this rank's seconds per
        step of each phase. Then a new window starts."""
        n = self.steps
        keys = sorted(self.losses)
        vals = torch.tensor([self.losses[k] / n for k in keys] + [self.window["wait"], self.window["time"]],
                            dtype=torch.float64, device=self.device)
        all_reduce_sum(vals, self.ctx)
        W = self.ctx.world_size
        scalars = {f"train/{k}": float(vals[i]) / W for i, k in enumerate(keys)}
        wait, total = float(vals[-2]), float(vals[-1])
        scalars["train/lr"] = float(optimizer.param_groups[0]["lr"])  # what the last step used
        if len(optimizer.param_groups) > 1:
            scalars["train/lr_pose"] = float(optimizer.param_groups[1]["lr"])
        scalars["train/w"] = w
        scalars["perf/samples_per_s"] = self.window["samples"] / max(total / W, 1e-9)
        scalars["perf/instances_per_s"] = self.window["instances"] / max(total / W, 1e-9)
        scalars["perf/data_wait_frac"] = wait / max(total, 1e-9)
        steps = max(n, 1)  # this rank's phases, seconds per step (the data wait above is all ranks')
        scalars.update({f"perf/{k}_s": v / steps for k, v in self.window.items() if k.startswith("phase_")})
        self.new_window()
        return scalars

    def summary(self) -> dict[str, float]:
        """The run's throughput (:attr:`TrainResult.perf <mpf6d.training.trainer.TrainResult>`); empty when
        no step was measured."""
        p = self.run
        if p["steps"] == 0:
            return {}
        return {"samples_per_s": p["samples"] / p["time"], "instances_per_s": p["instances"] / p["time"],
                "data_wait_frac": p["wait"] / p["time"],
                "step_time_s": p["time"] / p["steps"], "steps_measured": float(p["steps"]),
                **{f"phase_{k}_s": p[f"phase_{k}"] / p["steps"] for k in STEP_PHASES}}
